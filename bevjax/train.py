"""Training machinery: state, optimiser, the sharded train step, limits and stops.

The host loop is `bevjax.loop.train_and_evaluate`; this module gives it the pieces, in
the order a big_vision trainer reads: mesh -> input -> model/state -> optimiser -> update
-> shard (checkpoints: `bevjax.checkpoint`). One `train_step(state, batch)` function
serves every parallel mode:

- one device, or `jax.jit` over a `jax.make_mesh((n,), ('data',))` mesh with the state
  replicated and the batch sharded along B (`NamedSharding`); the matcher runs per
  device through `jax.shard_map` (see `bevjax.losses`);
- `jax.pmap` over the same devices (`config.parallel.mode='pmap'`): the same function
  with `axis_name='data'`, losses and gradients summed by `lax.psum`.

All modes give the same loss and update for the same global batch (tests/test_train.py),
dropout and GridMask included: every example draws its randomness from its own key,
`example_keys(rng, step, global example index)`, so the numbers do not depend on how the
batch is laid out over devices (tests/test_train_model.py).
"""

from __future__ import annotations

import contextlib
import functools
import logging
import os
from collections.abc import Callable, Mapping
from typing import Any

import flax
import jax
import jax.numpy as jnp
import ml_collections
import numpy as np
import optax
from jax import lax
from jax.sharding import AxisType, Mesh, NamedSharding, PartitionSpec

from bevjax import losses

PyTree = Any
# forward(variables, clip, keys, *, train) -> outputs with 'cls_logits' [L,B,Q,C] and
# 'box_code' [L,B,Q,10] of the clip's last frame; keys [B] one PRNG key per clip.
ForwardFn = Callable[..., Mapping[str, jax.Array]]
DATA_AXIS = "data"
# Param labels of `bevjax.model.param_labels`.
PARAM_GROUPS = ("frozen", "backbone", "head")


class NonFiniteError(RuntimeError):
    """Training stopped after too many non-finite updates in a row."""


# ---------------------------------------------------------------------------- mesh
def maybe_initialize_distributed(config: ml_collections.ConfigDict) -> None:
    """`jax.distributed.initialize()` when `config.parallel.distributed` is set or the
    environment says BEVJAX_DISTRIBUTED=1, before anything touches a device.

    Its arguments come from config.parallel.coordinator_address / num_processes /
    process_id where set ('' / -1: JAX reads JAX_COORDINATOR_ADDRESS, JAX_NUM_PROCESSES,
    JAX_PROCESS_ID or detects the cluster, e.g. SLURM). CPU processes talk through gloo.
    Multi-process runs use jit mode: pmap mode is refused (ValueError).
    """
    p = config.parallel
    wanted = bool(p.get("distributed", False))
    wanted |= os.environ.get("BEVJAX_DISTRIBUTED", "0") not in ("", "0", "false", "False")
    if wanted and not jax.distributed.is_initialized():
        kwargs: dict[str, Any] = {}
        if p.get("coordinator_address", ""):
            kwargs["coordinator_address"] = str(p.coordinator_address)
        if int(p.get("num_processes", -1)) >= 0:
            kwargs["num_processes"] = int(p.num_processes)
        if int(p.get("process_id", -1)) >= 0:
            kwargs["process_id"] = int(p.process_id)
        # Cross-process collectives of CPU devices (tests, CPU clusters); GPUs use NCCL.
        jax.config.update("jax_cpu_collectives_implementation", "gloo")
        jax.distributed.initialize(**kwargs)
    if jax.process_count() > 1 and p.mode != "jit":
        raise ValueError(
            f"config.parallel.mode={p.mode!r} with {jax.process_count()} processes: "
            "multi-process runs use mode 'jit' (a global mesh; pmap spans one process only)"
        )


_barriers = {"count": 0}


def wait_for_all_processes(name: str, timeout_s: float = 3600.0) -> None:
    """Block until every process reaches this point (no-op with one process).

    A barrier of the coordination service, not a device collective: gloo aborts a
    collective whose peer arrives more than ~30 s late, so phases whose length differs
    between processes (compilation, process 0's evaluation and dataset generation) end
    here before the next collective.
    """
    if jax.process_count() == 1:
        return
    from jax._src import distributed  # the coordination client (orbax uses it too)

    _barriers["count"] += 1
    key = f"bevjax_{name}_{_barriers['count']}"
    distributed.global_state.client.wait_at_barrier(key, int(timeout_s * 1000))


