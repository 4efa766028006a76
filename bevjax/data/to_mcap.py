"""nuScenes and Waymo v2 splits -> MCAP files in the layout `McapSource` reads.

One file per nuScenes scene (`<scene name>.mcap`) or Waymo context (`<context>.mcap`),
written by `mcap_io.KeyframeMcapWriter` (the one writer of that layout; the synthetic
world writes through it too), so a real split can be viewed in an MCAP viewer and read
back by `McapSource` into the frames its own reader gives. Each file is written as
`NAME.mcap.tmp` and renamed when complete: an interrupted conversion leaves no file that
looks complete. The split each file belongs to is merged into `out_dir/splits.json`
(under 'mcap', what `make_source` reads for MCAP), so `--config.data.source=mcap` selects
the same scenes for 'train' / 'val' as the original dataset. Everything the chosen
scenes need (tables, image files) is checked before the first file is opened; a missing
or broken one raises `DataFormatError` naming it.

nuScenes (`convert_nuscenes`): from the raw tables, not the processed frames (those lose
the per-camera ego poses). Per keyframe (sample): the LIDAR_TOP keyframe's ego pose at
the sample time, each camera's key-frame image (the original JPEG bytes, not re-encoded)
with its ego pose at its own timestamp, CameraCalibration from calibrated_sensor
(plumb_bob, D = 0: nuScenes images are rectified), and every sample_annotation of the
sample (all categories, as the devkit's converter; the reader keeps the detection
classes) with category, attribute, visibility, num_lidar_pts, num_radar_pts and the
sample token. Velocities are not written: the reader takes the devkit's centre
difference over the same neighbouring annotations the tables link.

Waymo v2 (`convert_waymo`): frames of each context in time order, through `WaymoSource`'s
table reading. Cameras FRONT .. SIDE_RIGHT become CAM_FRONT .. CAM_SIDE_RIGHT; their
calibration is the Waymo extrinsic turned from the Waymo camera axes (x forward, y left,
z up) into the optical frame (x right, y down, z forward), the pinhole K and Waymo's k1,
k2, p1, p2, k3 as plumb_bob D (OpenCV's model, which `McapSource` rectifies): the images
are the original JPEGs, distorted. All five images of a frame carry the frame's
timestamp and pose (as `WaymoSource`, which has no per-camera pose). Boxes:
TYPE_VEHICLE as 'vehicle.car', TYPE_PEDESTRIAN as 'human.pedestrian.adult', TYPE_CYCLIST
as 'vehicle.bicycle' (`WaymoSource`'s classes 'all'); signs and unknown objects are
skipped; every box, or with `visible_only` those a camera sees. Waymo's measured speed
goes in each box's 'velocity' metadata (global; NaN without one), which the reader takes
instead of a centre difference; 'num_cams' and 'difficulty' are written for viewing only
(`McapSource` frames have no gt_num_cams / gt_difficulty). A frame without any box keeps
no sample token (the reader names it `<file>@<log time>`).
"""

from __future__ import annotations

import json
import logging
import os
from collections.abc import Callable, Sequence

import numpy as np

from bevjax import poses
from bevjax.data import nuscenes, waymo
from bevjax.data import splits as splits_lib
from bevjax.data.common import (
    ATTRIBUTE_NAMES,
    CAMERA_NAMES,
    CLASS_NAMES,
    DETECTION_TO_CATEGORY,
    LIDAR_NAME,
    DataFormatError,
    decode_jpeg,
    read_json,
)
from bevjax.data.mcap_io import KeyframeMcapWriter, McapBox, McapCamera

JPEG_MAGIC = b"\xff\xd8"
# Waymo camera -> MCAP camera (topic and frame id).
WAYMO_MCAP_CAMERAS = {name: f"CAM_{name}" for name in waymo.WAYMO_CAMERAS}


def _write_atomic(path: str, write: Callable[[str], None]) -> None:
    """`write(tmp)` to `path + '.tmp'`, then rename it to `path`; on any error (or an
    interrupt) the temporary file is removed and `path` is left as it was."""
    tmp = path + ".tmp"
    try:
        write(tmp)
        os.replace(tmp, path)
    except BaseException:
        if os.path.exists(tmp):
            os.remove(tmp)
        raise


def _write_scene(path: str, cameras, sensors, scene: str, keyframes: list[dict]) -> None:
    """One MCAP file of `keyframes` (dicts of `KeyframeMcapWriter.write_keyframe`'s
    arguments, but `jpegs` a function returning the images' bytes), atomically."""

    def write(tmp: str) -> None:
        writer = KeyframeMcapWriter(
            tmp, cameras, sensors, scene=scene, num_keyframes=len(keyframes)
        )
        try:
            for k in keyframes:
                writer.write_keyframe(**{**k, "jpegs": k["jpegs"]()})
        except BaseException:
            writer.abort()
            raise
        writer.close()

    _write_atomic(path, write)


