"""Waymo Open Dataset v2 (Parquet) frames in the DESIGN.md frame contract.

On disk (the release's own layout; one Parquet file per context = segment):

    <root>/training/<component>/<context>.parquet      (split 'train')
    <root>/validation/<component>/<context>.parquet    (split 'val')

Components read (column names as the v2 `component.py` flattens them):
  camera_image        key.segment_context_name, key.frame_timestamp_micros,
                      key.camera_name (int8, 1..5), [CameraImageComponent].image (JPEG)
  camera_calibration  key.segment_context_name, key.camera_name,
                      [CameraCalibrationComponent].intrinsic.{f_u, f_v, c_u, c_v, k1, k2,
                      p1, p2, k3} (float64), .extrinsic.transform (16 float64, row-major,
                      camera -> vehicle), .width, .height (int32)
  vehicle_pose        key.*, [VehiclePoseComponent].world_from_vehicle.transform (16)
  lidar_box           key.*, key.laser_object_id, [LiDARBoxComponent].box.center.{x,y,z},
                      .box.size.{x,y,z} (x = length, y = width), .box.heading, .type,
                      .num_lidar_points_in_box; optional .speed.{x,y} and
                      .difficulty_level.detection
  optional, for visibility: projected_lidar_box (one row per (object, camera) where the
  box projects into that camera) or lidar_camera_synced_box
  ([LiDARCameraSyncedBoxComponent].most_visible_camera_name).

Frames (what `WaymoSource[i]` returns), BEV frame = the vehicle frame of that frame
(x forward, y left, z up):
  images `[5, H, W, 3] uint8` (cameras FRONT, FRONT_LEFT, FRONT_RIGHT, SIDE_LEFT,
  SIDE_RIGHT; the shorter side cameras are zero-padded at the bottom to the tallest, which
  moves no pixel; undistorted to their pinhole K when `undistort`),
  lidar2img `[5, 4, 4] float32` = K @ P @ inv(extrinsic): Waymo camera axes (x forward,
  y left, z up) -> pinhole axes (x right, y down, z forward) by P, then the intrinsics;
  bev2global `[4, 4] float64` = world_from_vehicle; can_bus `[18]`; timestamp `[]` s
  since the context's first frame; scene_id `[]` (context index); sample_token
  '<context>:<timestamp_micros>'; ego_translation `[3]`;
  gt_boxes `[M, 9] float32` (x, y, z, w = size.y, l = size.x, h = size.z, yaw = heading,
  vx, vy from speed, NaN without it), gt_labels (SPEC 6 index: vehicle -> 'car',
  pedestrian -> 'pedestrian', cyclist -> 'bicycle'), gt_attrs (-1), gt_visibility (0:
  no nuScenes visibility level), gt_num_cams (cameras that see the box), gt_num_pts
  (LiDAR points), gt_instance,
  gt_difficulty (Waymo level 1 / 2: the label's, raised to 2 with <= 5 points, as the
  toolkit).

Writing (the reader's inverse, as mcap_io keeps its writers beside the reader):
`WaymoContextWriter` writes one context of the components above from `WaymoCamera`
calibrations and per-frame images, poses and `WaymoBoxes`; `SceneWaymoWriter` writes a
synthetic scene through it (`generate_synthetic(formats=('waymo',))`: five of the six
cameras, the ego frame as the vehicle frame, 2 Hz keyframes as consecutive frames).

The paper's setting (`config.waymo_config`): vehicles only, boxes seen by no camera
removed, every 5th frame of the training contexts. Errors (`DataFormatError`) name the
file and what was expected: a missing folder or file, a file that is not Parquet, a
missing column, a camera without calibration or image.
"""

from __future__ import annotations

import dataclasses
import functools
import math
import os
from collections.abc import Sequence

import cv2
import numpy as np

from bevjax import poses
from bevjax.data.common import (
    CLASS_NAMES,
    DataFormatError,
    can_bus_in_layout,
    check_can_bus_layout,
    decode_jpeg,
)

# camera_image.CameraName, in bevjax's camera-axis order.
CAMERA_IDS = {"FRONT": 1, "FRONT_LEFT": 2, "FRONT_RIGHT": 3, "SIDE_LEFT": 4, "SIDE_RIGHT": 5}
WAYMO_CAMERAS = tuple(CAMERA_IDS)
# box.BoxType -> SPEC 6 class (TYPE_SIGN and TYPE_UNKNOWN are no detection targets).
TYPE_VEHICLE, TYPE_PEDESTRIAN, TYPE_CYCLIST = 1, 2, 4
TYPE_TO_CLASS = {TYPE_VEHICLE: "car", TYPE_PEDESTRIAN: "pedestrian", TYPE_CYCLIST: "bicycle"}
SPLIT_DIRS = {
    "train": "training",
    "training": "training",
    "val": "validation",
    "validation": "validation",
    "test": "testing",
    "testing": "testing",
}
# The toolkit's LEVEL_2 rule: a box with at most this many LiDAR points is LEVEL_2.
LEVEL_2_MAX_POINTS = 5

KEY_CONTEXT = "key.segment_context_name"
KEY_TIME = "key.frame_timestamp_micros"
KEY_CAMERA = "key.camera_name"
KEY_OBJECT = "key.laser_object_id"
IMAGE = "[CameraImageComponent].image"
_CAL = "[CameraCalibrationComponent]"
INTRINSIC = tuple(f"{_CAL}.intrinsic.{k}" for k in ("f_u", "f_v", "c_u", "c_v"))
DISTORTION = tuple(f"{_CAL}.intrinsic.{k}" for k in ("k1", "k2", "p1", "p2", "k3"))
EXTRINSIC = f"{_CAL}.extrinsic.transform"
WIDTH, HEIGHT = f"{_CAL}.width", f"{_CAL}.height"
POSE = "[VehiclePoseComponent].world_from_vehicle.transform"
_BOX = "[LiDARBoxComponent]"
BOX_CENTER = tuple(f"{_BOX}.box.center.{a}" for a in "xyz")
BOX_SIZE = tuple(f"{_BOX}.box.size.{a}" for a in "xyz")
BOX_HEADING = f"{_BOX}.box.heading"
BOX_TYPE = f"{_BOX}.type"
BOX_POINTS = f"{_BOX}.num_lidar_points_in_box"
BOX_SPEED = tuple(f"{_BOX}.speed.{a}" for a in "xy")
BOX_DIFFICULTY = f"{_BOX}.difficulty_level.detection"
SYNCED_CAMERA = "[LiDARCameraSyncedBoxComponent].most_visible_camera_name"

