r"""Does the history pay off? Temporal vs static nano, with controls, over several seeds.

  python -m experiments.temporal_gain --seeds 3 --out runs/temporal_gain
  python -m experiments.temporal_gain --seeds 1 --steps 4 --preset smoke --out /tmp/tg
  python -m experiments.temporal_gain --seeds 1 --models temporal --out runs/tg_temporal

For each seed (the model initialisation and the data order; the synthetic world is the
same), trains the temporal model and the static one (BEVFormer-S: `model.temporal=False`,
single frames) with the same budget on the same data, then evaluates on the held-out
scenes (the history carried frame to frame, as in `make demo`):

  temporal                   the temporal model
  temporal_history_zeroed    the same, every frame from an empty state (no history)
  temporal_velocity_zeroed   the same detections with vx = vy = 0
  static                     the static model

A model that reads its history must lose mAVE and NDS when it is zeroed, and its mAVE
must beat that of its own detections with the velocities zeroed (otherwise its velocity
output carries no information). Also measured: how far the objects of the held-out
scenes move between keyframes, in metres and in BEV cells of the model's grid, and for
each model the slope of its predicted velocity on the GT velocity of moving objects it
found (`velocity_fit`: 1 follows the GT, 0 ignores it).

Writes DIR/results.json ({"config", "steps", "seeds", "runs": [{"seed", "variant", NDS,
mAP, mATE, ..., mAVE}], "summary", "world_motion"}) and DIR/results.md. Runs live in
DIR/seed_S/{temporal,static}/ (`bevjax.loop.train_and_evaluate`: an interrupted run
resumes from its last checkpoint; a finished one is evaluated again, not retrained).
"""

from __future__ import annotations

import json
import os
from collections.abc import Mapping, Sequence
from typing import Any

import ml_collections
import numpy as np
from absl import app, flags

from bevjax import checkpoint as checkpoint_lib
from bevjax import config as config_lib
from bevjax import constants, geometry, loop
from bevjax import evaluate as evaluate_lib
from bevjax import predict as predict_lib


def _define_flags() -> None:
    """Flags of the command line only (importing this module, as the tests do next to
    other programs' flags, defines none)."""
    flags.DEFINE_integer("seeds", 3, "Number of seeds (0, 1, ...).")
    flags.DEFINE_integer("steps", 1200, "Training steps of each model (the demo's).")
    flags.DEFINE_enum("preset", "nano", ("nano", "smoke"), "Synthetic preset.")
    flags.DEFINE_string("out", None, "Output directory.")
    flags.DEFINE_multi_string("set", [], "KEY=VALUE config override for both models.")
    flags.DEFINE_list(
        "models",
        list(MODELS),
        "Which models to train and evaluate (temporal, static); one alone gives no ratio "
        "between them, only its own controls.",
    )
    flags.DEFINE_bool(
        "probe",
        False,
        "Only the dense-velocity probe of the finished runs under --out "
        "(dense_velocity_at_centres), printed; nothing trained or written.",
    )


# Model switches that only a temporal model can have (they read the previous BEV).
HISTORY_SWITCHES = (
    "velocity_from_history",
    "velocity_detached",
    "velocity_correlation",
    "velocity_from_displacement",
    "velocity_history_only",
    "velocity_line_match",
)

MODELS = ("temporal", "static")
VARIANTS = ("temporal", "temporal_history_zeroed", "temporal_velocity_zeroed", "static")


