"""Evaluation over a split: frames streamed through `predict`, scored by `bevjax.eval`.

    metrics, results, _ = evaluate_detections(config, variables, eval_frames(config))
    print(detection.format_table(metrics))

`bevjax.eval` holds the metrics themselves (numpy only, no model); this module is the
loop around them that needs the model: the held-out frames of a config's data, the
history state carried frame to frame, GT and detections converted to the nuScenes
result format, BEV IoU where the frames carry map masks, and the reports written from
the metrics. `experiments.train`, `experiments.evaluate`, `experiments.sweep` and the
demo all evaluate through it.
"""

from __future__ import annotations

import json
import math
import os
from collections.abc import Iterable, Iterator, Mapping
from typing import Any

import jax
import ml_collections
import numpy as np

from bevjax import constants
from bevjax import predict as predict_lib
from bevjax.eval import detection, segmentation
from bevjax.eval import visibility as visibility_lib


# ------------------------------------------------------------------------------ frames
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


def frame_gt(frame: Mapping[str, Any]) -> list[dict[str, Any]]:
    """One frame's GT boxes in the result format (with num_pts / visibility / attributes
    where the frame has them), through the same BEV -> global conversion as detections.

    The frame needs `sample_token`, `bev2global [4, 4]`, `gt_boxes [M, 9]` (BEV frame),
    `gt_labels [M]` (-1 padding); `gt_attrs`, `gt_num_pts`, `gt_visibility` [M] are used
    where present.
    """
    for key in ("sample_token", "bev2global", "gt_boxes", "gt_labels"):
        if key not in frame:
            raise ValueError(f"frame {frame.get('sample_token', '?')!r} has no {key!r}")
    return detection.gt_to_result_format(
        frame["gt_boxes"],
        frame["gt_labels"],
        np.asarray(frame["bev2global"], np.float64),
        str(frame["sample_token"]),
        gt_attrs=frame.get("gt_attrs"),
        gt_num_pts=frame.get("gt_num_pts"),
        gt_visibility=frame.get("gt_visibility"),
    )


def gt_from_frames(
    frames: Iterable[Mapping[str, Any]],
) -> tuple[dict[str, list[dict[str, Any]]], dict[str, list[float]]]:
    """Source frames (unbatched) -> (GT in the result format, ego positions {token: [3]}).

    Each frame needs what `frame_gt` needs and `ego_translation [3]` (global).
    """
    gt, ego = {}, {}
    for frame in frames:
        if "ego_translation" not in frame:
            raise ValueError(f"frame {frame.get('sample_token', '?')!r} has no 'ego_translation'")
        token = str(frame["sample_token"])
        gt[token] = frame_gt(frame)
        ego[token] = [float(v) for v in frame["ego_translation"]]
    return gt, ego


# ------------------------------------------------------------------------ detections
def evaluate_detections(
    config: ml_collections.ConfigDict,
    variables: Mapping[str, Any],
    frames: Iterable[Mapping[str, np.ndarray]],
    predict_fn=None,
    keep_frames: int = 0,
    *,
    history: bool = True,
    zero_velocity: bool = False,
    history_frames: int | None = None,
) -> tuple[dict[str, Any], dict[str, list], list[tuple[dict, dict]]]:
    """Stream `frames` (batches of one [1, ...], the history state carried) through
    `predict` and score them with the nuScenes detection metrics (+ BEV IoU where the
    frames carry `gt_seg` and the model a segmentation head).

    Two controls of the temporal design: `history=False` starts every frame from an
    empty state (the history zeroed: a model that reads it must get worse);
    `zero_velocity=True` scores the detections with vx = vy = 0 (a model whose mAVE is no
    better than that carries no velocity information). A third, `history_frames=k`,
    rebuilds each frame's state from an empty one through only the k frames before it
    (what a training clip of k + 1 frames shows the model; None: the whole stream, 0: the
    same as `history=False`), which tells whether a model trained on short clips suffers
    from the longer history it streams at test time.

    Returns (metrics of `bevjax.eval.detection.evaluate`, detections in the result
    format, the first `keep_frames` (frame, detections) pairs for pictures).
    """
    predict_fn = predict_fn or predict_lib.make_predict_fn(config)
    empty_state = predict_lib.init_state(config, 1)
    if history_frames is not None and history_frames < 0:
        raise ValueError(f"history_frames must be >= 0 or None, got {history_frames}")
    state = empty_state
    recent: list[dict] = []  # the model inputs of the last `history_frames` frames
    results, gt, ego_translations, kept = {}, {}, {}, []
    seg_iou = segmentation.BEVIoU(threshold=float(config.eval.segmentation_threshold))
    waymo_frames = [] if config.eval.get("waymo_metrics", False) else None
    for batch in frames:
        inputs = predict_lib.model_inputs(batch)
        if not history:
            state = empty_state
        elif history_frames is not None:
            # (the state resets itself where `recent` crosses a scene start)
            state = empty_state
            for earlier in recent:
                _, state = predict_fn(variables, state, earlier)
            recent = (recent + [inputs])[-history_frames:] if history_frames else []
        detections, state = predict_fn(variables, state, inputs)
        detections = jax.tree.map(lambda x: np.asarray(x)[0], detections)
        if zero_velocity:
            detections["boxes"] = detections["boxes"].copy()
            detections["boxes"][:, 7:9] = 0.0
        frame = {k: np.asarray(v)[0] for k, v in batch.items()}
        if "seg" in detections and "gt_seg" in frame:
            seg_iou.update(detections["seg"][None], frame["gt_seg"][None].astype(bool))
        token = str(frame["sample_token"])
        bev2global = np.asarray(frame["bev2global"], np.float64)
        results.update(detection.to_result_json(detections, bev2global, token))
        gt[token] = frame_gt(frame)
        if "ego_translation" in frame:
            ego_translations[token] = np.asarray(frame["ego_translation"], np.float64).tolist()
        if waymo_frames is not None:
            waymo_frames.append(waymo_frame(frame, detections))
        if len(kept) < keep_frames:
            kept.append((dict(frame), detections))
    if not gt:
        raise ValueError("evaluation: no held-out frames (check config.data and the split)")
    metrics = detection.evaluate(
        gt, results, ego_translations or None, config=detection_config(config)
    )
    if seg_iou.num_samples:
        metrics["segmentation_iou"] = seg_iou.compute()
    if waymo_frames is not None:
        metrics["waymo"] = waymo_metrics(
            waymo_frames, metrics, tuple(config.eval.get("waymo_iou", (0.5, 0.7)))
        )
    return metrics, results, kept


