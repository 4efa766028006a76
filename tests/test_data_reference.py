"""The official pipeline's data behaviour as switches: the absolute ('reference') CAN-bus
layout in every source, the official clip (queue) sampling, no host GridMask."""

import inspect
import json
import math
import os

import mini
import numpy as np
import pytest

from bevjax.config import get_config
from bevjax.data import clips, common, loader, make_source, mcap_io, synthetic
from bevjax.data import transforms as T
from bevjax.data.mcap_io import McapSource
from bevjax.data.nuscenes import NuScenesSource
from bevjax.poses import quat_to_matrix, quat_to_yaw, yaw_to_quat

VERSION = synthetic.SYNTHETIC_VERSION


@pytest.fixture(scope="module")
def dataset(small_synthetic_dataset):
    return small_synthetic_dataset


def _lidar_ego_poses(root: str) -> dict[str, dict]:
    """sample token -> the ego_pose record of its key-frame LIDAR_TOP sample_data."""

    def table(name):
        with open(os.path.join(root, VERSION, f"{name}.json")) as f:
            return json.load(f)

    poses = {r["token"]: r for r in table("ego_pose")}
    channel = {r["token"]: r["channel"] for r in table("sensor")}
    sensor_of_cs = {r["token"]: channel[r["sensor_token"]] for r in table("calibrated_sensor")}
    return {
        sd["sample_token"]: poses[sd["ego_pose_token"]]
        for sd in table("sample_data")
        if sd["is_key_frame"] and sensor_of_cs[sd["calibrated_sensor_token"]] == "LIDAR_TOP"
    }


def _patch_angle_deg(q_wxyz) -> float:
    """The official patch angle from an independent path: rotate e_x by the matrix."""
    v = quat_to_matrix(np.asarray(q_wxyz, np.float64)) @ np.array([1.0, 0.0, 0.0])
    degrees = math.degrees(math.atan2(v[1], v[0]))
    return degrees + 360.0 if degrees < 0 else degrees


# ------------------------------------------------------------------ the layout
def test_reference_can_bus_hand_case():
    half = math.radians(-30.0) / 2  # yaw -30 deg about +z
    q = np.array([[math.cos(half), 0.0, 0.0, math.sin(half)], [0.0, 0.0, 0.0, 2.0]])
    t = np.array([[412.5, -1234.25, 1.5], [0.0, 0.0, 0.0]])
    can = common.reference_can_bus_vectors(t, q)
    assert can.shape == (2, 18) and can.dtype == np.float64
    np.testing.assert_array_equal(can[:, 0:3], t)
    np.testing.assert_array_equal(can[:, 3:7], q)  # verbatim: not normalised (row 1)
    np.testing.assert_array_equal(can[:, 7:16], 0.0)
    # -30 deg -> 330 deg; (0, 0, 0, 2) is a half turn about z: 180 deg.
    np.testing.assert_allclose(can[:, 17], [330.0, 180.0], atol=1e-12)
    np.testing.assert_allclose(can[:, 16], [math.radians(330.0), math.pi], atol=1e-12)
    # q and -q are the same rotation: same angles, the given sign kept.
    flipped = common.reference_can_bus_vectors(t[:1], -q[:1])
    np.testing.assert_array_equal(flipped[0, 3:7], -q[0])
    np.testing.assert_allclose(flipped[0, 16:], can[0, 16:], atol=1e-12)


def test_reference_yaw_is_the_devkit_yaw_of_any_rotation(rng):
    q = rng.normal(size=(64, 4)) * rng.uniform(0.5, 3.0, size=(64, 1))  # tilted, non-unit
    can = common.reference_can_bus_vectors(rng.normal(size=(64, 3)), q)
    expected = np.array([_patch_angle_deg(row) for row in q])
    assert np.all((can[:, 17] >= 0) & (can[:, 17] < 360))
    np.testing.assert_allclose(can[:, 17], expected, atol=1e-9)
    np.testing.assert_allclose(can[:, 16], np.radians(expected), atol=1e-11)


def test_layouts_and_shapes_are_checked(dataset):
    with pytest.raises(ValueError, match=r"\[F, 3\]"):
        common.reference_can_bus_vectors(np.zeros((2, 4)), np.zeros((2, 4)))
    with pytest.raises(ValueError, match=r"\[F, 4\]"):
        common.reference_can_bus_vectors(np.zeros((2, 3)), np.zeros((3, 4)))
    with pytest.raises(ValueError, match="'relative', 'reference'"):
        NuScenesSource(dataset, VERSION, can_bus_layout="absolute")
    with pytest.raises(ValueError, match="'relative', 'reference'"):
        McapSource(os.path.join(dataset, "mcap"), can_bus_layout="absolute")
    config = get_config("nano")
    config.data.root = dataset
    config.model.can_bus_mode = "absolute"
    with pytest.raises(ValueError, match="'relative', 'reference'"):
        make_source(config, None)


