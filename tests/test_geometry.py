"""Tests of bevjax.geometry: grid, projection, camera models, history warp, box code.

References used: hand-computed cases, OpenCV (`cv2.projectPoints`, `cv2.fisheye.projectPoints`)
for the forward camera models, `scipy.ndimage.map_coordinates` ('grid-constant' = zero
padding) with float64 numpy poses for the BEV warp.

Precision: pixel coordinates near 1000 px have a float32 spacing of 6e-5 px, so the 1e-6 px
round trips of the camera models run under `jax.enable_x64(True)` with float64 inputs (the
same code path; the solver tolerance follows the dtype). A float32 round trip is also
checked, to a few float32 ulps.
"""

import functools
import math

import cv2
import jax
import jax.numpy as jnp
import numpy as np
import pytest
from jax.test_util import check_grads
from scipy import ndimage
from scipy.spatial.transform import Rotation

from bevjax import geometry as g
from bevjax import poses
from bevjax.constants import PC_RANGE

# A camera with realistic distortion per model (1600 x 900, like nuScenes).
K_TEST = np.array([[1266.0, 0.3, 816.0], [0.0, 1262.0, 491.0], [0.0, 0.0, 1.0]])
IMAGE_HW = (900, 1600)
DISTORTIONS = {
    "pinhole": np.zeros(0),
    "plumb_bob": np.array([-0.30, 0.10, 1e-3, -5e-4, -0.02]),
    "rational_polynomial": np.array([0.8, -0.2, 1e-3, -5e-4, 0.05, 1.1, -0.05, 0.1]),
    "kannala_brandt": np.array([0.08, -0.03, 0.01, -0.002]),
}

project_camera = jax.jit(g.project_camera, static_argnames="model")
unproject_pixels = jax.jit(g.unproject_pixels, static_argnames="model")
project_to_cameras = jax.jit(g.project_to_cameras, static_argnames="image_hw")
align_history = jax.jit(g.align_history, static_argnames=("bev_hw", "pc_range"))


def pixel_grid(step: int = 50) -> np.ndarray:
    """Pixels covering the whole 1600 x 900 image, borders included: [P, 2] float64."""
    u, v = np.meshgrid(np.arange(0, 1601, step), np.arange(0, 901, step))
    return np.stack([u.ravel(), v.ravel()], axis=-1).astype(np.float64)


def pose(yaw: float = 0.0, t=(0.0, 0.0, 0.0), roll: float = 0.0, pitch: float = 0.0):
    """[4, 4] float64 rigid transform (extrinsic z-y-x Euler: yaw, pitch, roll)."""
    R = Rotation.from_euler("ZYX", [yaw, pitch, roll]).as_matrix()
    return poses.make_transform(R, t)


# ---------------------------------------------------------------------- BEV grid
def test_reference_points_and_cell_centres_by_hand():
    ref = np.asarray(g.reference_points_2d(2, 3))
    # flat index = row * W + col; x from col, y from row.
    np.testing.assert_allclose(ref[4], [1.5 / 3, 1.5 / 2], rtol=1e-6)
    np.testing.assert_allclose(ref[2], [2.5 / 3, 0.5 / 2], rtol=1e-6)
    centres = np.asarray(g.bev_cell_centres(2, 4, (-4.0, -10.0, -1.0, 4.0, 10.0, 1.0)))
    assert centres.shape == (8, 2) and centres.dtype == np.float32
    np.testing.assert_allclose(centres[0], [-3.0, -5.0])
    np.testing.assert_allclose(centres[7], [3.0, 5.0])
    np.testing.assert_allclose(centres[5], [-1.0, 5.0])  # row 1, col 1


def test_pillar_points_spec_heights():
    points = np.asarray(g.pillar_points(3, 5))
    assert points.shape == (15, 4, 3) and points.dtype == np.float32
    np.testing.assert_allclose(points[0, :, 2], [-4.5, -2.5 + 1 / 3, 1 / 6, 2.5], atol=1e-6)
    np.testing.assert_allclose(g.pillar_heights(), np.linspace(0.5, 7.5, 4) / 8)
    # Every height of a pillar sits on its cell centre.
    centres = np.asarray(g.bev_cell_centres(3, 5))
    np.testing.assert_array_equal(points[:, 2, :2], centres)
    np.testing.assert_allclose(centres[7], [0.0, 0.0], atol=1e-5)  # the middle cell


