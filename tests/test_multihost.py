"""Multi-host training: 2 processes x 2 CPU devices (jax.distributed over 127.0.0.1, gloo
collectives) train like one process with 4 devices.

The default test runs `experiments.train` at the smoke preset (without its optional heads)
for 2 steps as 2 processes on a fresh world root (process 0 generates it, process 1
waits): both finish, process 0 alone logs and evaluates, the checkpoint keeps one data
position per process. BEVJAX_SLOW=1 adds (about 3 more minutes of CPU):
- the losses against a one-process run of the same global batch over 4 devices: every
  process reads its slice of each global batch and every example draws dropout from its
  own key, so they agree to float32 rounding;
- a 4-step 2-process run killed after step 3 and resumed from its step-2 checkpoint
  (per-process data positions), against the same uninterrupted one-process run.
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
    """[(step, loss)] of 4 steps of one process over 4 devices, same global batch (steps 1
    and 2 do not depend on the schedule's length)."""
    root, _ = two_process_run
    config = _config(root, 4)
    config.parallel.num_devices = PROCESSES * LOCAL_DEVICES
    reference = str(tmp_path_factory.mktemp("one_process"))
    loop.train_and_evaluate(config, reference)
    return _losses(reference)


def test_two_processes_train_log_once_and_checkpoint_per_process(two_process_run):
    """The default suite's one multi-host run: both processes finish; process 0 alone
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
    processes = _launch(root, workdir, steps=4)
    metrics = os.path.join(workdir, "metrics.jsonl")
    deadline = time.time() + 600
    while time.time() < deadline:
        if os.path.isfile(metrics) and any(s == 3 for s, _ in _losses(workdir)):
            break
        time.sleep(0.2)
    for process in processes:
        process.send_signal(signal.SIGKILL)
        process.wait()
    assert os.path.isdir(os.path.join(workdir, "checkpoints", "2"))
    _wait(_launch(root, workdir, steps=4), workdir)
    losses = dict(_losses(workdir))  # the resumed run's steps 3 and 4 overwrite
    np.testing.assert_allclose(
        [losses[s] for s in (1, 2, 3, 4)], [v for _, v in reference], rtol=1e-5, atol=1e-6
    )


# -------------------------------------------------- multi-process rules, one process
class _Pretend:
    """jax.process_index / process_count of process `index` of `count` (monkeypatched)."""

    def __init__(self, monkeypatch, index, count):
        import jax

        monkeypatch.setattr(jax, "process_index", lambda *a: index)
        monkeypatch.setattr(jax, "process_count", lambda *a: count)


def test_pmap_is_refused_under_multi_process(monkeypatch):
    from bevjax import train

    config = _config("/nonexistent", 2)
    config.parallel.mode = "pmap"
    _Pretend(monkeypatch, 0, 2)
    with pytest.raises(ValueError, match="multi-process runs use mode 'jit'"):
        train.maybe_initialize_distributed(config)


def test_a_mesh_that_is_not_process_contiguous_is_refused():
    from types import SimpleNamespace

    from bevjax import train

    def mesh(processes):
        devices = [SimpleNamespace(process_index=p) for p in processes]
        return SimpleNamespace(devices=np.array(devices, dtype=object))

    train.check_process_contiguous(mesh([0, 0, 1, 1]))
    for bad in ([0, 1, 0, 1], [1, 1, 0, 0]):
        with pytest.raises(ValueError, match="not process-contiguous"):
            train.check_process_contiguous(mesh(bad))


def test_data_positions_of_another_process_count_are_refused(monkeypatch):
    from bevjax import checkpoint

    saved = {"kind": "per_process", "value": [{"kind": "str", "value": f"p{i}"} for i in (0, 1)]}
    _Pretend(monkeypatch, 1, 2)
    assert checkpoint._data_state_of_this_process(saved, "ckpt") == "p1"
    with pytest.raises(checkpoint.CheckpointError, match="saved by one process"):
        checkpoint._data_state_of_this_process({"kind": "str", "value": "x"}, "ckpt")
    _Pretend(monkeypatch, 0, 1)
    with pytest.raises(checkpoint.CheckpointError, match="saved by 2 processes, this run has 1"):
        checkpoint._data_state_of_this_process(saved, "ckpt")
    assert checkpoint._data_state_of_this_process({"kind": "str", "value": "x"}, "ckpt") == "x"


def test_the_synthetic_world_is_generated_by_process_0_only(monkeypatch):
    from bevjax import data
    from bevjax import train as train_lib

    calls = []
    monkeypatch.setattr(data, "make_source", lambda config, split: calls.append("source"))
    monkeypatch.setattr(train_lib, "wait_for_all_processes", lambda name: calls.append(name))
    config = _config("/nonexistent", 2)
    for index, expected in (
        (0, ["source", "synthetic_world", "source"]),
        (1, ["synthetic_world", "source"]),
    ):
        calls.clear()
        _Pretend(monkeypatch, index, 2)
        loop.make_source_once(config, "train")
        assert calls == expected, index


def test_evaluation_frames_are_not_sharded_by_process(monkeypatch, small_synthetic_dataset):
    """Process 1 of 2 streams every held-out frame (it used to get half the scenes, whose
    results nobody gathered); explicit shards still split."""
    from bevjax.data.nuscenes import NuScenesSource
    from bevjax.data.synthetic import SYNTHETIC_VERSION

    source = NuScenesSource(small_synthetic_dataset, SYNTHETIC_VERSION)
    config = synthetic.get_config("smoke")
    config.data.image_hw = config.data.resize_hw = None

    def frames(**shards):
        batches = loader.make_eval_iterator(config, source, batch_size=1, **shards)
        return sorted(int(b["frame_index"][0]) for b in batches if b["valid"][0])

    _Pretend(monkeypatch, 1, 2)
    assert frames() == list(range(len(source)))
    half = frames(shard_index=1, shard_count=2)
    assert 0 < len(half) < len(source)
