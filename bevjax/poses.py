"""Host geometry of bevjax: poses, calibrations, the camera rig, box corners (numpy).

Everything here runs in data-loading worker processes too, so it imports numpy only
(never JAX, directly or through another bevjax module). Host functions compute in
float64. The few that the model also needs in its graph (`matrix_to_quat`, `yaw_of`,
`relative_motion`) take the array namespace as `xp` (numpy by default; the device side
passes `jax.numpy`), are unbatched or batched as stated, and keep the input dtype there.

- quaternions (w, x, y, z; nuScenes / pyquaternion convention) and rigid transforms;
- yaw: `yaw_of` (rotation), `quat_to_yaw` (quaternion), `wrap_angle`;
- `relative_motion`: the motion between two poses, shared by the CAN-bus vector (host
  `data.common.can_bus_vectors`, device `model.relative_can_bus`), the scene-continuity
  test and the history warp (`geometry.align_history`);
- the `lidar2img` matrix from a calibration, and a nuScenes-like camera rig (SPEC 7);
- `box_corners` / `bev_corners` of 9-value boxes.

Frames: the BEV frame is whatever the data provides (ego or reference LiDAR), with x, y
on the ground plane and z up. Camera frames are OpenCV's: x right, y down, z forward.
"""

from __future__ import annotations

import math
from types import ModuleType
from typing import NamedTuple

import numpy as np


def _check_last_dim(name: str, array: np.ndarray, size: int) -> None:
    shape = np.shape(array)
    if len(shape) < 1 or shape[-1] != size:
        raise ValueError(f"{name} must have shape [..., {size}], got {list(shape)}")


# ----------------------------------------------------------------- rotations
def quat_to_matrix(q: np.ndarray) -> np.ndarray:
    """Rotation matrices from quaternions: `[..., 4]` (w, x, y, z) -> `[..., 3, 3]` (float64).

    The quaternion is normalised first (nuScenes / pyquaternion convention: it rotates
    vectors from the child frame into the parent frame).
    """
    q = np.asarray(q, np.float64)
    _check_last_dim("q", q, 4)
    norm = np.linalg.norm(q, axis=-1, keepdims=True)
    if np.any(norm == 0):
        raise ValueError("q must be non-zero quaternions (w, x, y, z)")
    w, x, y, z = np.moveaxis(q / norm, -1, 0)
    rows = [
        [1 - 2 * (y * y + z * z), 2 * (x * y - w * z), 2 * (x * z + w * y)],
        [2 * (x * y + w * z), 1 - 2 * (x * x + z * z), 2 * (y * z - w * x)],
        [2 * (x * z - w * y), 2 * (y * z + w * x), 1 - 2 * (x * x + y * y)],
    ]
    return np.stack([np.stack(r, axis=-1) for r in rows], axis=-2)


def matrix_to_quat(R: np.ndarray, xp: ModuleType = np) -> np.ndarray:
    """Quaternions from rotation matrices: `[..., 3, 3]` -> `[..., 4]` (w, x, y, z), w >= 0.

    Shepperd's method: build the quaternion from the largest of w, x, y, z so the
    division is always by a number of at least 1/2 (accurate for small rotations too,
    where 1 + R_00 - R_11 - R_22 and the like cancel). Numpy float64 by default;
    `xp=jax.numpy` keeps the input dtype and is jittable and vmappable.
    """
    R = np.asarray(R, np.float64) if xp is np else xp.asarray(R)
    if R.shape[-2:] != (3, 3):
        raise ValueError(f"R must have shape [..., 3, 3], got {list(R.shape)}")
    r = {(i, j): R[..., i, j] for i in range(3) for j in range(3)}
    trace = r[0, 0] + r[1, 1] + r[2, 2]
    # 4 q_k^2 for k = w, x, y, z: 1 + trace, then 1 + 2 R_ii - trace.
    big = xp.stack([1 + trace] + [1 + 2 * r[i, i] - trace for i in range(3)], axis=-1)
    s = 2 * xp.sqrt(xp.maximum(big, 1e-12))  # 4 q_k for each case k
    # 4 q_k q_m for all pairs (k, m); case k then divides by 4 q_k.
    products = {
        ("w", "x"): r[2, 1] - r[1, 2],
        ("w", "y"): r[0, 2] - r[2, 0],
        ("w", "z"): r[1, 0] - r[0, 1],
        ("x", "y"): r[0, 1] + r[1, 0],
        ("x", "z"): r[0, 2] + r[2, 0],
        ("y", "z"): r[1, 2] + r[2, 1],
    }
    names = ("w", "x", "y", "z")
    cases = []
    for k, name_k in enumerate(names):
        components = []
        for name_m in names:
            if name_m == name_k:
                components.append(s[..., k] / 4)
            else:
                pair = tuple(sorted((name_k, name_m), key=names.index))
                components.append(products[pair] / s[..., k])
        cases.append(xp.stack(components, axis=-1))
    candidates = xp.stack(cases, axis=-2)  # [..., case, 4]
    choice = xp.argmax(big, axis=-1)
    q = xp.take_along_axis(candidates, choice[..., None, None], axis=-2)[..., 0, :]
    q = q / xp.linalg.norm(q, axis=-1, keepdims=True)
    return xp.where(q[..., :1] < 0, -q, q)