# Waymo camera axes (x forward, y left, z up) -> pinhole axes (x right, y down, z forward).
WAYMO_TO_PINHOLE = np.array(
    [[0.0, -1.0, 0.0, 0.0], [0.0, 0.0, -1.0, 0.0], [1.0, 0.0, 0.0, 0.0], [0.0, 0.0, 0.0, 1.0]]
)


# ------------------------------------------------------------------ Parquet files
def component_path(root: str, split_dir: str, component: str, context: str) -> str:
    return os.path.join(root, split_dir, component, f"{context}.parquet")


def read_component(path: str, columns: Sequence[str], optional: Sequence[str] = ()):
    """The `columns` (and those of `optional` the file has) of the Parquet file at `path`
    as a pyarrow Table; `DataFormatError` naming the file when it is missing, not Parquet,
    or lacks a required column."""
    import pyarrow.parquet as pq

    if not os.path.isfile(path):
        raise DataFormatError(
            f"missing Waymo v2 file {path} (expected <root>/<split>/<component>/<context>.parquet)"
        )
    with open(path, "rb") as f:
        magic = f.read(4)
    if magic != b"PAR1":
        raise DataFormatError(f"{path}: not a Parquet file (it does not start with 'PAR1')")
    try:
        names = set(pq.read_schema(path).names)
    except Exception as e:  # pyarrow raises several types for damaged files
        raise DataFormatError(f"{path}: cannot read the Parquet schema ({e})") from e
    missing = [c for c in columns if c not in names]
    if missing:
        raise DataFormatError(
            f"{path}: no column {missing[0]!r} (a Waymo v2 "
            f"{os.path.basename(os.path.dirname(path))} file has {', '.join(columns)})"
        )
    wanted = list(columns) + [c for c in optional if c in names]
    try:
        return pq.read_table(path, columns=wanted)
    except Exception as e:
        raise DataFormatError(f"{path}: cannot read columns {wanted} ({e})") from e


def _numbers(table, column: str, path: str) -> np.ndarray:
    """`[R] float64` of a numeric column, nulls as NaN."""
    import pyarrow as pa

    try:
        values = table.column(column).cast(pa.float64())
    except (pa.ArrowInvalid, pa.ArrowNotImplementedError) as e:
        kind = table.schema.field(column).type
        raise DataFormatError(f"{path}: column {column!r} is {kind}, expected numbers") from e
    return np.asarray(values.to_numpy(zero_copy_only=False), np.float64)


def _matrices(table, column: str, path: str) -> np.ndarray:
    """`[R, 4, 4] float64` of a column of flattened row-major 4x4 transforms."""
    import pyarrow.compute as pc

    array = table.column(column).combine_chunks()
    try:
        lengths = pc.list_value_length(array).to_numpy(zero_copy_only=False)
        flat = pc.list_flatten(array).to_numpy(zero_copy_only=False)
    except Exception as e:
        raise DataFormatError(f"{path}: column {column!r} is not a list of 16 numbers") from e
    if np.any(lengths != 16):
        raise DataFormatError(
            f"{path}: column {column!r} has a transform of {int(lengths[lengths != 16][0])} "
            "values, expected 16 (a row-major 4x4 matrix)"
        )
    return np.asarray(flat, np.float64).reshape(-1, 4, 4)


def _camera_ids(table, path: str) -> np.ndarray:
    """key.camera_name as `[R] int` (int8 in the release; enum names accepted)."""
    values = table.column(KEY_CAMERA).to_pylist()
    out = []
    for v in values:
        if isinstance(v, str):
            v = CAMERA_IDS.get(v, int(v) if v.isdigit() else -1)
        out.append(-1 if v is None else int(v))
    out = np.asarray(out, np.int64)
    if np.any((out < 1) | (out > 5)):
        raise DataFormatError(
            f"{path}: key.camera_name {values[np.argmax((out < 1) | (out > 5))]!r}"
            " is not a camera (1..5 = FRONT .. SIDE_RIGHT)"
        )
    return out


# ------------------------------------------------------------------ geometry
def camera_lidar2img(K: np.ndarray, extrinsic: np.ndarray) -> np.ndarray:
    """BEV (= vehicle) frame -> pixels `[..., 4, 4]` from intrinsics `K [..., 3, 3]` and the
    camera -> vehicle `extrinsic [..., 4, 4]` of Waymo camera axes."""
    cam2vehicle = np.asarray(extrinsic, np.float64) @ WAYMO_TO_PINHOLE.T  # pinhole -> vehicle
    return poses.lidar2img_from_calibration(K, cam2vehicle)


def boxes_from_columns(
    center: np.ndarray, size_lwh: np.ndarray, heading: np.ndarray, speed_xy: np.ndarray
) -> np.ndarray:
    """Waymo boxes -> the contract's `[M, 9]` (x, y, z, w, l, h, yaw, vx, vy).

    Waymo's size.x is the length along the heading, size.y the width: w = size.y,
    l = size.x, so the length axis stays along (cos yaw, sin yaw)."""
    m = len(heading)
    boxes = np.empty((m, 9), np.float64)
    boxes[:, 0:3] = center
    boxes[:, 3] = size_lwh[:, 1]
    boxes[:, 4] = size_lwh[:, 0]
    boxes[:, 5] = size_lwh[:, 2]
    boxes[:, 6] = heading
    boxes[:, 7:9] = speed_xy
    return boxes


def visible_by_projection(
    boxes: np.ndarray, lidar2img: np.ndarray, image_hw: Sequence[tuple[int, int]]
) -> np.ndarray:
    """`[M, N] bool`: a corner or the centre of box m lands in front of camera n and inside
    its image (pinhole, no occlusion) — the fallback when no projected-box component exists."""
    if len(boxes) == 0:
        return np.zeros((0, len(lidar2img)), bool)
    points = np.concatenate([poses.box_corners(boxes[:, :7]), boxes[:, None, :3]], axis=1)
    homo = np.concatenate([points, np.ones((*points.shape[:2], 1))], axis=-1)  # [M, 9, 4]
    cam = np.einsum("nij,mpj->mnpi", lidar2img, homo)  # [M, N, 9, 4]
    depth = cam[..., 2]
    uv = cam[..., :2] / np.maximum(depth, 1e-5)[..., None]
    hw = np.asarray(image_hw, np.float64)  # [N, 2]
    inside = (
        (depth > 1e-5)
        & (uv[..., 0] >= 0)
        & (uv[..., 0] < hw[None, :, None, 1])
        & (uv[..., 1] >= 0)
        & (uv[..., 1] < hw[None, :, None, 0])
    )
    return inside.any(axis=2)