# ------------------------------------------------------------------ Waymo (paper Table 2)
WAYMO_CLASS = 0  # the vehicle class, labelled 'car' (SPEC 6 index 0) by the Waymo reader


def waymo_frame(frame: Mapping[str, Any], detections: Mapping[str, np.ndarray]) -> dict:
    """One frame's vehicle GT and detections for `waymo_metrics` (BEV frame).

    GT: the boxes of label 0 with at least one LiDAR point (the toolkit ignores empty
    ones), `gt [G, 9]` and `level [G]` (Waymo difficulty 1 / 2; 1 where the frame has
    none). Detections: `pred [P, 9]`, `score [P]` of label 0 (and `valid`)."""
    labels = np.asarray(frame["gt_labels"])
    keep = labels == WAYMO_CLASS
    if "gt_num_pts" in frame:
        keep &= np.asarray(frame["gt_num_pts"]) != 0
    level = np.asarray(frame.get("gt_difficulty", np.ones_like(labels)))[keep]
    mine = np.asarray(detections["labels"]) == WAYMO_CLASS
    if "valid" in detections:
        mine &= np.asarray(detections["valid"], bool)
    return {
        "gt": np.asarray(frame["gt_boxes"], np.float64)[keep],
        "level": np.where(level == 2, 2, 1),
        "pred": np.asarray(detections["boxes"], np.float64)[mine],
        "score": np.asarray(detections["scores"], np.float64)[mine],
    }


def waymo_metrics(
    frames: list[dict], nuscenes: Mapping[str, Any], iou_thresholds=(0.5, 0.7)
) -> dict[str, float]:
    """The paper's Table 2 numbers of the vehicle class.

    Waymo metrics (`bevjax.eval.waymo.average_precision`): 'L1/AP@t', 'L1/APH@t' and
    'L2/AP@t', 'L2/APH@t'. Detections match against all GT boxes at both levels; L1
    misses only its LEVEL_1 boxes, so a detection of a LEVEL_2 box is a true positive
    at L1 too and an unseen LEVEL_2 box costs only L2 (the toolkit's rule); 'L1/num_gt'
    counts the LEVEL_1 boxes.
    nuScenes metrics of the same class ('car' of `nuscenes['per_class']`): 'AP', 'ATE',
    'ASE', 'AOE' and 'NDS_dagger', the paper's NDS with ATE and AAE set to 1:
    (5 AP + (1 - ASE) + (1 - AOE) + (1 - AVE)) / 10, each TP term at least 0 (AVE NaN,
    where the data has no velocities, scores 0).
    """
    from bevjax.eval import waymo as waymo_eval

    out: dict[str, float] = {}
    for level in (1, 2):
        ap = waymo_eval.average_precision(
            [f["gt"] for f in frames],
            [f["pred"] for f in frames],
            [f["score"] for f in frames],
            iou_thresholds,
            gt_counted=[f["level"] <= level for f in frames],
        )
        for t in iou_thresholds:
            out[f"L{level}/AP@{t}"] = ap[f"AP@{t}"]
            out[f"L{level}/APH@{t}"] = ap[f"APH@{t}"]
        out[f"L{level}/num_gt"] = ap["num_gt"]
    car = nuscenes["per_class"]["car"]
    for key in ("AP", "ATE", "ASE", "AOE", "AVE"):
        out[key] = float(car[key])
    scores = [
        max(0.0, 1.0 - v) if math.isfinite(v) else 0.0 for v in (car["ASE"], car["AOE"], car["AVE"])
    ]
    out["NDS_dagger"] = (5.0 * out["AP"] + sum(scores)) / 10.0
    return out