# -------------------------------------------------------------------- projection
def simple_lidar2img() -> np.ndarray:
    """Camera at the BEV origin looking along +x (pinhole, f = 100, principal (50, 40))."""
    K = np.array([[100.0, 0.0, 50.0], [0.0, 100.0, 40.0], [0.0, 0.0, 1.0]])
    cam2bev = poses.make_transform(poses.horizontal_camera_rotation(0.0), [0.0, 0.0, 0.0])
    return poses.lidar2img_from_calibration(K, cam2bev)[None]


def test_projection_hand_cases():
    lidar2img = simple_lidar2img()  # image 80 x 100
    points = np.array(
        [
            [10.0, 0.0, 0.0],  # on the optical axis -> principal point
            [-10.0, 0.0, 0.0],  # behind the camera
            [10.0, 5.0, 0.0],  # left edge: u = 50 - 100 * 5 / 10 = 0 exactly (strict -> out)
            [10.0, 4.9, 0.0],  # just inside the left edge
            [10.0, 0.0, -4.0],  # bottom edge: v = 40 + 100 * 4 / 10 = 80 (strict -> out)
            [10.0, -20.0, 0.0],  # far out of frame to the right
            [0.0, 0.0, 0.0],  # at the camera centre: depth 0 is not > eps
        ]
    )
    uv, valid = project_to_cameras(points, lidar2img, (80, 100))
    assert uv.shape == (1, 7, 2) and valid.shape == (1, 7)
    np.testing.assert_allclose(uv[0, 0], [0.5, 0.5], atol=1e-7)
    np.testing.assert_array_equal(valid[0], [True, False, False, True, False, False, False])
    np.testing.assert_allclose(uv[0, 2], [0.0, 0.5], atol=1e-7)
    np.testing.assert_allclose(uv[0, 3], [0.01, 0.5], atol=1e-6)


def test_projection_matches_numpy_reference(rng):
    rig = poses.nuscenes_like_rig(0.5)
    points = rng.uniform([-60, -60, -5], [60, 60, 3], (400, 3))
    uv, valid = project_to_cameras(points, rig["ego2img"], rig["image_hw"])
    homog = np.concatenate([points, np.ones((400, 1))], axis=-1)
    cam = np.einsum("nij,pj->npi", rig["ego2img"], homog)
    depth = cam[..., 2]
    ref_uv = cam[..., :2] / np.maximum(depth, 1e-5)[..., None] / [800.0, 450.0]
    ref_valid = (depth > 1e-5) & np.all((ref_uv > 0) & (ref_uv < 1), axis=-1)
    np.testing.assert_array_equal(valid, ref_valid)
    np.testing.assert_allclose(uv[ref_valid], ref_uv[ref_valid], atol=2e-6)
    assert 0 < ref_valid.sum() < ref_valid.size  # the case is not degenerate


def test_ring_at_ten_metres_seen_by_one_or_two_cameras():
    rig = poses.nuscenes_like_rig(1.0)
    assert rig["image_hw"] == (900, 1600)
    azimuth = np.radians(np.arange(360.0))
    ring = np.stack([10 * np.cos(azimuth), 10 * np.sin(azimuth), np.full(360, 1.5)], axis=-1)
    uv, valid = project_to_cameras(ring, rig["ego2img"], rig["image_hw"])
    valid = np.asarray(valid)
    hits = valid.sum(axis=0)
    assert set(np.unique(hits)) == {1, 2}, np.unique(hits)
    # Six overlaps between neighbouring cameras, each a few degrees wide.
    assert 6 <= (hits == 2).sum() <= 90
    # Hand check from the table: a camera at (cx, cy) with yaw psi and focal f sees a point
    # whose bearing from the camera is within atan(800 / f) of psi (at camera height).
    for cam, (name, yaw_deg, position, focal) in enumerate(poses._NUSCENES_LIKE_CAMERAS):
        bearing = np.arctan2(ring[:, 1] - position[1], ring[:, 0] - position[0])
        off_axis = np.angle(np.exp(1j * (bearing - np.radians(yaw_deg))))
        expected = np.abs(np.tan(off_axis)) < 800 / focal
        expected &= np.abs(off_axis) < np.pi / 2
        # Away from the frame edges (0.5 degree) the two must agree.
        edge = np.abs(np.abs(off_axis) - np.arctan(800 / focal)) < np.radians(0.5)
        np.testing.assert_array_equal(valid[cam][~edge], expected[~edge], err_msg=name)
    assert valid[0, 0] and valid[3, 180]  # front sees straight ahead, back straight behind


