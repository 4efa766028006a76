"""Whole-model properties of the BEVFormer frame step on a micro configuration.

What is proved here: the clip scan equals stepping frame by frame; a batch of two
different samples equals each sample alone; BEVFormer-S ignores the state; the state
resets on scene change, time gap and pose jump; moving the whole world rigidly (scene and
ego together) leaves the outputs in the BEV frame unchanged; gradients reach only the
last frame of a clip, and every parameter.
"""

import functools

import jax
import jax.numpy as jnp
import mini
import numpy as np
import pytest

from bevjax.model import BEVState, encode_clip, frame_step, init_state
from bevjax.poses import make_transform, nuscenes_like_rig
from bevjax.predict import init_params

IMAGE_HW = mini.IMAGE_HW


def yaw_rotation(yaw):
    c, s = np.cos(yaw), np.sin(yaw)
    return np.array([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]])


def rig_lidar2img(yaw_offset=0.0):
    """[6, 4, 4] the nuScenes-like rig at 56 px wide, optionally turned about z."""
    rig = nuscenes_like_rig(IMAGE_HW[1] / 1600)
    turn = np.eye(4)
    turn[:3, :3] = yaw_rotation(yaw_offset).T  # BEV -> rotated-rig frame
    return (rig["ego2img"] @ turn).astype(np.float32)


def make_clip(rng, batch, frames, yaw_offsets=None, scene_ids=None):
    """A clip [B, T, ...]: random images, the ego driving a gentle curve at 3 m/s."""
    yaw_offsets = yaw_offsets or [0.0] * batch
    poses = np.zeros((batch, frames, 4, 4))
    for b in range(batch):
        for t in range(frames):
            yaw = 0.3 * b + 0.05 * t
            position = [100.0 * b + 1.5 * t, 20.0 + 0.1 * t * t, 0.0]
            poses[b, t] = make_transform(yaw_rotation(yaw), position)
    clip = {
        "images": rng.integers(0, 256, (batch, frames, 6, *IMAGE_HW, 3), dtype=np.uint8),
        "lidar2img": np.stack(
            [np.broadcast_to(rig_lidar2img(y), (frames, 6, 4, 4)) for y in yaw_offsets]
        ).astype(np.float32),
        "bev2global": poses.astype(np.float32),
        "can_bus": rng.normal(size=(batch, frames, 18)).astype(np.float32),
        "timestamp": np.broadcast_to(0.5 * np.arange(frames), (batch, frames)).copy(),
        "scene_id": np.asarray(
            scene_ids if scene_ids is not None else np.zeros((batch, frames)), np.int32
        ),
        "gt_boxes": np.zeros((batch, frames, 3, 9), np.float32),  # ignored by the model
    }
    return clip


def frame_at(clip, t):
    return {k: v[:, t] for k, v in clip.items()}


def select(tree, index):
    return jax.tree.map(lambda x: x[index : index + 1], tree)


def random_state(config, rng, batch, valid=True, clip=None):
    """A valid history with random features, 1.5 m behind the clip's first pose."""
    m = config.model
    poses = np.broadcast_to(np.eye(4), (batch, 4, 4)).copy()
    if clip is not None:
        poses = clip["bev2global"][:, 0].astype(np.float64).copy()
        poses[:, :3, 3] -= 1.5 * poses[:, :3, 0]
    return BEVState(
        bev=jnp.asarray(rng.normal(size=(batch, m.bev_hw[0] * m.bev_hw[1], m.embed_dims)), "f4"),
        bev2global=jnp.asarray(poses, jnp.float32),
        scene_id=jnp.zeros((batch,), jnp.int32),
        timestamp=jnp.zeros((batch,), jnp.float32) - 0.5,
        valid=jnp.full((batch,), valid),
        can_bus_prev=jnp.zeros((batch, 4), jnp.float32),
    )


