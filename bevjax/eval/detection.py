"""nuScenes detection metrics (devkit config `detection_cvpr_2019`), vectorised in numpy.

The definition is the official one (SPEC 6), reproduced number for number:

- Filters (GT and predictions alike): a box is kept if its 2D centre distance to the
  ego position is strictly below its class range; GT boxes with `num_pts == 0`
  (lidar + radar points) are dropped; optionally bicycles / motorcycles whose centre
  lies in a bicycle rack are dropped (the devkit does this from its tables).
- Matching per class and distance threshold d: predictions sorted by score
  (descending over all samples; ties: the later box in file order first, as the
  devkit's `sorted(...)[::-1]`), each takes the nearest unmatched GT of its class and
  sample by 2D centre distance (ties: the earlier GT), a match iff distance < d.
- Precision / recall / confidence interpolated onto 101 recall points (np.interp,
  right=0); AP = mean(max(p - 0.1, 0)) over recall points 11..100, divided by 0.9.
- TP errors at d = 2 m: NaN-aware cumulative means along the score order, resampled at
  the 101 points through the confidence, mean over points 11..max-recall point
  (1.0 if recall never passes 0.1). cone: no AAE / AVE / AOE; barrier: no AAE / AVE;
  barrier yaw period pi.
- mAP, mTP (NaN-ignoring), TP scores max(0, 1 - mTP), NDS = (5 mAP + sum scores) / 10.

The greedy matching is sequential only within one (sample, class) group, so it runs
as one loop over "rank within the group", vectorised over all groups and thresholds,
on the sparse set of (prediction, GT) pairs closer than the largest threshold.

Box layout here: `translation [N, 3]` global, `size [N, 3]` (w, l, h), `yaw [N]`
(of the box length axis, from the quaternion by `poses.quat_to_yaw`, the devkit's
`quaternion_yaw`), `velocity [N, 2]` global.
"""

from __future__ import annotations

import dataclasses
import json
import math
import os
import tempfile
from collections.abc import Mapping, Sequence
from typing import Any

import numpy as np

from bevjax import poses
from bevjax.constants import METRIC_KEYS

# Label order (SPEC 6) and the attribute order that `gt_attrs` index: the data's.
from bevjax.data.common import ATTRIBUTE_NAMES, CLASS_NAMES

# The devkit's own class order; class means are taken in this order so that float
# sums round exactly as the devkit's.
DEVKIT_CLASS_ORDER = (
    "car",
    "truck",
    "bus",
    "trailer",
    "construction_vehicle",
    "pedestrian",
    "motorcycle",
    "bicycle",
    "traffic_cone",
    "barrier",
)
CLASS_RANGE = {
    "car": 50.0,
    "truck": 50.0,
    "bus": 50.0,
    "trailer": 50.0,
    "construction_vehicle": 50.0,
    "pedestrian": 40.0,
    "motorcycle": 40.0,
    "bicycle": 40.0,
    "traffic_cone": 30.0,
    "barrier": 30.0,
}
# The attribute a detector without an attribute head reports (mmdet3d / BEVFormer).
DEFAULT_ATTRIBUTE = {
    "car": "vehicle.parked",
    "pedestrian": "pedestrian.moving",
    "trailer": "vehicle.parked",
    "truck": "vehicle.parked",
    "bus": "vehicle.moving",
    "motorcycle": "cycle.without_rider",
    "construction_vehicle": "vehicle.parked",
    "bicycle": "cycle.without_rider",
    "barrier": "",
    "traffic_cone": "",
}
MOVING_SPEED = 0.2  # m/s; above it a vehicle is 'moving' and a cycle 'with_rider'
TP_METRICS = ("trans_err", "scale_err", "orient_err", "vel_err", "attr_err")
TP_SHORT = {
    "trans_err": "ATE",
    "scale_err": "ASE",
    "orient_err": "AOE",
    "vel_err": "AVE",
    "attr_err": "AAE",
}
# Errors the devkit does not define for a class (reported NaN, ignored in the means).
UNDEFINED_ERRORS = {
    "traffic_cone": ("attr_err", "vel_err", "orient_err"),
    "barrier": ("attr_err", "vel_err"),
}
NUM_RECALL_POINTS = 101
RESULT_FIELDS = (
    "sample_token",
    "translation",
    "size",
    "rotation",
    "velocity",
    "detection_name",
    "detection_score",
    "attribute_name",
)
DEFAULT_META = {
    "use_camera": True,
    "use_lidar": False,
    "use_radar": False,
    "use_map": False,
    "use_external": False,
}

_CLASS_INDEX = {name: i for i, name in enumerate(CLASS_NAMES)}
_ATTRIBUTE_INDEX = {name: i for i, name in enumerate(ATTRIBUTE_NAMES)} | {"": -1}


@dataclasses.dataclass(frozen=True)
class DetectionConfig:
    """The knobs of `detection_cvpr_2019` (the defaults are that config)."""

    class_range: Mapping[str, float] = dataclasses.field(default_factory=lambda: CLASS_RANGE)
    dist_ths: tuple[float, ...] = (0.5, 1.0, 2.0, 4.0)
    dist_th_tp: float = 2.0
    min_recall: float = 0.1
    min_precision: float = 0.1
    max_boxes_per_sample: int = 500
    mean_ap_weight: float = 5.0

    def __post_init__(self):
        if set(self.class_range) != set(CLASS_NAMES):
            raise ValueError(f"class_range must name exactly {CLASS_NAMES}, got {self.class_range}")
        if self.dist_th_tp not in self.dist_ths:
            raise ValueError(
                f"dist_th_tp {self.dist_th_tp} must be one of dist_ths {self.dist_ths}"
            )
        if not (0 <= self.min_precision < 1 and 0 <= self.min_recall <= 1):
            raise ValueError("need 0 <= min_precision < 1 and 0 <= min_recall <= 1")


