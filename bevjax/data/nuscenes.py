"""nuScenes tables: a random-access frame source (no devkit needed) and a table writer.

`NuScenesSource(root, version, split=None, bev_frame='lidar' | 'ego',
can_bus_layout='relative' | 'reference', can_bus_root=None, seg_hw=None, map_root=None)`
reads `<root>/<version>/*.json` (SPEC 7) once, precomputes every keyframe's matrices and
ground truth in the main process, and reads only the six JPEGs in `[i]` (so grain worker
processes decode images and never need JAX or the tables).

Expansions (optional):
- CAN bus (`can_bus_root`, the devkit's `<dataroot>/can_bus`): `<scene name>_pose.json`
  per scene, 50 Hz records {utime (us), pos, orientation, accel, rotation_rate, vel};
  can_bus[7:16] = accel, rotation_rate, vel of the last message at or before the
  sample's timestamp (`can_bus_reference_pick`: the official converter's pick, the
  first message after it; `can_bus_message_index`). The values are the ego frame's; the
  'relative' layout rotates them into the BEV frame, 'reference' keeps them verbatim. A
  scene without a pose file gets zeros there (one warning per process).
- Map (`seg_hw` set; `bevjax.data.nuscenes_map`): `<map_root>/maps/expansion/
  <log.location>.json` v1.3; frames carry `gt_seg [5, H, W] uint8` (SEG_CLASSES: car =
  vehicle.car boxes, vehicles = vehicle.* boxes, road, lane, ped_crossing) on the grid
  `seg_hw` over `seg_pc_range` in the frame's BEV frame, as the synthetic world's.

Frame (DESIGN.md contract plus extras):
  images `[6, H, W, 3] uint8` RGB (original resolution, CAMERA_NAMES order);
  lidar2img `[6, 4, 4] float32`: BEV frame -> pixels, through the ego poses at both the
    LiDAR and the camera timestamps: cam -> ego(t_cam) -> global -> ego(t_lidar) [-> lidar];
  bev2global `[4, 4] float64` (ego or LiDAR pose at the keyframe's LiDAR time);
  can_bus `[18]`: float32 `common.can_bus_vectors` ('relative' layout) or float64
    `common.reference_can_bus_vectors` ('reference': the LIDAR_TOP keyframe's ego_pose
    record, translation and quaternion verbatim, whatever `bev_frame`);
  timestamp `[] float64` seconds since
  the scene's first keyframe; scene_id `[] int32` (index of the scene among all scenes of
  the version, sorted by name, whatever the split); sample_token (str);
  ego_translation `[3] float64` (global); gt_boxes `[M, 9] float32` in the BEV frame with
  devkit velocities (NaN where unknown); gt_labels / gt_attrs / gt_visibility /
  gt_num_pts (lidar + radar points) / gt_instance `[M] int32`.
Only annotations whose category maps to one of the 10 detection classes are kept.
"""

from __future__ import annotations

import hashlib
import json
import os
import warnings
from collections.abc import Iterator, Sequence

import numpy as np

from bevjax import poses
from bevjax.constants import PC_RANGE
from bevjax.data import nuscenes_map
from bevjax.data import splits as splits_lib
from bevjax.data.common import (
    ATTRIBUTE_NAMES,
    CAMERA_NAMES,
    CATEGORY_TO_DETECTION,
    CLASS_NAMES,
    DETECTION_TO_CATEGORY,
    LIDAR_NAME,
    VISIBILITY_LEVELS,
    DataFormatError,
    can_bus_in_layout,
    check_can_bus_layout,
    devkit_velocity,
    global_boxes_to_bev,
    read_image,
    read_json,
)

TABLES = (
    "scene",
    "sample",
    "sample_data",
    "calibrated_sensor",
    "ego_pose",
    "sample_annotation",
    "instance",
    "category",
    "attribute",
    "visibility",
    "sensor",
    "log",
)


# The fields the reader indexes in each table's records, besides 'token' (fields it
# reads with a default, e.g. sample_data's 'is_key_frame' or an annotation's
# 'attribute_tokens', may be absent). Checked once, when the tables load.
REQUIRED_FIELDS = {
    "scene": ("name", "first_sample_token"),
    "sample": ("timestamp", "next"),
    "sample_data": ("sample_token", "ego_pose_token", "calibrated_sensor_token", "filename"),
    "calibrated_sensor": ("sensor_token", "rotation", "translation"),
    "ego_pose": ("rotation", "translation"),
    "sample_annotation": (
        "sample_token",
        "instance_token",
        "translation",
        "size",
        "rotation",
        "prev",
        "next",
    ),
    "instance": ("category_token",),
    "category": ("name",),
    "attribute": ("name",),
    "sensor": ("channel",),
}


