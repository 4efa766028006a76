"""Multi-host training: 2 processes x 2 CPU devices (jax.distributed over 127.0.0.1, gloo
collectives) train like one process with 4 devices.

The default suite runs the one-process tests of the multi-host rules (the sampler's
slices, pmap refused, the mesh check, per-process data positions, world generation by
process 0, unsharded evaluation). BEVJAX_SLOW=1 adds the real runs (about 5 minutes on 2
cores with a cold compile cache; the first alone takes ~2 min, over the default suite's
budget):
- `experiments.train` at the smoke preset (without its optional heads) for 2 steps as 2
  processes on a fresh world root (process 0 generates it, process 1 waits): both
  finish, process 0 alone logs and evaluates, the checkpoint keeps one data position
  per process;
- the losses against a one-process run of the same global batch over 4 devices: every
  process reads its slice of each global batch and every example draws dropout from its
  own key, so they agree to float32 rounding;
- a 6-step 2-process run killed after step 3 (step 2 saved) and resumed from its latest
  checkpoint (per-process data positions), against the same uninterrupted one-process
  run.
"""

import json
import os
import signal
import socket
import subprocess
import sys
import time

import numpy as np
import pytest

from bevjax import loop
from bevjax.data import loader
from experiments.configs import synthetic

REPO = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
PROCESSES, LOCAL_DEVICES, BATCH = 2, 2, 4
KILLED_STEPS = 6  # the kill-resume run's length
SLOW = os.environ.get("BEVJAX_SLOW", "0") not in ("", "0")
# The smoke model without its optional heads (fewer ops to compile: three compilations of
# the step and two of predict are this file's cost); dropout stays on.
OVERRIDES = {
    "train.batch_size": BATCH,
    "train.checkpoint_every": 2,
    "train.log_every": 1,
    "model.seg_head": False,
    "model.heatmap_head": False,
    "model.heatmap_velocity": False,
    "model.query_init": "learned",
}


def _config(root, steps):
    config = synthetic.get_config(f"smoke,steps={steps},root={root}")
    for key, value in OVERRIDES.items():
        section, name = key.split(".")
        setattr(config[section], name, value)
    return config


def _free_port():
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def _launch(root, workdir, steps):
    """The 2 processes of one multi-host run (Popen objects, output in workdir/log_P)."""
    port = _free_port()
    env = dict(os.environ)
    env["XLA_FLAGS"] = f"--xla_force_host_platform_device_count={LOCAL_DEVICES}"
    env["JAX_PLATFORMS"] = "cpu"
    env["JAX_COMPILATION_CACHE_DIR"] = os.path.join(REPO, ".jax_cache")
    os.makedirs(workdir, exist_ok=True)
    processes = []
    for index in range(PROCESSES):
        command = [
            sys.executable,
            "-m",
            "experiments.train",
            f"--config=experiments/configs/synthetic.py:smoke,steps={steps},root={root}",
            *(f"--config.{key}={value}" for key, value in OVERRIDES.items()),
            "--config.parallel.num_devices=0",
            "--config.parallel.distributed=True",
            f"--config.parallel.coordinator_address=127.0.0.1:{port}",
            f"--config.parallel.num_processes={PROCESSES}",
            f"--config.parallel.process_id={index}",
            f"--workdir={workdir}",
        ]
        log = open(os.path.join(workdir, f"log_{index}"), "w")
        processes.append(
            subprocess.Popen(command, cwd=REPO, env=env, stdout=log, stderr=subprocess.STDOUT)
        )
    return processes


def _wait(processes, workdir, timeout=600):
    deadline = time.time() + timeout
    for index, process in enumerate(processes):
        try:
            process.wait(max(1.0, deadline - time.time()))
        except subprocess.TimeoutExpired:
            for p in processes:
                p.kill()
            pytest.fail(f"multi-host run timed out:\n{_logs(workdir)}")
        assert process.returncode == 0, f"process {index} failed:\n{_logs(workdir)}"


def _logs(workdir):
    return "\n".join(
        open(os.path.join(workdir, f"log_{i}")).read()[-3000:] for i in range(PROCESSES)
    )


def _losses(workdir):
    with open(os.path.join(workdir, "metrics.jsonl")) as f:
        records = [json.loads(line) for line in f if line.strip()]
    return [(r["step"], r["loss"]) for r in records if "loss" in r]


