"""Recall by visibility bin (the paper's visibility figure).

nuScenes visibility levels 1..4 are the fraction of an object visible over the six
cameras: 0-40 %, 40-60 %, 60-80 %, 80-100 %. The GT is split into these subsets; each
sample keeps its `max_predictions` highest-scoring detections (300, as in the paper;
the cap is applied before the range filter, to what the detector outputs);
detections are matched to GT exactly as in the detection metric (class-aware, greedy by
score, nearest centre, strictly closer than `dist_th` = 2 m), with the detection
metric's range and zero-point filters. The recall of a bin is the mean over classes with
GT in that bin of (matched GT / GT) ("the average recall of all categories").
"""

from __future__ import annotations

from collections.abc import Mapping, Sequence
from typing import Any

import numpy as np

from bevjax.eval import detection as det

VISIBILITY_BINS = {1: "0-40", 2: "40-60", 3: "60-80", 4: "80-100"}


def top_k_per_sample(table: det.BoxTable, k: int) -> np.ndarray:
    """keep [N] bool: the k highest-scoring boxes of each sample (detection tie order)."""
    order = det.processing_order(table.score)
    rank = det.rank_in_groups(table.sample_index, order)
    return rank < k


def recall_by_visibility(
    gt: Mapping[str, Sequence[Mapping[str, Any]]],
    pred: Mapping[str, Sequence[Mapping[str, Any]]],
    ego_translations: Mapping[str, Sequence[float]] | None = None,
    *,
    dist_th: float = 2.0,
    max_predictions: int = 300,
    class_range: Mapping[str, float] = det.CLASS_RANGE,
) -> dict[str, Any]:
    """Recall per visibility bin.

    Args:
      gt, pred, ego_translations: as `detection.evaluate`; GT boxes carry `visibility`
        (1..4; boxes without it are left out of every bin).
      dist_th: centre-distance threshold of a match (m, strict).
      max_predictions: detections kept per sample (highest scores).
    Returns:
      {'recall': {bin: mean recall over classes}, 'per_class': {bin: {class: recall}},
       'num_gt': {bin: count}, 'pooled_recall': {bin: matched / GT over all classes}}.
    """
    tokens = tuple(pred)
    missing = [t for t in gt if t not in pred] + [t for t in pred if t not in gt]
    if missing:
        raise ValueError(f"samples in gt and pred must match; e.g. {missing[0]!r} is in only one")
    gt_table = det.box_table(gt, tokens, is_gt=True)
    pred_table = det.box_table(pred, tokens)
    # The cap applies to what the detector outputs, before the evaluation filters.
    pred_table = pred_table.select(top_k_per_sample(pred_table, max_predictions))
    gt_table = gt_table.select(det.filter_boxes(gt_table, ego_translations, class_range))
    pred_table = pred_table.select(det.filter_boxes(pred_table, ego_translations, class_range))

    num_classes = len(det.CLASS_NAMES)
    matched = det.greedy_match(
        gt_table.translation[:, :2],
        gt_table.sample_index * num_classes + gt_table.label,
        pred_table.translation[:, :2],
        pred_table.sample_index * num_classes + pred_table.label,
        det.processing_order(pred_table.score),
        [dist_th],
    )[0]
    found = np.zeros(len(gt_table), bool)
    found[matched[matched >= 0]] = True

    result: dict[str, Any] = {"recall": {}, "per_class": {}, "num_gt": {}, "pooled_recall": {}}
    for level, name in VISIBILITY_BINS.items():
        in_bin = gt_table.visibility == level
        per_class = {}
        for c, class_name in enumerate(det.CLASS_NAMES):
            rows = in_bin & (gt_table.label == c)
            if rows.any():
                per_class[class_name] = float(found[rows].mean())
        result["per_class"][name] = per_class
        result["recall"][name] = (
            float(np.mean(list(per_class.values()))) if per_class else float("nan")
        )
        result["num_gt"][name] = int(in_bin.sum())
        result["pooled_recall"][name] = (
            float(found[in_bin].mean()) if in_bin.any() else float("nan")
        )
    return result
