"""Clip sampling, evaluation lanes, transforms and the grain loader (determinism, resume)."""

import mini
import numpy as np
import pytest

from bevjax.config import get_config
from bevjax.data import clips, loader, make_source, synthetic
from bevjax.data import transforms as T


# ------------------------------------------------------------------ clips
def test_training_clips_never_mix_scenes_and_follow_spec5():
    scene_ids = np.repeat([3, 7, 8, 11], [6, 1, 3, 9])
    starts = clips.scene_starts(scene_ids)
    rng = np.random.default_rng(0)
    seen_histories = set()
    for _ in range(30):
        for index in range(len(scene_ids)):
            frames, valid = clips.training_clip(index, starts, rng, length=4, window=4)
            assert frames.shape == (4,) and frames[-1] == index and valid[-1]
            real = frames[valid]
            assert np.all(scene_ids[real] == scene_ids[index])  # never across scenes
            assert np.all(np.diff(real) > 0)  # distinct, in time order
            assert np.all(real[:-1] >= index - 4)  # from the previous 4 keyframes
            n_before = index - starts[index]
            assert valid.sum() == min(4, n_before + 1)  # padding only where history is short
            if n_before >= 4:
                seen_histories.add(tuple(real[:-1] - index))
    assert len(seen_histories) == 4  # all 4 choices of 3 of the previous 4 appear


def test_evaluation_lanes_cover_every_frame_once_in_order():
    scene_ids = np.repeat([0, 1, 2, 3, 4], [5, 2, 7, 1, 4])
    lanes = clips.evaluation_lanes(scene_ids, 3)
    flat = lanes[lanes >= 0]
    assert sorted(flat.tolist()) == list(range(len(scene_ids)))
    for lane in lanes:
        real = lane[lane >= 0]
        assert (
            np.all(np.diff(real) > 0)
            or len(real) <= 1
            or np.all((np.diff(real) > 0) | (scene_ids[real[1:]] != scene_ids[real[:-1]]))
        )
        # Each scene of the lane is contiguous and complete.
        for s in set(scene_ids[real].tolist()):
            pos = np.flatnonzero(scene_ids[real] == s)
            assert np.all(np.diff(pos) == 1) and len(pos) == np.sum(scene_ids == s)
        assert np.all(lane[len(real) :] == -1)


# ------------------------------------------------------------------ transforms
def _frame(rng):
    lidar2img = np.tile(np.eye(4, dtype=np.float32), (6, 1, 1))
    lidar2img[:, 0, 2] = 50.0
    return {
        "images": rng.integers(0, 255, (6, 45, 80, 3), dtype=np.uint8),
        "lidar2img": lidar2img,
        "bev2global": np.eye(4),
        "can_bus": np.arange(18, dtype=np.float32),
        "gt_boxes": rng.normal(size=(5, 9)).astype(np.float32),
        "gt_labels": np.arange(5, dtype=np.int32),
    }


def test_crop_pad_and_photometric_shapes(rng):
    frame = _frame(rng)
    padded = T.pad_to_multiple(frame, 32)
    assert padded["images"].shape == (6, 64, 96, 3)
    np.testing.assert_array_equal(padded["images"][:, :45, :80], frame["images"])
    assert padded["images"][:, 45:].max() == 0
    np.testing.assert_array_equal(padded["lidar2img"], frame["lidar2img"])
    cropped = T.crop(frame, 5, 7, (20, 30))
    np.testing.assert_array_equal(cropped["images"], frame["images"][:, 5:25, 7:37])
    assert cropped["lidar2img"][0, 0, 2] == pytest.approx(50.0 - 7.0)
    photo = T.photometric_distortion(frame, np.random.default_rng(1))
    assert photo["images"].shape == frame["images"].shape and photo["images"].dtype == np.uint8
    flipped = T.flip_rig(frame, mirror_axis=1, permute_cameras=False)
    np.testing.assert_array_equal(flipped["images"], frame["images"][:, :, ::-1])
    np.testing.assert_allclose(flipped["gt_boxes"][:, 1], -frame["gt_boxes"][:, 1])
    np.testing.assert_allclose(flipped["gt_boxes"][:, 8], -frame["gt_boxes"][:, 8])
    np.testing.assert_allclose(
        np.sin(flipped["gt_boxes"][:, 6]), -np.sin(frame["gt_boxes"][:, 6]), atol=1e-6
    )