class _Tables:
    """The JSON tables of one version, indexed by token; lookups name file and referrer.

    Every record is a JSON object with a 'token' and the table's REQUIRED_FIELDS (checked
    on loading), so the reader indexes them without a KeyError.
    """

    def __init__(self, root: str, version: str):
        self.dir = os.path.join(root, version)
        if not os.path.isdir(self.dir):
            raise DataFormatError(f"no nuScenes tables: directory {self.dir} does not exist")
        self.rows: dict[str, list[dict]] = {}
        self.by_token: dict[str, dict[str, dict]] = {}
        for table in TABLES:
            path = os.path.join(self.dir, f"{table}.json")
            if not os.path.isfile(path):
                raise DataFormatError(f"missing nuScenes table {path}")
            rows = self.rows[table] = read_json(path, list, "a JSON list of records")
            _check_records(path, rows, ("token", *REQUIRED_FIELDS.get(table, ())))
            self.by_token[table] = {r["token"]: r for r in rows}

    def path(self, table: str) -> str:
        return os.path.join(self.dir, f"{table}.json")

    def get(self, table: str, token: str, *, referrer: str) -> dict:
        """Record `token` of `table`; a missing token raises naming the file and referrer."""
        record = self.by_token[table].get(token)
        if record is None:
            raise DataFormatError(
                f"{self.path(table)}: no record with token {token!r} (referenced by {referrer})"
            )
        return record

    def field(self, table: str, record: dict, key: str):
        try:
            return record[key]
        except KeyError:
            raise DataFormatError(
                f"{self.path(table)}: record {record.get('token')!r} has no field {key!r}"
            ) from None

    def integer(
        self, table: str, record: dict, key: str, default: int | None = None, referrer: str = ""
    ) -> int:
        """Field `key` of `record` as an int (`default` when absent, if given); a value that
        is not an integer (a string of digits counts) raises naming file, record and field."""
        value = record.get(key, default) if default is not None else self.field(table, record, key)
        try:
            if isinstance(value, bool) or (isinstance(value, float) and not value.is_integer()):
                raise ValueError
            return int(value)
        except (TypeError, ValueError, OverflowError):
            by = f" (referenced by {referrer})" if referrer else ""
            raise DataFormatError(
                f"{self.path(table)}: record {record.get('token')!r} has {key}={value!r}, "
                f"expected an integer{by}"
            ) from None

    def numbers(
        self, table: str, records: Sequence[dict], key: str, shape: tuple[int, ...]
    ) -> np.ndarray:
        """Field `key` of each record as `[len(records), *shape] float64`; a value that is
        not finite numbers of that shape (for 'rotation': a non-zero quaternion w, x, y, z)
        raises naming the file, the record and the field."""
        nonzero = key == "rotation"
        try:
            values = np.asarray([r[key] for r in records], np.float64)
        except (TypeError, ValueError):
            values = None
        if (
            values is not None
            and values.shape == (len(records), *shape)
            and np.all(np.isfinite(values))
            and (not nonzero or np.all(np.any(values, axis=-1)))
        ):
            return values
        if not records:
            return np.zeros((0, *shape))
        bad = next(r for r in records if not _is_numbers(r[key], shape, nonzero))
        expected = f"{shape[0]} finite numbers" if shape else "a finite number"
        expected = "a non-zero quaternion (w, x, y, z)" if nonzero else expected
        raise DataFormatError(
            f"{self.path(table)}: record {bad['token']!r} has {key}={bad[key]!r}, "
            f"expected {expected}"
        )


def _is_numbers(value, shape: tuple[int, ...], nonzero: bool) -> bool:
    """Whether `value` is finite numbers of `shape` (not all zero if `nonzero`)."""
    try:
        array = np.asarray(value, np.float64)
    except (TypeError, ValueError):
        return False
    return (
        array.shape == shape
        and bool(np.all(np.isfinite(array)))
        and (not nonzero or bool(np.any(array)))
    )


def _check_records(path: str, rows: list, fields: Sequence[str]) -> None:
    """Raise (naming `path`, the record and the field) unless every row is a JSON object
    with every one of `fields`."""
    required = frozenset(fields)
    for i, row in enumerate(rows):
        if not isinstance(row, dict):
            raise DataFormatError(f"{path}: record {i} is a {type(row).__name__}, not an object")
        if not required <= row.keys():
            missing = next(f for f in fields if f not in row)
            name = repr(row["token"]) if "token" in row else str(i)
            raise DataFormatError(f"{path}: record {name} has no field {missing!r}")
        if not isinstance(row["token"], str):
            raise DataFormatError(f"{path}: record {i} has token {row['token']!r}, not a string")


def _record_transforms(tables: _Tables, table: str, records: list[dict]) -> np.ndarray:
    """Rigid transforms `[n, 4, 4]` of records with 'rotation' (wxyz) and 'translation'."""
    q = tables.numbers(table, records, "rotation", (4,))
    t = tables.numbers(table, records, "translation", (3,))
    return poses.make_transform(poses.quat_to_matrix(q), t)


