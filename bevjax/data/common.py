"""Names, errors and pose arithmetic shared by every data source (numpy only).

Everything here runs in grain worker processes too, so it imports numpy and opencv and
nothing that pulls in JAX (the pose arithmetic itself is `bevjax.poses`, numpy only).

Conventions (see DESIGN.md, the frame contract):
- boxes `[M, 9]` = x, y, z (centre), w, l, h, yaw, vx, vy in the BEV frame; the length
  axis points along (cos yaw, sin yaw);
- the CAN-bus vector `[18]` (SPEC 2) has two layouts (`CAN_BUS_LAYOUTS`, chosen by
  `config.model.can_bus_mode`): 'relative' (`can_bus_vectors`, bevjax's default: motion
  between consecutive keyframes of a scene in the current BEV frame, zeros at a scene's
  first frame) and 'reference' (`reference_can_bus_vectors`: the absolute ego pose as the
  official dataset fills it, before its model subtracts the previous frame).
"""

from __future__ import annotations

import json
import os
import tempfile
import threading

import cv2
import numpy as np

from bevjax import poses

# SPEC 6 class order.
CLASS_NAMES = (
    "car",
    "truck",
    "construction_vehicle",
    "bus",
    "trailer",
    "barrier",
    "motorcycle",
    "bicycle",
    "pedestrian",
    "traffic_cone",
)
# nuScenes attribute names in the order of the reference pipeline (mmdet3d); a box
# without an attribute gets -1.
ATTRIBUTE_NAMES = (
    "cycle.with_rider",
    "cycle.without_rider",
    "pedestrian.moving",
    "pedestrian.standing",
    "pedestrian.sitting_lying_down",
    "vehicle.moving",
    "vehicle.parked",
    "vehicle.stopped",
)
# The six cameras in nuScenes / BEVFormer order.
CAMERA_NAMES = (
    "CAM_FRONT",
    "CAM_FRONT_RIGHT",
    "CAM_FRONT_LEFT",
    "CAM_BACK",
    "CAM_BACK_LEFT",
    "CAM_BACK_RIGHT",
)
LIDAR_NAME = "LIDAR_TOP"
# nuScenes visibility tokens '1'..'4' and their levels (fraction of the box visible over
# the six cameras).
VISIBILITY_LEVELS = {1: "v0-40", 2: "v40-60", 3: "v60-80", 4: "v80-100"}

# nuScenes category -> detection class, as the devkit's `category_to_detection_name`;
# categories not listed (animals, debris, ambulances, ...) are not detection targets.
CATEGORY_TO_DETECTION = {
    "movable_object.barrier": "barrier",
    "vehicle.bicycle": "bicycle",
    "vehicle.bus.bendy": "bus",
    "vehicle.bus.rigid": "bus",
    "vehicle.car": "car",
    "vehicle.construction": "construction_vehicle",
    "vehicle.motorcycle": "motorcycle",
    "human.pedestrian.adult": "pedestrian",
    "human.pedestrian.child": "pedestrian",
    "human.pedestrian.construction_worker": "pedestrian",
    "human.pedestrian.police_officer": "pedestrian",
    "movable_object.trafficcone": "traffic_cone",
    "vehicle.trailer": "trailer",
    "vehicle.truck": "truck",
}
# The category the synthetic world writes for each detection class.
DETECTION_TO_CATEGORY = {
    "car": "vehicle.car",
    "truck": "vehicle.truck",
    "construction_vehicle": "vehicle.construction",
    "bus": "vehicle.bus.rigid",
    "trailer": "vehicle.trailer",
    "barrier": "movable_object.barrier",
    "motorcycle": "vehicle.motorcycle",
    "bicycle": "vehicle.bicycle",
    "pedestrian": "human.pedestrian.adult",
    "traffic_cone": "movable_object.trafficcone",
}

# The devkit's bound on the time between the two annotations of a velocity estimate.
MAX_VELOCITY_TIME_DIFF = 1.5


class DataFormatError(ValueError):
    """A data file is missing, corrupt or inconsistent; the message names the file."""


def read_json(path: str, expected_type: type, what: str):
    """The JSON document at `path`, which must be an `expected_type` (list or dict);
    `DataFormatError` naming the file otherwise. `what` describes the expected content."""
    try:
        with open(path) as f:
            data = json.load(f)
    except json.JSONDecodeError as e:
        raise DataFormatError(f"{path}: not valid JSON ({e})") from e
    if not isinstance(data, expected_type):
        raise DataFormatError(f"{path}: expected {what}")
    return data


