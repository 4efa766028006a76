"""Deformable attention op: forward and forward+backward time and memory per implementation.

`chunked` is the library op (`bevjax.ops.multi_scale_deformable_attention`: bounded-
memory chunks of (batch, query) rows, custom VJP); the other layouts it was measured
against live here (`VARIANTS`), not in the library, and `tests/test_deformable.py`
checks each against the slow reference:

  chunked:       `bevjax.ops.multi_scale_deformable_attention` itself (the baseline; the
                 precomputed-corner form where its indices fit, else `inloop`)
  inloop:        the chunked form that computes corner indices inside each chunk (the
                 library's path for large shapes, and its only path before issue 16)
  chunked_remat: the same chunked forward, autodiff through a rematerialised scan
  packed_vmap:   corners of all levels and points in one gather; vmap over batch and heads
  packed_map:    same gather; lax.map over heads (vmap over batch inside)
  corners_vmap:  one gather per bilinear corner (four gathers); vmap over batch and heads
  corners_map:   four gathers; lax.map over heads

Every entry of `VARIANTS` takes the library op's arguments and returns its output.

  python -m experiments.benchmarks.ops                          # tiny and base shapes
  python -m experiments.benchmarks.ops --ops_shapes=tiny --ops_reps=5
  python -m experiments.benchmarks.ops --ops_shapes=base_sca --ops_impls=packed_vmap

Shapes (SPEC 1; dh = 256 / 8 heads = 32). SCA runs the six cameras as the batch with a
static capacity of hit queries per camera; TSA runs the two queues (history, current) as
the batch over every BEV query:
  tiny_sca  6 cams x 1500 hit queries, 1 level 15x25 (800x480 image, C5 stride 32), 8 points
  tiny_tsa  2 queues x 2500 queries (50x50 BEV), 1 level 50x50, 4 points
  base_sca  6 cams x 10000 hit queries, 4 levels 116x200 58x100 29x50 15x25, 8 points
  base_tsa  2 queues x 40000 queries (200x200 BEV), 1 level 200x200, 4 points

Memory is what XLA plans for the compiled executable (`compiled.memory_analysis()`):
argument + output + temporaries - aliased bytes. On CPU there is no device allocator to
ask for a measured peak, so this is the planned peak of the one executable, not process RSS.
Entries planning more than --ops_max_mib are compiled and listed but not run ("-" times),
so the unchunked implementations at base size do not exhaust a shared machine.
fwd+bwd is one jitted function returning the gradients w.r.t. value, sampling locations and
attention weights of <output, fixed random cotangent>.
"""

import json
import os
import subprocess
import time
from collections.abc import Callable, Sequence

import jax
import jax.numpy as jnp
import numpy as np
from absl import app, flags

from bevjax.ops import multi_scale_deformable_attention
from bevjax.ops.deformable import (
    _at_least_float32,
    _chunk_forward,
    _gather_rows,
    _msda_chunked,
    _rows_and_chunks,
    _unchunked,
    level_corners,
)
from experiments.benchmarks import torch_ops

# ---------------------------------------------------------------- chunked, remat autodiff


def _chunked_remat(value, spatial_shapes, sampling_locations, attention_weights):
    """The library's chunked forward without its custom VJP: plain autodiff of the scan with
    the body rematerialised (without remat it would keep every chunk's gathered rows)."""
    shapes = _static_shapes(spatial_shapes)
    value, sampling_locations, attention_weights = (
        jnp.asarray(x) for x in (value, sampling_locations, attention_weights)
    )
    bs, _, heads, dh = value.shape
    nq = sampling_locations.shape[1]
    num_rows, _, _, chunks = _rows_and_chunks(value, sampling_locations, attention_weights)

    @jax.checkpoint
    def body(chunk):
        return _chunk_forward(shapes, value, *chunk)

    out = jax.lax.map(body, chunks)
    return _unchunked(out, num_rows).reshape(bs, nq, heads * dh).astype(value.dtype)


