"""BEV segmentation IoU per class, accumulated over a dataset (paper appendix).

IoU_c = sum over all cells of all samples of (pred_c & gt_c) / (pred_c | gt_c), with
pred_c = probability >= threshold (0.5 by default). Counts are accumulated in int64,
so the result is the dataset IoU, not a mean of per-sample IoUs.
"""

from __future__ import annotations

import math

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
