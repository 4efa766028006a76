"""Waymo-style 3D detection AP / APH for one class (the paper's Waymo table: vehicles,
3D IoU 0.5 and 0.7).

- 3D IoU of rotated boxes: BEV intersection area (Sutherland-Hodgman clipping of one
  rectangle by the other) times the overlap of the z extents, over the union volume.
- Matching: detections in score order (over all frames), each takes the unmatched GT of
  its frame with the highest IoU, a match iff IoU >= threshold.
- AP: area under the precision-recall curve with the precision envelope
  (max precision at any recall >= r), all points. APH: the same with each true positive
  counted with its heading accuracy w = 1 - min(|d|, 2 pi - |d|) / pi in both the
  precision and the recall numerators.

Difficulty levels as the Waymo toolkit counts them (`detection_metrics.cc`,
ComputeDetectionMeasurementFromMatchingResult): detections are matched against every GT
box of the frame; at a level, any match is a true positive, an unmatched detection a
false positive, and only the unmatched GT of that level or below are false negatives
(`gt_counted`), so recall = TP / (TP + FN) and a detection of a LEVEL_2 box does not
hurt LEVEL_1.
This follows the paper's protocol, not the Waymo toolkit bit for bit (the toolkit
matches with the Hungarian algorithm at each of its score cutoffs, where this matches
greedily in score order and integrates over all points).
Box layout: [x, y, z, w, l, h, yaw] (the first 7 of the 9-value boxes; length along yaw).
"""

from __future__ import annotations

from collections.abc import Sequence

import numpy as np

from bevjax import poses


def _cross(o, a, b) -> float:
    return (a[0] - o[0]) * (b[1] - o[1]) - (a[1] - o[1]) * (b[0] - o[0])


def clip_convex(subject: list, clip: np.ndarray) -> list:
    """Sutherland-Hodgman: the part of polygon `subject` (list of (x, y)) inside the
    convex counter-clockwise polygon `clip [K, 2]`."""
    output = list(subject)
    for i in range(len(clip)):
        a, b = clip[i], clip[(i + 1) % len(clip)]
        polygon, output = output, []
        if not polygon:
            break
        for j in range(len(polygon)):
            p, q = polygon[j], polygon[(j + 1) % len(polygon)]
            p_in, q_in = _cross(a, b, p) >= 0, _cross(a, b, q) >= 0
            if p_in:
                output.append(p)
            if p_in != q_in:
                # Intersection of segment p-q with the clip line a-b.
                dp, dq = _cross(a, b, p), _cross(a, b, q)
                t = dp / (dp - dq)
                output.append((p[0] + t * (q[0] - p[0]), p[1] + t * (q[1] - p[1])))
    return output


def polygon_area(polygon: list) -> float:
    """Shoelace area of a simple polygon (absolute value)."""
    area = 0.0
    for i in range(len(polygon)):
        (x0, y0), (x1, y1) = polygon[i], polygon[(i + 1) % len(polygon)]
        area += x0 * y1 - x1 * y0
    return abs(area) / 2


def iou_3d(boxes_a: np.ndarray, boxes_b: np.ndarray) -> np.ndarray:
    """3D IoU [A, B] of rotated boxes boxes_a [A, >=7] and boxes_b [B, >=7]."""
    boxes_a, boxes_b = _as_boxes(boxes_a, "boxes_a"), _as_boxes(boxes_b, "boxes_b")
    iou = np.zeros((boxes_a.shape[0], boxes_b.shape[0]))
    if iou.size == 0:
        return iou
    corners_a, corners_b = poses.bev_corners(boxes_a), poses.bev_corners(boxes_b)
    # Only pairs whose circumscribed circles overlap can intersect.
    radius_a = np.hypot(boxes_a[:, 3], boxes_a[:, 4]) / 2
    radius_b = np.hypot(boxes_b[:, 3], boxes_b[:, 4]) / 2
    centre_gap = np.hypot(
        boxes_a[:, None, 0] - boxes_b[None, :, 0], boxes_a[:, None, 1] - boxes_b[None, :, 1]
    )
    z_low = np.maximum(
        boxes_a[:, None, 2] - boxes_a[:, None, 5] / 2, boxes_b[None, :, 2] - boxes_b[None, :, 5] / 2
    )
    z_high = np.minimum(
        boxes_a[:, None, 2] + boxes_a[:, None, 5] / 2, boxes_b[None, :, 2] + boxes_b[None, :, 5] / 2
    )
    height = np.maximum(z_high - z_low, 0.0)
    volume_a = np.prod(boxes_a[:, 3:6], axis=1)
    volume_b = np.prod(boxes_b[:, 3:6], axis=1)
    candidates = (centre_gap < radius_a[:, None] + radius_b[None, :]) & (height > 0)
    for i, j in zip(*np.nonzero(candidates), strict=True):
        area = polygon_area(clip_convex([tuple(p) for p in corners_a[i]], corners_b[j]))
        intersection = area * height[i, j]
        iou[i, j] = intersection / (volume_a[i] + volume_b[j] - intersection)
    return iou


def heading_accuracy(yaw_pred: np.ndarray, yaw_gt: np.ndarray) -> np.ndarray:
    """1 - |smallest angle difference| / pi, in [0, 1]."""
    diff = np.abs(np.remainder(yaw_pred - yaw_gt, 2 * np.pi))
    return 1.0 - np.minimum(diff, 2 * np.pi - diff) / np.pi