def _inloop(value, spatial_shapes, sampling_locations, attention_weights):
    """The library's chunked form with indices computed per chunk, at every size."""
    value = jnp.asarray(value)
    out = _msda_chunked(
        _static_shapes(spatial_shapes),
        value,
        jnp.asarray(sampling_locations),
        jnp.asarray(attention_weights),
    )
    return out.astype(value.dtype)


# ---------------------------------------------------------------- unchunked, heads first


def _packed_indices_and_weights(
    spatial_shapes: tuple[tuple[int, int], ...],
    sampling_locations: jax.Array,
    attention_weights: jax.Array,
) -> tuple[jax.Array, jax.Array]:
    """Row indices into the concatenated levels and combined weights, heads first.

    sampling_locations [bs, nq, heads, L, P, 2], attention_weights [bs, nq, heads, L, P] ->
    indices [bs, heads, nq, L*P*4] int32, weights [bs, heads, nq, L*P*4] float32.
    """
    bs, nq, heads, levels, points, _ = sampling_locations.shape
    indices, weights = level_corners(spatial_shapes, sampling_locations)  # [bs, nq, heads, L, P, 4]
    weights = weights * attention_weights.astype(weights.dtype)[..., None]
    indices = indices.reshape(bs, nq, heads, levels * points * 4).transpose(0, 2, 1, 3)
    weights = weights.reshape(bs, nq, heads, levels * points * 4).transpose(0, 2, 1, 3)
    return indices, weights


def _weighted_gather(value: jax.Array, indices: jax.Array, weights: jax.Array) -> jax.Array:
    """value [S, dh], indices/weights [nq, K] -> [nq, dh] float32 = sum_k w * value[idx]."""
    accumulate = _at_least_float32(value.dtype, weights.dtype)
    rows = _gather_rows(value, indices).astype(accumulate)  # [nq, K, dh]
    return jnp.einsum("qk,qkd->qd", weights, rows, precision=jax.lax.Precision.HIGHEST)