class NuScenesSource:
    """Random-access keyframes of a nuScenes-format dataset (`len`, `[i]`).

    Args:
      root: dataset root (holds `<version>/` tables and `samples/`).
      version: e.g. 'v1.0-trainval', 'v1.0-mini', 'v1.0-synthetic'.
      split: None (all scenes) or a split name (see `bevjax.data.splits`).
      bev_frame: 'lidar' (the reference LiDAR frame, as the reference checkpoints) or
        'ego' (x forward, y left, z up, at the LiDAR timestamp).
      cameras: camera channels, in the order of the frame's camera axis.
      can_bus_layout: 'relative' (bevjax) or 'reference' (the official absolute pose;
        `common.CAN_BUS_LAYOUTS`).
      can_bus_root: the CAN-bus expansion's directory (`<scene>_pose.json` files; the
        devkit's `<root>/can_bus`), or None: not read (slots 7:16 then hold the layout's
        pose estimates, 'relative', or zeros, 'reference').
      can_bus_reference_pick: take the first pose message after the sample time (the
        official converter) instead of the last one at or before it.
      seg_hw: (H, W) of the `gt_seg` masks (the model's `bev_hw`), or None: no masks.
      seg_pc_range: the range the masks cover (the model's `pc_range`).
      map_root: the directory holding `maps/expansion/` (default `root`).
    """

    def __init__(
        self,
        root: str,
        version: str,
        split: str | None = None,
        bev_frame: str = "lidar",
        cameras: Sequence[str] = CAMERA_NAMES,
        can_bus_layout: str = "relative",
        can_bus_root: str | None = None,
        can_bus_reference_pick: bool = False,
        seg_hw: tuple[int, int] | None = None,
        seg_pc_range: Sequence[float] = PC_RANGE,
        map_root: str | None = None,
    ):
        if bev_frame not in ("lidar", "ego"):
            raise ValueError(f"bev_frame must be 'lidar' or 'ego', got {bev_frame!r}")
        self.can_bus_layout = check_can_bus_layout(can_bus_layout)
        self.root = root
        self.version = version
        self.split = split
        self.bev_frame = bev_frame
        self.cameras = tuple(cameras)
        self.seg_hw = None if seg_hw is None else (int(seg_hw[0]), int(seg_hw[1]))
        self.seg_pc_range = tuple(float(v) for v in seg_pc_range)
        tables = _Tables(root, version)
        self._frames, self._seg = _index_frames(
            tables,
            root,
            version,
            split,
            bev_frame,
            self.cameras,
            self.can_bus_layout,
            can_bus_root=can_bus_root,
            can_bus_reference_pick=can_bus_reference_pick,
            with_seg=self.seg_hw is not None,
        )
        # The map of every location the frames visit, read (and checked) once, here.
        self._maps = {
            location: nuscenes_map.load_map_expansion(map_root or root, location)
            for location in sorted({seg["location"] for seg in self._seg or ()})
        }
        self.scene_ids = np.asarray([f["scene_id"] for f in self._frames], np.int32)
        self.timestamps = np.asarray([f["timestamp"] for f in self._frames], np.float64)
        self.sample_tokens = [f["sample_token"] for f in self._frames]

    def __len__(self) -> int:
        return len(self._frames)

    def __getitem__(self, index: int) -> dict:
        if not 0 <= index < len(self._frames):
            raise IndexError(f"frame index {index} out of range [0, {len(self._frames)})")
        meta = self._frames[index]
        images = [
            read_image(path, context=f"sample {meta['sample_token']}, {cam}", expected_hw=hw)
            for path, hw, cam in zip(
                meta["image_paths"], meta["image_hw"], self.cameras, strict=True
            )
        ]
        frame = {k: v for k, v in meta.items() if k not in ("image_paths", "image_hw")}
        frame["images"] = np.stack(images)
        if self._seg is not None:
            frame["gt_seg"] = self.seg_masks_on_grid(index, self.seg_hw, self.seg_pc_range)
        return frame

    def seg_masks_on_grid(
        self,
        index: int,
        bev_hw: tuple[int, int],
        pc_range: Sequence[float],
        frame: str = "bev",
    ) -> np.ndarray:
        """`[5, H, W] uint8` masks (SEG_CLASSES) of frame `index` on an explicit grid:
        `bev_hw` cells over `pc_range` of the frame's BEV frame ('bev', what `gt_seg` is)
        or of its ego frame at the LiDAR time ('ego': the LSS evaluation setting,
        `nuscenes_map.LSS_BEV_HW` / `LSS_PC_RANGE`). Needs a source made with `seg_hw`."""
        if self._seg is None:
            raise ValueError("seg_masks_on_grid needs a NuScenesSource made with seg_hw")
        if frame not in ("bev", "ego"):
            raise ValueError(f"frame must be 'bev' or 'ego', got {frame!r}")
        seg = self._seg[index]
        pose = self._frames[index]["bev2global"] if frame == "bev" else seg["ego2global"]
        return nuscenes_map.segmentation_masks(
            self._maps[seg["location"]], seg["footprints"], seg["is_car"], pose, bev_hw, pc_range
        )


def _index_frames(
    tables: _Tables,
    root: str,
    version: str,
    split: str | None,
    bev_frame: str,
    cameras: tuple[str, ...],
    can_bus_layout: str,
    *,
    can_bus_root: str | None = None,
    can_bus_reference_pick: bool = False,
    with_seg: bool = False,
) -> tuple[list[dict], list[dict] | None]:
    """The frames of the chosen scenes (scenes by name, samples along `sample.next`), and
    with `with_seg` what each frame's `gt_seg` needs (else None): {'location' (of the
    scene's log), 'footprints' `[V, 4, 2]` global and 'is_car' `[V]` of its vehicle.*
    boxes, 'ego2global' `[4, 4]` (the LIDAR_TOP keyframe's ego pose)}.

    Each frame is the module docstring's frame without `images`, plus `image_paths` and
    `image_hw` (what `NuScenesSource[i]` reads, in a worker).
    """
    all_scenes = sorted(tables.rows["scene"], key=lambda s: s["name"])
    scene_index = {s["token"]: i for i, s in enumerate(all_scenes)}
    chosen = _chosen_scene_names(tables, root, version, split, [s["name"] for s in all_scenes])
    lookups = _Lookups(tables)
    frames: list[dict] = []
    ego_quaternions: list[list[float]] = []  # (w, x, y, z) of each frame's LIDAR_TOP ego_pose
    scene_names: list[str] = []  # of each frame
    sample_us: list[float] = []  # each frame's sample.timestamp (microseconds)
    seg: list[dict] | None = [] if with_seg else None
    for scene in all_scenes:
        if scene["name"] not in chosen:
            continue
        scene_start = None
        location = _scene_location(tables, scene) if with_seg else None
        for token, sample in _scene_samples(tables, scene):
            time_us = tables.numbers("sample", [sample], "timestamp", ())[0]
            t_sample = 1e-6 * time_us
            scene_start = t_sample if scene_start is None else scene_start
            scene_names.append(scene["name"])
            sample_us.append(time_us)
            if seg is not None:
                seg.append({"location": location, **lookups.vehicle_footprints(token)})
            frame, ego_quaternion = _keyframe(
                lookups,
                token,
                np.float64(t_sample - scene_start),
                np.int32(scene_index[scene["token"]]),
                root,
                bev_frame,
                cameras,
            )
            frames.append(frame)
            ego_quaternions.append(ego_quaternion)
            if seg is not None:
                seg[-1]["ego2global"] = poses.make_transform(
                    poses.quat_to_matrix(np.asarray(ego_quaternion)), frame["ego_translation"]
                )
    if frames:
        can_bus = can_bus_in_layout(
            can_bus_layout,
            bev2global=np.stack([f["bev2global"] for f in frames]),
            timestamps=np.asarray([f["timestamp"] for f in frames]),
            scene_ids=np.asarray([f["scene_id"] for f in frames]),
            ego_translations=np.stack([f["ego_translation"] for f in frames]),
            ego_quaternions_wxyz=np.asarray(ego_quaternions, np.float64).reshape(-1, 4),
        )
        if can_bus_root is not None:
            ego2global = poses.make_transform(
                poses.quat_to_matrix(np.asarray(ego_quaternions, np.float64)),
                np.stack([f["ego_translation"] for f in frames]),
            )
            motion = can_bus_expansion(
                can_bus_root, scene_names, np.asarray(sample_us), can_bus_reference_pick
            )
            if can_bus_layout == "relative":  # ego-frame vectors -> the BEV frame
                bev2global = np.stack([f["bev2global"] for f in frames])
                ego2bev = np.einsum("fji,fjk->fik", bev2global[:, :3, :3], ego2global[:, :3, :3])
                motion = np.einsum("fij,fkj->fki", ego2bev, motion.reshape(-1, 3, 3))
            can_bus[:, 7:16] = motion.reshape(-1, 9)
        for f, c in zip(frames, can_bus, strict=True):
            f["can_bus"] = c
    return frames, seg