# ------------------------------------------------------------------ images
# The libjpeg warnings (jerror.h JWRN_*) that mean the compressed data is damaged: opencv's
# libjpeg prints them to stderr and decodes on, filling what it lost with grey or garbled
# blocks, and cv2.imdecode still returns an image.
CORRUPT_JPEG_WARNINGS = (
    "Corrupt JPEG data",
    "Premature end of JPEG file",
    "Invalid SOS parameters",
    "Inconsistent progression sequence",
)


class _StderrCapture:
    """What native code writes to stderr (file descriptor 2) during a call.

    opencv exposes no decoder warnings, so `decode_jpeg` reads libjpeg's from fd 2. One
    capture at a time per process (fd 2 is the process's); what else is written meanwhile
    (another thread's logging) is passed on to stderr afterwards. A forked child gets its
    own lock and file.
    """

    def __init__(self):
        self._lock = threading.Lock()
        self._fd: int | None = None  # a temporary file, made on first use

    def forked(self) -> None:
        """In a forked child: the parent's file offset is shared, so a file of its own."""
        if self._fd is not None:
            os.close(self._fd)
        self._lock, self._fd = threading.Lock(), None

    def run(self, fn, *args):
        """(fn(*args), the lines written to fd 2 meanwhile)."""
        with self._lock:
            try:
                if self._fd is None:
                    with tempfile.TemporaryFile(buffering=0) as f:
                        self._fd = os.dup(f.fileno())
                saved = os.dup(2)
            except OSError:  # no stderr or no temporary file: nothing to capture
                return fn(*args), []
            os.lseek(self._fd, 0, os.SEEK_SET)
            os.ftruncate(self._fd, 0)
            os.dup2(self._fd, 2)
            try:
                result = fn(*args)
            finally:
                os.dup2(saved, 2)
                os.close(saved)
            size = os.lseek(self._fd, 0, os.SEEK_CUR)
            os.lseek(self._fd, 0, os.SEEK_SET)
            text = os.read(self._fd, size) if size else b""
        return result, text.decode(errors="replace").splitlines()


_STDERR = _StderrCapture()
if hasattr(os, "register_at_fork"):  # POSIX
    os.register_at_fork(after_in_child=_STDERR.forked)


def decode_jpeg(
    data: bytes, *, name: str, expected_hw: tuple[int, int] | None = None
) -> np.ndarray:
    """JPEG/PNG bytes -> `[H, W, 3] uint8` RGB; `DataFormatError` naming `name` if corrupt.

    libjpeg decodes a damaged JPEG without failing (grey or garbled blocks): a truncated
    file is caught by its missing end-of-image marker, damaged compressed data by the
    decoder's corrupt-data warning (`CORRUPT_JPEG_WARNINGS`). A bit flip that the
    Huffman decoder happens to survive changes a few pixels undetected (only a checksum,
    as MCAP's chunk CRC, catches that).
    """
    if len(data) < 4:
        raise DataFormatError(f"{name}: image data is empty or truncated ({len(data)} bytes)")
    is_jpeg = data[:2] == b"\xff\xd8"
    if is_jpeg and not data.rstrip(b"\x00").endswith(b"\xff\xd9"):
        raise DataFormatError(f"{name}: corrupt JPEG (no end-of-image marker; truncated file?)")
    image, messages = _STDERR.run(cv2.imdecode, np.frombuffer(data, np.uint8), cv2.IMREAD_COLOR)
    corrupt = [m for m in messages if m.startswith(CORRUPT_JPEG_WARNINGS)]
    others = [m for m in messages if m not in corrupt]
    if others:
        os.write(2, "".join(f"{m}\n" for m in others).encode())
    if image is None:
        raise DataFormatError(f"{name}: cannot decode image ({len(data)} bytes)")
    if corrupt:
        raise DataFormatError(
            f"{name}: corrupt JPEG data, the decoder reports {corrupt[0].strip()!r}"
        )
    if expected_hw is not None and tuple(image.shape[:2]) != tuple(expected_hw):
        raise DataFormatError(
            f"{name}: image is {image.shape[0]}x{image.shape[1]}, calibration says "
            f"{expected_hw[0]}x{expected_hw[1]}"
        )
    return cv2.cvtColor(image, cv2.COLOR_BGR2RGB)


