r"""Convert a nuScenes or Waymo v2 split to MCAP (one file per scene / context).

  python -m scripts.convert_to_mcap --source=nuscenes --root=/data/nuscenes \
      --version=v1.0-mini --split=mini_val --out=/data/nuscenes_mcap
  python -m scripts.convert_to_mcap --source=waymo --root=/data/waymo_open_dataset_v_2_0_0 \
      --split=val --out=/data/waymo_mcap --scenes=CONTEXT_A,CONTEXT_B

The files are in the layout `bevjax.data.mcap_io.McapSource` reads (and any MCAP viewer
shows): `--config.data.source=mcap --config.data.root=OUT` trains or evaluates on them.
`bevjax.data.to_mcap` does the work (its docstring says what is written); each file is
written as NAME.mcap.tmp and renamed when complete.
"""

from __future__ import annotations

import os
import time

from absl import app, flags


def _define_flags() -> None:
    """Flags of the command line only (importing this module defines none)."""
    flags.DEFINE_enum("source", None, ["nuscenes", "waymo"], "The dataset to convert.")
    flags.DEFINE_string("root", None, "The dataset root.")
    flags.DEFINE_string("version", "v1.0-trainval", "nuScenes: the tables' version folder.")
    flags.DEFINE_string(
        "split", None, "nuScenes: a split name (default: every scene); Waymo: train / val / test."
    )
    flags.DEFINE_string("out", None, "Output directory (one .mcap per scene / context).")
    flags.DEFINE_list("scenes", None, "Only these scene names / context names.")
    flags.DEFINE_bool(
        "waymo_visible_only", False, "Waymo: only the boxes a camera sees (default: every box)."
    )


def main(argv) -> None:
    del argv
    values = flags.FLAGS
    for name in ("source", "root", "out"):
        if values[name].value is None:
            raise app.UsageError(f"--{name} is required")
    from bevjax.data import to_mcap

    start = time.perf_counter()

    def progress(path: str) -> None:
        print(f"wrote {path} ({os.path.getsize(path) / 1e6:.2f} MB)", flush=True)

    if values.source == "nuscenes":
        paths = to_mcap.convert_nuscenes(
            values.root, values.version, values.out, values.split, values.scenes, progress
        )
    else:
        if values.split is None:
            raise app.UsageError("--split is required for Waymo (train, val or test)")
        paths = to_mcap.convert_waymo(
            values.root, values.split, values.out, values.scenes, progress
        )
    size = sum(os.path.getsize(p) for p in paths)
    print(
        f"{len(paths)} MCAP files, {size / 1e6:.2f} MB, in {values.out} "
        f"({time.perf_counter() - start:.1f} s)"
    )


if __name__ == "__main__":
    _define_flags()
    app.run(main)
