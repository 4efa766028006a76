"""Regenerate the official-code fixtures of tests/test_reference_parity.py.

    bash ../shared/reference/setup.sh        # the official code in a CPU venv (once)
    python -m scripts.make_reference_fixture [--reference ../shared/reference]

Runs the oracle's make_ref.py (official BEVFormer, seeded random weights) at the small
size of its README for both releases and writes tests/fixtures/reference/:
- 66b65f3/ (the pinned commit): meta.json, official_ref.npz, official_ckpt.pth as written;
- 68e6af5/ (the 2022 release of the published checkpoints; same seed, so the same weights
  and inputs, checked here): meta.json and official_ref_subset.npz, only the per-stage
  inputs, outputs, shifts, layer outputs and float64 outputs (the weights are 66b65f3's);
- official_keys.json: key names and shapes of the official full-size tiny / small / base
  and of torchvision's ResNet-50 (scripts/official_keys_fixture.py, in the official venv).
"""

from __future__ import annotations

import argparse
import os
import shutil
import subprocess
import sys
import tempfile

import numpy as np

FIXTURE_ARGS = [
    "--embed-dims", "32", "--num-heads", "4", "--bev", "8", "--num-query", "20",
    "--num-cams", "2", "--feat-hw", "4", "6", "--backbone-base-channels", "8",
    "--motion-seed", "3",
]  # fmt: skip
SUBSET_PARTS = (".in.", ".out.", ".decode.", "enc_in.shift", "tsa_in.reference_points")


def subset_keys(keys: list[str]) -> list[str]:
    """The 68e6af5 arrays the parity test reads (everything that differs between releases
    is a stage output, a shift or a layer output)."""
    keep = []
    for k in keys:
        if k.startswith(("inputs.", "backbone", "derived", "f64.backbone")):
            continue
        if k.startswith("f64."):  # the float64 outputs (tolerance floors are in meta.json)
            keep.append(k)
            continue
        layer_out = ".enc.L" in k and k.endswith(".out")
        if any(p in k for p in SUBSET_PARTS) or layer_out or k.endswith(".enc_out"):
            keep.append(k)
    return keep


def main() -> None:
    here = os.path.dirname(os.path.abspath(__file__))
    parser = argparse.ArgumentParser(description=__doc__)
    parser.add_argument(
        "--reference", default=os.path.join(here, "..", "..", "shared", "reference")
    )
    parser.add_argument(
        "--venv", default=os.environ.get("OFFICIAL_REF_VENV", "/tmp/official-ref-venv")
    )
    parser.add_argument("--out", default=os.path.join(here, "..", "tests", "fixtures", "reference"))
    args = parser.parse_args()
    python = os.path.join(args.venv, "bin", "python")
    sources = {"66b65f3": "/tmp/bevformer-src", "68e6af5": "/tmp/bevformer-src-68e6af5"}
    with tempfile.TemporaryDirectory() as tmp:
        for tag, src in sources.items():
            out = os.path.join(tmp, tag)
            cmd = [python, os.path.join(args.reference, "make_ref.py"), "--src", src, "--out", out]
            subprocess.run(cmd + FIXTURE_ARGS, check=True, stdout=subprocess.DEVNULL)
        a = np.load(os.path.join(tmp, "66b65f3", "official_state_dict.npz"))
        b = np.load(os.path.join(tmp, "68e6af5", "official_state_dict.npz"))
        if a.files != b.files or not all(np.array_equal(a[k], b[k]) for k in a.files):
            sys.exit("the two releases' weights differ: the subset fixture would be wrong")
        dest = os.path.join(args.out, "66b65f3")
        os.makedirs(dest, exist_ok=True)
        for name in ("meta.json", "official_ref.npz", "official_ckpt.pth"):
            shutil.copy(os.path.join(tmp, "66b65f3", name), os.path.join(dest, name))
        dest = os.path.join(args.out, "68e6af5")
        os.makedirs(dest, exist_ok=True)
        shutil.copy(os.path.join(tmp, "68e6af5", "meta.json"), os.path.join(dest, "meta.json"))
        v1 = np.load(os.path.join(tmp, "68e6af5", "official_ref.npz"))
        np.savez(
            os.path.join(dest, "official_ref_subset.npz"),
            **{k: v1[k] for k in subset_keys(list(v1.files))},
        )
    subprocess.run(
        [
            python,
            os.path.join(here, "official_keys_fixture.py"),
            "--reference",
            args.reference,
            "--src",
            sources["66b65f3"],
            "--out",
            os.path.join(args.out, "official_keys.json"),
        ],
        check=True,
    )
    print(f"wrote {os.path.abspath(args.out)}")


if __name__ == "__main__":
    main()