def read_image(
    path: str, *, context: str, expected_hw: tuple[int, int] | None = None
) -> np.ndarray:
    """Read an image file as `[H, W, 3] uint8` RGB; errors name the file and `context`."""
    if not os.path.isfile(path):
        raise DataFormatError(f"missing image file {path} ({context})")
    with open(path, "rb") as f:
        data = f.read()
    return decode_jpeg(data, name=f"{path} ({context})", expected_hw=expected_hw)


def encode_jpeg(image_rgb: np.ndarray, quality: int = 92) -> bytes:
    """`[H, W, 3] uint8` RGB -> JPEG bytes (4:4:4: colour edges stay at full resolution)."""
    params = [
        cv2.IMWRITE_JPEG_QUALITY,
        quality,
        cv2.IMWRITE_JPEG_SAMPLING_FACTOR,
        cv2.IMWRITE_JPEG_SAMPLING_FACTOR_444,
    ]
    ok, buf = cv2.imencode(".jpg", cv2.cvtColor(image_rgb, cv2.COLOR_RGB2BGR), params)
    if not ok:
        raise RuntimeError("opencv failed to encode a JPEG")
    return buf.tobytes()


# ------------------------------------------------------------------- poses
def global_boxes_to_bev(
    translation: np.ndarray,
    size_wlh: np.ndarray,
    rotation: np.ndarray,
    velocity: np.ndarray,
    bev2global: np.ndarray,
) -> np.ndarray:
    """World-frame boxes -> the contract's `[M, 9]` boxes in the BEV frame (float64).

    Args:
      translation: `[M, 3]` box centres in the world frame.
      size_wlh: `[M, 3]` width, length, height.
      rotation: `[M, 3, 3]` box -> world rotations.
      velocity: `[M, 3]` world-frame velocities (NaN where unknown).
      bev2global: `[4, 4]` BEV frame -> world.
    """
    R_bev = bev2global[:3, :3]
    centre = (translation - bev2global[:3, 3]) @ R_bev  # R^T (p - t), row-wise
    R_box = np.einsum("ji,mjk->mik", R_bev, rotation)  # R_bev^T R_box
    vel = velocity @ R_bev
    boxes = np.concatenate(
        [centre, size_wlh, poses.yaw_of(R_box)[:, None], vel[:, :2]], axis=1
    ).reshape(-1, 9)
    return boxes


def devkit_velocity(
    translations: list[np.ndarray], times: list[float], has_prev: bool, has_next: bool
) -> np.ndarray:
    """The devkit's `box_velocity`: `[3]` world velocity from neighbouring annotations.

    `translations` / `times` hold (first, last): the previous annotation (or the current
    one when there is none) and the next (or the current). A centred difference may span
    up to 2 x 1.5 s, a one-sided one 1.5 s; NaN beyond that or without neighbours.
    """
    if not has_prev and not has_next:
        return np.full(3, np.nan)
    first, last = translations
    dt = times[1] - times[0]
    limit = MAX_VELOCITY_TIME_DIFF * (2.0 if (has_prev and has_next) else 1.0)
    if dt > limit or dt <= 0:
        return np.full(3, np.nan)
    return (np.asarray(last, np.float64) - np.asarray(first, np.float64)) / dt


def can_bus_vectors(
    bev2global: np.ndarray, timestamps: np.ndarray, scene_ids: np.ndarray
) -> np.ndarray:
    """The 18-value CAN-bus vector of every keyframe, from its poses (SPEC 2).

    Frames must be grouped by scene and in time order. For frame f with previous
    keyframe p of the same scene, in the current BEV frame:
      [0:3]   translation delta: R_f^T (t_f - t_p), the motion since p;
      [3:7]   relative rotation R_p^T R_f as a quaternion (w, x, y, z);
      [7:10]  acceleration: (v_f - v_p) / dt, velocities rotated into frame f;
      [10:13] rotation rate: (0, 0, relative yaw / dt) (planar estimate);
      [13:16] velocity: translation delta / dt;
      [16:18] relative yaw (rad, deg): yaw_f - yaw_p wrapped to [-pi, pi).
    (Slots 7:16 are estimates from the keyframe poses; a source with measurements, the
    nuScenes CAN-bus expansion, replaces them with those, rotated into the BEV frame.)
    A scene's first frame is all zeros (the acceleration of its second frame too, as there
    is no earlier velocity). Slots 0:7 and 16:18 come from `poses.relative_motion` and
    `poses.matrix_to_quat`, the functions the model runs in its graph to recompute them
    (`model.relative_can_bus`).

    Args:
      bev2global: `[F, 4, 4]`; timestamps: `[F]` seconds; scene_ids: `[F]`.
    Returns:
      `[F, 18] float32`.
    """
    num = len(timestamps)
    out = np.zeros((num, 18), np.float64)
    velocity_world = np.zeros((num, 3))
    for f in range(1, num):
        if scene_ids[f] != scene_ids[f - 1]:
            continue
        dt = float(timestamps[f] - timestamps[f - 1])
        motion = poses.relative_motion(bev2global[f - 1], bev2global[f])
        yaw_rel = float(poses.wrap_angle(motion.yaw))
        out[f, 0:3] = motion.delta
        out[f, 3:7] = poses.matrix_to_quat(motion.rotation)
        if dt > 0:
            velocity_world[f] = (bev2global[f, :3, 3] - bev2global[f - 1, :3, 3]) / dt
            out[f, 13:16] = motion.delta / dt
            out[f, 10:13] = (0.0, 0.0, yaw_rel / dt)
            if f >= 2 and scene_ids[f - 2] == scene_ids[f]:
                R_f = bev2global[f, :3, :3]
                out[f, 7:10] = R_f.T @ (velocity_world[f] - velocity_world[f - 1]) / dt
        out[f, 16] = yaw_rel
        out[f, 17] = np.degrees(yaw_rel)
    return out.astype(np.float32)