def test_filter_and_pad_gt():
    frame = {
        "gt_boxes": np.array(
            [
                [1, 1, 0, 1, 1, 1, 0, np.nan, np.nan],
                [60, 0, 0, 1, 1, 1, 0, 1, 1],
                [3, 0, 0, 1, 1, 1, 0, 1, 2],
                [2, 0, 0, 1, 1, 1, 0, 1, 2],
            ],
            np.float32,
        ),
        "gt_labels": np.array([0, 1, 2, 3], np.int32),
        "gt_num_pts": np.array([5, 5, 0, 2], np.int32),
    }
    out = loader.filter_and_pad_gt(frame, 4, keep_empty=False)
    np.testing.assert_array_equal(out["gt_labels"], [0, 3, -1, -1])  # out of range, no points
    np.testing.assert_array_equal(out["gt_boxes"][0, 7:], [0, 0])  # NaN velocity -> 0
    assert out["gt_count"] == 2 and out["gt_boxes"].shape == (4, 9)
    assert out["gt_truncated"] == 0 and out["gt_truncated"].dtype == np.int32
    nearest = loader.filter_and_pad_gt(frame, 1, keep_empty=True)
    np.testing.assert_array_equal(nearest["gt_labels"], [0])


def test_max_gt_truncation_is_counted_and_keeps_the_nearest():
    # Six boxes in range (one more out of range, one without points), max_gt = 3.
    xy = np.array([[30, 0], [2, 1], [-40, 5], [0, -4], [60, 0], [10, 10], [0, 3], [1, 1]])
    boxes = np.zeros((len(xy), 9), np.float32)
    boxes[:, :2] = xy
    frame = {
        "gt_boxes": boxes,
        "gt_labels": np.arange(len(xy), dtype=np.int32),
        "gt_num_pts": np.array([1, 1, 1, 1, 1, 1, 1, 0], np.int32),
    }
    out = loader.filter_and_pad_gt(frame, 3, keep_empty=False)
    # In range with points: 0, 1, 2, 3, 5, 6; nearest three: 1 (2.2 m), 6 (3 m), 3 (4 m).
    np.testing.assert_array_equal(out["gt_labels"], [1, 3, 6])
    assert out["gt_count"] == 3 and out["gt_truncated"] == 3
    assert out["gt_truncated"].dtype == np.int32
    # Boxes dropped by the range or point filters are not truncation.
    wide = loader.filter_and_pad_gt(frame, 8, keep_empty=False)
    assert wide["gt_count"] == 6 and wide["gt_truncated"] == 0
    with_empty = loader.filter_and_pad_gt(frame, 3, keep_empty=True)
    np.testing.assert_array_equal(with_empty["gt_labels"], [1, 6, 7])  # box 7: 1.4 m
    assert with_empty["gt_truncated"] == 4


# ------------------------------------------------------------------ loader
@pytest.fixture(scope="module")
def config(tmp_path_factory):
    root = str(tmp_path_factory.mktemp("loader"))
    synthetic.generate_synthetic(
        root, num_scenes=2, samples_per_scene=3, scale=0.1, seed=1, formats=("nuscenes",), workers=1
    )
    c = mini.loader_config(root)
    c.data.photometric = True
    c.data.flip_prob = 0.5
    c.data.random_scale = (0.9, 1.1)
    return c


def _take(iterator, n):
    return [next(iterator) for _ in range(n)]


def _equal(a, b):
    return a.keys() == b.keys() and all(np.array_equal(a[k], b[k], equal_nan=True) for k in a)


