"""Geometry of bevjax: BEV grid, camera projection, camera models, ego-motion warp, box code.

Device functions (jax.numpy, jittable, vmappable). They compute in at least float32,
whatever the input dtype (bfloat16 inputs give float32 outputs; float64 inputs stay
float64 only when x64 is enabled):

- the BEV grid: `reference_points_2d`, `bev_cell_centres`, `pillar_points` (SPEC 2);
- `project_to_cameras`: BEV-frame points -> normalised image points + hit mask (SPEC 2);
- camera models for calibrations that carry distortion (MCAP `CameraCalibration`
  names): `distort`, `project_camera` and its inverse `unproject_pixels` (optimistix);
- `align_history`: resample the previous BEV map onto the current grid (exact SE(3));
- `encode_boxes` / `decode_boxes`: the 10-value box code of SPEC 3.

The host geometry (numpy float64, no JAX) for data, eval and the synthetic world
(quaternions, rigid transforms, relative motion, `lidar2img` from a calibration, the
nuScenes-like rig, box corners) lives in `bevjax.poses`; the ranges (`PC_RANGE`,
`POST_CENTER_RANGE`) in `bevjax.constants`.

Frames: the BEV frame is whatever the data provides (ego or reference LiDAR), with x, y
on the ground plane and z up. Camera frames are OpenCV's: x right, y down, z forward.
"""

from __future__ import annotations

import math
from collections.abc import Sequence

import jax
import jax.numpy as jnp
import numpy as np
import optimistix as optx

from bevjax import poses
from bevjax.constants import PC_RANGE

# Reference-code constant: a point counts as in front of a camera when depth > EPS, and
# the perspective division uses max(depth, EPS).
PROJECTION_EPS = 1e-5

# MCAP / ROS distortion model names -> number of coefficients in D (OpenCV order).
DISTORTION_MODELS = {
    "pinhole": 0,
    "plumb_bob": 5,  # k1, k2, p1, p2, k3
    "rational_polynomial": 8,  # k1, k2, p1, p2, k3, k4, k5, k6
    "kannala_brandt": 4,  # k1, k2, k3, k4 (OpenCV fisheye: equidistant + polynomial)
}
# Other spellings found in the wild for the same models.
_MODEL_ALIASES = {"": "pinhole", "none": "pinhole", "equidistant": "kannala_brandt"}


# ------------------------------------------------------------------------ helpers
def _compute_dtype(*arrays: jax.Array) -> jnp.dtype:
    """float32 for low-precision or float32 inputs, float64 when x64 and an input is f64.

    Decided here rather than by `jnp.result_type`, which refuses bfloat16 with float32
    under strict dtype promotion.
    """
    wide = any(jnp.asarray(a).dtype == jnp.float64 for a in arrays)
    return jnp.dtype(jnp.float64 if wide and jax.config.jax_enable_x64 else jnp.float32)


def _check_shape(name: str, array: jax.Array, expected: Sequence[int | None]) -> None:
    """Raise a ValueError naming `name` unless `array` has `expected` shape (None: any)."""
    shape = tuple(np.shape(array))
    ok = len(shape) == len(expected) and all(
        e is None or s == e for s, e in zip(shape, expected, strict=True)
    )
    if not ok:
        pretty = "[" + ", ".join("*" if e is None else str(e) for e in expected) + "]"
        raise ValueError(f"{name} must have shape {pretty}, got {list(shape)}")


def _check_last_dim(name: str, array: jax.Array, size: int) -> None:
    shape = tuple(np.shape(array))
    if len(shape) < 1 or shape[-1] != size:
        raise ValueError(f"{name} must have shape [..., {size}], got {list(shape)}")


def _check_range(pc_range: Sequence[float]) -> tuple[float, ...]:
    pc_range = tuple(float(v) for v in pc_range)
    if len(pc_range) != 6:
        raise ValueError(
            f"pc_range must be (x_min, y_min, z_min, x_max, y_max, z_max), got {pc_range}"
        )
    if not (pc_range[3] > pc_range[0] and pc_range[4] > pc_range[1] and pc_range[5] > pc_range[2]):
        raise ValueError(f"pc_range must have max > min on every axis, got {pc_range}")
    return pc_range


