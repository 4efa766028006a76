"""BEV segmentation IoU, recall by visibility, extrinsics noise, Waymo-style IoU / AP."""

import math
import os

import numpy as np
import pytest
import shapely

from bevjax.constants import SEG_CLASSES
from bevjax.eval import detection as det
from bevjax.eval import robustness, segmentation, visibility, waymo
from bevjax.poses import (
    bev_corners,
    make_transform,
    nuscenes_like_rig,
    quat_to_matrix,
    quat_to_yaw,
    yaw_to_quat,
)


# ---------------------------------------------------------------- segmentation
def test_bev_iou_accumulates_counts_over_batches():
    rng = np.random.default_rng(0)
    probs = rng.random((5, 5, 8, 9))
    gt = rng.random((5, 5, 8, 9)) < 0.3
    gt[:, 4] = False  # ped_crossing absent in GT ...
    probs[:, 4] = 0.1  # ... and never predicted: undefined IoU
    metric = segmentation.BEVIoU()
    metric.update(probs[:2], gt[:2])
    metric.update(probs[2:], gt[2:])
    result = metric.compute()
    for c, name in enumerate(SEG_CLASSES[:4]):
        pred = probs[:, c] >= 0.5
        expected = np.logical_and(pred, gt[:, c]).sum() / np.logical_or(pred, gt[:, c]).sum()
        assert result[name] == pytest.approx(expected, abs=1e-12)
    assert math.isnan(result["ped_crossing"])
    assert result["mIoU"] == pytest.approx(np.mean([result[n] for n in SEG_CLASSES[:4]]))
    # Logits give the same answer.
    logits = segmentation.BEVIoU(from_logits=True)
    logits.update(np.log(probs / (1 - probs)), gt)
    assert logits.compute()["car"] == pytest.approx(result["car"], abs=1e-12)
    with pytest.raises(ValueError, match="gt must be bool"):
        metric.update(probs, gt.astype(np.float32))
    with pytest.raises(ValueError, match=r"pred must be \[B, C=5, H, W\]"):
        metric.update(probs[:, :3], gt[:, :3])


# ------------------------------------------------------------------ visibility
def _box(token, name, x, y, score=None, visibility=None):
    box = {
        "sample_token": token,
        "translation": [x, y, 0.0],
        "size": [1.0, 2.0, 1.0],
        "rotation": [1.0, 0.0, 0.0, 0.0],
        "velocity": [0.0, 0.0],
        "detection_name": name,
        "attribute_name": "",
    }
    if score is not None:
        box["detection_score"] = score
    if visibility is not None:
        box["visibility"] = visibility
    return box


def test_recall_by_visibility_hand_case():
    gt = {
        "a": [
            _box("a", "car", 0, 0, visibility=1),  # found
            _box("a", "car", 10, 0, visibility=1),  # missed (2.0 m off: strict)
            _box("a", "pedestrian", 0, 10, visibility=1),  # found
            _box("a", "car", 20, 0, visibility=4),  # found only by the wrong class
            _box("a", "car", 30, 0, visibility=4),  # found
        ]
    }
    pred = {
        "a": [
            _box("a", "car", 0.5, 0, 0.9),
            _box("a", "car", 12.0, 0, 0.9),
            _box("a", "pedestrian", 0, 11.0, 0.8),
            _box("a", "truck", 20, 0, 0.9),
            _box("a", "car", 30, 1.0, 0.7),
        ]
    }
    result = visibility.recall_by_visibility(gt, pred)
    assert result["per_class"]["0-40"] == {"car": 0.5, "pedestrian": 1.0}
    assert result["recall"]["0-40"] == 0.75
    assert result["pooled_recall"]["0-40"] == pytest.approx(2 / 3)
    assert result["recall"]["80-100"] == 0.5 and result["num_gt"]["80-100"] == 2
    assert math.isnan(result["recall"]["40-60"])
    # Only the 300 best detections of a sample count: bury the good ones under 300 others.
    noise = [_box("a", "barrier", -20.0, float(y) / 10, 0.95) for y in range(300)]
    pred_many = {"a": pred["a"] + noise}
    buried = visibility.recall_by_visibility(gt, pred_many)
    assert buried["recall"]["0-40"] == 0.0 and buried["recall"]["80-100"] == 0.0