def _envelope_ap(precision: np.ndarray, recall: np.ndarray) -> float:
    """All-point AP: sum of recall steps times the precision envelope."""
    r = np.concatenate([[0.0], recall])
    p = np.concatenate([precision, [0.0]])
    envelope = np.maximum.accumulate(p[::-1])[::-1][:-1]
    return float(np.sum((r[1:] - r[:-1]) * envelope))


def _as_boxes(boxes, name: str) -> np.ndarray:
    """[N, >=7] float64 (an empty input becomes [0, 7])."""
    boxes = np.asarray(boxes, np.float64)
    if boxes.size == 0:
        return np.zeros((0, 7))
    if boxes.ndim != 2 or boxes.shape[1] < 7:
        raise ValueError(f"{name} must be [N, >=7] (x, y, z, w, l, h, yaw), got {boxes.shape}")
    return boxes


def average_precision(
    gt_boxes: Sequence[np.ndarray],
    pred_boxes: Sequence[np.ndarray],
    pred_scores: Sequence[np.ndarray],
    iou_thresholds: Sequence[float] = (0.5, 0.7),
    gt_counted: Sequence[np.ndarray] | None = None,
) -> dict[str, float]:
    """AP and APH of one class over frames.

    Args:
      gt_boxes: per frame [G_f, >=7]; pred_boxes: per frame [P_f, >=7];
      pred_scores: per frame [P_f].
      gt_counted: per frame [G_f] bool, the GT boxes of the evaluated difficulty level:
        a detection may match any GT box, but only counted ones are missed when
        unmatched (default: all).
    Returns:
      {'AP@0.5', 'APH@0.5', 'AP@0.7', 'APH@0.7', 'num_gt' (counted), 'num_pred'}.
    """
    if not len(gt_boxes) == len(pred_boxes) == len(pred_scores):
        raise ValueError("gt_boxes, pred_boxes and pred_scores need one entry per frame")
    gts = [_as_boxes(g, f"gt_boxes[{f}]") for f, g in enumerate(gt_boxes)]
    preds = [_as_boxes(p, f"pred_boxes[{f}]") for f, p in enumerate(pred_boxes)]
    scores = [np.asarray(s, np.float64).reshape(-1) for s in pred_scores]
    for f, (p, s) in enumerate(zip(preds, scores, strict=True)):
        if s.shape[0] != p.shape[0]:
            raise ValueError(f"frame {f}: {p.shape[0]} boxes but {s.shape[0]} scores")
    if gt_counted is None:
        counted = [np.ones(g.shape[0], bool) for g in gts]
    else:
        if len(gt_counted) != len(gts):
            raise ValueError("gt_counted needs one entry per frame")
        counted = [np.asarray(c, bool).reshape(-1) for c in gt_counted]
        for f, (c, g) in enumerate(zip(counted, gts, strict=True)):
            if c.shape[0] != g.shape[0]:
                raise ValueError(f"frame {f}: {g.shape[0]} GT boxes but {c.shape[0]} gt_counted")
    ious = [iou_3d(p, g) for p, g in zip(preds, gts, strict=True)]  # [P_f, G_f] per frame
    frame_of = np.concatenate(
        [np.full(p.shape[0], f) for f, p in enumerate(preds)] + [np.zeros(0, int)]
    )
    row_in_frame = np.concatenate([np.arange(p.shape[0]) for p in preds] + [np.zeros(0, int)])
    score = np.concatenate(scores + [np.zeros(0)])
    num_gt = int(sum(c.sum() for c in counted))
    order = np.lexsort((np.arange(score.shape[0]), -score))  # score descending, stable

    result: dict[str, float] = {"num_gt": num_gt, "num_pred": int(score.shape[0])}
    for threshold in iou_thresholds:
        taken = [np.zeros(iou.shape[1], bool) for iou in ious]
        tp = np.zeros(score.shape[0])
        tp_counted = np.zeros(score.shape[0])  # true positives on a counted GT box
        weight = np.zeros(score.shape[0])
        for rank, k in enumerate(order):
            f, row = frame_of[k], row_in_frame[k]
            if ious[f].shape[1] == 0:
                continue
            candidate = np.where(taken[f], -1.0, ious[f][row])
            j = int(np.argmax(candidate))
            if candidate[j] >= threshold:
                taken[f][j] = True
                tp[rank] = 1.0
                tp_counted[rank] = float(counted[f][j])
                weight[rank] = heading_accuracy(preds[f][row, 6], gts[f][j, 6])
        if num_gt == 0 or score.shape[0] == 0:
            result[f"AP@{threshold}"] = 0.0
            result[f"APH@{threshold}"] = 0.0
            continue
        count = np.arange(1, score.shape[0] + 1)
        tp_cum, weight_cum = np.cumsum(tp), np.cumsum(weight)
        # TP + FN: the counted GT, plus the matched ones that are not counted.
        positives = num_gt + tp_cum - np.cumsum(tp_counted)
        result[f"AP@{threshold}"] = _envelope_ap(tp_cum / count, tp_cum / positives)
        result[f"APH@{threshold}"] = _envelope_ap(weight_cum / count, weight_cum / positives)
    return result
