"""Tests of bevjax.poses: quaternions, transforms, the rig, relative motion, box corners.

References: `scipy.spatial.transform.Rotation` for quaternions and rotation angles,
`np.linalg.inv` for transforms, hand-computed corners. The functions the model also runs
in its graph (`matrix_to_quat`, `relative_motion` with `xp=jax.numpy`) are checked
jitted and vmapped in float32 against the float64 host.
"""

import math
import subprocess
import sys

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from bevjax import poses


def pose(yaw: float = 0.0, t=(0.0, 0.0, 0.0), roll: float = 0.0, pitch: float = 0.0):
    """[4, 4] float64 rigid transform (extrinsic z-y-x Euler: yaw, pitch, roll)."""
    R = Rotation.from_euler("ZYX", [yaw, pitch, roll]).as_matrix()
    return poses.make_transform(R, t)


def test_importing_poses_and_constants_does_not_import_jax():
    code = "import sys, bevjax.poses, bevjax.constants; assert 'jax' not in sys.modules"
    subprocess.run([sys.executable, "-c", code], check=True)


# ------------------------------------------------------------- rotations, rig
def test_quaternions_against_scipy(rng):
    q = rng.normal(size=(64, 4))
    # Include the awkward cases: 180-degree turns about each axis and the identity.
    q[:4] = [[0, 1, 0, 0], [0, 0, 1, 0], [0, 0, 0, 1], [1, 0, 0, 0]]
    R = poses.quat_to_matrix(q)
    q_unit = q / np.linalg.norm(q, axis=-1, keepdims=True)
    scipy_R = Rotation.from_quat(q_unit[:, [1, 2, 3, 0]]).as_matrix()  # scipy is xyzw
    np.testing.assert_allclose(R, scipy_R, atol=1e-12)
    back = poses.matrix_to_quat(R)
    assert np.all(back[:, 0] >= 0)
    same_rotation = np.abs(np.sum(back * q_unit, axis=-1))  # q and -q are one rotation
    np.testing.assert_allclose(same_rotation, 1.0, atol=1e-12)
    assert poses.quat_to_matrix([1.0, 0.0, 0.0, 0.0]).shape == (3, 3)


def test_yaw_transforms_and_calibration():
    for yaw in (-3.0, -0.5, 0.0, 1.2, math.pi):
        assert math.isclose(poses.quat_to_yaw(poses.yaw_to_quat(yaw)), yaw, abs_tol=1e-12)
    np.testing.assert_allclose(
        poses.quat_to_yaw(poses.yaw_to_quat(np.array([0.1, 2.0]))), [0.1, 2.0]
    )
    T = pose(0.4, (10.0, -3.0, 2.0), roll=0.2, pitch=-0.1)
    np.testing.assert_allclose(poses.invert_transform(T), np.linalg.inv(T), atol=1e-12)
    np.testing.assert_allclose(
        poses.invert_transform(np.stack([T, T]))[1], np.linalg.inv(T), atol=1e-12
    )

    rig = poses.nuscenes_like_rig(0.5)
    assert rig["image_hw"] == (450, 800) and len(rig["names"]) == 6
    for cam, (_, yaw_deg, position, _) in enumerate(poses._NUSCENES_LIKE_CAMERAS):
        R = rig["cam2ego"][cam, :3, :3]
        np.testing.assert_allclose(R.T @ R, np.eye(3), atol=1e-12)
        assert np.isclose(np.linalg.det(R), 1.0)
        yaw = math.radians(yaw_deg)
        np.testing.assert_allclose(R[:, 2], [math.cos(yaw), math.sin(yaw), 0], atol=1e-12)
        np.testing.assert_allclose(R[:, 1], [0, 0, -1], atol=1e-12)  # image y points down
        # 10 m along the optical axis from the camera -> the (scaled) principal point.
        target = np.append(np.asarray(position) + 10 * R[:, 2], 1.0)
        pix = rig["ego2img"][cam] @ target
        np.testing.assert_allclose(pix[:2] / pix[2], [400.0, 240.0], atol=1e-9)
    full = poses.nuscenes_like_rig(1.0)
    np.testing.assert_allclose(
        poses.scale_lidar2img(full["ego2img"], 0.5, 0.5), rig["ego2img"], atol=1e-9
    )
    with pytest.raises(ValueError, match=r"cam2bev must have shape \[..., 4, 4\]"):
        poses.lidar2img_from_calibration(np.eye(3), np.eye(3))
    with pytest.raises(ValueError, match=r"q must have shape \[..., 4\]"):
        poses.quat_to_matrix(np.zeros(3))


