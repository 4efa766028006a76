"""experiments/train.py end to end on a tiny synthetic world: a smoke run with resume, a
non-finite stop that leaves the last good checkpoint intact, and a run killed with
SIGKILL that resumes with the same losses as an uninterrupted one.

Every run here uses the `smoke` preset of experiments/configs/synthetic.py (a shrunk
nano) so that the compiled step is shared (persistent compilation cache) by the runs.
"""

import glob
import json
import os
import signal
import subprocess
import sys
import time

import numpy as np
import pytest

from bevjax import checkpoint as checkpoint_lib
from bevjax import evaluate as evaluate_lib
from bevjax import loop
from bevjax import train as train_lib
from experiments.configs import synthetic

REPO = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
CACHE = os.path.join(REPO, ".jax_cache")


def _read_metrics(workdir):
    with open(os.path.join(workdir, "metrics.jsonl")) as f:
        return [json.loads(line) for line in f if line.strip()]


def _losses(records):
    return {r["step"]: r["loss"] for r in records if "loss" in r}


@pytest.fixture(scope="module")
def data_root(tmp_path_factory):
    """The smoke world (3 scenes x 5 keyframes, 96x54 images), generated once."""
    root = str(tmp_path_factory.mktemp("synthetic_smoke"))
    from bevjax import data

    data.make_source(smoke_config(root), "train")
    return root


def smoke_config(root, steps=6):
    config = synthetic.get_config(f"smoke,steps={steps},root={root}")
    config.train.checkpoint_every = 2
    config.train.log_every = 1
    return config


@pytest.fixture(scope="module")
def uninterrupted(data_root, tmp_path_factory):
    """A 6-step run in this process: the reference losses."""
    workdir = str(tmp_path_factory.mktemp("uninterrupted"))
    result = loop.train_and_evaluate(smoke_config(data_root), workdir)
    return workdir, result


def test_smoke_run_writes_metrics_checkpoints_and_eval(uninterrupted):
    workdir, result = uninterrupted
    records = _read_metrics(workdir)
    losses = _losses(records)
    assert sorted(losses) == [1, 2, 3, 4, 5, 6]
    assert all(np.isfinite(v) for v in losses.values())
    assert all({"step", "loss", "lr", "clips_per_s"} <= set(r) for r in records if "loss" in r)
    assert result["step"] == 6 and 0.0 <= result["eval"]["NDS"] <= 1.0
    assert 0.0 <= result["eval"]["IoU_road"] <= 1.0  # the smoke preset has the seg head
    assert all(np.isfinite(r["loss_seg"]) for r in records if "loss" in r)
    assert os.path.isfile(os.path.join(workdir, "eval_6.json"))
    assert os.path.isfile(os.path.join(workdir, "results_6.json"))
    steps = checkpoint_lib.Checkpointer(os.path.join(workdir, "checkpoints")).all_steps()
    assert steps == [2, 4, 6]


def test_checkpoint_evaluation_reproduces_the_final_eval(data_root, uninterrupted):
    """experiments/evaluate.py --checkpoint restores the last checkpoint and re-streams the
    held-out frames: the same metrics as the evaluation written at the end of training."""

    workdir, result = uninterrupted
    metrics, extra = evaluate_lib.evaluate_checkpoint(
        os.path.join(workdir, "checkpoints"), smoke_config(data_root), "val"
    )
    assert extra["checkpoint_step"] == 6
    for key in ("NDS", "mAP", "mATE", "mASE", "mAOE", "mAVE", "mAAE"):
        np.testing.assert_allclose(metrics[key], result["eval"][key], rtol=1e-6, err_msg=key)


def test_a_variables_checkpoint_evaluates_like_its_training_checkpoint(
    data_root, uninterrupted, tmp_path
):
    """What scripts/import_checkpoint.py writes (a variables checkpoint) is read by
    experiments/evaluate.py --checkpoint like a training checkpoint directory."""

    workdir, result = uninterrupted
    config = smoke_config(data_root)
    variables, _ = checkpoint_lib.load_variables(os.path.join(workdir, "checkpoints"), config)
    exported = checkpoint_lib.save_variables(str(tmp_path / "exported"), variables, config)
    metrics, extra = evaluate_lib.evaluate_checkpoint(exported, config, "val")
    assert extra["checkpoint_step"] is None
    for key in ("NDS", "mAP", "mATE", "mAVE"):
        np.testing.assert_allclose(metrics[key], result["eval"][key], rtol=1e-6, err_msg=key)


