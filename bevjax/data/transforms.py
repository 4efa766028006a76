"""Image and rig transforms of frames (opencv + numpy; they run in grain workers).

Every function takes a frame (the dict of the contract, `images [N, H, W, 3] uint8`) and
returns a new frame. The geometric ones keep `images` and `lidar2img` consistent: a BEV
point projected with the new `lidar2img` lands where the transformed images show it.

Pixel convention: `lidar2img` maps to OpenCV pixel coordinates (pixel (0, 0) centred at
u = v = 0), as nuScenes' intrinsics. Resizing uses OpenCV's exact pixel-centre mapping
u' = s u + 0.5 (s - 1); the reference pipeline (and `poses.scale_lidar2img`) drop the
0.5 (s - 1) shift, a difference of at most half a pixel.

Horizontal flip (`flip_rig`) mirrors the whole world in a vertical plane through the BEV
origin, together with every image: by default across the axis perpendicular to the
front camera (the ego's left-right mirror; BEV y for the ego frame, x for the nuScenes
LiDAR frame). A mirrored rig is the same rig with left and right cameras swapped, so the
camera slots are permuted back to their directions (CAM_FRONT_LEFT's slot then holds the
mirrored CAM_FRONT_RIGHT image, which now looks to the left); the matrices move with the
images, so geometry is right with or without the permutation, and the permutation keeps
the learned camera embeddings meaningful. Boxes, yaw, velocities and the CAN-bus motion
are mirrored; `bev2global` becomes M @ bev2global @ F with world mirror M = diag(1, -1, 1)
so it stays a rotation and relative poses between frames are the mirrored ones.
The CAN-bus mirror is that of the 'relative' layout (`common.can_bus_vectors`); frames in
the 'reference' layout (absolute world pose) must not be flipped: the official pipeline
never flips, and the loader refuses `flip_prob > 0` with that layout.

GridMask is not a host transform: the model applies it on the device to normalised
images (holes exactly 0 after normalisation), as the official code does.
"""

from __future__ import annotations

import math

import cv2
import numpy as np


def _copy(frame: dict) -> dict:
    return dict(frame)


def resize(frame: dict, hw: tuple[int, int], interpolation: int = cv2.INTER_LINEAR) -> dict:
    """Resize every camera to `hw` = (H, W); `lidar2img` <- S @ lidar2img.

    S maps pixel centres exactly as cv2.resize does: u' = sx u + 0.5 (sx - 1), same for v.
    """
    images = frame["images"]
    h0, w0 = images.shape[1:3]
    h, w = int(hw[0]), int(hw[1])
    if (h, w) == (h0, w0):
        return frame
    out = _copy(frame)
    out["images"] = np.stack([cv2.resize(im, (w, h), interpolation=interpolation) for im in images])
    sx, sy = w / w0, h / h0
    scale = np.diag([sx, sy, 1.0, 1.0])
    # Homogeneous pixels: the shift multiplies the depth row.
    scale[0, 2], scale[1, 2] = 0.5 * (sx - 1.0), 0.5 * (sy - 1.0)
    out["lidar2img"] = (scale @ frame["lidar2img"].astype(np.float64)).astype(np.float32)
    return out


def rescale(frame: dict, scale: float) -> dict:
    """Resize by a factor (the same for every camera): (H, W) -> round((H, W) * scale)."""
    h0, w0 = frame["images"].shape[1:3]
    return resize(frame, (int(round(h0 * scale)), int(round(w0 * scale))))


def crop(frame: dict, top: int, left: int, hw: tuple[int, int]) -> dict:
    """The window `[top : top + H, left : left + W]` of every image, zeros outside.

    Negative offsets or windows past the image pad with zeros; `lidar2img` shifts by
    (-left, -top).
    """
    images = frame["images"]
    n, h0, w0, c = images.shape
    h, w = int(hw[0]), int(hw[1])
    out_images = np.zeros((n, h, w, c), images.dtype)
    src_t, src_l = max(top, 0), max(left, 0)
    src_b, src_r = min(top + h, h0), min(left + w, w0)
    if src_b > src_t and src_r > src_l:
        out_images[:, src_t - top : src_b - top, src_l - left : src_r - left] = images[
            :, src_t:src_b, src_l:src_r
        ]
    shift = np.eye(4)
    shift[0, 2], shift[1, 2] = -left, -top
    out = _copy(frame)
    out["images"] = out_images
    out["lidar2img"] = (shift @ frame["lidar2img"].astype(np.float64)).astype(np.float32)
    return out