def _record_splits(out_dir: str, splits: dict[str, list[str]]) -> None:
    """Merge `splits` (split name -> scene names) into `out_dir/splits.json` under the
    'mcap' key (`splits.split_scene_names(root, 'mcap', ...)`); a file in the flat form
    (not keyed by version) is the user's and is left alone."""
    path = os.path.join(out_dir, "splits.json")
    data = (
        read_json(path, dict, "an object of split name -> scene names")
        if os.path.isfile(path)
        else {}
    )
    if data and not any(isinstance(v, dict) for v in data.values()):
        logging.warning("%s is not keyed by version: not adding the MCAP splits to it", path)
        return
    mcap = data.setdefault("mcap", {})
    for name, scenes in splits.items():
        mcap[name] = sorted(set(mcap.get(name, [])) | set(scenes))

    def write(tmp: str) -> None:
        with open(tmp, "w") as f:
            json.dump(data, f, indent=1)

    _write_atomic(path, write)


# ------------------------------------------------------------------ nuScenes
def _read_jpeg_file(path: str, what: str) -> bytes:
    """The bytes of a JPEG file; `DataFormatError` naming it when missing or not JPEG."""
    if not os.path.isfile(path):
        raise DataFormatError(f"missing image file {path} ({what})")
    with open(path, "rb") as f:
        data = f.read()
    if not data.startswith(JPEG_MAGIC):
        raise DataFormatError(f"{path}: not a JPEG file (it starts with {data[:4]!r}; {what})")
    return data


def _nuscenes_camera(tables, lookups, cam: str, sd: dict, root: str) -> McapCamera:
    """A camera's calibration from its calibrated_sensor record (and the image size)."""
    cs, cam2ego = lookups.calibration(sd["calibrated_sensor_token"], f"sample_data {sd['token']}")
    K = np.asarray(tables.field("calibrated_sensor", cs, "camera_intrinsic"), np.float64)
    if K.shape != (3, 3):
        raise DataFormatError(
            f"{tables.path('calibrated_sensor')}: record {cs['token']} ({cam}) has "
            f"camera_intrinsic of shape {list(K.shape)}, expected [3, 3]"
        )
    hw = nuscenes._image_hw(tables, sd)
    if hw is None:  # sample_data without a size: the JPEG's own
        path = os.path.join(root, sd["filename"])
        hw = decode_jpeg(_read_jpeg_file(path, f"{cam}"), name=path).shape[:2]
    return McapCamera(cam, K, (int(hw[0]), int(hw[1])), cam2ego, "plumb_bob", (0.0,) * 5)


def _nuscenes_boxes(tables, lookups, token: str, category_of: dict) -> list[McapBox]:
    """Every annotation of sample `token` as a box (all categories)."""
    anns = lookups.annotations.get(token, [])
    translation = tables.numbers("sample_annotation", anns, "translation", (3,))
    size = tables.numbers("sample_annotation", anns, "size", (3,))
    rotation = poses.quat_to_matrix(tables.numbers("sample_annotation", anns, "rotation", (4,)))
    boxes = []
    for m, ann in enumerate(anns):
        ref = f"sample_annotation {ann['token']}"
        if ann["instance_token"] not in category_of:
            tables.get("instance", ann["instance_token"], referrer=ref)  # raises, naming it
        attr = lookups.attribute(ann, ref)
        visibility = 0
        if ann.get("visibility_token"):  # the level is the record's token ('1' .. '4')
            level = tables.get("visibility", ann["visibility_token"], referrer=ref)
            visibility = tables.integer("visibility", level, "token", referrer=ref)
        boxes.append(
            McapBox(
                instance=ann["instance_token"],
                category=category_of[ann["instance_token"]],
                translation=translation[m],
                rotation=rotation[m],
                size_wlh=size[m],
                attribute=ATTRIBUTE_NAMES[attr] if attr >= 0 else "",
                visibility=visibility,
                num_lidar_pts=tables.integer("sample_annotation", ann, "num_lidar_pts", 0),
                num_radar_pts=tables.integer("sample_annotation", ann, "num_radar_pts", 0),
            )
        )
    return boxes


