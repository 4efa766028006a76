"""Train step, optimiser, non-finite handling and checkpoints, on a tiny stand-in detector.

The stand-in (defined here, test-only) has the output contract of `bevjax.model`
(`cls_logits [L, B, Q, C]`, `box_code [L, B, Q, 10]`) and all three parameter groups, so
the machinery is tested fast and independently of the real model; the parity of the
parallel modes on the real nano model is in tests/test_train_model.py.
"""

import os

import flax.linen as nn
import jax
import jax.numpy as jnp
import numpy as np
import pytest

from bevjax import checkpoint, train
from bevjax.config import get_config

LAYERS, QUERIES, CLASSES, MAX_GT, FRAMES = 2, 8, 10, 4, 2


class _StandInDetector(nn.Module):
    """Test-only: pooled image colour + CAN bus -> per-query logits and box codes."""

    @nn.compact
    def __call__(self, images, can_bus):  # images [B, N, H, W, 3] uint8, can_bus [B, 18]
        pooled = images.astype(jnp.float32).mean((1, 2, 3)) / 255.0  # [B, 3]
        features = jnp.concatenate([pooled, can_bus], -1)
        features = nn.Dense(4, name="stem")(features)  # 'frozen'
        features = nn.relu(nn.Dense(16, name="backbone")(features))
        scale = self.variable("batch_stats", "scale", jnp.ones, (16,))
        features = features * scale.value[None, :]
        cls = nn.Dense(LAYERS * QUERIES * CLASSES, name="cls_head")(features)
        box = nn.Dense(LAYERS * QUERIES * 10, name="box_head")(features)
        batch = images.shape[0]
        cls = cls.reshape(batch, LAYERS, QUERIES, CLASSES).transpose(1, 0, 2, 3)
        box = box.reshape(batch, LAYERS, QUERIES, 10).transpose(1, 0, 2, 3)
        return cls, box


def _stand_in_labels(params):
    groups = {"stem": "frozen", "backbone": "backbone", "cls_head": "head", "box_head": "head"}
    return {name: jax.tree.map(lambda _, g=groups[name]: g, sub) for name, sub in params.items()}


def _stand_in_forward(variables, clip, rng, *, train=True):
    """History frames forward-only, the last frame with gradient (as encode_clip)."""
    del rng, train
    model = _StandInDetector()
    for t in range(clip["images"].shape[1] - 1):
        jax.lax.stop_gradient(model.apply(variables, clip["images"][:, t], clip["can_bus"][:, t]))
    cls, box = model.apply(variables, clip["images"][:, -1], clip["can_bus"][:, -1])
    return {"cls_logits": cls, "box_code": box}


def _clip_batch(rng, batch):
    boxes = np.zeros((batch, FRAMES, MAX_GT, 9), np.float32)
    labels = np.full((batch, FRAMES, MAX_GT), -1, np.int32)
    for b in range(batch):
        n = b % (MAX_GT + 1)
        boxes[b, :, :n, 0:3] = rng.uniform(-20, 20, (n, 3))
        boxes[b, :, :n, 3:6] = rng.uniform(0.5, 4, (n, 3))
        boxes[b, :, :n, 6] = rng.uniform(-3, 3, n)
        boxes[b, :, :n, 7:9] = rng.uniform(-5, 5, (n, 2))
        labels[b, :, :n] = rng.integers(0, CLASSES, n)
    return {
        "images": rng.integers(0, 255, (batch, FRAMES, 2, 8, 8, 3), dtype=np.uint8),
        "can_bus": rng.normal(size=(batch, FRAMES, 18)).astype(np.float32),
        "bev2global": np.broadcast_to(np.eye(4), (batch, FRAMES, 4, 4)).copy(),  # float64
        "gt_boxes": boxes,
        "gt_labels": labels,
        "sample_token": np.array([["tok"] * FRAMES] * batch),  # host-only, dropped
    }


