"""Evaluate detections with the official nuScenes metrics and print the paper's table.

  # A result file against a nuScenes-format dataset (tables under ROOT/VERSION/):
  python -m experiments.evaluate --results results.json --gt /data/nuscenes \
      --version v1.0-trainval --split val --out_dir /tmp/eval
  # ... or against a GT file in the result format (+ num_pts, optional ego_translations):
  python -m experiments.evaluate --results results.json --gt gt.json --out_dir /tmp/eval
  # A training checkpoint, run over the held-out split of its config's data:
  python -m experiments.evaluate --config experiments/configs/synthetic.py:nano \
      --checkpoint runs/demo/temporal/checkpoints --out_dir /tmp/eval

A Waymo config (`bevjax.config.waymo_config`, experiments/configs/table_waymo.py) adds
the paper's Table 2 numbers of the vehicle class: Waymo 3D AP / APH at IoU 0.5 and 0.7
for LEVEL_1 and LEVEL_2, and the nuScenes AP, ATE, ASE, AOE with NDS-dagger:

  python -m experiments.evaluate --config experiments/configs/table_waymo.py:5cam \
      --config.data.root=/data/waymo_v2 --checkpoint runs/waymo/5cam/checkpoints \
      --out_dir /tmp/eval

Flags, wiring and printing only (`bevjax.evaluate` does the work). Writes
`metrics.json` (NaN as null) and `metrics.md` into --out_dir and prints the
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

import os

from absl import app, flags
from ml_collections import config_flags

from bevjax import evaluate as evaluate_lib
from bevjax.eval import detection as det

config_flags.DEFINE_config_file("config", None, "With --checkpoint: the config (FILE.py:PRESET).")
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
flags.DEFINE_bool(
    "history", True, "With --checkpoint: carry the BEV state frame to frame (False: zeroed)."
)
flags.DEFINE_bool(
    "zero_velocity", False, "With --checkpoint: score the detections with vx = vy = 0."
)
flags.DEFINE_integer(
    "history_frames",
    None,
    "With --checkpoint: rebuild each frame's state from only the "
    "k frames before it (a training clip's depth; default: the whole stream).",
)
FLAGS = flags.FLAGS


def main(argv):
    del argv
    if bool(FLAGS.results) == bool(FLAGS.checkpoint):
        raise app.UsageError("give exactly one of --results or --checkpoint")
    split = FLAGS.split or None
    if FLAGS.out_dir:  # before the evaluation: a read-only --out_dir fails at once
        evaluate_lib.check_writable(FLAGS.out_dir)
    if FLAGS.checkpoint:
        if FLAGS.config is None:
            raise app.UsageError("--checkpoint needs --config FILE.py:PRESET (the model and data)")
        controls = {
            "history": FLAGS.history,
            "zero_velocity": FLAGS.zero_velocity,
            "history_frames": FLAGS.history_frames,
        }
        metrics, extra = evaluate_lib.evaluate_checkpoint(
            FLAGS.checkpoint, FLAGS.config, split, FLAGS.blank_images, **controls
        )
        results = extra.pop("results")
        noisy = {}
        for level in FLAGS.extrinsics_noise:
            level_metrics, _ = evaluate_lib.evaluate_checkpoint(
                FLAGS.checkpoint, FLAGS.config, split, FLAGS.blank_images, float(level),
                FLAGS.noise_seed, **controls,
            )  # fmt: skip
            noisy[level] = {k: float(level_metrics[k]) for k in ("NDS", "mAP")}
        if noisy:
            extra["robustness"] = {"0": {k: float(metrics[k]) for k in ("NDS", "mAP")}, **noisy}
    else:
        if FLAGS.extrinsics_noise:
            raise app.UsageError("--extrinsics_noise needs --checkpoint (it changes the inputs)")
        if FLAGS.blank_images:
            raise app.UsageError("--blank_images needs --checkpoint (it changes the inputs)")
        if not FLAGS.history or FLAGS.zero_velocity or FLAGS.history_frames is not None:
            raise app.UsageError(
                "--nohistory / --zero_velocity / --history_frames need --checkpoint"
            )
        if not FLAGS.gt:
            raise app.UsageError("--gt is required (nuScenes root or GT json)")
        metrics, extra = evaluate_lib.evaluate_result_file(
            FLAGS.results, FLAGS.gt, FLAGS.version, split, FLAGS.visibility
        )
        results = None
    print(det.format_table(metrics))
    if "waymo" in metrics:  # a Waymo config (config.eval.waymo_metrics): paper Table 2
        print("\n" + evaluate_lib.format_waymo(metrics["waymo"]))
    if "visibility" in extra:
        recall = extra["visibility"]["recall"]
        print("\nrecall by visibility: " + "  ".join(f"{k}: {v:.3f}" for k, v in recall.items()))
    if "robustness" in extra:
        print("\nextrinsics noise level: " + "  ".join(
            f"{level}: NDS {m['NDS']:.3f} mAP {m['mAP']:.3f}"
            for level, m in extra["robustness"].items()
        ))  # fmt: skip
    if FLAGS.out_dir:
        evaluate_lib.write_report(metrics, FLAGS.out_dir, extra)
        if results is not None:
            det.save_results(os.path.join(FLAGS.out_dir, "results.json"), results)
        print(f"\nwrote {FLAGS.out_dir}/metrics.json and metrics.md")


if __name__ == "__main__":
    app.run(main)
