"""The paper's other view transformers (bevjax/nn/view_transforms.py): Lift-Splat's
frustum and pooling checked by hand and against a loop, VPN's MLP on one-hot inputs,
both encoders batch-independent with gradients to every parameter, config validation,
and one train step of the whole model with each."""

import math

import jax
import jax.numpy as jnp
import mini
import numpy as np
import optax
import pytest

from bevjax import config as config_lib
from bevjax import geometry, model, predict, train
from bevjax.nn import module_fields
from bevjax.nn import view_transforms as vt
from bevjax.poses import nuscenes_like_rig

RANGE = (-16.0, -16.0, -5.0, 16.0, 16.0, 3.0)  # 8 x 8 cells of 4 m, one 8 m pillar
GRID = (8, 8)


def forward_camera():
    """lidar2img [1, 1, 4, 4] (B, N) of a camera at (0.5, 0, 0) in the BEV frame looking
    along +x (camera x = -y, camera y = -z, camera z = x - 0.5), pinhole f = 24,
    principal point (24, 15). Off the grid's cell boundaries at the bins' depths."""
    bev2cam = np.array(
        [[0.0, -1.0, 0.0, 0.0], [0.0, 0.0, -1.0, 0.0], [1.0, 0.0, 0.0, -0.5], [0, 0, 0, 1.0]]
    )
    k4 = np.eye(4)
    k4[:3, :3] = [[24.0, 0.0, 24.0], [0.0, 24.0, 15.0], [0.0, 0.0, 1.0]]
    return (k4 @ bev2cam)[None, None].astype(np.float32)


def test_lss_depth_bins_are_the_official_ones():
    depths = vt.depth_values()
    assert len(depths) == 41 and depths[0] == 4.0 and depths[-1] == 44.0
    np.testing.assert_array_equal(np.diff(depths), 1.0)


def test_frustum_points_project_back_to_their_pixel_centres():
    """inv(lidar2img) round trip on the nuScenes-like rig: each frustum point projects to
    its feature pixel's centre ((j + 0.5) / w, (i + 0.5) / h) at its depth."""
    rig = nuscenes_like_rig(64 / 1600)
    image_hw, feature_hw = (32, 64), (4, 8)
    depths = np.array([4.0, 17.0, 44.0])
    lidar2img = jnp.asarray(rig["ego2img"], jnp.float32)
    points = vt.frustum_points(lidar2img, feature_hw, image_hw, depths)  # [6, 4, 8, 3, 3]
    assert points.shape == (6, 4, 8, 3, 3)
    for cam in (0, 3):
        uv, valid = geometry.project_to_cameras(
            points[cam].reshape(-1, 3), lidar2img[cam : cam + 1], image_hw
        )
        expected_u = np.broadcast_to(((np.arange(8) + 0.5) / 8)[None, :, None], (4, 8, 3))
        expected_v = np.broadcast_to(((np.arange(4) + 0.5) / 4)[:, None, None], (4, 8, 3))
        np.testing.assert_allclose(uv[0, :, 0], expected_u.reshape(-1), atol=1e-5)
        np.testing.assert_allclose(uv[0, :, 1], expected_v.reshape(-1), atol=1e-5)
        assert bool(np.all(valid))
        cam_z = np.einsum(
            "j,pj->p", rig["ego2img"][cam, 2, :3], np.asarray(points[cam]).reshape(-1, 3)
        )
        cam_z = cam_z + rig["ego2img"][cam, 2, 3]
        np.testing.assert_allclose(cam_z, np.tile(depths, 32), rtol=1e-5)


