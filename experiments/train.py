"""Train BEVFormer and evaluate it on held-out scenes.

  python -m experiments.train --config experiments/configs/synthetic.py:nano \
      --config.train.steps=2000 --workdir runs/nano

The workdir collects `metrics.jsonl` (one JSON object per logged step: step, loss, lr,
clips_per_s, ...; evaluations as {"step", "eval": {...}}), TensorBoard events when
tensorboardX is installed, `checkpoints/` (orbax; a restarted run resumes from the
latest complete one, data order included), `eval_STEP.json` (metrics) and
`results_STEP.json` (detections in the nuScenes result format).

`train_and_evaluate(config, workdir)` is the testable entry point; `main` only parses
flags. Multi-host: pass --distributed (or set BEVJAX_DISTRIBUTED=1) on every host.
"""

from __future__ import annotations

import json
import os
import sys
import time
from collections.abc import Iterable, Iterator, Mapping
from typing import Any

import jax
import ml_collections
import numpy as np
from absl import app, flags, logging
from ml_collections import config_flags

from bevjax import checkpoint as checkpoint_lib
from bevjax import model as model_lib
from bevjax import predict as predict_lib
from bevjax import train as train_lib
from bevjax.eval import detection, segmentation

_CONFIG = config_flags.DEFINE_config_file("config", None, "Config file (FILE.py:PRESET).")
_WORKDIR = flags.DEFINE_string("workdir", None, "Where checkpoints and metrics go.")
_DISTRIBUTED = flags.DEFINE_bool(
    "distributed", False, "Call jax.distributed.initialize() (multi-host runs)."
)
_INIT_FROM = flags.DEFINE_string(
    "init_from",
    None,
    "Start from these model variables (a scripts/import_checkpoint.py output or a training "
    "checkpoint directory) instead of a random initialisation; ignored when resuming.",
)
_ALLOW_RANDOM_BACKBONE = flags.DEFINE_bool(
    "allow_random_backbone",
    False,
    "Let tiny / small / base train from a random ResNet (config.train.allow_random_backbone).",
)


# ------------------------------------------------------------------------------ input
def check_image_size(config: ml_collections.ConfigDict) -> None:
    """The loader pads images to config.data.image_hw; the model expects model.image_hw
    and zeroes the padding outside model.image_valid_hw (= the loader's resize_hw)."""
    data_hw, model_hw = tuple(config.data.image_hw), tuple(config.model.image_hw)
    if data_hw != model_hw:
        raise ValueError(
            f"config.data.image_hw={data_hw} (what the loader produces) differs from "
            f"config.model.image_hw={model_hw} (what the model expects)"
        )
    resize_hw = config.data.get("resize_hw")
    valid_hw = tuple(config.model.get("image_valid_hw", ()))
    if resize_hw and valid_hw and tuple(resize_hw) != valid_hw:
        raise ValueError(
            f"config.model.image_valid_hw={valid_hw} (the image inside the padding, zeroed "
            f"outside after normalisation) differs from config.data.resize_hw="
            f"{tuple(resize_hw)} (what the loader resizes to before padding)"
        )


def make_train_iterator(config: ml_collections.ConfigDict) -> Any:
    """This process's training batches [B_local, T, ...] from the 'train' split: a grain
    `DataLoaderIterator` (`get_state()` / `set_state()` for checkpoints)."""
    from bevjax import data
    from bevjax.data import loader

    if config.model.get("seg_head", False) and config.data.source != "synthetic":
        raise ValueError(
            "config.model.seg_head needs BEV map masks to train on, which only the "
            f"synthetic world provides; config.data.source is {config.data.source!r} "
            "(nuScenes map rasters are not read yet)"
        )
    source = data.make_source(config, "train")
    return iter(loader.make_train_loader(config, source, seed=int(config.seed)))


def eval_frames(config: ml_collections.ConfigDict, split: str = "val") -> Iterator[dict]:
    """The held-out frames as batches of one [1, ...], scenes in time order (this host's
    scenes only under multi-host)."""
    from bevjax import data
    from bevjax.data import loader

    source = data.make_source(config, split)
    for batch in loader.make_eval_iterator(config, source, batch_size=1):
        if bool(np.asarray(batch["valid"])[0]):
            yield batch


def blank_images(frames: Iterable[Mapping[str, Any]], value: int = 128) -> Iterator[dict]:
    """The same frames with every camera image set to `value` (everything else kept): does
    a model read its cameras, or has it only learned where objects usually are?"""
    for frame in frames:
        frame = dict(frame)
        frame["images"] = np.full_like(np.asarray(frame["images"]), value)
        yield frame


