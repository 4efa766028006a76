"""nuScenes detection metrics: parity with a slow loop reference, hand-computed rules,
result-file round trips.

The reference below is a plain transcription of the devkit's definition (filters,
`accumulate`, `calc_ap`, `calc_tp`, the metric summary) as Python loops over box dicts;
it shares no code with `bevjax.eval.detection`.
"""

import json
import math
import os

import numpy as np
import pytest

from bevjax.eval import detection as det
from bevjax.poses import make_transform, quat_to_matrix

NAMES = det.CLASS_NAMES
ATTRS_OF_CLASS = {
    "car": ["vehicle.moving", "vehicle.parked", "vehicle.stopped"],
    "truck": ["vehicle.moving", "vehicle.parked", "vehicle.stopped"],
    "construction_vehicle": ["vehicle.moving", "vehicle.parked", "vehicle.stopped"],
    "bus": ["vehicle.moving", "vehicle.parked", "vehicle.stopped"],
    "trailer": ["vehicle.moving", "vehicle.parked", "vehicle.stopped"],
    "barrier": [""],
    "motorcycle": ["cycle.with_rider", "cycle.without_rider"],
    "bicycle": ["cycle.with_rider", "cycle.without_rider"],
    "pedestrian": ["pedestrian.moving", "pedestrian.standing", "pedestrian.sitting_lying_down"],
    "traffic_cone": [""],
}
RANGES = {
    "car": 50,
    "truck": 50,
    "bus": 50,
    "trailer": 50,
    "construction_vehicle": 50,
    "pedestrian": 40,
    "motorcycle": 40,
    "bicycle": 40,
    "traffic_cone": 30,
    "barrier": 30,
}
DEVKIT_ORDER = [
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
]


# ------------------------------------------------------------ slow reference
def ref_yaw(q):
    n = math.sqrt(sum(v * v for v in q))
    w, x, y, z = (v / n for v in q)
    return math.atan2(2 * (x * y + w * z), 1 - 2 * (y * y + z * z))


def ref_angle_diff(x, y, period):
    diff = (x - y + period / 2) % period - period / 2
    if diff > math.pi:
        diff = diff - 2 * math.pi
    return diff


def ref_centre_distance(a, b):
    dx = b["translation"][0] - a["translation"][0]
    dy = b["translation"][1] - a["translation"][1]
    return math.sqrt(dx * dx + dy * dy)


def ref_errors(gt, pred, class_name):
    dvx = pred["velocity"][0] - gt["velocity"][0]
    dvy = pred["velocity"][1] - gt["velocity"][1]
    sa, sr = gt["size"], pred["size"]
    inter = 1.0
    for k in range(3):
        inter *= min(sa[k], sr[k])
    union = sa[0] * sa[1] * sa[2] + sr[0] * sr[1] * sr[2] - inter
    period = math.pi if class_name == "barrier" else 2 * math.pi
    attr = gt["attribute_name"]
    acc = math.nan if attr == "" else float(attr == pred["attribute_name"])
    return {
        "trans_err": ref_centre_distance(gt, pred),
        "vel_err": math.sqrt(dvx * dvx + dvy * dvy),
        "scale_err": 1 - inter / union,
        "orient_err": abs(
            ref_angle_diff(ref_yaw(gt["rotation"]), ref_yaw(pred["rotation"]), period)
        ),
        "attr_err": 1 - acc,
    }


def ref_cummean(values):
    out, total, count = [], 0.0, 0
    if all(math.isnan(v) for v in values):
        return [1.0] * len(values)
    for v in values:
        if not math.isnan(v):
            total += v
            count += 1
        out.append(total / count if count else 0.0)
    return out


def ref_no_predictions():
    md = {"precision": [0.0] * 101, "confidence": [0.0] * 101}
    for k in det.TP_METRICS:
        md[k] = [1.0] * 101
    return md