# --------------------------------------------------------------------- box tables
@dataclasses.dataclass(frozen=True)
class BoxTable:
    """Boxes of many samples as columns (N boxes over the samples `sample_tokens`)."""

    sample_tokens: tuple[str, ...]
    sample_index: np.ndarray  # [N] int64, into sample_tokens
    translation: np.ndarray  # [N, 3] float64, global
    size: np.ndarray  # [N, 3] float64, (w, l, h)
    yaw: np.ndarray  # [N] float64
    velocity: np.ndarray  # [N, 2] float64 (NaN allowed in GT)
    label: np.ndarray  # [N] int64, into CLASS_NAMES
    score: np.ndarray  # [N] float64 (NaN for GT)
    attribute: np.ndarray  # [N] int64, into ATTRIBUTE_NAMES, -1 for ''
    num_pts: np.ndarray  # [N] int64, -1 unknown
    visibility: np.ndarray  # [N] int64, nuScenes level 1..4, 0 unknown

    def __len__(self) -> int:
        return int(self.sample_index.shape[0])

    def select(self, keep: np.ndarray) -> BoxTable:
        """The rows where `keep [N] bool` (order kept)."""
        fields = {
            f.name: getattr(self, f.name)[keep]
            for f in dataclasses.fields(self)
            if f.name != "sample_tokens"
        }
        return BoxTable(sample_tokens=self.sample_tokens, **fields)


def _box_error(token: str, index: int, field: str, problem: str) -> ValueError:
    return ValueError(f"sample {token!r} box {index}: field {field!r} {problem}")


def _find_bad_vector(boxes_by_sample, tokens, field: str, length: int, allow_nan: bool):
    """Slow scan that names the first box whose `field` is not `length` finite numbers."""
    for token in tokens:
        for i, box in enumerate(boxes_by_sample[token]):
            if field not in box:
                raise _box_error(token, i, field, "is missing")
            value = box[field]
            try:
                arr = np.asarray(value, dtype=np.float64)
            except (TypeError, ValueError):
                raise _box_error(token, i, field, f"is not numeric: {value!r}") from None
            if arr.shape != (length,):
                raise _box_error(token, i, field, f"must have {length} numbers, got {value!r}")
            bad = ~np.isfinite(arr) & ~(allow_nan & np.isnan(arr))
            if bad.any():
                raise _box_error(token, i, field, f"must be finite, got {value!r}")


def _lookup(flat: list, field: str, index: Mapping[str, int], default: str | None) -> np.ndarray:
    """index[box[field]] per box [N] int64; unknown or unhashable names give -2."""

    def one(box):
        try:
            return index.get(box.get(field, default), -2)
        except TypeError:
            return -2

    return np.array([one(box) for box in flat], np.int64).reshape(len(flat))


def box_table(
    boxes_by_sample: Mapping[str, Sequence[Mapping[str, Any]]],
    sample_tokens: Sequence[str] | None = None,
    *,
    is_gt: bool = False,
    max_boxes_per_sample: int | None = None,
) -> BoxTable:
    """Columns of boxes in the official result format (SPEC 6), validated.

    Args:
      boxes_by_sample: sample_token -> list of box dicts (`translation`, `size`,
        `rotation` wxyz, `velocity`, `detection_name`, `attribute_name`; predictions
        also `detection_score`; GT optionally `num_pts`, `visibility`).
      sample_tokens: the samples and their order (default: the mapping's order, which
        is the devkit's tie order).
      is_gt: GT boxes may have NaN velocities and need no score.
      max_boxes_per_sample: reject samples with more boxes (predictions: 500).
    Raises:
      ValueError naming the sample token, the box index and the field.
    """
    tokens = tuple(boxes_by_sample) if sample_tokens is None else tuple(sample_tokens)
    counts = []
    for token in tokens:
        if token not in boxes_by_sample:
            raise ValueError(f"sample {token!r} has no entry (expected a list of boxes)")
        boxes = boxes_by_sample[token]
        if not isinstance(boxes, (list, tuple)):
            raise ValueError(f"sample {token!r}: expected a list of boxes, got {type(boxes)}")
        if max_boxes_per_sample is not None and len(boxes) > max_boxes_per_sample:
            raise ValueError(
                f"sample {token!r} has {len(boxes)} boxes; at most {max_boxes_per_sample} allowed"
            )
        counts.append(len(boxes))
    flat = [box for token in tokens for box in boxes_by_sample[token]]
    n = len(flat)
    if not all(isinstance(box, Mapping) for box in flat):
        for token in tokens:
            for i, box in enumerate(boxes_by_sample[token]):
                if not isinstance(box, Mapping):
                    raise ValueError(f"sample {token!r} box {i}: expected an object, got {box!r}")
    sample_index = np.repeat(np.arange(len(tokens), dtype=np.int64), counts)

    def vector(field: str, length: int, allow_nan: bool = False) -> np.ndarray:
        try:
            arr = np.array([box[field] for box in flat], dtype=np.float64).reshape(n, length)
        except (KeyError, TypeError, ValueError):
            arr = None
        ok = arr is not None and arr.shape == (n, length)
        if ok:
            bad = ~np.isfinite(arr) & ~(allow_nan & np.isnan(arr))
            ok = not bad.any()
        if not ok:
            _find_bad_vector(boxes_by_sample, tokens, field, length, allow_nan)
            raise ValueError(f"field {field!r}: expected {length} numbers per box")
        return arr

    def token_of(row: int) -> tuple[str, int]:
        s = int(sample_index[row])
        return tokens[s], row - int(np.sum(counts[:s]))

    translation = vector("translation", 3)
    size = vector("size", 3)
    rotation = vector("rotation", 4)
    velocity = vector("velocity", 2, allow_nan=is_gt)
    if n and not (size > 0).all():
        raise _box_error(*token_of(int(np.argmin((size > 0).all(axis=1)))), "size", "must be > 0")
    norms = np.linalg.norm(rotation, axis=1)
    if n and not (norms > 1e-12).all():
        raise _box_error(*token_of(int(np.argmin(norms))), "rotation", "must be non-zero")

    label = _lookup(flat, "detection_name", _CLASS_INDEX, None)
    if n and label.min() < 0:
        row = int(np.argmin(label))
        name = flat[row].get("detection_name")
        raise _box_error(*token_of(row), "detection_name", f"unknown class {name!r}")
    attribute = _lookup(flat, "attribute_name", _ATTRIBUTE_INDEX, "")
    if n and attribute.min() < -1:
        row = int(np.argmin(attribute))
        attr = flat[row].get("attribute_name")
        raise _box_error(*token_of(row), "attribute_name", f"unknown attribute {attr!r}")

    if is_gt:
        score = np.full(n, np.nan)
    else:
        values = [box.get("detection_score") for box in flat]
        numeric = all(type(v) is float or type(v) is int for v in values)
        score = np.array(values, np.float64) if numeric else None
        if score is None or not np.isfinite(score).all():
            for row, value in enumerate(values):
                if type(value) not in (float, int) or not math.isfinite(value):
                    raise _box_error(
                        *token_of(row), "detection_score", f"must be a finite number: {value!r}"
                    )
    num_pts = np.array([int(box.get("num_pts", -1)) for box in flat], np.int64)
    visibility = np.array([int(box.get("visibility", 0)) for box in flat], np.int64)
    return BoxTable(
        sample_tokens=tokens,
        sample_index=sample_index,
        translation=translation.reshape(n, 3),
        size=size.reshape(n, 3),
        yaw=poses.quat_to_yaw(rotation.reshape(n, 4)).reshape(n),
        velocity=velocity.reshape(n, 2),
        label=label,
        score=score,
        attribute=attribute,
        num_pts=num_pts,
        visibility=visibility,
    )


