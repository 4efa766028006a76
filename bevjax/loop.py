"""The training loop: `train_and_evaluate(config, workdir)`.

    python -m experiments.train --config experiments/configs/synthetic.py:nano \
        --workdir runs/nano                 # the command line around this function

Sections in the order they run (big_vision's trainer): mesh -> checkpoint (resume or
start) -> input -> model and optimiser state -> update loop (log, checkpoint, evaluate)
-> final evaluation. The pieces live below it: `bevjax.train` (mesh, sharded step,
optimiser), `bevjax.checkpoint` (orbax checkpoints, model variables), `bevjax.evaluate`
(evaluation over the held-out split).

The workdir collects `config.json` (the run's config: a restart under another config is
refused, `check_run_config`), `metrics.jsonl` (one JSON object per logged step: step, loss, lr,
clips_per_s, ...; evaluations as {"step", "eval": {...}}), TensorBoard events when
tensorboardX is installed, `checkpoints/` (orbax; a restarted run resumes from the
latest complete one, data order included), `eval_STEP.json` (metrics) and
`results_STEP.json` (detections in the nuScenes result format).
"""

from __future__ import annotations

import json
import os
import sys
import time
from collections.abc import Iterator, Mapping
from typing import Any

import jax
import ml_collections
import numpy as np
from absl import flags, logging

from bevjax import checkpoint as checkpoint_lib
from bevjax import config as config_lib
from bevjax import evaluate as evaluate_lib
from bevjax import predict as predict_lib
from bevjax import train as train_lib
from bevjax.eval import detection


# ------------------------------------------------------------------------------ input
def make_train_iterator(config: ml_collections.ConfigDict) -> Any:
    """This process's training batches [B_local, T, ...] from the 'train' split: a grain
    `DataLoaderIterator` (`get_state()` / `set_state()` for checkpoints)."""
    from bevjax import data
    from bevjax.data import loader

    if config.model.seg_head and config.data.source != "synthetic":
        raise ValueError(
            "config.model.seg_head needs BEV map masks to train on, which only the "
            f"synthetic world provides; config.data.source is {config.data.source!r} "
            "(nuScenes map rasters are not read yet)"
        )
    source = data.make_source(config, "train")
    return iter(loader.make_train_loader(config, source, seed=int(config.seed)))


# ---------------------------------------------------------------------------- logging
class MetricWriter:
    """JSON lines in WORKDIR/metrics.jsonl (+ TensorBoard when tensorboardX exists);
    only process 0 writes."""

    def __init__(self, workdir: str):
        self.active = jax.process_index() == 0
        self.path = os.path.join(workdir, "metrics.jsonl")
        self.tensorboard = None
        if self.active:
            try:
                from tensorboardX import SummaryWriter

                self.tensorboard = SummaryWriter(os.path.join(workdir, "tensorboard"))
            except ImportError:
                pass

    def write(self, record: Mapping[str, Any]) -> None:
        if not self.active:
            return
        with open(self.path, "a") as f:
            f.write(json.dumps(record) + "\n")
        if self.tensorboard is not None:
            step = int(record["step"])
            for key, value in _flatten(record).items():
                if key != "step" and isinstance(value, (int, float)):
                    self.tensorboard.add_scalar(key, value, step)

    def close(self) -> None:
        if self.tensorboard is not None:
            self.tensorboard.close()


def _flatten(tree: Mapping[str, Any], separator: str = "/", prefix: str = "") -> dict[str, Any]:
    """Nested mappings -> {'a/b': leaf} (TensorBoard tags; '.' for config keys)."""
    out = {}
    for key, value in tree.items():
        if isinstance(value, Mapping):
            out.update(_flatten(value, separator, f"{prefix}{key}{separator}"))
        else:
            out[f"{prefix}{key}"] = value
    return out


def _progress_bar(total: int, initial: int):
    if jax.process_index() != 0:
        return None
    try:
        from tqdm import tqdm
    except ImportError:
        return None
    return tqdm(total=total, initial=initial, dynamic_ncols=True, file=sys.stderr, mininterval=2.0)


class _Progress:
    """The logged records (every `log_every` steps, the first and the last: the step's
    metrics + clips_per_s over the window since the last record) and the progress bar."""

    def __init__(self, config: ml_collections.ConfigDict, writer: MetricWriter, first_step: int):
        self.total, self.log_every = int(config.train.steps), int(config.train.log_every)
        self.batch_size, self.first_step = int(config.train.batch_size), first_step
        self.writer = writer
        self.bar = _progress_bar(self.total, first_step)
        self.window_start, self.window_clips = time.perf_counter(), 0

    def update(self, step: int, metrics: Mapping[str, Any]) -> None:
        self.window_clips += self.batch_size
        if step % self.log_every == 0 or step == self.total or step == self.first_step + 1:
            elapsed = time.perf_counter() - self.window_start
            record = {k: float(np.asarray(v)) for k, v in metrics.items()}
            record.update(step=step, clips_per_s=self.window_clips / max(elapsed, 1e-9))
            self.writer.write(record)
            self.window_start, self.window_clips = time.perf_counter(), 0
            if self.bar is not None:
                self.bar.set_postfix(
                    loss=f"{record['loss']:.3f}",
                    lr=f"{record['lr']:.2e}",
                    clips_s=f"{record['clips_per_s']:.2f}",
                )
        if self.bar is not None:
            self.bar.update(1)

    def close(self) -> None:
        if self.bar is not None:
            self.bar.close()


