"""What every paper-table config file shares: the base experiment a row modifies, and
the row / option parsing. The table files (`table_*.py`) are the entry points:

  python -m experiments.sweep --table experiments/configs/table_ablation.py \
      --workdir runs/table_ablation --set data.root=/data/nuscenes
  python -m experiments.train --config experiments/configs/table_ablation.py:3 \
      --config.data.root=/data/nuscenes --workdir runs/table_ablation/3

An argument is `ROW[,OPTION...]`. Options: `tiny` / `small` / `base` (the nuScenes
preset; default base, the paper's ablation model), `mini` (v1.0-mini), `synthetic`
(nano on the synthetic world instead of nuScenes: the table's rows at CPU size),
`smoke` (the shrunk smoke world; tests).
"""

from __future__ import annotations

from collections.abc import Sequence

import ml_collections

from bevjax.data import loader
from experiments.configs import bevformer, synthetic

PRESETS = ("tiny", "small", "base")
WORLDS = ("synthetic", "smoke")


def parse(arg: str, rows: Sequence[str], table: str) -> tuple[str, list[str]]:
    """`ROW[,OPTION...]` -> (row, options), with errors that name the table's rows."""
    row, *options = arg.split(",")
    if row not in rows:
        raise ValueError(f"{table}: unknown row {row!r} (rows: {', '.join(rows)})")
    unknown = set(options) - set(PRESETS) - set(WORLDS) - {"mini"}
    if unknown:
        raise ValueError(f"{table}: unknown options {sorted(unknown)} in {arg!r}")
    return row, options


def base_experiment(options: Sequence[str]) -> ml_collections.ConfigDict:
    """The experiment before the row's change: BEVFormer on nuScenes (base unless a
    preset is named), or nano / smoke on the synthetic world."""
    if "smoke" in options:
        return synthetic.get_config("smoke")
    if "synthetic" in options:
        return synthetic.get_config("nano")
    presets = [o for o in options if o in PRESETS] or ["base"]
    if len(presets) > 1:
        raise ValueError(f"name one preset of {PRESETS}, got {presets}")
    return bevformer.get_config(",".join(presets + (["mini"] if "mini" in options else [])))


def set_frames(config: ml_collections.ConfigDict, frames: int, window: int | None = None) -> None:
    """Clips of `frames` frames whose history is drawn from the previous `window`
    keyframes (default `frames`: SPEC 5 draws 3 of the previous 4 for 4 frames); one
    frame is the static model (nothing to attend to in time)."""
    config.train.clip_length = frames
    config.data.clip_length = 0
    config.data.clip_window = frames if window is None else window
    if frames == 1:
        config.model.temporal = False


def history_frames(config: ml_collections.ConfigDict) -> int:
    """History frames per training clip (clip length - 1, at least 1)."""
    return max(loader.clip_length(config) - 1, 1)