# ------------------------------------------------------------------------------ evals
def evaluate_detections(
    config: ml_collections.ConfigDict,
    variables: Mapping[str, Any],
    frames: Iterable[Mapping[str, np.ndarray]],
    predict_fn=None,
    keep_frames: int = 0,
) -> tuple[dict[str, Any], dict[str, list], list[tuple[dict, dict]]]:
    """Stream `frames` (batches of one [1, ...], the history state carried) through
    `predict` and score them with the nuScenes detection metrics.

    Returns (metrics of `bevjax.eval.detection.evaluate`, detections in the result
    format, the first `keep_frames` (frame, detections) pairs for pictures).
    """
    predict_fn = predict_fn or predict_lib.make_predict_fn(config)
    state = predict_lib.init_state(config, 1)
    results, gt, ego_translations, kept = {}, {}, {}, []
    seg_iou = segmentation.BEVIoU(threshold=float(config.eval.segmentation_threshold))
    for batch in frames:
        model_inputs = {k: batch[k] for k in model_lib.FRAME_KEYS}
        detections, state = predict_fn(variables, state, train_lib.device_batch(model_inputs))
        detections = jax.tree.map(lambda x: np.asarray(x)[0], detections)
        frame = {k: np.asarray(v)[0] for k, v in batch.items()}
        if "seg" in detections and "gt_seg" in frame:
            seg_iou.update(detections["seg"][None], frame["gt_seg"][None].astype(bool))
        token = str(frame["sample_token"])
        bev2global = np.asarray(frame["bev2global"], np.float64)
        results.update(detection.to_result_json(detections, bev2global, token))
        gt[token] = detection.gt_to_result_format(
            frame["gt_boxes"],
            frame["gt_labels"],
            bev2global,
            token,
            gt_attrs=frame.get("gt_attrs"),
            gt_num_pts=frame.get("gt_num_pts"),
            gt_visibility=frame.get("gt_visibility"),
        )
        if "ego_translation" in frame:
            ego_translations[token] = np.asarray(frame["ego_translation"], np.float64).tolist()
        if len(kept) < keep_frames:
            kept.append((dict(frame), detections))
    if not gt:
        raise ValueError("evaluation: no held-out frames (check config.data and the split)")
    metrics = detection.evaluate(gt, results, ego_translations or None)
    if seg_iou.num_samples:
        metrics["segmentation_iou"] = seg_iou.compute()
    return metrics, results, kept


def summary(metrics: Mapping[str, Any]) -> dict[str, float]:
    keys = ("NDS", "mAP", "mATE", "mASE", "mAOE", "mAVE", "mAAE")
    out = {k: float(metrics[k]) for k in keys}
    if "segmentation_iou" in metrics:
        out.update({f"IoU_{k}": float(v) for k, v in metrics["segmentation_iou"].items()})
    return out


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


def _flatten(record: Mapping[str, Any], prefix: str = "") -> dict[str, Any]:
    out = {}
    for key, value in record.items():
        if isinstance(value, Mapping):
            out.update(_flatten(value, f"{prefix}{key}/"))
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


