r"""GPU readiness check (issue 16): one program, one GPU, under 10 minutes.

  python -m scripts.gpu_check --json_out gpu_check.json        # on the GPU machine
  python -m scripts.gpu_check --sections=ops,encoder           # a part of it
  python -m scripts.gpu_check --smoke                          # CPU, tiny shapes, ~20 s

Sections (each prints its rows as it finishes; a failing section prints FAILED and the
others still run; --json_out gets every row written so far after each section):

  ops      deformable attention (`bevjax.ops`, the library's chunked op) forward and
           forward+backward ms per shape of experiments/benchmarks/ops.py (tiny/base SCA
           and TSA)
  encoder  BEV encoder latency (TSA + SCA layers on random FPN features,
           experiments/benchmarks/model.py) of tiny and base in float32 and bfloat16
  model    whole-model frames per second at base (backbone to decoded detections, the
           streaming predict with the history carried, batch 1, 928x1600 cameras)
  train    one train step at base, clip length 4, batch 1 (3 history frames forward-only
           + 1 with gradient): seconds of the second step and peak memory (the device
           allocator's peak on a GPU; XLA's plan and host RSS otherwise)

Anchor (paper): BEVFormer base ~1.7 FPS on a V100 for the whole model.
--smoke swaps every preset for a nano model shrunk to compile in seconds (the op shapes
for the `smoke` group, the encoder rows for tiny float32 and base bfloat16 only, clip
length 2) so the whole program runs end to end on a CPU; its numbers mean nothing.
"""

from __future__ import annotations

import json
import sys
import time
import traceback
from typing import Any

import jax
import jax.numpy as jnp
import numpy as np
from absl import app, flags

SECTIONS = ("ops", "encoder", "model", "train")
PAPER_BASE_FPS_V100 = 1.7

_SMOKE = flags.DEFINE_bool("smoke", False, "CPU end-to-end run at tiny shapes.")
_SECTIONS = flags.DEFINE_list("sections", list(SECTIONS), f"Any of {SECTIONS}.")
_REPS = flags.DEFINE_integer("reps", 3, "Timed runs per entry (fastest or median reported).")
_JSON_OUT = flags.DEFINE_string("json_out", None, "Also write the rows to this JSON file.")
_CACHE = flags.DEFINE_string(
    "compilation_cache", None, "Persistent compilation cache directory (reruns compile less)."
)


def smoke_config(preset: str):
    """`preset` (its switches: backbone family aside) shrunk to compile in seconds: a 10x10
    BEV, 6 cameras of 32x56, SmallCNN (8, 16, 32), 32 channels, 2 heads, 1 encoder and 1
    decoder layer, 40 queries (the train section pads 32 GT boxes)."""
    from bevjax.config import get_config

    config = get_config("nano")
    m = config.model
    m.preset = f"{preset} (smoke)"
    m.bev_hw, m.image_hw, m.image_valid_hw = (10, 10), (32, 56), (32, 56)
    m.cnn_widths = (8, 16, 32)
    m.embed_dims, m.num_heads, m.ffn_dims = 32, 2, 64
    m.num_encoder_layers, m.num_decoder_layers = 1, 1
    m.num_queries, m.max_detections = 40, 50
    m.sca_capacity = 40
    config.data.image_hw = m.image_hw
    return config


def _config(preset: str, dtype: str = "float32"):
    from bevjax.config import get_config

    config = smoke_config(preset) if _SMOKE.value else get_config(preset)
    config.model.dtype = dtype
    return config


# ------------------------------------------------------------------------ sections
def section_ops() -> list[dict[str, Any]]:
    from experiments.benchmarks import ops

    names = ops.GROUPS["smoke"] if _SMOKE.value else ops.GROUPS["tiny"] + ops.GROUPS["base"]
    rows = []
    for name in names:
        row = ops.bench_one(name, "chunked", jnp.float32, _REPS.value, True, False, 1 << 20)
        rows.append(
            {"section": "ops", "shape": name, "fwd_ms": row["fwd_ms"], "fwd_bwd_ms": row["bwd_ms"]}
        )
        print(f"  op {name:<10} fwd {row['fwd_ms']:8.2f} ms  fwd+bwd {row['bwd_ms']:8.2f} ms")
    return rows


def section_encoder() -> list[dict[str, Any]]:
    from experiments.benchmarks.model import encoder_latency

    rows = []
    runs = [(p, d) for p in ("tiny", "base") for d in ("float32", "bfloat16")]
    if _SMOKE.value:  # both dtypes' code paths, half the compiles
        runs = [("tiny", "float32"), ("base", "bfloat16")]
    for preset, dtype in runs:
        config = _config(preset, dtype)
        result = encoder_latency(config, _REPS.value, np.random.default_rng(0))
        rows.append({"section": "encoder", "preset": preset, "dtype": dtype, **result})
        print(
            f"  encoder {preset:<5} {dtype:<9} {result['ms']:8.1f} ms "
            f"(compile {result['compile_s']:.0f} s, SCA overflow {result['overflow']})"
        )
    return rows


