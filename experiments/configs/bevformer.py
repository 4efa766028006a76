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
the reference) or scale the rate with it.
"""

from __future__ import annotations

import ml_collections

from bevjax.config import get_config as base_config
from bevjax.convert import apply_reference_switches

TRAIN_SAMPLES = 28130  # nuScenes v1.0-trainval train split keyframes
EPOCHS = 24


def get_config(arg: str = "tiny") -> ml_collections.ConfigDict:
    preset, *options = arg.split(",")
    if preset not in ("tiny", "small", "base"):
        raise ValueError(f"bevformer.py: unknown preset {preset!r} (tiny, small, base)")
    unknown = set(options) - {"static", "mini", "local", "reference", "legacy_shift"}
    if unknown:
        raise ValueError(f"bevformer.py: unknown options {sorted(unknown)} in {arg!r}")
    if "legacy_shift" in options and "reference" not in options:
        raise ValueError("bevformer.py: legacy_shift is an option of reference")
    config = base_config(preset)
    config.seed = 0
    if "reference" in options:
        apply_reference_switches(config, legacy_shift="legacy_shift" in options)

    d = config.data
    d.source = "nuscenes"
    d.root = ""  # set --config.data.root=/path/to/nuscenes
    d.version = "v1.0-mini" if "mini" in options else "v1.0-trainval"
    d.bev_frame = "lidar"  # the reference frame (needed to import reference checkpoints)

    config.model.temporal = "static" not in options

    t = config.train
    t.batch_size = 8
    t.steps = EPOCHS * TRAIN_SAMPLES // t.batch_size
    t.learning_rate = 2e-4
    t.warmup_steps = 500
    t.checkpoint_every = 2000
    t.keep_checkpoints = 3
    t.log_every = 50
    t.eval_every = TRAIN_SAMPLES // t.batch_size * 4  # every 4 epochs
    config.parallel.mode = "jit"
    config.parallel.num_devices = 0  # all devices

    if "local" in options:
        t.batch_size = 1
        t.steps, t.warmup_steps = 10, 2
        t.checkpoint_every, t.log_every, t.eval_every = 5, 1, 0
        config.parallel.num_devices = 1
    return config