def ref_accumulate(gt, pred, class_name, threshold):
    npos = sum(1 for boxes in gt.values() for b in boxes if b["detection_name"] == class_name)
    if npos == 0:
        return ref_no_predictions()
    preds = [b for boxes in pred.values() for b in boxes if b["detection_name"] == class_name]
    order = [i for (_, i) in sorted((b["detection_score"], i) for i, b in enumerate(preds))][::-1]
    taken = set()
    tps, confs, match = [], [], {k: [] for k in det.TP_METRICS}
    match_conf = []
    for i in order:
        p = preds[i]
        best, best_j = math.inf, None
        for j, g in enumerate(gt[p["sample_token"]]):
            if g["detection_name"] == class_name and (p["sample_token"], j) not in taken:
                d = ref_centre_distance(g, p)
                if d < best:
                    best, best_j = d, j
        confs.append(p["detection_score"])
        if best < threshold:
            taken.add((p["sample_token"], best_j))
            tps.append(1)
            for k, v in ref_errors(gt[p["sample_token"]][best_j], p, class_name).items():
                match[k].append(v)
            match_conf.append(p["detection_score"])
        else:
            tps.append(0)
    if not match_conf:
        return ref_no_predictions()
    tp, fp, prec, rec = 0, 0, [], []
    for flag in tps:
        tp += flag
        fp += 1 - flag
        prec.append(tp / (tp + fp))
        rec.append(tp / npos)
    points = np.linspace(0, 1, 101)
    md = {
        "precision": list(np.interp(points, rec, prec, right=0)),
        "confidence": list(np.interp(points, rec, confs, right=0)),
    }
    for k in det.TP_METRICS:
        mean = ref_cummean(match[k])
        md[k] = list(np.interp(md["confidence"][::-1], match_conf[::-1], mean[::-1])[::-1])
    return md


def ref_evaluate(gt, pred, ego):
    def keep(token, box):
        e = ego[token] if ego is not None else (0.0, 0.0)
        dx, dy = box["translation"][0] - e[0], box["translation"][1] - e[1]
        ok = math.sqrt(dx * dx + dy * dy) < RANGES[box["detection_name"]]
        return ok and box.get("num_pts", -1) != 0

    gt = {t: [b for b in gt[t] if keep(t, b)] for t in pred}
    pred = {t: [b for b in pred[t] if keep(t, b)] for t in pred}
    per_class = {}
    for name in DEVKIT_ORDER:
        aps = []
        for th in (0.5, 1.0, 2.0, 4.0):
            md = ref_accumulate(gt, pred, name, th)
            p = [max(v - 0.1, 0.0) for v in md["precision"][11:]]
            aps.append(sum(p) / len(p) / 0.9)
            if th == 2.0:
                md_tp = md
        entry = {"AP": sum(aps) / 4, "APs": aps}
        nonzero = [i for i, c in enumerate(md_tp["confidence"]) if c != 0]
        last = nonzero[-1] if nonzero else 0
        for k in det.TP_METRICS:
            if (name == "traffic_cone" and k in ("attr_err", "vel_err", "orient_err")) or (
                name == "barrier" and k in ("attr_err", "vel_err")
            ):
                entry[k] = math.nan
            elif last < 11:
                entry[k] = 1.0
            else:
                vals = md_tp[k][11 : last + 1]
                entry[k] = sum(vals) / len(vals)
        per_class[name] = entry
    mean_ap = sum(per_class[n]["AP"] for n in DEVKIT_ORDER) / 10
    errors = {}
    for k in det.TP_METRICS:
        vals = [per_class[n][k] for n in DEVKIT_ORDER if not math.isnan(per_class[n][k])]
        errors[k] = sum(vals) / len(vals)
    nds = (5 * mean_ap + sum(max(0.0, 1 - e) for e in errors.values())) / 10
    return {"mAP": mean_ap, "NDS": nds, "errors": errors, "per_class": per_class}


# --------------------------------------------------------------- random data
def quat_of_yaw(yaw):
    return [math.cos(yaw / 2), 0.0, 0.0, math.sin(yaw / 2)]


def random_box(rng, token, name, centre, score=None):
    box = {
        "sample_token": token,
        "translation": [float(centre[0]), float(centre[1]), float(rng.uniform(-1, 2))],
        "size": [float(v) for v in rng.uniform(0.3, 5.0, 3)],
        "rotation": quat_of_yaw(float(rng.uniform(-math.pi, math.pi))),
        "velocity": [float(v) for v in rng.normal(0, 2, 2)],
        "detection_name": name,
        "attribute_name": str(rng.choice(ATTRS_OF_CLASS[name])),
    }
    if score is not None:
        box["detection_score"] = score
    return box