CAN_BUS_LAYOUTS = ("relative", "reference")


def check_can_bus_layout(layout: str) -> str:
    """`layout` if it is one of `CAN_BUS_LAYOUTS`; a ValueError naming them otherwise."""
    if layout not in CAN_BUS_LAYOUTS:
        raise ValueError(f"can_bus_layout must be one of {CAN_BUS_LAYOUTS}, got {layout!r}")
    return layout


def reference_can_bus_vectors(translations: np.ndarray, quaternions_wxyz: np.ndarray) -> np.ndarray:
    """The 18-value CAN-bus vector of every keyframe in the official layout (SPEC 9).

    What the official `CustomNuScenesDataset.get_data_info` hands its model, before the
    model (`union2one` / `forward_test`) turns [0:3] and [17] into differences with the
    previous frame of the scene; the bevjax model does that subtraction in the graph from
    its explicit state, so the host keeps every slot absolute:
      [0:3]   ego2global translation (world frame, metres), as given;
      [3:7]   ego2global rotation quaternion (w, x, y, z), exactly as given (not
              normalised, sign kept);
      [7:16]  zeros here: the official pipeline puts acceleration, rotation rate and
              velocity of the nuScenes CAN-bus expansion's 'pose' messages (ego frame)
              here; `nuscenes.NuScenesSource` fills them where it reads the expansion
              (`can_bus_root`);
      [16]    patch angle in radians: [17] / 180 * pi;
      [17]    patch angle in degrees: the devkit yaw of the quaternion (`poses.quat_to_yaw`)
              in degrees, + 360 where negative, so in [0, 360).
    The host keeps float64: the loader hands float32 to the device (`loader.device_arrays`),
    where an absolute world translation of up to ~2 km resolves to ~1e-4 m (float32
    spacing 1.2e-4 m between 1024 and 2048 m), a few 1e-4 m on the difference.

    Args:
      translations: `[F, 3]` ego2global translations (world frame, metres).
      quaternions_wxyz: `[F, 4]` ego2global rotations (w, x, y, z).
    Returns:
      `[F, 18] float64`.
    """
    t = np.asarray(translations, np.float64)
    q = np.asarray(quaternions_wxyz, np.float64)
    if t.ndim != 2 or t.shape[1] != 3:
        raise ValueError(f"translations must have shape [F, 3], got {list(t.shape)}")
    if q.shape != (len(t), 4):
        raise ValueError(
            f"quaternions_wxyz must have shape [F, 4] = {[len(t), 4]}, got {list(q.shape)}"
        )
    degrees = np.degrees(poses.quat_to_yaw(q))
    degrees = np.where(degrees < 0, degrees + 360.0, degrees)
    out = np.zeros((len(t), 18), np.float64)
    out[:, 0:3] = t
    out[:, 3:7] = q
    out[:, 16] = degrees / 180.0 * np.pi
    out[:, 17] = degrees
    return out