def test_projection_nan_and_bf16():
    rig = poses.nuscenes_like_rig(0.5)
    points = np.array([[10.0, 0.0, 1.0], [np.nan, 0.0, 1.0], [0.0, 10.0, 1.0]])
    lidar2img = rig["ego2img"].copy()
    lidar2img[2, 0, 0] = np.nan  # one broken camera
    uv, valid = project_to_cameras(points, lidar2img, rig["image_hw"])
    assert np.all(np.isfinite(uv))
    np.testing.assert_array_equal(uv[:, 1], 0.0)
    assert not valid[:, 1].any() and not valid[2].any()
    assert valid[0, 0] and valid[4, 2]  # the other cameras still work
    np.testing.assert_array_equal(uv[2, :, 0], 0.0)  # NaN u of the broken camera -> 0

    points_bf16 = jnp.asarray(points[[0, 2]], jnp.bfloat16)
    l2i_bf16 = jnp.asarray(rig["ego2img"], jnp.bfloat16)
    uv16, valid16 = project_to_cameras(points_bf16, l2i_bf16, rig["image_hw"])
    assert uv16.dtype == jnp.float32
    # Same as float32 on the bf16-rounded inputs: nothing was computed in bfloat16.
    uv32, valid32 = project_to_cameras(
        points_bf16.astype(jnp.float32), l2i_bf16.astype(jnp.float32), rig["image_hw"]
    )
    np.testing.assert_array_equal(uv16, uv32)
    np.testing.assert_array_equal(valid16, valid32)


def test_projection_vmaps_over_a_batch(rng):
    rig = poses.nuscenes_like_rig(0.5)
    points = rng.uniform(-20, 20, (2, 30, 3))
    lidar2img = np.stack([rig["ego2img"], scale_all(rig["ego2img"], 0.5)])
    fn = jax.vmap(functools.partial(g.project_to_cameras, image_hw=rig["image_hw"]))
    uv, valid = fn(points, lidar2img)
    for b in range(2):
        uv_b, valid_b = project_to_cameras(points[b], lidar2img[b], rig["image_hw"])
        np.testing.assert_allclose(uv[b], uv_b, atol=1e-6)
        np.testing.assert_array_equal(valid[b], valid_b)


def scale_all(lidar2img, s):
    return poses.scale_lidar2img(lidar2img, s, s)


def test_projection_shape_errors():
    l2i = np.eye(4)[None]
    with pytest.raises(ValueError, match=r"points must have shape \[\*, 3\]"):
        g.project_to_cameras(np.zeros((5, 2)), l2i, (10, 10))
    with pytest.raises(ValueError, match=r"lidar2img must have shape \[\*, 4, 4\]"):
        g.project_to_cameras(np.zeros((5, 3)), np.eye(4), (10, 10))
    with pytest.raises(ValueError, match="image_hw"):
        g.project_to_cameras(np.zeros((5, 3)), l2i, (10, 10, 3))


