"""Camera-extrinsics noise (paper appendix, "Robustness on Camera Extrinsics").

Noise level i: each camera's rotation gets three independent angles ~ N(0, variance i)
degrees (std sqrt(i)) about its x, y, z axes, and its position three independent offsets
~ N(0, variance 5 i) centimetres (std sqrt(5 i)) along the BEV frame's x, y, z.

How it enters `lidar2img` (BEV frame -> pixels, = K4 @ bev2cam): the calibration we
were given says the camera sits at cam2bev = (R_c, t_c); in truth the camera sits at
(R_c @ R_d, t_c + dt). Rays are then cast with the wrong pose, which is what a biased
extrinsic does to projection, while the intrinsics K stay exact:

    bev2cam' = inv([[R_c R_d, t_c + dt], [0, 1]]),   lidar2img' = K4 @ bev2cam'.

K comes from the caller or, when only lidar2img is known, from the RQ decomposition of
its 3x3 part (K upper triangular with positive diagonal, times a rotation). Level 0
returns the input unchanged, bit for bit. All randomness comes from a numpy Generator.
"""

from __future__ import annotations

from collections.abc import Mapping
from typing import Any

import numpy as np
import scipy.linalg

from bevjax import poses


def _axis_rotations(angles_deg: np.ndarray) -> np.ndarray:
    """Rotations [..., 3, 3] = Rz(c) @ Ry(b) @ Rx(a) of per-axis angles [..., 3] (degrees)."""
    a, b, c = np.moveaxis(np.deg2rad(angles_deg), -1, 0)
    one, zero = np.ones_like(a), np.zeros_like(a)

    def stack(rows):
        return np.stack([np.stack(r, axis=-1) for r in rows], axis=-2)

    rx = stack([[one, zero, zero], [zero, np.cos(a), -np.sin(a)], [zero, np.sin(a), np.cos(a)]])
    ry = stack([[np.cos(b), zero, np.sin(b)], [zero, one, zero], [-np.sin(b), zero, np.cos(b)]])
    rz = stack([[np.cos(c), -np.sin(c), zero], [np.sin(c), np.cos(c), zero], [zero, zero, one]])
    return rz @ ry @ rx


def sample_extrinsic_noise(
    level: float, shape: tuple[int, ...], rng: np.random.Generator
) -> tuple[np.ndarray, np.ndarray]:
    """Noise of one level for cameras of `shape` (e.g. (N,) or (B, N)).

    Returns:
      angles_deg [*shape, 3]: rotation angles about the camera x, y, z axes (degrees).
      offsets_m [*shape, 3]: position offsets along the BEV x, y, z (metres).
    """
    if level < 0:
        raise ValueError(f"noise level must be >= 0, got {level}")
    angles = rng.normal(0.0, np.sqrt(level), (*shape, 3))
    offsets_cm = rng.normal(0.0, np.sqrt(5.0 * level), (*shape, 3))
    return angles, offsets_cm / 100.0


def intrinsics_from_lidar2img(lidar2img: np.ndarray) -> np.ndarray:
    """K [..., 3, 3] from `lidar2img [..., 4, 4]` = K4 @ bev2cam by RQ of the 3x3 part."""
    lidar2img = np.asarray(lidar2img, np.float64)
    if lidar2img.shape[-2:] != (4, 4):
        raise ValueError(f"lidar2img must be [..., 4, 4], got {lidar2img.shape}")
    flat = lidar2img.reshape(-1, 4, 4)
    out = np.empty((flat.shape[0], 3, 3))
    for i, matrix in enumerate(flat):
        if not np.allclose(matrix[3], [0, 0, 0, 1]):
            raise ValueError(f"lidar2img[{i}] last row must be [0, 0, 0, 1], got {matrix[3]}")
        upper, rotation = scipy.linalg.rq(matrix[:3, :3])
        signs = np.sign(np.diag(upper))
        upper = upper * signs[None, :]
        rotation = signs[:, None] * rotation
        if np.linalg.det(rotation) < 0:
            raise ValueError(f"lidar2img[{i}] is not K @ (a rotation): det of its rotation < 0")
        out[i] = upper
    return out.reshape(lidar2img.shape[:-2] + (3, 3))


def perturb_lidar2img(
    lidar2img: np.ndarray,
    level: float,
    rng: np.random.Generator,
    intrinsics: np.ndarray | None = None,
) -> tuple[np.ndarray, dict[str, np.ndarray]]:
    """`lidar2img [..., N, 4, 4]` with extrinsics noise of `level` (independent per camera).

    Args:
      lidar2img: BEV frame -> pixels, K4 @ bev2cam, per camera.
      level: noise level i (0: the input, unchanged).
      rng: numpy Generator (the only source of randomness).
      intrinsics: optional K [..., N, 3, 3]; default: RQ of lidar2img's 3x3 part.
    Returns:
      (noisy lidar2img, same shape and dtype; {'angles_deg', 'offsets_m'} sampled).
    """
    lidar2img = np.asarray(lidar2img)
    if lidar2img.ndim < 2 or lidar2img.shape[-2:] != (4, 4):
        raise ValueError(f"lidar2img must be [..., N, 4, 4], got {lidar2img.shape}")
    cams = lidar2img.shape[:-2]
    angles, offsets = sample_extrinsic_noise(level, cams, rng)
    if level == 0:
        return lidar2img.copy(), {"angles_deg": angles, "offsets_m": offsets}
    matrix = lidar2img.astype(np.float64)
    if intrinsics is None:
        intrinsics = intrinsics_from_lidar2img(matrix)
    intrinsics = np.asarray(intrinsics, np.float64)
    if intrinsics.shape != cams + (3, 3):
        raise ValueError(
            f"intrinsics must be [..., N, 3, 3] = {cams + (3, 3)}, got {intrinsics.shape}"
        )
    k4 = np.broadcast_to(np.eye(4), cams + (4, 4)).copy()
    k4[..., :3, :3] = intrinsics
    bev2cam = np.linalg.solve(k4, matrix)
    cam2bev = poses.invert_transform(bev2cam)
    noisy_cam2bev = poses.make_transform(
        cam2bev[..., :3, :3] @ _axis_rotations(angles), cam2bev[..., :3, 3] + offsets
    )
    noisy = k4 @ poses.invert_transform(noisy_cam2bev)
    return noisy.astype(lidar2img.dtype), {"angles_deg": angles, "offsets_m": offsets}


def perturb_frame(
    frame: Mapping[str, Any],
    level: float,
    rng: np.random.Generator,
    intrinsics: np.ndarray | None = None,
) -> dict[str, Any]:
    """A copy of a frame (or batch) whose `lidar2img` carries extrinsics noise of `level`
    (host-side transform for noisy evaluation sweeps and noisy training)."""
    if "lidar2img" not in frame:
        raise ValueError("frame has no 'lidar2img' key")
    out = dict(frame)
    out["lidar2img"], _ = perturb_lidar2img(frame["lidar2img"], level, rng, intrinsics)
    return out