# ----------------------------------------------------------------------- filters
def _ego_xy(table: BoxTable, ego_translations: Mapping[str, Sequence[float]] | None):
    """Ego (x, y) [S, 2] per sample of `table` (zeros: translations are ego-relative)."""
    if ego_translations is None:
        return np.zeros((len(table.sample_tokens), 2))
    missing = [t for t in table.sample_tokens if t not in ego_translations]
    if missing:
        raise ValueError(f"ego_translations has no entry for sample {missing[0]!r}")
    ego = np.array([np.asarray(ego_translations[t], np.float64)[:2] for t in table.sample_tokens])
    return ego.reshape(-1, 2)


def _points_in_boxes(points: np.ndarray, racks: np.ndarray) -> np.ndarray:
    """points [P, 3] inside any of racks [R, 10] (x, y, z, w, l, h, qw, qx, qy, qz),
    faces inclusive like the devkit's points_in_box -> [P] bool."""
    if racks.shape[0] == 0 or points.shape[0] == 0:
        return np.zeros(points.shape[0], bool)
    rotation = poses.quat_to_matrix(racks[:, 6:10])
    local = np.einsum("rji,prj->pri", rotation, points[:, None, :] - racks[None, :, :3])
    half = np.stack([racks[:, 4], racks[:, 3], racks[:, 5]], axis=1) / 2.0  # (l, w, h) / 2
    return (np.abs(local) <= half[None]).all(axis=2).any(axis=1)


def filter_boxes(
    table: BoxTable,
    ego_translations: Mapping[str, Sequence[float]] | None,
    class_range: Mapping[str, float] = CLASS_RANGE,
    bike_racks: Mapping[str, Sequence[Mapping[str, Any]]] | None = None,
) -> np.ndarray:
    """keep [N] bool: inside the class range, not a zero-point GT, not a cycle in a rack.

    Args:
      bike_racks: optional sample_token -> list of boxes (`translation`, `size`,
        `rotation`) of `static_object.bicycle_rack` annotations.
    """
    ego = _ego_xy(table, ego_translations)
    offset = table.translation[:, :2] - ego[table.sample_index]
    ego_dist = np.sqrt(offset[:, 0] ** 2 + offset[:, 1] ** 2)
    max_dist = np.array([class_range[name] for name in CLASS_NAMES])[table.label]
    keep = (ego_dist < max_dist) & (table.num_pts != 0)
    if bike_racks:
        cycles = np.isin(table.label, [_CLASS_INDEX["bicycle"], _CLASS_INDEX["motorcycle"]])
        for s, token in enumerate(table.sample_tokens):
            racks = bike_racks.get(token, [])
            rows = np.flatnonzero(cycles & keep & (table.sample_index == s))
            if not racks or rows.size == 0:
                continue
            rack_array = np.array(
                [list(r["translation"]) + list(r["size"]) + list(r["rotation"]) for r in racks],
                np.float64,
            )
            keep[rows[_points_in_boxes(table.translation[rows], rack_array)]] = False
    return keep


# ---------------------------------------------------------------------- matching
def processing_order(score: np.ndarray) -> np.ndarray:
    """The devkit's order [N]: score descending, ties by the later row first."""
    return np.lexsort((np.arange(score.shape[0]), score))[::-1]


def rank_in_groups(group: np.ndarray, order: np.ndarray) -> np.ndarray:
    """rank [N]: position of each row among the rows of its group, in `order` [N]."""
    group_in_order = group[order]
    by_group = np.argsort(group_in_order, kind="stable")
    sorted_groups = group_in_order[by_group]
    rank = np.empty(group.shape[0], np.int64)
    rank[order[by_group]] = np.arange(group.shape[0]) - np.searchsorted(
        sorted_groups, sorted_groups
    )
    return rank


