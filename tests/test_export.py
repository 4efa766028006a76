"""The exported predict (`bevjax.predict.export_predict`, scripts/export_predict.py's
artifact) against the in-process `make_predict_fn`: same detections and state over a clip
with the history carried, in this process and in a process that never imports bevjax."""

import json
import os
import subprocess
import sys

import jax
import numpy as np
import pytest

from bevjax import predict
from scripts import run_exported

pytest.importorskip("flatbuffers", reason="jax.export serialization needs flatbuffers")

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))


@pytest.fixture(scope="module")
def artifact(mini_config, tmp_path_factory):
    """The mini model exported for cpu and cuda (lowering for cuda needs no GPU), loaded
    back with the example's loader, plus a 2-frame synthetic clip and the in-process
    predict's detections and states on it."""
    variables = predict.init_params(mini_config, 0)
    directory = str(tmp_path_factory.mktemp("exported"))
    manifest = predict.save_exported_predict(
        directory, mini_config, variables, 1, platforms=("cpu", "cuda")
    )
    frames = run_exported.synthetic_clip(manifest, 2, seed=1)
    predict_fn = predict.make_predict_fn(mini_config)
    state = predict.init_state(mini_config, 1)
    expected = []
    for frame in frames:
        detections, state = predict_fn(variables, state, frame)
        expected.append((jax.tree.map(np.asarray, detections), state))
    return directory, manifest, frames, expected


def _assert_detections_close(got, want):
    assert sorted(got) == sorted(want)
    np.testing.assert_array_equal(got["valid"], want["valid"])
    np.testing.assert_array_equal(got["labels"], want["labels"])
    np.testing.assert_allclose(got["scores"], want["scores"], atol=1e-5)
    np.testing.assert_allclose(got["boxes"], want["boxes"], atol=1e-5)


def test_exported_matches_in_process_predict_over_a_clip(artifact, mini_config):
    directory, manifest, frames, expected = artifact
    exported, manifest_loaded, params, state = run_exported.load_artifact(directory)
    assert manifest_loaded == json.loads(json.dumps(manifest))
    assert set(exported.platforms) == {"cpu", "cuda"}
    results, _ = run_exported.run_clip(exported, params, state, frames)
    for got, (want, _) in zip(results, expected, strict=True):
        _assert_detections_close(got, want)
    # The state is carried: frame 1 from the empty state gives other scores than frame 1
    # after frame 0 (the history reaches the output).
    alone, _ = run_exported.run_clip(exported, params, state, frames[1:])
    assert np.abs(alone[0]["scores"] - expected[1][0]["scores"]).max() > 1e-4
    # ... and the returned state is the in-process BEVState, field by field.
    _, final_state = exported.call(params, state, frames[0])
    for name, value in predict.state_to_dict(expected[0][1]).items():
        np.testing.assert_allclose(np.asarray(final_state[name]), value, atol=1e-5, err_msg=name)


def test_example_script_runs_the_artifact_without_bevjax(artifact, tmp_path):
    directory, _, frames, expected = artifact
    clip = {key: np.stack([f[key] for f in frames]) for key in frames[0]}
    np.savez(tmp_path / "clip.npz", **clip)
    out = tmp_path / "detections.npz"
    argv = ["run_exported", "--artifact", directory, "--frames", str(tmp_path / "clip.npz")]
    argv += ["--save", str(out), "--score_threshold", "0.0"]
    # Run the file itself (not `scripts.run_exported`, whose package is bevjax's repo) and
    # prove that no bevjax module came in.
    script = os.path.join(ROOT, "scripts", "run_exported.py")
    code = (
        f"import runpy, sys; sys.argv = {argv!r}; "
        f"runpy.run_path({script!r}, run_name='__main__'); "
        "leaked = [m for m in sys.modules if m.split('.')[0] in ('bevjax', 'flax')]; "
        "assert not leaked, leaked"
    )
    # The compiled artifact is the one the previous test compiled in this process: share
    # the suite's persistent compilation cache (conftest.py) so the child need not compile.
    env = dict(os.environ)
    env["JAX_COMPILATION_CACHE_DIR"] = jax.config.jax_compilation_cache_dir
    env["JAX_PERSISTENT_CACHE_MIN_COMPILE_TIME_SECS"] = "1"
    result = subprocess.run(
        [sys.executable, "-c", code],
        cwd=tmp_path,
        env=env,
        capture_output=True,
        text=True,
        timeout=120,
    )
    assert result.returncode == 0, result.stderr[-2000:]
    assert "frame 0:" in result.stdout and "frame 1:" in result.stdout
    with np.load(out) as saved:
        for t, (want, _) in enumerate(expected):
            _assert_detections_close({k: saved[k][t] for k in saved.files}, want)


def test_example_rejects_a_frame_of_the_wrong_shape(artifact):
    _, manifest, frames, _ = artifact
    frame = dict(frames[0], images=frames[0]["images"][:, :3])
    with pytest.raises(ValueError, match=r"frame\['images'\] must be \[1, 6, 32, 56, 3\]"):
        run_exported.check_frame(frame, manifest)
    with pytest.raises(KeyError, match="frame lacks 'can_bus'"):
        run_exported.check_frame({k: v for k, v in frames[0].items() if k != "can_bus"}, manifest)