def random_dataset(rng, num_samples=25, max_gt=14, with_ego=True):
    """Random GT and noisy / false / duplicate predictions around it, with the hard
    cases: tied scores (rounded), NaN GT velocities, missing attributes, zero-point GT,
    boxes near the class ranges."""
    gt, pred, ego = {}, {}, {}
    for s in range(num_samples):
        token = f"sample{s:03d}"
        e = rng.uniform(-500, 500, 3) if with_ego else np.zeros(3)
        ego[token] = [float(v) for v in e]
        gts, preds = [], []
        for _ in range(int(rng.integers(0, max_gt))):
            name = str(rng.choice(NAMES))
            # Mostly inside the class range; some just around it.
            radius = RANGES[name] * rng.choice([rng.uniform(0, 0.9), rng.uniform(0.95, 1.05)])
            angle = rng.uniform(-math.pi, math.pi)
            centre = e[:2] + radius * np.array([math.cos(angle), math.sin(angle)])
            g = random_box(rng, token, name, centre)
            g["num_pts"] = int(rng.choice([0, 1, 5, 20], p=[0.1, 0.3, 0.3, 0.3]))
            if rng.random() < 0.15:
                g["velocity"] = [math.nan, math.nan]
            if rng.random() < 0.1:
                g["attribute_name"] = ""
            gts.append(g)
            for _ in range(int(rng.integers(0, 3))):  # detections of it (duplicates too)
                noise = rng.normal(0, rng.choice([0.2, 0.8, 2.0]), 2)
                name_p = name if rng.random() < 0.9 else str(rng.choice(NAMES))
                p = random_box(rng, token, name_p, centre + noise, round(float(rng.random()), 2))
                preds.append(p)
        for _ in range(int(rng.integers(0, 8))):  # false positives
            name = str(rng.choice(NAMES))
            centre = e[:2] + rng.uniform(-45, 45, 2)
            preds.append(random_box(rng, token, name, centre, round(float(rng.random()), 2)))
        order = rng.permutation(len(preds))
        gt[token] = gts
        pred[token] = [preds[i] for i in order]
    return gt, pred, (ego if with_ego else None)


def assert_matches_reference(result, ref):
    assert result["mAP"] == pytest.approx(ref["mAP"], abs=1e-9)
    assert result["NDS"] == pytest.approx(ref["NDS"], abs=1e-9)
    for k, short in det.TP_SHORT.items():
        assert result[f"m{short}"] == pytest.approx(ref["errors"][k], abs=1e-9)
    for name in NAMES:
        entry, ref_entry = result["per_class"][name], ref["per_class"][name]
        assert entry["AP"] == pytest.approx(ref_entry["AP"], abs=1e-9), name
        for th, ap in zip((0.5, 1.0, 2.0, 4.0), ref_entry["APs"], strict=True):
            assert entry[f"AP@{th}"] == pytest.approx(ap, abs=1e-9), (name, th)
        for k, short in det.TP_SHORT.items():
            assert entry[short] == pytest.approx(ref_entry[k], abs=1e-9, nan_ok=True), (name, k)


@pytest.mark.parametrize("seed", [0, 1, 2, 3])
def test_matches_slow_reference_on_random_data(seed):
    rng = np.random.default_rng(seed)
    gt, pred, ego = random_dataset(rng, with_ego=seed % 2 == 0)
    result = det.evaluate(gt, pred, ego)
    ref = ref_evaluate(gt, pred, ego)
    assert_matches_reference(result, ref)
    assert 0 < result["mAP"] < 1  # the data exercise both matches and misses


def test_matches_reference_with_crowded_samples():
    """Many GT and predictions of few classes in a small area: long candidate lists,
    contention for the same GT, many ranks per group."""
    rng = np.random.default_rng(7)
    gt, pred = {}, {}
    for s in range(4):
        token = f"s{s}"
        gt[token], pred[token] = [], []
        for _ in range(40):
            name = str(rng.choice(["car", "pedestrian", "barrier"]))
            gt[token].append(random_box(rng, token, name, rng.uniform(-6, 6, 2)))
        for _ in range(150):
            name = str(rng.choice(["car", "pedestrian", "barrier"]))
            box = random_box(rng, token, name, rng.uniform(-6, 6, 2), float(rng.random()))
            pred[token].append(box)
    assert_matches_reference(det.evaluate(gt, pred), ref_evaluate(gt, pred, None))