def detection_config(config: ml_collections.ConfigDict) -> detection.DetectionConfig:
    """`config.eval.detection` as the metrics' `DetectionConfig` (detection_cvpr_2019 by
    default)."""
    knobs = dict(config.eval.detection)
    knobs["dist_ths"] = tuple(knobs["dist_ths"])
    return detection.DetectionConfig(**knobs)


def summary(metrics: Mapping[str, Any]) -> dict[str, float]:
    """The headline numbers: `constants.METRIC_KEYS` (+ IoU_<class> with segmentation)."""
    out = {k: float(metrics[k]) for k in constants.METRIC_KEYS}
    if "waymo" in metrics:
        out.update({f"waymo/{k}": float(v) for k, v in metrics["waymo"].items()})
    if "segmentation_iou" in metrics:
        out.update({f"IoU_{k}": float(v) for k, v in metrics["segmentation_iou"].items()})
    return out


def evaluate_checkpoint(
    checkpoint: str,
    config: ml_collections.ConfigDict,
    split: str | None,
    blank: bool = False,
    noise_level: float = 0.0,
    noise_seed: int = 0,
    *,
    history: bool = True,
    zero_velocity: bool = False,
    history_frames: int | None = None,
) -> tuple[dict[str, Any], dict[str, Any]]:
    """Stream the held-out frames of `config.data` through the checkpoint's model (the
    history state carried frame to frame) and score them; `blank` feeds grey images
    instead (`blank_images`); `noise_level` > 0 perturbs every frame's extrinsics
    (`robustness.perturb_frame`, numpy Generator seeded by `noise_seed`); `history`,
    `zero_velocity` and `history_frames` are the controls of `evaluate_detections`.

    Returns (metrics, extra): extra holds the restored step and the detections in the
    result format.
    """
    from bevjax import checkpoint as checkpoint_lib
    from bevjax.eval import robustness

    variables, step = checkpoint_lib.load_variables(checkpoint, config)
    frames = eval_frames(config, split or "val")
    if blank:
        frames = blank_images(frames)
    if noise_level:
        rng = np.random.default_rng(noise_seed)
        frames = (robustness.perturb_frame(f, float(noise_level), rng) for f in frames)
    metrics, results, _ = evaluate_detections(
        config,
        variables,
        frames,
        history=history,
        zero_velocity=zero_velocity,
        history_frames=history_frames,
    )
    extra = {"checkpoint_step": step, "results": results, "blank_images": blank}
    if not history or zero_velocity or history_frames is not None:
        extra["controls"] = {
            "history": history,
            "zero_velocity": zero_velocity,
            "history_frames": history_frames,
        }
    if noise_level:
        extra["extrinsics_noise"] = {"level": float(noise_level), "seed": noise_seed}
    return metrics, extra


# ------------------------------------------------------------------------ result files
def _source_frames(source) -> Iterable[Mapping[str, Any]]:
    # Prefer an annotation-only accessor (no image decoding) where the source has one.
    read = getattr(source, "annotations", None) or source.__getitem__
    for i in range(len(source)):
        yield read(i)


def load_gt(path: str, version: str, split: str | None):
    """GT and ego positions from a nuScenes root (directory) or a GT json file."""
    if os.path.isdir(path):
        from bevjax.data.nuscenes import NuScenesSource  # only needed for a dataset root

        return gt_from_frames(_source_frames(NuScenesSource(path, version, split or None)))
    if os.path.isfile(path):
        return detection.load_gt_json(path)
    raise ValueError(f"--gt {path!r} is neither a dataset directory nor a file")