def section_model() -> list[dict[str, Any]]:
    from bevjax import predict
    from experiments.benchmarks.train import _synthetic_clip

    config = _config("base")
    frames = _synthetic_clip(config, 2, 1)
    frames = [{k: v[:, t] for k, v in frames.items() if not k.startswith("gt_")} for t in (0, 1)]
    variables = predict.init_params(config, 0)
    predict_fn = predict.make_predict_fn(config)
    state = predict.init_state(config, 1)
    start = time.perf_counter()
    detections, state = predict_fn(variables, state, frames[0])
    jax.block_until_ready(detections)
    compile_s = time.perf_counter() - start
    times = []
    for rep in range(max(_REPS.value, 2)):
        start = time.perf_counter()
        detections, state = predict_fn(variables, state, frames[1 - rep % 2])
        jax.block_until_ready(detections)
        times.append(time.perf_counter() - start)
    seconds = float(np.median(times))
    row = {
        "section": "model",
        "preset": "base",
        "image_hw": list(config.model.image_hw),
        "ms_per_frame": 1e3 * seconds,
        "fps": 1.0 / seconds,
        "compile_s": compile_s,
        "paper_fps_v100": PAPER_BASE_FPS_V100,
    }
    print(
        f"  whole model base: {row['fps']:.2f} FPS ({row['ms_per_frame']:.0f} ms / frame, median "
        f"of {len(times)}; compile {compile_s:.0f} s); paper V100 ~{PAPER_BASE_FPS_V100} FPS"
    )
    return [row]


def section_train() -> list[dict[str, Any]]:
    from experiments.benchmarks.train import measure_config

    clip_length = 2 if _SMOKE.value else 4
    result = measure_config(_config("base"), clip_length, 1, steps=2)
    row = {"section": "train", "preset": "base", **result}
    peak = result["device_peak_mib"]
    peak_text = f"device peak {peak:.0f} MiB" if np.isfinite(peak) else "no device allocator"
    print(
        f"  train step base, clip {clip_length}: {result['step_s']:.2f} s; {peak_text}; XLA plan "
        f"temp {result['temp_mib']:.0f} MiB + args/out {result['args_out_mib']:.0f} MiB; host "
        f"RSS peak {result['rss_process_mib']:.0f} MiB"
    )
    return [row]


RUNNERS = {
    "ops": section_ops,
    "encoder": section_encoder,
    "model": section_model,
    "train": section_train,
}


def main(argv) -> int:
    del argv
    unknown = sorted(set(_SECTIONS.value) - set(SECTIONS))
    if unknown:
        raise app.UsageError(f"--sections: unknown {unknown}, expected some of {SECTIONS}")
    if _CACHE.value:
        jax.config.update("jax_compilation_cache_dir", _CACHE.value)
        jax.config.update("jax_persistent_cache_min_compile_time_secs", 1.0)
    device = jax.devices()[0]
    print(
        f"gpu_check{' --smoke' if _SMOKE.value else ''}: jax {jax.__version__}, "
        f"{device.platform} {device.device_kind} x{jax.device_count()}",
        flush=True,
    )
    if device.platform == "cpu" and not _SMOKE.value:
        print("  warning: no accelerator; the full sizes take a long time on a CPU", flush=True)
    rows: list[dict[str, Any]] = []
    failed = []
    start = time.perf_counter()
    for name in _SECTIONS.value:
        section_start = time.perf_counter()
        print(f"[{name}]", flush=True)
        try:
            rows.extend(RUNNERS[name]())
        except Exception as error:  # one section's failure (e.g. out of memory) is a result
            failed.append(name)
            print(f"  FAILED: {type(error).__name__}: {str(error)[:500]}", flush=True)
            traceback.print_exc(file=sys.stderr)
        print(f"  ({time.perf_counter() - section_start:.0f} s)", flush=True)
        if _JSON_OUT.value:
            with open(_JSON_OUT.value, "w") as f:
                json.dump({"device": device.device_kind, "rows": rows, "failed": failed}, f)
    print(
        f"gpu_check done in {time.perf_counter() - start:.0f} s: {len(rows)} rows, "
        f"failed sections {failed or 'none'}",
        flush=True,
    )
    return 1 if failed else 0


if __name__ == "__main__":
    app.run(main)
