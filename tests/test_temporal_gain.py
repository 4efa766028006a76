"""experiments/temporal_gain.py end to end on the smoke world (2 steps per model): the
results file has the committed shape, and the controls behave as controls."""

import json
import os

import pytest

from bevjax import config as config_lib
from experiments import temporal_gain


@pytest.fixture(scope="module")
def result(tmp_path_factory):
    root = str(tmp_path_factory.mktemp("smoke_world"))
    out = str(tmp_path_factory.mktemp("temporal_gain"))
    record = temporal_gain.run([0], 2, out, preset="smoke", overrides={"data.root": root})
    return out, record


def test_results_file_has_every_variant_of_every_seed(result):
    out, record = result
    with open(os.path.join(out, "results.json")) as f:
        stored = json.load(f)
    assert stored["steps"] == 2 and stored["seeds"] == [0]
    assert stored["config"]["model"]["temporal"] is True
    variants = sorted(r["variant"] for r in stored["runs"])
    assert variants == sorted(temporal_gain.VARIANTS)
    for run in stored["runs"]:
        assert {"seed", "variant", "NDS", "mAP", "mAVE"} <= set(run)
    assert "mAVE_temporal_over_static" in stored["summary"]
    fitted = {r["variant"] for r in stored["runs"] if "velocity_pairs" in r}
    assert fitted == {"temporal", "static"}  # one fit per trained model
    assert stored["world_motion"]["boxes"] > 0
    assert "| temporal_history_zeroed |" in open(os.path.join(out, "results.md")).read()


def test_zeroed_velocities_change_only_the_velocity_error(result):
    """Velocities take no part in matching: zeroing them keeps mAP and the translation,
    scale and orientation errors (the attribute error may move: moving / parked is read
    from the predicted speed)."""
    _, record = result
    runs = {r["variant"]: r for r in record["runs"]}
    temporal, zeroed = runs["temporal"], runs["temporal_velocity_zeroed"]
    for key in ("mAP", "mATE", "mASE", "mAOE"):
        assert zeroed[key] == pytest.approx(temporal[key], abs=1e-12), key


def test_static_model_is_built_without_history():
    configs = temporal_gain.variant_configs("smoke", 3, seed=5)
    assert configs["static"].model.temporal is False
    assert configs["static"].train.clip_length == 1
    assert configs["temporal"].model.temporal and configs["temporal"].train.clip_length == 2
    assert configs["static"].seed == configs["temporal"].seed == 5


def test_history_switches_stay_off_in_the_static_model():
    """Overrides reach both models, but the switches that read the history only the
    temporal one; the static model keeps the rest (its own dense velocity branch), and
    both configs validate."""
    overrides = {
        "model.heatmap_velocity": True,
        "model.velocity_from_history": True,
        "model.velocity_correlation": True,
        "model.motion_match_source": "heatmap",
        "model.velocity_line_match": True,
        "model.velocity_line_gate_mps": 0.5,
    }
    configs = temporal_gain.variant_configs("smoke", 3, seed=0, overrides=overrides)
    static, temporal = configs["static"].model, configs["temporal"].model
    assert temporal.velocity_from_history and temporal.velocity_correlation
    assert not static.velocity_from_history and not static.velocity_correlation
    assert temporal.velocity_line_gate_mps == 0.5 and static.velocity_line_gate_mps == 0.0
    assert temporal.motion_match_source == "heatmap" and static.motion_match_source == "bev"
    assert static.heatmap_velocity and temporal.heatmap_velocity
    for config in configs.values():
        config_lib.validate(config)


@pytest.mark.parametrize("history_frames", [None, 0, 1, 2])
def test_history_frames_rebuilds_each_state_from_the_frames_before_it(result, history_frames):
    """`evaluate_detections(history_frames=k)` hands the model, for frame j, the state of
    frames j-k .. j-1 fed in order from an empty state (k=None: every earlier frame).
    A stand-in predict function writes the frames its state saw into its boxes."""
    import numpy as np

    from bevjax import evaluate as evaluate_lib

    _, record = result
    config = temporal_gain.variant_configs(
        "smoke", 2, seed=0, overrides={"data.root": record["config"]["data"]["root"]}
    )["temporal"]
    slots = 8

    def predict_fn(variables, state, inputs):
        seen = state if isinstance(state, tuple) else ()  # the real empty state
        boxes = np.full((1, slots, 9), -1.0, np.float32)
        boxes[0, : len(seen[-slots:]), 0] = seen[-slots:]
        detections = {
            "boxes": boxes,
            "scores": np.zeros((1, slots), np.float32),
            "labels": np.zeros((1, slots), np.int32),
            "valid": np.zeros((1, slots), bool),
        }
        return detections, seen + (float(np.asarray(inputs["timestamp"])[0]),)

    frames = list(evaluate_lib.eval_frames(config))
    _, _, kept = evaluate_lib.evaluate_detections(
        config, {}, frames, predict_fn, keep_frames=len(frames), history_frames=history_frames
    )
    times = [float(np.float32(np.asarray(f["timestamp"])[0])) for f in frames]
    assert len(kept) == len(frames) >= 3
    for j, (_, detections) in enumerate(kept):
        start = 0 if history_frames is None else max(j - history_frames, 0)
        expected = times[start:j][-slots:]
        got = detections["boxes"][:, 0]
        np.testing.assert_array_equal(got[: len(expected)], np.float32(expected))
        assert np.all(got[len(expected) :] == -1.0)