# ------------------------------------------------------------------ robustness
def _rig():
    rig = nuscenes_like_rig(0.5)
    return rig["ego2img"], rig["K"]


def test_noise_level_zero_is_exactly_identity():
    lidar2img, _ = _rig()
    noisy, noise = robustness.perturb_lidar2img(lidar2img, 0, np.random.default_rng(0))
    assert noisy.dtype == lidar2img.dtype
    np.testing.assert_array_equal(noisy, lidar2img)
    assert not noise["angles_deg"].any() and not noise["offsets_m"].any()


@pytest.mark.parametrize("level", [1, 4])
def test_noise_variance_matches_level(level):
    n = 20000
    angles, offsets = robustness.sample_extrinsic_noise(level, (n,), np.random.default_rng(level))
    # Sample variance of n normals has relative std sqrt(2 / n) ~ 1 %; allow 5 sigma.
    tolerance = 5 * math.sqrt(2 / n)
    np.testing.assert_allclose(angles.var(axis=0), level, rtol=tolerance)
    np.testing.assert_allclose((offsets * 100).var(axis=0), 5 * level, rtol=tolerance)
    assert abs(angles.mean()) < 5 * math.sqrt(level / (3 * n))


def test_perturbation_moves_the_camera_by_the_sampled_noise():
    lidar2img, K = _rig()
    rng = np.random.default_rng(3)
    noisy, noise = robustness.perturb_lidar2img(lidar2img, 2, rng)
    for i in range(lidar2img.shape[0]):
        k4 = np.eye(4)
        k4[:3, :3] = K[i]
        cam2bev = np.linalg.inv(np.linalg.solve(k4, lidar2img[i]))
        noisy_cam2bev = np.linalg.inv(np.linalg.solve(k4, noisy[i]))
        # Position offset in the BEV frame, rotation offset about the camera axes.
        np.testing.assert_allclose(
            noisy_cam2bev[:3, 3] - cam2bev[:3, 3], noise["offsets_m"][i], atol=1e-9
        )
        delta = cam2bev[:3, :3].T @ noisy_cam2bev[:3, :3]
        a, b, c = np.deg2rad(noise["angles_deg"][i])
        rx = np.array([[1, 0, 0], [0, math.cos(a), -math.sin(a)], [0, math.sin(a), math.cos(a)]])
        ry = np.array([[math.cos(b), 0, math.sin(b)], [0, 1, 0], [-math.sin(b), 0, math.cos(b)]])
        rz = np.array([[math.cos(c), -math.sin(c), 0], [math.sin(c), math.cos(c), 0], [0, 0, 1]])
        np.testing.assert_allclose(delta, rz @ ry @ rx, atol=1e-9)
    # Given intrinsics and RQ-recovered intrinsics agree; the seed decides everything.
    again, _ = robustness.perturb_lidar2img(lidar2img, 2, np.random.default_rng(3), intrinsics=K)
    np.testing.assert_allclose(again, noisy, rtol=1e-9, atol=1e-6)
    np.testing.assert_allclose(robustness.intrinsics_from_lidar2img(lidar2img), K, atol=1e-9)
    batched, _ = robustness.perturb_lidar2img(np.stack([lidar2img] * 2), 1, rng)
    assert batched.shape == (2, 6, 4, 4) and not np.allclose(batched[0], batched[1])


# ----------------------------------------------------------------------- waymo
def _shapely_iou(a, b):
    pa, pb = (shapely.Polygon(bev_corners(x[None])[0]) for x in (a, b))
    low = max(a[2] - a[5] / 2, b[2] - b[5] / 2)
    high = min(a[2] + a[5] / 2, b[2] + b[5] / 2)
    inter = pa.intersection(pb).area * max(high - low, 0.0)
    return inter / (np.prod(a[3:6]) + np.prod(b[3:6]) - inter)


def test_rotated_iou_matches_shapely():
    rng = np.random.default_rng(0)
    a = np.concatenate(
        [rng.uniform(-2, 2, (40, 3)), rng.uniform(0.5, 4, (40, 3)), rng.uniform(-4, 4, (40, 1))], 1
    )
    b = np.concatenate(
        [rng.uniform(-2, 2, (30, 3)), rng.uniform(0.5, 4, (30, 3)), rng.uniform(-4, 4, (30, 1))], 1
    )
    iou = waymo.iou_3d(a, b)
    expected = np.array([[_shapely_iou(x, y) for y in b] for x in a])
    np.testing.assert_allclose(iou, expected, atol=1e-6)
    assert (expected > 0).mean() > 0.3  # most pairs overlap
    np.testing.assert_allclose(np.diag(waymo.iou_3d(a, a)), 1.0, atol=1e-12)