def pad_to_multiple(frame: dict, divisor: int = 32) -> dict:
    """Zero-pad bottom and right to a multiple of `divisor` (`lidar2img` unchanged)."""
    h0, w0 = frame["images"].shape[1:3]
    h, w = -(-h0 // divisor) * divisor, -(-w0 // divisor) * divisor
    return frame if (h, w) == (h0, w0) else crop(frame, 0, 0, (h, w))


def front_axis(lidar2img: np.ndarray) -> np.ndarray:
    """Unit optical axes `[N, 2]` of the cameras in the BEV plane (from `lidar2img`).

    Row 2 of lidar2img is the depth row K[2] @ bev2cam = the camera z axis (for K with
    last row (0, 0, 1)).
    """
    axis = np.asarray(lidar2img, np.float64)[:, 2, :2]
    return axis / np.maximum(np.linalg.norm(axis, axis=1, keepdims=True), 1e-12)


def flip_rig(frame: dict, mirror_axis: int | None = None, permute_cameras: bool = True) -> dict:
    """Mirror the world and flip every image horizontally (see the module docstring).

    `can_bus` is mirrored as the 'relative' layout; never flip 'reference'-layout frames.

    Args:
      mirror_axis: 0 mirrors BEV x, 1 mirrors BEV y; None picks the axis perpendicular to
        camera 0's optical axis (the ego's left-right).
      permute_cameras: move the mirrored cameras back to the slots of their directions.
    """
    images = frame["images"]
    w = images.shape[2]
    lidar2img = frame["lidar2img"].astype(np.float64)
    if mirror_axis is None:
        forward = front_axis(lidar2img)[0]
        mirror_axis = 1 if abs(forward[0]) >= abs(forward[1]) else 0
    F3 = np.eye(3)
    F3[mirror_axis, mirror_axis] = -1.0
    F = np.eye(4)
    F[:3, :3] = F3
    # u' = (W - 1) - u: in homogeneous pixels, row0' = (W - 1) row2 - row0.
    H = np.eye(4)
    H[0, 0], H[0, 2] = -1.0, w - 1.0
    new_l2i = H @ lidar2img @ F
    new_images = images[:, :, ::-1]
    if permute_cameras:
        before = front_axis(lidar2img)
        after = front_axis(new_l2i)
        cos = before @ after.T  # [slot, mirrored camera]
        perm = np.argmax(cos, axis=1)
        if len(set(perm.tolist())) == len(perm) and np.all(
            cos[np.arange(len(perm)), perm] > math.cos(math.radians(25))
        ):
            new_l2i = new_l2i[perm]
            new_images = new_images[perm]
    out = _copy(frame)
    out["images"] = np.ascontiguousarray(new_images)
    out["lidar2img"] = new_l2i.astype(np.float32)
    M = np.diag([1.0, -1.0, 1.0, 1.0])
    out["bev2global"] = M @ np.asarray(frame["bev2global"], np.float64) @ F
    if "ego_translation" in frame:
        out["ego_translation"] = M[:3, :3] @ np.asarray(frame["ego_translation"], np.float64)
    if "gt_boxes" in frame:
        boxes = np.array(frame["gt_boxes"], copy=True)
        boxes[:, mirror_axis] *= -1.0
        boxes[:, 7 + mirror_axis] *= -1.0
        c, s = np.cos(boxes[:, 6]), np.sin(boxes[:, 6])
        boxes[:, 6] = np.arctan2(F3[1, 1] * s, F3[0, 0] * c)
        out["gt_boxes"] = boxes
    if "gt_seg" in frame:  # [S, H, W] masks, row = y, column = x of the BEV frame
        seg = np.asarray(frame["gt_seg"])
        out["gt_seg"] = np.ascontiguousarray(seg[:, ::-1] if mirror_axis == 1 else seg[..., ::-1])
    if "can_bus" in frame:
        can = np.array(frame["can_bus"], np.float64, copy=True)
        can[0:3] = F3 @ can[0:3]
        can[4:7] = -F3 @ can[4:7]  # quaternion vector part of F R F (det F = -1)
        can[7:10] = F3 @ can[7:10]
        can[10:13] = -F3 @ can[10:13]  # angular velocity is a pseudo-vector
        can[13:16] = F3 @ can[13:16]
        can[16:18] = -can[16:18]
        out["can_bus"] = can.astype(np.float32)
    return out


def _affine_lut(scale: float, offset: float) -> np.ndarray:
    return np.clip(np.arange(256, dtype=np.float32) * scale + offset + 0.5, 0, 255).astype(np.uint8)


def photometric_distortion(
    frame: dict,
    rng: np.random.Generator,
    brightness_delta: float = 32.0,
    contrast_range: tuple[float, float] = (0.5, 1.5),
    saturation_range: tuple[float, float] = (0.5, 1.5),
    hue_delta: float = 18.0,
) -> dict:
    """Per-camera random brightness, contrast, saturation, hue (each with p = 0.5).

    As mmdet's PhotoMetricDistortion (contrast before or after the HSV steps at random),
    without its random channel swap (the synthetic world's class colours must stay).
    Computed in uint8 with lookup tables and 8-bit HSV (hue in 2-degree steps) for speed;
    the reference clips only at the end, here each step clips to [0, 255].
    """
    out_images = []
    for image in frame["images"]:
        scale, offset = 1.0, 0.0
        if rng.integers(2):
            offset = rng.uniform(-brightness_delta, brightness_delta)
        contrast_first = bool(rng.integers(2))
        if contrast_first and rng.integers(2):
            c = rng.uniform(*contrast_range)
            scale, offset = scale * c, offset * c
        img = cv2.LUT(image, _affine_lut(scale, offset)) if (scale, offset) != (1.0, 0.0) else image
        do_saturation, do_hue = bool(rng.integers(2)), bool(rng.integers(2))
        saturation = rng.uniform(*saturation_range) if do_saturation else 1.0
        hue = rng.uniform(-hue_delta, hue_delta) if do_hue else 0.0
        if do_saturation or do_hue:
            hsv = cv2.cvtColor(np.ascontiguousarray(img), cv2.COLOR_RGB2HSV)  # H in [0, 180)
            if do_saturation:
                hsv[..., 1] = cv2.LUT(hsv[..., 1], _affine_lut(saturation, 0.0))
            if do_hue:
                shift = int(round(hue / 2.0))
                hsv[..., 0] = ((hsv[..., 0].astype(np.int16) + shift) % 180).astype(np.uint8)
            img = cv2.cvtColor(hsv, cv2.COLOR_HSV2RGB)
        if not contrast_first and rng.integers(2):
            img = cv2.LUT(img, _affine_lut(rng.uniform(*contrast_range), 0.0))
        out_images.append(img)
    out = _copy(frame)
    out["images"] = np.stack(out_images)
    return out