@pytest.fixture(scope="module")
def two_process_run(tmp_path_factory):
    """(root, workdir) of a 2-step run of 2 processes on a fresh world root (process 0
    generates it while process 1 waits)."""
    base = tmp_path_factory.mktemp("multihost")
    root, workdir = str(base / "world"), str(base / "two_processes")
    _wait(_launch(root, workdir, steps=2), workdir)
    return root, workdir


@pytest.fixture(scope="module")
def one_process_losses(two_process_run, tmp_path_factory):
    """[(step, loss)] of 6 steps of one process over 4 devices, same global batch (steps 1
    and 2 do not depend on the schedule's length)."""
    root, _ = two_process_run
    config = _config(root, KILLED_STEPS)
    config.parallel.num_devices = PROCESSES * LOCAL_DEVICES
    reference = str(tmp_path_factory.mktemp("one_process"))
    loop.train_and_evaluate(config, reference)
    return _losses(reference)


@pytest.mark.skipif(not SLOW, reason="BEVJAX_SLOW=1: a 2-process run (~2 min cold on 2 cores)")
def test_two_processes_train_log_once_and_checkpoint_per_process(two_process_run):
    """The shortest multi-host run: both processes finish; process 0 alone
    writes metrics (each step once) and the evaluation; the checkpoint holds one data
    position per process."""
    _, workdir = two_process_run
    losses = _losses(workdir)
    assert [s for s, _ in losses] == [1, 2] and all(np.isfinite(v) for _, v in losses)
    with open(os.path.join(workdir, "checkpoints", "2", "data", "metadata")) as f:
        data_state = json.load(f)
    assert data_state["kind"] == "per_process" and len(data_state["value"]) == PROCESSES
    samplers = [json.loads(state["value"])["sampler"] for state in data_state["value"]]
    for index, sampler in enumerate(samplers):
        assert f"shard_index={index}, shard_count={PROCESSES}" in sampler
    assert [p for p in os.listdir(workdir) if p.startswith("eval_")] == ["eval_2.json"]


@pytest.mark.skipif(not SLOW, reason="BEVJAX_SLOW=1: against a one-process run (+2 compiles)")
def test_two_processes_train_like_one(two_process_run, one_process_losses):
    _, workdir = two_process_run
    losses = _losses(workdir)
    np.testing.assert_allclose(
        [v for _, v in losses], [v for _, v in one_process_losses[:2]], rtol=1e-5, atol=1e-6
    )


def test_process_slices_make_the_one_process_order():
    """Process p's local position i is global position (i // B) G + p B + i % B, with the
    record and its random generator of that position."""
    import grain.python as grain

    order = grain.IndexSampler(
        num_records=10,
        shard_options=grain.ShardOptions(0, 1, drop_remainder=True),
        shuffle=True,
        num_epochs=None,
        seed=3,
    )
    slices = [loader.ProcessSliceSampler(10, 3, p, 2, 2) for p in range(2)]
    for step in range(3):
        for p in range(2):
            for i in range(2):
                local, position = step * 2 + i, step * 4 + p * 2 + i
                got, want = slices[p][local], order[position]
                assert got.index == local and got.record_key == want.record_key
                assert got.rng.random() == want.rng.random()


@pytest.mark.skipif(not SLOW, reason="BEVJAX_SLOW=1: a killed and resumed 2-process run")
def test_killed_two_process_run_resumes_like_one_process(
    two_process_run, one_process_losses, tmp_path
):
    root, _ = two_process_run
    reference = one_process_losses
    workdir = str(tmp_path / "killed")
    processes = _launch(root, workdir, steps=KILLED_STEPS)
    metrics = os.path.join(workdir, "metrics.jsonl")
    checkpoint = os.path.join(workdir, "checkpoints", "2", "commit_success.txt")
    deadline = time.time() + 600
    while time.time() < deadline:  # killed once step 2 is saved and step 3 done
        if os.path.isfile(checkpoint) and os.path.isfile(metrics):
            if any(s >= 3 for s, _ in _losses(workdir)):
                break
        time.sleep(0.1)
    assert all(p.poll() is None for p in processes), "the run ended before it was killed"
    for process in processes:
        process.send_signal(signal.SIGKILL)
        process.wait()
    before = len(_losses(workdir))
    _wait(_launch(root, workdir, steps=KILLED_STEPS), workdir)
    resumed_at = _losses(workdir)[before][0]
    assert resumed_at > 1, "the restarted run began at step 1: it did not resume"
    losses = dict(_losses(workdir))  # the resumed run's records come last
    np.testing.assert_allclose(
        [losses[s] for s in range(1, KILLED_STEPS + 1)],
        [v for _, v in reference],
        rtol=1e-5,
        atol=1e-6,
    )
