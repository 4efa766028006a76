"""The public model API: predict (validation, vmap, scan), decode, parameter counts and
labels of the paper presets, and output shapes of every ablation variant."""

import contextlib
import dataclasses
import functools
import math

import jax
import jax.numpy as jnp
import mini
import numpy as np
import pytest
from test_model import frame_at, make_clip

import bevjax
from bevjax.config import get_config
from bevjax.model import encode_clip, frame_step, init_state, param_labels
from bevjax.nn.heads import decode_detections
from bevjax.predict import init_params, make_predict_fn


def param_count(tree):
    return sum(int(np.prod(x.shape)) for x in jax.tree.leaves(tree))


def promotion_for(config):
    """Standard dtype promotion for bfloat16 compute, else the suite's strict one (conftest).
    flax's LayerNorm / GroupNorm with dtype=bfloat16 take their statistics in
    jnp.promote_types(bfloat16, float32), which strict promotion refuses."""
    if config.model.dtype == "bfloat16":
        return jax.numpy_dtype_promotion("standard")
    return contextlib.nullcontext()


@functools.cache
def abstract_variables(preset):
    config = get_config(preset)
    return jax.eval_shape(lambda key: init_params(config, key), jax.random.key(0))


@pytest.fixture(scope="module")
def variables(mini_config):
    return init_params(mini_config, jax.random.key(0))


@pytest.fixture(scope="module")
def predict(mini_config):
    return make_predict_fn(mini_config)


def test_tiny_small_base_parameter_counts():
    tiny = param_count(abstract_variables("tiny")["params"])
    base = param_count(abstract_variables("base")["params"])
    assert abs(tiny - 33.52e6) <= 0.005 * 33.52e6, tiny
    assert abs(base - 69.03e6) <= 0.005 * 69.03e6, base
    small = param_count(abstract_variables("small")["params"])
    assert abs(small - 59.46e6) <= 0.005 * 59.46e6, small
    # The backbones alone are torchvision's ResNet-50 / ResNet-101 without the classifier.
    assert param_count(abstract_variables("tiny")["params"]["image_backbone"]) == 23_508_032
    # ... and base's DCNv2 offset convs: (C_in * 9 * 27 + 27) for 23 + 3 blocks of planes
    # 256 / 512 in stages 3-4.
    dcn_offsets = 23 * (256 * 9 * 27 + 27) + 3 * (512 * 9 * 27 + 27)
    base_backbone = abstract_variables("base")["params"]["image_backbone"]
    assert param_count(base_backbone) == 42_500_160 + dcn_offsets
    # Frozen BatchNorm statistics are not parameters.
    assert "batch_stats" in abstract_variables("tiny")


def test_param_labels_freeze_stem_stage_one_and_every_batchnorm():
    # The official configs: frozen_stages=1, BN requires_grad=False and norm_eval=True.
    params = abstract_variables("tiny")["params"]
    labels = param_labels(params)
    backbone = labels["image_backbone"]
    assert set(jax.tree.leaves(backbone["conv1"])) == {"frozen"}
    assert set(jax.tree.leaves(backbone["bn1"])) == {"frozen"}
    assert set(jax.tree.leaves(backbone["layer1_2"])) == {"frozen"}
    for block in ("layer2_0", "layer4_2"):
        for name, sub in backbone[block].items():
            want = "frozen" if name.startswith("bn") or name == "downsample_bn" else "backbone"
            assert set(jax.tree.leaves(sub)) == {want}, (block, name)
    assert "downsample_bn" in backbone["layer2_0"]
    small = param_labels(abstract_variables("small")["params"])["image_backbone"]
    assert set(jax.tree.leaves(small["layer3_0"]["conv2"])) == {"backbone"}  # DCNv2 trains
    for module in ("neck", "encoder", "head"):
        assert set(jax.tree.leaves(labels[module])) == {"head"}
    # The nano CNN trains from scratch: nothing frozen.
    nano = param_labels(abstract_variables("nano")["params"])
    assert set(jax.tree.leaves(nano["image_backbone"])) == {"backbone"}


