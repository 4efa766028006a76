"""The train step of the real BEVFormer (nano, shrunk) under every parallel mode.

One step on a global batch of 8 clips gives the same loss and updated parameters (1e-5
relative) on one device, jit-sharded over 8 fake CPU devices and pmap over 8, with
dropout and GridMask on: each example's masks come from its own key
(`train.example_keys`), not from the device it lands on. The one-device step also runs
three steps under jax_debug_nans (with the suite's strict dtype promotion).
"""

import jax
import jax.numpy as jnp
import mini
import numpy as np
import optax
import pytest

from bevjax import model, predict, train
from bevjax.poses import nuscenes_like_rig

BATCH, FRAMES, MAX_GT = 8, 2, 5


def tiny_nano_config():
    """The mini config shrunk further so that three compilations stay fast; dropout and
    GridMask on (the per-example keys must make them layout-independent)."""
    config = mini.mini_config(
        image_hw=(32, 64),
        cnn_widths=(8, 8, 16, 16),
        embed_dims=16,
        ffn_dims=32,
        bev_hw=(6, 6),
        num_encoder_layers=1,
        num_queries=12,
        max_detections=300,  # nano's (decoding is not part of the train step)
        sca_capacity=0,
        dropout=0.1,
        grid_mask_prob=0.7,
        heatmap_head=True,  # its losses are normalised over the global batch too
        heatmap_velocity=True,
        velocity_from_history=True,  # with the correlation volume and its matching loss,
        velocity_correlation=True,  # normalised over the global batch as well
        heatmap_box=True,
        seg_head=True,  # its loss is a mean over the global batch
        seg_layers=1,
    )
    config.train.batch_size = BATCH
    config.train.loss.motion_match_weight = 1.0
    config.train.warmup_steps = 2
    config.train.steps = 10
    return config


def random_clips(config, rng):
    """Clips [B, T, ...] in the frame contract: a moving ego on the nuScenes-like rig
    (scaled to the model's image size), random images and boxes."""
    height, width = config.model.image_hw
    rig = nuscenes_like_rig(width / 1600)
    bev2global = np.broadcast_to(np.eye(4), (BATCH, FRAMES, 4, 4)).copy()
    bev2global[..., 0, 3] = np.arange(FRAMES)[None, :] * 3.0
    boxes = np.zeros((BATCH, FRAMES, MAX_GT, 9), np.float32)
    labels = np.full((BATCH, FRAMES, MAX_GT), -1, np.int32)
    for b in range(BATCH):
        n = 1 + b % MAX_GT
        boxes[b, :, :n, 0:2] = rng.uniform(-30, 30, (n, 2))
        boxes[b, :, :n, 2] = rng.uniform(-1, 1, n)
        boxes[b, :, :n, 3:6] = rng.uniform(0.5, 4, (n, 3))
        boxes[b, :, :n, 6] = rng.uniform(-3, 3, n)
        boxes[b, :, :n, 7:9] = rng.uniform(-5, 5, (n, 2))
        labels[b, :, :n] = rng.integers(0, 10, n)
    return {
        "images": rng.integers(0, 255, (BATCH, FRAMES, 6, height, width, 3), dtype=np.uint8),
        "lidar2img": np.broadcast_to(rig["ego2img"], (BATCH, FRAMES, 6, 4, 4)).copy(),
        "bev2global": bev2global,
        "can_bus": np.zeros((BATCH, FRAMES, 18), np.float32),
        "timestamp": np.broadcast_to(np.arange(FRAMES) * 0.5, (BATCH, FRAMES)).copy(),
        "scene_id": np.broadcast_to(np.arange(BATCH)[:, None], (BATCH, FRAMES)).astype(np.int32),
        "gt_boxes": boxes,
        "gt_labels": labels,
        "gt_seg": rng.integers(0, 2, (BATCH, FRAMES, 5, *config.model.bev_hw), dtype=np.uint8),
    }


def _record_gradients() -> optax.GradientTransformation:
    """An identity transformation whose state is the last gradients it saw."""
    return optax.GradientTransformation(
        init=lambda params: jax.tree.map(jnp.zeros_like, params),
        update=lambda updates, state, params=None: (updates, updates),
    )