def test_blank_images_reach_the_model(data_root, uninterrupted):
    """--blank_images: grey cameras, all else as loaded, and the detections change (the
    smoke model reads its images)."""

    frames = [{"images": np.arange(24, dtype=np.uint8).reshape(2, 2, 2, 3), "scene_id": 3}]
    (blank,) = list(evaluate_lib.blank_images(frames))
    assert blank["images"].dtype == np.uint8 and np.all(blank["images"] == 128)
    assert blank["scene_id"] == 3 and frames[0]["images"][0, 0, 0, 1] == 1  # input untouched

    workdir, _ = uninterrupted
    config = smoke_config(data_root)
    checkpoint = os.path.join(workdir, "checkpoints")
    _, real = evaluate_lib.evaluate_checkpoint(checkpoint, config, "val")
    _, grey = evaluate_lib.evaluate_checkpoint(checkpoint, config, "val", blank=True)
    assert grey["blank_images"] and not real["blank_images"]
    token = sorted(real["results"])[0]
    scores = [d["detection_score"] for d in real["results"][token]]
    grey_scores = [d["detection_score"] for d in grey["results"][token]]
    assert not np.allclose(scores, grey_scores)


class _Crash(Exception):
    pass


class _CrashAfter:
    """A train iterator that raises (the process "crashes") when asked for batch n + 1."""

    def __init__(self, iterator, batches):
        self.iterator, self.batches, self.count = iterator, batches, 0

    def __next__(self):
        if self.count == self.batches:
            raise _Crash
        self.count += 1
        return next(self.iterator)

    def get_state(self):
        return self.iterator.get_state()

    def set_state(self, state):
        self.iterator.set_state(state)


def test_crash_and_rerun_in_process_continues_exactly(data_root, uninterrupted, tmp_path):
    """A run that dies after 5 steps resumes from its step-4 checkpoint; steps 5 and 6
    then match the uninterrupted run, and the data order carries on."""
    config = smoke_config(data_root)
    workdir = str(tmp_path / "crashed")
    iterator = _CrashAfter(loop.make_train_iterator(config), batches=5)
    with pytest.raises(_Crash):
        loop.train_and_evaluate(config, workdir, train_iterator=iterator)
    checkpoints = os.path.join(workdir, "checkpoints")
    assert checkpoint_lib.Checkpointer(checkpoints).all_steps() == [2, 4]
    loop.train_and_evaluate(smoke_config(data_root), workdir)
    records = _read_metrics(workdir)
    reference = _losses(_read_metrics(uninterrupted[0]))
    steps = [r["step"] for r in records if "loss" in r]
    assert steps == [1, 2, 3, 4, 5, 5, 6]  # step 5 done again after the restore from 4
    losses = _losses(records)
    for step in (5, 6):
        np.testing.assert_allclose(losses[step], reference[step], rtol=1e-6)


class _PoisonAfter:
    """A train iterator whose batches turn non-finite after `good` batches."""

    def __init__(self, iterator, good):
        self.iterator, self.good, self.count = iterator, good, 0

    def __next__(self):
        batch = dict(next(self.iterator))
        self.count += 1
        if self.count > self.good:
            batch["can_bus"] = np.full_like(batch["can_bus"], np.nan)
        return batch

    def get_state(self):
        return self.iterator.get_state()

    def set_state(self, state):
        self.iterator.set_state(state)


def test_nonfinite_stop_keeps_last_good_checkpoint(data_root, tmp_path):
    config = smoke_config(data_root)
    config.train.max_nonfinite_in_a_row = 2
    workdir = str(tmp_path / "nonfinite")
    iterator = _PoisonAfter(loop.make_train_iterator(config), good=2)
    with pytest.raises(train_lib.NonFiniteError, match="2 non-finite updates in a row"):
        loop.train_and_evaluate(config, workdir, train_iterator=iterator)
    checkpoints = os.path.join(workdir, "checkpoints")
    assert checkpoint_lib.Checkpointer(checkpoints).all_steps() == [2]
    variables, step = checkpoint_lib.load_variables(checkpoints, config)
    assert step == 2
    import jax

    assert all(np.all(np.isfinite(x)) for x in jax.tree.leaves(variables))