def test_loader_batches_are_deterministic_and_resumable(config):
    source = make_source(config, None)
    dl = loader.make_train_loader(config, source, seed=3, shard_index=0, shard_count=1)
    it = iter(dl)
    first = _take(it, 2)
    b = first[0]
    assert b["images"].shape == (2, 3, 6, 64, 128, 3) and b["images"].dtype == np.uint8
    assert b["lidar2img"].shape == (2, 3, 6, 4, 4) and b["lidar2img"].dtype == np.float32
    assert b["gt_boxes"].shape == (2, 3, 16, 9) and b["gt_labels"].dtype == np.int32
    assert b["valid"].shape == (2, 3) and b["bev2global"].dtype == np.float32
    assert b["gt_truncated"].shape == (2, 3) and b["gt_truncated"].dtype == np.int32
    assert np.all(b["gt_truncated"][b["gt_count"] < 16] == 0)  # only a full frame truncates
    # Scene ids of the real frames of a clip agree; padding frames carry -1.
    for row_scene, row_valid in zip(b["scene_id"], b["valid"], strict=True):
        assert len(set(row_scene[row_valid].tolist())) == 1
        assert np.all(row_scene[~row_valid] == -1)
    state = it.get_state()
    after = _take(it, 2)
    again = _take(
        iter(loader.make_train_loader(config, source, seed=3, shard_index=0, shard_count=1)), 4
    )
    for x, y in zip(first + after, again, strict=True):
        assert _equal(x, y)
    resumed = iter(loader.make_train_loader(config, source, seed=3, shard_index=0, shard_count=1))
    resumed.set_state(state)
    for x, y in zip(after, _take(resumed, 2), strict=True):
        assert _equal(x, y)
    other = _take(
        iter(loader.make_train_loader(config, source, seed=4, shard_index=0, shard_count=1)), 2
    )
    assert not all(_equal(x, y) for x, y in zip(first, other, strict=True))


def test_loader_shards_are_disjoint_and_workers_change_nothing(config):
    source = make_source(config, None)
    c = config.copy_and_resolve_references()
    c.train.batch_size = 2
    seen = []
    for shard in range(2):
        dl = loader.make_train_loader(c, source, seed=0, shard_index=shard, shard_count=2)
        batches = _take(iter(dl), 3)  # one record per batch per shard; 3 records per shard-epoch
        seen.append({int(i) for bt in batches for i in bt["frame_index"][:, -1]})
    assert seen[0].isdisjoint(seen[1]) and len(seen[0] | seen[1]) == len(source)
    serial = _take(
        iter(loader.make_train_loader(config, source, seed=5, shard_index=0, shard_count=1)), 2
    )
    workers = _take(
        iter(
            loader.make_train_loader(
                config, source, seed=5, shard_index=0, shard_count=1, worker_count=1
            )
        ),
        2,
    )
    for x, y in zip(serial, workers, strict=True):
        assert _equal(x, y)


def test_eval_iterator_streams_every_frame_once(config):
    source = make_source(config, None)
    seen = []
    for batch in loader.make_eval_iterator(
        config, source, batch_size=2, shard_index=0, shard_count=1
    ):
        assert batch["images"].shape[:2] == (2, 6) and batch["valid"].shape == (2,)
        seen.extend(batch["frame_index"][batch["valid"]].tolist())
        assert batch["bev2global"].dtype == np.float64 and batch["sample_token"].shape == (2,)
        np.testing.assert_array_equal(batch["gt_truncated"], [0, 0])  # padded to the largest
        device, host = loader.split_host_keys(batch)
        assert "sample_token" not in device and device["bev2global"].dtype == np.float32
    assert sorted(seen) == list(range(len(source)))


def test_make_source_generates_missing_synthetic_data(tmp_path):
    c = get_config("nano")
    c.data.root = str(tmp_path / "fresh")
    c.data.synthetic.num_scenes = 2
    c.data.synthetic.samples_per_scene = 2
    c.data.synthetic.scale = 0.1
    train, val = make_source(c, "train"), make_source(c, "val")
    assert len(train) == 2 and len(val) == 2
    assert set(train.scene_ids).isdisjoint(set(val.scene_ids))
    c.data.source = "mcap"
    with pytest.raises(Exception, match="no MCAP files|mcap"):
        make_source(c, "train")  # only the nuScenes format was written
    c.data.source = "bogus"
    with pytest.raises(ValueError, match="config.data.source"):
        make_source(c, None)