@pytest.mark.parametrize("bev_frame", ["ego", "lidar"])
def test_nuscenes_reference_layout_is_the_lidar_ego_pose_record(dataset, bev_frame):
    relative = NuScenesSource(dataset, VERSION, bev_frame=bev_frame)
    reference = NuScenesSource(dataset, VERSION, bev_frame=bev_frame, can_bus_layout="reference")
    assert (relative.can_bus_layout, reference.can_bus_layout) == ("relative", "reference")
    records = _lidar_ego_poses(dataset)
    angles = []
    for i in range(len(reference)):
        rel, ref = relative._frames[i], reference._frames[i]
        record = records[ref["sample_token"]]
        can = ref["can_bus"]
        assert can.shape == (18,) and can.dtype == np.float64
        # Whatever the BEV frame: the ego pose of the LiDAR keyframe, bit for bit.
        np.testing.assert_array_equal(can[0:3], record["translation"])
        np.testing.assert_array_equal(can[3:7], record["rotation"])
        np.testing.assert_array_equal(can[7:16], 0.0)
        assert can[17] == pytest.approx(_patch_angle_deg(record["rotation"]), abs=1e-9)
        assert can[16] == pytest.approx(math.radians(can[17]), abs=1e-12)
        angles.append(can[17])
        # Nothing else changes with the layout.
        assert rel.keys() == ref.keys()
        for key in rel:
            if key != "can_bus":
                np.testing.assert_array_equal(rel[key], ref[key], err_msg=key)
    assert len(set(np.round(angles, 6))) > 1  # the ego turns in one scene
    # The relative layout is still bevjax's.
    frames = relative._frames
    expected = common.can_bus_vectors(
        np.stack([f["bev2global"] for f in frames]), relative.timestamps, relative.scene_ids
    )
    np.testing.assert_array_equal(np.stack([f["can_bus"] for f in frames]), expected)
    assert frames[0]["can_bus"].dtype == np.float32


def test_mcap_reference_layout_matches_nuscenes(dataset):
    nus = NuScenesSource(dataset, VERSION, bev_frame="ego", can_bus_layout="reference")
    mc = McapSource(os.path.join(dataset, "mcap"), bev_frame="ego", can_bus_layout="reference")
    assert len(mc) == len(nus) == 6
    for i in range(len(nus)):
        a, b = nus._frames[i]["can_bus"], mc._frames[i]["can_bus"]
        assert b.dtype == np.float64
        # Same doubles through JSON (w, x, y, z) and protobuf (x, y, z, w) messages.
        np.testing.assert_array_equal(a, b, err_msg=f"frame {i}")
    assert "_ego_quaternion" not in mc[0]


def test_quaternion_interpolation_keeps_samples_verbatim():
    times = np.array([0, 100, 200], np.int64)
    q = np.stack([yaw_to_quat(y) for y in (0.0, 1.0, 3.0)])
    q[1] *= -1.0  # the other sign of the same rotation
    np.testing.assert_array_equal(mcap_io.interpolate_quaternion(times, q, 100), q[1])
    np.testing.assert_array_equal(mcap_io.interpolate_quaternion(times, q, -5), q[0])
    np.testing.assert_array_equal(mcap_io.interpolate_quaternion(times, q, 250), q[2])
    mid = mcap_io.interpolate_quaternion(times, q, 150)
    assert quat_to_yaw(mid) == pytest.approx(2.0, abs=1e-9)


@pytest.mark.parametrize("kind", ["synthetic", "mcap"])
def test_make_source_fills_the_layout_of_can_bus_mode(dataset, kind):
    config = get_config("nano")
    config.data.root = dataset
    config.data.source = kind
    config.data.bev_frame = "ego"
    assert make_source(config, None).can_bus_layout == "relative"
    config.model.can_bus_mode = "reference"
    source = make_source(config, None)
    assert source.can_bus_layout == "reference"
    records = _lidar_ego_poses(dataset)
    frame = source._frames[4]
    np.testing.assert_array_equal(frame["can_bus"][3:7], records[frame["sample_token"]]["rotation"])


# ------------------------------------------------------------------ loader
def test_flip_is_refused_with_the_reference_layout(dataset):
    config = mini.loader_config(dataset)
    config.model.can_bus_mode = "reference"
    config.data.flip_prob = 0.5
    source = make_source(config, None)
    with pytest.raises(ValueError, match="flip_prob"):
        loader.make_train_loader(config, source, seed=0, shard_index=0, shard_count=1)
    config.model.can_bus_mode = "relative"  # a reference-layout source alone is refused too
    with pytest.raises(ValueError, match="flip_prob"):
        loader.make_train_loader(config, source, seed=0, shard_index=0, shard_count=1)
    config.data.flip_prob = 0.0
    batch = next(
        iter(loader.make_train_loader(config, source, seed=0, shard_index=0, shard_count=1))
    )
    assert batch["can_bus"].dtype == np.float32
    for b, t in np.ndindex(*batch["frame_index"].shape):
        absolute = source._frames[int(batch["frame_index"][b, t])]["can_bus"]
        np.testing.assert_allclose(batch["can_bus"][b, t], absolute, rtol=1e-6, atol=1e-6)