def make_transform(R: np.ndarray, t: np.ndarray) -> np.ndarray:
    """Rigid transforms `[..., 4, 4]` from rotations `[..., 3, 3]` and translations `[..., 3]`."""
    R = np.asarray(R, np.float64)
    t = np.asarray(t, np.float64)
    if R.shape[-2:] != (3, 3):
        raise ValueError(f"R must have shape [..., 3, 3], got {list(R.shape)}")
    _check_last_dim("t", t, 3)
    batch = np.broadcast_shapes(R.shape[:-2], t.shape[:-1])
    T = np.zeros((*batch, 4, 4))
    T[..., :3, :3] = R
    T[..., :3, 3] = t
    T[..., 3, 3] = 1.0
    return T


def invert_transform(T: np.ndarray) -> np.ndarray:
    """Inverse of rigid transforms `[..., 4, 4]`: (R, t) -> (R^T, -R^T t)."""
    T = np.asarray(T, np.float64)
    if T.shape[-2:] != (4, 4):
        raise ValueError(f"T must have shape [..., 4, 4], got {list(T.shape)}")
    R_t = np.swapaxes(T[..., :3, :3], -1, -2)
    return make_transform(R_t, -np.einsum("...ij,...j->...i", R_t, T[..., :3, 3]))


def yaw_to_quat(yaw: float | np.ndarray) -> np.ndarray:
    """Quaternion (w, x, y, z) `[..., 4]` of a rotation by `yaw` radians about +z."""
    half = 0.5 * np.asarray(yaw, np.float64)
    zeros = np.zeros_like(half)
    return np.stack([np.cos(half), zeros, zeros, np.sin(half)], axis=-1)


def quat_to_yaw(q: np.ndarray) -> float | np.ndarray:
    """Yaw (radians, in (-pi, pi]) of the x axis rotated by `q` (w, x, y, z).

    The nuScenes devkit's `quaternion_yaw`: v = R(q) (1, 0, 0), yaw = arctan2(v_y, v_x).
    Written from the quaternion directly (R(q) e_x = (w^2 + x^2 - y^2 - z^2,
    2 (xy + wz), 2 (xz - wy)) / |q|^2), so a non-unit quaternion gives the yaw of its
    normalised rotation, as the devkit's normalising `rotation_matrix` does.
    `q [4]` gives a float, `q [..., 4]` an array `[...]`.
    """
    q = np.asarray(q, np.float64)
    _check_last_dim("q", q, 4)
    w, x, y, z = np.moveaxis(q, -1, 0)
    yaw = np.arctan2(2.0 * (x * y + w * z), w * w + x * x - y * y - z * z)
    return float(yaw) if np.ndim(yaw) == 0 else yaw


def yaw_of(R: np.ndarray, xp: ModuleType = np) -> np.ndarray:
    """Heading `[...]` (radians, in (-pi, pi]) of the rotated x axis of `R [..., 3, 3]`."""
    return xp.arctan2(R[..., 1, 0], R[..., 0, 0])


def wrap_angle(a: np.ndarray) -> np.ndarray:
    """Angles wrapped to [-pi, pi)."""
    return (np.asarray(a) + np.pi) % (2 * np.pi) - np.pi


# ----------------------------------------------------------- relative motion
class RelativeMotion(NamedTuple):
    """The motion from pose `prev` to pose `cur` (see `relative_motion`)."""

    rotation: np.ndarray  # [3, 3] R_prev^T R_cur
    rotation_minus_identity: np.ndarray  # [3, 3] R_prev^T (R_cur - R_prev)
    translation: np.ndarray  # [3] R_prev^T (t_cur - t_prev): cur's origin in prev's frame
    delta: np.ndarray  # [3] R_cur^T (t_cur - t_prev): the same step in cur's frame
    angle: np.ndarray  # [] rotation angle (radians, in [0, pi])
    yaw: np.ndarray  # [] yaw of `rotation` (radians, in (-pi, pi])


