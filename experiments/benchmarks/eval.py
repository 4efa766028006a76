"""Evaluation time of the nuScenes detection metrics (`bench.py --mode=eval`).

  python -m experiments.benchmarks.eval                       # 6019 samples x 300
  python -m experiments.benchmarks.eval --eval_samples=500    # quick

Synthetic val-sized data in the official result format: `eval_gt` GT boxes per sample
(classes in nuScenes-like proportions) and `eval_predictions` detections per sample
(noisy copies of GT plus false positives). Prints one table: the time of each stage of
`bevjax.eval.detection.evaluate` and the total, in seconds, on this machine's CPU.
"""

import math
import os
import time

import numpy as np
from absl import app, flags

from bevjax.eval import detection as det

flags.DEFINE_integer("eval_samples", 6019, "Samples (nuScenes val has 6019).")
flags.DEFINE_integer("eval_predictions", 300, "Detections per sample (BEVFormer keeps 300).")
flags.DEFINE_integer("eval_gt", 40, "GT boxes per sample before filtering.")
flags.DEFINE_integer("eval_seed", 0, "Seed of the synthetic data.")
FLAGS = flags.FLAGS

# Rough nuScenes val class frequencies (cars and pedestrians dominate).
_CLASS_WEIGHTS = {
    "car": 0.42,
    "truck": 0.08,
    "construction_vehicle": 0.015,
    "bus": 0.015,
    "trailer": 0.02,
    "barrier": 0.15,
    "motorcycle": 0.012,
    "bicycle": 0.01,
    "pedestrian": 0.19,
    "traffic_cone": 0.088,
}


def _quat(yaw: np.ndarray) -> np.ndarray:
    return np.stack([np.cos(yaw / 2), 0 * yaw, 0 * yaw, np.sin(yaw / 2)], axis=-1)


def _boxes(token, centre, size, yaw, velocity, labels, scores=None, num_pts=None):
    rotation = _quat(yaw)
    out = []
    for i in range(centre.shape[0]):
        name = det.CLASS_NAMES[labels[i]]
        box = {
            "sample_token": token,
            "translation": centre[i].tolist(),
            "size": size[i].tolist(),
            "rotation": rotation[i].tolist(),
            "velocity": velocity[i].tolist(),
            "detection_name": name,
            "attribute_name": det.DEFAULT_ATTRIBUTE[name],
        }
        if scores is not None:
            box["detection_score"] = float(scores[i])
        if num_pts is not None:
            box["num_pts"] = int(num_pts[i])
        out.append(box)
    return out


def synthetic_dataset(num_samples: int, num_pred: int, num_gt: int, seed: int):
    """(gt, pred, ego_translations) dicts in the official format."""
    rng = np.random.default_rng(seed)
    p = np.array([_CLASS_WEIGHTS[n] for n in det.CLASS_NAMES])
    p = p / p.sum()
    gt, pred, ego = {}, {}, {}
    for s in range(num_samples):
        token = f"{s:032x}"
        e = rng.uniform(-1000, 1000, 3)
        ego[token] = e.tolist()
        labels = rng.choice(len(p), num_gt, p=p)
        radius, angle = 55 * np.sqrt(rng.random(num_gt)), rng.uniform(-math.pi, math.pi, num_gt)
        centre = e + np.stack(
            [radius * np.cos(angle), radius * np.sin(angle), rng.normal(0, 1, num_gt)], 1
        )
        size = rng.uniform(0.4, 5, (num_gt, 3))
        yaw = rng.uniform(-math.pi, math.pi, num_gt)
        velocity = rng.normal(0, 2, (num_gt, 2))
        gt[token] = _boxes(
            token, centre, size, yaw, velocity, labels, None, rng.integers(0, 50, num_gt)
        )
        # Detections: a noisy copy of each GT, the rest false positives near the ego.
        k = min(num_gt, num_pred)
        src = rng.permutation(num_gt)[:k]
        det_labels = np.concatenate([labels[src], rng.choice(len(p), num_pred - k, p=p)])
        det_centre = np.concatenate(
            [centre[src] + rng.normal(0, 0.7, (k, 3)), e + rng.uniform(-55, 55, (num_pred - k, 3))]
        )
        det_size = np.concatenate([size[src], rng.uniform(0.4, 5, (num_pred - k, 3))])
        det_yaw = np.concatenate([yaw[src], rng.uniform(-math.pi, math.pi, num_pred - k)])
        det_velocity = np.concatenate([velocity[src], rng.normal(0, 2, (num_pred - k, 2))])
        scores = np.concatenate([rng.uniform(0.2, 1, k), rng.uniform(0, 0.6, num_pred - k)])
        pred[token] = _boxes(token, det_centre, det_size, det_yaw, det_velocity, det_labels, scores)
    return gt, pred, ego


def main():
    n, k, g = FLAGS.eval_samples, FLAGS.eval_predictions, FLAGS.eval_gt
    t0 = time.perf_counter()
    gt, pred, ego = synthetic_dataset(n, k, g, FLAGS.eval_seed)
    t_data = time.perf_counter() - t0

    rows = []
    t0 = time.perf_counter()
    tokens = tuple(pred)
    gt_table = det.box_table(gt, tokens, is_gt=True)
    pred_table = det.box_table(pred, tokens, max_boxes_per_sample=500)
    rows.append(("parse + validate dicts -> columns", time.perf_counter() - t0))
    t0 = time.perf_counter()
    gt_table = gt_table.select(det.filter_boxes(gt_table, ego))
    pred_table = pred_table.select(det.filter_boxes(pred_table, ego))
    rows.append(("range / points filter", time.perf_counter() - t0))
    t0 = time.perf_counter()
    result = det.evaluate_tables(gt_table, pred_table)
    rows.append(("match (4 thresholds) + accumulate + summary", time.perf_counter() - t0))
    t0 = time.perf_counter()
    det.evaluate(gt, pred, ego)
    total = time.perf_counter() - t0

    print(
        f"nuScenes detection eval: {n} samples x {k} predictions ({len(pred_table)} kept), "
        f"{g} GT/sample ({len(gt_table)} kept); cpu_count={os.cpu_count()}"
    )
    print(f"(synthetic data generation, not timed below: {t_data:.1f} s)")
    print(f"{'stage':<46}{'seconds':>10}")
    for name, seconds in rows:
        print(f"{name:<46}{seconds:>10.2f}")
    print(f"{'evaluate() end to end':<46}{total:>10.2f}")
    print(f"mAP {result['mAP']:.4f}  NDS {result['NDS']:.4f}")


if __name__ == "__main__":
    app.run(lambda argv: main())