def variant_configs(
    preset: str, steps: int, seed: int, overrides: Mapping[str, Any] | None = None
) -> dict[str, ml_collections.ConfigDict]:
    """{'temporal', 'static'}: the synthetic preset with `steps` and `seed` and the
    overrides, identical but for the history (static: temporal=False, clips of one frame,
    `HISTORY_SWITCHES` off)."""
    configs = {}
    for name in ("temporal", "static"):
        config = config_lib.synthetic_config(preset, steps=steps)
        config.seed = int(seed)
        config.train.checkpoint_every = max(steps // 2, 1)
        config_lib.apply_overrides(config, overrides or {})
        if name == "static":
            config.model.temporal = False
            config.train.clip_length = 1
            # The switches that read the history have nothing to read: the static model
            # keeps the rest (e.g. the dense velocity branch on its BEV alone).
            for switch in HISTORY_SWITCHES:
                config.model[switch] = False
            config.model.motion_match_source = "bev"
            config.model.velocity_line_gate_mps = 0.0  # gates the line match, off above
            config.train.loss.motion_match_weight = 0.0  # no correlation volume to train
        configs[name] = config
    return configs


def world_motion(config: ml_collections.ConfigDict) -> dict[str, float]:
    """How much the held-out objects move: GT speed (m/s) and the displacement between
    keyframes in metres and in BEV cells of `config.model` (speed x keyframe gap)."""
    speeds, gaps = [], []
    previous_time: dict[int, float] = {}
    for batch in evaluate_lib.eval_frames(config):
        frame = {k: np.asarray(v)[0] for k, v in batch.items()}
        valid = frame["gt_labels"] >= 0
        speed = np.hypot(frame["gt_boxes"][valid, 7], frame["gt_boxes"][valid, 8])
        speeds.append(speed[np.isfinite(speed)])
        scene, time = int(frame["scene_id"]), float(frame["timestamp"])
        if scene in previous_time:
            gaps.append(time - previous_time[scene])
        previous_time[scene] = time
    speed = np.concatenate(speeds) if speeds else np.zeros(0)
    gap = float(np.median(gaps)) if gaps else float("nan")
    cell, _ = geometry.bev_cell_size(config.model.bev_hw, config.model.pc_range)
    step_m = speed * gap
    return {
        "boxes": int(speed.size),
        "mean_speed_mps": float(speed.mean()) if speed.size else float("nan"),
        "fraction_above_0.5mps": float(np.mean(speed > 0.5)) if speed.size else float("nan"),
        "keyframe_gap_s": gap,
        "bev_cell_m": float(cell),
        "median_step_m_moving": float(np.median(step_m[speed > 0.5])) if speed.size else 0.0,
        "median_step_cells_moving": (
            float(np.median(step_m[speed > 0.5]) / cell) if np.any(speed > 0.5) else 0.0
        ),
    }


def _slope(gt: np.ndarray, predicted: np.ndarray) -> float:
    """Least-squares slope through 0 of predicted on GT values (all components pooled)."""
    return float(np.sum(gt * predicted) / max(np.sum(gt * gt), 1e-12))


def velocity_fit(
    config: ml_collections.ConfigDict, variables: Mapping[str, Any], max_distance: float = 2.0
) -> dict[str, float]:
    """Does the velocity output follow the GT at all? Each GT box of the held-out frames
    is paired with the highest-scoring detection of its class whose centre lies within
    `max_distance` m; over the pairs of moving GT (> 0.5 m/s), the least-squares slope of
    predicted on GT velocity (both components pooled; 1 = follows, 0 = ignores) and R^2."""
    predict = predict_lib.make_predict_fn(config)
    state = predict_lib.init_state(config, 1)
    gt_v, pred_v = [], []
    for batch in evaluate_lib.eval_frames(config):
        detections, state = predict(variables, state, predict_lib.model_inputs(batch))
        det = {k: np.asarray(v)[0] for k, v in detections.items()}
        frame = {k: np.asarray(v)[0] for k, v in batch.items()}
        for box, label in zip(frame["gt_boxes"], frame["gt_labels"], strict=True):
            if label < 0 or not np.all(np.isfinite(box[7:9])) or np.hypot(*box[7:9]) <= 0.5:
                continue
            near = det["valid"] & (det["labels"] == label)
            near &= np.hypot(*(det["boxes"][:, :2] - box[:2]).T) < max_distance
            if near.any():
                best = np.flatnonzero(near)[np.argmax(det["scores"][near])]
                gt_v.append(box[7:9])
                pred_v.append(det["boxes"][best, 7:9])
    if not gt_v:
        return {"pairs": 0, "slope": float("nan"), "r2": float("nan")}
    g, p = np.concatenate(gt_v), np.concatenate(pred_v)
    slope = _slope(g, p)
    residual = p - slope * g
    r2 = 1.0 - float(np.sum(residual**2) / max(np.sum((p - p.mean()) ** 2), 1e-12))
    return {"pairs": len(gt_v), "slope": slope, "r2": r2}


# Vehicle classes of the dense-velocity probe (SPEC 6 order: car .. trailer).
VEHICLE_CLASSES = ("car", "truck", "construction_vehicle", "bus", "trailer")


def dense_velocity_at_centres(
    config: ml_collections.ConfigDict, variables: Mapping[str, Any]
) -> dict[str, dict[str, float]]:
    """The dense velocity branch where the GT objects are, not where the detector put
    them: the held-out frames are streamed (history carried) and the heatmap head's
    velocity is read at each GT centre's cell. Per group ('moving_vehicles' > 0.5 m/s,
    'still_vehicles', 'pedestrians'): the number of boxes `n`, the mean L2 error `error`
    (m/s), the same with a zero velocity `zero_error` (the mean GT speed), the slope of
    predicted on GT velocity (both components pooled), and `prior_error`: the error of a
    one-frame predictor that knows each box's direction of travel exactly and gives every
    box of the group the group's median speed. The synthetic world draws each lane's (and
    each pedestrian's) speed independently of anything one frame shows, so `prior_error`
    is the floor of a static model; below it, a model measures motion. With a correlation
    volume (`model.velocity_correlation`), also where the match itself points, over the
    frames that have a history: `match_error` the mean L2 distance (cells) of the cost's
    argmax displacement from the GT displacement since the previous keyframe (velocity x
    gap / cell size), `match_zero_error` the same for displacement 0, `match_slope` the
    soft-argmax displacement's slope on the GT one. {} for a model without a dense
    velocity branch."""
    if not (config.model.heatmap_head and config.model.heatmap_velocity):
        return {}
    import jax

    from bevjax import losses
    from bevjax import model as model_lib
    from bevjax.data import common

    m = config.model
    step = jax.jit(lambda v, s, f: model_lib.frame_step(v, s, f, config=config, train=False))
    state = predict_lib.init_state(config, 1)
    vehicles = [common.CLASS_NAMES.index(n) for n in VEHICLE_CLASSES]
    pedestrian = common.CLASS_NAMES.index("pedestrian")
    from bevjax.nn.heads import MOTION_RADIUS, soft_argmax_displacement

    cell_x, cell_y = geometry.bev_cell_size(tuple(m.bev_hw), m.pc_range)
    span = 2 * MOTION_RADIUS + 1
    gt_v, pred_v, labels = [], [], []
    # per box of gt_v: the match's argmax / soft-argmax and the GT displacement (dy, dx)
    # in cells, NaN in frames without a history or a correlation volume
    match_arg, match_soft, match_gt = [], [], []
    for batch in evaluate_lib.eval_frames(config):
        outputs, state = step(variables, state, predict_lib.model_inputs(batch))
        boxes = np.asarray(batch["gt_boxes"], np.float32)[:1]
        label = np.asarray(batch["gt_labels"])[:1]
        cell, _, present = (
            np.asarray(a)[0]
            for a in losses.heatmap_box_targets(boxes, label, tuple(m.bev_hw), m.pc_range)
        )
        keep = present & np.all(np.isfinite(boxes[0, :, 7:9]), -1)
        gt_v.append(boxes[0, keep, 7:9])
        pred_v.append(np.asarray(outputs["bev_velocity"])[0, cell[keep]])
        labels.append(label[0, keep])
        gap = float(np.asarray(outputs.get("history_gap", [0.0]))[0])
        v = boxes[0, keep, 7:9]
        if "bev_motion_cost" in outputs and gap > 0:
            cost = np.asarray(outputs["bev_motion_cost"])[0, cell[keep]]  # [n, span^2]
            rows, cols = np.divmod(cost.argmax(-1), span)
            match_arg.append(np.stack([rows, cols], -1) - MOTION_RADIUS)
            match_soft.append(np.asarray(soft_argmax_displacement(cost, MOTION_RADIUS)))
            match_gt.append(np.stack([v[:, 1] * gap / cell_y, v[:, 0] * gap / cell_x], -1))
        else:
            match_arg.append(np.full(v.shape, np.nan))
            match_soft.append(np.full(v.shape, np.nan))
            match_gt.append(np.full(v.shape, np.nan))
    g, p, label = (np.concatenate(a) for a in (gt_v, pred_v, labels))
    speed = np.hypot(g[:, 0], g[:, 1])
    vehicle = np.isin(label, vehicles)
    groups = {
        "moving_vehicles": vehicle & (speed > 0.5),
        "still_vehicles": vehicle & (speed <= 0.5),
        "pedestrians": label == pedestrian,
    }
    ma, ms, mg = (np.concatenate(a) for a in (match_arg, match_soft, match_gt))
    matched = np.isfinite(mg[:, 0])
    out = {}
    for name, sel in groups.items():
        gg, pp = g[sel], p[sel]
        out[name] = {
            "n": int(sel.sum()),
            "error": float(np.hypot(*(pp - gg).T).mean()) if sel.any() else float("nan"),
            "zero_error": float(speed[sel].mean()) if sel.any() else float("nan"),
            "slope": _slope(gg, pp) if np.any(gg) else float("nan"),
            "prior_error": (
                float(np.abs(speed[sel] - np.median(speed[sel])).mean())
                if sel.any()
                else float("nan")
            ),
        }
        mine = sel & matched
        if mine.any():
            out[name].update({
                "match_n": int(mine.sum()),
                "match_error": float(np.hypot(*(ma[mine] - mg[mine]).T).mean()),
                "match_zero_error": float(np.hypot(*mg[mine].T).mean()),
                "match_slope": _slope(mg[mine], ms[mine]) if np.any(mg[mine]) else float("nan"),
            })  # fmt: skip
    return out


def run_seed(
    preset: str,
    steps: int,
    seed: int,
    out: str,
    overrides: Mapping[str, Any] | None = None,
    models: Sequence[str] = MODELS,
) -> list[dict[str, Any]]:
    """Train the models of one seed (or reuse finished runs) and evaluate the variants."""
    unknown = sorted(set(models) - set(MODELS))
    if unknown or not models:
        raise ValueError(f"models must be a non-empty subset of {MODELS}, got {list(models)}")
    configs = variant_configs(preset, steps, seed, overrides)
    rows = []
    for name, config in configs.items():
        if name not in models:
            continue
        workdir = os.path.join(out, f"seed_{seed}", name)
        loop.train_and_evaluate(config, workdir)
        variables, _ = checkpoint_lib.load_variables(os.path.join(workdir, "checkpoints"), config)
        controls = {"temporal": {}} if name == "static" else {
            "temporal": {},
            "temporal_history_zeroed": {"history": False},
            "temporal_velocity_zeroed": {"zero_velocity": True},
        }  # fmt: skip
        for variant, control in controls.items():
            frames = evaluate_lib.eval_frames(config)
            metrics, _, _ = evaluate_lib.evaluate_detections(config, variables, frames, **control)
            label = "static" if name == "static" else variant
            rows.append({"seed": seed, "variant": label, **evaluate_lib.summary(metrics)})
        fit = velocity_fit(config, variables)
        rows[-len(controls)].update({f"velocity_{k}": v for k, v in fit.items()})
        for group, stats in dense_velocity_at_centres(config, variables).items():
            rows[-len(controls)].update({f"dense_{group}_{k}": v for k, v in stats.items()})
    return rows


def summarise(runs: Sequence[Mapping[str, Any]]) -> dict[str, Any]:
    """Per variant the mean, min and max over seeds of each metric, and the two ratios
    the temporal design must win: temporal mAVE / static mAVE and temporal mAVE / its
    velocity-zeroed mAVE (per seed, then mean and spread)."""
    out: dict[str, Any] = {}
    for variant in VARIANTS:
        rows = [r for r in runs if r["variant"] == variant]
        if rows:
            out[variant] = {
                k: {
                    "mean": float(np.mean([r[k] for r in rows])),
                    "min": float(np.min([r[k] for r in rows])),
                    "max": float(np.max([r[k] for r in rows])),
                }
                for k in constants.METRIC_KEYS
            }
    by_seed = {}
    for r in runs:
        by_seed.setdefault(r["seed"], {})[r["variant"]] = r
    for ratio, (num, den) in {
        "mAVE_temporal_over_static": ("temporal", "static"),
        "mAVE_temporal_over_velocity_zeroed": ("temporal", "temporal_velocity_zeroed"),
        "mAVE_temporal_over_history_zeroed": ("temporal", "temporal_history_zeroed"),
    }.items():
        values = [
            v[num]["mAVE"] / v[den]["mAVE"] for v in by_seed.values() if num in v and den in v
        ]
        if values:
            out[ratio] = {
                "mean": float(np.mean(values)),
                "min": float(np.min(values)),
                "max": float(np.max(values)),
                "per_seed": values,
            }
    return out


def _number(value: float | None) -> float:
    """A metric as stored (a results file writes NaN as null) back as a float."""
    return float("nan") if value is None else float(value)


def markdown(record: Mapping[str, Any]) -> str:
    seeds, summary = record["seeds"], record["summary"]
    lines = [
        f"Temporal gain: {record['preset']} on the synthetic world, {record['steps']} steps per "
        f"model, seeds {seeds}; held-out scenes; mean over seeds [min, max]",
        "",
        "| variant | " + " | ".join(constants.METRIC_KEYS) + " |",
        "|---|" + "---|" * len(constants.METRIC_KEYS),
    ]
    for variant in VARIANTS:
        if variant in summary:
            cells = [
                f"{m['mean']:.3f} [{m['min']:.3f}, {m['max']:.3f}]"
                for m in (summary[variant][k] for k in constants.METRIC_KEYS)
            ]
            lines.append(f"| {variant} | " + " | ".join(cells) + " |")
    lines.append("")
    for ratio in (
        "mAVE_temporal_over_static",
        "mAVE_temporal_over_velocity_zeroed",
        "mAVE_temporal_over_history_zeroed",
    ):
        if ratio in summary:
            r = summary[ratio]
            lines.append(f"- {ratio}: {r['mean']:.3f} [{r['min']:.3f}, {r['max']:.3f}]")
    fits = [r for r in record["runs"] if "velocity_slope" in r]
    if fits:
        lines += ["", "Velocity fit (predicted on GT velocity of matched moving objects):"]
        for r in fits:
            lines.append(
                f"- seed {r['seed']} {r['variant']}: slope {r['velocity_slope']:.3f}, "
                f"R^2 {r['velocity_r2']:.3f}, {r['velocity_pairs']} pairs"
            )
    dense = [r for r in record["runs"] if "dense_moving_vehicles_error" in r]
    if dense:
        lines += [
            "",
            "Dense velocity at the GT centres (m/s; error / zero-velocity error / one-frame "
            "floor):",
        ]
        for r in dense:
            groups = ("moving_vehicles", "still_vehicles", "pedestrians")
            lines.append(
                f"- seed {r['seed']} {r['variant']}: "
                + "; ".join(
                    f"{g} {_number(r[f'dense_{g}_error']):.2f} / "
                    f"{r[f'dense_{g}_zero_error']:.2f} / "
                    f"{r.get(f'dense_{g}_prior_error', float('nan')):.2f} "
                    f"(slope {_number(r[f'dense_{g}_slope']):.2f}, n {r[f'dense_{g}_n']})"
                    for g in groups
                )
            )
        matched = [r for r in dense if "dense_moving_vehicles_match_error" in r]
        if matched:
            lines += [
                "",
                "Where the correlation volume points at the GT centres (cells; argmax "
                "displacement error / error of displacement 0, soft-argmax slope):",
            ]
        for r in matched:
            lines.append(
                f"- seed {r['seed']} {r['variant']}: "
                + "; ".join(
                    f"{g} {_number(r[f'dense_{g}_match_error']):.2f} / "
                    f"{r[f'dense_{g}_match_zero_error']:.2f} "
                    f"(slope {_number(r[f'dense_{g}_match_slope']):.2f}, "
                    f"n {r[f'dense_{g}_match_n']})"
                    for g in groups
                    if f"dense_{g}_match_n" in r
                )
            )
    motion = record.get("world_motion")
    if motion:
        lines += [
            "",
            "World motion (held-out GT): " + ", ".join(f"{k} {v:.3g}" for k, v in motion.items()),
        ]
    return "\n".join(lines) + "\n"


def probe_markdown(
    out: str,
    seeds: Sequence[int],
    steps: int,
    preset: str = "nano",
    overrides: Mapping[str, Any] | None = None,
    models: Sequence[str] = MODELS,
) -> str:
    """`dense_velocity_at_centres` of the finished models under `out` (the layout of
    `run`), as a markdown table (the match columns empty for a model without a
    correlation volume)."""
    lines = [
        "| seed | model | group | n | error (m/s) | zero-velocity error | one-frame floor "
        "| slope | match error (cells) | zero-displacement error | match slope |",
        "|---|---|---|---|---|---|---|---|---|---|---|",
    ]
    for seed in seeds:
        for name, config in variant_configs(preset, steps, seed, overrides).items():
            if name not in models:
                continue
            workdir = os.path.join(out, f"seed_{seed}", name)
            loop.check_run_config(config, workdir)
            checkpoints = os.path.join(workdir, "checkpoints")
            variables, _ = checkpoint_lib.load_variables(checkpoints, config)
            for group, r in dense_velocity_at_centres(config, variables).items():
                lines.append(
                    f"| {seed} | {name} | {group} | {r['n']} | {r['error']:.3f} | "
                    f"{r['zero_error']:.3f} | {r['prior_error']:.3f} | {r['slope']:.3f} | "
                    + " | ".join(
                        f"{r[k]:.3f}" if k in r else ""
                        for k in ("match_error", "match_zero_error", "match_slope")
                    )
                    + " |"
                )
    return "\n".join(lines) + "\n"


def run(
    seeds: Sequence[int],
    steps: int,
    out: str,
    preset: str = "nano",
    overrides: Mapping[str, Any] | None = None,
    models: Sequence[str] = MODELS,
) -> dict[str, Any]:
    """Every seed, then DIR/results.json and results.md (rewritten after each seed,
    atomically, so a partial file says which seeds it holds)."""
    os.makedirs(out, exist_ok=True)
    config = variant_configs(preset, steps, seeds[0], overrides)["temporal"]
    record: dict[str, Any] = {
        "preset": preset,
        "config": json.loads(config.to_json()),
        "steps": int(steps),
        "models": list(models),
        "seeds": [],
        "runs": [],
    }
    for seed in seeds:
        record["runs"] += run_seed(preset, steps, seed, out, overrides, models)
        record["seeds"].append(int(seed))
        if "world_motion" not in record:
            record["world_motion"] = world_motion(config)
        record["summary"] = summarise(record["runs"])
        evaluate_lib.write_atomically(
            os.path.join(out, "results.json"),
            json.dumps(evaluate_lib.to_json(record, nan_as_null=True), indent=1),
        )
        evaluate_lib.write_atomically(os.path.join(out, "results.md"), markdown(record))
    return record


def main(argv):
    if len(argv) > 1:
        raise app.UsageError(f"unexpected arguments: {argv[1:]}")
    values = flags.FLAGS
    if values.out is None:
        raise app.UsageError("--out is required")
    loop.quiet_logs()
    overrides = config_lib.parse_overrides(values.set)
    if values.probe:
        print(probe_markdown(values.out, list(range(values.seeds)), values.steps, values.preset,
                             overrides, values.models))  # fmt: skip
        return
    record = run(list(range(values.seeds)), values.steps, values.out, values.preset, overrides,
                 values.models)  # fmt: skip
    print(markdown(record))


if __name__ == "__main__":
    _define_flags()
    app.run(main)