def _nuscenes_scene(tables, lookups, scene: dict, root: str, category_of: dict):
    """(cameras, sensors, keyframes) of one scene, every image file checked."""
    cameras, cs_tokens, lidar2ego, keyframes = None, None, None, []
    for token, sample in nuscenes._scene_samples(tables, scene):
        sds = lookups.sensor_sample_data(token, CAMERA_NAMES)  # LIDAR_TOP, then cameras
        tokens = [sd["calibrated_sensor_token"] for sd in sds]
        if cameras is None:
            cameras = [
                _nuscenes_camera(tables, lookups, cam, sd, root)
                for cam, sd in zip(CAMERA_NAMES, sds[1:], strict=True)
            ]
            _, lidar2ego = lookups.calibration(tokens[0], f"sample_data {sds[0]['token']}")
            cs_tokens = tokens
        elif tokens != cs_tokens:
            c = next(i for i, (a, b) in enumerate(zip(tokens, cs_tokens, strict=True)) if a != b)
            raise DataFormatError(
                f"{tables.path('sample_data')}: scene {scene['name']}: the calibrated_sensor of "
                f"{(LIDAR_NAME, *CAMERA_NAMES)[c]} changes at sample {token} ({cs_tokens[c]} -> "
                f"{tokens[c]}); an MCAP log holds one calibration per sensor"
            )
        ego = nuscenes._record_transforms(
            tables,
            "ego_pose",
            [
                tables.get("ego_pose", sd["ego_pose_token"], referrer=f"sample_data {sd['token']}")
                for sd in sds
            ],
        )
        paths = [os.path.join(root, sd["filename"]) for sd in sds[1:]]
        for cam, sd, path in zip(CAMERA_NAMES, sds[1:], paths, strict=True):
            if not os.path.isfile(path):
                raise DataFormatError(
                    f"missing image file {path} (sample_data {sd['token']}, {cam}, sample "
                    f"{token}, scene {scene['name']})"
                )

        def jpegs(paths=paths, token=token) -> list[bytes]:
            return [
                _read_jpeg_file(p, f"{cam}, sample {token}")
                for p, cam in zip(paths, CAMERA_NAMES, strict=True)
            ]

        time_us = tables.integer("sample", sample, "timestamp")
        keyframes.append(
            {
                "time_ns": time_us * 1000,
                "ego2global": ego[0],
                "camera_times_ns": [
                    1000 * tables.integer("sample_data", sd, "timestamp") for sd in sds[1:]
                ],
                "camera_ego2global": ego[1:],
                "jpegs": jpegs,
                "boxes": _nuscenes_boxes(tables, lookups, token, category_of),
                "sample_token": token,
            }
        )
    if not keyframes:
        raise DataFormatError(
            f"{tables.path('scene')}: scene {scene['name']} has no samples "
            f"(first_sample_token {scene['first_sample_token']!r})"
        )
    return cameras, {LIDAR_NAME: lidar2ego}, keyframes


def convert_nuscenes(
    root: str,
    version: str,
    out_dir: str,
    split: str | None = None,
    scenes: Sequence[str] | None = None,
    progress: Callable[[str], None] | None = None,
) -> list[str]:
    """Write one MCAP file per scene of `split` (None: all; `scenes`: only these names)
    of the nuScenes tables `<root>/<version>/` to `out_dir/<scene name>.mcap`.

    Returns the paths written, in scene-name order (`McapSource(out_dir)`'s scene order,
    which is `NuScenesSource`'s scene_id order when every scene is converted).
    `progress(path)` is called after each file.
    """
    tables = nuscenes._Tables(root, version)
    all_scenes = sorted(tables.rows["scene"], key=lambda s: s["name"])
    names = [s["name"] for s in all_scenes]
    chosen = nuscenes._chosen_scene_names(tables, root, version, split, names)
    if scenes is not None:
        unknown = [s for s in scenes if s not in names]
        if unknown:
            raise DataFormatError(f"{tables.path('scene')}: no scene named {unknown[0]!r}")
        chosen &= set(scenes)
    lookups = nuscenes._Lookups(tables)
    category_of = {}
    for inst in tables.rows["instance"]:
        category = tables.get(
            "category", inst["category_token"], referrer=f"instance {inst['token']}"
        )
        category_of[inst["token"]] = tables.field("category", category, "name")
    # Every scene is checked (tables, image files) before the first file is written.
    plans = [
        (scene["name"], _nuscenes_scene(tables, lookups, scene, root, category_of))
        for scene in all_scenes
        if scene["name"] in chosen
    ]
    os.makedirs(out_dir, exist_ok=True)
    written = []
    for name, (cameras, sensors, keyframes) in plans:
        path = os.path.join(out_dir, f"{name}.mcap")
        _write_scene(path, cameras, sensors, name, keyframes)
        written.append(path)
        if progress:
            progress(path)
    converted = [name for name, _ in plans]
    if split is not None:
        _record_splits(out_dir, {split: converted})
    else:  # each converted scene under the splits of its version that hold it
        found = {}
        for name in ("train", "val", "test"):
            try:
                found[name] = splits_lib.split_scene_names(root, version, name, converted)
            except ValueError:  # a split this version does not have
                pass
        _record_splits(out_dir, {k: v for k, v in found.items() if v})
    return written


