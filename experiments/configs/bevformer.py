r"""BEVFormer tiny / small / base on nuScenes (SPEC 1, the paper's main table).

  python -m experiments.train --config experiments/configs/bevformer.py:tiny \
      --config.data.root=/data/nuscenes --workdir runs/bevformer_tiny

Presets: tiny, small, base; options after a comma: `static` (BEVFormer-S,
temporal=False), `mini` (v1.0-mini), `local` (a few steps on one device for a quick
check), `reference` (every official-compatibility switch: for official checkpoints,
`bevjax.convert.reference_config`), `legacy_shift` (with `reference`: the 2022 release
that trained the published checkpoints), e.g. `base,static`, `tiny,mini,local` or
`base,reference,legacy_shift`:

  python -m scripts.import_checkpoint --preset base --legacy_shift \
      --checkpoint bevformer_r101_dcn_24ep.pth --out ckpts/bevformer_base
  python -m experiments.evaluate \
      --config experiments/configs/bevformer.py:base,reference,legacy_shift \
      --config.data.root=/data/nuscenes --checkpoint ckpts/bevformer_base --out_dir /tmp/eval

Schedule as the reference: 24 epochs of the 28130 training samples at a global batch
of 8 clips (1 per GPU on 8 GPUs) = 84390 steps; AdamW 2e-4, backbone x0.1, weight
decay 0.01, warm-up 500 steps from lr/3, cosine to lr x1e-3, global-norm clip 35.
`config.train.batch_size` is global; with fewer devices keep it (gradient steps match
the reference) or scale the rate with it. (`bevjax.config.nuscenes_config` builds them.)
"""

from __future__ import annotations

import ml_collections

from bevjax import config as config_lib


def get_config(arg: str = "tiny") -> ml_collections.ConfigDict:
    preset, options, _ = config_lib.parse_arg(
        arg, ("tiny", "small", "base"), what="bevformer.py", options=config_lib.NUSCENES_OPTIONS
    )
    return config_lib.nuscenes_config(preset, sorted(options))
