r"""Paper Table 6b (ablations of the temporal design, nuScenes val, BEVFormer base).

  python -m experiments.sweep --table experiments/configs/table_ablation.py \
      --set data.root=/data/nuscenes --workdir runs/table_ablation

Rows (the paper's #): 1 without ego-motion alignment of the history (A off), 2 history
of the previous 3 consecutive keyframes instead of 3 drawn from the previous 4 (R off),
3 TSA offsets and weights from the BEV queries only (B off), 4 all on (the default).
Options after a comma: see `bevjax.config.table_row_config` (e.g. `1,synthetic`).
"""

from __future__ import annotations

import ml_collections

from bevjax import config as config_lib

ROWS = ("1", "2", "3", "4")
PAPER = {
    "1": {"NDS": 0.510, "mAP": 0.410},
    "2": {"NDS": 0.513, "mAP": 0.410},
    "3": {"NDS": 0.513, "mAP": 0.404},
    "4": {"NDS": 0.517, "mAP": 0.416},
}
CAPTION = "Table 6b: A. align history, R. random history frames, B. offsets from both"


def get_config(arg: str = "4") -> ml_collections.ConfigDict:
    row, options, config = config_lib.table_row_config(arg, ROWS, "table_ablation.py")
    if row == "1":
        config.model.align_history = False
    elif row == "2":  # the previous clip_length - 1 keyframes, all of them
        config.data.clip_window = max(int(config.train.clip_length) - 1, 1)
    elif row == "3":
        config.model.offsets_from = "query"
    return config
