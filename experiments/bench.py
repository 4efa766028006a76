"""Benchmarks that print tables (never timed assertions).

  python -m experiments.bench --mode=ops      # deformable attention op, fwd and fwd+bwd
  python -m experiments.bench --mode=model    # encoder latency, paper configs default/A-D
  python -m experiments.bench --mode=loader   # frames/s through decode + transforms
  python -m experiments.bench --mode=eval     # nuScenes metric evaluation time
  python -m experiments.bench --mode=train    # peak host memory vs clip length

Each mode lives in `experiments/benchmarks/<mode>.py` with a `main()` that reads the
absl flags defined there.
"""

import importlib
import sys

from absl import app, flags

MODES = ("ops", "model", "loader", "eval", "train")

flags.DEFINE_enum("mode", "ops", MODES, "Which benchmark to run.")


def main(argv):
    del argv
    module = importlib.import_module(f"experiments.benchmarks.{flags.FLAGS.mode}")
    module.main()


if __name__ == "__main__":
    # Import every mode's module first so all of their flags are defined before parsing.
    mode = next((a.split("=", 1)[1] for a in sys.argv if a.startswith("--mode=")), "ops")
    importlib.import_module(f"experiments.benchmarks.{mode}")
    app.run(main)
