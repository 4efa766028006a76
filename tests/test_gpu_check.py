"""scripts/gpu_check.py --smoke: the GPU readiness program runs every section end to end
on a CPU at tiny shapes and writes a row per measurement (the numbers are not checked:
benchmarks print, they do not assert)."""

import json
import os
import subprocess
import sys

import jax
import numpy as np

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))


def test_gpu_check_smoke_runs_every_section(tmp_path):
    out = tmp_path / "gpu_check.json"
    command = [sys.executable, "-m", "scripts.gpu_check", "--smoke", "--reps=1"]
    command += [f"--json_out={out}", f"--compilation_cache={jax.config.jax_compilation_cache_dir}"]
    env = dict(os.environ, JAX_PLATFORMS="cpu", PYTHONPATH=ROOT)
    result = subprocess.run(command, cwd=ROOT, env=env, capture_output=True, text=True, timeout=600)
    assert result.returncode == 0, (result.stdout + result.stderr)[-3000:]
    report = json.loads(out.read_text())
    assert report["failed"] == []
    sections = [row["section"] for row in report["rows"]]
    assert sections == ["ops", "ops", "encoder", "encoder", "model", "train"], sections
    for row in report["rows"]:
        times = [
            row[k] for k in ("fwd_ms", "fwd_bwd_ms", "ms", "ms_per_frame", "step_s") if k in row
        ]
        assert times and all(np.isfinite(t) and t > 0 for t in times), row
    assert "paper V100 ~1.7 FPS" in result.stdout