def _check_grid(bev_h: int, bev_w: int) -> None:
    if int(bev_h) != bev_h or int(bev_w) != bev_w or bev_h < 1 or bev_w < 1:
        raise ValueError(f"bev_h, bev_w must be positive integers, got ({bev_h}, {bev_w})")


# ---------------------------------------------------------------------- BEV grid
def reference_points_2d(bev_h: int, bev_w: int) -> jax.Array:
    """Normalised BEV cell centres, the 2D reference points of temporal self-attention.

    Returns `[H*W, 2]` float32 (x, y) with x = (col + 0.5) / W, y = (row + 0.5) / H and
    flat index row * W + col.
    """
    _check_grid(bev_h, bev_w)
    rows, cols = np.meshgrid(np.arange(bev_h), np.arange(bev_w), indexing="ij")
    x = (cols.reshape(-1) + 0.5) / bev_w
    y = (rows.reshape(-1) + 0.5) / bev_h
    return jnp.asarray(np.stack([x, y], axis=-1), jnp.float32)


def _cell_centres_np(bev_h: int, bev_w: int, pc_range: Sequence[float]) -> np.ndarray:
    """Host (numpy float64) cell centres `[H*W, 2]`; a constant, so it is safe under jit."""
    _check_grid(bev_h, bev_w)
    x_min, y_min, _, x_max, y_max, _ = _check_range(pc_range)
    rows, cols = np.meshgrid(np.arange(bev_h), np.arange(bev_w), indexing="ij")
    x = x_min + (cols.reshape(-1) + 0.5) / bev_w * (x_max - x_min)
    y = y_min + (rows.reshape(-1) + 0.5) / bev_h * (y_max - y_min)
    return np.stack([x, y], axis=-1)


def bev_cell_size(
    bev_hw: Sequence[int], pc_range: Sequence[float] = PC_RANGE
) -> tuple[float, float]:
    """(cell_x, cell_y) metres of a BEV cell: the range's x extent over W columns, its y
    extent over H rows."""
    height, width = (int(v) for v in bev_hw)
    _check_grid(height, width)
    x_min, y_min, _, x_max, y_max, _ = _check_range(pc_range)
    return (x_max - x_min) / width, (y_max - y_min) / height


def bev_cell_centres(bev_h: int, bev_w: int, pc_range: Sequence[float] = PC_RANGE) -> jax.Array:
    """BEV cell centres in metres in the BEV frame: `[H*W, 2]` float32 (x from col, y from row)."""
    return jnp.asarray(_cell_centres_np(bev_h, bev_w, pc_range), jnp.float32)


def pillar_heights(pc_range: Sequence[float] = PC_RANGE, num_heights: int = 4) -> np.ndarray:
    """Normalised pillar heights z_norm `[num_heights]` (numpy float64), SPEC 2.

    As in the reference, z_norm = linspace(0.5, Z - 0.5, n) / Z with Z the height of the
    range in metres: for the default range (Z = 8) that is linspace(0.5, 7.5, 4) / 8,
    i.e. z = -4.5, -2.17, 0.17, 2.5 m.
    """
    _, _, z_min, _, _, z_max = _check_range(pc_range)
    if num_heights < 1:
        raise ValueError(f"num_heights must be >= 1, got {num_heights}")
    extent = z_max - z_min
    return np.linspace(0.5, extent - 0.5, num_heights) / extent


def pillar_points(
    bev_h: int, bev_w: int, pc_range: Sequence[float] = PC_RANGE, num_heights: int = 4
) -> jax.Array:
    """3D pillar reference points of spatial cross-attention, in metres in the BEV frame.

    Returns `[H*W, num_heights, 3]` float32: the cell centre (x, y) of `bev_cell_centres`
    at each height z = z_min + z_norm * (z_max - z_min), z_norm from `pillar_heights`.
    """
    _, _, z_min, _, _, z_max = _check_range(pc_range)
    xy = _cell_centres_np(bev_h, bev_w, pc_range)  # [H*W, 2]
    z = z_min + pillar_heights(pc_range, num_heights) * (z_max - z_min)  # [n]
    num_cells = bev_h * bev_w
    points = np.concatenate(
        [
            np.broadcast_to(xy[:, None, :], (num_cells, num_heights, 2)),
            np.broadcast_to(z[None, :, None], (num_cells, num_heights, 1)),
        ],
        axis=-1,
    )
    return jnp.asarray(points, jnp.float32)