# ------------------------------------------------------------- hand cases
def box(
    token, name, x, y=0.0, score=None, yaw=0.0, size=(2.0, 4.0, 1.5), vel=(0.0, 0.0), attr=None
):
    b = {
        "sample_token": token,
        "translation": [x, y, 0.0],
        "size": list(size),
        "rotation": quat_of_yaw(yaw),
        "velocity": list(vel),
        "detection_name": name,
        "attribute_name": ATTRS_OF_CLASS[name][0] if attr is None else attr,
    }
    if score is not None:
        b["detection_score"] = score
    return b


def test_strict_distance_threshold():
    gt = {"a": [box("a", "car", 10.0)]}
    pred = {"a": [box("a", "car", 10.5, score=0.9)]}  # exactly 0.5 m off
    car = det.evaluate(gt, pred)["per_class"]["car"]
    assert car["AP@0.5"] == 0.0
    for th in ("1.0", "2.0", "4.0"):
        assert car[f"AP@{th}"] == pytest.approx(1.0, abs=1e-12)  # (1 - 0.1) / 0.9
    assert car["AP"] == pytest.approx(0.75, abs=1e-12)
    assert car["ATE"] == pytest.approx(0.5)


def test_range_filter_per_class_is_strict_and_relative_to_ego():
    ego = {"a": [100.0, 50.0, 7.0]}
    gt = {
        "a": [
            box("a", "pedestrian", 100 + 39.0, 50),  # kept and detected
            box("a", "pedestrian", 100 + 40.0, 50),  # at the 40 m range: dropped
            box("a", "car", 100 + 45.0, 50),  # inside the car range 50 m
        ]
    }
    pred = {
        "a": [
            box("a", "pedestrian", 100 + 39.0, 50, score=0.5),
            box("a", "pedestrian", 100 + 40.0, 50, score=0.9),  # dropped too: no FP
            box("a", "car", 100 + 45.0, 50, score=0.9),
        ]
    }
    result = det.evaluate(gt, pred, ego)
    assert result["per_class"]["pedestrian"]["AP"] == pytest.approx(1.0, abs=1e-12)
    assert result["per_class"]["pedestrian"]["num_gt"] == 1
    assert result["per_class"]["car"]["AP"] == pytest.approx(1.0, abs=1e-12)
    # Without the ego position every box is ~150 m away: all filtered out.
    assert det.evaluate(gt, pred)["per_class"]["car"]["num_gt"] == 0


def test_zero_point_gt_dropped():
    gt = {"a": [box("a", "car", 5.0) | {"num_pts": 0}, box("a", "car", 20.0) | {"num_pts": 3}]}
    pred = {"a": [box("a", "car", 20.0, score=0.9)]}
    result = det.evaluate(gt, pred)
    assert result["per_class"]["car"]["num_gt"] == 1
    assert result["per_class"]["car"]["AP"] == pytest.approx(1.0, abs=1e-12)


def test_bike_rack_filter_drops_cycles_inside_racks_only():
    rack = {
        "translation": [5.0, 0.0, 0.0],
        "size": [3.0, 1.0, 2.0],
        "rotation": quat_of_yaw(math.pi / 2),
    }
    gt = {
        "a": [
            # The rack spans x in [3.5, 6.5] (its 3 m width) and y in [-0.5, 0.5] (its 1 m length).
            box("a", "bicycle", 6.4, 0.0),  # inside
            box("a", "bicycle", 5.0, 0.6),  # outside, just past the rack's end
            box("a", "pedestrian", 5.0, 0.0),  # inside, but not a cycle: kept
        ]
    }
    pred = {"a": [box("a", "bicycle", 6.4, 0.0, score=0.9)]}  # dropped as well
    result = det.evaluate(gt, pred, bike_racks={"a": [rack]})
    assert (
        result["per_class"]["bicycle"]["num_gt"] == 1
        and result["per_class"]["bicycle"]["num_pred"] == 0
    )
    assert result["per_class"]["pedestrian"]["num_gt"] == 1
    assert det.evaluate(gt, pred)["per_class"]["bicycle"]["num_gt"] == 2