def test_predict_functions_of_equal_configs_share_one_jitted_step():
    """Equal configs (separate objects) get the same jitted step, so a model evaluated
    again is not traced and compiled again; a changed field gets its own; mutating a
    config after the fact changes neither; the cache keeps only the recent configs."""
    from bevjax import predict as predict_lib

    first, same, other = mini.mini_config(), mini.mini_config(), mini.mini_config()
    other.model.max_detections = 7
    shared = predict_lib._jitted_predict(first)
    assert predict_lib._jitted_predict(same) is shared
    assert predict_lib._jitted_predict(other) is not shared
    first.model.max_detections = 7  # now equal to `other`, and `same` still maps to `shared`
    assert predict_lib._jitted_predict(first) is predict_lib._jitted_predict(other)
    assert predict_lib._jitted_predict(same) is shared
    for n in range(predict_lib._PREDICT_CACHE_SIZE):
        variant = mini.mini_config()
        variant.model.max_detections = 100 + n
        predict_lib._jitted_predict(variant)
    assert predict_lib._jitted_predict(mini.mini_config()) is not shared  # evicted
    assert len(predict_lib._PREDICT_CACHE) == predict_lib._PREDICT_CACHE_SIZE


def test_predict_returns_the_detection_contract(mini_config, variables, predict):
    clip = make_clip(np.random.default_rng(0), batch=2, frames=1)
    detections, state = predict(variables, init_state(mini_config, 2), frame_at(clip, 0))
    assert detections["boxes"].shape == (2, 50, 9)
    assert detections["scores"].shape == (2, 50)
    assert detections["labels"].shape == (2, 50) and detections["labels"].dtype == jnp.int32
    assert detections["valid"].dtype == jnp.bool_
    scores = np.asarray(detections["scores"])
    assert (np.diff(scores, axis=1) <= 0).all()  # top-K order
    assert ((np.asarray(detections["labels"]) >= 0) & (np.asarray(detections["labels"]) < 10)).all()
    assert bool(state.valid.all()) and state.bev.dtype == jnp.float32
    # Same as decoding frame_step's last decoder layer.
    outputs, _ = jax.jit(functools.partial(frame_step, config=mini_config))(
        variables, init_state(mini_config, 2), frame_at(clip, 0)
    )
    expected = decode_detections(outputs["cls_logits"][-1], outputs["box_code"][-1], 50)
    jax.tree.map(lambda a, b: np.testing.assert_allclose(a, b, atol=1e-5), detections, expected)


def test_predict_validates_before_tracing(mini_config, predict):
    frame = frame_at(make_clip(np.random.default_rng(1), batch=1, frames=1), 0)
    state = init_state(mini_config, 1)
    with pytest.raises(KeyError, match="lidar2img"):
        predict(None, state, {k: v for k, v in frame.items() if k != "lidar2img"})
    with pytest.raises(ValueError, match=r"frame\['images'\] must have shape \[1, 6, 32, 56, 3\]"):
        predict(None, state, {**frame, "images": frame["images"][:, :, :16]})
    with pytest.raises(ValueError, match=r"frame\['images'\] must be uint8"):
        predict(None, state, {**frame, "images": frame["images"].astype(np.float32)})
    with pytest.raises(ValueError, match=r"frame\['scene_id'\] must be an integer"):
        predict(None, state, {**frame, "scene_id": frame["scene_id"].astype(np.float32)})
    with pytest.raises(ValueError, match=r"frame\['can_bus'\] must have shape \[1, 18\]"):
        predict(None, state, {**frame, "can_bus": frame["can_bus"][:, :9]})
    with pytest.raises(ValueError, match=r"state.bev must have shape"):
        predict(None, init_state(mini_config, 2), frame)
    with pytest.raises(ValueError, match="batched"):
        predict(None, state, {**frame, "images": frame["images"][0]})
    with pytest.raises(ValueError, match=r"frame\['timestamp'\] must be a float"):
        predict(None, state, {**frame, "timestamp": np.array([1_700_000_000_000_000])})
    with pytest.raises(ValueError, match="seconds since the start of the stream"):
        predict(None, state, {**frame, "timestamp": np.array([1.7e9])})
    with pytest.raises(ValueError, match="must fit in int32"):
        predict(None, state, {**frame, "scene_id": np.array([2**32], np.int64)})
    with pytest.raises(ValueError, match="batch of 0"):
        predict(None, init_state(mini_config, 0), {k: v[:0] for k, v in frame.items()})
    for key in ("can_bus", "bev2global", "lidar2img", "timestamp"):
        broken = np.array(frame[key], copy=True)
        broken.reshape(-1)[0] = np.nan
        with pytest.raises(ValueError, match=rf"frame\['{key}'\] has non-finite values"):
            predict(None, state, {**frame, key: broken})
    blind = np.array(frame["lidar2img"], copy=True)
    blind[0, 4, :3, :3] = 0.0  # zero intrinsics of camera 4
    with pytest.raises(ValueError, match=r"frame\['lidar2img'\]\[0, 4\] cannot project"):
        predict(None, state, {**frame, "lidar2img": blind})