def greedy_match(
    gt_xy: np.ndarray,
    gt_group: np.ndarray,
    pred_xy: np.ndarray,
    pred_group: np.ndarray,
    order: np.ndarray,
    thresholds: Sequence[float],
    chunk_pairs: int = 1 << 22,
) -> np.ndarray:
    """Greedy nearest-centre matching, all groups and thresholds at once.

    Predictions are taken in `order`; each takes the nearest unmatched GT of its group
    (a group is one class in one sample) by 2D distance, ties to the earlier GT, and
    matches iff that distance < threshold.

    Args:
      gt_xy [G, 2], gt_group [G] int; pred_xy [P, 2], pred_group [P] int;
      order [P]: a permutation of the predictions (processing order).
    Returns:
      matched [T, P] int64: the GT row each prediction matched per threshold, -1 if none.
    """
    thresholds = np.asarray(thresholds, np.float64)
    num_pred, num_gt = pred_xy.shape[0], gt_xy.shape[0]
    matched = np.full((thresholds.shape[0], num_pred), -1, np.int64)
    if num_pred == 0 or num_gt == 0:
        return matched
    max_threshold = float(thresholds.max())
    num_groups = int(max(gt_group.max(), pred_group.max())) + 1

    # GT sorted by group; a stable sort keeps the file order inside a group (tie rule).
    gt_sort = np.argsort(gt_group, kind="stable")
    group_of_sorted = gt_group[gt_sort]
    starts = np.searchsorted(group_of_sorted, np.arange(num_groups), "left")
    ends = np.searchsorted(group_of_sorted, np.arange(num_groups), "right")

    rank = rank_in_groups(pred_group, order)

    # Sparse candidate pairs: same group and closer than the largest threshold.
    candidates = ends[pred_group] - starts[pred_group]
    cum = np.cumsum(candidates)
    pair_pred, pair_gt, pair_dist = [], [], []
    lo = 0
    while lo < num_pred:
        base = cum[lo - 1] if lo else 0
        hi = int(np.searchsorted(cum, base + chunk_pairs, "right"))
        hi = max(hi, lo + 1)
        preds = np.arange(lo, hi)
        counts = candidates[lo:hi]
        total = int(counts.sum())
        if total:
            p = np.repeat(preds, counts)
            first = np.repeat(np.cumsum(counts) - counts, counts)
            g = np.repeat(starts[pred_group[preds]], counts) + (np.arange(total) - first)
            delta = pred_xy[p] - gt_xy[gt_sort[g]]
            dist = np.sqrt(delta[:, 0] * delta[:, 0] + delta[:, 1] * delta[:, 1])
            close = dist < max_threshold
            pair_pred.append(p[close])
            pair_gt.append(g[close])
            pair_dist.append(dist[close])
        lo = hi
    if not pair_pred or sum(p.shape[0] for p in pair_pred) == 0:
        return matched
    pair_pred = np.concatenate(pair_pred)
    pair_gt = np.concatenate(pair_gt)
    pair_dist = np.concatenate(pair_dist)
    pair_rank = rank[pair_pred]
    sort = np.lexsort((pair_gt, pair_dist, pair_pred, pair_rank))
    pair_pred, pair_gt, pair_dist, pair_rank = (
        pair_pred[sort],
        pair_gt[sort],
        pair_dist[sort],
        pair_rank[sort],
    )

    # One step per rank: the predictions of one rank are in distinct groups, so they
    # never compete for a GT, and all of them are decided at once.
    taken = np.zeros((thresholds.shape[0], num_gt), bool)  # by sorted GT position
    bounds = np.searchsorted(pair_rank, np.arange(int(pair_rank[-1]) + 2))
    for r in range(int(pair_rank[-1]) + 1):
        lo, hi = bounds[r], bounds[r + 1]
        if lo == hi:
            continue
        p, g, d = pair_pred[lo:hi], pair_gt[lo:hi], pair_dist[lo:hi]
        segment = np.cumsum(np.r_[True, p[1:] != p[:-1]])
        for t, threshold in enumerate(thresholds):
            ok = np.flatnonzero((d < threshold) & ~taken[t, g])
            if ok.size == 0:
                continue
            s = segment[ok]
            first = ok[np.r_[True, s[1:] != s[:-1]]]
            taken[t, g[first]] = True
            matched[t, p[first]] = gt_sort[g[first]]
    return matched


# ------------------------------------------------------------------- accumulation
def _cummean(x: np.ndarray) -> np.ndarray:
    """NaN-ignoring cumulative mean; all NaN -> ones (the devkit's cummean)."""
    if np.isnan(x).all():
        return np.ones(x.shape[0])
    sums = np.nancumsum(x)
    counts = np.cumsum(~np.isnan(x))
    return np.divide(sums, counts, out=np.zeros_like(sums), where=counts != 0)


def _no_predictions() -> dict[str, np.ndarray]:
    curve = {
        "recall": np.linspace(0, 1, NUM_RECALL_POINTS),
        "precision": np.zeros(NUM_RECALL_POINTS),
        "confidence": np.zeros(NUM_RECALL_POINTS),
    }
    for name in TP_METRICS:
        curve[name] = np.ones(NUM_RECALL_POINTS)
    return curve


def angle_diff(x: np.ndarray, y: np.ndarray, period: float) -> np.ndarray:
    """Signed smallest difference from angle y to x with the given period, in (-pi, pi]."""
    diff = np.remainder(x - y + period / 2, period) - period / 2
    return np.where(diff > np.pi, diff - 2 * np.pi, diff)


def _match_errors(gt: BoxTable, pred: BoxTable, gt_rows, pred_rows, period: float):
    """The five TP errors of matched pairs, name -> [M] (devkit definitions)."""
    delta = pred.translation[pred_rows, :2] - gt.translation[gt_rows, :2]
    trans = np.sqrt(delta[:, 0] * delta[:, 0] + delta[:, 1] * delta[:, 1])
    dv = pred.velocity[pred_rows] - gt.velocity[gt_rows]
    vel = np.sqrt(dv[:, 0] * dv[:, 0] + dv[:, 1] * dv[:, 1])
    size_gt, size_pred = gt.size[gt_rows], pred.size[pred_rows]
    intersection = np.prod(np.minimum(size_gt, size_pred), axis=1)
    union = np.prod(size_gt, axis=1) + np.prod(size_pred, axis=1) - intersection
    scale = 1 - intersection / union
    orient = np.abs(angle_diff(gt.yaw[gt_rows], pred.yaw[pred_rows], period))
    gt_attr = gt.attribute[gt_rows]
    accuracy = np.where(gt_attr < 0, np.nan, (gt_attr == pred.attribute[pred_rows]) * 1.0)
    attr = 1 - accuracy
    return {
        "trans_err": trans,
        "scale_err": scale,
        "orient_err": orient,
        "vel_err": vel,
        "attr_err": attr,
    }