# -------------------------------------------------------------------- projection
def project_to_cameras(
    points: jax.Array, lidar2img: jax.Array, image_hw: Sequence[float] | jax.Array
) -> tuple[jax.Array, jax.Array]:
    """Project BEV-frame points into every camera (SPEC 2, the reference rule).

    Args:
      points: `[P, 3]` points in the BEV frame (metres).
      lidar2img: `[N, 4, 4]` BEV frame -> (padded) image pixels, per camera.
      image_hw: (height, width) of the padded image in pixels.

    Returns:
      uv: `[N, P, 2]` float32 (x / width, y / height); non-finite values are set to 0.
      valid: `[N, P]` bool, depth > 1e-5 and 0 < u < 1 and 0 < v < 1 (strict).
    """
    _check_shape("points", points, (None, 3))
    _check_shape("lidar2img", lidar2img, (None, 4, 4))
    if np.shape(image_hw) != (2,):
        raise ValueError(f"image_hw must be (height, width), got {image_hw!r}")
    dtype = _compute_dtype(points, lidar2img)
    points = jnp.asarray(points, dtype)
    lidar2img = jnp.asarray(lidar2img, dtype)
    image_hw = jnp.asarray(image_hw, dtype)

    # Homogeneous points: only the 3x4 top of lidar2img matters for pixels and depth.
    cam = jnp.einsum("nij,pj->npi", lidar2img[:, :3, :3], points) + lidar2img[:, None, :3, 3]
    depth = cam[..., 2]  # [N, P]
    in_front = depth > PROJECTION_EPS
    safe_depth = jnp.maximum(depth, PROJECTION_EPS)
    u = cam[..., 0] / safe_depth / image_hw[1]
    v = cam[..., 1] / safe_depth / image_hw[0]
    uv = jnp.stack([u, v], axis=-1)
    # NaN compares false, so NaN inputs are never valid.
    valid = in_front & (u > 0) & (u < 1) & (v > 0) & (v < 1)
    uv = jnp.where(jnp.isfinite(uv), uv, 0.0)
    return uv, valid


# ----------------------------------------------------------------- camera models
def canonical_camera_model(model: str) -> str:
    """Canonical camera model name: '' -> 'pinhole', 'equidistant' -> 'kannala_brandt'.

    Raises a ValueError listing the known names for anything else.
    """
    name = _MODEL_ALIASES.get(model, model)
    if name not in DISTORTION_MODELS:
        known = sorted(set(DISTORTION_MODELS) | set(_MODEL_ALIASES))
        raise ValueError(f"model must be one of {known}, got {model!r}")
    return name


def _coefficients(D: jax.Array, model: str, dtype: jnp.dtype) -> jax.Array:
    """D `[k]` -> the model's full coefficient vector (missing trailing ones are zero)."""
    size = DISTORTION_MODELS[model]
    D = jnp.asarray(D, dtype).reshape(-1)
    if model == "pinhole":
        return D[:0]
    if D.shape[0] > size:
        raise ValueError(
            f"D for model {model!r} must have at most {size} coefficients, got {D.shape[0]}"
        )
    return jnp.pad(D, (0, size - D.shape[0]))


def _radial_factor(r2: jax.Array, coeffs: jax.Array, model: str) -> jax.Array:
    """Radial scale of the perspective models: x_d = x * factor(r^2) + tangential."""
    if model == "plumb_bob":
        k1, k2, k3 = coeffs[0], coeffs[1], coeffs[4]
        return 1 + r2 * (k1 + r2 * (k2 + r2 * k3))
    k1, k2, k3, k4, k5, k6 = (coeffs[i] for i in (0, 1, 4, 5, 6, 7))
    return (1 + r2 * (k1 + r2 * (k2 + r2 * k3))) / (1 + r2 * (k4 + r2 * (k5 + r2 * k6)))


def _fisheye_theta_d(theta: jax.Array, coeffs: jax.Array) -> jax.Array:
    """Kannala-Brandt: theta_d = theta (1 + k1 t^2 + k2 t^4 + k3 t^6 + k4 t^8)."""
    t2 = theta * theta
    k1, k2, k3, k4 = coeffs[0], coeffs[1], coeffs[2], coeffs[3]
    return theta * (1 + t2 * (k1 + t2 * (k2 + t2 * (k3 + t2 * k4))))


