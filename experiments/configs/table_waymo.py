r"""Paper Table 2 (3D detection on the Waymo val set: Waymo and nuScenes metrics).

  python -m experiments.sweep --table experiments/configs/table_waymo.py \
      --set data.root=/data/waymo_open_dataset_v_2_0_0 --workdir runs/table_waymo
  python -m experiments.train --config experiments/configs/table_waymo.py:5cam \
      --config.data.root=/data/waymo_open_dataset_v_2_0_0 --workdir runs/waymo_5cam

Rows: '5cam' (BEVFormer, the five cameras), 'front' (BEVFormer*, the FRONT camera only
and only the labels it sees). The other rows of the table (PointPillars, DETR3D, CaDNN)
are other methods. `bevjax.config.waymo_config` builds the setting: BEVFormer base,
300 x 220 BEV over x [-35, 75] m, y [-75, 75] m, vehicles only, every 5th training frame,
native 1280 x 1920 images (the paper gives no size; the reference Waymo config pads the
native images).

On the synthetic world (option `synthetic`, CPU budget):

  python -m experiments.sweep --table experiments/configs/table_waymo.py \
      --options synthetic --set train.steps=1000 --workdir runs/table_waymo_synthetic

reads the synthetic world's Waymo export (`generate_synthetic(formats=('waymo',))`,
`bevjax.data.waymo.SceneWaymoWriter`), generated at data/synthetic_waymo on first use
as the nuScenes-format world is (`data.make_source`): the same reader, setting and
metrics as the real rows, on five of the rig's six cameras (CAM_BACK has no Waymo
counterpart) and 2 Hz keyframes taken as consecutive frames (frame_interval 1 for
training too: every 5th would leave 6 frames a scene). The world annotates objects up to
60 m from the ego, so the paper's range is scaled by 0.8 to x [-28, 60] m, y [-60, 60] m
(ego at column 14, row 30 of a 60 x 44 BEV of 2 m cells); the model is nano-sized as the
`nano` option's, with 100 queries (a synthetic frame has about 20 vehicles) and two-frame
clips of consecutive keyframes as the synthetic nano. `synthetic,smoke` shrinks model and
world for the tests.

Other options: `nano` scales the model down to a CPU on the real data, `smoke` shrinks
it for the tests (which write a tiny Waymo-format dataset), `tiny` / `small` pick those
presets, `static` drops the history; `root=DIR` sets data.root (also with `synthetic`:
where the world is generated).

experiments.sweep prints NDS and mAP of its table (the nuScenes 10-class means, where
nine classes are empty); the paper's columns are the `waymo/...` keys of WORKDIR/table.json
and of each row's eval json (NDS_dagger = NDS with ATE and AAE set to 1, AP / ATE / ASE /
AOE of the vehicle class, L1 / L2 APH at IoU 0.5 and 0.7).
"""

from __future__ import annotations

import ml_collections

from bevjax import config as config_lib

ROWS = ("5cam", "front")
PAPER = {
    "5cam": {
        "waymo/L1/APH@0.5": 0.280,
        "waymo/L2/APH@0.5": 0.241,
        "waymo/L1/APH@0.7": 0.061,
        "waymo/L2/APH@0.7": 0.052,
        "waymo/NDS_dagger": 0.426,
        "waymo/AP": 0.440,
        "waymo/ATE": 0.679,
        "waymo/ASE": 0.157,
        "waymo/AOE": 0.101,
    },
    "front": {
        "waymo/L1/APH@0.5": 0.308,
        "waymo/L2/APH@0.5": 0.277,
        "waymo/L1/APH@0.7": 0.077,
        "waymo/L2/APH@0.7": 0.069,
    },
}
CAPTION = "Table 2: Waymo val, vehicles (Waymo APH L1 / L2 at IoU 0.5 / 0.7; nuScenes metrics)"
OPTIONS = ("tiny", "small", "base", "nano", "smoke", "static", "synthetic")
# The paper's range (config.WAYMO_PC_RANGE) times 0.8 in x and y: 60 m forward and to
# the sides, the synthetic world's annotation range; 2 m cells on a 60 x 44 BEV.
SYNTHETIC_RANGE_SCALE = 0.8
SYNTHETIC_BEV_HW = (60, 44)