def test_cone_and_barrier_errors_undefined_and_barrier_yaw_period_pi():
    gt = {
        "a": [
            box("a", "barrier", 5.0, yaw=0.0, attr=""),
            box("a", "traffic_cone", 0.0, 5.0, attr=""),
            box("a", "car", 0.0, -10.0, yaw=0.0),
        ]
    }
    pred = {
        "a": [
            box("a", "barrier", 5.0, yaw=math.pi, score=0.9, attr=""),  # flipped barrier
            box("a", "traffic_cone", 0.0, 5.0, yaw=2.0, score=0.9, attr=""),
            box("a", "car", 0.0, -10.0, yaw=math.pi, score=0.9),  # flipped car
        ]
    }
    result = det.evaluate(gt, pred)
    barrier, cone, car = (result["per_class"][n] for n in ("barrier", "traffic_cone", "car"))
    assert barrier["AOE"] == pytest.approx(0.0, abs=1e-12)
    assert car["AOE"] == pytest.approx(math.pi)
    assert math.isnan(barrier["AVE"]) and math.isnan(barrier["AAE"])
    assert math.isnan(cone["AOE"]) and math.isnan(cone["AVE"]) and math.isnan(cone["AAE"])
    assert np.isfinite(cone["ATE"]) and np.isfinite(barrier["ASE"])
    # mAOE ignores the cone: mean of car pi, barrier 0 and the 7 GT-less classes' 1.0.
    assert result["mAOE"] == pytest.approx((math.pi + 0.0 + 7 * 1.0) / 9)


def test_class_without_gt_scores_zero_and_errors_one():
    gt = {"a": [box("a", "car", 5.0)]}
    pred = {"a": [box("a", "car", 5.0, score=0.9), box("a", "bus", 5.0, score=0.9)]}
    result = det.evaluate(gt, pred)
    bus = result["per_class"]["bus"]
    assert bus["AP"] == 0.0 and bus["num_gt"] == 0 and bus["num_pred"] == 1
    assert all(bus[k] == 1.0 for k in ("ATE", "ASE", "AOE", "AVE", "AAE"))
    assert result["mAP"] == pytest.approx(0.1)  # car 1, nine classes 0


def test_no_predictions_at_all_score_zero():
    """A model that detects nothing anywhere (e.g. an untrained one, or a control with
    blank cameras) scores mAP 0 and errors 1, it does not break the evaluation."""
    gt = {"a": [box("a", "car", 5.0)], "b": [box("b", "bus", 3.0)]}
    result = det.evaluate(gt, {"a": [], "b": []})
    assert result["mAP"] == 0.0 and result["NDS"] == 0.0
    assert all(result[k] == 1.0 for k in ("mATE", "mASE", "mAOE", "mAVE", "mAAE"))
    assert result["per_class"]["car"]["num_pred"] == 0


def test_recall_never_reaching_min_recall():
    gt = {"a": [box("a", "car", float(x)) for x in range(0, 40, 2)]}  # 20 GT
    pred = {"a": [box("a", "car", 0.0, score=0.9)]}  # one perfect match: recall 0.05
    car = det.evaluate(gt, pred)["per_class"]["car"]
    assert car["AP"] == 0.0
    assert car["ATE"] == 1.0 and car["ASE"] == 1.0  # not the 0 of the single match
    # 3 matches: recall 0.15 passes 0.1, errors are the match errors again.
    pred = {"a": [box("a", "car", float(x) + 0.25, score=0.9) for x in (0, 2, 4)]}
    car = det.evaluate(gt, pred)["per_class"]["car"]
    assert car["ATE"] == pytest.approx(0.25)


def test_score_ties_favour_later_box_and_distance_ties_earlier_gt():
    # Tied scores: the devkit processes the later box first, which takes the GT.
    gt = {"a": [box("a", "car", 0.0)]}
    pred = {"a": [box("a", "car", 0.1, score=0.5), box("a", "car", 0.3, score=0.5)]}
    assert det.evaluate(gt, pred)["per_class"]["car"]["ATE"] == pytest.approx(0.3)
    # Equidistant GT: the earlier GT is taken.
    matched = det.greedy_match(
        np.array([[1.0, 0.0], [-1.0, 0.0]]),
        np.array([0, 0]),
        np.array([[0.0, 0.0]]),
        np.array([0]),
        np.array([0]),
        [2.0],
    )
    assert matched.tolist() == [[0]]


def test_more_than_500_boxes_rejected(tmp_path):
    gt = {"a": [box("a", "car", 0.0)]}
    pred = {"a": [box("a", "car", 0.0, score=0.5)] * 501}
    with pytest.raises(ValueError, match="'a' has 501 boxes"):
        det.evaluate(gt, pred)
    with pytest.raises(ValueError, match="501 boxes"):
        det.save_results(tmp_path / "r.json", pred)
    assert not os.listdir(tmp_path)  # nothing half-written