def _distort_perspective(xy: jax.Array, coeffs: jax.Array, model: str) -> jax.Array:
    x, y = xy[..., 0], xy[..., 1]
    r2 = x * x + y * y
    factor = _radial_factor(r2, coeffs, model)
    p1, p2 = coeffs[2], coeffs[3]
    xd = x * factor + 2 * p1 * x * y + p2 * (r2 + 2 * x * x)
    yd = y * factor + p1 * (r2 + 2 * y * y) + 2 * p2 * x * y
    return jnp.stack([xd, yd], axis=-1)


def _safe_norm(xy: jax.Array) -> tuple[jax.Array, jax.Array, jax.Array]:
    """(|xy|, |xy| with 1 where 0, nonzero mask): gradients stay finite at the origin."""
    r2 = jnp.sum(xy * xy, axis=-1)
    nonzero = r2 > 0
    r_safe = jnp.sqrt(jnp.where(nonzero, r2, 1.0))
    return jnp.where(nonzero, r_safe, 0.0), r_safe, nonzero


def distort(xy_norm: jax.Array, D: jax.Array, model: str) -> jax.Array:
    """Apply lens distortion to normalised pinhole coordinates (OpenCV conventions).

    Args:
      xy_norm: `[..., 2]` undistorted normalised coordinates (x / z, y / z).
      D: `[k]` distortion coefficients in OpenCV order (see `DISTORTION_MODELS`); fewer
        than the model's count are padded with zeros.
      model: 'pinhole' (or ''), 'plumb_bob', 'rational_polynomial', 'kannala_brandt'.

    Returns:
      `[..., 2]` distorted normalised coordinates (pixels = K @ [x_d, y_d, 1]).
      For 'kannala_brandt' the input must come from a point in front of the camera
      (z > 0); `project_camera` handles angles beyond 90 degrees from the 3D point.
    """
    _check_last_dim("xy_norm", xy_norm, 2)
    model = canonical_camera_model(model)
    dtype = _compute_dtype(xy_norm, D)
    xy = jnp.asarray(xy_norm, dtype)
    coeffs = _coefficients(D, model, dtype)
    if model == "pinhole":
        return xy
    if model == "kannala_brandt":
        r, r_safe, nonzero = _safe_norm(xy)
        theta = jnp.arctan(r)
        scale = jnp.where(nonzero, _fisheye_theta_d(theta, coeffs) / r_safe, 1.0)
        return xy * scale[..., None]
    return _distort_perspective(xy, coeffs, model)


def _apply_intrinsics(xy_d: jax.Array, K: jax.Array) -> jax.Array:
    u = K[0, 0] * xy_d[..., 0] + K[0, 1] * xy_d[..., 1] + K[0, 2]
    v = K[1, 1] * xy_d[..., 1] + K[1, 2]
    return jnp.stack([u, v], axis=-1)


def _remove_intrinsics(pixels: jax.Array, K: jax.Array) -> jax.Array:
    y_d = (pixels[..., 1] - K[1, 2]) / K[1, 1]
    x_d = (pixels[..., 0] - K[0, 2] - K[0, 1] * y_d) / K[0, 0]
    return jnp.stack([x_d, y_d], axis=-1)


def _radial_slope(radius: jax.Array, coeffs: jax.Array, model: str) -> jax.Array:
    """d(distorted radius) / d(radius) along a ray through the centre (no tangential).

    Where it is not positive the model folds back on itself and the projection is not
    one to one, which is where calibrated polynomials stop meaning anything.
    """
    if model == "kannala_brandt":
        radial = lambda t: _fisheye_theta_d(t, coeffs)  # noqa: E731
    else:
        radial = lambda r: r * _radial_factor(r * r, coeffs, model)  # noqa: E731
    _, slope = jax.jvp(radial, (radius,), (jnp.ones_like(radius),))
    return slope


