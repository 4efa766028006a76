r"""Run a trained checkpoint over an MCAP log and write the detections as an MCAP.

  python -m scripts.predict_mcap --config experiments/configs/synthetic.py:nano \
      --checkpoint_dir runs/demo/temporal/checkpoints \
      --input data/synthetic_nano/mcap/scene-0009.mcap --output runs/demo/detections.mcap

`bevjax.predict.predict_mcap` does the work: the input is read by
`bevjax.data.mcap_io.McapSource` (camera streams, calibrations and
/tf of the nuScenes-to-MCAP layout), each keyframe is resized / padded as in training,
run through the streaming `predict` (history carried frame to frame), and written as
foxglove.SceneUpdate on /bevformer/detections at the keyframe's log time. With
--copy_input (default) the input streams are copied too, so any MCAP viewer shows the
detections over the cameras.
"""

from __future__ import annotations

from absl import app, flags
from ml_collections import config_flags

from bevjax.predict import predict_mcap


def _define_flags() -> None:
    """Flags of the command line only (importing this module defines none)."""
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
