"""Scene splits: which scenes of a dataset version belong to 'train', 'val', 'test'.

Order of precedence:
1. `<root>/splits.json`, written by the user (or by `generate_synthetic`): either
   `{"train": [scene names], "val": [...]}` or the same keyed by version
   (`{"v1.0-trainval": {"train": [...], ...}, ...}`).
2. nuScenes versions: the official scene lists of the nuScenes devkit
   (`nuscenes_splits.json` beside this file: train 700, val 150, test 150 scenes; mini
   train 8, val 2). For 'v1.0-mini', 'train'/'val' mean the mini splits.
3. Any other version: a deterministic split by scene name (the last 20 % of the sorted
   scene names are 'val').
"""

from __future__ import annotations

import functools
import json
import os
from collections.abc import Sequence

from bevjax.data.common import read_json

OFFICIAL_SPLITS_FILE = os.path.join(os.path.dirname(__file__), "nuscenes_splits.json")


@functools.cache
def official_splits() -> dict[str, tuple[str, ...]]:
    """The devkit's scene lists: keys train, val, test, mini_train, mini_val."""
    with open(OFFICIAL_SPLITS_FILE) as f:
        data = json.load(f)
    return {k: tuple(v) for k, v in data.items() if isinstance(v, list)}


def deterministic_split(
    scene_names: Sequence[str], val_fraction: float = 0.2
) -> dict[str, list[str]]:
    """The last round(val_fraction * n) sorted scene names are 'val' (at least 1 if n >= 2)."""
    names = sorted(scene_names)
    num_val = 0 if len(names) < 2 else max(1, int(round(val_fraction * len(names))))
    return {"train": names[: len(names) - num_val], "val": names[len(names) - num_val :]}


def _user_splits(root: str, version: str) -> dict[str, list[str]] | None:
    path = os.path.join(root, "splits.json")
    if not os.path.isfile(path):
        return None
    data = read_json(path, dict, "an object of split name -> scene names")
    if version in data:
        data = data[version]
    elif any(isinstance(v, dict) for v in data.values()):
        return None  # keyed by version, but not this one
    return {k: list(v) for k, v in data.items() if isinstance(v, list)}


def split_scene_names(root: str, version: str, split: str, scene_names: Sequence[str]) -> list[str]:
    """Names of the scenes of `split` among `scene_names` (those present in the tables).

    Raises a `ValueError` naming the known splits for an unknown split name.
    """
    splits = _user_splits(root, version)
    if splits is None and version.startswith("v1.0-"):
        official = official_splits()
        if version == "v1.0-mini":
            splits = {
                "train": official["mini_train"],
                "val": official["mini_val"],
                "mini_train": official["mini_train"],
                "mini_val": official["mini_val"],
            }
        elif version in ("v1.0-trainval", "v1.0-test"):
            splits = {k: official[k] for k in ("train", "val", "test")}
    if splits is None:
        splits = deterministic_split(scene_names)
        splits["all"] = sorted(scene_names)
    if split not in splits:
        raise ValueError(
            f"unknown split {split!r} for {version} under {root}; known: {sorted(splits)}"
        )
    wanted = set(splits[split])
    return [name for name in scene_names if name in wanted]