def _accumulate(is_tp: np.ndarray, conf: np.ndarray, npos: int, errors: dict | None):
    """Curves of one class at one threshold, from predictions in processing order.

    is_tp [n] bool, conf [n] scores; errors: name -> [num TP] errors (TP threshold only).
    """
    if npos == 0 or not is_tp.any():
        return _no_predictions()
    tp = np.cumsum(is_tp).astype(float)
    fp = np.cumsum(~is_tp).astype(float)
    precision = tp / (fp + tp)
    recall = tp / float(npos)
    recall_points = np.linspace(0, 1, NUM_RECALL_POINTS)
    curve = {
        "recall": recall_points,
        "precision": np.interp(recall_points, recall, precision, right=0),
        "confidence": np.interp(recall_points, recall, conf, right=0),
    }
    if errors is not None:
        match_conf = conf[is_tp]
        for name in TP_METRICS:
            mean = _cummean(errors[name])
            # np.interp needs increasing x: both confidences run descending.
            curve[name] = np.interp(curve["confidence"][::-1], match_conf[::-1], mean[::-1])[::-1]
    return curve


def calc_ap(precision: np.ndarray, min_recall: float, min_precision: float) -> float:
    """AP of an interpolated precision curve [101]: points past min recall, less min precision."""
    clipped = np.copy(precision)[round(100 * min_recall) + 1 :] - min_precision
    clipped[clipped < 0] = 0
    return float(np.mean(clipped)) / (1.0 - min_precision)


def calc_tp(curve: dict, min_recall: float, metric_name: str) -> float:
    """Mean error from the first point past min recall to the max-recall point (or 1.0)."""
    first = round(100 * min_recall) + 1
    non_zero = np.nonzero(curve["confidence"])[0]
    last = int(non_zero[-1]) if non_zero.size else 0
    if last < first:
        return 1.0
    return float(np.mean(curve[metric_name][first : last + 1]))


# ---------------------------------------------------------------------- evaluate
def evaluate_tables(
    gt: BoxTable,
    pred: BoxTable,
    config: DetectionConfig | None = None,
    return_curves: bool = False,
) -> dict[str, Any]:
    """Metrics of filtered box tables (same `sample_tokens`); see `evaluate`."""
    config = config or DetectionConfig()
    if gt.sample_tokens != pred.sample_tokens:
        raise ValueError("gt and pred tables must share sample_tokens (same order)")
    num_classes = len(CLASS_NAMES)
    order = processing_order(pred.score)
    matched = greedy_match(
        gt.translation[:, :2],
        gt.sample_index * num_classes + gt.label,
        pred.translation[:, :2],
        pred.sample_index * num_classes + pred.label,
        order,
        config.dist_ths,
    )
    tp_index = list(config.dist_ths).index(config.dist_th_tp)
    label_in_order = pred.label[order]
    per_class, curves = {}, {}
    for c, name in enumerate(CLASS_NAMES):
        npos = int(np.sum(gt.label == c))
        class_order = order[label_in_order == c]
        conf = pred.score[class_order]
        entry = {}
        class_curves = {}
        for t, threshold in enumerate(config.dist_ths):
            match = matched[t, class_order]
            is_tp = match >= 0
            errors = None
            if t == tp_index and is_tp.any():
                period = np.pi if name == "barrier" else 2 * np.pi
                errors = _match_errors(gt, pred, match[is_tp], class_order[is_tp], period)
            curve = _accumulate(is_tp, conf, npos, errors)
            class_curves[threshold] = curve
            entry[f"AP@{threshold}"] = calc_ap(
                curve["precision"], config.min_recall, config.min_precision
            )
        entry["AP"] = float(np.mean([entry[f"AP@{th}"] for th in config.dist_ths]))
        for metric in TP_METRICS:
            if metric in UNDEFINED_ERRORS.get(name, ()):
                value = float("nan")
            else:
                value = calc_tp(class_curves[config.dist_th_tp], config.min_recall, metric)
            entry[TP_SHORT[metric]] = value
        entry["num_gt"] = npos
        entry["num_pred"] = int(class_order.shape[0])
        per_class[name] = entry
        curves[name] = class_curves

    mean_ap = float(np.mean([per_class[n]["AP"] for n in DEVKIT_CLASS_ORDER]))
    result: dict[str, Any] = {"mAP": mean_ap}
    tp_scores = {}
    for metric in TP_METRICS:
        short = TP_SHORT[metric]
        error = float(np.nanmean([per_class[n][short] for n in DEVKIT_CLASS_ORDER]))
        result[f"m{short}"] = error
        tp_scores[short] = max(0.0, 1.0 - error)
    total = config.mean_ap_weight * mean_ap + np.sum(list(tp_scores.values()))
    result["NDS"] = float(total) / float(config.mean_ap_weight + len(tp_scores))
    result["tp_scores"] = tp_scores
    result["per_class"] = per_class
    result["num_samples"] = len(gt.sample_tokens)
    if return_curves:
        result["curves"] = curves
    return result