@functools.lru_cache(maxsize=16)
def _undistort_maps(K: tuple, D: tuple, hw: tuple[int, int]) -> tuple[np.ndarray, np.ndarray]:
    """OpenCV remap tables of the pinhole-K image of a camera with distortion D (Waymo's
    k1, k2, p1, p2, k3 follow OpenCV's definition)."""
    K3 = np.asarray(K, np.float64).reshape(3, 3)
    return cv2.initUndistortRectifyMap(
        K3, np.asarray(D, np.float64), None, K3, (hw[1], hw[0]), cv2.CV_32FC1
    )


def undistort(image: np.ndarray, K: np.ndarray, D: np.ndarray) -> np.ndarray:
    """`[H, W, 3]` image resampled to the pinhole camera K (the one lidar2img uses)."""
    if not np.any(D):
        return image
    map_x, map_y = _undistort_maps(
        tuple(np.asarray(K).ravel().tolist()), tuple(np.asarray(D).tolist()), image.shape[:2]
    )
    return cv2.remap(image, map_x, map_y, cv2.INTER_LINEAR, borderMode=cv2.BORDER_CONSTANT)


# ------------------------------------------------------------------ the source
class WaymoSource:
    """Random-access frames of a Waymo v2 split (`len`, `[i]`, `annotations(i)`).

    Args:
      root: the dataset root (holds `training/`, `validation/`).
      split: 'train' / 'training', 'val' / 'validation', 'test' / 'testing', or None
        (every split folder present).
      frame_interval: keep every n-th frame of each context (the paper: 5 for training).
      classes: 'vehicle' (the paper) or 'all' (vehicle, pedestrian, cyclist).
      visible_only: drop boxes no camera sees (the paper, train and val).
      undistort: resample the images to the pinhole K of lidar2img.
      cameras: Waymo camera names, in the order of the frame's camera axis.
      contexts: only these context names (default: every file of camera_image/).
      can_bus_layout: 'relative' or 'reference' (`common.CAN_BUS_LAYOUTS`).
    """

    def __init__(
        self,
        root: str,
        split: str | None = "train",
        *,
        frame_interval: int = 1,
        classes: str = "vehicle",
        visible_only: bool = True,
        undistort: bool = True,
        cameras: Sequence[str] = WAYMO_CAMERAS,
        contexts: Sequence[str] | None = None,
        can_bus_layout: str = "relative",
    ):
        if classes not in ("vehicle", "all"):
            raise ValueError(f"classes must be 'vehicle' or 'all', got {classes!r}")
        unknown = [c for c in cameras if c not in CAMERA_IDS]
        if unknown:
            raise ValueError(f"unknown Waymo camera {unknown[0]!r} (one of {WAYMO_CAMERAS})")
        if int(frame_interval) < 1:
            raise ValueError(f"frame_interval must be >= 1, got {frame_interval!r}")
        if not os.path.isdir(root):
            raise DataFormatError(f"Waymo root {root} is not a directory")
        if split is None:
            split_dirs = [d for d in ("training", "validation") if os.path.isdir(f"{root}/{d}")]
            if not split_dirs:
                raise DataFormatError(f"{root}: no training/ or validation/ folder (Waymo v2)")
        elif split in SPLIT_DIRS:
            split_dirs = [SPLIT_DIRS[split]]
        else:
            raise ValueError(f"unknown Waymo split {split!r} (one of {sorted(SPLIT_DIRS)})")
        self.root, self.split = root, split
        self.cameras = tuple(cameras)
        self.camera_ids = tuple(CAMERA_IDS[c] for c in self.cameras)
        self.classes, self.visible_only, self.undistort = classes, visible_only, undistort
        self.can_bus_layout = check_can_bus_layout(can_bus_layout)
        self._frames: list[dict] = []
        self._instances: dict[str, int] = {}
        scene = 0
        for split_dir in split_dirs:
            image_dir = os.path.join(root, split_dir, "camera_image")
            if not os.path.isdir(image_dir):
                raise DataFormatError(
                    f"missing Waymo v2 folder {image_dir} (expected <root>/{split_dir}/"
                    "camera_image/<context>.parquet)"
                )
            names = sorted(
                f[: -len(".parquet")] for f in os.listdir(image_dir) if f.endswith(".parquet")
            )
            if contexts is not None:
                names = [n for n in names if n in set(contexts)]
            for context in names:
                frames = self._index_context(split_dir, context, scene)
                self._frames.extend(frames[:: int(frame_interval)])
                scene += 1
        if not self._frames:
            raise DataFormatError(f"{root}: no Waymo v2 frames in {split_dirs}")
        self.scene_ids = np.asarray([f["scene_id"] for f in self._frames], np.int32)
        self.timestamps = np.asarray([f["timestamp"] for f in self._frames], np.float64)
        self.sample_tokens = [f["sample_token"] for f in self._frames]
        can_bus = can_bus_in_layout(
            self.can_bus_layout,
            bev2global=np.stack([f["bev2global"] for f in self._frames]),
            timestamps=self.timestamps,
            scene_ids=self.scene_ids,
            ego_translations=np.stack([f["ego_translation"] for f in self._frames]),
            ego_quaternions_wxyz=np.stack(
                [poses.matrix_to_quat(f["bev2global"][:3, :3]) for f in self._frames]
            ),
        )
        for f, c in zip(self._frames, can_bus, strict=True):
            f["can_bus"] = c

    def __len__(self) -> int:
        return len(self._frames)

    # ---------------------------------------------------------------- indexing
    def _calibration(self, split_dir: str, context: str) -> dict:
        path = component_path(self.root, split_dir, "camera_calibration", context)
        table = read_component(
            path, [KEY_CAMERA, *INTRINSIC, *DISTORTION, EXTRINSIC, WIDTH, HEIGHT]
        )
        ids = _camera_ids(table, path)
        f_u, f_v, c_u, c_v = (_numbers(table, c, path) for c in INTRINSIC)
        D = np.stack([_numbers(table, c, path) for c in DISTORTION], -1)
        extrinsic = _matrices(table, EXTRINSIC, path)
        width, height = _numbers(table, WIDTH, path), _numbers(table, HEIGHT, path)
        out = {"K": [], "D": [], "extrinsic": [], "hw": []}
        for name, cam in zip(self.cameras, self.camera_ids, strict=True):
            rows = np.flatnonzero(ids == cam)
            if len(rows) != 1:
                raise DataFormatError(
                    f"{path}: {len(rows)} calibration rows for camera {name} "
                    f"(key.camera_name={cam}), expected 1"
                )
            r = rows[0]
            out["K"].append(np.array([[f_u[r], 0, c_u[r]], [0, f_v[r], c_v[r]], [0, 0, 1.0]]))
            out["D"].append(np.nan_to_num(D[r]))
            out["extrinsic"].append(extrinsic[r])
            out["hw"].append((int(height[r]), int(width[r])))
        return {k: (np.stack(v) if k != "hw" else v) for k, v in out.items()}

    def _index_context(self, split_dir: str, context: str, scene_id: int) -> list[dict]:
        """The frames of one context (time order), without images and can_bus."""
        cal = self._calibration(split_dir, context)
        lidar2img = camera_lidar2img(cal["K"], cal["extrinsic"])  # [N, 4, 4]

        image_path = component_path(self.root, split_dir, "camera_image", context)
        keys = read_component(image_path, [KEY_TIME, KEY_CAMERA])
        image_times = keys.column(KEY_TIME).to_numpy().astype(np.int64)
        image_cams = _camera_ids(keys, image_path)
        row_of = {
            (int(t), int(c)): r
            for r, (t, c) in enumerate(zip(image_times, image_cams, strict=True))
        }

        pose_path = component_path(self.root, split_dir, "vehicle_pose", context)
        pose_table = read_component(pose_path, [KEY_TIME, POSE])
        pose_of = dict(
            zip(
                pose_table.column(KEY_TIME).to_numpy().astype(np.int64).tolist(),
                _matrices(pose_table, POSE, pose_path),
                strict=True,
            )
        )
        boxes_of = self._boxes(split_dir, context)
        visible_of = self._visibility(split_dir, context)

        frames = []
        times = sorted(set(image_times.tolist()))
        for t in times:
            missing = [
                n
                for n, c in zip(self.cameras, self.camera_ids, strict=True)
                if (t, c) not in row_of
            ]
            if missing:
                raise DataFormatError(
                    f"{image_path}: frame {t} has no image of camera {missing[0]} "
                    f"(key.camera_name={CAMERA_IDS[missing[0]]})"
                )
            if t not in pose_of:
                raise DataFormatError(
                    f"{pose_path}: no vehicle pose of frame {t} (in camera_image)"
                )
            bev2global = pose_of[t]
            gt = boxes_of.get(t) or _empty_boxes()
            seen = self._seen_cameras(gt, visible_of, t, lidar2img, cal["hw"])
            keep = np.ones(len(gt["boxes"]), bool)
            if self.visible_only:
                keep &= seen > 0
            frames.append(
                {
                    "lidar2img": lidar2img.astype(np.float32),
                    "bev2global": bev2global,
                    "timestamp": np.float64(1e-6 * (t - times[0])),
                    "scene_id": np.int32(scene_id),
                    "sample_token": f"{context}:{t}",
                    "ego_translation": bev2global[:3, 3].copy(),
                    "gt_boxes": gt["boxes"][keep].astype(np.float32),
                    "gt_labels": gt["labels"][keep],
                    "gt_attrs": np.full(int(keep.sum()), -1, np.int32),
                    # nuScenes visibility levels do not exist here (0 = unknown).
                    "gt_visibility": np.zeros(int(keep.sum()), np.int32),
                    "gt_num_cams": seen[keep].astype(np.int32),
                    "gt_num_pts": gt["num_pts"][keep],
                    "gt_instance": np.asarray(
                        [
                            self._instances.setdefault(f"{context}:{o}", len(self._instances))
                            for o in np.asarray(gt["object_ids"], object)[keep]
                        ],
                        np.int32,
                    ).reshape(-1),
                    "gt_difficulty": gt["difficulty"][keep],
                    "_image": (image_path, [row_of[(t, c)] for c in self.camera_ids]),
                    "_undistort": (cal["K"], cal["D"], cal["hw"]),
                }
            )
        return frames

    def _boxes(self, split_dir: str, context: str) -> dict[int, dict]:
        """{frame time: {'boxes' [M, 9], 'labels', 'num_pts', 'difficulty' [M] int32,
        'object_ids' [M]}} of the chosen classes."""
        path = component_path(self.root, split_dir, "lidar_box", context)
        table = read_component(
            path,
            [KEY_TIME, KEY_OBJECT, *BOX_CENTER, *BOX_SIZE, BOX_HEADING, BOX_TYPE, BOX_POINTS],
            optional=[*BOX_SPEED, BOX_DIFFICULTY],
        )
        names = set(table.column_names)
        n = table.num_rows
        center = np.stack([_numbers(table, c, path) for c in BOX_CENTER], -1)
        size = np.stack([_numbers(table, c, path) for c in BOX_SIZE], -1)
        heading = _numbers(table, BOX_HEADING, path)
        speed = np.full((n, 2), np.nan)
        if all(c in names for c in BOX_SPEED):
            speed = np.stack([_numbers(table, c, path) for c in BOX_SPEED], -1)
        box_type = _numbers(table, BOX_TYPE, path)
        points = np.nan_to_num(_numbers(table, BOX_POINTS, path)).astype(np.int32)
        level = np.ones(n, np.int32)
        if BOX_DIFFICULTY in names:
            level = np.maximum(np.nan_to_num(_numbers(table, BOX_DIFFICULTY, path)), 1)
        level = np.where(points <= LEVEL_2_MAX_POINTS, 2, level).astype(np.int32)
        wanted = {TYPE_VEHICLE: "car"} if self.classes == "vehicle" else TYPE_TO_CLASS
        label = np.asarray(
            [CLASS_NAMES.index(wanted[int(t)]) if t in wanted else -1 for t in box_type], np.int32
        )
        boxes = boxes_from_columns(center, size, heading, speed)
        times = table.column(KEY_TIME).to_numpy().astype(np.int64)
        objects = np.asarray(table.column(KEY_OBJECT).to_pylist(), object)
        out = {}
        for t in np.unique(times):
            rows = np.flatnonzero((times == t) & (label >= 0))
            out[int(t)] = {
                "boxes": boxes[rows],
                "labels": label[rows],
                "num_pts": points[rows],
                "difficulty": level[rows],
                "object_ids": objects[rows],
            }
        return out

    def _visibility(self, split_dir: str, context: str) -> dict | None:
        """{(frame time, object id): cameras seeing it} from projected_lidar_box, else
        {(time, id): 1 or 0} from lidar_camera_synced_box, else None (project)."""
        path = component_path(self.root, split_dir, "projected_lidar_box", context)
        if os.path.isfile(path):
            table = read_component(path, [KEY_TIME, KEY_OBJECT, KEY_CAMERA])
            cams = _camera_ids(table, path)
            out: dict = {}
            for t, o, c in zip(
                table.column(KEY_TIME).to_pylist(),
                table.column(KEY_OBJECT).to_pylist(),
                cams,
                strict=True,
            ):
                if int(c) in self.camera_ids:
                    out[(int(t), o)] = out.get((int(t), o), 0) + 1
            return out
        path = component_path(self.root, split_dir, "lidar_camera_synced_box", context)
        if os.path.isfile(path):
            table = read_component(path, [KEY_TIME, KEY_OBJECT, SYNCED_CAMERA])
            cams = np.nan_to_num(_numbers(table, SYNCED_CAMERA, path)).astype(int)
            return {
                (int(t), o): int(int(c) in self.camera_ids)
                for t, o, c in zip(
                    table.column(KEY_TIME).to_pylist(),
                    table.column(KEY_OBJECT).to_pylist(),
                    cams,
                    strict=True,
                )
            }
        return None

    def _seen_cameras(self, gt, visible_of, t, lidar2img, hw) -> np.ndarray:
        """`[M] int`: cameras that see each box (the components', else by projection)."""
        if visible_of is None:
            return visible_by_projection(gt["boxes"], lidar2img, hw).sum(axis=1)
        return np.asarray([visible_of.get((t, o), 0) for o in gt["object_ids"]], np.int64)

    # ---------------------------------------------------------------- reading
    def annotations(self, index: int) -> dict:
        """Frame `index` without `images` (no decoding)."""
        if not 0 <= index < len(self._frames):
            raise IndexError(f"frame index {index} out of range [0, {len(self._frames)})")
        return {k: v for k, v in self._frames[index].items() if not k.startswith("_")}

    def __getitem__(self, index: int) -> dict:
        frame = self.annotations(index)
        path, rows = self._frames[index]["_image"]
        K, D, hws = self._frames[index]["_undistort"]
        data = _read_rows(path, tuple(rows))
        images = []
        for c, (blob, hw) in enumerate(zip(data, hws, strict=True)):
            image = decode_jpeg(
                blob,
                name=f"{path} (frame {frame['sample_token']}, {self.cameras[c]})",
                expected_hw=hw,
            )
            images.append(undistort(image, K[c], D[c]) if self.undistort else image)
        height, width = max(h for h, _ in hws), max(w for _, w in hws)
        stacked = np.zeros((len(images), height, width, 3), np.uint8)
        for c, image in enumerate(images):  # bottom / right zero padding moves no pixel
            stacked[c, : image.shape[0], : image.shape[1]] = image
        frame["images"] = stacked
        return frame