# ------------------------------------------------------------------ Waymo v2
def _waymo_context(source: waymo.WaymoSource, split_dir: str, context: str, frames: list[int]):
    """(cameras, keyframes) of one context (`frames`: its indices in `source`)."""
    cal = source._calibration(split_dir, context)
    cameras = [
        McapCamera(
            WAYMO_MCAP_CAMERAS[name],
            cal["K"][c],
            cal["hw"][c],
            cal["extrinsic"][c] @ waymo.WAYMO_TO_PINHOLE.T,  # optical -> vehicle
            "plumb_bob",
            tuple(float(d) for d in cal["D"][c]),
        )
        for c, name in enumerate(source.cameras)
    ]
    object_of = {index: key.split(":", 1)[1] for key, index in source._instances.items()}
    keyframes = []
    for i in frames:
        f = source.annotations(i)
        time_us = int(f["sample_token"].rsplit(":", 1)[1])
        pose = np.asarray(f["bev2global"], np.float64)
        R = pose[:3, :3]
        gt = f["gt_boxes"].astype(np.float64)
        boxes = []
        for m in range(len(gt)):
            x, y, z, w, l, h, yaw, vx, vy = gt[m]
            boxes.append(
                McapBox(
                    instance=object_of[int(f["gt_instance"][m])],
                    category=DETECTION_TO_CATEGORY[CLASS_NAMES[int(f["gt_labels"][m])]],
                    translation=pose[:3, :3] @ np.array([x, y, z]) + pose[:3, 3],
                    rotation=R @ poses.quat_to_matrix(poses.yaw_to_quat(yaw)),
                    size_wlh=np.array([w, l, h]),
                    num_lidar_pts=int(f["gt_num_pts"][m]),
                    velocity=R @ np.array([vx, vy, 0.0]),
                    extra=(
                        ("num_cams", str(int(f["gt_num_cams"][m]))),
                        ("difficulty", str(int(f["gt_difficulty"][m]))),
                    ),
                )
            )
        path, rows = source._frames[i]["_image"]

        def jpegs(path=path, rows=tuple(rows)) -> list[bytes]:
            return [bytes(b) for b in waymo._read_rows(path, rows)]

        keyframes.append(
            {
                "time_ns": time_us * 1000,
                "ego2global": pose,
                "camera_times_ns": [time_us * 1000] * len(cameras),
                "camera_ego2global": np.stack([pose] * len(cameras)),
                "jpegs": jpegs,
                "boxes": boxes,
                "sample_token": f["sample_token"],
            }
        )
    return cameras, keyframes


def convert_waymo(
    root: str,
    split: str,
    out_dir: str,
    contexts: Sequence[str] | None = None,
    progress: Callable[[str], None] | None = None,
    visible_only: bool = False,
) -> list[str]:
    """Write one MCAP file per context of the Waymo v2 `split` ('train' / 'training',
    'val' / 'validation', ...; `contexts`: only these) to `out_dir/<context>.mcap`;
    `visible_only`: only the boxes a camera sees (the paper's setting), else every box.

    Returns the paths written, in context-name order (`WaymoSource`'s scene order).
    """
    if split not in waymo.SPLIT_DIRS:
        raise ValueError(f"unknown Waymo split {split!r} (one of {sorted(waymo.SPLIT_DIRS)})")
    split_dir = waymo.SPLIT_DIRS[split]
    source = waymo.WaymoSource(
        root,
        split,
        classes="all",
        visible_only=visible_only,
        undistort=False,
        contexts=contexts,
    )
    by_scene: dict[int, list[int]] = {}
    for i, scene_id in enumerate(source.scene_ids):
        by_scene.setdefault(int(scene_id), []).append(i)
    names = {s: source.sample_tokens[frames[0]].rsplit(":", 1)[0] for s, frames in by_scene.items()}
    if contexts is not None:
        missing = sorted(set(contexts) - set(names.values()))
        if missing:
            raise DataFormatError(
                f"{waymo.component_path(root, split_dir, 'camera_image', missing[0])}: "
                f"no such context in split {split!r}"
            )
    plans = [
        (names[s], _waymo_context(source, split_dir, names[s], frames))
        for s, frames in sorted(by_scene.items())
    ]
    os.makedirs(out_dir, exist_ok=True)
    written = []
    for context, (cameras, keyframes) in plans:
        path = os.path.join(out_dir, f"{context}.mcap")
        _write_scene(path, cameras, {}, context, keyframes)
        written.append(path)
        if progress:
            progress(path)
    canonical = {"training": "train", "validation": "val", "testing": "test"}[split_dir]
    _record_splits(out_dir, {canonical: [context for context, _ in plans]})
    return written