def can_bus_in_layout(
    layout: str,
    *,
    bev2global: np.ndarray,
    timestamps: np.ndarray,
    scene_ids: np.ndarray,
    ego_translations: np.ndarray,
    ego_quaternions_wxyz: np.ndarray,
) -> np.ndarray:
    """`[F, 18]` CAN-bus vectors of a source's frames in `layout` (see `CAN_BUS_LAYOUTS`).

    'relative': `can_bus_vectors(bev2global [F, 4, 4], timestamps [F], scene_ids [F])`,
    float32; 'reference': `reference_can_bus_vectors(ego_translations [F, 3],
    ego_quaternions_wxyz [F, 4])`, float64.
    """
    if check_can_bus_layout(layout) == "relative":
        return can_bus_vectors(bev2global, timestamps, scene_ids)
    return reference_can_bus_vectors(ego_translations, ego_quaternions_wxyz)


# ------------------------------------------------------------- BEV rasters
# One rasteriser for every source's BEV masks (`gt_seg [5, H, W] uint8`, SEG_CLASSES
# order): the synthetic world's and the nuScenes map expansion's. Pixel (col, row) =
# (x, y) of the BEV frame: cell (row, col) covers x = x_min + (col + 0.5) * cell_w,
# y = y_min + (row + 0.5) * cell_h, as `geometry.bev_cell_centres` (SPEC 2: flat index
# row * W + col, x_norm = (col + 0.5) / W, y_norm = (row + 0.5) / H). opencv draws at
# fixed-point vertices with SUBPIXEL_BITS fraction bits (1/16 of a cell), so shapes
# land sub-pixel exact rather than snapped to cell corners.
SUBPIXEL_BITS = 4


def bev_pixel_mapper(bev2global: np.ndarray, bev_hw: tuple[int, int], pc_range):
    """The map world (x, y) `[..., 2]` -> continuous BEV pixel (col, row) `[..., 2]`
    float64 of the grid `bev_hw` = (H, W) over `pc_range` in the BEV frame of
    `bev2global [4, 4]` (cell centres at integer pixels; z is ignored)."""
    bev_h, bev_w = bev_hw
    x0, y0, _, x1, y1, _ = pc_range
    cell_w, cell_h = (x1 - x0) / bev_w, (y1 - y0) / bev_h
    global2bev = poses.invert_transform(np.asarray(bev2global, np.float64))

    def world_to_px(p):
        p = np.asarray(p, np.float64)
        local = p @ global2bev[:2, :2].T + global2bev[:2, 3]
        return np.stack(
            [(local[..., 0] - x0) / cell_w - 0.5, (local[..., 1] - y0) / cell_h - 0.5], -1
        )

    return world_to_px


def fixed_point(px: np.ndarray) -> np.ndarray:
    """Continuous pixel coordinates `[..., 2]` -> opencv fixed-point vertices int32."""
    return np.round(np.asarray(px) * (1 << SUBPIXEL_BITS)).astype(np.int32)


def fill_convex_polygons(canvas: np.ndarray, polygons_px, colour) -> None:
    """Fill convex polygons (each `[V, 2]` pixel (col, row), e.g. box footprints)."""
    for poly in polygons_px:
        cv2.fillConvexPoly(canvas, fixed_point(poly), colour, cv2.LINE_8, SUBPIXEL_BITS)


def draw_polylines(canvas: np.ndarray, lines_px, colour, thickness: int) -> None:
    """Draw open polylines (each `[V, 2]` pixel (col, row)) `thickness` pixels wide."""
    for line in lines_px:
        cv2.polylines(
            canvas, [fixed_point(line)], False, colour, int(thickness), cv2.LINE_8, SUBPIXEL_BITS
        )


def fill_polygons_with_holes(canvas: np.ndarray, polygons_px, colour) -> None:
    """Fill polygons with holes: each polygon is (exterior `[V, 2]`, [hole `[V_k, 2]`, ...])
    in pixel (col, row).

    opencv fills every cell a ring touches (its boundary cells included), so the exterior
    is filled, then the holes with 0: a cell is kept where the exterior touches it and no
    hole does. A polygon with holes is drawn on a scratch mask that is OR-ed in, so its
    holes never erase another polygon that covers them.
    """
    scratch = None
    for exterior, holes in polygons_px:
        holes = [fixed_point(h) for h in holes if len(h) >= 3]
        if not holes:
            cv2.fillPoly(canvas, [fixed_point(exterior)], colour, cv2.LINE_8, SUBPIXEL_BITS)
            continue
        scratch = np.zeros(canvas.shape[:2], np.uint8) if scratch is None else scratch
        scratch[:] = 0
        cv2.fillPoly(scratch, [fixed_point(exterior)], 1, cv2.LINE_8, SUBPIXEL_BITS)
        cv2.fillPoly(scratch, holes, 0, cv2.LINE_8, SUBPIXEL_BITS)
        canvas[scratch.astype(bool)] = colour