# ----------------------------------------------------------------- camera models
@pytest.mark.parametrize("model", ["pinhole", "plumb_bob", "rational_polynomial"])
def test_forward_matches_opencv(model, rng):
    points = np.concatenate([rng.uniform(-0.7, 0.7, (200, 2)), np.ones((200, 1))], axis=-1)
    points *= rng.uniform(0.5, 60.0, (200, 1))
    D = DISTORTIONS[model]
    K = K_TEST.copy()
    K[0, 1] = 0.0  # cv2.projectPoints ignores the skew entry
    reference, _ = cv2.projectPoints(points, np.zeros(3), np.zeros(3), K, D)
    with jax.enable_x64(True):
        pixels, valid = project_camera(points, K, D, model=model)
        assert pixels.dtype == jnp.float64
        np.testing.assert_allclose(pixels, reference[:, 0], atol=1e-7)
        assert np.all(valid)
    pixels32, _ = project_camera(points, K, D, model=model)
    assert pixels32.dtype == jnp.float32
    np.testing.assert_allclose(pixels32, reference[:, 0], atol=2e-3)


def test_fisheye_forward_matches_opencv(rng):
    # Directions up to ~80 degrees off-axis (OpenCV's fisheye uses atan(r), z > 0 only).
    points = np.concatenate([rng.uniform(-4, 4, (200, 2)), np.ones((200, 1))], axis=-1)
    points *= rng.uniform(0.5, 60.0, (200, 1))
    D = DISTORTIONS["kannala_brandt"]
    K = K_TEST.copy()
    K[0, 1] = 0.0  # cv2.fisheye takes skew as alpha * fx; keep it simple
    reference, _ = cv2.fisheye.projectPoints(points[:, None], np.zeros(3), np.zeros(3), K, D)
    with jax.enable_x64(True):
        pixels, valid = project_camera(points, K, D, model="kannala_brandt")
        np.testing.assert_allclose(pixels, reference[:, 0], atol=1e-7)
        assert np.all(valid)
        # distort() on normalised coordinates is the same map.
        xy = g.distort(points[:, :2] / points[:, 2:], D, "kannala_brandt")
        np.testing.assert_allclose(
            np.asarray(xy) * [K[0, 0], K[1, 1]] + K[:2, 2], reference[:, 0], atol=1e-7
        )


@pytest.mark.parametrize("model", sorted(DISTORTIONS))
def test_optical_axis_lands_on_principal_point(model):
    points = np.array([[0.0, 0.0, 1.0], [0.0, 0.0, 37.0]])
    pixels, valid = project_camera(points, K_TEST, DISTORTIONS[model], model=model)
    np.testing.assert_allclose(pixels, [[816.0, 491.0]] * 2, atol=1e-4)
    assert np.all(valid)
    rays = unproject_pixels(np.array([816.0, 491.0]), K_TEST, DISTORTIONS[model], model=model)
    np.testing.assert_allclose(rays, [0.0, 0.0, 1.0], atol=1e-6)


@pytest.mark.parametrize("model", sorted(DISTORTIONS))
def test_round_trips_to_1e6_pixel(model):
    """pixel -> ray -> pixel over the whole image (borders included), float64 (x64)."""
    D = DISTORTIONS[model]
    with jax.enable_x64(True):
        pixels = pixel_grid()
        rays = unproject_pixels(pixels, K_TEST, D, model=model)
        assert rays.dtype == jnp.float64 and rays.shape == pixels.shape[:-1] + (3,)
        assert np.all(np.isfinite(rays))
        np.testing.assert_allclose(np.linalg.norm(rays, axis=-1), 1.0, atol=1e-12)
        again, valid = project_camera(rays, K_TEST, D, model=model)
        assert np.all(valid)
        assert np.abs(np.asarray(again) - pixels).max() < 1e-6
        # ray -> pixel -> ray: the same directions come back.
        np.testing.assert_allclose(unproject_pixels(again, K_TEST, D, model=model), rays, atol=1e-9)


@pytest.mark.parametrize("model", ["plumb_bob", "kannala_brandt"])
def test_round_trip_float32(model):
    """float32: a few ulps of a ~1000 px coordinate (spacing 6e-5 px)."""
    D = DISTORTIONS[model]
    pixels = pixel_grid(100).astype(np.float32)
    rays = unproject_pixels(pixels, K_TEST, D, model=model)
    assert rays.dtype == jnp.float32
    again, valid = project_camera(rays, K_TEST, D, model=model)
    assert np.all(valid)
    assert np.abs(np.asarray(again) - pixels).max() < 5e-4


