r"""`make demo`: BEVFormer nano learns the synthetic world on a CPU, end to end.

  python -m experiments.demo [--demo_steps=N] [--demo_static] [--demo_fresh]

1. Generates the synthetic dataset (10 scenes x 30 keyframes x 6 cameras, 224x126) into
   data/synthetic_nano, or reuses it.
2. Scores the untrained nano model on the held-out scenes (the baseline NDS).
3. Trains nano (temporal, clips of 2 frames; detection and map segmentation jointly)
   for `--demo_steps` steps (about 7.5 minutes on 2 cores), then evaluates it (nuScenes
   metrics and BEV IoU), and once more with every camera blanked to grey: the check
   that the score comes from the images.
4. With --demo_static, also trains the static variant (BEVFormer-S:
   `model.temporal=False`, single frames) for the same number of steps (about 6 more
   minutes), then evaluates it: the paper's temporal vs static mAVE comparison.
5. Writes runs/demo/: summary.json / summary.md (the numbers), the runs (temporal/ and
   static/: metrics.jsonl, eval_*.json, results_*.json, checkpoints), detections.png (a
   held-out frame: six cameras and the BEV, detections vs GT) and detections.mcap (the
   detections of a held-out scene over its camera streams).

A rerun reuses the finished checkpoints (only the evaluations run again; a rerun with
another --demo_steps is refused, as its runs hold another config); --demo_fresh
starts over.
"""

from __future__ import annotations

import json
import os
import shutil
import time

import jax
import numpy as np
from absl import app, flags

from bevjax import checkpoint as checkpoint_lib
from bevjax import config as config_lib
from bevjax import constants, data, loop, viz
from bevjax import evaluate as evaluate_lib
from bevjax import predict as predict_lib
from bevjax.data import splits
from bevjax.eval import detection

_STEPS = flags.DEFINE_integer("demo_steps", 1200, "Training steps of each model.")
_WORKDIR = flags.DEFINE_string("demo_workdir", "runs/demo", "Output directory.")
_FRESH = flags.DEFINE_bool("demo_fresh", False, "Delete earlier demo runs first.")
_STATIC = flags.DEFINE_bool(
    "demo_static", False, "Also train the static model (temporal vs static mAVE)."
)

SUMMARY_KEYS = constants.METRIC_KEYS