def _empty_boxes() -> dict:
    z = np.zeros(0, np.int32)
    return {"boxes": np.zeros((0, 9)), "labels": z, "num_pts": z, "difficulty": z, "object_ids": []}


def _read_rows(path: str, rows: tuple[int, ...]) -> list[bytes]:
    """The image bytes of `rows` of a camera_image file, reading only the row groups that
    hold them (the last two row groups read are kept: consecutive frames share them)."""
    starts = _row_group_starts(path)
    out = []
    for r in rows:
        g = int(np.searchsorted(starts, r, side="right") - 1)
        out.append(_row_group_images(path, g)[r - int(starts[g])])
    return out


@functools.lru_cache(maxsize=64)
def _row_group_starts(path: str) -> np.ndarray:
    """`[G] int64` first row of each row group of a Parquet file."""
    import pyarrow.parquet as pq

    meta = pq.ParquetFile(path).metadata
    sizes = [meta.row_group(g).num_rows for g in range(meta.num_row_groups)]
    return np.concatenate([[0], np.cumsum(sizes)[:-1]]).astype(np.int64)


@functools.lru_cache(maxsize=2)
def _row_group_images(path: str, group: int) -> list[bytes]:
    """The image bytes of row group `group` of a camera_image file."""
    import pyarrow.parquet as pq

    return pq.ParquetFile(path).read_row_group(group, columns=[IMAGE]).column(IMAGE).to_pylist()