def _official_outcomes(index: int, length: int) -> set[tuple[int, ...]]:
    """Every clip the official queue sampling can give (it drops one of T shuffled)."""
    raw = list(range(index - length, index))
    return {
        tuple(max(0, i) for i in sorted(raw[:k] + raw[k + 1 :]) + [index]) for k in range(length)
    }


@pytest.mark.parametrize("length", [3, 4])
def test_reference_clip_histories_are_uniform_subsets(length):
    scene_ids = np.zeros(20, np.int32)
    starts = clips.scene_starts(scene_ids)
    index, draws = 12, 3000
    counts: dict[tuple[int, ...], int] = {}
    for seed in range(draws):
        frames, valid = clips.reference_training_clip(
            index, starts, np.random.default_rng(seed), length
        )
        assert frames.shape == valid.shape == (length,) and valid.all()
        counts[tuple(frames.tolist())] = counts.get(tuple(frames.tolist()), 0) + 1
    # Every (T-1)-subset of the previous T indices, each with probability 1 / T.
    assert set(counts) == _official_outcomes(index, length)
    for n in counts.values():
        assert abs(n / draws - 1 / length) < 0.035


def test_reference_clips_cross_scenes_invalid_and_clamp_at_zero():
    scene_ids = np.repeat([5, 6, 7], [2, 5, 3]).astype(np.int32)
    starts = clips.scene_starts(scene_ids)
    length = 4
    for index in range(len(scene_ids)):
        seen = set()
        for seed in range(60):
            frames, valid = clips.reference_training_clip(
                index, starts, np.random.default_rng(seed), length
            )
            seen.add(tuple(frames.tolist()))
            assert frames[-1] == index and valid[-1]
            assert np.all(np.diff(frames) >= 0)
            np.testing.assert_array_equal(valid, scene_ids[frames] == scene_ids[index])
            assert np.all(np.diff(valid.astype(int)) >= 0)  # the invalid frames lead
            repeats = frames[:-1][np.diff(frames) == 0]
            assert np.all(repeats == 0)  # only the clamp repeats a frame
        assert seen == _official_outcomes(index, length), index
    # Index 0 and 1: the clamp gives frame 0 again, valid (same scene).
    frames, valid = clips.reference_training_clip(1, starts, np.random.default_rng(0), length)
    np.testing.assert_array_equal(frames, [0, 0, 0, 1])
    assert valid.all()
    # The first frame of scene 6 keeps three frames of scene 5 as invalid history.
    frames, valid = clips.reference_training_clip(2, starts, np.random.default_rng(0), length)
    assert frames[-1] == 2 and np.all(frames[:-1] <= 1) and not valid[:-1].any()


def test_reference_sampling_keeps_the_batch_contract(dataset):
    config = mini.loader_config(dataset)
    source = make_source(config, None)
    bevjax_batch = next(
        iter(loader.make_train_loader(config, source, seed=1, shard_index=0, shard_count=1))
    )
    config.data.clip_sampling = "reference"
    config.data.clip_window = 0  # ignored by the reference sampling
    it = iter(loader.make_train_loader(config, source, seed=1, shard_index=0, shard_count=1))
    batches = [next(it) for _ in range(6)]  # two epochs of 6 records
    invalid = 0
    for batch in batches:
        assert batch.keys() == bevjax_batch.keys()
        for key, value in batch.items():
            assert value.shape == bevjax_batch[key].shape and value.dtype == bevjax_batch[key].dtype
        frames, valid, scene = batch["frame_index"], batch["valid"], batch["scene_id"]
        np.testing.assert_array_equal(scene == -1, ~valid)
        np.testing.assert_array_equal(valid, source.scene_ids[frames] == scene[:, -1:])
        assert np.all(np.diff(frames, axis=1) >= 0) and valid[:, -1].all()
        invalid += int((~valid).sum())
    assert invalid > 0  # scene 1's first frames draw history from scene 0
    config.data.clip_sampling = "official"
    with pytest.raises(ValueError, match="clip_sampling"):
        loader.make_train_loader(config, source, seed=1, shard_index=0, shard_count=1)


def test_host_applies_no_grid_mask(dataset):
    assert not hasattr(T, "grid_mask")
    assert "grid_mask" not in inspect.signature(loader.prepare_frame).parameters
    config = mini.loader_config(dataset)
    config.data.photometric = False
    config.data.grid_mask_prob = 1.0  # the old host key: no longer read
    config.train.grid_mask_prob = 1.0  # the device's keys: not the host's business
    config.model.grid_mask_prob = 1.0
    source = make_source(config, None)
    batch = next(
        iter(loader.make_train_loader(config, source, seed=2, shard_index=0, shard_count=1))
    )
    settings = {"scale": 1.0, "flip": False, "crop": (0.0, 0.0)}
    for b, t in np.ndindex(*batch["frame_index"].shape):
        expected = loader.prepare_frame(
            source[int(batch["frame_index"][b, t])], config.data, settings
        )
        np.testing.assert_array_equal(batch["images"][b, t], expected["images"])