def test_a_non_finite_history_is_no_history(mini_config, variables, predict):
    """A state poisoned by NaN (say by an input upstream) must not spread: the frame runs
    as at a scene start, exactly."""
    clip = make_clip(np.random.default_rng(3), batch=1, frames=2)
    _, state = predict(variables, init_state(mini_config, 1), frame_at(clip, 0))
    poisoned = state.replace(bev=state.bev.at[0, 3, 1].set(jnp.nan))
    fresh = state.replace(valid=jnp.zeros_like(state.valid))
    from_poison, _ = predict(variables, poisoned, frame_at(clip, 1))
    from_nothing, _ = predict(variables, fresh, frame_at(clip, 1))
    assert np.all(np.isfinite(from_poison["boxes"]))
    jax.tree.map(np.testing.assert_array_equal, from_poison, from_nothing)


def test_predict_under_vmap_and_inside_scan(mini_config, variables, predict):
    rng = np.random.default_rng(2)
    clips = [make_clip(rng, batch=1, frames=2) for _ in range(2)]
    # Reference: each stream, frame by frame, through the plain API.
    expected = []
    for clip in clips:
        state = init_state(mini_config, 1)
        for t in range(2):
            detections, state = predict(variables, state, frame_at(clip, t))
        expected.append(detections)

    # Streams under vmap (leading stream axis), frames inside a caller's lax.scan.
    streams = jax.tree.map(lambda *xs: jnp.stack(xs), *[{**c} for c in clips])
    frames = jax.tree.map(lambda x: jnp.moveaxis(x, 2, 0), streams)  # [T, S, B, ...]
    states = jax.tree.map(lambda x: jnp.stack([x, x]), init_state(mini_config, 1))

    @jax.jit
    def run(frames, states):
        def body(states, frame):
            detections, states = jax.vmap(predict, in_axes=(None, 0, 0))(variables, states, frame)
            return states, detections

        _, detections = jax.lax.scan(body, states, frames)
        return jax.tree.map(lambda x: x[-1], detections)

    got = run({k: frames[k] for k in bevjax.model.FRAME_KEYS}, states)
    for s in range(2):
        for key in ("boxes", "scores", "labels", "valid"):
            np.testing.assert_allclose(
                got[key][s], expected[s][key], atol=1e-5, rtol=1e-5, err_msg=key
            )
    # Validation sees the per-example shapes under vmap too.
    with pytest.raises(ValueError, match="images"):
        bad = {**{k: frames[k][0] for k in bevjax.model.FRAME_KEYS}}
        bad["images"] = bad["images"][..., :16, :]
        jax.vmap(predict, in_axes=(None, 0, 0))(variables, states, bad)