def _scene_location(tables: _Tables, scene: dict) -> str:
    """The `log.location` of `scene` (the map expansion's file name)."""
    log = tables.get(
        "log", tables.field("scene", scene, "log_token"), referrer=f"scene {scene['token']}"
    )
    location = tables.field("log", log, "location")
    if not isinstance(location, str) or not location:
        raise DataFormatError(
            f"{tables.path('log')}: record {log['token']!r} has location={location!r}, "
            "expected a map name such as 'boston-seaport'"
        )
    return location


# ------------------------------------------------------------------ CAN-bus expansion
# The devkit's `can_blacklist`: scenes of trainval without CAN-bus data (treated as missing).
CAN_BUS_BLACKLIST = frozenset(
    (161, 162, 163, 164, 165, 166, 167, 168, 170, 171, 172, 173, 174, 175, 176)
    + (309, 310, 311, 312, 313, 314)
)
CAN_BUS_FIELDS = ("accel", "rotation_rate", "vel")  # can_bus[7:10], [10:13], [13:16]
_warned_missing_can_bus = False  # one warning per process


def can_bus_pose_path(can_bus_root: str, scene_name: str) -> str:
    """`<can_bus_root>/<scene name>_pose.json` (the devkit's `get_messages` naming)."""
    return os.path.join(can_bus_root, f"{scene_name}_pose.json")


def read_can_bus_poses(path: str) -> tuple[np.ndarray, np.ndarray]:
    """The 'pose' messages of one scene: (utime `[P] float64` microseconds, values
    `[P, 9] float64` = accel, rotation_rate, vel, ego frame), in file order.

    A file that is not a JSON list of records with a number utime and three numbers per
    field raises `DataFormatError` naming the file, the record and the field.
    """
    records = read_json(path, list, "a JSON list of CAN-bus pose messages")
    utime = np.zeros(len(records))
    values = np.zeros((len(records), 9))
    for i, record in enumerate(records):
        if not isinstance(record, dict):
            raise DataFormatError(
                f"{path}: message {i} is a {type(record).__name__}, not an object"
            )
        for key, width in (("utime", ()), *((k, (3,)) for k in CAN_BUS_FIELDS)):
            if key not in record:
                raise DataFormatError(f"{path}: message {i} has no field {key!r}")
            if not _is_numbers(record[key], width, nonzero=False):
                expected = "a finite number" if key == "utime" else "3 finite numbers"
                raise DataFormatError(
                    f"{path}: message {i} has {key}={record[key]!r}, expected {expected}"
                )
        utime[i] = record["utime"]
        values[i] = np.concatenate([np.asarray(record[k], np.float64) for k in CAN_BUS_FIELDS])
    return utime, values


def can_bus_message_index(utime: np.ndarray, sample_us: float, reference_pick: bool) -> int:
    """Which pose message (index into `utime [P]`, file order, P >= 1) a sample takes.

    bevjax: the last message at or before the sample (the latest measurement; the earliest
    message where every message is later). `reference_pick`: what the official converter
    (`_get_can_bus_info`) takes for [7:16]: it walks the messages in file order to the
    first with utime > sample time and reads the values of that loop variable rather than
    of the last earlier message it kept (the last message where none is later).
    """
    later = np.flatnonzero(utime > sample_us)
    if reference_pick:
        return int(later[0]) if len(later) else len(utime) - 1
    at_or_before = np.flatnonzero(utime <= sample_us)
    if not len(at_or_before):
        return int(np.argmin(utime))
    return int(at_or_before[np.argmax(utime[at_or_before])])  # the latest (ties: first)


def can_bus_expansion(
    can_bus_root: str, scene_names: Sequence[str], sample_us: np.ndarray, reference_pick: bool
) -> np.ndarray:
    """can_bus[7:16] `[F, 9] float64` (ego frame) of frames of `scene_names [F]` at
    `sample_us [F]`; zeros for scenes without a pose file (or with no messages, or on the
    devkit's blacklist), with one warning per process that counts them."""
    out = np.zeros((len(scene_names), 9))
    missing = []
    cache: dict[str, tuple[np.ndarray, np.ndarray] | None] = {}
    for f, name in enumerate(scene_names):
        if name not in cache:
            path = can_bus_pose_path(can_bus_root, name)
            blacklisted = name.startswith("scene-") and name[6:].isdigit()
            blacklisted = blacklisted and int(name[6:]) in CAN_BUS_BLACKLIST
            cache[name] = (
                None if blacklisted or not os.path.isfile(path) else read_can_bus_poses(path)
            )
            if cache[name] is not None and not len(cache[name][0]):
                cache[name] = None
            if cache[name] is None:
                missing.append(name)
        if cache[name] is not None:
            utime, values = cache[name]
            out[f] = values[can_bus_message_index(utime, float(sample_us[f]), reference_pick)]
    global _warned_missing_can_bus
    if missing and not _warned_missing_can_bus:
        _warned_missing_can_bus = True
        warnings.warn(
            f"{len(missing)} of {len(cache)} scenes have no CAN-bus pose messages under "
            f"{can_bus_root} (e.g. {can_bus_pose_path(can_bus_root, missing[0])}): their "
            "can_bus[7:16] (acceleration, rotation rate, velocity) are zeros",
            RuntimeWarning,
            stacklevel=2,
        )
    return out