@pytest.fixture(scope="module")
def config():
    config = get_config("nano")
    config.train.steps = 100
    config.train.warmup_steps = 10
    config.train.batch_size = 8
    config.train.max_nonfinite_in_a_row = 2
    return config


@pytest.fixture(scope="module")
def setup(config):
    model = _StandInDetector()
    variables = model.init(
        jax.random.key(0), jnp.zeros((1, 2, 8, 8, 3), jnp.uint8), jnp.zeros((1, 18))
    )
    variables = jax.tree.map(np.asarray, dict(variables))
    tx = train.make_optimizer(config, _stand_in_labels(variables["params"]))

    def make_state():
        return train.create_train_state(variables, tx, jax.random.key_data(jax.random.key(1)))

    return tx, make_state


def _host(tree):
    return jax.tree.map(np.asarray, tree)


# ------------------------------------------------------------------------- schedule
def test_learning_rate_schedule_hand_computed(config):
    schedule = train.learning_rate_schedule(config)
    lr, total, warmup = 2e-4, 100, 10

    def cosine(step):
        return lr * 1e-3 + (lr - lr * 1e-3) * 0.5 * (1 + np.cos(np.pi * step / total))

    np.testing.assert_allclose(float(schedule(0)), lr / 3, rtol=1e-6)
    np.testing.assert_allclose(float(schedule(5)), cosine(5) * (1 - 0.5 * (2 / 3)), rtol=1e-5)
    np.testing.assert_allclose(float(schedule(warmup)), cosine(warmup), rtol=1e-6)
    np.testing.assert_allclose(float(schedule(total)), lr * 1e-3, rtol=1e-5)
    np.testing.assert_allclose(
        float(train.learning_rate_schedule(config, 0.1)(50)), 0.1 * cosine(50), rtol=1e-5
    )


# ----------------------------------------------------------------------- optimiser
def test_param_groups_frozen_backbone_head(config, setup):
    """Frozen parameters never move; Adam's first step moves a parameter by about its
    group's learning rate, so the backbone moves 0.1x the head."""
    tx, make_state = setup
    config_1 = config.copy_and_resolve_references()
    config_1.parallel.num_devices = 1
    mesh = train.make_mesh(config_1)
    step = train.make_train_step(config_1, tx, mesh, forward=_stand_in_forward)
    state = make_state()
    before = _host(state.params)
    batch = train.shard_batch(_clip_batch(np.random.default_rng(0), 8), mesh, "jit")
    state, metrics = step(train.place_state(state, mesh, "jit"), batch)
    after = _host(state.params)
    delta = jax.tree.map(lambda a, b: np.abs(a - b).max(), after, before)
    lr0 = 2e-4 / 3
    assert delta["stem"]["kernel"] == 0 and delta["stem"]["bias"] == 0
    assert 0.5 * lr0 < delta["cls_head"]["kernel"] < 1.5 * lr0
    assert 0.05 * lr0 < delta["backbone"]["kernel"] < 0.15 * lr0
    np.testing.assert_allclose(float(metrics["lr"]), lr0, rtol=1e-5)
    assert int(state.step) == 1 and bool(metrics["finite"])


def test_unknown_param_label_raises(config):
    with pytest.raises(ValueError, match="unknown groups"):
        train.make_optimizer(config, {"w": "encoder"})


