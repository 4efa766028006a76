r"""BEVFormer nano on the synthetic multi-camera world (no download; CPU-sized).

  python -m experiments.train --config experiments/configs/synthetic.py:nano \
      --workdir runs/synthetic_nano

Presets (the part after ':'):
  nano         temporal BEVFormer nano with the map segmentation head, the demo's
               model (`make demo`).
  nano_static  the same without history (BEVFormer-S, `model.temporal=False`): the
               temporal vs static mAVE comparison.
  smoke        a shrunk model on a tiny world: a few steps in seconds (tests, CI).
A preset can carry options after a comma, e.g. `nano,steps=50` or `smoke,root=/tmp/w`
(`bevjax.config.synthetic_config` builds them).

The dataset is generated into `config.data.root` when it is missing (about a minute
for the default 10 scenes x 30 keyframes on 2 cores); the last 20 % of scenes are the
held-out evaluation split.
"""

from __future__ import annotations

import ml_collections

from bevjax import config as config_lib


def get_config(arg: str = "nano") -> ml_collections.ConfigDict:
    preset, _, values = config_lib.parse_arg(
        arg, config_lib.SYNTHETIC_PRESETS, what="synthetic.py", keyed=("steps", "root")
    )
    return config_lib.synthetic_config(preset, **values)