def _scaled(values, scale: float) -> tuple[float, ...]:
    """x and y bounds of a (x0, y0, z0, x1, y1, z1) range times `scale`; z kept."""
    x0, y0, z0, x1, y1, z1 = values
    return (x0 * scale, y0 * scale, z0, x1 * scale, y1 * scale, z1)


def get_config(arg: str = "5cam") -> ml_collections.ConfigDict:
    row, options, values = config_lib.parse_arg(
        arg, ROWS, what="table_waymo.py", kind="row", options=OPTIONS, keyed=("root",)
    )
    presets = [p for p in ("tiny", "small", "base") if p in options] or ["base"]
    if len(presets) > 1:
        raise ValueError(f"table_waymo.py: name one preset of tiny, small, base, got {presets}")
    if "synthetic" in options and "nano" in options:
        raise ValueError("table_waymo.py: synthetic has its own model size; drop nano")
    small_model = bool({"nano", "synthetic"} & options)
    flags = ["local"] if small_model else []
    flags += ["smoke"] if ("smoke" in options or small_model) else []
    flags += ["front"] if row == "front" else []
    flags += ["static"] if "static" in options else []
    config = config_lib.waymo_config(presets[0], flags)
    if "nano" in options:  # a CPU-sized model on the real data: the smoke parts, longer
        config.model.bev_hw = (60, 44)  # 2.5 m cells over the paper's range
        config.model.embed_dims, config.model.ffn_dims = 64, 128
        config.model.image_hw = config.model.image_valid_hw = (256, 384)
        config.data.resize_hw = config.data.image_hw = (256, 384)
        config.data.waymo.frame_interval = config_lib.WAYMO_FRAME_INTERVAL
        config.train.steps, config.train.warmup_steps = 2000, 50
        config.train.checkpoint_every, config.train.log_every = 500, 10
    if "synthetic" in options:
        _synthetic(config, smoke="smoke" in options)
    if "root" in values:
        config.data.root = values["root"]
    return config


def _synthetic(config: ml_collections.ConfigDict, smoke: bool) -> None:
    """The rows on the synthetic world's Waymo export (see the module docstring)."""
    m, d, t = config.model, config.data, config.train
    m.pc_range = _scaled(config_lib.WAYMO_PC_RANGE, SYNTHETIC_RANGE_SCALE)
    m.post_center_range = _scaled(config_lib.WAYMO_POST_CENTER_RANGE, SYNTHETIC_RANGE_SCALE)
    d.waymo.synthetic = True
    d.waymo.frame_interval = d.waymo.eval_frame_interval = 1  # 2 Hz keyframes
    d.synthetic.seed = 0
    d.synthetic.formats = ("waymo",)
    d.resize_hw = None  # the world is rendered at the model's size
    if smoke:  # 2 + 1 scenes of 5 keyframes, 96 x 54 images: for the tests
        d.synthetic.num_scenes, d.synthetic.samples_per_scene = 3, 5
        d.synthetic.scale = 0.06
        m.image_hw, m.image_valid_hw = (64, 96), (54, 96)
        d.image_hw = m.image_hw
        d.root = "data/synthetic_waymo_smoke"
        return
    d.synthetic.num_scenes, d.synthetic.samples_per_scene = 10, 30  # 8 train + 2 val
    d.synthetic.scale = config_lib.SYNTHETIC_NANO_SCALE  # 224 x 126 images
    m.image_hw, m.image_valid_hw = (128, 224), (126, 224)
    d.image_hw = m.image_hw
    d.root = "data/synthetic_waymo"
    m.bev_hw = SYNTHETIC_BEV_HW
    m.embed_dims, m.ffn_dims = 64, 128  # the nano option's
    m.num_queries = m.max_detections = 100
    d.max_gt = 64
    # Two-frame clips, the history the previous keyframe (0.5 s), as the synthetic nano.
    t.clip_length, d.clip_window = 2, 1
    t.steps, t.warmup_steps = 1000, 50
    t.checkpoint_every, t.log_every = 200, 10