def _chosen_scene_names(
    tables: _Tables, root: str, version: str, split: str | None, names: list[str]
) -> set[str]:
    """Names of the scenes in `split` (all of `names` when None); an empty split raises."""
    chosen = set(
        names if split is None else splits_lib.split_scene_names(root, version, split, names)
    )
    if split is not None and not chosen:
        raise DataFormatError(
            f"split {split!r} of {tables.dir} selects no scene present in scene.json"
        )
    return chosen


def _scene_samples(tables: _Tables, scene: dict) -> Iterator[tuple[str, dict]]:
    """(token, record) of the scene's samples, from `first_sample_token` along `next`."""
    token = scene["first_sample_token"]
    referrer = f"scene {scene['token']} ({scene['name']}) first_sample_token"
    seen: set[str] = set()
    while token:
        if token in seen:  # a cycle would walk forever
            raise DataFormatError(
                f"{tables.dir}/sample.json: the `next` chain of scene {scene['name']} returns "
                f"to sample {token} ({referrer}): the chain has a cycle"
            )
        seen.add(token)
        sample = tables.get("sample", token, referrer=referrer)
        yield token, sample
        referrer = f"sample {token} next"
        token = sample["next"]


class _Lookups:
    """What the frames look up by token, built once from the tables.

    Key-frame sample_data by (sample, channel), annotations by sample, the detection label
    (-1: none) and index of each instance, the attribute index (-1: not one of
    ATTRIBUTE_NAMES) of each attribute, and the sensor -> ego pose `[4, 4]` of each
    calibrated sensor (on first use).
    """

    def __init__(self, tables: _Tables):
        self.tables = tables
        self.keyframes = _keyframe_sample_data(tables)
        self.annotations: dict[str, list[dict]] = {}
        for ann in tables.rows["sample_annotation"]:
            self.annotations.setdefault(ann["sample_token"], []).append(ann)
        self.instance_index = {r["token"]: i for i, r in enumerate(tables.rows["instance"])}
        self.attribute_index = {}
        for attr in tables.rows["attribute"]:
            self.attribute_index[attr["token"]] = (
                ATTRIBUTE_NAMES.index(attr["name"]) if attr["name"] in ATTRIBUTE_NAMES else -1
            )
        self.label_of_instance: dict[str, int] = {}
        for inst in tables.rows["instance"]:
            cat = tables.get(
                "category", inst["category_token"], referrer=f"instance {inst['token']}"
            )
            det = CATEGORY_TO_DETECTION.get(cat["name"])
            self.label_of_instance[inst["token"]] = -1 if det is None else CLASS_NAMES.index(det)
        self._sensor_pose: dict[str, np.ndarray] = {}  # calibrated_sensor token -> [4, 4]

    def vehicle_footprints(self, token: str) -> dict:
        """{'footprints' `[V, 4, 2]` global, 'is_car' `[V]` bool} of sample `token`'s
        vehicle.* boxes (any vehicle category, detection class or not)."""
        anns, cars = [], []
        for a in self.annotations.get(token, []):
            inst = self.tables.get(
                "instance", a["instance_token"], referrer=f"sample_annotation {a['token']}"
            )
            cat = self.tables.get(
                "category", inst["category_token"], referrer=f"instance {inst['token']}"
            )["name"]
            if cat.startswith("vehicle."):
                anns.append(a)
                cars.append(cat == "vehicle.car")
        numbers = self.tables.numbers
        return {
            "footprints": nuscenes_map.box_footprints(
                numbers("sample_annotation", anns, "translation", (3,)),
                numbers("sample_annotation", anns, "size", (3,)),
                numbers("sample_annotation", anns, "rotation", (4,)),
            ),
            "is_car": np.asarray(cars, bool),
        }

    def sample_time(self, token: str, referrer: str) -> float:
        """Seconds (the sample record's microseconds)."""
        sample = self.tables.get("sample", token, referrer=referrer)
        return 1e-6 * self.tables.numbers("sample", [sample], "timestamp", ())[0]

    def calibration(self, token: str, referrer: str) -> tuple[dict, np.ndarray]:
        """The calibrated_sensor record and its sensor -> ego transform `[4, 4]`."""
        record = self.tables.get("calibrated_sensor", token, referrer=referrer)
        if token not in self._sensor_pose:
            self._sensor_pose[token] = _record_transforms(
                self.tables, "calibrated_sensor", [record]
            )[0]
        return record, self._sensor_pose[token]

    def sensor_sample_data(self, token: str, cameras: tuple[str, ...]) -> list[dict]:
        """Key-frame sample_data of sample `token`: LIDAR_TOP, then `cameras` in order."""
        sds = []
        for channel in (LIDAR_NAME, *cameras):
            sd = self.keyframes.get((token, channel))
            if sd is None:
                raise DataFormatError(
                    f"{self.tables.path('sample_data')}: sample {token} has no key-frame "
                    f"{channel} record"
                )
            sds.append(sd)
        return sds

    def detection_annotations(self, token: str) -> list[dict]:
        """Annotations of sample `token` whose instance has a detection class."""
        anns = []
        for a in self.annotations.get(token, []):
            if a["instance_token"] not in self.label_of_instance:
                self.tables.get(
                    "instance", a["instance_token"], referrer=f"sample_annotation {a['token']}"
                )
            if self.label_of_instance[a["instance_token"]] >= 0:
                anns.append(a)
        return anns

    def velocity(self, ann: dict, ref: str) -> np.ndarray:
        """Devkit velocity `[3]` (global; NaN where unknown) from the `prev` / `next` boxes."""
        first = (
            self.tables.get("sample_annotation", ann["prev"], referrer=ref + " prev")
            if ann["prev"]
            else ann
        )
        last = (
            self.tables.get("sample_annotation", ann["next"], referrer=ref + " next")
            if ann["next"]
            else ann
        )
        return devkit_velocity(
            list(self.tables.numbers("sample_annotation", [first, last], "translation", (3,))),
            [
                self.sample_time(first["sample_token"], ref),
                self.sample_time(last["sample_token"], ref),
            ],
            bool(ann["prev"]),
            bool(ann["next"]),
        )

    def attribute(self, ann: dict, ref: str) -> int:
        """Index in ATTRIBUTE_NAMES of the annotation's last known attribute, else -1."""
        index = -1
        for attr_token in ann.get("attribute_tokens", []):
            if attr_token not in self.attribute_index:
                self.tables.get("attribute", attr_token, referrer=ref)
            if self.attribute_index[attr_token] >= 0:
                index = self.attribute_index[attr_token]
        return index