def test_fisheye_beyond_ninety_degrees():
    D = np.array([0.02, -0.005, 5e-4, 0.0])  # a lens whose polynomial holds out to 150 deg
    with jax.enable_x64(True):
        theta = np.radians([100.0, 150.0])  # behind the image plane, still in a fisheye view
        rays = np.stack([np.sin(theta), np.zeros(2), np.cos(theta)], axis=-1)
        pixels, valid = project_camera(rays, K_TEST, D, model="kannala_brandt")
        assert np.all(valid)
        theta_d = theta * (1 + sum(k * theta ** (2 * i + 2) for i, k in enumerate(D)))
        np.testing.assert_allclose(pixels[:, 0], 816.0 + 1266.0 * theta_d, rtol=1e-12)
        np.testing.assert_allclose(
            unproject_pixels(pixels, K_TEST, D, model="kannala_brandt"), rays, atol=1e-9
        )
    behind, valid = project_camera(np.array([0.0, 0.0, -1.0]), K_TEST, D, model="kannala_brandt")
    assert not valid


def test_validity_of_perspective_models():
    D = DISTORTIONS["plumb_bob"]
    # r_d = r (1 - 0.3 r^2 + 0.1 r^4 - 0.02 r^6) has slope 1 - 0.9 r^2 + ... < 0 at r = 2.
    points = np.array([[0.3, 0.0, 1.0], [2.0, 0.0, 1.0], [0.0, 0.0, -1.0], [np.nan, 0.0, 1.0]])
    _, valid = project_camera(points, K_TEST, D, model="plumb_bob")
    np.testing.assert_array_equal(valid, [True, False, False, False])
    _, valid = project_camera(points, K_TEST, np.zeros(0), model="")
    np.testing.assert_array_equal(valid, [True, True, False, False])


def test_unproject_is_differentiable():
    """Implicit differentiation through the Newton solve (x64, so finite differences are exact).

    d/dp project(unproject(p)) must be the identity (forward mode, through the solve for
    the pixel), and the gradient w.r.t. the distortion coefficients must match finite
    differences (reverse mode, through the solve's args).
    """
    with jax.enable_x64(True):
        pixel = np.array([1400.0, 120.0])
        D = DISTORTIONS["plumb_bob"]

        @jax.jit
        def round_trip(p):
            rays = g.unproject_pixels(p, K_TEST, D, "plumb_bob")
            return g.project_camera(rays, K_TEST, D, "plumb_bob")[0]

        np.testing.assert_allclose(jax.jacfwd(round_trip)(pixel), np.eye(2), atol=1e-9)
        ray_of_d = jax.jit(lambda d: g.unproject_pixels(pixel, K_TEST, d, "kannala_brandt"))
        check_grads(ray_of_d, (DISTORTIONS["kannala_brandt"],), order=1, modes=("rev",), eps=1e-6)


def test_camera_models_vmap_over_calibrations():
    D = np.stack([DISTORTIONS["plumb_bob"], 0.5 * DISTORTIONS["plumb_bob"]])
    K = np.stack([K_TEST, K_TEST * [[0.5], [0.5], [1.0]]])
    pixels = pixel_grid(400)
    rays = jax.jit(jax.vmap(lambda k, d: g.unproject_pixels(pixels, k, d, "plumb_bob")))(K, D)
    for i in range(2):
        np.testing.assert_allclose(
            rays[i], unproject_pixels(pixels, K[i], D[i], model="plumb_bob"), atol=1e-6
        )