def random_perfect(rng, num_samples=6):
    gt, pred = {}, {}
    for s in range(num_samples):
        token = f"p{s}"
        gt[token] = []
        for name in NAMES:  # every class present
            for _ in range(3):
                g = random_box(rng, token, name, rng.uniform(-25, 25, 2))
                g["attribute_name"] = ATTRS_OF_CLASS[name][0]
                gt[token].append(g)
        pred[token] = [
            {k: v for k, v in g.items()} | {"detection_score": float(rng.uniform(0.1, 1))}
            for g in gt[token]
        ]
    return gt, pred


def test_perfect_predictions_give_one():
    gt, pred = random_perfect(np.random.default_rng(3))
    result = det.evaluate(gt, pred)
    assert result["mAP"] == pytest.approx(1.0, abs=1e-12)
    assert result["mATE"] == 0.0 and result["mASE"] == 0.0 and result["mAAE"] == 0.0
    assert result["mAOE"] == pytest.approx(0.0, abs=1e-12)
    assert result["mAVE"] == 0.0
    assert result["NDS"] == pytest.approx(1.0, abs=1e-12)


def test_only_false_positives_give_zero():
    gt, pred = random_perfect(np.random.default_rng(4))  # GT within 25 * sqrt(2) m
    angles = np.linspace(0, 2 * math.pi, 30, endpoint=False)
    far = {  # every detection on a 29 m circle: >= 4 m from the GT inside 25 m, in range
        t: [
            b | {"translation": [29 * math.cos(a), 29 * math.sin(a), 0.0]}
            for b, a in zip(boxes, angles, strict=True)
        ]
        for t, boxes in pred.items()
    }
    for boxes in gt.values():
        for b in boxes:
            b["translation"][:2] = (np.array(b["translation"][:2]) * 25 / 36).tolist()
    result = det.evaluate(gt, far)
    assert result["mAP"] == 0.0 and result["NDS"] == 0.0
    assert result["mATE"] == 1.0
    assert sum(result["per_class"][n]["num_pred"] for n in NAMES) == 180  # none filtered


def test_errors_name_sample_and_field():
    gt = {"tok": [box("tok", "car", 0.0)]}
    bad = {"tok": [box("tok", "car", 0.0, score=0.5) | {"translation": [0.0, math.nan, 0.0]}]}
    with pytest.raises(ValueError, match=r"sample 'tok' box 0: field 'translation'"):
        det.evaluate(gt, bad)
    bad = {"tok": [box("tok", "car", 0.0, score=0.5) | {"detection_name": "tank"}]}
    with pytest.raises(ValueError, match="'detection_name' unknown class 'tank'"):
        det.evaluate(gt, bad)
    bad = {"tok": [box("tok", "car", 0.0, score="0.5")]}
    with pytest.raises(ValueError, match="'detection_score' must be a finite number: '0.5'"):
        det.evaluate(gt, bad)
    bad = {"tok": [box("tok", "car", 0.0)]}  # no score
    with pytest.raises(ValueError, match="'detection_score'"):
        det.evaluate(gt, bad)
    with pytest.raises(ValueError, match="samples in gt and pred must match"):
        det.evaluate(gt, {"other": []})


# --------------------------------------------------- model output <-> results
def random_pose(rng):
    yaw, tilt = rng.uniform(-math.pi, math.pi), rng.normal(0, 0.02, 2)
    rot = quat_to_matrix(np.array([math.cos(yaw / 2), tilt[0], tilt[1], math.sin(yaw / 2)]))
    return make_transform(rot, rng.uniform(-1000, 1000, 3))