def _keyframe_sample_data(tables: _Tables) -> dict[tuple[str, str], dict]:
    """Key-frame sample_data records by (sample token, sensor channel)."""
    channel_of_cs = {}
    for cs in tables.rows["calibrated_sensor"]:
        sensor = tables.get(
            "sensor", cs["sensor_token"], referrer=f"calibrated_sensor {cs['token']}"
        )
        channel_of_cs[cs["token"]] = sensor["channel"]
    keyframes: dict[tuple[str, str], dict] = {}
    for sd in tables.rows["sample_data"]:
        if not sd.get("is_key_frame", False):
            continue
        cs_token = sd["calibrated_sensor_token"]
        if cs_token not in channel_of_cs:
            tables.get("calibrated_sensor", cs_token, referrer=f"sample_data {sd['token']}")
        keyframes[(sd["sample_token"], channel_of_cs[cs_token])] = sd
    return keyframes


def _keyframe(
    lookups: _Lookups,
    token: str,
    timestamp: np.float64,
    scene_id: np.int32,
    root: str,
    bev_frame: str,
    cameras: tuple[str, ...],
) -> tuple[dict, list[float]]:
    """Frame of sample `token` (no `can_bus` yet) and its LIDAR_TOP ego_pose quaternion."""
    tables = lookups.tables
    sds = lookups.sensor_sample_data(token, cameras)
    # Ego poses at the LiDAR time and at each camera's own time, in one batch.
    ego_records = [
        tables.get("ego_pose", sd["ego_pose_token"], referrer=f"sample_data {sd['token']}")
        for sd in sds
    ]
    ego2global = _record_transforms(tables, "ego_pose", ego_records)
    lidar_sd = sds[0]
    _, lidar2ego = lookups.calibration(
        lidar_sd["calibrated_sensor_token"], f"sample_data {lidar_sd['token']}"
    )
    bev2global = ego2global[0] @ lidar2ego if bev_frame == "lidar" else ego2global[0]
    lidar2img, paths, hws = _camera_projections(
        lookups, sds[1:], ego2global[1:], bev2global, root, cameras
    )
    gt = _ground_truth(lookups, lookups.detection_annotations(token), bev2global)
    frame = {
        "lidar2img": lidar2img.astype(np.float32),
        "bev2global": bev2global,
        "timestamp": timestamp,
        "scene_id": scene_id,
        "sample_token": token,
        "ego_translation": ego2global[0, :3, 3].copy(),  # the record's, verbatim
        **gt,
        "image_paths": paths,
        "image_hw": hws,
    }
    return frame, tables.numbers("ego_pose", ego_records[:1], "rotation", (4,))[0].tolist()


def _camera_projections(
    lookups: _Lookups,
    camera_sds: list[dict],
    ego2global: np.ndarray,
    bev2global: np.ndarray,
    root: str,
    cameras: tuple[str, ...],
) -> tuple[np.ndarray, list[str], list[tuple[int, int] | None]]:
    """`lidar2img [N, 4, 4] float64` (BEV frame -> pixels), image paths and (H, W) or None.

    `ego2global [N, 4, 4]` are the ego poses at each camera's own timestamp.
    """
    tables = lookups.tables
    global2bev = poses.invert_transform(bev2global)
    Ks, cam2bev, paths, hws = [], [], [], []
    for c, (cam, sd) in enumerate(zip(cameras, camera_sds, strict=True)):
        cs, cam2ego = lookups.calibration(
            sd["calibrated_sensor_token"], f"sample_data {sd['token']}"
        )
        K = np.asarray(tables.field("calibrated_sensor", cs, "camera_intrinsic"), np.float64)
        if K.shape != (3, 3):
            raise DataFormatError(
                f"{tables.path('calibrated_sensor')}: record {cs['token']} ({cam}) has "
                f"camera_intrinsic of shape {list(K.shape)}, expected [3, 3]"
            )
        Ks.append(K)
        cam2bev.append(global2bev @ ego2global[c] @ cam2ego)
        paths.append(os.path.join(root, sd["filename"]))
        hws.append(_image_hw(tables, sd))
    lidar2img = poses.lidar2img_from_calibration(np.stack(Ks), np.stack(cam2bev))
    return lidar2img, paths, hws


def _image_hw(tables: _Tables, sd: dict) -> tuple[int, int] | None:
    """(height, width) a camera's sample_data record gives, None where it gives none."""
    if not sd.get("height") and not sd.get("width"):
        return None
    try:
        return int(sd["height"]), int(sd["width"])
    except (KeyError, TypeError, ValueError):
        raise DataFormatError(
            f"{tables.path('sample_data')}: record {sd['token']!r} has height="
            f"{sd.get('height')!r} and width={sd.get('width')!r}, expected two integers"
        ) from None