def _corner_wise_gather(value: jax.Array, indices: jax.Array, weights: jax.Array) -> jax.Array:
    """Same as `_weighted_gather` but one gather per bilinear corner (K = L*P*4, corner last)."""
    nq, k = indices.shape
    indices = indices.reshape(nq, k // 4, 4)
    weights = weights.reshape(nq, k // 4, 4)
    out = _weighted_gather(value, indices[..., 0], weights[..., 0])
    for corner in range(1, 4):
        out = out + _weighted_gather(value, indices[..., corner], weights[..., corner])
    return out


def _over_batch_and_heads_vmap(per_head):
    # value [bs, heads, S, dh], indices/weights [bs, heads, nq, K] -> [bs, heads, nq, dh]
    return jax.vmap(jax.vmap(per_head))


def _over_heads_map(per_head):
    def run(value, indices, weights):
        per_batch = jax.vmap(per_head)
        # lax.map walks the leading axis: put heads first.
        out = jax.lax.map(
            lambda args: per_batch(*args),
            (value.swapaxes(0, 1), indices.swapaxes(0, 1), weights.swapaxes(0, 1)),
        )
        return out.swapaxes(0, 1)

    return run


def _heads_first(over_heads) -> Callable:
    """Wrap a [bs, heads, ...] gather layout into the op's signature."""

    def msda(value, spatial_shapes, sampling_locations, attention_weights):
        shapes = _static_shapes(spatial_shapes)
        value, sampling_locations, attention_weights = (
            jnp.asarray(x) for x in (value, sampling_locations, attention_weights)
        )
        bs, _, heads, dh = value.shape
        nq = sampling_locations.shape[1]
        indices, weights = _packed_indices_and_weights(
            shapes, sampling_locations, attention_weights
        )
        value_by_head = value.transpose(0, 2, 1, 3)  # [bs, heads, S, dh]
        out = over_heads(value_by_head, indices, weights)  # [bs, heads, nq, dh] float32
        out = out.transpose(0, 2, 1, 3).reshape(bs, nq, heads * dh)
        return out.astype(value.dtype)

    return msda


def _static_shapes(spatial_shapes: Sequence[Sequence[int]]) -> tuple[tuple[int, int], ...]:
    return tuple((int(h), int(w)) for h, w in spatial_shapes)


VARIANTS: dict[str, Callable] = {
    "chunked": multi_scale_deformable_attention,
    "inloop": _inloop,
    "chunked_remat": _chunked_remat,
    "packed_vmap": _heads_first(_over_batch_and_heads_vmap(_weighted_gather)),
    "packed_map": _heads_first(_over_heads_map(_weighted_gather)),
    "corners_vmap": _heads_first(_over_batch_and_heads_vmap(_corner_wise_gather)),
    "corners_map": _heads_first(_over_heads_map(_corner_wise_gather)),
}
IMPLS = tuple(VARIANTS)


# ------------------------------------------------------------------------ benchmark

# name: (batch, queries, heads, dh, points, level shapes)
SHAPES = {
    "tiny_sca": (6, 1500, 8, 32, 8, ((15, 25),)),
    "tiny_tsa": (2, 2500, 8, 32, 4, ((50, 50),)),
    "base_sca": (6, 10000, 8, 32, 8, ((116, 200), (58, 100), (29, 50), (15, 25))),
    "base_tsa": (2, 40000, 8, 32, 4, ((200, 200),)),
    # scripts/gpu_check.py --smoke: the same layouts shrunk to compile in a second on a CPU
    "smoke_sca": (6, 60, 2, 8, 4, ((4, 6), (2, 3))),
    "smoke_tsa": (2, 100, 2, 8, 4, ((10, 10),)),
}
GROUPS = {
    "tiny": ("tiny_sca", "tiny_tsa"),
    "base": ("base_sca", "base_tsa"),
    "smoke": ("smoke_sca", "smoke_tsa"),
}

flags.DEFINE_list(
    "ops_shapes", ["tiny", "base"], f"Shape names {tuple(SHAPES)} or groups {tuple(GROUPS)}."
)
flags.DEFINE_list("ops_impls", list(IMPLS), f"Implementations among {IMPLS}.")
flags.DEFINE_integer("ops_reps", 3, "Timed repetitions per entry (fastest reported).")
flags.DEFINE_enum("ops_dtype", "float32", ["float32", "bfloat16"], "dtype of all inputs.")
flags.DEFINE_bool("ops_backward", True, "Also time forward+backward.")
flags.DEFINE_bool("ops_memory_only", False, "Compile and report memory without running.")
flags.DEFINE_bool(
    "ops_torch", True, "Also time torch grid_sample (the official PyTorch path), side by side."
)
flags.DEFINE_integer("ops_rounds", 3, "Alternating JAX / torch rounds of the side by side.")
flags.DEFINE_string(
    "ops_torch_python", "", "A Python with torch for the side by side (default: see torch_runner)."
)
flags.DEFINE_integer(
    "ops_max_mib", 3072, "Compile but do not run executables planning more than this (MiB)."
)


def make_inputs(name: str, dtype) -> tuple:
    """(level shapes, [value, locations, weights, cotangent] as `dtype` arrays) of a shape
    in SHAPES: `torch_ops.numpy_inputs`, the inputs the PyTorch side times too."""
    shapes, arrays = torch_ops.numpy_inputs(SHAPES[name])
    return shapes, [jnp.asarray(a, dtype) for a in arrays]


# ------------------------------------------------------------ PyTorch side by side
REFERENCE_VENV_PYTHON = "/tmp/official-ref-venv/bin/python"  # ../shared/reference/setup.sh


def torch_runner(python: str) -> tuple[Callable | None, str]:
    """(spec, reps -> {'fwd_ms', 'fwd_bwd_ms', ...}) timing `torch_ops.torch_msda`, and a line
    saying where torch came from. In process when this Python has torch (the `bench`
    extra), else in a child `python` (default: the reference venv, when it exists); None
    and the reason when neither has it."""
    if not python:
        try:
            import torch  # noqa: F401
        except ImportError:
            python = REFERENCE_VENV_PYTHON if os.path.exists(REFERENCE_VENV_PYTHON) else ""
        else:
            return torch_ops.time_torch, f"torch {torch.__version__} in this process"
    if not python:
        return None, (
            "torch: not installed (pip install -e '.[bench]', or bash "
            "../shared/reference/setup.sh for its venv): PyTorch columns skipped"
        )
    if not os.path.exists(python):
        return None, f"torch: --ops_torch_python {python} does not exist: PyTorch columns skipped"

    def run(spec, reps):
        request = json.dumps({"shape": spec, "reps": reps})
        out = subprocess.run(
            [python, torch_ops.__file__, request], capture_output=True, text=True, check=False
        )
        if out.returncode != 0:
            raise RuntimeError(f"{python} torch_ops.py failed:\n{out.stderr[-2000:]}")
        return json.loads(out.stdout.strip().splitlines()[-1])

    return run, f"torch from {python} (a child process)"


def _planned_bytes(compiled) -> int:
    stats = compiled.memory_analysis()
    if stats is None:
        return -1
    return (
        stats.argument_size_in_bytes
        + stats.output_size_in_bytes
        + stats.temp_size_in_bytes
        - stats.alias_size_in_bytes
    )


def _time_ms(compiled, args, reps: int) -> float:
    """Fastest of `reps` runs after a warm-up: on a shared machine the minimum is the least
    contaminated by other processes (the median wanders by 2x under load)."""
    jax.block_until_ready(compiled(*args))  # warm-up (first run allocates)
    times = []
    for _ in range(reps):
        start = time.perf_counter()
        jax.block_until_ready(compiled(*args))
        times.append(time.perf_counter() - start)
    return 1e3 * float(np.min(times))


def compile_pair(name: str, impl: str, dtype, backward: bool = True):
    """(forward executable, its args, forward+backward executable or None, its args)."""
    shapes, (value, locations, weights, cotangent) = make_inputs(name, dtype)
    msda = VARIANTS[impl]

    def forward(value, locations, weights):
        return msda(value, shapes, locations, weights)

    def forward_backward(value, locations, weights, cotangent):
        out, pullback = jax.vjp(forward, value, locations, weights)
        return pullback(cotangent.astype(out.dtype))

    fwd_args = (value, locations, weights)
    fwd = jax.jit(forward).lower(*fwd_args).compile()
    both_args = (value, locations, weights, cotangent)
    both = jax.jit(forward_backward).lower(*both_args).compile() if backward else None
    return fwd, fwd_args, both, both_args


def bench_one(
    name: str, impl: str, dtype, reps: int, backward: bool, memory_only: bool, max_mib: int
):
    fwd, fwd_args, both, both_args = compile_pair(name, impl, dtype, backward)
    row = {"impl": impl, "shape": name}
    row["fwd_mem"] = _planned_bytes(fwd)
    if not memory_only and row["fwd_mem"] <= max_mib * 2**20:
        row["fwd_ms"] = _time_ms(fwd, fwd_args, reps)
    if backward:
        row["bwd_mem"] = _planned_bytes(both)
        if not memory_only and row["bwd_mem"] <= max_mib * 2**20:
            row["bwd_ms"] = _time_ms(both, both_args, reps)
    return row


def _fmt_ms(x) -> str:
    return "-" if x is None else f"{x:.1f}"


def _fmt_mib(x) -> str:
    return "-" if x is None or x < 0 else f"{x / 2**20:.0f}"


def main() -> None:
    config = flags.FLAGS
    names = []
    for entry in config.ops_shapes:
        if entry not in SHAPES and entry not in GROUPS:
            raise ValueError(
                f"--ops_shapes: unknown {entry!r}, expected {tuple(SHAPES)} or {tuple(GROUPS)}"
            )
        names.extend(GROUPS.get(entry, (entry,)))
    for impl in config.ops_impls:
        if impl not in IMPLS:
            raise ValueError(f"--ops_impls: unknown {impl!r}, expected one of {IMPLS}")
    dtype = jnp.dtype(config.ops_dtype)
    print(
        f"backend {jax.default_backend()} ({jax.devices()[0].device_kind}), "
        f"dtype {dtype.name}, times: min of {config.ops_reps} runs after a warm-up"
    )
    header = f"{'impl':<14}{'shape':<10}{'fwd ms':>10}{'fwd+bwd ms':>12}"
    header += f"{'fwd MiB':>10}{'fwd+bwd MiB':>13}"
    print(header)
    print("-" * len(header))
    for name in names:
        for impl in config.ops_impls:
            row = bench_one(
                name,
                impl,
                dtype,
                config.ops_reps,
                config.ops_backward,
                config.ops_memory_only,
                config.ops_max_mib,
            )
            print(
                f"{impl:<14}{name:<10}{_fmt_ms(row.get('fwd_ms')):>10}"
                f"{_fmt_ms(row.get('bwd_ms')):>12}{_fmt_mib(row.get('fwd_mem')):>10}"
                f"{_fmt_mib(row.get('bwd_mem')):>13}",
                flush=True,
            )

    if config.ops_torch:
        side_by_side(names, dtype, config)


def side_by_side(names, dtype, config) -> None:
    """The library op (`chunked`) against torch grid_sample on the same inputs: ratio =
    JAX ms / torch ms (issue 16's goal for the TSA shape: <= 0.5). The two sides are timed
    in alternation, --ops_rounds times, each side's fastest kept: on a shared machine the
    load then falls on both alike (the JAX table above was timed minutes earlier)."""
    print()
    if dtype != jnp.float32:
        print("torch side by side: float32 only (--ops_dtype=float32): skipped")
        return
    runner, source = torch_runner(config.ops_torch_python)
    print(
        f"side by side with torch grid_sample ({source}); fastest of {config.ops_rounds} "
        f"alternating rounds of {config.ops_reps} runs; ratio = bevjax / torch, goal <= 0.5"
    )
    if runner is None:
        return
    header = f"{'shape':<10}{'jax fwd':>9}{'torch fwd':>11}{'ratio':>7}"
    header += f"{'jax f+b':>10}{'torch f+b':>11}{'ratio':>7}"
    print(header + "   (ms)")
    print("-" * len(header))
    theirs = {}
    for name in names:
        fwd, fwd_args, both, both_args = compile_pair(name, "chunked", dtype)
        best = {"jax_fwd": [], "jax_both": [], "torch_fwd": [], "torch_both": []}
        for _ in range(max(config.ops_rounds, 1)):
            best["jax_fwd"].append(_time_ms(fwd, fwd_args, config.ops_reps))
            best["jax_both"].append(_time_ms(both, both_args, config.ops_reps))
            theirs = runner(list(SHAPES[name]), config.ops_reps)
            best["torch_fwd"].append(theirs["fwd_ms"])
            best["torch_both"].append(theirs["fwd_bwd_ms"])
        jf, jb, tf, tb = (min(best[k]) for k in ("jax_fwd", "jax_both", "torch_fwd", "torch_both"))
        print(
            f"{name:<10}{jf:>9.1f}{tf:>11.1f}{jf / tf:>7.2f}{jb:>10.1f}{tb:>11.1f}{jb / tb:>7.2f}",
            flush=True,
        )
    print(f"torch threads {theirs.get('threads')}, XLA CPU: all {os.cpu_count()} cores")


if __name__ == "__main__":
    app.run(lambda argv: main())