def make_mesh(config: ml_collections.ConfigDict) -> Mesh:
    """A 1-D mesh with axis 'data' over `config.parallel.num_devices` devices (0: all).

    Under multi-process the mesh spans every device of every process, process by process
    (process p holds mesh positions [p d, (p + 1) d)), so that process p's batch rows are
    rows [p B, (p + 1) B) of the global batch, as `shard_batch` and the loader assume.
    """
    num = int(config.parallel.get("num_devices", 0)) or jax.device_count()
    if num > jax.device_count():
        raise ValueError(
            f"config.parallel.num_devices={num} but only {jax.device_count()} devices exist"
        )
    if jax.process_count() > 1 and num != jax.device_count():
        raise ValueError(
            f"config.parallel.num_devices={num}: a run of {jax.process_count()} processes "
            f"uses all {jax.device_count()} devices (set 0)"
        )
    devices = sorted(jax.devices(), key=lambda d: (d.process_index, d.id))[:num]
    # Auto axes (the pjit model): shardings are placed on inputs and outputs and XLA
    # propagates them, so model code needs no sharding annotations.
    mesh = jax.make_mesh((num,), (DATA_AXIS,), axis_types=(AxisType.Auto,), devices=devices)
    check_process_contiguous(mesh)
    return mesh


def check_process_contiguous(mesh: Mesh) -> None:
    """Each process's devices form one block of the mesh, blocks in process order."""
    processes = [d.process_index for d in mesh.devices.flat]
    blocks = [p for i, p in enumerate(processes) if i == 0 or p != processes[i - 1]]
    if blocks != sorted(set(processes)):
        raise ValueError(
            f"mesh devices are not process-contiguous (process of each mesh position: "
            f"{processes}); every process must hold one block of the 'data' axis, in order"
        )


def replicated_sharding(mesh: Mesh) -> NamedSharding:
    """Every device holds the whole value (parameters, optimiser state)."""
    return NamedSharding(mesh, PartitionSpec())


def check_batch_size(config: ml_collections.ConfigDict, mesh: Mesh) -> None:
    """The global batch must split evenly over devices and processes."""
    batch, devices = config.train.batch_size, mesh.size
    if batch % devices:
        raise ValueError(
            f"config.train.batch_size={batch} must be a multiple of the {devices} devices"
        )


# ----------------------------------------------------------------------------- input
def device_batch(batch: Mapping[str, Any]) -> dict[str, np.ndarray]:
    """Only the numeric arrays of a host batch, in device dtypes (`loader.device_arrays`:
    floats -> float32, integers other than uint8 -> int32). Strings (sample tokens) and
    other host-only values stay on the host.
    """
    from bevjax.data import loader  # the grain pipeline: only where batches come from it

    return loader.device_arrays(batch)