def test_lift_splat_one_pixel_one_depth_bin_lands_in_the_hand_computed_cell(rng):
    """`forward_camera`, a 32x48 image with a 4x6 feature map (stride 8). Feature pixel
    (row 1, col 4) has its centre at u = 4.5 * 8 = 36, v = 1.5 * 8 = 12; depth bin 6 is
    d = 10 m. Camera point: x = (36 - 24) / 24 * 10 = 5, y = (12 - 15) / 24 * 10 = -1.25,
    z = 10; BEV point (x, y, z) = (10.5, -5, 1.25). On the 8 x 8 grid of 4 m over
    [-16, 16]: col = trunc(26.5 / 4) = 6, row = trunc(11 / 4) = 2, z in [-5, 3): cell
    2 * 8 + 6 = 22 gets exactly that pixel's context, all else 0."""
    depth = np.zeros((1, 1, 4, 6, 41), np.float32)
    depth[0, 0, 1, 4, 6] = 1.0
    context = rng.normal(size=(1, 1, 4, 6, 5)).astype(np.float32)  # context everywhere
    bev, in_grid = vt.lift_splat(depth, context, forward_camera(), (32, 48), GRID, RANGE)
    expected = np.zeros((1, 64, 5), np.float32)
    expected[0, 22] = context[0, 0, 1, 4]
    np.testing.assert_array_equal(np.asarray(bev), expected)
    assert bev.dtype == jnp.float32
    # Bin 30 (34 m) puts the point at x = 34, beyond the grid: dropped, nothing anywhere.
    depth = np.zeros_like(depth)
    depth[0, 0, 1, 4, 30] = 1.0
    bev, _ = vt.lift_splat(depth, context, forward_camera(), (32, 48), GRID, RANGE)
    np.testing.assert_array_equal(np.asarray(bev), 0.0)
    # Points in the grid: x = d + 0.5 < 16 m (depths 4..15; |y| <= 20 d / 24 stays inside)
    # and z = -(v - 15) d / 24 in (-13, 3) (truncation keeps up to one pillar below):
    # feature row 0 (v = 4, z = 11 d / 24) only d = 4, 5, 6; rows 1-3 (v = 12, 20, 28:
    # z = d / 8, -5 d / 24, -13 d / 24) all 12 depths; 6 columns each.
    assert int(in_grid[0]) == 6 * (3 + 12 + 12 + 12)


def test_splat_truncates_toward_zero_and_drops_points_outside():
    """Cell = trunc((coordinate - lower bound) / cell size), as the official Lift-Splat:
    up to one cell below a lower bound still lands in the first cell."""
    points = np.array(
        [
            [-17.5, 0.1, 0.0],  # col trunc(-0.375) = 0, row trunc(4.025) = 4 -> cell 32
            [-21.0, 0.1, 0.0],  # col trunc(-1.25) = -1: dropped
            [16.0, 0.1, 0.0],  # col 8: dropped (the upper bound is exclusive)
            [0.1, 0.1, 3.0],  # z bin trunc(8 / 8) = 1: dropped
            [0.1, 0.1, -12.0],  # z bin trunc(-7 / 8) = 0: kept, col 4, row 4 -> cell 36
            [0.1, 0.1, -13.5],  # z bin trunc(-8.5 / 8) = -1: dropped
            [15.9, -15.9, 0.0],  # col trunc(7.975) = 7, row trunc(0.025) = 0 -> cell 7
            [1.0, 1.0, 0.0],  # col trunc(4.25) = 4, row 4 -> cell 36 too (summed)
            [np.nan, 0.0, 0.0],  # non-finite: dropped
        ],
        np.float32,
    )
    values = (2.0 ** np.arange(len(points), dtype=np.float32))[:, None]  # [P, 1]
    bev, kept = vt.splat(values[None], points[None], GRID, RANGE)
    expected = np.zeros((64,), np.float32)
    expected[32], expected[36], expected[7] = 1.0, 16.0 + 128.0, 64.0
    np.testing.assert_array_equal(np.asarray(bev)[0, :, 0], expected)
    np.testing.assert_array_equal(
        np.asarray(kept)[0], [True, False, False, False, True, False, True, True, False]
    )


def test_splat_matches_a_loop_over_points_per_example(rng):
    batch, num_points, channels = 2, 300, 3
    points = rng.uniform(-22, 22, (batch, num_points, 3)).astype(np.float32)
    points[..., 2] = rng.uniform(-15, 6, (batch, num_points))
    values = rng.normal(size=(batch, num_points, channels)).astype(np.float32)
    bev, _ = vt.splat(values, points, GRID, RANGE)
    expected = np.zeros((batch, 64, channels))
    for b in range(batch):
        for p in range(num_points):
            x, y, z = points[b, p].astype(np.float64)
            col, row = math.trunc((x + 16) / 4), math.trunc((y + 16) / 4)
            level = math.trunc((z + 5) / 8)
            if 0 <= col < 8 and 0 <= row < 8 and level == 0:
                expected[b, row * 8 + col] += values[b, p]
    np.testing.assert_allclose(np.asarray(bev), expected, rtol=1e-5, atol=1e-5)
    assert np.abs(expected).sum() > 0