def project_camera(
    points_cam: jax.Array, K: jax.Array, D: jax.Array, model: str
) -> tuple[jax.Array, jax.Array]:
    """Project camera-frame points to pixels through a (distorting) camera model.

    Args:
      points_cam: `[..., 3]` points in the camera frame (x right, y down, z forward).
      K: `[3, 3]` intrinsics (fx, skew, cx; 0, fy, cy; 0, 0, 1).
      D: `[k]` distortion coefficients (OpenCV order; see `distort`).
      model: 'pinhole' (or ''), 'plumb_bob', 'rational_polynomial', 'kannala_brandt'.

    Returns:
      pixels: `[..., 2]` (u, v) in pixels.
      valid: `[...]` bool. Perspective models: depth > 1e-5 and the radial distortion is
        still increasing at that radius. 'kannala_brandt': the angle from the optical axis
        is below 180 degrees and theta_d(theta) still increasing (so fisheye points more
        than 90 degrees off-axis can be valid).
    """
    _check_last_dim("points_cam", points_cam, 3)
    _check_shape("K", K, (3, 3))
    model = canonical_camera_model(model)
    dtype = _compute_dtype(points_cam, K, D)
    points = jnp.asarray(points_cam, dtype)
    K = jnp.asarray(K, dtype)
    coeffs = _coefficients(D, model, dtype)
    z = points[..., 2]

    if model == "kannala_brandt":
        rho, rho_safe, off_axis = _safe_norm(points[..., :2])
        theta = jnp.arctan2(rho, z)
        theta_d = _fisheye_theta_d(theta, coeffs)
        # On the axis theta_d / rho -> 1 / z.
        scale = jnp.where(off_axis, theta_d / rho_safe, 1.0 / jnp.maximum(z, PROJECTION_EPS))
        xy_d = points[..., :2] * scale[..., None]
        valid = (theta < math.pi) & (_radial_slope(theta, coeffs, model) > 0)
        valid &= off_axis | (z > PROJECTION_EPS)
    else:
        safe_z = jnp.maximum(z, PROJECTION_EPS)
        xy = points[..., :2] / safe_z[..., None]
        valid = z > PROJECTION_EPS
        if model == "pinhole":
            xy_d = xy
        else:
            xy_d = _distort_perspective(xy, coeffs, model)
            radius = jnp.sqrt(jnp.sum(xy * xy, axis=-1))
            valid &= _radial_slope(radius, coeffs, model) > 0
    pixels = _apply_intrinsics(xy_d, K)
    valid &= jnp.all(jnp.isfinite(pixels), axis=-1)
    return pixels, valid


def _solver_tolerance(dtype: jnp.dtype) -> float:
    # Newton converges quadratically, so stopping when the step is ~1e3 ulp leaves an
    # error of about one ulp; a tighter tolerance can stall on rounding noise.
    return 1e-10 if jnp.dtype(dtype) == jnp.float64 else 1e-5


def _undistort_perspective_one(
    xy_d: jax.Array, coeffs: jax.Array, model: str, tol: float
) -> jax.Array:
    """Solve distort(xy) = xy_d for one point `[2]`; NaN where Newton fails."""

    def residual(xy, args):
        target, c = args
        return _distort_perspective(xy, c, model) - target

    solution = optx.root_find(
        residual,
        optx.Newton(rtol=tol, atol=tol),
        xy_d,  # distortion is a perturbation of the identity: start at the distorted point
        args=(xy_d, coeffs),
        max_steps=64,
        throw=False,
    )
    ok = solution.result == optx.RESULTS.successful
    return jnp.where(ok, solution.value, jnp.nan)


def _undistort_fisheye_one(radius_d: jax.Array, coeffs: jax.Array, tol: float) -> jax.Array:
    """Solve theta_d(theta) = radius_d for one scalar; NaN where Newton fails."""

    def residual(theta, args):
        target, c = args
        return _fisheye_theta_d(theta, c) - target

    solution = optx.root_find(
        residual,
        optx.Newton(rtol=tol, atol=tol),
        radius_d,
        args=(radius_d, coeffs),
        max_steps=64,
        throw=False,
    )
    ok = solution.result == optx.RESULTS.successful
    return jnp.where(ok, solution.value, jnp.nan)