def test_camera_model_errors():
    assert g.canonical_camera_model("") == "pinhole"
    assert g.canonical_camera_model("equidistant") == "kannala_brandt"
    with pytest.raises(ValueError, match="model must be one of"):
        g.project_camera(np.ones(3), K_TEST, np.zeros(5), "mei")
    with pytest.raises(ValueError, match="at most 5 coefficients"):
        g.project_camera(np.ones(3), K_TEST, np.zeros(8), "plumb_bob")
    with pytest.raises(ValueError, match=r"K must have shape \[3, 3\]"):
        g.unproject_pixels(np.ones(2), np.eye(4), np.zeros(5), "plumb_bob")
    with pytest.raises(ValueError, match=r"pixels must have shape \[..., 2\]"):
        g.unproject_pixels(np.ones(3), K_TEST, np.zeros(5), "plumb_bob")
    with pytest.raises(ValueError, match=r"points_cam must have shape \[..., 3\]"):
        g.project_camera(np.ones(2), K_TEST, np.zeros(5), "plumb_bob")
    # Fewer coefficients than the model's count are zero-padded (k3 = 0 here).
    a, _ = project_camera(
        np.array([0.3, 0.2, 1.0]), K_TEST, np.array([-0.3, 0.1]), model="plumb_bob"
    )
    b, _ = project_camera(
        np.array([0.3, 0.2, 1.0]), K_TEST, np.array([-0.3, 0.1, 0, 0, 0]), model="plumb_bob"
    )
    np.testing.assert_array_equal(a, b)


# --------------------------------------------------------------- history warping
def warp_reference(prev_bev, prev2global, cur2global, bev_hw, pc_range):
    """float64 numpy + scipy: inv(prev) @ cur on the cell centres, zero-padded bilinear."""
    h, w = bev_hw
    x_min, y_min, _, x_max, y_max, _ = pc_range
    rows, cols = np.meshgrid(np.arange(h), np.arange(w), indexing="ij")
    x = x_min + (cols + 0.5) / w * (x_max - x_min)
    y = y_min + (rows + 0.5) / h * (y_max - y_min)
    p = np.stack([x.ravel(), y.ravel(), np.zeros(h * w), np.ones(h * w)])
    q = np.linalg.inv(prev2global) @ cur2global @ p
    col = (q[0] - x_min) / (x_max - x_min) * w - 0.5  # pixel coordinates, centres at i
    row = (q[1] - y_min) / (y_max - y_min) * h - 0.5
    grid = np.asarray(prev_bev, np.float64).reshape(h, w, -1)
    return np.stack(
        [
            ndimage.map_coordinates(grid[..., c], [row, col], order=1, mode="grid-constant")
            for c in range(grid.shape[-1])
        ],
        axis=-1,
    )


def test_align_history_identity_is_exact(rng):
    world = pose(0.7, (1843.25, -912.5, 3.0))
    for bev_hw in ((8, 16), (5, 7)):
        prev = rng.normal(size=(bev_hw[0] * bev_hw[1], 3)).astype(np.float32)
        out = align_history(prev, world, world, bev_hw=bev_hw, pc_range=PC_RANGE)
        if bev_hw == (8, 16):  # power-of-two grid: cell centres are exact in binary
            np.testing.assert_array_equal(out, prev)
        else:
            np.testing.assert_allclose(out, prev, rtol=1e-6, atol=1e-6)


@pytest.mark.parametrize(
    "bev_hw, pc_range",
    [((6, 6), PC_RANGE), ((4, 7), (-10.0, -6.0, -5.0, 18.0, 10.0, 3.0))],  # 4 x 4 m cells
)
def test_align_history_one_cell_translation(bev_hw, pc_range, rng):
    """Ego moves one cell along +x (then +y): aligned[r, c] = prev[r, c + 1] (prev[r + 1, c]).

    cur2global = prev2global @ T(d): a current cell centre p is q = p + d in the previous
    frame, so the map content slides towards -x as the ego drives towards +x.
    """
    h, w = bev_hw
    cell_x = (pc_range[3] - pc_range[0]) / w
    cell_y = (pc_range[4] - pc_range[1]) / h
    prev_grid = rng.uniform(size=(h, w, 2)).astype(np.float32)
    prev = prev_grid.reshape(h * w, 2)
    start = pose(0.3)
    moved_x = start @ pose(t=(cell_x, 0.0, 0.0))
    out = np.asarray(align_history(prev, start, moved_x, bev_hw=bev_hw, pc_range=pc_range))
    expected = np.zeros_like(prev_grid)
    expected[:, :-1] = prev_grid[:, 1:]
    np.testing.assert_allclose(out.reshape(h, w, 2), expected, atol=1e-5)

    moved_y = start @ pose(t=(0.0, cell_y, 0.0))
    out = np.asarray(align_history(prev, start, moved_y, bev_hw=bev_hw, pc_range=pc_range))
    expected = np.zeros_like(prev_grid)
    expected[:-1] = prev_grid[1:]
    np.testing.assert_allclose(out.reshape(h, w, 2), expected, atol=1e-5)