def quiet_logs() -> None:
    """orbax logs every save at INFO; keep WARNING unless --verbosity was given (for the
    absl programs of experiments/ and scripts/)."""
    if not flags.FLAGS["verbosity"].present:
        logging.set_verbosity(logging.WARNING)


# ------------------------------------------------------------------------ checkpoint
RUN_CONFIG = "config.json"
# Keys a run may change between restarts: how often it logs, saves and evaluates, and how
# its input pipeline and devices are laid out (the numbers do not depend on them).
RESTART_FREE_KEYS = (
    "train.log_every",
    "train.eval_every",
    "train.checkpoint_every",
    "train.keep_checkpoints",
    "data.num_workers",
    "data.worker_buffer_size",
    "data.read_threads",
    "data.prefetch_buffer_size",
    "parallel.",
)


def check_run_config(config: ml_collections.ConfigDict, workdir: str) -> None:
    """The run in `workdir` was made with `config` (its WORKDIR/config.json, written by
    `record_run_config`), up to `RESTART_FREE_KEYS`: resuming or reusing it under another
    config would report the old model under the new settings. A ValueError names the
    keys that differ; a workdir without a record passes (nothing to compare)."""
    path = os.path.join(workdir, RUN_CONFIG)
    if not os.path.isfile(path):
        return
    with open(path) as f:
        stored = _flatten(json.load(f), ".")
    current = _flatten(json.loads(config.to_json()), ".")
    differ = sorted(
        key
        for key in set(stored) | set(current)
        if stored.get(key) != current.get(key) and not key.startswith(RESTART_FREE_KEYS)
    )
    if differ:
        details = ", ".join(f"{k}={stored.get(k)!r} (now {current.get(k)!r})" for k in differ[:6])
        raise ValueError(
            f"{workdir} holds a run of another config: {details}"
            f"{' ...' if len(differ) > 6 else ''}; use a new workdir (or delete this one)"
        )


def record_run_config(config: ml_collections.ConfigDict, workdir: str) -> None:
    """WORKDIR/config.json: the full config of the run (process 0, atomically)."""
    if jax.process_index() == 0:
        text = json.dumps(json.loads(config.to_json()), indent=1, sort_keys=True)
        evaluate_lib.write_atomically(os.path.join(workdir, RUN_CONFIG), text)


def check_backbone_init(config: ml_collections.ConfigDict, init_from: str | None) -> None:
    """tiny / small / base need a pretrained backbone (the official configs start from
    torchvision's ImageNet ResNet-50 or an FCOS3D ResNet-101-DCN): refuse a random one
    unless config.train.allow_random_backbone (then warn)."""
    if init_from or not str(config.model.backbone).startswith("resnet"):
        return
    if not config.train.allow_random_backbone:
        raise ValueError(
            f"config.model.backbone={config.model.backbone!r} would start from random weights "
            "with a frozen stem, stage 1 and BatchNorm statistics: convert pretrained weights "
            "with scripts/import_checkpoint.py (torchvision resnet50 for tiny, the FCOS3D "
            "r101_dcn checkpoint for small / base) and pass --init_from DIR, or pass "
            "--allow_random_backbone to train from scratch anyway"
        )
    logging.warning(
        "training %s from a random backbone (--allow_random_backbone): its stem, stage 1 and "
        "BatchNorm stay at their random initialisation",
        config.model.backbone,
    )


def _initial_state(config, checkpointer, make_state, mesh, iterator, init_from):
    """The TrainState to start from: the latest complete checkpoint (data order
    restored into `iterator`), else `init_from`'s model variables, else a fresh one."""
    if checkpointer.latest_step() is not None:
        restore_sharding = (
            train_lib.replicated_sharding(mesh)
            if config.parallel.mode == "jit"
            else jax.sharding.SingleDeviceSharding(jax.local_devices()[0])
        )
        abstract_state = checkpoint_lib.abstract_train_state(make_state, restore_sharding)
        state, data_state = checkpointer.restore(abstract_state)
        if data_state is not None:
            iterator.set_state(data_state)
        logging.info("resumed from step %d", int(state.step))
        if init_from:
            logging.info("--init_from %s ignored: resuming %s", init_from, checkpointer.directory)
        return state
    if init_from:
        variables, _ = checkpoint_lib.load_variables(init_from, config)
        _, make_state_from = train_lib.optimizer_and_state_fn(config, variables)
        logging.info("initialised from %s", init_from)
        return make_state_from()
    return make_state()


