"""Evaluate detections with the official nuScenes metrics and print the paper's table.

  # A result file against a nuScenes-format dataset (tables under ROOT/VERSION/):
  python -m experiments.evaluate --results results.json --gt /data/nuscenes \
      --version v1.0-trainval --split val --out_dir /tmp/eval
  # ... or against a GT file in the result format (+ num_pts, optional ego_translations):
  python -m experiments.evaluate --results results.json --gt gt.json --out_dir /tmp/eval
  # A training checkpoint, run over the held-out split of its config's data:
  python -m experiments.evaluate --config experiments/configs/synthetic.py:nano \
      --checkpoint runs/demo/temporal/checkpoints --out_dir /tmp/eval

Writes `metrics.json` (NaN as null) and `metrics.md` into --out_dir and prints the
plain-text table (NDS, mAP, mATE, mASE, mAOE, mAVE, mAAE and per class). With
--visibility also the recall by visibility bin (needs `visibility` in the GT).

Does the model read its cameras? `--blank_images` evaluates the checkpoint with every
camera image replaced by mid-grey: a model that uses its images falls towards the
untrained score, one that has only learned a prior of where objects sit keeps its score.

Robustness to camera extrinsics (paper appendix): `--extrinsics_noise=1,2,3,4` evaluates
the checkpoint again at each noise level (`bevjax.eval.robustness`: every frame's
cameras get fresh rotation / translation noise, seeded by --noise_seed) and prints NDS /
mAP per level next to the clean evaluation (in metrics.json / metrics.md too).
"""

from __future__ import annotations

import json
import math
import os
from collections.abc import Iterable, Mapping
from typing import Any

import numpy as np
from absl import app, flags

from bevjax import checkpoint as checkpoint_lib
from bevjax.eval import detection as det
from bevjax.eval import robustness
from bevjax.eval import visibility as visibility_lib
from experiments import train as train_script  # defines --config (FILE.py:PRESET)

flags.DEFINE_string("results", None, "Result file (official nuScenes detection format).")
flags.DEFINE_string("checkpoint", None, "Checkpoint directory (instead of --results).")
flags.DEFINE_string("gt", None, "nuScenes-format root directory, or a GT .json file.")
flags.DEFINE_string("version", "v1.0-trainval", "nuScenes version (with a root --gt).")
flags.DEFINE_string("split", "val", "Split name (with a root --gt); '' for all scenes.")
flags.DEFINE_string("out_dir", None, "Where metrics.json and metrics.md go.")
flags.DEFINE_bool("visibility", False, "Also report recall by visibility bin.")
flags.DEFINE_bool(
    "blank_images", False, "With --checkpoint: replace every camera image by mid-grey (128)."
)
flags.DEFINE_list(
    "extrinsics_noise", [], "With --checkpoint: also evaluate at these noise levels (1,2,3,4)."
)
flags.DEFINE_integer("noise_seed", 0, "Seed of the extrinsics noise.")
FLAGS = flags.FLAGS


def gt_from_frames(
    frames: Iterable[Mapping[str, Any]],
) -> tuple[dict[str, list[dict[str, Any]]], dict[str, list[float]]]:
    """Source frames -> (GT in the result format with num_pts / visibility, ego positions).

    Each frame needs `sample_token`, `bev2global [4, 4]`, `ego_translation [3]`,
    `gt_boxes [M, 9]` (BEV frame), `gt_labels [M]` (-1 padding); `gt_attrs`,
    `gt_num_pts`, `gt_visibility` [M] are used where present. The boxes pass the same
    BEV -> global conversion as the detections (`detection.boxes_to_global`).
    """
    gt, ego = {}, {}
    for frame in frames:
        for key in ("sample_token", "bev2global", "ego_translation", "gt_boxes", "gt_labels"):
            if key not in frame:
                raise ValueError(f"frame {frame.get('sample_token', '?')!r} has no {key!r}")
        token = str(frame["sample_token"])
        gt[token] = det.gt_to_result_format(
            frame["gt_boxes"],
            frame["gt_labels"],
            frame["bev2global"],
            token,
            gt_attrs=frame.get("gt_attrs"),
            gt_num_pts=frame.get("gt_num_pts"),
            gt_visibility=frame.get("gt_visibility"),
        )
        ego[token] = [float(v) for v in frame["ego_translation"]]
    return gt, ego


def _source_frames(source) -> Iterable[Mapping[str, Any]]:
    # Prefer an annotation-only accessor (no image decoding) where the source has one.
    read = getattr(source, "annotations", None) or source.__getitem__
    for i in range(len(source)):
        yield read(i)


def load_gt(path: str, version: str, split: str | None):
    """GT and ego positions from a nuScenes root (directory) or a GT json file."""
    if os.path.isdir(path):
        from bevjax.data.nuscenes import NuScenesSource  # only needed for a dataset root

        source = NuScenesSource(path, version, split or None)
        return gt_from_frames(_source_frames(source))
    if os.path.isfile(path):
        return det.load_gt_json(path)
    raise ValueError(f"--gt {path!r} is neither a dataset directory nor a file")


def _json_safe(value):
    if isinstance(value, float) and not math.isfinite(value):
        return None
    if isinstance(value, Mapping):
        return {str(k): _json_safe(v) for k, v in value.items()}
    if isinstance(value, (list, tuple)):
        return [_json_safe(v) for v in value]
    return value