def _train_command(root, workdir):
    return [
        sys.executable, "-m", "experiments.train",
        "--config", f"experiments/configs/synthetic.py:smoke,steps=6,root={root}",
        "--config.train.checkpoint_every=2", "--config.train.log_every=1",
        "--workdir", workdir,
    ]  # fmt: skip


def test_sigkill_then_restart_resumes_with_same_losses(data_root, uninterrupted, tmp_path):
    """SIGKILL mid-run; a half-written later checkpoint is planted as a killed save
    leaves it; the restart restores the latest complete one and reproduces the
    uninterrupted losses from there on."""
    workdir = str(tmp_path / "killed")
    env = dict(os.environ, JAX_COMPILATION_CACHE_DIR=CACHE, JAX_PLATFORMS="cpu")
    env["PYTHONPATH"] = os.pathsep.join([REPO, env.get("PYTHONPATH", "")])
    process = subprocess.Popen(
        _train_command(data_root, workdir), cwd=REPO, env=env,
        stdout=subprocess.DEVNULL, stderr=subprocess.PIPE,
    )  # fmt: skip
    metrics_path = os.path.join(workdir, "metrics.jsonl")
    deadline = time.time() + 240
    try:
        # Kill once the step-2 checkpoint is complete (orbax renamed its temporary
        # directory) and training went on past it, wherever the later save then is.
        first_checkpoint = os.path.join(workdir, "checkpoints", "2")
        while time.time() < deadline and process.poll() is None:
            if os.path.isdir(first_checkpoint) and os.path.exists(metrics_path):
                if max(_losses(_read_metrics(workdir)), default=0) >= 3:
                    break
            time.sleep(0.02)
        assert process.poll() is None, f"training ended early: {process.stderr.read()[-2000:]}"
        process.send_signal(signal.SIGKILL)
    finally:
        process.wait()
        process.stderr.close()
    assert process.returncode == -signal.SIGKILL
    killed_records = len(_read_metrics(workdir))
    checkpoints = os.path.join(workdir, "checkpoints")
    complete = checkpoint_lib.Checkpointer(checkpoints).all_steps()
    assert complete and max(complete) < 6
    # What a save killed half-way leaves: orbax's temporary directory, never renamed.
    partial = os.path.join(checkpoints, f"{max(complete) + 2}.orbax-checkpoint-tmp-99")
    os.makedirs(os.path.join(partial, "state"))
    with open(os.path.join(partial, "state", "garbage"), "wb") as f:
        f.write(b"\0" * 64)

    out = subprocess.run(
        _train_command(data_root, workdir), cwd=REPO, env=env, capture_output=True, text=True
    )
    assert out.returncode == 0, out.stderr[-3000:]
    resumed = _losses(_read_metrics(workdir)[killed_records:])
    reference = _losses(_read_metrics(uninterrupted[0]))
    assert min(resumed) == max(complete) + 1  # restored from the last complete checkpoint
    assert sorted(resumed) == list(range(max(complete) + 1, 7))
    for step, loss in resumed.items():
        np.testing.assert_allclose(loss, reference[step], rtol=1e-6, err_msg=f"step {step}")
    assert not os.path.exists(partial)


def test_seg_training_asks_for_a_source_with_masks():
    """Only the synthetic world has BEV masks: training the seg head elsewhere stops at
    once with the reason (evaluation and predict work anywhere)."""
    config = synthetic.get_config("smoke")
    assert config.model.seg_head
    for source in ("nuscenes", "mcap"):
        config.data.source, config.data.root = source, "/nonexistent"
        with pytest.raises(ValueError, match="seg_head"):
            loop.make_train_iterator(config)


def test_extrinsics_noise_evaluation_is_seeded_and_changes_detections(data_root, uninterrupted):
    """--extrinsics_noise: the same seed gives the same detections, noise changes them."""

    workdir, _ = uninterrupted
    config = smoke_config(data_root)
    checkpoint = os.path.join(workdir, "checkpoints")
    _, clean = evaluate_lib.evaluate_checkpoint(checkpoint, config, "val")
    _, noisy = evaluate_lib.evaluate_checkpoint(checkpoint, config, "val", noise_level=4.0)
    _, again = evaluate_lib.evaluate_checkpoint(checkpoint, config, "val", noise_level=4.0)
    assert noisy["extrinsics_noise"] == {"level": 4.0, "seed": 0}
    token = sorted(clean["results"])[0]
    boxes = [d["translation"] for d in clean["results"][token]]
    noisy_boxes = [d["translation"] for d in noisy["results"][token]]
    assert not np.allclose(boxes, noisy_boxes)
    assert noisy["results"] == again["results"]


