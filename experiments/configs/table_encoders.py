r"""Paper Table 5 (detection with different BEV encoders, nuScenes val).

  python -m experiments.sweep --table experiments/configs/table_encoders.py \
      --set data.root=/data/nuscenes --workdir runs/table_encoders

Rows: `vpn` and `lss` (the paper's VPN* and Lift-Splat*: `model.encoder` in place of
the BEVFormer encoder, same heads; `set_encoder`), then BEVFormer-S with different
spatial cross-attention: `global` (vanilla attention over the hit views; as the paper:
bfloat16 compute in place of fp16, single-scale features, 100x100 BEV), `points`
(deformable attention at the reference points only: no offsets, uniform weights),
`local` (deformable, the default). All static (temporal=False, single frames). Options:
see `bevjax.config.table_row_config`.
"""

from __future__ import annotations

from collections.abc import Collection

import ml_collections

from bevjax import config as config_lib

ROWS = ("vpn", "lss", "global", "points", "local")
PAPER = {
    "vpn": {"NDS": 0.334, "mAP": 0.252, "mATE": 0.926, "mAOE": 0.598},
    "lss": {"NDS": 0.397, "mAP": 0.348, "mATE": 0.784, "mAOE": 0.537},
    "global": {"NDS": 0.404, "mAP": 0.325, "mATE": 0.837, "mAOE": 0.442},
    "points": {"NDS": 0.423, "mAP": 0.351, "mATE": 0.753, "mAOE": 0.442},
    "local": {"NDS": 0.448, "mAP": 0.375, "mATE": 0.725, "mAOE": 0.391},
}
CAPTION = "Table 5: BEV encoders (VPN*, Lift-Splat*, BEVFormer-S spatial cross-attention)"


def set_encoder(config: ml_collections.ConfigDict, encoder: str, options: Collection[str]) -> None:
    """The paper's VPN* / Lift-Splat* rows (appendix): `encoder` ('vpn' | 'lss') in place
    of the BEVFormer encoder, static on single frames. Lift-Splat* has 2 extra 3x3 convs in
    its camera encoder. At nuScenes scale both read single-scale features (C5 -> one FPN
    level), and VPN builds a 50x50 BEV (its MLP is (H*W)^2 per camera); the synthetic /
    smoke worlds already have one level and a small grid."""
    config_lib.set_frames(config, 1)
    m = config.model
    m.encoder = encoder
    if encoder == "lss":
        m.lss_extra_convs = 2
    if not set(options) & set(config_lib.TABLE_WORLDS):
        m.backbone_out_indices, m.fpn_levels = (3,), 1
        if encoder == "vpn":
            m.bev_hw = (50, 50)


def get_config(arg: str = "local") -> ml_collections.ConfigDict:
    row, options, config = config_lib.table_row_config(arg, ROWS, "table_encoders.py")
    if row in ("vpn", "lss"):
        set_encoder(config, row, options)
        return config
    config_lib.set_frames(config, 1)
    m = config.model
    m.sca = row
    if row == "global" and not set(options) & set(config_lib.TABLE_WORLDS):
        m.dtype = "bfloat16"
        m.backbone_out_indices, m.fpn_levels = (3,), 1
        m.bev_hw = (100, 100)
    return config