def _configs(steps: int):
    """The temporal and the static nano (single frames: no history to build)."""
    temporal = config_lib.synthetic_config("nano", steps=steps)
    static = config_lib.synthetic_config("nano_static", steps=steps)
    for config in (temporal, static):
        config.train.checkpoint_every = max(steps // 2, 1)
    return temporal, static


def _figure(config, variables, path: str, history_frames: int = 5) -> None:
    """A held-out frame after `history_frames` frames of its scene (history warm)."""
    predict = predict_lib.make_predict_fn(config)
    state = predict_lib.init_state(config, 1)
    for index, batch in enumerate(evaluate_lib.eval_frames(config)):
        detections, state = predict(variables, state, predict_lib.model_inputs(batch))
        if index == history_frames:
            frame = {k: np.asarray(v)[0] for k, v in batch.items()}
            detections = jax.tree.map(lambda x: np.asarray(x)[0], detections)
            keep = detections["valid"]
            scores = detections["scores"][keep]
            # The 20 most confident detections (at least 0.05): a young model's scores
            # are low, a fixed threshold could show nothing.
            threshold = max(float(np.sort(scores)[-20]) if len(scores) >= 20 else 0.0, 0.05)
            image = viz.detection_figure(
                frame, detections["boxes"][keep], detections["labels"][keep], scores,
                score_threshold=threshold, seg=detections.get("seg"),
            )  # fmt: skip
            viz.save_png(path, image)
            return


def _markdown(rows: dict[str, dict[str, float]], steps: int, minutes: float) -> str:
    lines = [
        f"bevjax demo: nano on the synthetic world, {steps} training steps per model, "
        f"held-out scenes (synthetic val), {minutes:.1f} min in all",
        "",
        "| model | " + " | ".join(SUMMARY_KEYS) + " |",
        "|---|" + "---|" * len(SUMMARY_KEYS),
    ]
    for name, row in rows.items():
        lines.append(f"| {name} | " + " | ".join(f"{row[k]:.3f}" for k in SUMMARY_KEYS) + " |")
    seg_keys = [k for k in next(iter(rows.values())) if k.startswith("IoU_")]
    if seg_keys:  # the map segmentation head (config.model.seg_head)
        lines += ["", "| model (BEV IoU) | " + " | ".join(k[4:] for k in seg_keys) + " |"]
        lines.append("|---|" + "---|" * len(seg_keys))
        for name, row in rows.items():
            values = " | ".join(f"{row[k]:.3f}" for k in seg_keys)
            lines.append(f"| {name} | {values} |")
    return "\n".join(lines) + "\n"


def main(argv):
    del argv
    start = time.perf_counter()
    loop.quiet_logs()
    # Compiled executables are reused by a rerun (and by the second model's evaluation).
    jax.config.update("jax_compilation_cache_dir", os.path.abspath(".jax_cache"))
    jax.config.update("jax_persistent_cache_min_compile_time_secs", 1.0)
    workdir = _WORKDIR.value
    if _FRESH.value and os.path.isdir(workdir):
        shutil.rmtree(workdir)
    os.makedirs(workdir, exist_ok=True)
    temporal, static = _configs(_STEPS.value)

    print("[1/5] synthetic dataset", flush=True)
    data.make_source(temporal, "train")  # generates data/synthetic_nano when missing

    print("[2/5] untrained nano on the held-out scenes", flush=True)
    untrained_variables = predict_lib.init_params(temporal, jax.random.key(temporal.seed))
    untrained, _, _ = evaluate_lib.evaluate_detections(
        temporal, untrained_variables, evaluate_lib.eval_frames(temporal)
    )
    rows = {"untrained nano": evaluate_lib.summary(untrained)}
    print(f"      untrained NDS {untrained['NDS']:.3f}  mAP {untrained['mAP']:.3f}", flush=True)

    print(f"[3/5] training nano (temporal) for {_STEPS.value} steps", flush=True)
    result = loop.train_and_evaluate(temporal, os.path.join(workdir, "temporal"))
    rows["nano (temporal)"] = result["eval"]
    variables, _ = checkpoint_lib.load_variables(
        os.path.join(workdir, "temporal", "checkpoints"), temporal
    )
    blanked, _, _ = evaluate_lib.evaluate_detections(
        temporal, variables, evaluate_lib.blank_images(evaluate_lib.eval_frames(temporal))
    )
    rows["nano (temporal), cameras blanked"] = evaluate_lib.summary(blanked)

    if _STATIC.value:
        print(f"[4/5] training nano-static (temporal=False) for {_STEPS.value} steps", flush=True)
        result = loop.train_and_evaluate(static, os.path.join(workdir, "static"))
        rows["nano-static (temporal=False)"] = result["eval"]
    else:
        print("[4/5] (static model skipped: --demo_static trains it)", flush=True)

    print("[5/5] pictures and MCAP of the held-out detections", flush=True)
    _figure(temporal, variables, os.path.join(workdir, "detections.png"))
    names = _mcap_scene_names(temporal)
    val_scene = sorted(splits.split_scene_names(temporal.data.root, "mcap", "val", names))[0]
    mcap_result = predict_lib.predict_mcap(
        temporal,
        variables,
        os.path.join(temporal.data.root, "mcap", f"{val_scene}.mcap"),
        os.path.join(workdir, "detections.mcap"),
    )

    minutes = (time.perf_counter() - start) / 60
    summary = {
        "steps": _STEPS.value,
        "minutes": minutes,
        "models": rows,
        "mcap": mcap_result,
        "untrained_table": detection.format_table(untrained),
    }
    with open(os.path.join(workdir, "summary.json"), "w") as f:
        json.dump(summary, f, indent=1)
    markdown = _markdown(rows, _STEPS.value, minutes)
    with open(os.path.join(workdir, "summary.md"), "w") as f:
        f.write(markdown)
    print()
    print(markdown)
    runs = "temporal/, static/" if _STATIC.value else "temporal/"
    print(f"wrote {workdir}/: summary.md, detections.png, detections.mcap, {runs}")


def _mcap_scene_names(config) -> list[str]:
    directory = os.path.join(config.data.root, "mcap")
    return sorted(f[: -len(".mcap")] for f in os.listdir(directory) if f.endswith(".mcap"))


if __name__ == "__main__":
    app.run(main)