def unproject_pixels(pixels: jax.Array, K: jax.Array, D: jax.Array, model: str) -> jax.Array:
    """Inverse of `project_camera`: pixels -> unit rays in the camera frame.

    The distortion is inverted per pixel with Newton's method (optimistix), vmapped over
    pixels; gradients flow by implicit differentiation (optimistix ImplicitAdjoint) to
    pixels, K and D. Jittable, vmappable.

    Args:
      pixels: `[..., 2]` (u, v) in pixels.
      K: `[3, 3]` intrinsics.
      D: `[k]` distortion coefficients (OpenCV order).
      model: 'pinhole' (or ''), 'plumb_bob', 'rational_polynomial', 'kannala_brandt'.

    Returns:
      `[..., 3]` unit rays (x right, y down, z forward); NaN where the solve did not
      converge (pixels far outside the region where the model is invertible).
    """
    _check_last_dim("pixels", pixels, 2)
    _check_shape("K", K, (3, 3))
    model = canonical_camera_model(model)
    dtype = _compute_dtype(pixels, K, D)
    pixels = jnp.asarray(pixels, dtype)
    K = jnp.asarray(K, dtype)
    coeffs = _coefficients(D, model, dtype)
    tol = _solver_tolerance(dtype)
    xy_d = _remove_intrinsics(pixels, K)
    batch_shape = xy_d.shape[:-1]
    flat = xy_d.reshape(-1, 2)

    if model == "kannala_brandt":
        radius_d, radius_safe, off_axis = _safe_norm(flat)
        theta = jax.vmap(lambda r: _undistort_fisheye_one(r, coeffs, tol))(radius_d)
        # The ray leaves at angle theta from the axis, in the direction of xy_d.
        direction = flat * jnp.where(off_axis, 1.0 / radius_safe, 0.0)[:, None]
        rays = jnp.concatenate(
            [direction * jnp.sin(theta)[:, None], jnp.cos(theta)[:, None]], axis=-1
        )
    else:
        if model == "pinhole":
            xy = flat
        else:
            xy = jax.vmap(lambda p: _undistort_perspective_one(p, coeffs, model, tol))(flat)
        rays = jnp.concatenate([xy, jnp.ones_like(xy[:, :1])], axis=-1)
        rays = rays / jnp.linalg.norm(rays, axis=-1, keepdims=True)
    return rays.reshape(*batch_shape, 3)


# --------------------------------------------------------------- history warping
def align_history(
    prev_bev: jax.Array,
    prev_bev2global: jax.Array,
    cur_bev2global: jax.Array,
    bev_hw: tuple[int, int],
    pc_range: Sequence[float] = PC_RANGE,
) -> jax.Array:
    """Resample the previous BEV map onto the current BEV grid (exact ego-motion warp).

    Each current cell centre p (z = 0 in the current BEV frame) maps to
    q = inv(prev_bev2global) @ cur_bev2global @ p in the previous BEV frame; the previous
    map is sampled bilinearly at q.xy (same grid and range for both frames; zeros
    outside, `bevjax.ops.bilinear_sample` semantics). Unbatched: vmap for a batch.

    Args:
      prev_bev: `[H*W, C]` previous BEV features, flat index row * W + col.
      prev_bev2global: `[4, 4]` previous BEV frame -> world.
      cur_bev2global: `[4, 4]` current BEV frame -> world.
      bev_hw: (H, W) of the grid, static.
      pc_range: (x_min, y_min, z_min, x_max, y_max, z_max) in metres.

    Returns:
      `[H*W, C]` the previous map seen from the current grid, dtype of `prev_bev`.
      Example: if the ego moved one cell along +x, aligned[row, col] = prev[row, col + 1].
    """
    from bevjax.ops import bilinear_sample  # ops and geometry are siblings; keep it lazy

    if len(bev_hw) != 2:
        raise ValueError(f"bev_hw must be (H, W), got {bev_hw!r}")
    bev_h, bev_w = int(bev_hw[0]), int(bev_hw[1])
    _check_grid(bev_h, bev_w)
    _check_shape("prev_bev", prev_bev, (bev_h * bev_w, None))
    _check_shape("prev_bev2global", prev_bev2global, (4, 4))
    _check_shape("cur_bev2global", cur_bev2global, (4, 4))
    x_min, y_min, _, x_max, y_max, _ = _check_range(pc_range)

    dtype = _compute_dtype(prev_bev2global, cur_bev2global)
    motion = poses.relative_motion(
        jnp.asarray(prev_bev2global, dtype), jnp.asarray(cur_bev2global, dtype), xp=jnp
    )
    centres = bev_cell_centres(bev_h, bev_w, pc_range).astype(dtype)  # [H*W, 2], z = 0
    # q.xy - p.xy for z = 0 uses only the first two columns of the rotation.
    displacement = centres @ motion.rotation_minus_identity[:2, :2].T + motion.translation[None, :2]
    extent = jnp.asarray([x_max - x_min, y_max - y_min], dtype)
    # Written as reference point + normalised displacement, identity motion samples the
    # exact cell centres.
    locations = reference_points_2d(bev_h, bev_w).astype(dtype) + displacement / extent[None]
    aligned = bilinear_sample(prev_bev, (bev_h, bev_w), locations)
    return aligned.astype(prev_bev.dtype)


