"""bevjax against the official PyTorch BEVFormer head on the CPU, on the same inputs.

  python -m experiments.benchmarks.head [--head_bev=50] [--head_reps=5]

The official side is ../shared/reference/make_ref.py (the unmodified official code in its
own venv, `bash ../shared/reference/setup.sh`) with `--time-only --time-head N`: the tiny
head (BEVFormerHead: 3 encoder layers with TSA + SCA, 6 decoder layers, 900 queries,
6 cameras, one 15x25 FPN level, --head_bev BEV) on its stage-5 inputs (a history and
an ego motion), torch.no_grad, median of N after one warm-up, `--time-threads`
threads. The bevjax side is `bevjax.convert.reference_head` (the same head in the
official layouts, weights imported from the dump's checkpoint) on the same arrays,
jitted, median of N after the compiling call. The output difference (max |bevjax -
official| of bev_embed and of the last layer's box code) shows it is the same
computation. Ratio = bevjax / official (issue 16's goal: <= 1.0).

Without the reference venv or make_ref.py the section prints one line saying so.
"""

from __future__ import annotations

import os
import statistics
import subprocess
import tempfile
import time

import numpy as np
from absl import app, flags

_BEV = flags.DEFINE_integer("head_bev", 50, "BEV side (tiny: 50; base: 200, minutes).")
_REPS = flags.DEFINE_integer("head_reps", 5, "Timed runs per side (median reported).")
_THREADS = flags.DEFINE_integer("head_threads", 2, "torch threads of the official side.")
_PYTHON = flags.DEFINE_string(
    "head_python", "/tmp/official-ref-venv/bin/python", "The reference venv's Python."
)
_DUMP = flags.DEFINE_string("head_dump", None, "Reuse this make_ref.py --time-only output.")

_ROOT = os.path.dirname(os.path.dirname(os.path.dirname(os.path.abspath(__file__))))


def find_make_ref() -> str | None:
    """make_ref.py of the reference folder: $BEVJAX_REFERENCE, else shared/reference beside
    or above the repository."""
    candidates = [os.environ.get("BEVJAX_REFERENCE", "")]
    candidates += [os.path.join(_ROOT, *[".."] * up, "shared", "reference") for up in (1, 2)]
    for folder in candidates:
        if folder and os.path.isfile(os.path.join(folder, "make_ref.py")):
            return os.path.join(folder, "make_ref.py")
    return None


def official_dump(out_dir: str) -> str:
    make_ref = find_make_ref()
    command = [_PYTHON.value, make_ref, "--bev", str(_BEV.value), "--time-only"]
    command += ["--time-head", str(_REPS.value), "--time-threads", str(_THREADS.value)]
    command += ["--out", out_dir]
    out = subprocess.run(command, capture_output=True, text=True, check=False)
    if out.returncode != 0:
        raise RuntimeError(f"make_ref.py failed:\n{out.stderr[-3000:]}")
    return out_dir


def time_bevjax(dump) -> dict:
    import jax

    from bevjax.convert import keymap, parity, reference

    config = parity.dump_config(dump.meta)
    variables, report = keymap.import_state_dict(dump.state_dict, config)
    # A --time-only dump holds the head's weights only: the backbone and neck stay missing.
    head_missing = [k for k in report.missing if k.split("/")[1] not in ("image_backbone", "neck")]
    if head_missing or report.unused:
        raise ValueError(f"import of {dump.path} is not one to one:\n{report.summary()}")
    feats = [dump.get("inputs.mlvl_feats0")]
    lidar2img = dump.get("inputs.lidar2img")[None]
    img_hw = tuple(int(v) for v in dump.get("inputs.img_shape_hw"))
    can_bus = dump.get("stage5.in.can_bus")[None]
    prev = np.transpose(dump.get("stage5.in.prev_bev"), (1, 0, 2))  # [Q, B, C] -> [B, Q, C]

    def run():
        out = reference.reference_head(variables, config, feats, lidar2img, img_hw, can_bus, prev)
        return jax.block_until_ready(out)

    times = []
    for _ in range(_REPS.value + 1):
        start = time.perf_counter()
        out = run()
        times.append(time.perf_counter() - start)
    official_bev = np.transpose(dump.get("stage5.out.bev_embed"), (1, 0, 2))
    official_box = dump.get("stage5.out.all_bbox_preds")[-1]
    return {
        "median_s": statistics.median(times[1:]),
        "first_s": times[0],
        "bev_diff": float(np.abs(np.asarray(out["bev_embed"]) - official_bev).max()),
        "box_diff": float(np.abs(np.asarray(out["all_bbox_preds"][-1]) - official_box).max()),
    }


def main() -> None:
    from bevjax.convert import parity

    make_ref = find_make_ref()
    if _DUMP.value is None and (make_ref is None or not os.path.exists(_PYTHON.value)):
        print(
            "official head: skipped (needs ../shared/reference/make_ref.py and its venv "
            f"{_PYTHON.value}: bash ../shared/reference/setup.sh)"
        )
        return
    with tempfile.TemporaryDirectory() as tmp:
        path = _DUMP.value or official_dump(os.path.join(tmp, "dump"))
        dump = parity.load_dump(path)
        official = dump.meta["timing_official_full_head"]
        ours = time_bevjax(dump)
    arch = dump.meta["arch"]
    ratio = ours["median_s"] / official["median_s"]
    print(
        f"official head vs bevjax, CPU, tiny head (BEV {arch['bev']}, {arch['num_query']} "
        f"queries, {arch['enc_layers']} + {arch['dec_layers']} layers), stage-5 inputs"
    )
    print(
        f"  official (torch, {official['threads']} threads): {official['median_s'] * 1e3:.0f} ms"
        f"  |  bevjax (XLA, {os.cpu_count()} cores): {ours['median_s'] * 1e3:.0f} ms "
        f"(first call {ours['first_s']:.1f} s)  |  ratio bevjax / official {ratio:.2f} "
        f"(goal <= 1.0); medians of {_REPS.value}"
    )
    print(
        f"  same computation: max |diff| bev_embed {ours['bev_diff']:.1e}, last-layer box "
        f"code {ours['box_diff']:.1e}"
    )


if __name__ == "__main__":
    app.run(lambda argv: main())