def test_to_result_json_maps_to_global_frame():
    rng = np.random.default_rng(0)
    bev2global = np.stack([random_pose(rng) for _ in range(2)])
    boxes = rng.normal(0, 10, (2, 5, 9))
    boxes[..., 3:6] = rng.uniform(0.5, 4, (2, 5, 3))
    scores = rng.random((2, 5))
    labels = rng.integers(0, 10, (2, 5))
    valid = np.ones((2, 5), bool)
    valid[1, 2] = False
    results = det.to_result_json(
        {"boxes": boxes, "scores": scores, "labels": labels, "valid": valid}, bev2global, ["x", "y"]
    )
    assert [len(results[t]) for t in ("x", "y")] == [5, 4]
    for b, token in enumerate(("x", "y")):
        for out in results[token]:
            k = int(np.flatnonzero(scores[b] == out["detection_score"])[0])
            centre = bev2global[b] @ np.r_[boxes[b, k, :3], 1.0]
            np.testing.assert_allclose(out["translation"], centre[:3], atol=1e-9)
            # The box length axis in the world equals the rotated BEV length axis.
            axis_bev = np.array([math.cos(boxes[b, k, 6]), math.sin(boxes[b, k, 6]), 0.0])
            axis_world = quat_to_matrix(np.array(out["rotation"]))[:, 0]
            np.testing.assert_allclose(axis_world, bev2global[b, :3, :3] @ axis_bev, atol=1e-9)
            v = bev2global[b, :3, :3] @ np.r_[boxes[b, k, 7:9], 0.0]
            np.testing.assert_allclose(out["velocity"], v[:2], atol=1e-9)
            assert out["size"] == boxes[b, k, 3:6].tolist()
            assert out["detection_name"] == NAMES[labels[b, k]]
        scores_out = [o["detection_score"] for o in results[token]]
        assert scores_out == sorted(scores_out, reverse=True)
    det.validate_results(results)
    boxes[1, 0, 0] = np.nan  # a NaN detection is an error, unless it is marked invalid
    with pytest.raises(ValueError, match="sample 'y': detection 0 is not finite"):
        det.to_result_json(
            {"boxes": boxes, "scores": scores, "labels": labels, "valid": valid},
            bev2global,
            ["x", "y"],
        )
    valid[1, 0] = False
    det.to_result_json(
        {"boxes": boxes, "scores": scores, "labels": labels, "valid": valid}, bev2global, ["x", "y"]
    )


def test_default_attributes_follow_speed_rule():
    labels = np.array(
        [
            NAMES.index(n)
            for n in ("car", "car", "bus", "bicycle", "pedestrian", "pedestrian", "barrier")
        ]
    )
    velocity = np.array([[0.3, 0], [0.1, 0.1], [0.0, 0.1], [0.0, 0.25], [0.1, 0], [1, 0], [5, 0]])
    assert det.default_attributes(labels, velocity) == [
        "vehicle.moving",
        "vehicle.parked",
        "vehicle.stopped",
        "cycle.with_rider",
        "pedestrian.standing",
        "pedestrian.moving",
        "",
    ]


def test_model_format_round_trip_is_perfect():
    """GT and identical detections pass the one BEV -> global conversion: mAP 1."""
    rng = np.random.default_rng(1)
    gt, pred, poses = {}, {}, {}
    for s in range(4):
        token = f"f{s}"
        pose = random_pose(rng)
        boxes = np.concatenate(
            [
                rng.uniform(-25, 25, (30, 3)),
                rng.uniform(0.5, 4, (30, 3)),
                rng.normal(0, 2, (30, 3)),
            ],
            axis=1,
        )
        labels = np.tile(np.arange(10), 3)
        boxes[:, 7:9] *= rng.random((30, 1)) < 0.5  # half standing still
        dets = {"boxes": boxes, "scores": rng.uniform(0.1, 1, 30), "labels": labels}
        pred.update(det.to_result_json(dets, pose, token))
        speed_world = np.array([b["velocity"] for b in pred[token]])
        names = [b["attribute_name"] for b in pred[token]]
        order = np.argsort(-dets["scores"], kind="stable")  # results come sorted by score
        attrs = np.empty(30, np.int64)
        attrs[order] = [det.ATTRIBUTE_NAMES.index(a) if a else -1 for a in names]
        assert speed_world.shape == (30, 2)
        gt[token] = det.gt_to_result_format(
            boxes, labels, pose, token, gt_attrs=attrs, gt_num_pts=np.full(30, 4)
        )
        poses[token] = pose[:3, 3]
    result = det.evaluate(gt, pred, poses)
    assert result["mAP"] == pytest.approx(1.0, abs=1e-12)
    assert result["mATE"] == pytest.approx(0.0, abs=1e-9)
    assert result["mAAE"] == 0.0
    assert result["NDS"] == pytest.approx(1.0, abs=1e-9)