def reference_rotate_history(
    prev_bev: jax.Array,
    angle_deg: jax.Array,
    bev_hw: tuple[int, int],
    rotate_center: Sequence[float] = (100.0, 100.0),
) -> jax.Array:
    """The official history alignment's rotation (SPEC 9; a compatibility switch).

    The official code rotates the previous BEV image [C, H, W] by can_bus[17] degrees with
    torchvision `rotate(angle, center=rotate_center)`: nearest sampling, zero fill, about
    the fixed pixel `rotate_center` = (col, row) (100, 100), which is the grid centre only
    for a 200 x 200 BEV. Output cell (col c, row r) copies the source cell
    rint(M ((c + .5, r + .5) - centre) + centre - .5), M = [[cos t, -sin t], [sin t, cos t]],
    t = radians(angle), rint rounding half to even; sources outside the grid give 0.
    Unbatched: vmap for a batch.

    Args:
      prev_bev: `[H*W, C]` previous BEV, flat index row * W + col.
      angle_deg: `[]` rotation in degrees (can_bus[17], the yaw change).
      bev_hw: (H, W), static.
      rotate_center: (col, row) pixel of the rotation.
    Returns:
      `[H*W, C]` the rotated map, dtype of `prev_bev`.
    """
    bev_h, bev_w = int(bev_hw[0]), int(bev_hw[1])
    _check_grid(bev_h, bev_w)
    _check_shape("prev_bev", prev_bev, (bev_h * bev_w, None))
    theta = jnp.deg2rad(jnp.asarray(angle_deg, jnp.float32))
    cos, sin = jnp.cos(theta), jnp.sin(theta)
    rows, cols = np.meshgrid(np.arange(bev_h), np.arange(bev_w), indexing="ij")
    centre = np.asarray(rotate_center, np.float32)
    # Offsets from the centre are exact in float32 (small half-integers).
    dx = jnp.asarray((cols.reshape(-1) + 0.5 - centre[0]).astype(np.float32))
    dy = jnp.asarray((rows.reshape(-1) + 0.5 - centre[1]).astype(np.float32))
    src_col = jnp.round(cos * dx - sin * dy + (centre[0] - 0.5)).astype(jnp.int32)
    src_row = jnp.round(sin * dx + cos * dy + (centre[1] - 0.5)).astype(jnp.int32)
    inside = (src_col >= 0) & (src_col < bev_w) & (src_row >= 0) & (src_row < bev_h)
    index = jnp.where(inside, src_row * bev_w + src_col, 0)
    rotated = jnp.take(prev_bev, index, axis=0)
    return jnp.where(inside[:, None], rotated, jnp.zeros((), prev_bev.dtype))