def test_vpn_one_hot_input_is_its_weight_row_through_the_mlp():
    """A one-hot feature (camera n, pixel s, channel c) gives channel c the row W1_n[s]
    through the camera's MLP, relu(relu(W1_n[s] + b1_n) W2_n + b2_n), plus what the zero
    input gives (relu(relu(b1_m) W2_m + b2_m)) for every other camera and channel."""
    module = vt.VPNViewTransform(bev_hw=(2, 2), num_cams=2)
    features = np.zeros((1, 2, 2, 3, 3), np.float32)  # B, N, h, w, C: 6 pixels, 4 cells
    params = module.init(jax.random.key(0), features)["params"]
    w1, b1 = np.asarray(params["fc1_kernel"]), np.asarray(params["fc1_bias"])
    w2, b2 = np.asarray(params["fc2_kernel"]), np.asarray(params["fc2_bias"])
    assert w1.shape == (2, 6, 4) and w2.shape == (2, 4, 4)
    n, s, c = 1, 4, 2  # pixel 4 = row 1, col 1 of the 2x3 map
    features[0, n, 1, 1, c] = 1.0

    def relu(x):
        return np.maximum(x, 0.0)

    expected = np.zeros((4, 3))
    for channel in range(3):
        for m in range(2):
            row = w1[m, s] if (m, channel) == (n, c) else np.zeros(4)
            expected[:, channel] += relu(relu(row + b1[m]) @ w2[m] + b2[m])
    out = module.apply({"params": params}, features)
    np.testing.assert_allclose(np.asarray(out)[0], expected, rtol=1e-5, atol=1e-6)
    # With zero biases only channel c moves, by exactly relu(relu(W1_n[s]) W2_n).
    no_bias = {**params, "fc1_bias": jnp.zeros_like(b1), "fc2_bias": jnp.zeros_like(b2)}
    out = np.asarray(module.apply({"params": no_bias}, features))[0]
    np.testing.assert_allclose(out[:, c], relu(relu(w1[n, s]) @ w2[n]), rtol=1e-5, atol=1e-6)
    np.testing.assert_array_equal(np.delete(out, c, axis=1), 0.0)


ENCODER_FIELDS = dict(bev_hw=(6, 6), embed_dims=16, num_cams=6)


def _encoder(name):
    if name == "lss":
        return vt.LiftSplatEncoder(
            **ENCODER_FIELDS,
            image_hw=(32, 64),
            pc_range=(-30, -30, -5, 30, 30, 3),
            lss_extra_convs=1,
        )
    return vt.VPNEncoder(**ENCODER_FIELDS)


@pytest.mark.parametrize("name", ["lss", "vpn"])
def test_encoder_shapes_and_batch_independence(name, rng):
    """bev [B, H*W, C]; changing one example (its features and its rig) changes only its
    own BEV, swapping the examples swaps the BEVs (one compiled forward for all three),
    and every encoder parameter gets a gradient."""
    module = _encoder(name)
    rig = nuscenes_like_rig(64 / 1600)["ego2img"]
    turned = rig.copy()
    turned[:, :, 0:2] = rig[:, :, [1, 0]] * np.array([-1.0, 1.0])  # the rig yawed 90 deg
    lidar2img = np.stack([rig, turned]).astype(np.float32)
    features = rng.normal(size=(2, 6, 4, 8, 16)).astype(np.float32)
    ignored = (jnp.zeros((2, 18)), jnp.zeros((2, 36, 16)), jnp.zeros((2,), bool))
    params = jax.jit(module.init)(jax.random.key(0), [features], lidar2img, *ignored)["params"]
    forward = jax.jit(lambda f, l2i: module.apply({"params": params}, [f], l2i, *ignored))
    bev, diagnostics = forward(features, lidar2img)
    assert bev.shape == (2, 36, 16) and bev.dtype == jnp.float32
    assert set(diagnostics) >= {"sca_overflow", "sca_hit_pairs"}
    assert float(jnp.abs(bev[0] - bev[1]).max()) > 1e-3
    if name == "lss":
        assert bool(np.all(np.asarray(diagnostics["lss_points_in_grid"]) > 0))
    changed_features, changed_rigs = features.copy(), lidar2img.copy()
    changed_features[1] = rng.normal(size=features.shape[1:])
    changed_rigs[1] = rig
    changed, _ = forward(changed_features, changed_rigs)
    np.testing.assert_allclose(np.asarray(changed[0]), np.asarray(bev[0]), rtol=1e-5, atol=1e-5)
    assert float(jnp.abs(changed[1] - bev[1]).max()) > 1e-3
    swapped, _ = forward(features[::-1], lidar2img[::-1])
    np.testing.assert_allclose(np.asarray(swapped), np.asarray(bev)[::-1], rtol=1e-5, atol=1e-5)
    # Gradient flow at the encoder: every parameter of it moves the BEV.
    target = jnp.asarray(rng.normal(size=bev.shape), jnp.float32)

    def loss(p):
        out, _ = module.apply({"params": p}, [features], lidar2img, *ignored)
        return jnp.sum(out * target)

    grads = jax.jit(jax.grad(loss))(params)
    for path, g in jax.tree_util.tree_leaves_with_path(grads):
        assert float(jnp.abs(g).max()) > 0, jax.tree_util.keystr(path)


def test_encoders_take_their_fields_from_the_model_by_name():
    parent = set(module_fields(model.BEVFormer))
    for cls in vt.VIEW_TRANSFORMS.values():
        assert set(module_fields(cls)) <= parent, cls.__name__