def _ground_truth(lookups: _Lookups, anns: list[dict], bev2global: np.ndarray) -> dict:
    """The `gt_*` arrays of a frame: `gt_boxes [M, 9] float32` in the BEV frame of
    `bev2global`, `gt_labels` / `gt_attrs` / `gt_visibility` / `gt_num_pts` /
    `gt_instance [M] int32`."""
    tables = lookups.tables
    num = len(anns)
    translation = tables.numbers("sample_annotation", anns, "translation", (3,))
    size = tables.numbers("sample_annotation", anns, "size", (3,))
    rotation = poses.quat_to_matrix(tables.numbers("sample_annotation", anns, "rotation", (4,)))
    velocity = np.zeros((num, 3))
    labels = np.zeros(num, np.int32)
    attrs = np.full(num, -1, np.int32)
    vis = np.zeros(num, np.int32)
    num_pts = np.zeros(num, np.int32)
    inst = np.zeros(num, np.int32)
    for m, ann in enumerate(anns):
        ref = f"sample_annotation {ann['token']}"
        velocity[m] = lookups.velocity(ann, ref)
        labels[m] = lookups.label_of_instance[ann["instance_token"]]
        inst[m] = lookups.instance_index[ann["instance_token"]]
        attrs[m] = lookups.attribute(ann, ref)
        if ann.get("visibility_token"):
            # The visibility level is the visibility record's token ('1' .. '4').
            level = tables.get("visibility", ann["visibility_token"], referrer=ref)
            vis[m] = tables.integer("visibility", level, "token", referrer=ref)
        num_pts[m] = tables.integer("sample_annotation", ann, "num_lidar_pts", 0) + tables.integer(
            "sample_annotation", ann, "num_radar_pts", 0
        )
    boxes = global_boxes_to_bev(translation, size, rotation, velocity, bev2global)
    return {
        "gt_boxes": boxes.astype(np.float32),
        "gt_labels": labels,
        "gt_attrs": attrs,
        "gt_visibility": vis,
        "gt_num_pts": num_pts,
        "gt_instance": inst,
    }


# ------------------------------------------------------------------ writing
def _token(*parts) -> str:
    """A deterministic 32-hex-digit token (nuScenes style) from its parts."""
    return hashlib.md5("/".join(str(p) for p in parts).encode()).hexdigest()


def image_filename(scene_name: str, camera: str, time_us: int) -> str:
    """Path of a camera image relative to the root, in nuScenes' naming."""
    return f"samples/{camera}/{scene_name}__{camera}__{time_us}.jpg"


def write_sample_images(root: str, scene, rendered, jpegs: Sequence[bytes]) -> None:
    """Write the six JPEGs of one rendered synthetic keyframe under `root/samples/`."""
    for cam, time_us, data in zip(CAMERA_NAMES, rendered.camera_times_us, jpegs, strict=True):
        path = os.path.join(root, image_filename(scene.name, cam, time_us))
        os.makedirs(os.path.dirname(path), exist_ok=True)
        with open(path, "wb") as f:
            f.write(data)


def write_tables(root: str, version: str, results: Sequence[dict]) -> None:
    """Write the twelve nuScenes tables of rendered synthetic scenes to `root/version/`.

    `results` are the per-scene outputs of the synthetic generator: {'scene': summary
    (name, index, seed, rig, lidar2ego), 'samples': [RenderedSample]}. The LiDAR has a
    calibrated sensor and key-frame sample_data records (so the LiDAR-frame path works)
    but no point-cloud files.
    """
    out = {t: [] for t in TABLES}
    vocabulary = _vocabulary_rows(out)
    for result in results:
        _scene_rows(out, vocabulary, result["scene"], result["samples"])
    os.makedirs(os.path.join(root, version), exist_ok=True)
    for table, rows in out.items():
        with open(os.path.join(root, version, f"{table}.json"), "w") as f:
            json.dump(rows, f)


def _vocabulary_rows(out: dict[str, list[dict]]) -> dict[str, dict[str, str]]:
    """Append the sensor, category, attribute and visibility rows that all scenes share.

    Returns their tokens: {'sensor': channel -> token, 'category': detection class ->
    token, 'attribute': attribute name -> token}.
    """
    sensors = {name: _token("sensor", name) for name in (*CAMERA_NAMES, LIDAR_NAME)}
    for name, token in sensors.items():
        out["sensor"].append(
            {
                "token": token,
                "channel": name,
                "modality": "lidar" if name == LIDAR_NAME else "camera",
            }
        )
    categories = {}
    for i, det in enumerate(CLASS_NAMES):
        cat = DETECTION_TO_CATEGORY[det]
        categories[det] = _token("category", cat)
        out["category"].append(
            {"token": categories[det], "name": cat, "description": det, "index": i}
        )
    attributes = {}
    for name in ATTRIBUTE_NAMES:
        attributes[name] = _token("attribute", name)
        out["attribute"].append({"token": attributes[name], "name": name, "description": name})
    for level, text in VISIBILITY_LEVELS.items():
        out["visibility"].append(
            {
                "token": str(level),
                "level": text,
                "description": f"visibility of whole object is {text}",
            }
        )
    return {"sensor": sensors, "category": categories, "attribute": attributes}


def _scene_rows(
    out: dict[str, list[dict]], vocabulary: dict[str, dict[str, str]], scene: dict, samples
) -> None:
    """Append the log, calibrated_sensor and scene rows of one scene, then the sample,
    ego_pose, sample_data, sample_annotation and instance rows of its keyframes."""
    key = (scene["seed"], scene["name"])
    log_token = _token(*key, "log")
    out["log"].append(
        {
            "token": log_token,
            "logfile": scene["name"],
            "vehicle": "synthetic",
            "date_captured": "2018-08-01",
            "location": "synthetic-city",
        }
    )
    cs_tokens = _calibrated_sensor_rows(out, key, scene, vocabulary["sensor"])
    sample_tokens = [_token(*key, "sample", k) for k in range(len(samples))]
    scene_token = _token(*key, "scene")
    out["scene"].append(
        {
            "token": scene_token,
            "log_token": log_token,
            "nbr_samples": len(samples),
            "first_sample_token": sample_tokens[0],
            "last_sample_token": sample_tokens[-1],
            "name": scene["name"],
            "description": "synthetic",
        }
    )
    # The last row of each sensor channel / object, whose `next` the following one sets.
    prev_sd: dict[str, dict] = {}
    prev_ann: dict[int, dict] = {}
    instances: dict[int, dict] = {}
    h, w = scene["rig"]["image_hw"]
    for k, rs in enumerate(samples):
        out["sample"].append(
            {
                "token": sample_tokens[k],
                "timestamp": rs.lidar_time_us,
                "prev": sample_tokens[k - 1] if k > 0 else "",
                "next": sample_tokens[k + 1] if k + 1 < len(samples) else "",
                "scene_token": scene_token,
            }
        )
        _sample_data_rows(
            out, key, k, rs, scene["name"], sample_tokens[k], cs_tokens, (h, w), prev_sd
        )
        _annotation_rows(out, key, k, rs, sample_tokens[k], vocabulary, prev_ann, instances)
    out["instance"].extend(instances[i] for i in sorted(instances))


