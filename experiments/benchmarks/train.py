"""Peak host memory of one train step vs clip length (history frames are forward-only).

  python -m experiments.benchmarks.train [--train_clip_lengths=1,2,3,4]

Each clip length runs in its own process (a fresh heap, its own compilation): the
process compiles the nano train step on one CPU device ahead of time, then runs it
once. Printed per clip length:
- XLA's own plan of the compiled step (`memory_analysis()`): temporary buffers (the
  step's working set: activations kept for the backward, gradients, scratch), and
  arguments + outputs (the train state is donated, so outputs alias it);
- measured resident set size (psutil, sampled every millisecond in a thread during
  the step): its peak above the RSS right before the step (the memory the step itself
  allocates on a fresh heap), and the peak of the whole process.
The growth column is relative to clip length 1; the design target is < 30 % at 4.
"""

from __future__ import annotations

import json
import os
import subprocess
import sys
import threading
import time

from absl import app, flags

_CLIP_LENGTHS = flags.DEFINE_string(
    "train_clip_lengths", "1,2,3,4", "Comma-separated clip lengths to measure."
)
_PRESET = flags.DEFINE_string("train_preset", "nano", "bevjax.config preset.")
_BATCH = flags.DEFINE_integer("train_batch_size", 1, "Clips per step.")


def _synthetic_clip(config, clip_length: int, batch: int) -> dict:
    """A clip batch in the frame contract on the nuScenes-like rig (random pixels)."""
    import numpy as np

    from bevjax import poses

    rng = np.random.default_rng(0)
    height, width = config.model.image_hw
    rig = poses.nuscenes_like_rig(width / 1600)
    max_gt = 32
    bev2global = np.broadcast_to(np.eye(4), (batch, clip_length, 4, 4)).copy()
    bev2global[..., 0, 3] = np.arange(clip_length)[None, :] * 2.0
    boxes = np.zeros((batch, clip_length, max_gt, 9), np.float32)
    boxes[..., 0:2] = rng.uniform(-40, 40, (batch, clip_length, max_gt, 2))
    boxes[..., 3:6] = rng.uniform(0.5, 4, (batch, clip_length, max_gt, 3))
    return {
        "images": rng.integers(0, 255, (batch, clip_length, 6, height, width, 3), dtype=np.uint8),
        "lidar2img": np.broadcast_to(rig["ego2img"], (batch, clip_length, 6, 4, 4)).astype(
            np.float32
        ),
        "bev2global": bev2global.astype(np.float32),
        "can_bus": np.zeros((batch, clip_length, 18), np.float32),
        "timestamp": np.broadcast_to(np.arange(clip_length) * 0.5, (batch, clip_length)).astype(
            np.float32
        ),
        "scene_id": np.zeros((batch, clip_length), np.int32),
        "gt_boxes": boxes,
        "gt_labels": rng.integers(0, 10, (batch, clip_length, max_gt)).astype(np.int32),
    }


def measure(preset: str, clip_length: int, batch: int) -> dict:
    """One process's measurement (see the module docstring)."""
    from bevjax.config import get_config

    return measure_config(get_config(preset), clip_length, batch)


def measure_config(config, clip_length: int, batch: int, steps: int = 1) -> dict:
    """`measure` of a config (batch size and devices set here): XLA's plan, host RSS, the
    last of `steps` steps' seconds and, on a device with an allocator (GPU), its peak
    bytes in use."""
    import jax
    import numpy as np
    import psutil

    from bevjax import model, predict, train

    config = config.copy_and_resolve_references()
    config.train.batch_size = batch
    config.parallel.num_devices = 1
    mesh = train.make_mesh(config)
    variables = predict.init_params(config, 0)
    tx = train.make_optimizer(config, model.param_labels(variables["params"]))
    state = train.place_state(
        train.create_train_state(variables, tx, jax.random.key_data(jax.random.key(1))), mesh, "jit"
    )
    del variables
    step = train.make_train_step(config, tx, mesh)
    batch_arrays = train.shard_batch(_synthetic_clip(config, clip_length, batch), mesh, "jit")
    compiled = step.lower(state, batch_arrays).compile()
    analysis = compiled.memory_analysis()

    process = psutil.Process()
    baseline = process.memory_info().rss
    peak = [baseline]
    done = threading.Event()

    def sample():
        while not done.is_set():
            peak[0] = max(peak[0], process.memory_info().rss)
            time.sleep(0.001)

    sampler = threading.Thread(target=sample, daemon=True)
    sampler.start()
    for _ in range(steps):  # the last step's time (the first also allocates)
        start = time.perf_counter()
        state, metrics = compiled(state, batch_arrays)
        jax.block_until_ready((state, metrics))
        seconds = time.perf_counter() - start
    done.set()
    sampler.join()
    device_stats = jax.local_devices()[0].memory_stats() or {}
    return {
        "device_peak_mib": device_stats.get("peak_bytes_in_use", float("nan")) / 2**20,
        "clip_length": clip_length,
        "temp_mib": analysis.temp_size_in_bytes / 2**20 if analysis else float("nan"),
        "args_out_mib": (analysis.argument_size_in_bytes + analysis.output_size_in_bytes) / 2**20
        if analysis
        else float("nan"),
        "rss_peak_mib": (peak[0] - baseline) / 2**20,
        "rss_process_mib": peak[0] / 2**20,
        "step_s": seconds,
        "loss": float(np.asarray(metrics["loss"])),
    }


def main() -> None:
    lengths = [int(x) for x in _CLIP_LENGTHS.value.split(",") if x]
    rows = []
    for clip_length in lengths:
        command = [
            sys.executable,
            "-m",
            "experiments.benchmarks.train",
            _PRESET.value,
            str(clip_length),
            str(_BATCH.value),
        ]
        env = dict(os.environ, JAX_PLATFORMS="cpu")
        out = subprocess.run(command, capture_output=True, text=True, env=env, check=False)
        if out.returncode != 0:
            raise RuntimeError(f"clip length {clip_length} failed:\n{out.stderr[-3000:]}")
        rows.append(json.loads(out.stdout.strip().splitlines()[-1]))
        print(f"  measured clip length {clip_length}", file=sys.stderr, flush=True)
    base = rows[0]
    print(f"train step memory, preset {_PRESET.value}, batch {_BATCH.value}, 1 CPU device")
    print(
        f"{'T':>3} {'XLA temp MiB':>13} {'args+out MiB':>13} {'step RSS MiB':>13} "
        f"{'process RSS':>12} {'temp growth':>12} {'step RSS growth':>16} {'step s':>7}"
    )
    for row in rows:
        temp_growth = row["temp_mib"] / base["temp_mib"] - 1
        rss_growth = row["rss_peak_mib"] / max(base["rss_peak_mib"], 1e-9) - 1
        print(
            f"{row['clip_length']:>3} {row['temp_mib']:>13.1f} {row['args_out_mib']:>13.1f} "
            f"{row['rss_peak_mib']:>13.1f} {row['rss_process_mib']:>12.1f} "
            f"{temp_growth:>+12.1%} {rss_growth:>+16.1%} {row['step_s']:>7.2f}"
        )


if __name__ == "__main__":
    if len(sys.argv) == 4 and not sys.argv[1].startswith("-"):
        # Child process: `python -m experiments.benchmarks.train PRESET CLIP_LENGTH BATCH`.
        print(json.dumps(measure(sys.argv[1], int(sys.argv[2]), int(sys.argv[3]))), flush=True)
    else:
        app.run(lambda argv: main())
