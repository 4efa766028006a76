"""Train BEVFormer and evaluate it on held-out scenes.

  python -m experiments.train --config experiments/configs/synthetic.py:nano \
      --config.train.steps=2000 --workdir runs/nano

Flags and wiring only: `bevjax.loop.train_and_evaluate(config, workdir)` is the loop
(resume, checkpoints, evaluations, metric logs; its docstring lists what the workdir
collects).

Multi-host: start one process per host (or per group of local devices) with the same
flags and workdir (a shared file system), plus --distributed (or BEVJAX_DISTRIBUTED=1)
and either JAX's environment (JAX_COORDINATOR_ADDRESS, JAX_NUM_PROCESSES,
JAX_PROCESS_ID; or a detected cluster such as SLURM) or the config fields:

  python -m experiments.train --config experiments/configs/synthetic.py:smoke \
      --config.parallel.distributed=True --config.parallel.coordinator_address=HOST:PORT \
      --config.parallel.num_processes=2 --config.parallel.process_id=I --workdir runs/x

Mode 'jit' only (pmap is refused); CPU processes use gloo collectives. Two processes of
four devices train like one process of eight (tests/test_multihost.py).
"""

from __future__ import annotations

import json

from absl import app, flags
from ml_collections import config_flags

from bevjax import loop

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
    loop.quiet_logs()
    result = loop.train_and_evaluate(config, _WORKDIR.value, init_from=_INIT_FROM.value)
    print(json.dumps({"step": result["step"], "eval": result["eval"]}), flush=True)


if __name__ == "__main__":
    app.run(main)
