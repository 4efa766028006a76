"""BEV segmentation IoU per class, accumulated over a dataset (paper appendix).

IoU_c = sum over all cells of all samples of (pred_c & gt_c) / (pred_c | gt_c), with
pred_c = probability >= threshold (0.5 by default). Counts are accumulated in int64,
so the result is the dataset IoU, not a mean of per-sample IoUs.

`resample_to_grid` brings BEV maps from one grid onto another (e.g. the model's onto the
LSS evaluation grid).
"""

from __future__ import annotations

import math
from collections.abc import Sequence

import cv2
import numpy as np

from bevjax.constants import SEG_CLASSES


class BEVIoU:
    """Accumulator: `update(pred [B, C, H, W], gt [B, C, H, W] bool)` then `compute()`.

    Args:
      class_names: the C channel names (default SEG_CLASSES).
      threshold: a cell is predicted positive where probability >= threshold.
      from_logits: predictions are logits; compared with logit(threshold) instead.
    """

    def __init__(
        self,
        class_names: tuple[str, ...] = SEG_CLASSES,
        threshold: float = 0.5,
        from_logits: bool = False,
    ):
        if not 0 < threshold < 1:
            raise ValueError(f"threshold must be in (0, 1), got {threshold}")
        self.class_names = tuple(class_names)
        self.threshold = threshold
        self.from_logits = from_logits
        self.reset()

    def reset(self) -> None:
        self.intersection = np.zeros(len(self.class_names), np.int64)
        self.union = np.zeros(len(self.class_names), np.int64)
        self.num_samples = 0

    def update(self, pred: np.ndarray, gt: np.ndarray) -> None:
        """Add a batch: pred [B, C, H, W] probabilities (or logits), gt [B, C, H, W] bool."""
        pred = np.asarray(pred)
        gt = np.asarray(gt)
        c = len(self.class_names)
        if pred.ndim != 4 or pred.shape[1] != c:
            raise ValueError(f"pred must be [B, C={c}, H, W], got {pred.shape}")
        if gt.shape != pred.shape:
            raise ValueError(f"gt must be [B, C, H, W] = {pred.shape}, got {gt.shape}")
        if gt.dtype != np.bool_:
            raise ValueError(f"gt must be bool, got {gt.dtype}")
        cut = (
            math.log(self.threshold / (1 - self.threshold)) if self.from_logits else self.threshold
        )
        positive = pred >= cut
        self.intersection += np.sum(positive & gt, axis=(0, 2, 3), dtype=np.int64)
        self.union += np.sum(positive | gt, axis=(0, 2, 3), dtype=np.int64)
        self.num_samples += pred.shape[0]

    def compute(self) -> dict[str, float]:
        """{class: IoU} (NaN where a class never appears in pred or gt) and 'mIoU'
        (mean over the classes with a defined IoU)."""
        with np.errstate(invalid="ignore", divide="ignore"):
            iou = np.where(self.union > 0, self.intersection / np.maximum(self.union, 1), np.nan)
        result = {name: float(v) for name, v in zip(self.class_names, iou, strict=True)}
        defined = iou[~np.isnan(iou)]
        result["mIoU"] = float(defined.mean()) if defined.size else float("nan")
        return result


def resample_to_grid(
    values: np.ndarray,
    src_bev2global: np.ndarray,
    src_hw: tuple[int, int],
    src_range: Sequence[float],
    dst_bev2global: np.ndarray,
    dst_hw: tuple[int, int],
    dst_range: Sequence[float],
) -> np.ndarray:
    """BEV maps `values [C, H, W]` on one grid, bilinearly resampled onto another:
    `[C, dst_H, dst_W] float32` (0 outside the source grid).

    A grid is (H, W) cells over (x_min, y_min, _, x_max, y_max, _) of its frame (row = y,
    column = x, cell centres at (col + 0.5, row + 0.5) cells, SPEC 2), the frame given by
    `*_bev2global [4, 4]`; the two frames must share the z axis (BEV frames do).

    The LSS evaluation setting (200 x 200 cells of 0.5 m over [-50, 50] m in the ego
    frame; `data.nuscenes_map.LSS_BEV_HW` / `LSS_PC_RANGE`): the evaluation resamples each
    frame's predicted probabilities `detections['seg']` from the model grid
    (`frame['bev2global']`, `model.bev_hw`, `model.pc_range`) onto that grid (the frame's
    ego2global) and rasterises the ground truth there directly
    (`NuScenesSource.seg_masks_on_grid(i, LSS_BEV_HW, LSS_PC_RANGE, frame='ego')`), then
    `BEVIoU.update` as on the model grid (`bevjax.evaluate`'s segmentation branch).
    """
    values = np.asarray(values, np.float32)
    if values.ndim != 3 or tuple(values.shape[1:]) != tuple(src_hw):
        raise ValueError(
            f"values must be [C, H, W] with (H, W) = {tuple(src_hw)}, got {values.shape}"
        )

    # dst pixel (col, row) -> dst metres -> global -> src metres -> src pixel, one affine map.
    def pixel_to_metres(hw, rng):
        cell_w, cell_h = (rng[3] - rng[0]) / hw[1], (rng[4] - rng[1]) / hw[0]
        return np.array(
            [[cell_w, 0, rng[0] + 0.5 * cell_w], [0, cell_h, rng[1] + 0.5 * cell_h], [0, 0, 1]]
        )

    dst_to_src = np.linalg.inv(np.asarray(src_bev2global, np.float64)) @ np.asarray(
        dst_bev2global, np.float64
    )
    planar = np.eye(3)
    planar[:2, :2], planar[:2, 2] = dst_to_src[:2, :2], dst_to_src[:2, 3]
    affine = (
        np.linalg.inv(pixel_to_metres(src_hw, src_range))
        @ planar
        @ pixel_to_metres(dst_hw, dst_range)
    )
    out = np.empty((values.shape[0], int(dst_hw[0]), int(dst_hw[1])), np.float32)
    for c in range(values.shape[0]):
        out[c] = cv2.warpAffine(
            values[c],
            affine[:2],
            (int(dst_hw[1]), int(dst_hw[0])),
            flags=cv2.INTER_LINEAR | cv2.WARP_INVERSE_MAP,
            borderMode=cv2.BORDER_CONSTANT,
            borderValue=0.0,
        )
    return out