# ------------------------------------------------------------------ the writer
VISIBILITY_COMPONENTS = ("projected", "synced", "both", "none")


@dataclasses.dataclass(frozen=True)
class WaymoCamera:
    """One camera of a context's calibration, in Waymo's conventions.

    camera_id: camera_image.CameraName (1..5 = FRONT .. SIDE_RIGHT).
    K: `[3, 3]` pinhole intrinsics (f_u, f_v, c_u, c_v are read from it).
    extrinsic: `[4, 4]` camera -> vehicle, camera axes x forward, y left, z up.
    hw: (height, width) of its images.
    distortion: `[5]` k1, k2, p1, p2, k3 (OpenCV's plumb_bob order).
    """

    camera_id: int
    K: np.ndarray
    extrinsic: np.ndarray
    hw: tuple[int, int]
    distortion: np.ndarray = dataclasses.field(default_factory=lambda: np.zeros(5))


@dataclasses.dataclass
class WaymoBoxes:
    """The lidar_box rows of one frame (M boxes), vehicle frame.

    object_ids `[M]` str (key.laser_object_id: the same object keeps its id across
    frames), types `[M]` box.BoxType, center `[M, 3]`, size_lwh `[M, 3]` (size.x is the
    length along the heading, size.y the width), heading `[M]` rad, num_points `[M]`;
    optional speed `[M, 2]` (m/s, vehicle axes), difficulty `[M]` (1 / 2; default 1);
    cameras: per box the camera ids that see it, most visible first (projected_lidar_box
    rows; the first is lidar_camera_synced_box's most_visible_camera_name, 0 for none);
    camera_boxes: per box and camera the image box (center u, center v, width, height px).
    """

    object_ids: Sequence[str]
    types: np.ndarray
    center: np.ndarray
    size_lwh: np.ndarray
    heading: np.ndarray
    num_points: np.ndarray
    speed: np.ndarray | None = None
    difficulty: np.ndarray | None = None
    cameras: Sequence[Sequence[int]] = ()
    camera_boxes: Sequence[Sequence[Sequence[float]]] | None = None