def test_waymo_ap_and_aph_hand_cases():
    gt = [np.array([[0, 0, 0, 2, 4, 1.5, 0.3], [10, 0, 0, 2, 4, 1.5, -1.0]]), np.zeros((0, 7))]
    perfect = waymo.average_precision(
        gt, [gt[0], np.zeros((0, 7))], [np.array([0.9, 0.8]), np.zeros(0)]
    )
    assert perfect["AP@0.5"] == pytest.approx(1.0) and perfect["APH@0.7"] == pytest.approx(1.0)
    flipped = gt[0].copy()
    flipped[:, 6] += math.pi  # same boxes, heading reversed: IoU 1, heading accuracy 0
    result = waymo.average_precision(
        gt, [flipped, np.zeros((0, 7))], [np.array([0.9, 0.8]), np.zeros(0)]
    )
    assert result["AP@0.7"] == pytest.approx(1.0) and result["APH@0.7"] == pytest.approx(
        0.0, abs=1e-12
    )
    # One true positive then a false positive in an empty frame (higher score first):
    # precision 0 at recall 0, then 1/2 at recall 1/2 -> AP = 1/2 * 1/2.
    half = waymo.average_precision(
        gt, [gt[0][:1], np.array([[5, 5, 0, 2, 4, 1.5, 0]])], [np.array([0.5]), np.array([0.9])]
    )
    assert half["AP@0.5"] == pytest.approx(0.25)
    # A box shifted by 1 m along its length: IoU 3/5 -> a hit at 0.5, a miss at 0.7.
    shifted = gt[0][:1].copy()
    shifted[0, 0] += math.cos(0.3)
    shifted[0, 1] += math.sin(0.3)
    assert waymo.iou_3d(shifted, gt[0][:1])[0, 0] == pytest.approx(3 / 5)
    result = waymo.average_precision(gt[:1], [shifted], [np.array([0.9])])
    assert result["AP@0.5"] == pytest.approx(0.5) and result["AP@0.7"] == 0.0


# ------------------------------------------------------- bevjax/evaluate.py --
def _frames(rng, num=3):
    frames = []
    for f in range(num):
        yaw = rng.uniform(-math.pi, math.pi)
        pose = make_transform(quat_to_matrix(yaw_to_quat(yaw)), rng.uniform(-500, 500, 3))
        boxes = np.concatenate(
            [
                rng.uniform(-25, 25, (22, 3)),
                rng.uniform(0.5, 4, (22, 3)),
                rng.normal(0, 1, (22, 3)),
            ],
            axis=1,
        ).astype(np.float32)
        boxes[-2:, 7:9] = np.nan  # unknown GT velocity
        labels = np.r_[np.tile(np.arange(10), 2), -1, -1].astype(np.int32)  # 2 padding rows
        frames.append(
            {
                "sample_token": f"tok{f}",
                "bev2global": pose,
                "ego_translation": pose[:3, 3] + rng.normal(0, 1, 3),
                "gt_boxes": boxes,
                "gt_labels": labels,
                "gt_attrs": np.full(22, -1, np.int32),
                "gt_num_pts": np.r_[np.full(21, 5), 0].astype(np.int32),
                "gt_visibility": rng.integers(1, 5, 22).astype(np.int32),
            }
        )
    return frames


