"""Host-side data: synthetic world, nuScenes tables, MCAP, clips, transforms, grain loader.

Every source is random access (`len(source)`, `source[i]` -> frame dict of the DESIGN.md
contract) and exposes `scene_ids [F]` and `timestamps [F]` (frames grouped by scene, in
time order) for clip sampling.

- `make_source(config, split)`: the source named by `config.data.source` in
  {'synthetic', 'nuscenes', 'mcap', 'waymo'}; 'synthetic' generates the dataset under
  `config.data.root` first when it is missing.
- `generate_synthetic(root, num_scenes, samples_per_scene, scale, seed, formats)`.
- `loader.make_train_loader(config, source, *, seed, shard_index, shard_count)`,
  `loader.make_eval_iterator(config, source, ...)`.
"""

from __future__ import annotations

import os
from typing import Any

import ml_collections

from bevjax.constants import PC_RANGE
from bevjax.data.common import (
    ATTRIBUTE_NAMES,
    CAMERA_NAMES,
    CLASS_NAMES,
    DataFormatError,
    check_can_bus_layout,
)

__all__ = [
    "ATTRIBUTE_NAMES",
    "CAMERA_NAMES",
    "CLASS_NAMES",
    "DataFormatError",
    "generate_synthetic",
    "generates_synthetic",
    "make_source",
]

SOURCES = ("synthetic", "nuscenes", "mcap", "waymo")


def generate_synthetic(root: str, *args: Any, **kwargs: Any) -> dict:
    """Write a synthetic dataset: `bevjax.data.synthetic.generate_synthetic` (its
    arguments), imported only when called (the world's renderer is heavy to import)."""
    from bevjax.data import synthetic

    return synthetic.generate_synthetic(root, *args, **kwargs)


def _synthetic_ready(root: str) -> bool:
    from bevjax.data.synthetic import SYNTHETIC_VERSION

    return os.path.isfile(os.path.join(root, SYNTHETIC_VERSION, "scene.json"))


def check_world_version(root: str) -> None:
    """`DataFormatError` where the synthetic world under `root` was written by another
    version of the generator (`synthetic.WORLD_VERSION`; a world file without one is
    version 1): its images and boxes are not this code's world. Nothing is deleted."""
    from bevjax.data.common import read_json
    from bevjax.data.synthetic import WORLD_FILE, WORLD_VERSION

    world = os.path.join(root, WORLD_FILE)
    if not os.path.isfile(world):
        return
    written = read_json(world, dict, "the synthetic world's settings").get("world_version", 1)
    if written != WORLD_VERSION:
        raise DataFormatError(
            f"{world}: this synthetic world was written by version {written} of the "
            f"generator, this code writes version {WORLD_VERSION} (bevjax.data.synthetic."
            f"WORLD_VERSION says what changed): delete {root} (it is generated again) or set "
            "config.data.root to another directory"
        )


def generates_synthetic(config: ml_collections.ConfigDict) -> bool:
    """Whether `make_source(config, ...)` generates a synthetic world when it is missing:
    source 'synthetic', or 'waymo' with `data.waymo.synthetic` (the world's Waymo export)."""
    data = config.data
    if data.source == "synthetic":
        return True
    return data.source == "waymo" and bool(data.get("waymo", {}).get("synthetic", False))


def _synthetic_waymo_root(data: ml_collections.ConfigDict) -> str:
    """The root of a synthetic world with its Waymo export (`data.waymo.synthetic`):
    generated with `data.synthetic.*` when missing (an empty root: a directory under
    ~/.cache/bevjax named after those settings). A world there without the export is
    refused (regenerating it would rewrite another run's data)."""
    from bevjax.data.synthetic import WORLD_FILE

    syn = data.synthetic
    formats = tuple(syn.formats)
    if "waymo" not in formats:
        raise ValueError(
            "config.data.waymo.synthetic reads the synthetic world's Waymo export: "
            f"config.data.synthetic.formats must include 'waymo', got {formats}"
        )
    root = data.root or os.path.join(
        os.path.expanduser("~/.cache/bevjax"),
        f"synthetic_waymo_seed{syn.seed}_{syn.num_scenes}x{syn.samples_per_scene}_scale{syn.scale}",
    )
    world = os.path.join(root, WORLD_FILE)
    if os.path.isfile(world):  # written last: the world is complete
        from bevjax.data.common import read_json

        written = read_json(world, dict, "the synthetic world's settings").get("formats", [])
        if "waymo" not in written:
            raise DataFormatError(
                f"{world}: this synthetic world was written without the Waymo export "
                f"(formats {written or 'nuscenes, mcap'}); set config.data.root to another "
                "directory (it is generated there) or delete this one"
            )
        check_world_version(root)
        return root
    generate_synthetic(
        root, syn.num_scenes, syn.samples_per_scene, syn.scale, syn.seed, formats=formats
    )
    return root