@pytest.mark.parametrize(
    "overrides",
    [
        {},
        {"sca": "points"},
        {"sca": "global"},
        {"temporal": False},
        {"align_history": False},
        {"offsets_from": "query"},
        {"can_bus_mode": "reference"},
        {"sca_capacity": 0},
        {"dtype": "bfloat16"},
        {"fpn_levels": 2, "num_encoder_layers": 1},
    ],
    ids=lambda o: ",".join(f"{k}={v}" for k, v in o.items()) or "default",
)
def test_output_shapes_of_every_ablation_variant(overrides):
    config = mini.mini_config(**overrides)
    clip = make_clip(np.random.default_rng(3), batch=2, frames=3)
    with promotion_for(config):
        abstract = jax.eval_shape(lambda key: init_params(config, key), jax.random.key(0))
        outputs, state = jax.eval_shape(
            functools.partial(encode_clip, config=config, rng=jax.random.key(1)),
            abstract,
            clip,
            init_state(config, 2),
        )
    assert {x.dtype for x in jax.tree.leaves(abstract["params"])} == {np.dtype("float32")}
    assert outputs["cls_logits"].shape == (1, 2, 20, 10)
    assert outputs["box_code"].shape == (1, 2, 20, 10)
    assert outputs["cls_logits"].dtype == jnp.float32
    assert outputs["bev"].shape == (2, 100, 32) and state.bev.dtype == jnp.float32
    assert outputs["diagnostics"]["sca_overflow"].shape == (2,)


def test_bfloat16_compute_runs_and_stays_close(mini_config, variables):
    clip = make_clip(np.random.default_rng(4), batch=1, frames=1)
    bf16 = mini.mini_config(dtype="bfloat16")
    with promotion_for(bf16):
        out16, _ = jax.jit(functools.partial(frame_step, config=bf16))(
            variables, init_state(bf16, 1), frame_at(clip, 0)
        )
    out32, _ = jax.jit(functools.partial(frame_step, config=mini_config))(
        variables, init_state(mini_config, 1), frame_at(clip, 0)
    )
    assert out16["box_code"].dtype == jnp.float32
    assert np.isfinite(out16["box_code"]).all()
    # Centres in metres: bf16 compute moves them by far less than a BEV cell (10 m here).
    np.testing.assert_allclose(out16["box_code"][..., :2], out32["box_code"][..., :2], atol=1.0)


def test_decode_detections_by_hand():
    logits = jnp.full((1, 3, 10), -10.0)
    logits = logits.at[0, 2, 7].set(3.0).at[0, 0, 1].set(2.0).at[0, 1, 4].set(1.0)
    code = jnp.zeros((1, 3, 10)).at[..., 7].set(1.0)  # cos yaw = 1, sizes exp(0) = 1
    code = code.at[0, 2, :2].set(jnp.array([5.0, -3.0])).at[0, 0, 0].set(70.0)
    detections = decode_detections(logits, code, max_detections=4)
    np.testing.assert_array_equal(detections["labels"][0, :3], [7, 1, 4])
    np.testing.assert_allclose(detections["boxes"][0, 0, :3], [5.0, -3.0, 0.0])
    np.testing.assert_allclose(detections["boxes"][0, 0, 3:7], [1.0, 1.0, 1.0, 0.0])
    np.testing.assert_allclose(detections["scores"][0, 0], jax.nn.sigmoid(3.0), rtol=1e-6)
    # query 0 sits at x = 70 m, outside the post-center range
    np.testing.assert_array_equal(detections["valid"][0, :3], [True, False, True])


def test_decode_detections_turns_boxes_that_drive_backwards():
    """heading_from_motion_mps: a detection moving against its heading faces its velocity;
    0 (the paper's decode) keeps every yaw."""
    logits = jnp.full((1, 2, 10), -10.0).at[0, 0, 0].set(3.0).at[0, 1, 0].set(2.0)
    code = jnp.zeros((1, 2, 10)).at[..., 7].set(1.0)  # yaw 0 for both
    code = code.at[0, 0, 8].set(-4.0).at[0, 1, 8].set(4.0)  # query 0 drives backwards
    kept = decode_detections(logits, code, max_detections=2)
    turned = decode_detections(logits, code, max_detections=2, heading_from_motion_mps=0.5)
    np.testing.assert_allclose(kept["boxes"][0, :, 6], [0.0, 0.0])
    np.testing.assert_allclose(turned["boxes"][0, :, 6], [math.pi, 0.0], atol=1e-6)
    np.testing.assert_array_equal(turned["boxes"][..., :6], kept["boxes"][..., :6])