def noisy(variables, scale=0.05, seed=1):
    """Parameters moved off their initialisation (zero-initialised kernels hide gradients)."""
    rng = np.random.default_rng(seed)  # numpy: no per-shape PRNG compiles
    params = jax.tree.map(
        lambda x: x + jnp.asarray(scale * rng.normal(size=x.shape), x.dtype), variables["params"]
    )
    return {**variables, "params": params}


def assert_trees_close(a, b, atol=1e-5, rtol=1e-5):
    jax.tree.map(lambda x, y: np.testing.assert_allclose(x, y, atol=atol, rtol=rtol), a, b)


@pytest.fixture(scope="module")
def config():
    return mini.mini_config()


@pytest.fixture(scope="module")
def variables(config):
    return noisy(init_params(config, jax.random.key(0)))


@pytest.fixture(scope="module")
def step(config):
    return jax.jit(functools.partial(frame_step, config=config))


def outputs_of_interest(outputs):
    return {k: outputs[k] for k in ("cls_logits", "box_code", "bev")}


def test_encode_clip_equals_frame_by_frame(config, variables, step):
    rng = np.random.default_rng(0)
    clip = make_clip(rng, batch=2, frames=3)
    state0 = random_state(config, rng, 2, clip=clip)
    clip_fn = jax.jit(functools.partial(encode_clip, config=config, train=False))
    clip_out, clip_state = clip_fn(variables, clip, state0)

    state = state0
    for t in range(3):
        outputs, state = step(variables, state, frame_at(clip, t))
        assert bool(outputs["diagnostics"]["history_used"].all())
    assert_trees_close(outputs_of_interest(outputs), outputs_of_interest(clip_out))
    assert_trees_close(state, clip_state)
    assert outputs["cls_logits"].shape == (1, 2, 20, 10)
    assert outputs["box_code"].shape == (1, 2, 20, 10)


def test_batch_of_two_equals_each_alone(config, variables, step):
    rng = np.random.default_rng(1)
    # Different images, camera rigs (so different SCA hit masks) and histories.
    clip = make_clip(rng, batch=2, frames=1, yaw_offsets=[0.0, 0.6])
    frame = frame_at(clip, 0)
    state = random_state(config, rng, 2, clip=clip)
    state = state.replace(valid=jnp.asarray([True, False]))
    outputs, new_state = step(variables, state, frame)
    hits = outputs["diagnostics"]["sca_hit_pairs"]
    assert int(hits[0]) > 0 and int(hits[1]) > 0
    for b in range(2):
        alone, alone_state = step(variables, select(state, b), select(frame, b))
        for key in ("cls_logits", "box_code"):
            np.testing.assert_allclose(outputs[key][:, b], alone[key][:, 0], atol=1e-5, rtol=1e-5)
        np.testing.assert_allclose(outputs["bev"][b], alone["bev"][0], atol=1e-5, rtol=1e-5)
        assert_trees_close(select(new_state, b), alone_state)


def test_bevformer_s_output_does_not_depend_on_state(config, variables, step):
    rng = np.random.default_rng(2)
    clip = make_clip(rng, batch=2, frames=1)
    frame = frame_at(clip, 0)
    history = random_state(config, rng, 2, clip=clip)
    static_step = jax.jit(functools.partial(frame_step, config=mini.mini_config(temporal=False)))
    with_history, _ = static_step(variables, history, frame)
    without, _ = static_step(variables, init_state(config, 2), frame)
    assert_trees_close(outputs_of_interest(with_history), outputs_of_interest(without))
    # ... while the temporal model does read the same state.
    temporal, _ = step(variables, history, frame)
    assert not np.allclose(temporal["bev"], with_history["bev"], atol=1e-3)


