"""Evaluation (numpy; never imports nn / model).

- `detection`: nuScenes detection metrics (detection_cvpr_2019), result files, the
  BEV-frame -> global conversion of detections and GT.
- `segmentation`: BEV IoU per class, accumulated over a dataset.
- `visibility`: recall by nuScenes visibility bin.
- `robustness`: camera-extrinsics noise applied to lidar2img.
- `waymo`: rotated 3D IoU and AP / APH.
"""

from bevjax.eval.detection import (
    evaluate,
    format_markdown,
    format_table,
    load_results,
    save_results,
    to_result_json,
)

__all__ = (
    "evaluate",
    "format_markdown",
    "format_table",
    "load_results",
    "save_results",
    "to_result_json",
)