def test_relative_can_bus_matches_the_data_pipeline():
    """The in-graph CAN-bus slots (relative mode) equal what the data sources compute."""
    from bevjax.data.common import can_bus_vectors
    from bevjax.model import relative_can_bus

    rng = np.random.default_rng(5)
    frames = 6
    poses = np.zeros((frames, 4, 4))
    for t in range(frames):  # a car turning left while climbing a little, far from the origin
        yaw = 0.4 + 0.12 * t
        c, s = np.cos(yaw), np.sin(yaw)
        rotation = np.array([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]])
        poses[t] = np.eye(4)
        poses[t, :3, :3] = rotation
        poses[t, :3, 3] = [412.0 + 4.0 * t, -87.0 + 1.5 * t * t, 0.2 * t]
    timestamps = 0.5 * np.arange(frames)
    expected = can_bus_vectors(poses, timestamps, np.zeros(frames, np.int32))
    given = rng.normal(size=(frames - 1, 18)).astype(np.float32)
    got = relative_can_bus(
        jnp.asarray(given),
        jnp.asarray(poses[:-1], jnp.float32),
        jnp.asarray(poses[1:], jnp.float32),
        jnp.ones((frames - 1,), bool),
    )
    slots = np.r_[0:7, 16:18]
    np.testing.assert_allclose(got[:, slots], expected[1:, slots], atol=2e-4)
    np.testing.assert_array_equal(got[:, 7:16], given[:, 7:16])  # the rest passes through
    reset = relative_can_bus(
        jnp.asarray(given),
        jnp.asarray(poses[:-1], jnp.float32),
        jnp.asarray(poses[1:], jnp.float32),
        jnp.zeros((frames - 1,), bool),
    )
    assert float(jnp.abs(reset).max()) == 0.0  # zeros where the sequence restarts


def test_static_nano_builds_the_bev_only_velocity_branch():
    """nano reads the history in its velocity branch; the same config with temporal=False
    (a paper-table row's static model) validates and builds the BEV-only branch."""
    from bevjax import config as config_lib

    def heatmap_params(temporal):
        config = config_lib.synthetic_config("smoke")
        config.model.temporal = temporal
        config_lib.validate(config)
        abstract = jax.eval_shape(lambda key: init_params(config, key), jax.random.key(0))
        return set(abstract["params"]["heatmap"])

    temporal, static = heatmap_params(True), heatmap_params(False)
    assert {"motion_conv", "motion_key", "velocity"} <= temporal
    assert "velocity_conv" not in temporal
    assert {"velocity_conv", "velocity"} <= static
    assert not {"motion_conv", "motion_key"} & static


@pytest.mark.parametrize("from_displacement", [True, False])
def test_displacement_velocity_scales_with_the_time_between_frames(from_displacement):
    """frame_step hands the heatmap head the time since the history's frame: with
    `velocity_from_displacement` the dense velocity is a + b / gap (the measured motion
    over the gap, plus the branch's correction), so v(0.25) - v(0.5) = 2 (v(0.5) - v(1));
    without it the gap changes nothing."""
    from test_model import random_state

    config = mini.mini_config(
        heatmap_head=True,
        heatmap_velocity=True,
        velocity_from_history=True,
        velocity_correlation=True,
        velocity_from_displacement=from_displacement,
    )
    rng = np.random.default_rng(0)
    clip = make_clip(rng, 1, 1)
    variables = init_params(config, jax.random.key(3))
    base = random_state(config, rng, 1, clip=clip)
    step = jax.jit(lambda state: frame_step(variables, state, frame_at(clip, 0), config=config))
    velocity = {}
    for gap in (0.25, 0.5, 1.0):
        state = dataclasses.replace(base, timestamp=jnp.full((1,), -gap, jnp.float32))
        outputs, _ = step(state)
        assert bool(outputs["diagnostics"]["history_used"][0])
        velocity[gap] = np.asarray(outputs["bev_velocity"], np.float64)
    near, mid, far = velocity[0.25] - velocity[0.5], velocity[0.5], velocity[1.0]
    if from_displacement:
        assert np.abs(mid - far).max() > 1e-4  # the measured part is not zero
        np.testing.assert_allclose(near, 2 * (mid - far), atol=1e-4)
    else:
        np.testing.assert_array_equal(velocity[0.25], velocity[1.0])
