r"""Paper Table 5 (BEVFormer-S with different spatial cross-attention, nuScenes val).

  python -m experiments.sweep --table experiments/configs/table_encoders.py \
      --set data.root=/data/nuscenes --workdir runs/table_encoders

Rows: `global` (vanilla attention over the hit views; as the paper: bfloat16 compute
in place of fp16, single-scale features, 100x100 BEV), `points` (deformable attention
at the reference points only: no offsets, uniform weights), `local` (deformable, the
default). All static (temporal=False, single frames). Options: see `bevjax.config.table_row_config`.
"""

from __future__ import annotations

import ml_collections

from bevjax import config as config_lib

ROWS = ("global", "points", "local")
PAPER = {
    "global": {"NDS": 0.404, "mAP": 0.325, "mATE": 0.837, "mAOE": 0.442},
    "points": {"NDS": 0.423, "mAP": 0.351, "mATE": 0.753, "mAOE": 0.442},
    "local": {"NDS": 0.448, "mAP": 0.375, "mATE": 0.725, "mAOE": 0.391},
}
CAPTION = "Table 5: BEVFormer-S, spatial cross-attention"


def get_config(arg: str = "local") -> ml_collections.ConfigDict:
    row, options, config = config_lib.table_row_config(arg, ROWS, "table_encoders.py")
    config_lib.set_frames(config, 1)
    m = config.model
    m.sca = row
    if row == "global" and not set(options) & set(config_lib.TABLE_WORLDS):
        m.dtype = "bfloat16"
        m.backbone_out_indices, m.fpn_levels = (3,), 1
        m.bev_hw = (100, 100)
    return config