def relative_motion(prev: np.ndarray, cur: np.ndarray, xp: ModuleType = np) -> RelativeMotion:
    """The motion between two poses `[4, 4]` (frame -> world), arranged so that large world
    terms cancel. Unbatched: loop on the host, vmap on the device (`xp=jax.numpy`).

    inv(prev) @ cur = (R_rel, t_rel) = (`rotation`, `translation`). World translations reach
    kilometres, where float32 resolves ~0.1 mm: subtracting the translations first, and
    writing R_rel - I as R_prev^T (R_cur - R_prev), keeps the error at the size of the
    motion, and identical poses give exactly zero. The angle comes from the trace of that
    difference (cos angle = 1 + trace / 2), so small angles keep their precision. Both
    poses are assumed rigid (R^T = R^-1).
    """
    r_prev, r_cur = prev[:3, :3], cur[:3, :3]
    step = cur[:3, 3] - prev[:3, 3]
    rotation = r_prev.T @ r_cur
    rotation_minus_identity = r_prev.T @ (r_cur - r_prev)
    cos_angle = xp.clip(1.0 + 0.5 * xp.trace(rotation_minus_identity), -1.0, 1.0)
    return RelativeMotion(
        rotation=rotation,
        rotation_minus_identity=rotation_minus_identity,
        translation=r_prev.T @ step,
        delta=r_cur.T @ step,
        angle=xp.arccos(cos_angle),
        yaw=yaw_of(rotation, xp),
    )


# --------------------------------------------------------------- calibration
def lidar2img_from_calibration(K: np.ndarray, cam2bev: np.ndarray) -> np.ndarray:
    """BEV frame -> image pixels `[..., 4, 4]`: K (as 4x4) @ inv(cam2bev) (float64).

    Args:
      K: `[..., 3, 3]` camera intrinsics.
      cam2bev: `[..., 4, 4]` camera pose in the BEV frame (camera -> BEV).
    """
    K = np.asarray(K, np.float64)
    cam2bev = np.asarray(cam2bev, np.float64)
    if K.shape[-2:] != (3, 3):
        raise ValueError(f"K must have shape [..., 3, 3], got {list(K.shape)}")
    if cam2bev.shape[-2:] != (4, 4):
        raise ValueError(f"cam2bev must have shape [..., 4, 4], got {list(cam2bev.shape)}")
    K4 = np.broadcast_to(np.eye(4), (*K.shape[:-2], 4, 4)).copy()
    K4[..., :3, :3] = K
    return K4 @ invert_transform(cam2bev)


def scale_lidar2img(lidar2img: np.ndarray, sx: float, sy: float) -> np.ndarray:
    """`lidar2img [..., 4, 4]` after resizing the image by (sx, sy): diag(sx, sy, 1, 1) @ it.

    Like the reference pipeline this scales pixel coordinates about the image corner
    (u' = sx u), ignoring OpenCV's half-pixel-centre shift of 0.5 (s - 1).
    """
    lidar2img = np.asarray(lidar2img, np.float64)
    if lidar2img.shape[-2:] != (4, 4):
        raise ValueError(f"lidar2img must have shape [..., 4, 4], got {list(lidar2img.shape)}")
    return np.diag([sx, sy, 1.0, 1.0]) @ lidar2img


# (name, yaw deg CCW from forward, position in the ego frame (m), focal length (px)), SPEC 7.
_NUSCENES_LIKE_CAMERAS = (
    ("CAM_FRONT", 0.0, (1.70, 0.02, 1.51), 1266.0),
    ("CAM_FRONT_RIGHT", -55.0, (1.55, -0.49, 1.50), 1260.0),
    ("CAM_FRONT_LEFT", 55.0, (1.52, 0.49, 1.51), 1272.0),
    ("CAM_BACK", 180.0, (0.03, 0.00, 1.57), 809.0),
    ("CAM_BACK_LEFT", 110.0, (1.04, 0.48, 1.56), 1256.0),
    ("CAM_BACK_RIGHT", -110.0, (1.02, -0.48, 1.56), 1259.0),
)
_NUSCENES_IMAGE_HW = (900, 1600)
_NUSCENES_PRINCIPAL_POINT = (800.0, 480.0)