def test_save_load_round_trip_and_atomicity(tmp_path):
    rng = np.random.default_rng(5)
    _, pred, _ = random_dataset(rng, num_samples=3)
    path = tmp_path / "results.json"
    det.save_results(path, pred, {"use_camera": True})
    results, meta = det.load_results(path)
    assert results == json.loads(json.dumps(pred)) and meta == {"use_camera": True}
    before = path.read_bytes()
    bad = dict(pred)
    bad["sample000"] = (
        [dict(pred["sample000"][0]) | {"size": [1.0, -1.0, 1.0]}] if pred["sample000"] else [{}]
    )
    with pytest.raises(ValueError, match="sample000"):
        det.save_results(path, bad)
    assert path.read_bytes() == before  # the old file is untouched
    assert sorted(os.listdir(tmp_path)) == ["results.json"]  # no temp file left
    path.write_text(json.dumps({"meta": {}, "results": {"t": [{"sample_token": "t"}]}}))
    with pytest.raises(ValueError, match=r"sample 't' box 0: missing field"):
        det.load_results(path)


def test_format_tables_list_every_class():
    gt, pred = random_perfect(np.random.default_rng(0), num_samples=1)
    result = det.evaluate(gt, pred)
    text, markdown = det.format_table(result), det.format_markdown(result)
    for name in NAMES:
        assert name in text and f"| {name} |" in markdown
    assert "NDS" in text.splitlines()[0] and "1.000" in text.splitlines()[1]


def test_matches_the_official_devkit_when_installed():
    """Cross-check with nuscenes-devkit's own accumulate / calc_ap / calc_tp (not a
    dependency: skipped unless it is installed)."""
    algo = pytest.importorskip("nuscenes.eval.detection.algo")
    from nuscenes.eval.common.data_classes import EvalBoxes
    from nuscenes.eval.common.utils import center_distance
    from nuscenes.eval.detection.data_classes import DetectionBox, DetectionMetrics
    from nuscenes.eval.detection.data_classes import DetectionConfig as DevkitConfig

    config = DevkitConfig(
        class_range=RANGES,
        dist_fcn="center_distance",
        dist_ths=[0.5, 1.0, 2.0, 4.0],
        dist_th_tp=2.0,
        min_recall=0.1,
        min_precision=0.1,
        max_boxes_per_sample=500,
        mean_ap_weight=5,
    )
    gt, pred, ego = random_dataset(np.random.default_rng(11), num_samples=30)

    def devkit_boxes(boxes_by_sample):
        out = EvalBoxes()
        for token in pred:
            e = ego[token]
            boxes = []
            for b in boxes_by_sample[token]:
                box = DetectionBox(
                    sample_token=token,
                    translation=b["translation"],
                    size=b["size"],
                    rotation=b["rotation"],
                    velocity=b["velocity"],
                    ego_translation=tuple(b["translation"][k] - e[k] for k in range(3)),
                    num_pts=b.get("num_pts", -1),
                    detection_name=b["detection_name"],
                    detection_score=b.get("detection_score", -1.0),
                    attribute_name=b["attribute_name"],
                )
                if box.ego_dist < RANGES[box.detection_name] and box.num_pts != 0:
                    boxes.append(box)
            out.add_boxes(token, boxes)
        return out

    gt_boxes, pred_boxes = devkit_boxes(gt), devkit_boxes(pred)
    metrics = DetectionMetrics(config)
    for name in DEVKIT_ORDER:
        data = {
            th: algo.accumulate(gt_boxes, pred_boxes, name, center_distance, th)
            for th in config.dist_ths
        }
        for th in config.dist_ths:
            metrics.add_label_ap(name, th, algo.calc_ap(data[th], 0.1, 0.1))
        for metric in det.TP_METRICS:
            value = (
                math.nan
                if metric in det.UNDEFINED_ERRORS.get(name, ())
                else algo.calc_tp(data[2.0], 0.1, metric)
            )
            metrics.add_label_tp(name, metric, value)
    ours = det.evaluate(gt, pred, ego)
    assert ours["mAP"] == pytest.approx(metrics.mean_ap, abs=1e-12)
    assert ours["NDS"] == pytest.approx(metrics.nd_score, abs=1e-12)
    for metric, value in metrics.tp_errors.items():
        assert ours["m" + det.TP_SHORT[metric]] == pytest.approx(value, abs=1e-12)