def _three_steps_under_debug_nans(step, variables, tx, host_batch):
    """Three steps of the compiled one-device step with jax_debug_nans on (and, as in the
    whole suite, strict dtype promotion): no NaN in anything the step returns, and the
    loss stays finite while the parameters move."""
    state = train.create_train_state(variables, tx, jax.random.key_data(jax.random.key(3)))
    batch = {k: jnp.asarray(v) for k, v in train.device_batch(host_batch).items()}
    with jax.debug_nans(True):
        for _ in range(3):
            state, metrics = step(state, batch)
            assert bool(metrics["finite"]) and np.isfinite(float(metrics["loss"]))
    assert int(state.step) == 3 and int(state.nonfinite_total) == 0


def test_one_device_jit8_pmap8_same_step_real_model(num_fake_devices):
    """Same loss, gradients and updated parameters under the three modes.

    Parameters are compared (1e-5 relative) wherever the gradient is not numerically
    zero. Where it is analytically zero (e.g. the key bias of softmax attention, which
    shifts every logit equally) the gradient is rounding noise whose value depends on the
    summation order, and Adam's first step, lr * g / (|g| + eps), turns any noise into a
    full step of arbitrary sign; there the gradients agree to the absolute noise level.
    """
    config = tiny_nano_config()
    variables = jax.tree.map(np.asarray, dict(predict.init_params(config, 0)))
    # The gradients come back as the first optimiser state of the chain (the update is
    # then the real optimiser's): no test-only output of the train step is needed.
    tx = optax.chain(
        _record_gradients(), train.make_optimizer(config, model.param_labels(variables["params"]))
    )
    host_batch = random_clips(config, np.random.default_rng(0))
    results = {}

    def run(step, mesh, mode, seed):
        state = train.create_train_state(variables, tx, jax.random.key_data(jax.random.key(seed)))
        state, metrics = step(
            train.place_state(state, mesh, mode), train.shard_batch(host_batch, mesh, mode)
        )
        return jax.tree.map(
            np.asarray,
            train.unreplicate((state.params, state.opt_state[0], metrics["loss"]), mode),
        )

    for name, mode, devices in (("one", "jit", 1), ("jit8", "jit", 8), ("pmap8", "pmap", 8)):
        run_config = config.copy_and_resolve_references()
        run_config.parallel.mode, run_config.parallel.num_devices = mode, devices
        mesh = train.make_mesh(run_config)
        step = train.make_train_step(run_config, tx, mesh)
        results[name] = run(step, mesh, mode, seed=1)
        if name == "one":  # the randomness is real: another key, another loss
            other_seed_loss = run(step, mesh, mode, seed=2)[2]
            _three_steps_under_debug_nans(step, variables, tx, host_batch)
    params_1, grads_1, loss_1 = results["one"]
    assert np.isfinite(loss_1) and loss_1 > 0
    assert abs(other_seed_loss - loss_1) > 1e-4 * abs(loss_1)
    moved = jax.tree.map(lambda a, b: float(np.abs(a - b).max()), params_1, variables["params"])
    assert max(jax.tree.leaves(moved)) > 0
    grad_scale = max(float(np.abs(g).max()) for g in jax.tree.leaves(grads_1))
    noise = 1e-6 * grad_scale
    flat_1 = jax.tree_util.tree_leaves_with_path(params_1)
    for name in ("jit8", "pmap8"):
        params, grads, loss = results[name]
        np.testing.assert_allclose(loss, loss_1, rtol=1e-5, err_msg=name)
        for (path, p_1), g_1, p, g in zip(
            flat_1,
            jax.tree.leaves(grads_1),
            jax.tree.leaves(params),
            jax.tree.leaves(grads),
            strict=True,
        ):
            where = f"{name} {jax.tree_util.keystr(path)}"
            np.testing.assert_allclose(g, g_1, rtol=1e-4, atol=noise, err_msg=where)
            real = np.abs(g_1) > 100 * noise
            np.testing.assert_allclose(p[real], p_1[real], rtol=1e-5, atol=1e-9, err_msg=where)
    num_real = sum(int((np.abs(g) > 100 * noise).sum()) for g in jax.tree.leaves(grads_1))
    assert num_real > 0.5 * sum(g.size for g in jax.tree.leaves(grads_1))


if __name__ == "__main__":
    pytest.main([__file__, "-q"])