def horizontal_camera_rotation(yaw: float) -> np.ndarray:
    """cam -> ego rotation `[3, 3]` of a camera looking horizontally at `yaw` (rad, CCW).

    Columns are the camera axes in the ego frame (x forward, y left, z up): camera z
    (optical axis) = (cos yaw, sin yaw, 0), camera x (right) = (sin yaw, -cos yaw, 0),
    camera y (down) = (0, 0, -1).
    """
    c, s = math.cos(yaw), math.sin(yaw)
    return np.array([[s, 0.0, c], [-c, 0.0, s], [0.0, -1.0, 0.0]])


def nuscenes_like_rig(scale: float = 1.0) -> dict:
    """The nuScenes-like six-camera rig of SPEC 7, for images resized by `scale`.

    Returns a dict of numpy float64 arrays:
      names: tuple of 6 camera names (nuScenes order: front, front right, front left,
        back, back left, back right);
      K: `[6, 3, 3]` intrinsics (focal and principal point (800, 480) times `scale`);
      cam2ego: `[6, 4, 4]` camera -> ego (x forward, y left, z up) poses;
      ego2img: `[6, 4, 4]` ego -> pixels (the lidar2img when the BEV frame is the ego);
      image_hw: (height, width) = round((900, 1600) * scale).
    """
    if not scale > 0:
        raise ValueError(f"scale must be > 0, got {scale}")
    names, Ks, poses = [], [], []
    cx, cy = _NUSCENES_PRINCIPAL_POINT
    for name, yaw_deg, position, focal in _NUSCENES_LIKE_CAMERAS:
        names.append(name)
        Ks.append(np.array([[focal, 0.0, cx], [0.0, focal, cy], [0.0, 0.0, 1.0]]))
        poses.append(make_transform(horizontal_camera_rotation(math.radians(yaw_deg)), position))
    K = np.diag([scale, scale, 1.0]) @ np.stack(Ks)
    cam2ego = np.stack(poses)
    image_hw = tuple(int(round(n * scale)) for n in _NUSCENES_IMAGE_HW)
    return {
        "names": tuple(names),
        "K": K,
        "cam2ego": cam2ego,
        "ego2img": lidar2img_from_calibration(K, cam2ego),
        "image_hw": image_hw,
    }


# ------------------------------------------------------------------ box corners
# Corner signs (length, width) of a footprint, counter-clockwise seen from above:
# front-left, back-left, back-right, front-right (front = +length axis).
_FOOTPRINT_SIGNS = np.array([[1, 1], [-1, 1], [-1, -1], [1, -1]], np.float64)


def box_corners(boxes: np.ndarray) -> np.ndarray:
    """Corners `[..., 8, 3]` of boxes `[..., >=7]` (x, y, z centre, w, l, h, yaw, ...).

    Bottom face 0-3 then top face 4-7 (corner k + 4 above corner k), each counter-clockwise
    seen from above from the front-left corner: front-left, back-left, back-right,
    front-right. Front is the length axis (cos yaw, sin yaw), left the width axis
    (-sin yaw, cos yaw). Float64.
    """
    boxes = np.asarray(boxes, np.float64)
    _check_last_dim("boxes", boxes[..., :7], 7)
    centre, yaw = boxes[..., None, :3], boxes[..., None, 6]  # [..., 1, 3], [..., 1]
    half_lw = 0.5 * np.stack([boxes[..., 4], boxes[..., 3]], -1)  # [..., 2]
    local = _FOOTPRINT_SIGNS * half_lw[..., None, :]  # [..., 4, 2]
    c, s = np.cos(yaw), np.sin(yaw)
    x = c * local[..., 0] - s * local[..., 1] + centre[..., 0]
    y = s * local[..., 0] + c * local[..., 1] + centre[..., 1]
    half_h = 0.5 * boxes[..., None, 5]
    bottom = np.stack([x, y, np.broadcast_to(centre[..., 2] - half_h, x.shape)], -1)
    top = np.stack([x, y, np.broadcast_to(centre[..., 2] + half_h, x.shape)], -1)
    return np.concatenate([bottom, top], axis=-2)


def bev_corners(boxes: np.ndarray) -> np.ndarray:
    """Footprints `[..., 4, 2]` (x, y) of boxes `[..., >=7]`, counter-clockwise from the
    front-left corner: the bottom face of `box_corners`."""
    return box_corners(boxes)[..., :4, :2]