def make_source(config: ml_collections.ConfigDict, split: str | None):
    """The frame source of `config.data` for `split` ('train', 'val', ... or None = all).

    'synthetic': nuScenes-format tables under `config.data.root` (generated with
    `config.data.synthetic.*` when missing; an empty root means a directory under
    ~/.cache/bevjax named after those settings), read by `NuScenesSource`.
    'nuscenes': `NuScenesSource(root, config.data.version, split, config.data.bev_frame)`.
    'mcap': `McapSource` over `root` (a file or a directory of per-scene files); the split
    selects files by scene name through `root/splits.json` when it exists.
    'waymo': `waymo.WaymoSource` over the v2 Parquet files under `root/<split folder>/`,
    with `config.data.waymo.*` (`config.waymo_config` sets the paper's: every
    `frame_interval`-th frame of the training split, vehicles, boxes seen by a camera);
    with `config.data.waymo.synthetic` the root is a synthetic world's Waymo export,
    generated as for 'synthetic' when missing (`data.synthetic.formats` with 'waymo').
    With `config.model.seg_head` the synthetic frames also carry `gt_seg [5, H, W]` BEV
    masks on the model's grid (`synthetic.SegmentationSource`), and so do the nuScenes
    frames, from the map expansion under `config.data.map_root` (default root); MCAP
    frames have none (they evaluate / predict without IoU). 'nuscenes' also reads the
    CAN-bus expansion under `config.data.can_bus_root` (default `<root>/can_bus`).
    Every source fills `can_bus` in the layout `config.model.can_bus_mode` names
    ('relative' | 'reference', default 'relative'; see `common.CAN_BUS_LAYOUTS`).
    """
    data = config.data
    kind = data.source
    if kind not in SOURCES:
        raise ValueError(f"config.data.source must be one of {SOURCES}, got {kind!r}")
    root = data.root
    model = config.get("model", ml_collections.ConfigDict())
    seg_head = bool(model.get("seg_head", False))
    can_bus_layout = check_can_bus_layout(model.get("can_bus_mode", "relative"))
    if not root and kind == "synthetic":
        syn = data.synthetic
        root = os.path.join(
            os.path.expanduser("~/.cache/bevjax"),
            f"synthetic_seed{syn.seed}_{syn.num_scenes}x{syn.samples_per_scene}_scale{syn.scale}",
        )
    if not root and not generates_synthetic(config):
        raise ValueError("config.data.root is empty: set it to the dataset directory")
    if kind == "synthetic":
        from bevjax.data.nuscenes import NuScenesSource
        from bevjax.data.synthetic import SYNTHETIC_VERSION

        if not _synthetic_ready(root):
            syn = data.synthetic
            generate_synthetic(
                root,
                syn.num_scenes,
                syn.samples_per_scene,
                syn.scale,
                syn.seed,
                formats=tuple(syn.formats),
            )
        check_world_version(root)
        source = NuScenesSource(
            root,
            SYNTHETIC_VERSION,
            split,
            bev_frame=data.bev_frame,
            can_bus_layout=can_bus_layout,
        )
        if seg_head:
            from bevjax.data.synthetic import SegmentationSource

            source = SegmentationSource(source, root, tuple(model.bev_hw), tuple(model.pc_range))
        return source
    if kind == "nuscenes":
        from bevjax.data.nuscenes import NuScenesSource

        return NuScenesSource(
            root,
            data.version,
            split,
            bev_frame=data.bev_frame,
            can_bus_layout=can_bus_layout,
            can_bus_root=data.get("can_bus_root", "") or os.path.join(root, "can_bus"),
            can_bus_reference_pick=bool(data.get("can_bus_reference_pick", False)),
            seg_hw=tuple(model.bev_hw) if seg_head else None,
            seg_pc_range=tuple(model.get("pc_range", PC_RANGE)),
            map_root=data.get("map_root", "") or root,
        )
    if kind == "waymo":
        from bevjax.data.waymo import WAYMO_CAMERAS, WaymoSource

        wcfg = data.get("waymo", ml_collections.ConfigDict())
        if wcfg.get("synthetic", False):
            root = _synthetic_waymo_root(data)
        training = split in ("train", "training")
        interval = wcfg.get("frame_interval", 1) if training else wcfg.get("eval_frame_interval", 1)
        return WaymoSource(
            root,
            split,
            frame_interval=int(interval),
            classes=wcfg.get("classes", "vehicle"),
            visible_only=bool(wcfg.get("visible_only", True)),
            undistort=bool(wcfg.get("undistort", True)),
            cameras=tuple(wcfg.get("cameras", WAYMO_CAMERAS)),
            can_bus_layout=can_bus_layout,
        )
    from bevjax.data import splits as splits_lib
    from bevjax.data.mcap_io import McapSource

    directory = os.path.join(root, "mcap") if os.path.isdir(os.path.join(root, "mcap")) else root
    if os.path.isdir(directory):
        files = sorted(f for f in os.listdir(directory) if f.endswith(".mcap"))
        names = [f[: -len(".mcap")] for f in files]
        if split is not None:
            chosen = set(splits_lib.split_scene_names(root, "mcap", split, names))
            files = [f for f, n in zip(files, names, strict=True) if n in chosen]
        paths = [os.path.join(directory, f) for f in files]
    else:
        paths = [directory]
    mcap_frame = "ego" if data.bev_frame == "ego" else "lidar"
    return McapSource(
        paths,
        bev_frame=mcap_frame,
        allow_truncated=data.get("allow_truncated", False),
        can_bus_layout=can_bus_layout,
    )