def evaluate(
    gt: Mapping[str, Sequence[Mapping[str, Any]]],
    pred: Mapping[str, Sequence[Mapping[str, Any]]],
    ego_translations: Mapping[str, Sequence[float]] | None = None,
    *,
    config: DetectionConfig | None = None,
    bike_racks: Mapping[str, Sequence[Mapping[str, Any]]] | None = None,
    return_curves: bool = False,
) -> dict[str, Any]:
    """nuScenes detection metrics of predictions against GT (official definition).

    Args:
      gt: sample_token -> list of GT boxes in the result format (SPEC 6) plus `num_pts`
        (lidar + radar points; boxes with 0 are dropped, missing means unknown, kept).
      pred: sample_token -> list of predicted boxes (result format). The devkit needs
        the same sample set in both; a sample without detections is an empty list.
        Every prediction value must be finite (the devkit would take NaN velocities
        and leave them out of AVE, which rewards NaN); at most 500 boxes per sample.
      ego_translations: sample_token -> ego position [3] (global) for the range filter;
        None: translations are already ego-relative.
      config: DetectionConfig (default detection_cvpr_2019).
      bike_racks: optional sample_token -> bicycle-rack boxes for the devkit's
        bike-rack filter of bicycles / motorcycles.
      return_curves: also return the 101-point curves per class and threshold.
    Returns:
      {'mAP', 'NDS', 'mATE', 'mASE', 'mAOE', 'mAVE', 'mAAE', 'tp_scores',
       'per_class': {name: {'AP@0.5', 'AP@1.0', 'AP@2.0', 'AP@4.0', 'AP', 'ATE', 'ASE',
       'AOE', 'AVE', 'AAE', 'num_gt', 'num_pred'}}, 'num_samples'} (+ 'curves').
    """
    config = config or DetectionConfig()
    missing = [t for t in gt if t not in pred]
    extra = [t for t in pred if t not in gt]
    if missing or extra:
        raise ValueError(
            "samples in gt and pred must match (the devkit requires it): "
            f"{len(missing)} gt samples missing from pred (e.g. {missing[:1]}), "
            f"{len(extra)} pred samples not in gt (e.g. {extra[:1]})"
        )
    tokens = tuple(pred)  # the prediction file's order decides score ties, as in the devkit
    gt_table = box_table(gt, tokens, is_gt=True)
    pred_table = box_table(pred, tokens, max_boxes_per_sample=config.max_boxes_per_sample)
    gt_table = gt_table.select(
        filter_boxes(gt_table, ego_translations, config.class_range, bike_racks)
    )
    pred_table = pred_table.select(
        filter_boxes(pred_table, ego_translations, config.class_range, bike_racks)
    )
    return evaluate_tables(gt_table, pred_table, config, return_curves)


# -------------------------------------------------------------------- reporting
_CLASS_COLUMNS = ("AP", "ATE", "ASE", "AOE", "AVE", "AAE")


def _fmt(value: float) -> str:
    return "nan" if value is None or not np.isfinite(value) else f"{value:.3f}"


def format_table(result: Mapping[str, Any]) -> str:
    """Paper-style plain-text summary (NDS, mAP, mATE ... mAAE) and per-class table."""
    head = "  ".join(f"{k:>6}" for k in METRIC_KEYS)
    row = "  ".join(f"{_fmt(result[k]):>6}" for k in METRIC_KEYS)
    lines = [head, row, ""]
    lines.append(f"{'class':<22}" + "".join(f"{c:>8}" for c in _CLASS_COLUMNS))
    for name in CLASS_NAMES:
        entry = result["per_class"][name]
        lines.append(f"{name:<22}" + "".join(f"{_fmt(entry[c]):>8}" for c in _CLASS_COLUMNS))
    return "\n".join(lines)


def format_markdown(result: Mapping[str, Any]) -> str:
    """The same tables as Markdown."""
    lines = ["| " + " | ".join(METRIC_KEYS) + " |", "|" + "---|" * len(METRIC_KEYS)]
    lines.append("| " + " | ".join(_fmt(result[k]) for k in METRIC_KEYS) + " |")
    lines += ["", "| class | " + " | ".join(_CLASS_COLUMNS) + " |"]
    lines.append("|---|" + "---|" * len(_CLASS_COLUMNS))
    for name in CLASS_NAMES:
        entry = result["per_class"][name]
        lines.append(f"| {name} | " + " | ".join(_fmt(entry[c]) for c in _CLASS_COLUMNS) + " |")
    return "\n".join(lines) + "\n"


# ------------------------------------------------------- model output -> results
def _orthonormal(rotation: np.ndarray) -> np.ndarray:
    """Nearest rotation to [3, 3] (float32 poses drift from orthonormal)."""
    u, _, vt = np.linalg.svd(rotation)
    return u @ vt


def boxes_to_global(boxes: np.ndarray, bev2global: np.ndarray):
    """BEV-frame boxes [M, 9] (x, y, z, w, l, h, yaw, vx, vy) -> the result format's fields.

    Returns (translation [M, 3], size [M, 3] (w, l, h), rotation [M, 4] wxyz,
    velocity [M, 2]): centre mapped by bev2global [4, 4], orientation = bev2global's
    rotation composed with the yaw about z, velocity (vx, vy, 0) rotated, first two
    components kept (as mmdet3d does). The one conversion for predictions and GT.
    """
    boxes = np.asarray(boxes, np.float64)
    bev2global = np.asarray(bev2global, np.float64)
    if boxes.ndim != 2 or boxes.shape[1] != 9:
        raise ValueError(f"boxes must be [M, 9], got {boxes.shape}")
    if bev2global.shape != (4, 4):
        raise ValueError(f"bev2global must be [4, 4], got {bev2global.shape}")
    rotation = _orthonormal(bev2global[:3, :3])
    translation = boxes[:, :3] @ rotation.T + bev2global[:3, 3]
    yaw = boxes[:, 6]
    cos, sin = np.cos(yaw), np.sin(yaw)
    zeros, ones = np.zeros_like(yaw), np.ones_like(yaw)
    yaw_matrix = np.stack([cos, -sin, zeros, sin, cos, zeros, zeros, zeros, ones], axis=1).reshape(
        -1, 3, 3
    )
    quat = poses.matrix_to_quat(np.einsum("ij,mjk->mik", rotation, yaw_matrix))
    quat = quat / np.linalg.norm(quat, axis=1, keepdims=True)
    velocity3 = np.concatenate([boxes[:, 7:9], zeros[:, None]], axis=1) @ rotation.T
    return translation, boxes[:, 3:6].copy(), quat, velocity3[:, :2]


def default_attributes(labels: np.ndarray, velocity: np.ndarray) -> list[str]:
    """Attribute names [M] for detections without an attribute head (mmdet3d rule):
    speed > 0.2 m/s: vehicles 'vehicle.moving', cycles 'cycle.with_rider'; otherwise
    pedestrians 'pedestrian.standing', buses 'vehicle.stopped'; else the class default."""
    speed = np.sqrt(velocity[:, 0] ** 2 + velocity[:, 1] ** 2)
    names = []
    for label, moving in zip(labels.tolist(), (speed > MOVING_SPEED).tolist(), strict=True):
        name = CLASS_NAMES[label]
        if moving and name in ("car", "construction_vehicle", "bus", "truck", "trailer"):
            names.append("vehicle.moving")
        elif moving and name in ("bicycle", "motorcycle"):
            names.append("cycle.with_rider")
        elif not moving and name == "pedestrian":
            names.append("pedestrian.standing")
        elif not moving and name == "bus":
            names.append("vehicle.stopped")
        else:
            names.append(DEFAULT_ATTRIBUTE[name])
    return names


