r"""Export the jitted one-frame predict as a serving artifact that runs without bevjax.

  python -m scripts.export_predict --config experiments/configs/synthetic.py:nano \
      --checkpoint runs/demo/temporal/checkpoints --out runs/demo/exported
  python -m scripts.export_predict --checkpoint ckpts/bevformer_tiny --out exported/tiny \
      --platforms=cpu,cuda               # one artifact for both (lowering needs no GPU)
  python -m scripts.export_predict --config bevjax/config.py:tiny --random_init --out /tmp/t

--checkpoint is a training checkpoint directory or a variables checkpoint (the config
then defaults to the one stored with it); --random_init exports freshly initialised
weights instead (for latency work and tests). The output directory holds
predict.jaxexport (`jax.export` serialization), params.npz, initial_state.npz and
predict.json (`bevjax.predict.save_exported_predict`); `scripts/run_exported.py` runs it
with jax and numpy only.
"""

from __future__ import annotations

from absl import app, flags
from ml_collections import config_flags


def _define_flags() -> None:
    """Flags of the command line only (importing this module defines none)."""
    config_flags.DEFINE_config_file("config", None, "The model's config (FILE.py:ARG).")
    flags.DEFINE_string("checkpoint", None, "Training checkpoint dir or variables checkpoint.")
    flags.DEFINE_integer("step", None, "Training checkpoint step (default: the latest).")
    flags.DEFINE_bool("random_init", False, "Export fresh random weights (no --checkpoint).")
    flags.DEFINE_integer("seed", 0, "Seed of --random_init.")
    flags.DEFINE_string("out", None, "Output directory.")
    flags.DEFINE_integer("batch_size", 1, "Streams per call (static in the artifact).")
    flags.DEFINE_list("platforms", [], "Lower for these, e.g. cpu,cuda (default: this backend).")


def main(argv) -> None:
    del argv
    values = flags.FLAGS
    if values.out is None:
        raise app.UsageError("--out is required")
    if (values.checkpoint is None) == (not values.random_init):
        raise app.UsageError("give exactly one of --checkpoint DIR and --random_init")
    from bevjax import checkpoint, predict

    config = values.config
    if config is None:
        if values.checkpoint is None or not checkpoint.is_variables_checkpoint(values.checkpoint):
            raise app.UsageError("--config is required (only a variables checkpoint stores one)")
        config = checkpoint.load_config(values.checkpoint)
    if values.random_init:
        variables, source = predict.init_params(config, values.seed), f"seed {values.seed}"
    else:
        variables, step = checkpoint.load_variables(values.checkpoint, config, values.step)
        source = values.checkpoint + ("" if step is None else f" step {step}")
    manifest = predict.save_exported_predict(
        values.out,
        config,
        variables,
        values.batch_size,
        platforms=values.platforms or None,
    )
    print(
        f"exported predict ({source}) for batch {manifest['batch_size']} on "
        f"{','.join(manifest['platforms'])}: {manifest['num_params']} parameter arrays -> "
        f"{values.out}"
    )


if __name__ == "__main__":
    _define_flags()
    app.run(main)