def evaluate_result_file(
    results_path: str, gt_path: str, version: str, split: str | None, with_visibility: bool
) -> tuple[dict[str, Any], dict[str, Any]]:
    """(detection metrics, extras) of a result file against a GT source."""
    results, _ = detection.load_results(results_path)
    gt, ego = load_gt(gt_path, version, split)
    # The devkit refuses a result file whose samples are not exactly the split's: a file
    # that covers a few samples would otherwise score near 0 without a word.
    unknown = [t for t in results if t not in gt]
    if unknown:
        raise ValueError(f"{results_path}: sample {unknown[0]!r} is not in the GT ({gt_path})")
    missing = [t for t in gt if t not in results]
    if missing:
        raise ValueError(
            f"{results_path}: covers {len(results)} of the {len(gt)} GT samples ({gt_path}); "
            f"e.g. no entry for {missing[0]!r} (a sample without detections needs an empty list)"
        )
    # The file's sample order decides score ties, as in the devkit.
    pred = dict(results)
    metrics = detection.evaluate(gt, pred, ego)
    extra = {}
    if with_visibility:
        extra["visibility"] = visibility_lib.recall_by_visibility(gt, pred, ego)
    return metrics, extra


# ------------------------------------------------------------------------------ reports
def to_json(value: Any, nan_as_null: bool = False) -> Any:
    """`value` with numpy arrays / scalars as Python lists / numbers (and, with
    `nan_as_null`, non-finite floats as None, for strict JSON readers)."""
    if isinstance(value, Mapping):
        return {str(k): to_json(v, nan_as_null) for k, v in value.items()}
    if isinstance(value, (list, tuple)):
        return [to_json(v, nan_as_null) for v in value]
    if isinstance(value, np.ndarray):
        return to_json(value.tolist(), nan_as_null)
    if isinstance(value, (np.floating, np.integer)):
        value = value.item()
    if nan_as_null and isinstance(value, float) and not math.isfinite(value):
        return None
    return value


def check_writable(directory: str) -> None:
    """Create `directory` if needed and check that files can be written there (before a
    long evaluation, not after it)."""
    try:
        os.makedirs(directory, exist_ok=True)
        probe = os.path.join(directory, f".write-probe.{os.getpid()}")
        with open(probe, "w"):
            pass
        os.remove(probe)
    except OSError as error:
        raise OSError(f"{directory}: cannot write the reports there ({error})") from None


def write_atomically(path: str, text: str) -> None:
    """Write `text` to `path` through a temporary file and a rename, so a kill mid-write
    leaves the old file (or none), never a truncated one."""
    tmp = f"{path}.tmp.{os.getpid()}"
    with open(tmp, "w") as f:
        f.write(text)
    os.replace(tmp, path)


def report_markdown(metrics: Mapping[str, Any], extra: Mapping[str, Any] | None = None) -> str:
    """The metrics table in Markdown, + recall by visibility and the extrinsics-noise
    levels where `extra` has them."""
    markdown = detection.format_markdown(metrics)
    if "waymo" in metrics:
        markdown += "\n" + format_waymo(metrics["waymo"], markdown=True)
    extra = extra or {}
    if "visibility" in extra:
        bins = extra["visibility"]["recall"]
        markdown += "\n| visibility | " + " | ".join(bins) + " |\n|---|" + "---|" * len(bins) + "\n"
        markdown += "| recall | " + " | ".join(f"{v:.3f}" for v in bins.values()) + " |\n"
    if "robustness" in extra:
        markdown += "\n| extrinsics noise level | NDS | mAP |\n|---|---|---|\n"
        for level, m in extra["robustness"].items():
            markdown += f"| {level} | {m['NDS']:.3f} | {m['mAP']:.3f} |\n"
    return markdown


def format_waymo(waymo: Mapping[str, float], markdown: bool = False) -> str:
    """The paper's Table 2 columns: APH at each IoU for L1 / L2, then NDS-dagger, AP, ATE,
    ASE, AOE of the vehicle class (plain text, or a Markdown table)."""
    keys = [k for k in waymo if "/APH@" in k] + ["NDS_dagger", "AP", "ATE", "ASE", "AOE"]
    values = [f"{float(waymo[k]):.3f}" for k in keys]
    if markdown:
        return (
            "| " + " | ".join(keys) + " |\n|" + "---|" * len(keys) + "\n| "
            + " | ".join(values) + " |\n"
        )  # fmt: skip
    return "Waymo (vehicle):\n" + "\n".join(
        f"  {k:>12}  {v}" for k, v in zip(keys, values, strict=True)
    )


def write_report(metrics: Mapping[str, Any], out_dir: str, extra: Mapping | None = None) -> None:
    """metrics.json (NaN -> null) and metrics.md into out_dir."""
    os.makedirs(out_dir, exist_ok=True)
    payload = dict(metrics) | (dict(extra) if extra else {})
    write_atomically(
        os.path.join(out_dir, "metrics.json"), json.dumps(to_json(payload, True), indent=2)
    )
    write_atomically(os.path.join(out_dir, "metrics.md"), report_markdown(metrics, extra))