def test_a_random_resnet_is_refused_before_any_data_work(tmp_path):
    from experiments.configs import bevformer

    config = bevformer.get_config("tiny,local")
    config.data.root = str(tmp_path / "no_dataset_here")
    with pytest.raises(ValueError, match="import_checkpoint.py"):
        loop.train_and_evaluate(config, str(tmp_path / "run"))
    config.train.allow_random_backbone = True
    loop.check_backbone_init(config, None)  # allowed (with a warning)
    config.model.backbone, config.train.allow_random_backbone = "vovnet99", False
    with pytest.raises(ValueError, match="V2-99"):
        loop.check_backbone_init(config, None)


def test_init_from_starts_from_the_given_variables(data_root, uninterrupted, tmp_path):
    """A run with --init_from starts from the given variables (an imported-style
    variables checkpoint), not from the seed's initialisation: an Adam step moves a
    parameter by about the learning rate at most, so after the smoke run's steps the
    saved model is within 1.5 x steps x lr of the given variables, which sit 0.05 from
    the fresh ones. The config is the smoke run's own, so its compiled step is reused."""
    import jax

    from bevjax import predict

    config = smoke_config(data_root)
    fresh = predict.init_params(config, jax.random.split(jax.random.key(config.seed))[0])
    given = jax.tree.map(lambda x: np.asarray(x) + 0.05, fresh)
    source = checkpoint_lib.save_variables(str(tmp_path / "given"), given, config)
    workdir = str(tmp_path / "run")
    loop.train_and_evaluate(config, workdir, init_from=source)
    trained, step = checkpoint_lib.load_variables(os.path.join(workdir, "checkpoints"), config)
    assert step == 6
    moved = jax.tree.map(lambda a, b: float(np.abs(np.asarray(a) - b).max()), trained, given)
    bound = 1.5 * config.train.steps * config.train.learning_rate
    assert bound < 0.02 and max(jax.tree.leaves(moved)) < bound
    del uninterrupted  # requested only so that its run has compiled (and cached) the step


def test_predict_mcap_writes_a_complete_log_and_never_overwrites_its_input(
    data_root, uninterrupted, tmp_path
):
    """scripts/predict_mcap.py's work (`bevjax.predict.predict_mcap`) on the smoke
    checkpoint: every keyframe is written, no partial file stays behind, and an output
    path that is the input is refused with the input left byte for byte as it was."""
    from bevjax import predict as predict_lib
    from bevjax.data.mcap_io import McapSource

    workdir, _ = uninterrupted
    config = smoke_config(data_root)
    variables, _ = checkpoint_lib.load_variables(os.path.join(workdir, "checkpoints"), config)
    log = sorted(glob.glob(os.path.join(data_root, "mcap", "*.mcap")))[0]
    before = open(log, "rb").read()
    with pytest.raises(ValueError, match="is the input log"):
        predict_lib.predict_mcap(config, variables, log, log)
    assert open(log, "rb").read() == before

    out = str(tmp_path / "detections.mcap")
    result = predict_lib.predict_mcap(config, variables, log, out, score_threshold=0.0)
    assert result["frames"] == len(McapSource(log)) and result["boxes"] > 0
    assert os.path.exists(out) and not os.path.exists(out + ".partial")


def test_a_run_is_not_resumed_under_another_config(data_root, uninterrupted):
    """The workdir records its config: rerunning it with other steps (which also moves the
    cosine schedule) would report the old model under the new number, and is refused
    before anything is written; logging and layout keys may change."""
    workdir, _ = uninterrupted
    stored = open(os.path.join(workdir, "config.json")).read()
    with pytest.raises(ValueError, match=r"train\.steps=6 \(now 4\)"):
        loop.train_and_evaluate(smoke_config(data_root, steps=4), workdir)
    assert open(os.path.join(workdir, "config.json")).read() == stored
    relaxed = smoke_config(data_root)
    relaxed.train.log_every, relaxed.data.num_workers = 3, 1
    relaxed.model.switch_added_later = False  # a field the record lacks, left off
    loop.check_run_config(relaxed, workdir)  # passes
    relaxed.model.switch_added_later = True
    with pytest.raises(ValueError, match=r"model\.switch_added_later=None \(now True\)"):
        loop.check_run_config(relaxed, workdir)