def write_report(result: Mapping[str, Any], out_dir: str, extra: Mapping | None = None) -> None:
    """metrics.json (NaN -> null) and metrics.md into out_dir."""
    os.makedirs(out_dir, exist_ok=True)
    payload = dict(result) | (dict(extra) if extra else {})
    with open(os.path.join(out_dir, "metrics.json"), "w") as f:
        json.dump(_json_safe(payload), f, indent=2)
    markdown = det.format_markdown(result)
    if extra and "visibility" in extra:
        bins = extra["visibility"]["recall"]
        markdown += "\n| visibility | " + " | ".join(bins) + " |\n|---|" + "---|" * len(bins) + "\n"
        markdown += "| recall | " + " | ".join(f"{v:.3f}" for v in bins.values()) + " |\n"
    if extra and "robustness" in extra:
        markdown += "\n| extrinsics noise level | NDS | mAP |\n|---|---|---|\n"
        for level, m in extra["robustness"].items():
            markdown += f"| {level} | {m['NDS']:.3f} | {m['mAP']:.3f} |\n"
    with open(os.path.join(out_dir, "metrics.md"), "w") as f:
        f.write(markdown)


def evaluate_result_file(
    results_path: str, gt_path: str, version: str, split: str | None, with_visibility: bool
) -> tuple[dict[str, Any], dict[str, Any]]:
    """(detection metrics, extras) of a result file against a GT source."""
    results, _ = det.load_results(results_path)
    gt, ego = load_gt(gt_path, version, split)
    # The devkit scores every GT sample; a sample the detector skipped has no boxes.
    unknown = [t for t in results if t not in gt]
    if unknown:
        raise ValueError(f"{results_path}: sample {unknown[0]!r} is not in the GT ({gt_path})")
    # The file's sample order decides score ties, as in the devkit.
    pred = dict(results) | {t: [] for t in gt if t not in results}
    metrics = det.evaluate(gt, pred, ego)
    extra = {}
    if with_visibility:
        extra["visibility"] = visibility_lib.recall_by_visibility(gt, pred, ego)
    return metrics, extra


def evaluate_checkpoint(
    checkpoint: str,
    config,
    split: str | None,
    blank: bool = False,
    noise_level: float = 0.0,
    noise_seed: int = 0,
):
    """Stream the held-out frames of `config.data` through the checkpoint's model (the
    history state carried frame to frame) and score them like `evaluate_result_file`;
    `blank` feeds grey images instead (`experiments.train.blank_images`); `noise_level`
    > 0 perturbs every frame's extrinsics (`robustness.perturb_frame`, numpy Generator
    seeded by `noise_seed`).

    Returns (metrics, extra) where extra holds the restored step and the detections in
    the result format (written as results.json next to the metrics).
    """
    variables, step = checkpoint_lib.load_variables(checkpoint, config)
    frames = train_script.eval_frames(config, split or "val")
    if blank:
        frames = train_script.blank_images(frames)
    if noise_level:
        rng = np.random.default_rng(noise_seed)
        frames = (robustness.perturb_frame(f, float(noise_level), rng) for f in frames)
    metrics, results, _ = train_script.evaluate_detections(config, variables, frames)
    extra = {"checkpoint_step": step, "results": results, "blank_images": blank}
    if noise_level:
        extra["extrinsics_noise"] = {"level": float(noise_level), "seed": noise_seed}
    return metrics, extra


def main(argv):
    del argv
    if bool(FLAGS.results) == bool(FLAGS.checkpoint):
        raise app.UsageError("give exactly one of --results or --checkpoint")
    split = FLAGS.split or None
    if FLAGS.checkpoint:
        if FLAGS.config is None:
            raise app.UsageError("--checkpoint needs --config FILE.py:PRESET (the model and data)")
        metrics, extra = evaluate_checkpoint(
            FLAGS.checkpoint, FLAGS.config, split, FLAGS.blank_images
        )
        results = extra.pop("results")
        noisy = {}
        for level in FLAGS.extrinsics_noise:
            level_metrics, _ = evaluate_checkpoint(
                FLAGS.checkpoint, FLAGS.config, split, FLAGS.blank_images, float(level),
                FLAGS.noise_seed,
            )  # fmt: skip
            noisy[level] = {k: float(level_metrics[k]) for k in ("NDS", "mAP")}
        if noisy:
            extra["robustness"] = {"0": {k: float(metrics[k]) for k in ("NDS", "mAP")}, **noisy}
    else:
        if FLAGS.extrinsics_noise:
            raise app.UsageError("--extrinsics_noise needs --checkpoint (it changes the inputs)")
        if FLAGS.blank_images:
            raise app.UsageError("--blank_images needs --checkpoint (it changes the inputs)")
        if not FLAGS.gt:
            raise app.UsageError("--gt is required (nuScenes root or GT json)")
        metrics, extra = evaluate_result_file(
            FLAGS.results, FLAGS.gt, FLAGS.version, split, FLAGS.visibility
        )
        results = None
    print(det.format_table(metrics))
    if "visibility" in extra:
        recall = extra["visibility"]["recall"]
        print("\nrecall by visibility: " + "  ".join(f"{k}: {v:.3f}" for k, v in recall.items()))
    if "robustness" in extra:
        print("\nextrinsics noise level: " + "  ".join(
            f"{level}: NDS {m['NDS']:.3f} mAP {m['mAP']:.3f}"
            for level, m in extra["robustness"].items()
        ))  # fmt: skip
    if FLAGS.out_dir:
        write_report(metrics, FLAGS.out_dir, extra)
        if results is not None:
            det.save_results(os.path.join(FLAGS.out_dir, "results.json"), results)
        print(f"\nwrote {FLAGS.out_dir}/metrics.json and metrics.md")


if __name__ == "__main__":
    app.run(main)