class WaymoContextWriter:
    """Writes one context (segment) in the v2 Parquet layout `WaymoSource` reads:
    `<root>/<split folder>/<component>/<context>.parquet` for camera_calibration,
    camera_image, vehicle_pose, lidar_box and, by `visibility`, projected_lidar_box
    ('projected'), lidar_camera_synced_box ('synced'), both or neither ('none').

    Column names and types are the release's (v2 `component.py` flattening: int8 camera
    names and box types, int64 micros, float64 numbers, transforms as lists of 16
    float64). `add_frame` per frame in time order, then `close()` (or use `with`); the
    camera_image rows are written in row groups of `row_group_size` rows (default: one
    frame's cameras).
    """

    def __init__(
        self,
        root: str,
        split: str,
        context: str,
        cameras: Sequence[WaymoCamera],
        *,
        visibility: str = "projected",
        row_group_size: int | None = None,
    ):
        if split not in SPLIT_DIRS:
            raise ValueError(f"unknown Waymo split {split!r} (one of {sorted(SPLIT_DIRS)})")
        if visibility not in VISIBILITY_COMPONENTS:
            raise ValueError(
                f"visibility must be one of {VISIBILITY_COMPONENTS}, got {visibility!r}"
            )
        ids = [int(c.camera_id) for c in cameras]
        if not ids or len(set(ids)) != len(ids) or not all(1 <= i <= 5 for i in ids):
            raise ValueError(f"cameras need distinct camera ids in 1..5, got {ids}")
        self.root, self.split_dir, self.context = root, SPLIT_DIRS[split], context
        self.cameras, self.visibility = tuple(cameras), visibility
        self.row_group_size = int(row_group_size or len(cameras))
        self._images: list[tuple[int, int, bytes, np.ndarray]] = []  # time, camera, jpeg, pose
        self._poses: list[tuple[int, np.ndarray]] = []
        self._boxes: list[tuple[int, WaymoBoxes]] = []
        self._closed = False

    def __enter__(self) -> WaymoContextWriter:
        return self

    def __exit__(self, kind, value, traceback) -> None:
        if kind is None:
            self.close()

    def add_frame(
        self,
        time_us: int,
        world_from_vehicle: np.ndarray,
        images: Sequence[bytes],
        boxes: WaymoBoxes | None = None,
        image_poses: np.ndarray | None = None,
    ) -> None:
        """One frame: `images` (JPEG bytes, in the order of `cameras`), the vehicle pose
        `[4, 4]`, its boxes, and the vehicle pose at each image's capture `[N, 4, 4]`
        (camera_image's pose column; default the frame's)."""
        if len(images) != len(self.cameras):
            raise ValueError(
                f"frame {time_us}: {len(images)} images for {len(self.cameras)} cameras"
            )
        pose = np.asarray(world_from_vehicle, np.float64).reshape(4, 4)
        poses_at = (
            np.broadcast_to(pose, (len(images), 4, 4)) if image_poses is None else image_poses
        )
        for cam, blob, at in zip(self.cameras, images, poses_at, strict=True):
            self._images.append((int(time_us), int(cam.camera_id), bytes(blob), np.asarray(at)))
        self._poses.append((int(time_us), pose))
        if boxes is not None:
            self._boxes.append((int(time_us), boxes))

    # ---------------------------------------------------------------- files
    def _write(self, component: str, columns: dict, row_group_size: int | None = None) -> None:
        import pyarrow as pa
        import pyarrow.parquet as pq

        path = component_path(self.root, self.split_dir, component, self.context)
        os.makedirs(os.path.dirname(path), exist_ok=True)
        pq.write_table(pa.table(columns), path, row_group_size=row_group_size)

    def close(self) -> None:
        """Write every component file (once)."""
        if self._closed:
            return
        self._closed = True
        import pyarrow as pa

        f64, i8, i64, s = pa.float64(), pa.int8(), pa.int64(), pa.string()

        def transforms(matrices) -> pa.Array:
            return pa.array(
                [np.asarray(m, np.float64).ravel().tolist() for m in matrices],
                pa.list_(f64, 16),
            )

        def keys(n: int) -> dict:
            return {KEY_CONTEXT: pa.array([self.context] * n, s)}

        cams = self.cameras
        cal = {**keys(len(cams)), KEY_CAMERA: pa.array([c.camera_id for c in cams], i8)}
        K = np.stack([np.asarray(c.K, np.float64) for c in cams])
        for column, values in zip(INTRINSIC, (K[:, 0, 0], K[:, 1, 1], K[:, 0, 2], K[:, 1, 2]),
                                  strict=True):  # fmt: skip
            cal[column] = pa.array(values, f64)
        D = np.zeros((len(cams), 5))
        for i, c in enumerate(cams):
            d = np.ravel(np.asarray(c.distortion, np.float64))
            if len(d) > 5:
                raise ValueError(f"camera {c.camera_id}: {len(d)} distortion values, Waymo has 5")
            D[i, : len(d)] = d
        for i, column in enumerate(DISTORTION):
            cal[column] = pa.array(D[:, i], f64)
        cal[EXTRINSIC] = transforms(c.extrinsic for c in cams)
        cal[WIDTH] = pa.array([int(c.hw[1]) for c in cams], pa.int32())
        cal[HEIGHT] = pa.array([int(c.hw[0]) for c in cams], pa.int32())
        # GLOBAL_SHUTTER (5 in RollingShutterReadOutDirection): the images are instants.
        cal[f"{_CAL}.rolling_shutter_direction"] = pa.array([5] * len(cams), i8)
        self._write("camera_calibration", cal)

        rows = self._images
        self._write(
            "camera_image",
            {
                **keys(len(rows)),
                KEY_TIME: pa.array([t for t, _, _, _ in rows], i64),
                KEY_CAMERA: pa.array([c for _, c, _, _ in rows], i8),
                IMAGE: pa.array([b for _, _, b, _ in rows], pa.binary()),
                "[CameraImageComponent].pose.transform": transforms(p for *_, p in rows),
                "[CameraImageComponent].pose_timestamp": pa.array(
                    [1e-6 * t for t, _, _, _ in rows], f64
                ),
                "[CameraImageComponent].rolling_shutter_params.shutter": pa.array(
                    [0.0] * len(rows), f64
                ),
            },
            row_group_size=self.row_group_size,
        )
        self._write(
            "vehicle_pose",
            {
                **keys(len(self._poses)),
                KEY_TIME: pa.array([t for t, _ in self._poses], i64),
                POSE: transforms(p for _, p in self._poses),
            },
        )
        self._write_boxes(pa, keys, f64, i8, i64, s)

    def _write_boxes(self, pa, keys, f64, i8, i64, s) -> None:
        times, ids, types, center, size, heading, points, speed, level = ([] for _ in range(9))
        seen: list[tuple[int, str, int, Sequence[float]]] = []  # time, object, camera, 2D box
        most: list[int] = []
        for t, b in self._boxes:
            m = len(b.object_ids)
            times += [t] * m
            ids += [str(o) for o in b.object_ids]
            types.append(np.asarray(b.types).reshape(m))
            center.append(np.asarray(b.center, np.float64).reshape(m, 3))
            size.append(np.asarray(b.size_lwh, np.float64).reshape(m, 3))
            heading.append(np.asarray(b.heading, np.float64).reshape(m))
            points.append(np.asarray(b.num_points).reshape(m))
            sp = np.full((m, 2), np.nan) if b.speed is None else np.asarray(b.speed, np.float64)
            speed.append(sp.reshape(m, 2))
            level.append(
                np.ones(m) if b.difficulty is None else np.asarray(b.difficulty).reshape(m)
            )
            cameras = list(b.cameras) or [()] * m
            if len(cameras) != m:
                raise ValueError(f"frame {t}: cameras for {len(cameras)} of {m} boxes")
            for k, (o, cams) in enumerate(zip(b.object_ids, cameras, strict=True)):
                most.append(int(cams[0]) if len(cams) else 0)
                for j, c in enumerate(cams):
                    box2d = (np.nan,) * 4 if b.camera_boxes is None else b.camera_boxes[k][j]
                    seen.append((t, str(o), int(c), box2d))
        n = len(times)

        def cat(parts, shape):
            return np.concatenate(parts).reshape(shape) if parts else np.zeros(shape)

        center, size = cat(center, (n, 3)), cat(size, (n, 3))
        speed = cat(speed, (n, 2))
        box = {
            **keys(n),
            KEY_TIME: pa.array(times, i64),
            KEY_OBJECT: pa.array(ids, s),
            **{c: pa.array(center[:, a], f64) for a, c in enumerate(BOX_CENTER)},
            **{c: pa.array(size[:, a], f64) for a, c in enumerate(BOX_SIZE)},
            BOX_HEADING: pa.array(cat(heading, (n,)), f64),
            BOX_TYPE: pa.array(cat(types, (n,)).astype(np.int8), i8),
            BOX_POINTS: pa.array(cat(points, (n,)).astype(np.int64), i64),
            f"{_BOX}.num_top_lidar_points_in_box": pa.array(
                cat(points, (n,)).astype(np.int64), i64
            ),
            # NaN speed (unknown) is a null, as the release leaves it.
            **{
                c: pa.array(speed[:, a], f64, mask=np.isnan(speed[:, a]))
                for a, c in enumerate(BOX_SPEED)
            },
            f"{_BOX}.speed.z": pa.array(np.zeros(n), f64, mask=np.isnan(speed[:, 0])),
            BOX_DIFFICULTY: pa.array(cat(level, (n,)).astype(np.int8), i8),
            f"{_BOX}.difficulty_level.tracking": pa.array(cat(level, (n,)).astype(np.int8), i8),
        }
        self._write("lidar_box", box)
        if self.visibility in ("projected", "both"):
            box2d = np.asarray([b for *_, b in seen], np.float64).reshape(len(seen), 4)
            type_of = dict(
                zip(zip(times, ids, strict=True), cat(types, (n,)).tolist(), strict=True)
            )
            proj = "[ProjectedLiDARBoxComponent]"
            self._write(
                "projected_lidar_box",
                {
                    **keys(len(seen)),
                    KEY_TIME: pa.array([t for t, _, _, _ in seen], i64),
                    KEY_CAMERA: pa.array([c for _, _, c, _ in seen], i8),
                    KEY_OBJECT: pa.array([o for _, o, _, _ in seen], s),
                    f"{proj}.box.center.x": pa.array(box2d[:, 0], f64),
                    f"{proj}.box.center.y": pa.array(box2d[:, 1], f64),
                    f"{proj}.box.size.x": pa.array(box2d[:, 2], f64),
                    f"{proj}.box.size.y": pa.array(box2d[:, 3], f64),
                    f"{proj}.type": pa.array([type_of[(t, o)] for t, o, _, _ in seen], i8),
                },
            )
        if self.visibility in ("synced", "both"):
            self._write(
                "lidar_camera_synced_box",
                {
                    **keys(n),
                    KEY_TIME: pa.array(times, i64),
                    KEY_OBJECT: pa.array(ids, s),
                    SYNCED_CAMERA: pa.array(most, i8),
                    "[LiDARCameraSyncedBoxComponent].camera_synced_box.heading": pa.array(
                        cat(heading, (n,)), f64
                    ),
                },
            )