# ------------------------------------------------------------------------ checkpoint
def check_backbone_init(config: ml_collections.ConfigDict, init_from: str | None) -> None:
    """tiny / small / base need a pretrained backbone (the official configs start from
    torchvision's ImageNet ResNet-50 or an FCOS3D ResNet-101-DCN): refuse a random one
    unless config.train.allow_random_backbone (then warn)."""
    if init_from or not str(config.model.backbone).startswith("resnet"):
        return
    if not config.train.get("allow_random_backbone", False):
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
    os.makedirs(workdir, exist_ok=True)
    t = config.train
    mode = config.parallel.mode

    # -- mesh
    train_lib.maybe_initialize_distributed(config)
    mesh = train_lib.make_mesh(config)
    train_lib.check_batch_size(config, mesh)

    # -- checkpoint: resume from the latest complete one, else start fresh
    checkpointer = train_lib.Checkpointer(
        os.path.join(workdir, "checkpoints"), keep=int(t.keep_checkpoints)
    )
    resuming = checkpointer.latest_step() is not None
    if not resuming:  # before any data work: a random ResNet is refused at once
        try:
            check_backbone_init(config, init_from)
        except ValueError:
            checkpointer.close()
            raise

    # -- input
    check_image_size(config)
    iterator = train_iterator if train_iterator is not None else make_train_iterator(config)

    # -- model and optimiser (shapes first: nothing is allocated twice)
    tx, make_state = train_lib.optimizer_and_state_fn(config)
    restore_sharding = (
        train_lib.replicated_sharding(mesh)
        if mode == "jit"
        else jax.sharding.SingleDeviceSharding(jax.local_devices()[0])
    )
    if resuming:
        abstract_state = train_lib.abstract_train_state(make_state, restore_sharding)
        state, data_state = checkpointer.restore(abstract_state)
        if data_state is not None:
            iterator.set_state(data_state)
        logging.info("resumed from step %d", int(state.step))
        if init_from:
            logging.info("--init_from %s ignored: resuming %s", init_from, workdir)
    else:
        if init_from:
            variables, _ = checkpoint_lib.load_variables(init_from, config)
            _, make_state_from = train_lib.optimizer_and_state_fn(config, variables)
            state = make_state_from()
            logging.info("initialised from %s", init_from)
        else:
            state = make_state()
    first_step = int(state.step)
    state = train_lib.place_state(state, mesh, mode)

    # -- update
    train_step = train_lib.make_train_step(config, tx, mesh)
    writer = MetricWriter(workdir)
    limit_warnings = train_lib.LimitWarnings(config)
    bar = _progress_bar(int(t.steps), first_step)
    predict_fn = None
    last_loss = float("nan")
    final_eval: dict[str, Any] = {}

    def save(step: int) -> None:
        checkpointer.save(step, train_lib.unreplicate(state, mode), iterator.get_state())

    # -- loop
    window_start, window_clips = time.perf_counter(), 0
    step = first_step
    try:
        while step < int(t.steps):
            batch = next(iterator)
            device_batch = train_lib.shard_batch(batch, mesh, mode)
            state, metrics = train_step(state, device_batch)
            step += 1
            window_clips += int(t.batch_size)
            metrics = train_lib.unreplicate(jax.device_get(metrics), mode)
            train_lib.check_nonfinite(metrics, config, step)
            limit_warnings.check(metrics, step)
            last_loss = float(metrics["loss"])
            if step % int(t.log_every) == 0 or step == int(t.steps) or step == first_step + 1:
                elapsed = time.perf_counter() - window_start
                record = {k: float(np.asarray(v)) for k, v in metrics.items()}
                record.update(step=step, clips_per_s=window_clips / max(elapsed, 1e-9))
                writer.write(record)
                window_start, window_clips = time.perf_counter(), 0
                if bar is not None:
                    bar.set_postfix(
                        loss=f"{record['loss']:.3f}",
                        lr=f"{record['lr']:.2e}",
                        clips_s=f"{record['clips_per_s']:.2f}",
                    )
            if bar is not None:
                bar.update(1)
            # A streak of skipped updates never gets saved over the last good checkpoint.
            healthy = int(np.asarray(metrics["nonfinite_in_a_row"])) == 0
            if healthy and (step % int(t.checkpoint_every) == 0 or step == int(t.steps)):
                save(step)
            eval_every = int(t.get("eval_every", 0))
            if eval_every and step % eval_every == 0 and step < int(t.steps):
                predict_fn = predict_fn or predict_lib.make_predict_fn(config)
                variables = train_lib.unreplicate(state, mode).variables
                result = _evaluate_and_write(config, variables, workdir, step, writer, predict_fn)
                logging.info("step %d: %s", step, result)
        checkpointer.wait()
        predict_fn = predict_fn or predict_lib.make_predict_fn(config)
        variables = train_lib.unreplicate(state, mode).variables
        final_eval = _evaluate_and_write(
            config, variables, workdir, step, writer, predict_fn, print_table=True
        )
    finally:
        if bar is not None:
            bar.close()
        writer.close()
        checkpointer.close()
    return {"step": step, "loss": last_loss, "eval": final_eval}


def _evaluate_and_write(config, variables, workdir, step, writer, predict_fn, print_table=False):
    metrics, results, _ = evaluate_detections(config, variables, eval_frames(config), predict_fn)
    result = summary(metrics)
    writer.write({"step": step, "eval": result})
    if jax.process_index() == 0:
        with open(os.path.join(workdir, f"eval_{step}.json"), "w") as f:
            json.dump(_jsonable(metrics), f, indent=1)
        detection.save_results(os.path.join(workdir, f"results_{step}.json"), results)
        if print_table:
            print(detection.format_table(metrics), flush=True)
            if "segmentation_iou" in metrics:
                iou = metrics["segmentation_iou"]
                print("BEV IoU  " + "  ".join(f"{k} {v:.3f}" for k, v in iou.items()), flush=True)
    return result


def _jsonable(value):
    if isinstance(value, Mapping):
        return {str(k): _jsonable(v) for k, v in value.items()}
    if isinstance(value, (list, tuple)):
        return [_jsonable(v) for v in value]
    if isinstance(value, np.ndarray):
        return value.tolist()
    if isinstance(value, (np.floating, np.integer)):
        return value.item()
    return value


def quiet_logs() -> None:
    """orbax logs every save at INFO; keep WARNING unless --verbosity was given."""
    if not flags.FLAGS["verbosity"].present:
        logging.set_verbosity(logging.WARNING)


def main(argv):
    if len(argv) > 1:
        raise app.UsageError(f"unexpected arguments: {argv[1:]}")
    config = _CONFIG.value
    if config is None or _WORKDIR.value is None:
        raise app.UsageError("--config and --workdir are required")
    if _DISTRIBUTED.value:
        config.parallel.distributed = True
    if _ALLOW_RANDOM_BACKBONE.value:
        config.train.allow_random_backbone = True
    quiet_logs()
    result = train_and_evaluate(config, _WORKDIR.value, init_from=_INIT_FROM.value)
    print(json.dumps({"step": result["step"], "eval": result["eval"]}), flush=True)


if __name__ == "__main__":
    app.run(main)
