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

There is no synthetic scale for this table: the synthetic world is nuScenes-like (six
cameras round the car, ten classes, 2 Hz keyframes), so it has neither Waymo's camera
rig nor its files; the rows need the real data (`--set data.root=...`, the v2 Parquet
release, layout in `bevjax.data.waymo`). What runs without it: the options `nano`
scales the model down to a CPU, `smoke` shrinks it for the tests (which write a tiny
Waymo-format dataset), `tiny` / `small` pick those presets, `static` drops the
history; `root=DIR` sets data.root.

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
OPTIONS = ("tiny", "small", "base", "nano", "smoke", "static")


def get_config(arg: str = "5cam") -> ml_collections.ConfigDict:
    row, options, values = config_lib.parse_arg(
        arg, ROWS, what="table_waymo.py", kind="row", options=OPTIONS, keyed=("root",)
    )
    presets = [p for p in ("tiny", "small", "base") if p in options] or ["base"]
    if len(presets) > 1:
        raise ValueError(f"table_waymo.py: name one preset of tiny, small, base, got {presets}")
    flags = ["local"] if "nano" in options else []
    flags += ["smoke"] if ("smoke" in options or "nano" in options) else []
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
    if "root" in values:
        config.data.root = values["root"]
    return config