def test_state_resets_on_scene_change_time_gap_and_pose_jump(config, variables, step):
    rng = np.random.default_rng(3)
    frame = frame_at(make_clip(rng, batch=1, frames=1), 0)
    frame = jax.tree.map(lambda x: np.repeat(x, 5, axis=0), frame)
    pose = frame["bev2global"][0].astype(np.float64)
    # Elements: continues, new scene, 2.5 s gap, 25 m jump, 50 degree turn.
    frame["scene_id"] = np.asarray([0, 7, 0, 0, 0], np.int32)
    frame["timestamp"] = np.asarray([0.5, 0.5, 2.5, 0.5, 0.5])
    state_pose = np.stack([pose] * 5)
    state_pose[:, :3, 3] -= [1.0, 0.0, 0.0]
    state_pose[3, :3, 3] -= [25.0, 0.0, 0.0]
    state_pose[4, :3, :3] = pose[:3, :3] @ yaw_rotation(np.radians(50.0)).T
    state = random_state(config, rng, 5).replace(
        bev2global=jnp.asarray(state_pose, jnp.float32),
        timestamp=jnp.zeros((5,), jnp.float32),
    )
    outputs, new_state = step(variables, state, frame)
    used = np.asarray(outputs["diagnostics"]["history_used"])
    np.testing.assert_array_equal(used, [True, False, False, False, False])
    fresh, _ = step(variables, init_state(config, 5), frame)
    for b in range(1, 5):  # the reset elements compute exactly what a fresh stream does
        np.testing.assert_allclose(outputs["bev"][b], fresh["bev"][b], atol=1e-5, rtol=1e-5)
    assert not np.allclose(outputs["bev"][0], fresh["bev"][0], atol=1e-3)
    np.testing.assert_array_equal(new_state.scene_id, frame["scene_id"])
    assert bool(new_state.valid.all())


def test_moving_the_whole_world_leaves_outputs_unchanged(config, variables, step):
    rng = np.random.default_rng(4)
    clip = make_clip(rng, batch=2, frames=2)
    axis = np.array([0.3, -0.5, 0.8]) / np.linalg.norm([0.3, -0.5, 0.8])
    angle = 2.1  # an arbitrary SE(3): rotation about a tilted axis and a large shift
    k = np.array([[0, -axis[2], axis[1]], [axis[2], 0, -axis[0]], [-axis[1], axis[0], 0]])
    rotation = np.eye(3) + np.sin(angle) * k + (1 - np.cos(angle)) * k @ k
    world = make_transform(rotation, [350.0, -120.0, 15.0])
    moved = dict(clip)
    moved["bev2global"] = (world @ clip["bev2global"].astype(np.float64)).astype(np.float32)

    def run(c):
        state = init_state(config, 2)
        for t in range(2):
            outputs, state = step(variables, state, frame_at(c, t))
        assert bool(outputs["diagnostics"]["history_used"].all())
        return outputs

    a, b = run(clip), run(moved)
    for key in ("cls_logits", "box_code", "bev"):
        np.testing.assert_allclose(a[key], b[key], atol=2e-4, rtol=2e-4, err_msg=key)