def _box_dicts(token, translation, size, rotation, velocity, names, attributes, scores):
    boxes = []
    for i in range(translation.shape[0]):
        box = {
            "sample_token": token,
            "translation": translation[i].tolist(),
            "size": size[i].tolist(),
            "rotation": rotation[i].tolist(),
            "velocity": velocity[i].tolist(),
            "detection_name": names[i],
            "detection_score": float(scores[i]) if scores is not None else -1.0,
            "attribute_name": attributes[i],
        }
        boxes.append(box)
    return boxes


def to_result_json(
    detections: Mapping[str, np.ndarray],
    bev2global: np.ndarray,
    sample_tokens: Sequence[str] | str,
    *,
    max_boxes_per_sample: int = 500,
) -> dict[str, list[dict[str, Any]]]:
    """Model detections -> the official result format, sample_token -> list of boxes.

    Args:
      detections: `boxes [B, K, 9]` (BEV frame), `scores [B, K]`, `labels [B, K]`
        (CLASS_NAMES index), optional `valid [B, K] bool`; unbatched [K, ...] works too.
      bev2global: [B, 4, 4] (or [4, 4]) BEV frame -> world of each sample.
      sample_tokens: B tokens (or one str for unbatched input).
      max_boxes_per_sample: keep the highest-scoring boxes up to this count.
    Boxes come out sorted by score (descending). A valid detection with a non-finite
    value is an error (ValueError naming the sample), not silently dropped.
    """
    boxes = np.asarray(detections["boxes"], np.float64)
    scores = np.asarray(detections["scores"], np.float64)
    labels = np.asarray(detections["labels"]).astype(np.int64)
    if boxes.ndim == 2:
        boxes, scores, labels = boxes[None], scores[None], labels[None]
        bev2global = np.asarray(bev2global)[None]
        valid = detections.get("valid")
        valid = None if valid is None else np.asarray(valid)[None]
        sample_tokens = [sample_tokens] if isinstance(sample_tokens, str) else sample_tokens
    else:
        valid = detections.get("valid")
        valid = None if valid is None else np.asarray(valid)
        bev2global = np.asarray(bev2global)
    batch, num = boxes.shape[:2]
    if boxes.shape != (batch, num, 9):
        raise ValueError(f"detections['boxes'] must be [B, K, 9], got {boxes.shape}")
    for key, value in (("scores", scores), ("labels", labels)) + (
        (("valid", valid),) if valid is not None else ()
    ):
        if value.shape != (batch, num):
            raise ValueError(
                f"detections[{key!r}] must be [B, K] = {(batch, num)}, got {value.shape}"
            )
    if bev2global.shape != (batch, 4, 4):
        raise ValueError(f"bev2global must be [B, 4, 4] = {(batch, 4, 4)}, got {bev2global.shape}")
    if len(sample_tokens) != batch:
        raise ValueError(f"sample_tokens must have B = {batch} entries, got {len(sample_tokens)}")
    if ((labels < 0) | (labels >= len(CLASS_NAMES)))[valid if valid is not None else ...].any():
        raise ValueError(f"detections['labels'] must be in [0, {len(CLASS_NAMES)})")
    results = {}
    for b, token in enumerate(sample_tokens):
        keep = np.ones(num, bool) if valid is None else valid[b].astype(bool)
        finite = np.isfinite(boxes[b]).all(axis=1) & np.isfinite(scores[b])
        if (keep & ~finite).any():
            row = int(np.flatnonzero(keep & ~finite)[0])
            raise ValueError(f"sample {token!r}: detection {row} is not finite: {boxes[b, row]}")
        rows = np.flatnonzero(keep)
        rows = rows[np.argsort(-scores[b, rows], kind="stable")][:max_boxes_per_sample]
        translation, size, rotation, velocity = boxes_to_global(boxes[b, rows], bev2global[b])
        names = [CLASS_NAMES[label] for label in labels[b, rows].tolist()]
        attributes = default_attributes(labels[b, rows], velocity)
        results[token] = _box_dicts(
            token, translation, size, rotation, velocity, names, attributes, scores[b, rows]
        )
    return results


def gt_to_result_format(
    gt_boxes: np.ndarray,
    gt_labels: np.ndarray,
    bev2global: np.ndarray,
    sample_token: str,
    *,
    gt_attrs: np.ndarray | None = None,
    gt_num_pts: np.ndarray | None = None,
    gt_visibility: np.ndarray | None = None,
) -> list[dict[str, Any]]:
    """One frame's GT (BEV frame, `gt_boxes [M, 9]`, `gt_labels [M]` with -1 padding)
    -> GT boxes in the result format with `num_pts` / `visibility` where given."""
    gt_boxes = np.asarray(gt_boxes, np.float64)
    gt_labels = np.asarray(gt_labels).astype(np.int64)
    if gt_boxes.ndim != 2 or gt_boxes.shape[1] != 9 or gt_labels.shape != gt_boxes.shape[:1]:
        raise ValueError(
            f"gt_boxes must be [M, 9] and gt_labels [M], got {gt_boxes.shape}, {gt_labels.shape}"
        )
    rows = np.flatnonzero(gt_labels >= 0)
    translation, size, rotation, velocity = boxes_to_global(gt_boxes[rows], bev2global)
    names = [CLASS_NAMES[label] for label in gt_labels[rows].tolist()]
    if gt_attrs is None:
        attributes = [""] * rows.shape[0]
    else:
        attrs = np.asarray(gt_attrs).astype(np.int64)[rows]
        attributes = [ATTRIBUTE_NAMES[a] if a >= 0 else "" for a in attrs.tolist()]
    boxes = _box_dicts(sample_token, translation, size, rotation, velocity, names, attributes, None)
    for key, values in (("num_pts", gt_num_pts), ("visibility", gt_visibility)):
        if values is not None:
            values = np.asarray(values).astype(np.int64)[rows]
            for box, value in zip(boxes, values.tolist(), strict=True):
                box[key] = int(value)
    for box in boxes:
        del box["detection_score"]
    return boxes