# ------------------------------------------------------------- relative motion
def _pose_pairs(rng, count):
    """`count` pairs (prev, cur) [count, 2, 4, 4] far from the origin, with small motions
    (a keyframe step) and, for the last quarter, large ones."""
    pairs = np.zeros((count, 2, 4, 4))
    for k in range(count):
        big = k >= 3 * count // 4
        angles = rng.normal(size=3) * (1.0 if big else 0.05)
        start = rng.uniform(-2000, 2000, 3)
        prev = pose(rng.uniform(-math.pi, math.pi), start, *rng.normal(size=2) * 0.05)
        step = pose(angles[0], rng.normal(size=3) * (30.0 if big else 3.0), *angles[1:])
        pairs[k] = prev, prev @ step
    return pairs


def test_relative_motion_against_matrix_inverse(rng):
    for prev, cur in _pose_pairs(rng, 16):
        motion = poses.relative_motion(prev, cur)
        rel = np.linalg.inv(prev) @ cur
        np.testing.assert_allclose(motion.rotation, rel[:3, :3], atol=1e-12)
        np.testing.assert_allclose(
            motion.rotation_minus_identity, rel[:3, :3] - np.eye(3), atol=1e-12
        )
        np.testing.assert_allclose(motion.translation, rel[:3, 3], atol=1e-9)
        np.testing.assert_allclose(motion.delta, -np.linalg.inv(rel)[:3, 3], atol=1e-9)
        angle = Rotation.from_matrix(rel[:3, :3]).magnitude()
        assert motion.angle == pytest.approx(angle, abs=1e-7)  # arccos near 0: ~sqrt(eps)
        assert motion.yaw == pytest.approx(math.atan2(rel[1, 0], rel[0, 0]), abs=1e-12)
    same = poses.relative_motion(prev, prev)
    assert np.all(same.rotation_minus_identity == 0) and np.all(same.delta == 0)
    assert same.angle == 0


def test_device_relative_motion_and_quaternion_match_the_host(rng):
    """float32 under jit + vmap (`xp=jnp`): the cancellation-safe terms stay at float32
    precision of the motion, not of the kilometre translations."""
    pairs = _pose_pairs(rng, 32)

    @jax.jit
    def device(prev, cur):
        motion = jax.vmap(lambda p, c: poses.relative_motion(p, c, xp=jnp))(prev, cur)
        return motion, poses.matrix_to_quat(motion.rotation, xp=jnp)

    rounded = pairs.astype(np.float32).astype(np.float64)  # the device's inputs, exactly
    motion, quaternion = device(
        jnp.asarray(rounded[:, 0], jnp.float32), jnp.asarray(rounded[:, 1], jnp.float32)
    )
    assert motion.delta.dtype == jnp.float32 and quaternion.dtype == jnp.float32
    for k, (prev, cur) in enumerate(rounded):
        host = poses.relative_motion(prev, cur)
        np.testing.assert_allclose(motion.delta[k], host.delta, atol=2e-4)  # 2 km: 1e-4 ulp
        np.testing.assert_allclose(motion.rotation[k], host.rotation, atol=1e-6)
        np.testing.assert_allclose(motion.yaw[k], host.yaw, atol=1e-6)
        np.testing.assert_allclose(motion.angle[k], host.angle, atol=1e-3)  # arccos near 1
        np.testing.assert_allclose(quaternion[k], poses.matrix_to_quat(host.rotation), atol=1e-6)
    identical = jnp.asarray(rounded[:, 0], jnp.float32)
    same, _ = device(identical, identical)
    assert float(jnp.abs(same.delta).max()) == 0.0 and float(same.angle.max()) == 0.0


# ------------------------------------------------------------------ box corners
def test_box_corners_order_and_faces():
    box = np.array([10.0, -4.0, 1.0, 2.0, 4.0, 1.5, math.radians(30), 0.3, 0.1])
    corners = poses.box_corners(box)  # [8, 3]
    along = np.array([math.cos(math.radians(30)), math.sin(math.radians(30))])
    left = np.array([-along[1], along[0]])
    expected = [
        box[:2] + sl * 2.0 * along + sw * 1.0 * left
        for sl, sw in ((1, 1), (-1, 1), (-1, -1), (1, -1))
    ]
    np.testing.assert_allclose(corners[:4, :2], expected, atol=1e-12)  # FL, BL, BR, FR
    np.testing.assert_allclose(corners[4:, :2], corners[:4, :2])
    np.testing.assert_allclose(corners[:4, 2], 0.25)
    np.testing.assert_allclose(corners[4:, 2], 1.75)
    footprint = poses.bev_corners(box[None])[0]
    x, y = footprint[:, 0], footprint[:, 1]
    signed_area = 0.5 * np.sum(x * np.roll(y, -1) - np.roll(x, -1) * y)
    assert signed_area == pytest.approx(8.0)  # counter-clockwise, w * l
    batched = poses.box_corners(np.stack([[box, box], [box, box]]))
    assert batched.shape == (2, 2, 8, 3)
    np.testing.assert_array_equal(batched[1, 0], corners)