def test_config_validates_the_encoder():
    def config(**fields):
        c = config_lib.get_config("nano")
        c.model.update(fields)
        return c

    config_lib.validate(config(encoder="lss", temporal=False, lss_extra_convs=2))
    config_lib.validate(config(encoder="vpn", temporal=False))
    with pytest.raises(ValueError, match=r"model.encoder must be one of .*'lift_splat'"):
        config_lib.validate(config(encoder="lift_splat"))
    with pytest.raises(ValueError, match="model.encoder='lss' is a static model.*temporal=False"):
        config_lib.validate(config(encoder="lss"))
    with pytest.raises(ValueError, match="one feature level.*fpn_levels=1"):
        config_lib.validate(config(encoder="vpn", temporal=False, fpn_levels=4))
    with pytest.raises(ValueError, match=r"bev_hw=\(200, 200\).*at most 10000 cells"):
        config_lib.validate(config(encoder="vpn", temporal=False, bev_hw=(200, 200)))
    with pytest.raises(ValueError, match="lss_extra_convs must be an integer >= 0"):
        config_lib.validate(config(encoder="lss", temporal=False, lss_extra_convs=-1))


# The whole model once, with Lift-Splat (the encoder with geometry); VPN goes through the
# same branch of BEVFormer.setup, and its gradients are checked at the encoder above
# (each whole-model compile costs ~40 s of the suite).
@pytest.mark.parametrize("name", ["lss"])
def test_one_train_step_of_the_model_with_each_encoder(name, rng):
    """The same detection head, losses and train step behind the encoder: a finite loss,
    a gradient on every parameter of the encoder (the optimiser chain's first link keeps
    the gradients as its state), and the parameters move."""
    batch = 2
    config = mini.mini_config(
        encoder=name,
        temporal=False,
        lss_extra_convs=1,
        image_hw=(32, 64),
        cnn_widths=(8,),  # the stem conv alone, stride 2: 16x32 features
        embed_dims=16,
        ffn_dims=32,
        bev_hw=(6, 6),
        num_queries=12,
        sca_capacity=0,
        seg_head=False,  # the heads read the BEV alike whatever made it; compiles 2x faster
    )
    config.train.batch_size, config.train.warmup_steps = batch, 1
    config.parallel.num_devices = 1
    variables = predict.init_params(config, 0)
    record_gradients = optax.GradientTransformation(
        init=lambda params: jax.tree.map(jnp.zeros_like, params),
        update=lambda updates, state, params=None: (updates, updates),
    )
    tx = optax.chain(
        record_gradients, train.make_optimizer(config, model.param_labels(variables["params"]))
    )
    rig = nuscenes_like_rig(64 / 1600)["ego2img"]
    boxes = np.zeros((batch, 1, 4, 9), np.float32)
    boxes[:, :, :2, 0:2] = rng.uniform(-30, 30, (batch, 1, 2, 2))
    boxes[:, :, :2, 3:6] = 2.0
    labels = np.full((batch, 1, 4), -1, np.int32)
    labels[:, :, :2] = 0
    clips = {
        "images": rng.integers(0, 255, (batch, 1, 6, 32, 64, 3), dtype=np.uint8),
        "lidar2img": np.broadcast_to(rig, (batch, 1, 6, 4, 4)).astype(np.float32),
        "bev2global": np.broadcast_to(np.eye(4), (batch, 1, 4, 4)).astype(np.float32),
        "can_bus": np.zeros((batch, 1, 18), np.float32),
        "timestamp": np.zeros((batch, 1)),
        "scene_id": np.arange(batch, dtype=np.int32)[:, None],
        "gt_boxes": boxes,
        "gt_labels": labels,
    }
    mesh = train.make_mesh(config)
    step = train.make_train_step(config, tx, mesh)
    state = train.create_train_state(variables, tx, jax.random.key_data(jax.random.key(1)))
    before = jax.tree.map(np.asarray, state.params["encoder"])
    state, metrics = step(
        train.place_state(state, mesh, "jit"), train.shard_batch(clips, mesh, "jit")
    )
    assert np.isfinite(float(metrics["loss"])) and float(metrics["loss_cls"]) > 0
    assert bool(metrics["finite"])
    gradients = state.opt_state[0]["encoder"]
    for path, g in jax.tree_util.tree_leaves_with_path(gradients):
        assert float(jnp.abs(g).max()) > 0, f"no gradient at encoder{jax.tree_util.keystr(path)}"
    moved = jax.tree.map(
        lambda a, b: float(np.abs(np.asarray(a) - b).max()), state.params["encoder"], before
    )
    assert min(jax.tree.leaves(moved)) > 0, moved