def reference_history_shift(
    can_bus: jax.Array, bev_hw: tuple[int, int], pc_range: Sequence[float] = PC_RANGE
) -> jax.Array:
    """The official shift of the history's TSA reference points (SPEC 9), `[2]` float32.

    From the official can_bus (translation delta in the world frame in [0:2], absolute yaw
    in radians in [16]): bev_angle = yaw - atan2(dy, dx) (degrees), shift = (|d| sin
    bev_angle / grid_w / W, |d| cos bev_angle / grid_h / H) with grid = extent / cells,
    i.e. (-left / extent_x, forward / extent_y) for an ego-frame motion (forward, left):
    the nuScenes LIDAR_TOP axes (x right, y forward) are assumed. Unbatched.
    """
    bev_h, bev_w = int(bev_hw[0]), int(bev_hw[1])
    x_min, y_min, _, x_max, y_max, _ = _check_range(pc_range)
    grid_y, grid_x = (y_max - y_min) / bev_h, (x_max - x_min) / bev_w
    can_bus = jnp.asarray(can_bus, jnp.float32)
    dx, dy, yaw = can_bus[0], can_bus[1], can_bus[16]
    length = jnp.sqrt(dx * dx + dy * dy)
    bev_angle = yaw - jnp.arctan2(dy, dx)  # radians (the official goes through degrees)
    return jnp.stack(
        [
            length * jnp.sin(bev_angle) / grid_x / bev_w,
            length * jnp.cos(bev_angle) / grid_y / bev_h,
        ]
    )


# ---------------------------------------------------------------------- box code
def encode_boxes(boxes: jax.Array) -> jax.Array:
    """9-value boxes -> the 10-value regression code of SPEC 3.

    Args:
      boxes: `[..., 9]` (x, y, z centre, w, l, h, yaw, vx, vy); sizes > 0.
    Returns:
      `[..., 10]` float32 (x, y, log w, log l, z, log h, sin yaw, cos yaw, vx, vy).
      NaN velocities (unknown) stay NaN.
    """
    _check_last_dim("boxes", boxes, 9)
    boxes = jnp.asarray(boxes, _compute_dtype(boxes))
    x, y, z, w, l, h, yaw, vx, vy = (boxes[..., i] for i in range(9))
    code = [x, y, jnp.log(w), jnp.log(l), z, jnp.log(h), jnp.sin(yaw), jnp.cos(yaw), vx, vy]
    return jnp.stack(code, axis=-1)


def decode_boxes(code: jax.Array) -> jax.Array:
    """10-value code of SPEC 3 -> 9-value boxes (inverse of `encode_boxes`).

    Args:
      code: `[..., 10]` (x, y, log w, log l, z, log h, sin yaw, cos yaw, vx, vy).
    Returns:
      `[..., 9]` float32 (x, y, z, w, l, h, yaw, vx, vy) with yaw = atan2(sin, cos) in
      (-pi, pi] and sizes = exp(log sizes).
    """
    _check_last_dim("code", code, 10)
    code = jnp.asarray(code, _compute_dtype(code))
    x, y, log_w, log_l, z, log_h, sin_yaw, cos_yaw, vx, vy = (code[..., i] for i in range(10))
    yaw = jnp.arctan2(sin_yaw, cos_yaw)
    boxes = [x, y, z, jnp.exp(log_w), jnp.exp(log_l), jnp.exp(log_h), yaw, vx, vy]
    return jnp.stack(boxes, axis=-1)


def face_direction_of_travel(boxes: jax.Array, min_speed: float) -> jax.Array:
    """Boxes turned by pi where they move (speed > `min_speed` m/s) away from the way
    they face (yaw more than 90 degrees off the velocity's direction): a vehicle drives
    forwards. A camera model often gets a box's axis right and its front and back wrong
    (the sin / cos regression of an unsure heading lands near either sign), while the
    velocity's sign comes from the motion.

    Args:
      boxes: `[..., 9]` (x, y, z, w, l, h, yaw, vx, vy).
      min_speed: m/s; below it (or with NaN velocities) the yaw is kept.
    Returns:
      `[..., 9]` float32, yaw in (-pi, pi]; everything but the yaw unchanged.
    """
    _check_last_dim("boxes", boxes, 9)
    boxes = jnp.asarray(boxes, _compute_dtype(boxes))
    yaw, vx, vy = boxes[..., 6], boxes[..., 7], boxes[..., 8]
    heading = jnp.stack([jnp.cos(yaw), jnp.sin(yaw)], -1)
    along = jnp.sum(heading * boxes[..., 7:9], -1)  # the velocity's part along the heading
    backwards = (jnp.hypot(vx, vy) > min_speed) & (along < 0.0)
    turned = jnp.where(yaw > 0.0, yaw - jnp.pi, yaw + jnp.pi)
    return boxes.at[..., 6].set(jnp.where(backwards, turned, yaw))