def test_gradients_reach_only_the_last_frame_and_every_parameter(config, variables):
    rng = np.random.default_rng(5)
    clip = make_clip(rng, batch=1, frames=3)
    state0 = random_state(config, rng, 1, clip=clip)
    key = jax.random.key(9)

    def loss_of(outputs):
        return jnp.mean(outputs["cls_logits"] ** 2) + jnp.mean(outputs["box_code"] ** 2)

    def clip_loss(params, float_inputs, bev0):
        c = {**clip, **float_inputs}
        v = {**variables, "params": params}
        outputs, _ = encode_clip(v, c, state0.replace(bev=bev0), config=config, rng=key)
        return loss_of(outputs)

    def last_frame_loss(params, history_state):
        v = {**variables, "params": params}
        outputs, _ = frame_step(
            v, history_state, frame_at(clip, 2), config=config, train=True, rng=key
        )
        return loss_of(outputs)

    @jax.jit
    def grads(params):
        float_inputs = {
            "lidar2img": jnp.asarray(clip["lidar2img"]),
            "can_bus": jnp.asarray(clip["can_bus"]),
        }
        g_clip = jax.grad(clip_loss, argnums=(0, 1, 2))(params, float_inputs, state0.bev)
        history = {k: v[:, :2] for k, v in clip.items()}
        _, history_state = encode_clip(variables, history, state0, config=config, train=False)
        g_last = jax.grad(last_frame_loss)(params, history_state)
        return g_clip, g_last

    (g_params, g_inputs, g_bev0), g_last = grads(variables["params"])
    # No gradient into the history frames' inputs nor into the incoming state...
    for name, g in g_inputs.items():
        assert float(jnp.abs(g[:, :2]).max()) == 0.0, name
        assert float(jnp.abs(g[:, 2]).max()) > 0.0, name
    assert float(jnp.abs(g_bev0).max()) == 0.0
    # ... the parameter gradient is that of the last frame alone, given its history ...
    assert_trees_close(g_params, g_last, atol=1e-5, rtol=1e-3)
    # ... and it reaches every parameter.
    flat = jax.tree_util.tree_flatten_with_path(g_params)[0]
    unreached = [jax.tree_util.keystr(p) for p, g in flat if float(jnp.abs(g).max()) == 0.0]
    assert not unreached, unreached


def test_training_memory_does_not_grow_with_clip_length():
    """History frames are forward-only: XLA plans the same temporaries for T = 2 and 6."""
    config = mini.mini_config(num_encoder_layers=1)  # compile-only test: keep the graph small
    abstract = jax.eval_shape(lambda key: init_params(config, key), jax.random.key(0))
    planned = []
    for frames in (2, 6):
        clip = make_clip(np.random.default_rng(6), batch=1, frames=frames)

        def loss(params, model_state, clip):
            v = {"params": params, **model_state}
            outputs, _ = encode_clip(
                v, clip, init_state(config, 1), config=config, rng=jax.random.key(0)
            )
            return jnp.mean(outputs["cls_logits"] ** 2)

        model_state = {k: v for k, v in abstract.items() if k != "params"}
        compiled = jax.jit(jax.grad(loss)).lower(abstract["params"], model_state, clip).compile()
        planned.append(compiled.memory_analysis().temp_size_in_bytes)
    assert planned[1] <= 1.02 * planned[0], planned


def test_can_bus_mode_and_align_history_switches(config, variables, step):
    rng = np.random.default_rng(7)
    clip = make_clip(rng, batch=1, frames=1)
    frame = frame_at(clip, 0)
    state = random_state(config, rng, 1, clip=clip)
    base, _ = step(variables, state, frame)
    # 'relative' recomputes slots 0:7 and 16:18 from the poses and reads the others.
    recomputed = {**frame, "can_bus": frame["can_bus"].copy()}
    recomputed["can_bus"][:, np.r_[0:7, 16:18]] += 5.0
    same, _ = step(variables, state, recomputed)
    np.testing.assert_allclose(same["bev"], base["bev"], atol=1e-5, rtol=1e-5)
    read = {**frame, "can_bus": frame["can_bus"].copy()}
    read["can_bus"][:, 7:16] += 5.0
    assert not np.allclose(step(variables, state, read)[0]["bev"], base["bev"], atol=1e-3)

    # Paper ablation A: without alignment the history is used as stored. With no ego
    # motion between the frames the exact warp is the identity, so both agree.
    unaligned_step = jax.jit(
        functools.partial(frame_step, config=mini.mini_config(align_history=False))
    )
    still = state.replace(bev2global=jnp.asarray(frame["bev2global"]))
    np.testing.assert_allclose(
        unaligned_step(variables, still, frame)[0]["bev"],
        step(variables, still, frame)[0]["bev"],
        atol=1e-5,
        rtol=1e-5,
    )
    moved = unaligned_step(variables, state, frame)[0]["bev"]  # 1.5 m of motion
    assert not np.allclose(moved, base["bev"], atol=1e-3)