def test_align_history_ninety_degree_yaw_is_rot90(rng):
    """cur = prev @ Rz(+90): q = (-p_y, p_x), so aligned[r, c] = prev[c, W-1-r] = rot90(k=1)."""
    n = 6
    prev_grid = rng.uniform(size=(n, n, 3)).astype(np.float32)
    prev = prev_grid.reshape(n * n, 3)
    start = pose(-1.1, (250.0, 40.0, 0.0))
    for sign, k in ((1, 1), (-1, -1)):
        turned = start @ pose(sign * math.pi / 2)
        out = np.asarray(align_history(prev, start, turned, bev_hw=(n, n), pc_range=PC_RANGE))
        np.testing.assert_allclose(
            out.reshape(n, n, 3), np.rot90(prev_grid, k=k, axes=(0, 1)), atol=1e-5
        )


def test_align_history_general_motion_matches_scipy(rng):
    """Non-square grid, non-square cells, off-centre range, roll/pitch, kilometre poses."""
    bev_hw = (9, 13)
    pc_range = (-20.0, -12.0, -5.0, 32.0, 15.0, 3.0)
    prev = rng.uniform(size=(9 * 13, 4)).astype(np.float32)
    prev2global = pose(2.1, (1934.7, -1311.2, 12.0), roll=0.01, pitch=-0.02)
    cur2global = prev2global @ pose(0.2, (3.3, -1.7, 0.1), roll=0.03, pitch=0.02)
    # The device sees float32 poses: give the reference the same rounded numbers.
    prev32, cur32 = prev2global.astype(np.float32), cur2global.astype(np.float32)
    out = align_history(prev, prev32, cur32, bev_hw=bev_hw, pc_range=pc_range)
    reference = warp_reference(
        prev, prev32.astype(np.float64), cur32.astype(np.float64), bev_hw, pc_range
    )
    np.testing.assert_allclose(out, reference, atol=2e-4)
    assert (reference == 0).any() and (reference != 0).any()  # some cells come from outside


def test_align_history_vmaps_and_keeps_dtype(rng):
    bev_hw = (4, 5)
    prev = rng.uniform(size=(2, 20, 3)).astype(np.float32)
    prev2global = np.stack([pose(0.1, (5.0, 1.0, 0.0)), pose(-2.0, (900.0, 30.0, 0.0))])
    cur2global = prev2global @ np.stack([pose(0.3, (4.0, 0.0, 0.0)), pose(0.0, (-6.0, 2.0, 0))])
    fn = jax.jit(jax.vmap(functools.partial(g.align_history, bev_hw=bev_hw)))
    out = fn(prev, prev2global.astype(np.float32), cur2global.astype(np.float32))
    for b in range(2):
        single = align_history(
            prev[b], prev2global[b], cur2global[b], bev_hw=bev_hw, pc_range=PC_RANGE
        )
        np.testing.assert_allclose(out[b], single, atol=1e-6)
    bf16 = g.align_history(jnp.asarray(prev[0], jnp.bfloat16), np.eye(4), np.eye(4), bev_hw)
    assert bf16.dtype == jnp.bfloat16


def test_align_history_shape_errors():
    with pytest.raises(ValueError, match=r"prev_bev must have shape \[20, \*\]"):
        g.align_history(np.zeros((21, 3)), np.eye(4), np.eye(4), (4, 5))
    with pytest.raises(ValueError, match=r"prev_bev2global must have shape \[4, 4\]"):
        g.align_history(np.zeros((20, 3)), np.eye(3), np.eye(4), (4, 5))
    with pytest.raises(ValueError, match=r"cur_bev2global must have shape \[4, 4\]"):
        g.align_history(np.zeros((20, 3)), np.eye(4), np.eye(4)[None], (4, 5))
    with pytest.raises(ValueError, match="pc_range"):
        g.align_history(np.zeros((20, 3)), np.eye(4), np.eye(4), (4, 5), (0.0, 1.0))


