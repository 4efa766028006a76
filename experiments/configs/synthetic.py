r"""BEVFormer nano on the synthetic multi-camera world (no download; CPU-sized).

  python -m experiments.train --config experiments/configs/synthetic.py:nano \
      --workdir runs/synthetic_nano

Presets (the part after ':'):
  nano         temporal BEVFormer nano with the map segmentation head, the demo's
               model (`make demo`).
  nano_static  the same without history (BEVFormer-S, `model.temporal=False`): the
               temporal vs static mAVE comparison.
  smoke        a shrunk model on a tiny world: a few steps in seconds (tests, CI).
A preset can carry options after a comma, e.g. `nano,steps=50`.

The dataset is generated into `config.data.root` when it is missing (about a minute
for the default 10 scenes x 30 keyframes on 2 cores); the last 20 % of scenes are the
held-out evaluation split.
"""

from __future__ import annotations

import ml_collections

from bevjax.config import get_config as base_config

# Image size the synthetic world is rendered at: 1600x900 x 0.14 = 224x126, padded to the
# nano model's 224x128 input (no resize on the host).
NANO_SCALE = 0.14


def _shrink_for_smoke(config: ml_collections.ConfigDict) -> None:
    m = config.model
    m.image_hw = (64, 96)
    m.cnn_widths = (8, 8, 16, 16)
    m.embed_dims, m.num_heads, m.ffn_dims = 16, 2, 32
    m.bev_hw = (8, 8)
    m.num_encoder_layers, m.num_decoder_layers = 1, 1
    m.num_queries = 40
    m.max_detections = 40
    m.sca_capacity = 0
    m.seg_head, m.seg_layers = True, 1  # the map segmentation path runs in CI too
    d = config.data
    d.synthetic.num_scenes, d.synthetic.samples_per_scene = 3, 5
    d.synthetic.scale = 0.06  # 96x54 images, padded to 96x64
    d.image_hw = m.image_hw
    d.max_gt = 32
    t = config.train
    t.steps, t.warmup_steps = 6, 2
    t.checkpoint_every, t.log_every = 2, 1
    t.clip_length = 2


def get_config(arg: str = "nano") -> ml_collections.ConfigDict:
    preset, *options = arg.split(",")
    if preset not in ("nano", "nano_static", "smoke"):
        raise ValueError(f"synthetic.py: unknown preset {preset!r} (nano, nano_static, smoke)")
    config = base_config("nano")
    config.seed = 0

    # -- data: the synthetic world, rendered at the model's input size
    d = config.data
    d.source = "synthetic"
    d.bev_frame = "ego"
    d.synthetic.num_scenes = 10
    d.synthetic.samples_per_scene = 30
    d.synthetic.scale = NANO_SCALE
    d.synthetic.seed = 0
    d.synthetic.formats = ("nuscenes", "mcap")  # MCAP too: the demo's detections MCAP
    d.resize_hw = None
    d.image_hw = config.model.image_hw
    d.num_workers = 0
    d.root = "data/synthetic_nano"

    # -- model: nano with 100 object queries (a synthetic frame has ~20 GT boxes)
    m = config.model
    m.temporal = preset != "nano_static"
    m.num_queries = 100
    m.max_detections = 100
    # What makes nano learn in minutes on a CPU (measured, static nano, 800 steps; see
    # the README): features at stride 8 instead of 16 (16x28 per camera: depth along a
    # camera ray is read from where a pillar's anchors land, which needs rows), the dense
    # auxiliary BEV centre heatmap (every cell supervised from step one), and SCA offsets
    # initialised at a quarter of the reference ring (on a 16x28 map the reference's
    # up-to-8-pixel ring spreads one query's samples over much of the image).
    m.cnn_strides = (2, 2, 2, 1)
    m.heatmap_head = True
    m.sca_offset_init_scale = 0.25
    # Detection and map segmentation trained jointly (paper Table 4; the world has BEV
    # masks). Temporal nano, 1200 steps, one run each: NDS 0.077 / mAP 0.035 with the
    # head against 0.066 / 0.021 without.
    m.seg_head = True

    # -- train: short CPU runs want a short warm-up and a higher rate than the paper's;
    # nano's small CNN starts from scratch (no ImageNet weights), so its backbone
    # trains at the full rate instead of the reference's x0.1.
    t = config.train
    t.batch_size = 1
    t.clip_length = 2  # one history frame: enough for velocity, cheaper than 3
    # The history frame is the previous keyframe (0.5 s), as at evaluation. SPEC 5 draws it
    # from the previous 4, which with one history frame makes the time gap 0.5-2 s at
    # random: the displacement the model sees no longer fixes the velocity (car AVE 5.2 vs
    # 3.4 m/s with window 1, temporal nano at 800 steps, one run each).
    d.clip_window = 1
    t.steps = 1000
    t.learning_rate = 1e-3
    t.backbone_lr_multiplier = 1.0
    t.warmup_steps = 50
    t.checkpoint_every = 200
    t.log_every = 10
    t.eval_every = 0
    config.parallel.mode = "jit"
    config.parallel.num_devices = 1

    if preset == "smoke":
        _shrink_for_smoke(config)
        d.root = "data/synthetic_smoke"

    for option in options:
        key, _, value = option.partition("=")
        if key == "steps":
            t.steps = int(value)
        elif key == "root":
            d.root = value
        else:
            raise ValueError(f"synthetic.py: unknown option {key!r} in {arg!r}")
    return config