# ------------------------------------------------------------------------------ evals
def evaluate_and_write(
    config: ml_collections.ConfigDict,
    variables: Mapping[str, Any],
    workdir: str,
    step: int,
    writer: MetricWriter | None = None,
    predict_fn=None,
    print_table: bool = False,
) -> dict[str, float]:
    """Evaluate on the held-out split; write WORKDIR/eval_STEP.json (metrics) and
    results_STEP.json (detections), atomically; returns the summary."""
    frames = evaluate_lib.eval_frames(config)
    metrics, results, _ = evaluate_lib.evaluate_detections(config, variables, frames, predict_fn)
    result = evaluate_lib.summary(metrics)
    if writer is not None:
        writer.write({"step": step, "eval": result})
    if jax.process_index() == 0:
        evaluate_lib.write_atomically(
            os.path.join(workdir, f"eval_{step}.json"),
            json.dumps(evaluate_lib.to_json(metrics), indent=1),
        )
        detection.save_results(os.path.join(workdir, f"results_{step}.json"), results)
        if print_table:
            print(detection.format_table(metrics), flush=True)
            if "segmentation_iou" in metrics:
                iou = metrics["segmentation_iou"]
                print("BEV IoU  " + "  ".join(f"{k} {v:.3f}" for k, v in iou.items()), flush=True)
    return result


# ------------------------------------------------------------------------------- main
def train_and_evaluate(
    config: ml_collections.ConfigDict,
    workdir: str,
    *,
    train_iterator: Iterator | None = None,
    init_from: str | None = None,
) -> dict[str, Any]:
    """Train for `config.train.steps` steps (resuming from WORKDIR/checkpoints if any,
    else starting from `init_from`'s model variables or a fresh initialisation),
    evaluating every `config.train.eval_every` steps and at the end.

    Returns {'step', 'loss' (last logged), 'eval': summary of the final evaluation}.
    """
    config_lib.validate(config)
    os.makedirs(workdir, exist_ok=True)
    check_run_config(config, workdir)
    record_run_config(config, workdir)
    t = config.train
    mode = config.parallel.mode

    # -- mesh
    train_lib.maybe_initialize_distributed(config)
    mesh = train_lib.make_mesh(config)
    train_lib.check_batch_size(config, mesh)

    # -- checkpoint: resume from the latest complete one, else start fresh
    checkpointer = checkpoint_lib.Checkpointer(
        os.path.join(workdir, "checkpoints"), keep=int(t.keep_checkpoints)
    )
    if checkpointer.latest_step() is None:  # before any data work: refused at once
        try:
            check_backbone_init(config, init_from)
        except ValueError:
            checkpointer.close()
            raise

    # -- input
    iterator = train_iterator if train_iterator is not None else make_train_iterator(config)

    # -- model and optimiser (shapes first: nothing is allocated twice)
    tx, make_state = train_lib.optimizer_and_state_fn(config)
    state = _initial_state(config, checkpointer, make_state, mesh, iterator, init_from)
    first_step = int(state.step)
    state = train_lib.place_state(state, mesh, mode)

    # -- update
    train_step = train_lib.make_train_step(config, tx, mesh)
    writer = MetricWriter(workdir)
    progress = _Progress(config, writer, first_step)
    limit_warnings = train_lib.LimitWarnings(config)
    predict_fn = None
    last_loss = float("nan")

    def save(step: int) -> None:
        checkpointer.save(step, train_lib.unreplicate(state, mode), iterator.get_state())

    def evaluate(step: int, print_table: bool = False) -> dict[str, float]:
        nonlocal predict_fn
        predict_fn = predict_fn or predict_lib.make_predict_fn(config)
        variables = train_lib.unreplicate(state, mode).variables
        return evaluate_and_write(
            config, variables, workdir, step, writer, predict_fn, print_table=print_table
        )

    # -- loop
    step = first_step
    try:
        while step < int(t.steps):
            batch = next(iterator)
            state, metrics = train_step(state, train_lib.shard_batch(batch, mesh, mode))
            step += 1
            metrics = train_lib.unreplicate(jax.device_get(metrics), mode)
            train_lib.check_nonfinite(metrics, config, step)
            limit_warnings.check(metrics, step)
            last_loss = float(metrics["loss"])
            progress.update(step, metrics)
            # A streak of skipped updates never gets saved over the last good checkpoint.
            healthy = int(np.asarray(metrics["nonfinite_in_a_row"])) == 0
            if healthy and (step % int(t.checkpoint_every) == 0 or step == int(t.steps)):
                save(step)
            if t.eval_every and step % int(t.eval_every) == 0 and step < int(t.steps):
                logging.info("step %d: %s", step, evaluate(step))
        checkpointer.wait()
        final_eval = evaluate(step, print_table=True)
    finally:
        progress.close()
        writer.close()
        checkpointer.close()
    return {"step": step, "loss": last_loss, "eval": final_eval}