# ----------------------------------------------------------------------- parallelism
def test_one_device_jit8_pmap8_same_step(config, setup, num_fake_devices):
    """One step on a global batch of 8 clips: same loss and parameters (1e-5) on one
    device, jit-sharded over 8 devices and pmap over 8 devices."""
    tx, make_state = setup
    host_batch = _clip_batch(np.random.default_rng(1), 8)
    results = {}
    for name, mode, devices in (("one", "jit", 1), ("jit8", "jit", 8), ("pmap8", "pmap", 8)):
        run_config = config.copy_and_resolve_references()
        run_config.parallel.mode, run_config.parallel.num_devices = mode, devices
        mesh = train.make_mesh(run_config)
        step = train.make_train_step(run_config, tx, mesh, forward=_stand_in_forward)
        state = train.place_state(make_state(), mesh, mode)
        state, metrics = step(state, train.shard_batch(host_batch, mesh, mode))
        results[name] = _host(train.unreplicate((state.params, metrics["loss"]), mode))
    params_1, loss_1 = results["one"]
    for name in ("jit8", "pmap8"):
        params, loss = results[name]
        np.testing.assert_allclose(loss, loss_1, rtol=1e-5, err_msg=name)
        jax.tree.map(
            lambda a, b: np.testing.assert_allclose(a, b, rtol=1e-5, atol=1e-9), params, params_1
        )
    assert np.isfinite(loss_1) and loss_1 > 0


# ------------------------------------------------------------------------ non-finite
def test_nonfinite_update_is_skipped_counted_and_stops(config, setup):
    tx, make_state = setup
    config_1 = config.copy_and_resolve_references()
    config_1.parallel.num_devices = 1
    mesh = train.make_mesh(config_1)
    step = train.make_train_step(config_1, tx, mesh, forward=_stand_in_forward)
    state = train.place_state(make_state(), mesh, "jit")
    good = _clip_batch(np.random.default_rng(2), 8)
    poisoned = dict(good, can_bus=np.full_like(good["can_bus"], np.nan))

    state, metrics = step(state, train.shard_batch(good, mesh, "jit"))
    good_params, good_opt = _host(state.params), _host(state.opt_state)
    train.check_nonfinite(_host(metrics), config_1, 1)  # fine

    state, metrics = step(state, train.shard_batch(poisoned, mesh, "jit"))
    assert not bool(metrics["finite"]) and int(state.nonfinite_in_a_row) == 1
    jax.tree.map(np.testing.assert_array_equal, _host(state.params), good_params)
    jax.tree.map(np.testing.assert_array_equal, _host(state.opt_state), good_opt)
    train.check_nonfinite(_host(metrics), config_1, 2)  # one in a row: still fine

    state, metrics = step(state, train.shard_batch(poisoned, mesh, "jit"))
    assert int(state.nonfinite_total) == 2 and int(state.step) == 3
    with pytest.raises(train.NonFiniteError, match="2 non-finite updates in a row"):
        train.check_nonfinite(_host(metrics), config_1, 3)

    # A good step resets the streak, and the schedule counts only applied updates.
    state, metrics = step(state, train.shard_batch(good, mesh, "jit"))
    assert int(state.nonfinite_in_a_row) == 0 and int(state.nonfinite_total) == 2
    np.testing.assert_allclose(float(metrics["lr"]), float(train.learning_rate_schedule(config)(1)))


# ------------------------------------------------------------------------ checkpoint
def test_checkpoint_round_trip_and_exact_resume(config, setup, tmp_path):
    """Save after 2 steps, restore into an eval_shape target, 2 more steps: identical to
    4 uninterrupted steps. The data iterator state comes back too."""
    tx, make_state = setup
    config_1 = config.copy_and_resolve_references()
    config_1.parallel.num_devices = 1
    mesh = train.make_mesh(config_1)
    step = train.make_train_step(config_1, tx, mesh, forward=_stand_in_forward)
    batches = [_clip_batch(np.random.default_rng(10 + i), 8) for i in range(4)]

    state = train.place_state(make_state(), mesh, "jit")
    for batch in batches:
        state, _ = step(state, train.shard_batch(batch, mesh, "jit"))
    uninterrupted = _host(state)

    checkpointer = checkpoint.Checkpointer(str(tmp_path / "ckpt"), keep=2)
    state = train.place_state(make_state(), mesh, "jit")
    for i, batch in enumerate(batches[:2]):
        state, _ = step(state, train.shard_batch(batch, mesh, "jit"))
        checkpointer.save(i + 1, state, data_state=b'{"next_index": %d}' % (i + 1))
    checkpointer.close()

    checkpointer = checkpoint.Checkpointer(str(tmp_path / "ckpt"), keep=2)
    assert checkpointer.latest_step() == 2
    abstract = checkpoint.abstract_train_state(make_state, train.replicated_sharding(mesh))
    restored, data_state = checkpointer.restore(abstract)
    assert data_state == b'{"next_index": 2}'
    assert int(restored.step) == 2
    for batch in batches[2:]:
        restored, _ = step(restored, train.shard_batch(batch, mesh, "jit"))
    jax.tree.map(np.testing.assert_array_equal, _host(restored), uninterrupted)
    checkpointer.close()


