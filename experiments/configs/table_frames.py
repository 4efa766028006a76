r"""Paper Table 6a (frames per training clip, nuScenes val, BEVFormer base).

  python -m experiments.sweep --table experiments/configs/table_frames.py \
      --set data.root=/data/nuscenes --workdir runs/table_frames

Row n trains on clips of n frames: n - 1 history keyframes drawn from the previous n
(4 frames: 3 of the previous 4, SPEC 5), evaluated streaming as always. Row 1 has no
history: the static model. Options after a comma: see `bevjax.config.table_row_config`.
"""

from __future__ import annotations

import ml_collections

from bevjax import config as config_lib

ROWS = ("1", "2", "3", "4", "5")
PAPER = {
    "1": {"NDS": 0.448, "mAP": 0.375, "mAVE": 0.802},
    "2": {"NDS": 0.490, "mAP": 0.388, "mAVE": 0.467},
    "3": {"NDS": 0.510, "mAP": 0.410, "mAVE": 0.423},
    "4": {"NDS": 0.517, "mAP": 0.416, "mAVE": 0.394},
    "5": {"NDS": 0.517, "mAP": 0.412, "mAVE": 0.387},
}
CAPTION = "Table 6a: frames per training clip"


def get_config(arg: str = "4") -> ml_collections.ConfigDict:
    row, options, config = config_lib.table_row_config(arg, ROWS, "table_frames.py")
    config_lib.set_frames(config, int(row))
    return config
