r"""Paper Table 4 (3D detection and map segmentation, separately or jointly, nuScenes val).

  python -m experiments.sweep --table experiments/configs/table_seg.py \
      --options synthetic --workdir runs/table_seg_synthetic

Rows `METHOD_TASK`: METHOD `vpn` / `lss` (VPN* / Lift-Splat*: `model.encoder` in place
of the BEVFormer encoder, as Table 5's rows, `table_encoders.set_encoder`), `static`
(BEVFormer-S: single frames, no history) or `bevformer`; TASK `det` (detection head
only), `seg` (segmentation only) or `joint` (both heads and losses). The paper's rows
from other papers (Lift-Splat, FIERY) are not rerun.

Segmentation only: the map head trains alone, the detection head is still built (the
model always has one) but its losses (and the auxiliary heatmap head's) weigh 0, so no
detection gradient reaches the shared BEV; its detection metrics are of an untrained
head (the paper reports none). The segmentation rows need BEV masks (`gt_seg`), which
the synthetic world has; on nuScenes they come from the map expansion
(`bevjax.data.nuscenes_map`, `data.map_root`, default `data.root`; a missing map is an
error naming the file). The IoU columns are in each row's
evaluation and WORKDIR/table.json (IoU_car, IoU_vehicles, IoU_road, IoU_lane).
Options after a comma: see `bevjax.config.table_row_config` (`synthetic`, `smoke`, ...).
"""

from __future__ import annotations

import ml_collections

from bevjax import config as config_lib
from experiments.configs.table_encoders import set_encoder

METHODS = ("vpn", "lss", "static", "bevformer")
TASKS = ("det", "seg", "joint")
ROWS = tuple(f"{method}_{task}" for method in METHODS for task in TASKS)


def _numbers(nds_map=None, ious=None) -> dict[str, float]:
    out = dict(zip(("NDS", "mAP"), nds_map, strict=True)) if nds_map else {}
    if ious:
        out.update(zip(("IoU_car", "IoU_vehicles", "IoU_road", "IoU_lane"), ious, strict=True))
    return out


PAPER = {
    "vpn_det": _numbers((0.333, 0.253)),
    "vpn_seg": _numbers(None, (0.310, 0.318, 0.769, 0.194)),
    "vpn_joint": _numbers((0.334, 0.257), (0.366, 0.373, 0.760, 0.180)),
    "lss_det": _numbers((0.397, 0.348)),
    "lss_seg": _numbers(None, (0.421, 0.417, 0.777, 0.200)),
    "lss_joint": _numbers((0.410, 0.344), (0.430, 0.428, 0.739, 0.183)),
    "static_det": _numbers((0.448, 0.375)),
    "static_seg": _numbers(None, (0.431, 0.432, 0.807, 0.213)),
    "static_joint": _numbers((0.453, 0.380), (0.443, 0.444, 0.776, 0.198)),
    "bevformer_det": _numbers((0.517, 0.416)),
    "bevformer_seg": _numbers(None, (0.448, 0.448, 0.801, 0.257)),
    "bevformer_joint": _numbers((0.520, 0.412), (0.468, 0.467, 0.775, 0.239)),
}
CAPTION = "Table 4: detection and map segmentation, separately or jointly"


def set_task(config: ml_collections.ConfigDict, task: str) -> None:
    """'det': no segmentation head; 'joint': both; 'seg': the segmentation head with the
    detection (and heatmap) losses weighted 0."""
    m, loss = config.model, config.train.loss
    m.seg_head = task != "det"
    if task == "seg":
        loss.cls_weight = loss.box_weight = 0.0
        loss.heatmap_weight = loss.heatmap_velocity_weight = 0.0


def get_config(arg: str = "bevformer_joint") -> ml_collections.ConfigDict:
    row, options, config = config_lib.table_row_config(arg, ROWS, "table_seg.py")
    method, task = row.split("_")
    if method in ("vpn", "lss"):
        set_encoder(config, method, options)
    elif method == "static":
        config_lib.set_frames(config, 1)
    set_task(config, task)
    return config