def _calibrated_sensor_rows(
    out: dict[str, list[dict]], key: tuple, scene: dict, sensors: dict[str, str]
) -> dict[str, str]:
    """Append the scene's calibrated_sensor rows (cameras, then the LiDAR without
    intrinsics); returns their tokens by channel."""
    rig = scene["rig"]
    cs_tokens = {}
    for c, cam in enumerate(CAMERA_NAMES):
        cs_tokens[cam] = _token(*key, "cs", cam)
        pose = rig["cam2ego"][c]
        out["calibrated_sensor"].append(
            {
                "token": cs_tokens[cam],
                "sensor_token": sensors[cam],
                "translation": pose[:3, 3].tolist(),
                "rotation": poses.matrix_to_quat(pose[:3, :3]).tolist(),
                "camera_intrinsic": rig["K"][c].tolist(),
            }
        )
    cs_tokens[LIDAR_NAME] = _token(*key, "cs", LIDAR_NAME)
    lidar2ego = scene["lidar2ego"]
    out["calibrated_sensor"].append(
        {
            "token": cs_tokens[LIDAR_NAME],
            "sensor_token": sensors[LIDAR_NAME],
            "translation": lidar2ego[:3, 3].tolist(),
            "rotation": poses.matrix_to_quat(lidar2ego[:3, :3]).tolist(),
            "camera_intrinsic": [],
        }
    )
    return cs_tokens


def _sample_data_rows(
    out: dict[str, list[dict]],
    key: tuple,
    k: int,
    rs,
    scene_name: str,
    sample_token: str,
    cs_tokens: dict[str, str],
    image_hw: tuple[int, int],
    prev_sd: dict[str, dict],
) -> None:
    """Append the ego_pose and key-frame sample_data rows of keyframe `k` (LiDAR, then
    cameras at their own times), linking each channel's `prev` / `next`."""
    h, w = image_hw
    channels = [(LIDAR_NAME, rs.lidar_time_us, rs.lidar_ego2global, None)]
    for c, cam in enumerate(CAMERA_NAMES):
        fname = image_filename(scene_name, cam, rs.camera_times_us[c])
        channels.append((cam, rs.camera_times_us[c], rs.camera_ego2global[c], fname))
    for channel, time_us, pose, fname in channels:
        sd_token = _token(*key, "sd", k, channel)
        ep_token = _token(*key, "ego_pose", k, channel)
        out["ego_pose"].append(
            {
                "token": ep_token,
                "timestamp": time_us,
                "rotation": poses.matrix_to_quat(pose[:3, :3]).tolist(),
                "translation": pose[:3, 3].tolist(),
            }
        )
        is_cam = fname is not None
        record = {
            "token": sd_token,
            "sample_token": sample_token,
            "ego_pose_token": ep_token,
            "calibrated_sensor_token": cs_tokens[channel],
            "timestamp": time_us,
            "fileformat": "jpg" if is_cam else "pcd",
            "is_key_frame": True,
            "height": h if is_cam else 0,
            "width": w if is_cam else 0,
            "filename": fname
            if is_cam
            else f"samples/{LIDAR_NAME}/{scene_name}__{LIDAR_NAME}__{time_us}.pcd.bin",
            "prev": prev_sd[channel]["token"] if channel in prev_sd else "",
            "next": "",
        }
        if channel in prev_sd:
            prev_sd[channel]["next"] = sd_token
        prev_sd[channel] = record
        out["sample_data"].append(record)


def _annotation_rows(
    out: dict[str, list[dict]],
    key: tuple,
    k: int,
    rs,
    sample_token: str,
    vocabulary: dict[str, dict[str, str]],
    prev_ann: dict[int, dict],
    instances: dict[int, dict],
) -> None:
    """Append the sample_annotation rows of keyframe `k`, linking each object's `prev` /
    `next`, and count them into `instances` (object id -> instance row)."""
    # Boxes only yaw: their quaternions directly, with w >= 0 as matrix_to_quat gives.
    yaw_quats = poses.yaw_to_quat(np.asarray(rs.yaw, np.float64)).reshape(-1, 4)
    yaw_quats *= np.where(yaw_quats[:, :1] < 0, -1.0, 1.0)
    attributes, categories = vocabulary["attribute"], vocabulary["category"]
    for m in range(len(rs.instance)):
        obj = int(rs.instance[m])
        ann_token = _token(*key, "ann", k, obj)
        inst_token = _token(*key, "instance", obj)
        attr = int(rs.attribute[m])
        record = {
            "token": ann_token,
            "sample_token": sample_token,
            "instance_token": inst_token,
            "visibility_token": str(int(rs.visibility[m])),
            "attribute_tokens": [attributes[ATTRIBUTE_NAMES[attr]]] if attr >= 0 else [],
            "translation": rs.translation[m].tolist(),
            "size": rs.size_wlh[m].tolist(),
            "rotation": yaw_quats[m].tolist(),
            "prev": prev_ann[obj]["token"] if obj in prev_ann else "",
            "next": "",
            "num_lidar_pts": int(rs.num_lidar_pts[m]),
            "num_radar_pts": int(rs.num_radar_pts[m]),
        }
        if obj in prev_ann:
            prev_ann[obj]["next"] = ann_token
        prev_ann[obj] = record
        out["sample_annotation"].append(record)
        if obj not in instances:
            instances[obj] = {
                "token": inst_token,
                "category_token": categories[CLASS_NAMES[int(rs.label[m])]],
                "nbr_annotations": 0,
                "first_annotation_token": ann_token,
                "last_annotation_token": ann_token,
            }
        instances[obj]["nbr_annotations"] += 1
        instances[obj]["last_annotation_token"] = ann_token