def shard_batch(batch: Mapping[str, np.ndarray], mesh: Mesh, mode: str) -> dict[str, Any]:
    """Put this process's part of the global batch on the devices.

    jit: a global `jax.Array` sharded along B (`make_array_from_process_local_data`, so
    every host passes only its own clips). pmap: [local_devices, B_local / d, ...].
    """
    batch = device_batch(batch)
    if mode == "jit":
        sharding = NamedSharding(mesh, PartitionSpec(DATA_AXIS))
        return {k: jax.make_array_from_process_local_data(sharding, v) for k, v in batch.items()}
    if mode == "pmap":
        num_local = len(_local_mesh_devices(mesh))

        def split(x: np.ndarray) -> np.ndarray:
            if x.shape[0] % num_local:
                raise ValueError(
                    f"batch: {x.shape[0]} clips do not split over {num_local} local devices"
                )
            return x.reshape((num_local, x.shape[0] // num_local) + x.shape[1:])

        return {k: split(v) for k, v in batch.items()}
    raise ValueError(f"config.parallel.mode: expected 'jit' or 'pmap', got {mode!r}")


def _local_mesh_devices(mesh: Mesh) -> list[jax.Device]:
    return [d for d in mesh.devices.flat if d.process_index == jax.process_index()]


# ------------------------------------------------------------------------------ state
@flax.struct.dataclass
class TrainState:
    """Everything a resumed run needs besides the data iterator state.

    step: [] int32, train steps taken (batches consumed, including skipped updates).
    params: the model parameters (float32), frozen ones included.
    model_state: other model variables ({'batch_stats': ...}), never updated.
    opt_state: the optax state.
    rng: [2] uint32 raw PRNG key; step s, example i (global) uses `example_keys`.
    nonfinite_total: [] int32 updates skipped for non-finite loss / gradients.
    nonfinite_in_a_row: [] int32 the current streak of skipped updates.
    """

    step: jax.Array
    params: PyTree
    model_state: PyTree
    opt_state: PyTree
    rng: jax.Array
    nonfinite_total: jax.Array
    nonfinite_in_a_row: jax.Array

    @property
    def variables(self) -> dict[str, PyTree]:
        return {"params": self.params, **self.model_state}


def create_train_state(
    variables: Mapping[str, PyTree], tx: optax.GradientTransformation, rng: jax.Array
) -> TrainState:
    """A fresh state from model `variables` ({'params': ..., 'batch_stats': ...})."""
    params = variables["params"]
    return TrainState(
        step=jnp.zeros((), jnp.int32),
        params=params,
        model_state={k: v for k, v in variables.items() if k != "params"},
        opt_state=tx.init(params),
        rng=jnp.asarray(rng, jnp.uint32),
        nonfinite_total=jnp.zeros((), jnp.int32),
        nonfinite_in_a_row=jnp.zeros((), jnp.int32),
    )


# -------------------------------------------------------------------------- optimiser
def optimizer_and_state_fn(
    config: ml_collections.ConfigDict, init_variables: Mapping[str, PyTree] | None = None
) -> tuple[optax.GradientTransformation, Callable[[], TrainState]]:
    """(tx, make_state): the optimiser of `config` and a function building the fresh
    TrainState (`jax.eval_shape` of it is the restore target). The model variables are a
    fresh `init_params` from `config.seed`, or `init_variables` (e.g. imported weights,
    `bevjax.checkpoint.load_variables`)."""
    from bevjax import model as model_lib
    from bevjax import predict

    init_rng, state_rng = jax.random.split(jax.random.key(config.seed))
    abstract_variables = jax.eval_shape(lambda r: predict.init_params(config, r), init_rng)
    tx = make_optimizer(config, model_lib.param_labels(abstract_variables["params"]))

    def make_state() -> TrainState:
        if init_variables is not None:
            variables = jax.tree.map(jnp.asarray, dict(init_variables))
        else:
            variables = predict.init_params(config, init_rng)
        return create_train_state(variables, tx, jax.random.key_data(state_rng))

    return tx, make_state


def learning_rate_schedule(config: ml_collections.ConfigDict, multiplier: float = 1.0):
    """Linear warm-up from lr * warmup_start_factor, then cosine to lr * min_lr_factor.

    As mmcv's `CosineAnnealing` with a linear warm-up: the warm-up factor multiplies the
    cosine rate, rising linearly from `warmup_start_factor` to 1 over `warmup_steps`.
    """
    t = config.train
    base = t.learning_rate * multiplier
    total = max(int(t.steps), 1)
    warmup = int(t.warmup_steps)

    def schedule(count: jax.Array) -> jax.Array:
        count = jnp.asarray(count, jnp.float32)
        progress = jnp.clip(count / total, 0.0, 1.0)
        minimum = base * t.min_lr_factor
        cosine = minimum + (base - minimum) * 0.5 * (1.0 + jnp.cos(jnp.pi * progress))
        if warmup <= 0:
            return cosine
        ramp = 1.0 - (1.0 - count / warmup) * (1.0 - t.warmup_start_factor)
        return cosine * jnp.where(count < warmup, ramp, 1.0)

    return schedule


def make_optimizer(
    config: ml_collections.ConfigDict, param_labels: PyTree
) -> optax.GradientTransformation:
    """AdamW with per-group rates; frozen parameters get neither update nor decay.

    param_labels: pytree like params of 'frozen' | 'backbone' | 'head'. Frozen gradients
    are zeroed *before* the global-norm clip, as the reference has no gradient for them.
    """
    labels = jax.tree.leaves(param_labels)
    unknown = set(labels) - set(PARAM_GROUPS)
    if unknown:
        raise ValueError(f"param_labels: unknown groups {sorted(unknown)}; expected {PARAM_GROUPS}")
    t = config.train

    def adamw(multiplier: float) -> optax.GradientTransformation:
        return optax.adamw(learning_rate_schedule(config, multiplier), weight_decay=t.weight_decay)

    frozen = jax.tree.map(lambda label: label == "frozen", param_labels)
    return optax.chain(
        optax.masked(optax.set_to_zero(), frozen),
        optax.clip_by_global_norm(t.grad_clip_norm),
        optax.multi_transform(
            {
                "frozen": optax.set_to_zero(),
                "backbone": adamw(t.backbone_lr_multiplier),
                "head": adamw(1.0),
            },
            param_labels,
        ),
    )


# ------------------------------------------------------------------------------ model
# Model outputs whose leading axis is the decoder layer (B second); all others lead with B.
_LAYER_MAJOR_OUTPUTS = ("cls_logits", "box_code", "seg_logits")


def example_keys(rng: jax.Array, step: jax.Array, indices: jax.Array) -> jax.Array:
    """keys [n]: fold_in(fold_in(rng, step), i) for the global example indices [n].

    The key of an example depends on the step and its place in the global batch only, not
    on the device or process that holds it: one device, jit over a mesh and pmap draw the
    same dropout masks and GridMasks for the same global batch.
    """
    step_key = jax.random.fold_in(rng, step)
    return jax.vmap(lambda i: jax.random.fold_in(step_key, i))(indices)


@contextlib.contextmanager
def _deformable_chunks_per_example(batch: int):
    """Divide the deformable op's gather budget by `batch` while a forward is vmapped over
    the batch: the op sizes its chunks for one example there, and vmap makes every chunk
    `batch` times larger (on CPU, cache-sized chunks are the fast ones)."""
    from bevjax.ops import deformable

    saved = deformable.CHUNK_ELEMENTS
    budget = saved
    if budget is None:
        budget = deformable._CHUNK_ELEMENTS_BY_BACKEND.get(
            jax.default_backend(), deformable._CHUNK_ELEMENTS_ACCELERATOR
        )
    deformable.CHUNK_ELEMENTS = max(1, budget // max(1, batch))
    try:
        yield
    finally:
        deformable.CHUNK_ELEMENTS = saved


def model_forward(config: ml_collections.ConfigDict) -> ForwardFn:
    """The BEVFormer clip forward of `bevjax.model`: each clip starts from a reset state,
    history frames run forward-only inside `encode_clip`, the last frame is trained.

    forward(variables, clip [B, T, ...], keys [B] or None, *, train): when training draws
    randomness (dropout, GridMask) the forward is vmapped over the clips, each with its
    own key, so an example's masks do not depend on its batch neighbours or device;
    otherwise the batch runs as one (keys unused).
    """
    from bevjax import model  # model -> losses -> train: imported here, used at trace time

    m = config.model

    def batched(variables, clip, rng, train):
        state = model.init_state(config, clip["images"].shape[0])
        outputs, _ = model.encode_clip(variables, clip, state, config=config, train=train, rng=rng)
        return outputs

    def forward(variables, clip, keys, *, train=True):
        random = train and (m.dropout > 0 or m.grid_mask_prob > 0)
        if not random or keys is None:  # keys None with randomness on: frame_step says so
            return batched(variables, clip, None, train)
        frames = {k: clip[k] for k in model.FRAME_KEYS}
        batch = frames["images"].shape[0]
        if keys.shape != (batch,):
            raise ValueError(f"forward: keys {keys.shape}, expected one per clip ({batch},)")

        def one_clip(example, key):
            outputs = batched(variables, jax.tree.map(lambda x: x[None], example), key, train)
            axes = {k: 1 if k in _LAYER_MAJOR_OUTPUTS else 0 for k in outputs}
            return {
                k: jax.tree.map(functools.partial(jnp.squeeze, axis=axes[k]), v)
                for k, v in outputs.items()
            }

        with _deformable_chunks_per_example(batch):
            outputs = jax.vmap(one_clip)(frames, keys)
        return {
            k: jnp.moveaxis(v, 0, 1) if k in _LAYER_MAJOR_OUTPUTS else v for k, v in outputs.items()
        }

    return forward


# ----------------------------------------------------------------------------- update
def _all_finite(tree: PyTree) -> jax.Array:
    leaves = [jnp.all(jnp.isfinite(x)) for x in jax.tree.leaves(tree)]
    return jnp.all(jnp.stack(leaves)) if leaves else jnp.array(True)


# Losses of the optional heads, reported next to loss_cls / loss_box when present.
_AUX_LOSSES = (
    "loss_heatmap",
    "loss_heatmap_velocity",
    "loss_heatmap_velocity_branch",
    "loss_motion_match",
    "loss_heatmap_box",
    "loss_seg",
)
# Counts of what a static limit dropped in the trained frames of the (global) batch.
_LIMIT_COUNTS = ("sca_overflow", "gt_truncated")


def clip_loss(
    outputs: Mapping[str, Any],
    batch: Mapping[str, jax.Array],
    config: ml_collections.ConfigDict,
    axis_name: str | None = None,
    mesh: Mesh | None = None,
) -> tuple[jax.Array, dict[str, jax.Array]]:
    """(loss [], aux) of the model outputs of a clip batch against its last frame's GT:
    the detection loss, + the auxiliary heatmap / velocity / segmentation losses of the
    heads that produced outputs, + the counts of what static limits dropped (aux
    'sca_overflow', 'gt_truncated'). Under pmap each device's share of the global loss."""
    gt_boxes, gt_labels = batch["gt_boxes"][:, -1], batch["gt_labels"][:, -1]
    loss, aux = losses.detection_loss(
        outputs["cls_logits"],
        outputs["box_code"],
        gt_boxes,
        gt_labels,
        config,
        axis_name=axis_name,
        mesh=mesh,
    )
    if "bev_heatmap" in outputs:  # the auxiliary dense head (config.model.heatmap_head)
        aux["loss_heatmap"] = losses.heatmap_loss(
            outputs["bev_heatmap"], gt_boxes, gt_labels, config, axis_name=axis_name
        )
        loss = loss + aux["loss_heatmap"]
    if "bev_velocity" in outputs:  # config.model.heatmap_velocity
        aux["loss_heatmap_velocity"] = losses.heatmap_velocity_loss(
            outputs["bev_velocity"], gt_boxes, gt_labels, config, axis_name=axis_name
        )
        loss = loss + aux["loss_heatmap_velocity"]
    if "bev_velocity_branch" in outputs:  # config.model.velocity_line_gate_mps > 0
        aux["loss_heatmap_velocity_branch"] = losses.heatmap_velocity_loss(
            outputs["bev_velocity_branch"], gt_boxes, gt_labels, config, axis_name=axis_name
        )
        loss = loss + aux["loss_heatmap_velocity_branch"]
    if "bev_motion_cost" in outputs and config.train.loss.get("motion_match_weight", 0.0) > 0:
        aux["loss_motion_match"] = losses.motion_match_loss(
            outputs["bev_motion_cost"],
            outputs["history_gap"],
            gt_boxes,
            gt_labels,
            config,
            axis_name=axis_name,
        )
        loss = loss + aux["loss_motion_match"]
    if "bev_box" in outputs:  # config.model.heatmap_box
        aux["loss_heatmap_box"] = losses.heatmap_box_loss(
            outputs["bev_box"], gt_boxes, gt_labels, config, axis_name=axis_name
        )
        loss = loss + aux["loss_heatmap_box"]
    if "seg_logits" in outputs:  # config.model.seg_head
        if "gt_seg" not in batch:
            raise ValueError(
                "config.model.seg_head is on but the batch has no 'gt_seg' [B, T, S, H, W] "
                "masks: the data source gives none (only the synthetic world does)"
            )
        aux["loss_seg"] = losses.segmentation_loss(
            outputs["seg_logits"], batch["gt_seg"][:, -1], config, axis_name=axis_name
        )
        loss = loss + aux["loss_seg"]
    # Silent limits made visible: SCA hits beyond config.model.sca_capacity and GT
    # boxes beyond config.data.max_gt (dropped on the host) in the trained frame.
    if "diagnostics" in outputs:
        aux["sca_overflow"] = jnp.sum(outputs["diagnostics"]["sca_overflow"])
    if "gt_truncated" in batch:
        aux["gt_truncated"] = jnp.sum(batch["gt_truncated"][:, -1])
    return loss, aux


def _sum_over_devices(loss, grads, aux, axis_name: str | None):
    """pmap: each device returned its share of the global loss; sum loss, gradients and
    the reported losses / counts over the devices (jit and one device: unchanged)."""
    if axis_name is None:
        return loss, grads, aux
    loss, grads = lax.psum((loss, grads), axis_name)
    summed = ("loss_cls", "loss_box", *_AUX_LOSSES, *_LIMIT_COUNTS)
    aux = {k: lax.psum(v, axis_name) if k in summed else v for k, v in aux.items()}
    return loss, grads, aux


def _apply_if_finite(
    state: TrainState, grads: PyTree, finite: jax.Array, tx: optax.GradientTransformation
) -> TrainState:
    """The optimiser update where `finite`; otherwise parameters and optimiser state are
    kept and the skip counted. `step` always advances."""
    # optax's Adam bias correction raises a float to an int32 count, which JAX's strict
    # dtype promotion refuses: the update runs under standard promotion whatever the
    # caller's setting (the rest of the step stays strict-clean).
    with jax.numpy_dtype_promotion("standard"):
        updates, new_opt_state = tx.update(grads, state.opt_state, state.params)
    new_params = optax.apply_updates(state.params, updates)

    def keep_if_finite(new, old):
        return jnp.where(finite, new, old)

    return state.replace(
        step=state.step + 1,
        params=jax.tree.map(keep_if_finite, new_params, state.params),
        opt_state=jax.tree.map(keep_if_finite, new_opt_state, state.opt_state),
        nonfinite_total=state.nonfinite_total + (~finite).astype(jnp.int32),
        nonfinite_in_a_row=jnp.where(finite, 0, state.nonfinite_in_a_row + 1),
    )


def train_step(
    state: TrainState,
    batch: Mapping[str, jax.Array],
    *,
    config: ml_collections.ConfigDict,
    tx: optax.GradientTransformation,
    forward: ForwardFn,
    axis_name: str | None = None,
    mesh: Mesh | None = None,
) -> tuple[TrainState, dict[str, jax.Array]]:
    """One optimiser step on a clip batch.

    batch: clip arrays [B, T, ...] (B global under jit, per device under pmap) with
    `gt_boxes [B, T, M, 9]` and `gt_labels [B, T, M]`; only the last frame's GT is used.
    A non-finite loss or gradient skips the update (parameters and optimiser state kept)
    and is counted; `step` always advances.
    """
    local_batch = batch["images"].shape[0]
    first = 0 if axis_name is None else lax.axis_index(axis_name) * local_batch
    keys = example_keys(
        jax.random.wrap_key_data(state.rng), state.step, first + jnp.arange(local_batch)
    )

    def loss_fn(params):
        outputs = forward({"params": params, **state.model_state}, batch, keys, train=True)
        return clip_loss(outputs, batch, config, axis_name=axis_name, mesh=mesh)

    (loss, aux), grads = jax.value_and_grad(loss_fn, has_aux=True)(state.params)
    loss, grads, aux = _sum_over_devices(loss, grads, aux, axis_name)
    finite = jnp.isfinite(loss) & _all_finite(grads)
    applied_updates = state.step - state.nonfinite_total  # the schedule's count
    new_state = _apply_if_finite(state, grads, finite, tx)
    metrics = {
        "loss": loss,
        "loss_cls": aux["loss_cls"][-1],
        "loss_box": aux["loss_box"][-1],
        "num_gt": aux["num_gt"],
        "grad_norm": optax.tree.norm(grads),
        "lr": learning_rate_schedule(config)(applied_updates),
        "finite": finite,
        "nonfinite_in_a_row": new_state.nonfinite_in_a_row,
    }
    metrics.update({k: aux[k] for k in (*_AUX_LOSSES, *_LIMIT_COUNTS) if k in aux})
    return new_state, metrics


# ------------------------------------------------------------------------------ shard
def make_train_step(
    config: ml_collections.ConfigDict,
    tx: optax.GradientTransformation,
    mesh: Mesh | None = None,
    *,
    forward: ForwardFn | None = None,
) -> Callable[[TrainState, Mapping[str, Any]], tuple[TrainState, dict[str, jax.Array]]]:
    """The compiled train step for `config.parallel.mode`, donating the state.

    jit: `step(state, batch)` with the state replicated and the batch sharded over the
    mesh's 'data' axis (from `shard_batch`). pmap: the same function under `jax.pmap`
    over the mesh's local devices; the state must be replicated (`replicate`), the
    batch split by `shard_batch`. Metrics come back replicated (pmap: [devices, ...]).
    """
    mesh = mesh if mesh is not None else make_mesh(config)
    forward = forward if forward is not None else model_forward(config)
    step = functools.partial(train_step, config=config, tx=tx, forward=forward)
    mode = config.parallel.mode
    if mode == "jit":
        replicated = replicated_sharding(mesh)
        batch_sharding = NamedSharding(mesh, PartitionSpec(DATA_AXIS))
        return jax.jit(
            functools.partial(step, mesh=mesh),
            in_shardings=(replicated, batch_sharding),
            out_shardings=(replicated, replicated),
            donate_argnums=0,
        )
    if mode == "pmap":
        return jax.pmap(
            functools.partial(step, axis_name=DATA_AXIS),
            axis_name=DATA_AXIS,
            devices=_local_mesh_devices(mesh),
            donate_argnums=0,
        )
    raise ValueError(f"config.parallel.mode: expected 'jit' or 'pmap', got {mode!r}")


def place_state(state: TrainState, mesh: Mesh, mode: str) -> TrainState:
    """A host or single-device state laid out for `mode`: replicated over the mesh (jit)
    or stacked once per local device (pmap). Under multi-process every process passes the
    same values (the same seed, or the same restored checkpoint)."""
    if mode == "jit":
        replicated = replicated_sharding(mesh)
        if jax.process_count() == 1:
            return jax.device_put(state, replicated)

        def place(x):
            if isinstance(x, jax.Array) and x.sharding == replicated:
                return x
            return jax.make_array_from_process_local_data(replicated, np.asarray(local_copy(x)))

        return jax.tree.map(place, state)
    num_local = len(_local_mesh_devices(mesh))
    return jax.tree.map(
        lambda x: np.broadcast_to(np.asarray(x)[None], (num_local,) + x.shape), state
    )


def local_copy(tree: PyTree) -> PyTree:
    """Replicated global arrays -> this process's copy (its first addressable shard), so
    that one process alone can read them (process 0's evaluation, logged metrics);
    other leaves unchanged."""

    def local(x):
        if isinstance(x, jax.Array) and not x.is_fully_addressable:
            return x.addressable_data(0)
        return x

    return jax.tree.map(local, tree)


def unreplicate(tree: PyTree, mode: str) -> PyTree:
    """The inverse of `place_state` for reading / saving: one copy of every leaf."""
    if mode == "pmap":
        return jax.tree.map(lambda x: x[0], tree)
    return tree


class LimitWarnings:
    """Warns once per kind when a static limit drops data during training: SCA hits
    beyond `config.model.sca_capacity` (metric 'sca_overflow') and GT boxes beyond
    `config.data.max_gt` ('gt_truncated'). The counts are also in every logged record.
    Returns the warnings issued (for tests)."""

    _ADVICE = {
        "sca_overflow": (
            "spatial cross-attention dropped {count} hit (query, camera) pairs at step {step} "
            "(config.model.sca_capacity={limit}); raise it, or set 0 for the dense form"
        ),
        "gt_truncated": (
            "{count} GT boxes of the trained frames were dropped at step {step} because a "
            "frame had more than config.data.max_gt={limit} (the nearest were kept); raise "
            "config.data.max_gt"
        ),
    }

    def __init__(self, config: ml_collections.ConfigDict):
        self._limits = {
            "sca_overflow": config.model.sca_capacity,
            "gt_truncated": config.data.max_gt,
        }
        self.warned: set[str] = set()

    def check(self, metrics: Mapping[str, Any], step: int) -> list[str]:
        issued = []
        for key, advice in self._ADVICE.items():
            if key in self.warned or key not in metrics:
                continue
            count = int(np.asarray(metrics[key]).reshape(-1)[0])
            if count > 0:
                message = advice.format(count=count, step=step, limit=self._limits[key])
                logging.warning("%s (warned once; the count is logged as %r)", message, key)
                self.warned.add(key)
                issued.append(message)
        return issued


def check_nonfinite(
    metrics: Mapping[str, Any], config: ml_collections.ConfigDict, step: int
) -> None:
    """Raise `NonFiniteError` once `config.train.max_nonfinite_in_a_row` updates in a row
    were skipped. `metrics` from the train step (host values)."""
    in_a_row = int(np.asarray(metrics["nonfinite_in_a_row"]).reshape(-1)[0])
    limit = int(config.train.max_nonfinite_in_a_row)
    if in_a_row:
        logging.warning(
            "step %d: non-finite loss or gradients, update skipped (%d in a row)", step, in_a_row
        )
    if in_a_row >= limit:
        raise NonFiniteError(
            f"training stopped at step {step}: {in_a_row} non-finite updates in a row "
            f"(config.train.max_nonfinite_in_a_row={limit}); parameters were not updated by "
            "them and the last good checkpoint is intact"
        )