# ---------------------------------------------------------------------- box code
def test_box_code_hand_case_and_round_trip(rng):
    box = np.array([1.0, -2.0, 0.5, 2.0, 4.0, 1.5, math.pi / 2, 3.0, np.nan])
    code = np.asarray(g.encode_boxes(box))
    expected = [1.0, -2.0, math.log(2.0), math.log(4.0), 0.5, math.log(1.5), 1.0, 0.0, 3.0]
    np.testing.assert_allclose(code[:9], expected, atol=1e-6)
    assert np.isnan(code[9])  # unknown velocity stays unknown

    boxes = np.concatenate(
        [
            rng.uniform(-50, 50, (3, 5, 3)),
            rng.uniform(0.1, 20, (3, 5, 3)),
            rng.uniform(-math.pi, math.pi, (3, 5, 1)),
            rng.normal(size=(3, 5, 2)),
        ],
        axis=-1,
    ).astype(np.float32)
    back = np.asarray(g.decode_boxes(g.encode_boxes(boxes)))
    assert back.shape == (3, 5, 9) and back.dtype == np.float32
    np.testing.assert_allclose(back, boxes, rtol=1e-5, atol=1e-5)
    # Yaw comes back wrapped into (-pi, pi].
    wrapped = boxes.copy()
    wrapped[..., 6] += 2 * math.pi
    np.testing.assert_allclose(g.decode_boxes(g.encode_boxes(wrapped)), boxes, atol=1e-5)
    # code -> box -> code for codes with a unit (sin, cos).
    code = np.asarray(g.encode_boxes(boxes))
    np.testing.assert_allclose(g.encode_boxes(g.decode_boxes(code)), code, atol=1e-5)
    assert g.encode_boxes(jnp.asarray(boxes, jnp.bfloat16)).dtype == jnp.float32


def test_face_direction_of_travel_by_hand():
    """Moving boxes that face away from their velocity turn by pi; nothing else changes."""
    box = np.array([1.0, 2.0, 0.5, 1.9, 4.5, 1.6, 0.0, 0.0, 0.0], np.float32)
    cases = [  # (yaw, vx, vy) -> yaw out
        ((0.0, -3.0, 0.0), math.pi),  # backwards: turned, to +pi (the range is (-pi, pi])
        ((0.0, 3.0, 0.0), 0.0),  # forwards: kept
        ((0.0, -0.4, 0.0), 0.0),  # backwards but slower than 0.5 m/s: kept
        ((math.pi, 2.0, 0.1), 0.0),  # the other way round
        ((-math.pi / 2, 0.3, 1.0), math.pi / 2),  # 73 degrees off the backward axis
        ((0.3, 0.1, 3.0), 0.3),  # 80 degrees off: still forwards
        ((1.0, float("nan"), 0.0), 1.0),  # unknown velocity: kept
    ]
    boxes = np.stack([box] * len(cases))
    for i, ((yaw, vx, vy), _) in enumerate(cases):
        boxes[i, 6:9] = (yaw, vx, vy)
    out = np.asarray(g.face_direction_of_travel(boxes, 0.5))
    np.testing.assert_allclose(out[:, 6], [want for _, want in cases], atol=1e-6)
    np.testing.assert_array_equal(np.delete(out, 6, axis=1), np.delete(boxes, 6, axis=1))
    assert np.all((out[:, 6] > -math.pi) & (out[:, 6] <= np.float32(math.pi)))


def test_box_code_shape_errors():
    with pytest.raises(ValueError, match=r"boxes must have shape \[..., 9\]"):
        g.encode_boxes(np.zeros((4, 7)))
    with pytest.raises(ValueError, match=r"code must have shape \[..., 10\]"):
        g.decode_boxes(np.zeros((4, 9)))