# ---------------------------------------------------------------- result files
def validate_results(
    results: Mapping[str, Sequence[Mapping[str, Any]]],
    max_boxes_per_sample: int = 500,
    source: str = "results",
) -> None:
    """Check a results mapping (SPEC 6 format); ValueError names the sample and field."""
    if not isinstance(results, Mapping):
        raise ValueError(f"{source}: 'results' must map sample_token -> list of boxes")
    for token, boxes in results.items():
        if not isinstance(boxes, (list, tuple)):
            raise ValueError(f"{source}: sample {token!r}: expected a list of boxes")
        for i, box in enumerate(boxes):
            missing = [f for f in RESULT_FIELDS if f not in box]
            if missing:
                raise ValueError(f"{source}: sample {token!r} box {i}: missing field(s) {missing}")
            if box["sample_token"] != token:
                raise ValueError(
                    f"{source}: sample {token!r} box {i}: field 'sample_token' is "
                    f"{box['sample_token']!r}"
                )
    try:
        box_table(results, is_gt=False, max_boxes_per_sample=max_boxes_per_sample)
    except ValueError as error:
        raise ValueError(f"{source}: {error}") from None


def save_results(
    path: str | os.PathLike,
    results: Mapping[str, Sequence[Mapping[str, Any]]],
    meta: Mapping[str, Any] | None = None,
    max_boxes_per_sample: int = 500,
) -> None:
    """Validate and write {'meta', 'results'} atomically (temp file, then rename)."""
    validate_results(results, max_boxes_per_sample, source=str(path))
    payload = {"meta": dict(DEFAULT_META if meta is None else meta), "results": dict(results)}
    _write_json_atomically(path, payload)


def _write_json_atomically(path: str | os.PathLike, payload: Mapping[str, Any]) -> None:
    """Write to a temporary file in the same directory, then rename over `path`, so a
    reader never sees a partial file."""
    directory = os.path.dirname(os.path.abspath(path))
    os.makedirs(directory, exist_ok=True)
    fd, tmp = tempfile.mkstemp(prefix=".results-", suffix=".json.tmp", dir=directory)
    try:
        os.fchmod(fd, 0o644)  # mkstemp makes 0600; result files are meant to be shared
        with os.fdopen(fd, "w") as f:
            json.dump(payload, f, allow_nan=False)
            f.flush()
            os.fsync(f.fileno())
        os.replace(tmp, path)
    except BaseException:
        if os.path.exists(tmp):
            os.remove(tmp)
        raise


def load_results(
    path: str | os.PathLike, max_boxes_per_sample: int = 500
) -> tuple[dict[str, list[dict[str, Any]]], dict[str, Any]]:
    """Read and validate a result file -> (results, meta)."""
    try:
        with open(path) as f:
            payload = json.load(f)
    except json.JSONDecodeError as error:
        raise ValueError(f"{path}: not valid JSON ({error})") from None
    if not isinstance(payload, dict) or "results" not in payload:
        raise ValueError(f"{path}: no 'results' field (expected {{'meta': ..., 'results': ...}})")
    meta = payload.get("meta", {})
    if not isinstance(meta, dict):
        raise ValueError(f"{path}: 'meta' must be an object")
    validate_results(payload["results"], max_boxes_per_sample, source=str(path))
    return payload["results"], meta


def save_gt_json(
    path: str | os.PathLike,
    gt: Mapping[str, Sequence[Mapping[str, Any]]],
    ego_translations: Mapping[str, Sequence[float]] | None = None,
) -> None:
    """Write GT in the result format (+ num_pts, visibility) for `load_gt_json`, atomically;
    NaN velocities become null."""
    box_table(gt, is_gt=True)  # validate before writing
    results = {
        token: [
            dict(b) | {"velocity": [None if math.isnan(v) else v for v in b["velocity"]]}
            for b in boxes
        ]
        for token, boxes in gt.items()
    }
    payload = {"results": results}
    if ego_translations is not None:
        payload["ego_translations"] = {
            t: [float(v) for v in e] for t, e in ego_translations.items()
        }
    _write_json_atomically(path, payload)


def load_gt_json(
    path: str | os.PathLike,
) -> tuple[dict[str, list[dict]], dict[str, list[float]] | None]:
    """A GT file in the result format (+ num_pts), optional top-level 'ego_translations'
    -> (gt, ego_translations or None). NaN velocities are written as null or NaN."""
    try:
        with open(path) as f:
            payload = json.load(f)
    except json.JSONDecodeError as error:
        raise ValueError(f"{path}: not valid JSON ({error})") from None
    if not isinstance(payload, dict) or "results" not in payload:
        raise ValueError(f"{path}: no 'results' field in GT file")
    gt = payload["results"]
    for boxes in gt.values():
        for box in boxes:
            if "velocity" in box:
                box["velocity"] = [np.nan if v is None else v for v in box["velocity"]]
    try:
        box_table(gt, is_gt=True)
    except ValueError as error:
        raise ValueError(f"{path}: {error}") from None
    return gt, payload.get("ego_translations")


__all__ = (
    "ATTRIBUTE_NAMES",
    "CLASS_NAMES",
    "CLASS_RANGE",
    "DetectionConfig",
    "BoxTable",
    "box_table",
    "boxes_to_global",
    "default_attributes",
    "evaluate",
    "evaluate_tables",
    "filter_boxes",
    "format_markdown",
    "format_table",
    "greedy_match",
    "processing_order",
    "rank_in_groups",
    "gt_to_result_format",
    "load_gt_json",
    "save_gt_json",
    "load_results",
    "save_results",
    "to_result_json",
    "validate_results",
)