# ------------------------------------------------------------------ the synthetic world
# The synthetic rig's camera behind each Waymo camera. CAM_BACK has no Waymo counterpart
# and is dropped; the back-side cameras (+-110 deg) stand in for SIDE_LEFT / SIDE_RIGHT
# (+-90 deg in the real rig).
SYNTHETIC_CAMERAS = {
    "FRONT": "CAM_FRONT",
    "FRONT_LEFT": "CAM_FRONT_LEFT",
    "FRONT_RIGHT": "CAM_FRONT_RIGHT",
    "SIDE_LEFT": "CAM_BACK_LEFT",
    "SIDE_RIGHT": "CAM_BACK_RIGHT",
}
# SPEC 6 class -> box.BoxType. Waymo labels no cones or barriers: those are not written.
# Every bicycle and motorcycle is a cyclist (Waymo's are ridden; the synthetic world's
# parked ones are written as cyclists too).
TYPE_SIGN = 3
CLASS_TO_TYPE = {
    "car": TYPE_VEHICLE,
    "truck": TYPE_VEHICLE,
    "bus": TYPE_VEHICLE,
    "trailer": TYPE_VEHICLE,
    "construction_vehicle": TYPE_VEHICLE,
    "pedestrian": TYPE_PEDESTRIAN,
    "bicycle": TYPE_CYCLIST,
    "motorcycle": TYPE_CYCLIST,
}
# The 12 edges of `poses.box_corners` (bottom 0-3, top 4-7, corner k + 4 above k).
_BOX_EDGES = (*((k, (k + 1) % 4) for k in range(4)),
              *((k + 4, (k + 1) % 4 + 4) for k in range(4)),
              *((k, k + 4) for k in range(4)))  # fmt: skip
SYNTHETIC_VELOCITY_DT = 0.05  # s, half the central difference of the world's poses


