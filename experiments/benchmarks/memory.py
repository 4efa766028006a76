"""Peak host memory of `make demo`'s training process and of one base-size forward.

  python -m experiments.benchmarks.memory [--memory_demo_steps=10] [--memory_base=false]

Each measurement runs in its own child process (a fresh heap) and is read two ways:
the child's own peak resident set (VmHWM of /proc/self/status, read by the child at its
end) and `resource.getrusage(RUSAGE_CHILDREN).ru_maxrss` in this process once the child
has exited (the largest child so far: each row's child is the largest yet or the column
says so).

- demo: what `make demo` runs for each model, shortened: the demo's config
  (`config.synthetic_config('nano')`: temporal nano with the map head, clips of 2, batch
  1, the grain loader in-process) through `loop.train_and_evaluate` for
  --memory_demo_steps steps (then its final evaluation), on a 2-scene synthetic world
  generated in a temporary directory by the same child (the demo's world has 10 scenes;
  the loader reads frames from disk, so its size barely moves the peak: say so when you
  quote it). The peak is reached in the first steps (compilation + first step); the
  full demo (1200 steps) would add only what the metric writer and checkpoints keep.
- base forward: `make_predict_fn` of the base preset (ResNet-101-DCN, 4 FPN levels,
  200x200 BEV, 6 cameras of 928x1600) on one frame, batch 1, float32, on the CPU; XLA's
  plan of the compiled predict (arguments + outputs + temporaries) is printed beside it.
"""

from __future__ import annotations

import json
import os
import resource
import subprocess
import sys
import tempfile
import time

import numpy as np
from absl import app, flags

_DEMO_STEPS = flags.DEFINE_integer("memory_demo_steps", 10, "Training steps of the demo run.")
_DEMO = flags.DEFINE_bool("memory_demo", True, "Measure the demo's training process.")
_BASE = flags.DEFINE_bool("memory_base", True, "Measure a base-size forward (minutes on CPU).")
_BASE_MAX_GIB = flags.DEFINE_float(
    "memory_base_max_gib", 8.0, "Compile but do not run a base forward planning more than this."
)


def _vm_hwm_mib() -> float:
    with open("/proc/self/status") as f:
        for line in f:
            if line.startswith("VmHWM:"):
                return int(line.split()[1]) / 1024  # kB
    return float("nan")


def demo_child(steps: int) -> dict:
    from bevjax import config as config_lib
    from bevjax import loop

    loop.quiet_logs()
    with tempfile.TemporaryDirectory() as tmp:
        config = config_lib.synthetic_config("nano", steps=steps, root=os.path.join(tmp, "data"))
        config.data.synthetic.num_scenes = 2
        config.data.synthetic.samples_per_scene = 6
        config.data.synthetic.formats = ("nuscenes",)
        config.train.checkpoint_every = steps
        start = time.perf_counter()
        loop.train_and_evaluate(config, os.path.join(tmp, "run"))
        seconds = time.perf_counter() - start
    return {"vm_hwm_mib": _vm_hwm_mib(), "seconds": seconds, "steps": steps}


def base_forward_child(max_gib: float) -> dict:
    import jax
    import numpy as np

    from bevjax import predict
    from bevjax.config import get_config
    from experiments.benchmarks.train import _synthetic_clip

    config = get_config("base")
    clip = _synthetic_clip(config, 1, 1)
    frame = {k: v[:, 0] for k, v in clip.items() if not k.startswith("gt_")}
    variables = predict.init_params(config, 0)
    num_params = sum(int(np.prod(x.shape)) for x in jax.tree.leaves(variables))
    state = predict.init_state(config, 1)
    predict_fn = predict.make_predict_fn(config)
    lowered = jax.jit(predict_fn).lower(variables, state, frame)
    compiled = lowered.compile()
    stats = compiled.memory_analysis()
    plan = (
        stats.argument_size_in_bytes
        + stats.output_size_in_bytes
        + stats.temp_size_in_bytes
        - stats.alias_size_in_bytes
    ) / 2**20
    seconds = float("nan")
    if plan <= max_gib * 1024:  # a shared 24 GiB machine: do not run what cannot fit
        start = time.perf_counter()
        jax.block_until_ready(compiled(variables, state, frame))
        seconds = time.perf_counter() - start
    return {
        "vm_hwm_mib": _vm_hwm_mib(),
        "xla_plan_mib": plan,
        "xla_temp_mib": stats.temp_size_in_bytes / 2**20,
        "params_mib": 4 * num_params / 2**20,
        "forward_s": seconds,
        "image_hw": list(config.model.image_hw),
    }


def _run_child(kind: str, *args: str) -> tuple[dict, float]:
    """(the child's JSON, this process's RUSAGE_CHILDREN ru_maxrss in MiB after it)."""
    command = [sys.executable, "-m", "experiments.benchmarks.memory", "--child", kind, *args]
    env = dict(os.environ, JAX_PLATFORMS=os.environ.get("JAX_PLATFORMS", "cpu"))
    out = subprocess.run(command, capture_output=True, text=True, env=env, check=False)
    if out.returncode != 0:
        raise RuntimeError(f"memory child {kind} failed:\n{out.stderr[-3000:]}")
    maxrss_mib = resource.getrusage(resource.RUSAGE_CHILDREN).ru_maxrss / 1024  # kB on Linux
    return json.loads(out.stdout.strip().splitlines()[-1]), maxrss_mib


def main() -> None:
    print("peak host memory (child processes; VmHWM read by the child, ru_maxrss of children)")
    if _DEMO.value:
        row, maxrss = _run_child("demo", str(_DEMO_STEPS.value))
        print(
            f"  make demo training process (nano, {row['steps']} steps + final evaluation, "
            f"2-scene world): VmHWM {row['vm_hwm_mib']:.0f} MiB, ru_maxrss {maxrss:.0f} MiB "
            f"({row['seconds']:.0f} s)",
            flush=True,
        )
    if _BASE.value:
        row, maxrss = _run_child("base", str(_BASE_MAX_GIB.value))
        height, width = row["image_hw"]
        print(
            f"  base forward (1 frame, 6 x {height}x{width}, float32, CPU): VmHWM "
            f"{row['vm_hwm_mib']:.0f} MiB, ru_maxrss {maxrss:.0f} MiB (the largest child "
            f"so far); XLA plan {row['xla_plan_mib']:.0f} MiB (temporaries "
            f"{row['xla_temp_mib']:.0f}), parameters {row['params_mib']:.0f} MiB; "
            + (
                f"forward {row['forward_s']:.1f} s"
                if np.isfinite(row["forward_s"])
                else f"not run (plan over --memory_base_max_gib={_BASE_MAX_GIB.value:g})"
            ),
            flush=True,
        )


if __name__ == "__main__":
    if len(sys.argv) >= 3 and sys.argv[1] == "--child":
        kind = sys.argv[2]
        arg = sys.argv[3]
        result = demo_child(int(arg)) if kind == "demo" else base_forward_child(float(arg))
        print(json.dumps(result), flush=True)
    else:
        app.run(lambda argv: main())
