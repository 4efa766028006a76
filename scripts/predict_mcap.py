r"""Run a trained checkpoint over an MCAP log and write the detections as an MCAP.

  python -m scripts.predict_mcap --config experiments/configs/synthetic.py:nano \
      --checkpoint_dir runs/demo/temporal/checkpoints \
      --input data/synthetic_nano/mcap/scene-0009.mcap --output runs/demo/detections.mcap

The input is read by `bevjax.data.mcap_io.McapSource` (camera streams, calibrations and
/tf of the nuScenes-to-MCAP layout), each keyframe is resized / padded as in training,
run through the streaming `predict` (history carried frame to frame), and written as
foxglove.SceneUpdate on /bevformer/detections at the keyframe's log time. With
--copy_input (default) the input streams are copied too, so any MCAP viewer shows the
detections over the cameras.
"""

from __future__ import annotations

import time
from collections.abc import Mapping
from typing import Any

import jax
import ml_collections
import numpy as np
from absl import app, flags
from ml_collections import config_flags


def predict_mcap(
    config: ml_collections.ConfigDict,
    variables: Mapping[str, Any],
    input_path: str,
    output_path: str,
    *,
    copy_input: bool = True,
    score_threshold: float = 0.2,
) -> dict[str, float]:
    """Detections of every keyframe of `input_path` written to `output_path`.

    Returns {'frames', 'boxes', 'seconds_per_frame'} (latency of predict after the
    first, compiling, frame).
    """
    from bevjax import predict as predict_lib
    from bevjax.data import loader
    from bevjax.data.mcap_io import McapDetectionWriter, McapSource
    from bevjax.model import FRAME_KEYS

    bev_frame = "ego" if config.data.bev_frame == "ego" else "lidar"
    source = McapSource(input_path, bev_frame=bev_frame)
    if len(source) == 0:
        raise ValueError(f"{input_path}: no complete keyframes")
    predict = predict_lib.make_predict_fn(config)
    state = predict_lib.init_state(config, 1)
    no_augmentation = {"scale": 1.0, "flip": False}
    boxes_written, latencies = 0, []
    with McapDetectionWriter(output_path, copy_from=input_path if copy_input else None) as writer:
        for index in range(len(source)):
            frame = loader.prepare_frame(source[index], config.data, no_augmentation)
            inputs = {k: np.asarray(frame[k])[None] for k in FRAME_KEYS}
            inputs = {
                k: v.astype(np.float32) if v.dtype == np.float64 else v for k, v in inputs.items()
            }
            start = time.perf_counter()
            detections, state = predict(variables, state, inputs)
            detections = jax.tree.map(lambda x: np.asarray(x)[0], detections)
            latencies.append(time.perf_counter() - start)
            keep = detections["valid"] & (detections["scores"] >= score_threshold)
            writer.write(
                int(frame["log_time_ns"]),
                detections["boxes"],
                detections["scores"],
                detections["labels"],
                np.asarray(frame["bev2global"], np.float64),
                valid=keep,
            )
            boxes_written += int(keep.sum())
    steady = latencies[1:] or latencies
    return {
        "frames": len(source),
        "boxes": boxes_written,
        "seconds_per_frame": float(np.mean(steady)),
    }


def _define_flags() -> None:
    """Flags of the command line only (importing `predict_mcap` defines none, so other
    programs with their own --config can use it)."""
    config_flags.DEFINE_config_file("config", None, "The training config (FILE.py:ARG).")
    flags.DEFINE_string("checkpoint_dir", None, "WORKDIR/checkpoints of a training run.")
    flags.DEFINE_integer("step", None, "Checkpoint step (default: the latest).")
    flags.DEFINE_string("input", None, "Input MCAP file.")
    flags.DEFINE_string("output", None, "Output MCAP file.")
    flags.DEFINE_bool("copy_input", True, "Copy the input streams to the output.")
    flags.DEFINE_float("score_threshold", 0.2, "Write boxes with at least this score.")


def main(argv):
    del argv
    values = flags.FLAGS
    for name in ("config", "checkpoint_dir", "input", "output"):
        if values[name].value is None:
            raise app.UsageError(f"--{name} is required")
    from bevjax.checkpoint import load_variables

    config = values.config
    variables, step = load_variables(values.checkpoint_dir, config, values.step)
    result = predict_mcap(
        config,
        variables,
        values.input,
        values.output,
        copy_input=values.copy_input,
        score_threshold=values.score_threshold,
    )
    print(
        f"checkpoint step {step}: {result['frames']} frames, {result['boxes']} boxes -> "
        f"{values.output} ({1000 * result['seconds_per_frame']:.0f} ms / frame)"
    )


if __name__ == "__main__":
    _define_flags()
    app.run(main)