class SceneWaymoWriter:
    """Writes one synthetic scene (`bevjax.data.synthetic.Scene`) as a Waymo v2 context
    named after the scene, keyframe by keyframe (`write_sample`, then `close`).

    - cameras: `SYNTHETIC_CAMERAS` (five of the six; CAM_BACK dropped); intrinsics as
      they are, extrinsic = the rig's camera -> ego turned to Waymo's camera axes
      (x forward, y left, z up); pinhole or plumb_bob distortion (Waymo's model).
    - vehicle frame = the synthetic ego frame (rear axle on the ground, x forward, z up,
      the vehicle frame's convention too); the vehicle pose is the ego pose at the
      keyframe (LiDAR) time. The cameras fire a few ms off it (`CAMERA_TIME_OFFSETS`);
      camera_image's pose column holds the ego pose at each image's time, but the
      calibration is static, so lidar2img from the Waymo files ignores that motion (as
      `WaymoSource` does on the real data).
    - frames: the 2 Hz keyframes as consecutive frames at their own times (Waymo is
      10 Hz, so train on them with frame_interval 1).
    - boxes: every annotated object of `CLASS_TO_TYPE` (cones and barriers skipped) in
      the vehicle frame, speed = the world's velocity (central difference of the
      object's poses) in the vehicle axes, num_lidar_points_in_box = the world's point
      stand-in, difficulty 1 (the reader makes <= 5 points LEVEL_2); projected_lidar_box
      rows for the cameras where the rendering shows a pixel of the object, with the
      image box of its projected corners.
    - images: the JPEG bytes given, not re-encoded.
    """

    def __init__(self, root: str, split: str, scene):
        rig = scene.rig
        model = str(rig.get("model") or "pinhole").lower()
        if model in ("pinhole", "none", ""):
            D = np.zeros(5)
        elif model == "plumb_bob":
            D = np.ravel(np.asarray(rig.get("D", ()), np.float64))
        else:
            raise ValueError(
                f"Waymo v2 calibration holds the plumb_bob model only, the synthetic rig is "
                f"{model!r}: write it with formats without 'waymo'"
            )
        names = list(rig["names"])
        self.rig_index = [names.index(SYNTHETIC_CAMERAS[c]) for c in WAYMO_CAMERAS]
        self.scene = scene
        self.hw = tuple(int(v) for v in rig["image_hw"])
        cameras = [
            WaymoCamera(
                camera_id=CAMERA_IDS[name],
                K=rig["K"][i],
                extrinsic=rig["cam2ego"][i] @ WAYMO_TO_PINHOLE,  # Waymo axes -> ego
                hw=self.hw,
                distortion=D,
            )
            for name, i in zip(WAYMO_CAMERAS, self.rig_index, strict=True)
        ]
        self.ego2img = camera_lidar2img(
            np.stack([c.K for c in cameras]), np.stack([c.extrinsic for c in cameras])
        )
        self.writer = WaymoContextWriter(root, split, scene.name, cameras)

    def write_sample(self, k: int, rendered, jpegs: Sequence[bytes]) -> None:
        """Keyframe `k`: a `synthetic.RenderedSample` and its six JPEGs (rig order)."""
        scene = self.scene
        ego2global = np.asarray(rendered.lidar_ego2global, np.float64)
        global2ego = poses.invert_transform(ego2global)
        names = [CLASS_NAMES[int(label)] for label in rendered.label]
        keep = np.asarray([n in CLASS_TO_TYPE for n in names], bool)
        rows = np.flatnonzero(keep)
        instance = np.asarray(rendered.instance)[rows]
        center = rendered.translation[rows] @ global2ego[:3, :3].T + global2ego[:3, 3]
        ego_yaw = math.atan2(ego2global[1, 0], ego2global[0, 0])
        heading = np.angle(np.exp(1j * (rendered.yaw[rows] - ego_yaw)))
        # The world's velocity of each object at the keyframe, in the vehicle axes.
        t = float(scene.sample_times[k])
        dt = SYNTHETIC_VELOCITY_DT
        ahead = scene.objects.poses(scene.road, t + dt)[0][instance]
        behind = scene.objects.poses(scene.road, t - dt)[0][instance]
        velocity = (ahead - behind)[:, :2] / (2 * dt)
        speed = velocity @ global2ego[:2, :2].T
        wlh = rendered.size_wlh[rows]
        size_lwh = wlh[:, [1, 0, 2]]
        visible = np.asarray(rendered.camera_visible_px)[rows][:, self.rig_index]  # [M, 5]
        boxes9 = boxes_from_columns(center, size_lwh, heading, speed)
        cameras, camera_boxes = [], []
        for m in range(len(rows)):
            order = [c for c in np.argsort(-visible[m], kind="stable") if visible[m, c] > 0]
            cameras.append([CAMERA_IDS[WAYMO_CAMERAS[c]] for c in order])
            camera_boxes.append([self._image_box(boxes9[m], c) for c in order])
        boxes = WaymoBoxes(
            object_ids=[str(int(i)) for i in instance],
            types=np.asarray([CLASS_TO_TYPE[names[r]] for r in rows], np.int64),
            center=center,
            size_lwh=size_lwh,
            heading=heading,
            num_points=np.asarray(rendered.num_lidar_pts)[rows],
            speed=speed,
            cameras=cameras,
            camera_boxes=camera_boxes,
        )
        self.writer.add_frame(
            rendered.lidar_time_us,
            ego2global,
            [jpegs[i] for i in self.rig_index],
            boxes,
            image_poses=np.asarray(rendered.camera_ego2global)[self.rig_index],
        )

    def _image_box(self, box: np.ndarray, camera: int) -> tuple[float, float, float, float]:
        """(centre u, centre v, width, height) px of the box's image extent in `camera`:
        its corners in front of the camera and the points where its edges cross the near
        plane, projected (pinhole) and clipped to the image."""
        corners = poses.box_corners(box[None, :7])[0]
        cam = np.concatenate([corners, np.ones((8, 1))], 1) @ self.ego2img[camera].T
        near = 1e-2  # m; the depth of the projection's third row
        points = [cam[k] for k in range(8) if cam[k, 2] > near]
        for a, b in _BOX_EDGES:
            if (cam[a, 2] > near) != (cam[b, 2] > near):
                t = (near - cam[a, 2]) / (cam[b, 2] - cam[a, 2])
                points.append(cam[a] + t * (cam[b] - cam[a]))
        if not points:
            return (math.nan,) * 4
        points = np.stack(points)
        uv = points[:, :2] / points[:, 2:3]
        h, w = self.hw
        lo = np.clip(uv.min(0), [0, 0], [w, h])
        hi = np.clip(uv.max(0), [0, 0], [w, h])
        return (*(0.5 * (lo + hi)).tolist(), *(hi - lo).tolist())

    def close(self) -> None:
        self.writer.close()