def _probe_with_zeroed(result, layer: str) -> dict:
    """`dense_velocity_at_centres` of the smoke run's temporal model with the heatmap
    head's `layer` (its kernel and bias) set to zero."""
    import jax
    import jax.numpy as jnp

    from bevjax import checkpoint as checkpoint_lib

    out, record = result
    root = record["config"]["data"]["root"]
    config = temporal_gain.variant_configs("smoke", 2, seed=0, overrides={"data.root": root})[
        "temporal"
    ]
    variables, _ = checkpoint_lib.load_variables(
        os.path.join(out, "seed_0", "temporal", "checkpoints"), config
    )
    params = jax.tree.map(jnp.asarray, variables["params"])
    params["heatmap"][layer] = jax.tree.map(jnp.zeros_like, params["heatmap"][layer])
    return temporal_gain.dense_velocity_at_centres(config, {**variables, "params": params})


def test_dense_velocity_probe_rows_and_a_zero_velocity_model(result):
    """Both trained models carry the dense-velocity probe; with the velocity branch's last
    layer zeroed, its error is exactly the zero-velocity error (the GT speed) and its
    slope 0, and its one-frame floor is at most the zero-velocity error; the --probe
    table reads the finished runs."""
    out, record = result
    for run in record["runs"]:
        if run["variant"] in ("temporal", "static"):
            assert run["dense_moving_vehicles_n"] + run["dense_still_vehicles_n"] > 0
    probe = _probe_with_zeroed(result, "velocity")
    root = record["config"]["data"]["root"]
    for group in probe.values():
        if group["n"]:
            assert group["error"] == pytest.approx(group["zero_error"], rel=1e-6)
            assert group["slope"] == 0.0 or group["zero_error"] == 0.0
            # The median speed minimises the mean absolute speed error: never above zero's.
            assert 0.0 <= group["prior_error"] <= group["zero_error"] + 1e-9
    table = temporal_gain.probe_markdown(out, [0], 2, "smoke", {"data.root": root})
    assert "| 0 | temporal | moving_vehicles |" in table and "| 0 | static |" in table


def test_match_probe_of_a_blank_correlation_by_hand(result):
    """With the correlation's key projection zeroed every cost is 0: the soft-argmax
    displacement is 0 (match slope 0), the argmax is channel 0, i.e. (-3, -3) cells, so
    still vehicles (GT displacement 0) are 3 sqrt(2) cells off, and their
    zero-displacement error is 0."""
    probe = _probe_with_zeroed(result, "motion_key")
    groups = [g for g in probe.values() if g.get("match_n")]
    assert groups, "the smoke world's held-out frames have objects with a history"
    for group in groups:
        assert abs(group["match_slope"]) < 1e-6 or group["match_zero_error"] == 0.0
    still = probe["still_vehicles"]
    if still.get("match_n"):
        assert still["match_zero_error"] == 0.0
        assert still["match_error"] == pytest.approx(3 * 2**0.5, rel=1e-6)


def test_one_model_alone_reuses_its_run_and_has_only_its_controls(result):
    """--models temporal: the finished temporal run is evaluated again (not retrained),
    with its two controls and no static row; an unknown model name is refused."""
    out, record = result
    root = record["config"]["data"]["root"]
    rows = temporal_gain.run_seed("smoke", 2, 0, out, {"data.root": root}, models=["temporal"])
    assert sorted(r["variant"] for r in rows) == sorted(
        ["temporal", "temporal_history_zeroed", "temporal_velocity_zeroed"]
    )
    first = {r["variant"]: r["NDS"] for r in record["runs"]}
    assert all(r["NDS"] == pytest.approx(first[r["variant"]]) for r in rows)
    with pytest.raises(ValueError, match="subset of"):
        temporal_gain.run_seed("smoke", 2, 0, out, {"data.root": root}, models=["dynamic"])