def test_gt_from_frames_and_result_file_evaluation(tmp_path):
    from bevjax import evaluate as evaluate_lib

    rng = np.random.default_rng(0)
    frames = _frames(rng)
    gt, ego = evaluate_lib.gt_from_frames(frames)
    assert [len(gt[f"tok{i}"]) for i in range(3)] == [20, 20, 20]  # padding dropped
    assert gt["tok0"][0]["num_pts"] == 5 and 1 <= gt["tok0"][0]["visibility"] <= 4
    results = {}
    for frame in frames:
        dets = {
            "boxes": np.nan_to_num(frame["gt_boxes"][:20]),
            "scores": rng.uniform(0.2, 1, 20),
            "labels": frame["gt_labels"][:20],
        }
        results.update(det.to_result_json(dets, frame["bev2global"], frame["sample_token"]))
    det.save_gt_json(tmp_path / "gt.json", gt, ego)
    det.save_results(tmp_path / "results.json", results)
    metrics, extra = evaluate_lib.evaluate_result_file(
        str(tmp_path / "results.json"), str(tmp_path / "gt.json"), "", None, True
    )
    assert metrics["mAP"] == pytest.approx(1.0, abs=1e-9)
    assert metrics["mATE"] == pytest.approx(0.0, abs=1e-6)  # float32 boxes
    recalls = list(extra["visibility"]["pooled_recall"].values())
    assert (
        all(r == 1.0 for r in recalls if not math.isnan(r)) and sum(r == 1.0 for r in recalls) >= 2
    )
    evaluate_lib.write_report(metrics, str(tmp_path / "out"), extra)
    written = (tmp_path / "out" / "metrics.json").read_text()
    assert "NaN" not in written and '"mAP"' in written
    assert "| car |" in (tmp_path / "out" / "metrics.md").read_text()
    # A result sample unknown to the GT is an error naming it.
    results["stranger"] = []
    det.save_results(tmp_path / "results.json", results)
    with pytest.raises(ValueError, match="'stranger'"):
        evaluate_lib.evaluate_result_file(
            str(tmp_path / "results.json"), str(tmp_path / "gt.json"), "", None, False
        )
    # ... and so is a file that covers only some GT samples (the devkit refuses it too).
    del results["stranger"], results["tok2"]
    det.save_results(tmp_path / "results.json", results)
    with pytest.raises(ValueError, match="covers 2 of the 3 GT samples.*'tok2'"):
        evaluate_lib.evaluate_result_file(
            str(tmp_path / "results.json"), str(tmp_path / "gt.json"), "", None, False
        )
    # A truncated GT file names itself.
    text = (tmp_path / "gt.json").read_text()
    (tmp_path / "gt.json").write_text(text[: len(text) // 2])
    with pytest.raises(ValueError, match=r"gt\.json: not valid JSON"):
        det.load_gt_json(tmp_path / "gt.json")
    # A report directory that cannot be written is refused before any work (here one
    # below a regular file, which fails for every user, root included).
    with pytest.raises(OSError, match="cannot write the reports there"):
        evaluate_lib.check_writable(str(tmp_path / "gt.json" / "reports"))
    evaluate_lib.check_writable(str(tmp_path / "fine" / "reports"))
    assert os.listdir(tmp_path / "fine" / "reports") == []  # the probe is gone


def test_gt_from_a_nuscenes_root_matches_its_annotation_table(tmp_path):
    """The BEV-frame GT of NuScenesSource, mapped back by the one conversion, equals the
    global boxes of sample_annotation.json (up to the float32 of gt_boxes)."""
    import json

    from bevjax import evaluate as evaluate_lib
    from bevjax.data.synthetic import generate_synthetic

    root = str(tmp_path / "syn")
    generate_synthetic(
        root, num_scenes=1, samples_per_scene=3, scale=0.1, formats=("nuscenes",), workers=1
    )
    gt, ego = evaluate_lib.load_gt(root, "v1.0-synthetic", None)
    with open(f"{root}/v1.0-synthetic/sample_annotation.json") as f:
        table = json.load(f)
    with open(f"{root}/v1.0-synthetic/attribute.json") as f:
        attribute_name = {a["token"]: a["name"] for a in json.load(f)}
    assert sum(len(v) for v in gt.values()) == len(table) > 0 and set(ego) == set(gt)
    for ann in table:
        boxes = gt[ann["sample_token"]]
        gap = [np.linalg.norm(np.subtract(b["translation"], ann["translation"])) for b in boxes]
        box = boxes[int(np.argmin(gap))]
        assert min(gap) < 1e-3
        np.testing.assert_allclose(box["size"], ann["size"], atol=1e-5)
        dyaw = quat_to_yaw(np.array(box["rotation"])) - quat_to_yaw(np.array(ann["rotation"]))
        assert abs(math.remainder(dyaw, 2 * math.pi)) < 1e-5
        assert box["num_pts"] == ann["num_lidar_pts"] + ann["num_radar_pts"]
        assert box["visibility"] == int(ann["visibility_token"])
        tokens = ann["attribute_tokens"]
        assert box["attribute_name"] == (attribute_name[tokens[0]] if tokens else "")