def test_a_corrupt_checkpoint_file_is_an_error_naming_it(config, setup, tmp_path):
    """A flipped byte in a saved step used to restore silently changed weights; the
    digests written after the save catch it (and the intact step still restores)."""
    tx, make_state = setup
    checkpointer = checkpoint.Checkpointer(str(tmp_path / "ckpt"), keep=3, async_save=False)
    state = make_state()
    checkpointer.save(1, state, data_state={"i": 1})
    checkpointer.save(2, state, data_state={"i": 2})
    checkpointer.close()
    step_dir = tmp_path / "ckpt" / "2"
    victim = max((p for p in step_dir.rglob("*") if p.is_file()), key=lambda p: p.stat().st_size)
    data = bytearray(victim.read_bytes())
    data[len(data) // 2] ^= 0xFF
    victim.write_bytes(bytes(data))

    checkpointer = checkpoint.Checkpointer(str(tmp_path / "ckpt"), keep=3)
    abstract = checkpoint.abstract_train_state(
        make_state, jax.sharding.SingleDeviceSharding(jax.devices()[0])
    )
    with pytest.raises(checkpoint.CheckpointError, match="is corrupt") as err:
        checkpointer.restore(abstract, step=2)
    assert str(victim.relative_to(step_dir)) in str(err.value)
    _, data_state = checkpointer.restore(abstract, step=1)
    assert data_state == {"i": 1}
    checkpointer.close()


def test_a_checkpoint_of_another_model_is_a_one_line_error(tmp_path):
    """Restoring a run of another preset / width names the first parameter that differs,
    instead of orbax's pytree dump."""
    import mini

    _, make_small = train.optimizer_and_state_fn(mini.mini_config(embed_dims=16, ffn_dims=32))
    _, make_wide = train.optimizer_and_state_fn(mini.mini_config())
    checkpointer = checkpoint.Checkpointer(str(tmp_path / "ckpt"), async_save=False)
    checkpointer.save(1, make_small())
    checkpointer.close()
    checkpointer = checkpoint.Checkpointer(str(tmp_path / "ckpt"))
    abstract = checkpoint.abstract_train_state(
        make_wide, jax.sharding.SingleDeviceSharding(jax.devices()[0])
    )
    with pytest.raises(
        checkpoint.CheckpointError, match=r"is \[100, 16\] in the checkpoint, \[100, 32\]"
    ):
        checkpointer.restore(abstract)
    checkpointer.close()


def test_incomplete_checkpoint_is_never_restored(config, setup, tmp_path):
    """A save killed half-way leaves orbax's temporary directory: it is not a step."""
    tx, make_state = setup
    checkpointer = checkpoint.Checkpointer(str(tmp_path / "ckpt"), keep=3, async_save=False)
    state = make_state()
    checkpointer.save(5, state, data_state={"i": 5})
    checkpointer.close()
    # What an interrupted save of step 9 leaves behind (orbax writes here, then renames).
    partial = tmp_path / "ckpt" / "9.orbax-checkpoint-tmp-1234567"
    (partial / "state").mkdir(parents=True)
    (partial / "state" / "garbage").write_bytes(b"\0" * 10)
    checkpointer = checkpoint.Checkpointer(str(tmp_path / "ckpt"), keep=3)
    assert checkpointer.all_steps() == [5]
    abstract = checkpoint.abstract_train_state(
        make_state, jax.sharding.SingleDeviceSharding(jax.devices()[0])
    )
    restored, data_state = checkpointer.restore(abstract)
    assert data_state == {"i": 5} and int(restored.step) == 0
    checkpointer.close()
    assert not os.path.exists(partial)  # cleaned up, never read


def test_clip_loss_adds_the_gated_branch_velocity_loss(config):
    """`model.velocity_line_gate_mps`: the branch's own dense velocity
    ('bev_velocity_branch') gets the dense velocity loss too, reported on its own and
    added to the total; the line-matched velocity keeps its loss."""
    from bevjax import losses

    rng = np.random.default_rng(4)
    batch = _clip_batch(rng, 2)
    bev_cells = int(np.prod(config.model.bev_hw))
    outputs = {
        "cls_logits": jnp.asarray(rng.normal(size=(LAYERS, 2, QUERIES, CLASSES)), jnp.float32),
        "box_code": jnp.asarray(rng.normal(size=(LAYERS, 2, QUERIES, 10)), jnp.float32),
        "bev_velocity": jnp.asarray(rng.normal(size=(2, bev_cells, 2)), jnp.float32),
    }
    branch = jnp.asarray(rng.normal(size=(2, bev_cells, 2)), jnp.float32)
    batch = {k: jnp.asarray(v) for k, v in batch.items() if k != "sample_token"}
    without, aux_without = train.clip_loss(outputs, batch, config)
    total, aux = train.clip_loss({**outputs, "bev_velocity_branch": branch}, batch, config)
    expected = losses.heatmap_velocity_loss(
        branch, batch["gt_boxes"][:, -1], batch["gt_labels"][:, -1], config
    )
    assert "loss_heatmap_velocity_branch" not in aux_without
    assert float(expected) > 0
    np.testing.assert_allclose(
        float(aux["loss_heatmap_velocity_branch"]), float(expected), rtol=1e-6
    )
    np.testing.assert_allclose(float(total - without), float(expected), rtol=1e-5)
    np.testing.assert_allclose(
        float(aux["loss_heatmap_velocity"]), float(aux_without["loss_heatmap_velocity"]), rtol=1e-6
    )


def test_device_batch_drops_strings_and_narrows_float64():
    batch = train.device_batch(_clip_batch(np.random.default_rng(0), 2))
    assert "sample_token" not in batch and batch["bev2global"].dtype == np.float32


def test_limit_counts_are_reported_and_warned_once(config, setup, caplog):
    """GT boxes dropped by data.max_gt (and SCA hits beyond the capacity) are counted in
    the step's metrics and warned about once, not dropped silently."""
    tx, make_state = setup
    step = jax.jit(
        lambda s, b: train.train_step(s, b, config=config, tx=tx, forward=_stand_in_forward)
    )
    batch = _clip_batch(np.random.default_rng(3), 8)
    batch["gt_truncated"] = np.zeros((8, FRAMES), np.int32)
    batch["gt_truncated"][2] = [9, 3]  # only the trained (last) frame counts
    batch["gt_truncated"][5, -1] = 2
    _, metrics = step(make_state(), train.device_batch(batch))
    assert int(metrics["gt_truncated"]) == 5
    warnings = train.LimitWarnings(config)
    with caplog.at_level("WARNING"):
        first = warnings.check({"gt_truncated": 5, "sca_overflow": 0}, step=7)
        again = warnings.check({"gt_truncated": 4, "sca_overflow": 12}, step=8)
    assert len(first) == 1 and "5 GT boxes" in first[0] and "max_gt=64" in first[0]
    assert len(again) == 1 and "12 hit (query, camera) pairs" in again[0]
    assert warnings.check({"gt_truncated": 1, "sca_overflow": 1}, step=9) == []
