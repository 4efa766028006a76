"""The grain input pipeline: clips from any frame source, batched to `[B, T, ...]`.

Training (`make_train_loader`): a `grain.python.DataLoader` over the source's frames,
shuffled by seed, sharded per host, repeated forever. One process reads the seed's global
order; under N processes, process p reads its slice [p B, (p + 1) B) of every global batch
of that same order (`ProcessSliceSampler`), so the global batches, and the per-record
augmentation draws, do not depend on the number of processes. Each record (a current frame) is
turned into a clip in a worker process (`ClipTransform`, a grain RandomMap: the history
frames of SPEC 5, decoding, the transforms, GT filtering and padding), then batched.
`config.data.clip_sampling` picks how the history is drawn (`clips.CLIP_SAMPLINGS`):
'bevjax' (default; `clips.training_clip` over the previous `config.data.clip_window`
keyframes of the scene) or 'reference' (`clips.reference_training_clip`, the official
queue sampling; `clip_window` is ignored). GridMask is not applied here: the model
applies it on the device to normalised images, as the official code does.
`iter(loader)` is a grain `DataLoaderIterator`: `get_state()` / `set_state()` give the
checkpointable position; the same seed gives the same batches whatever the worker count.

Training batch (per host, `B = config.train.batch_size // shard_count`):
  images `[B, T, N, H, W, 3] uint8`, lidar2img `[B, T, N, 4, 4] float32`,
  bev2global `[B, T, 4, 4] float32`, can_bus `[B, T, 18] float32`,
  timestamp `[B, T] float32`, scene_id `[B, T] int32` (-1 where not valid),
  valid `[B, T] bool` (False on clip padding and, with 'reference' sampling, on frames of
  another scene), frame_index `[B, T] int32` (source index),
  gt_boxes `[B, T, max_gt, 9] float32` (zeros on padding; NaN velocities -> 0 as the
  reference does), gt_labels / gt_attrs / gt_visibility / gt_num_pts / gt_instance
  `[B, T, max_gt] int32` (-1 on padding), gt_count `[B, T] int32` (boxes kept, before
  padding), gt_truncated `[B, T] int32` (boxes dropped because of `max_gt`; 0 normally).
  GT is kept inside the point-cloud range (x, y) and, by default, only with >= 1 point;
  beyond `max_gt` the nearest boxes are kept and the rest counted in gt_truncated.
  can_bus is float32 here in either layout (`config.model.can_bus_mode`); the sources
  keep the 'reference' layout's absolute world pose in float64.

Evaluation (`make_eval_iterator`): every frame once (unsharded unless shards are given:
under multi-host, process 0 evaluates everything), scenes in time order, dealt to `B`
lanes (`clips.evaluation_lanes`), yielding frame batches `[B, ...]` with `valid [B]`,
`gt_count [B]` and `gt_truncated [B]` (always 0: evaluation pads to the largest count);
it keeps the sources' float64 `bev2global` / `ego_translation` (and the 'reference'
can_bus) and `sample_token` (host keys, see `split_host_keys`, which casts to float32).
"""

from __future__ import annotations

from collections.abc import Collection, Iterator, Mapping
from typing import Any

import grain.python as grain
import ml_collections
import numpy as np

from bevjax.constants import PC_RANGE
from bevjax.data import clips as clips_lib
from bevjax.data import transforms as T

GT_INT_KEYS = ("gt_labels", "gt_attrs", "gt_visibility", "gt_num_pts", "gt_instance")
# Padded too where a source has them (Waymo: difficulty level, cameras seeing the box).
OPTIONAL_GT_INT_KEYS = ("gt_difficulty", "gt_num_cams")
HOST_KEYS = ("sample_token", "ego_translation", "log_time_ns")


# ------------------------------------------------------------------ per frame
def augment_settings(data: ml_collections.ConfigDict, rng: np.random.Generator | None) -> dict:
    """The random choices shared by every frame of one clip: scale, crop position, flip."""
    settings = {"scale": 1.0, "flip": False, "crop": (0.0, 0.0)}
    if rng is not None:
        lo, hi = data.get("random_scale", (1.0, 1.0))
        settings["scale"] = float(rng.uniform(lo, hi)) if hi > lo else float(lo)
        settings["crop"] = (float(rng.uniform()), float(rng.uniform()))
        settings["flip"] = bool(rng.uniform() < data.get("flip_prob", 0.0))
    return settings


def prepare_frame(
    frame: dict,
    data: ml_collections.ConfigDict,
    settings: dict,
    rng: np.random.Generator | None = None,
    *,
    photometric: bool = False,
) -> dict:
    """Resize -> random scale -> crop/pad to `data.image_hw` -> flip -> photometric.

    `data.resize_hw` (H, W) is the size every camera is resized to (None: keep);
    `data.image_hw` the padded output size (None: pad to a multiple of 32). Cameras
    larger than `image_hw` after the resize raise: cropping would cut off the image's
    bottom and right. Only the random scale (an augmentation) crops.
    """
    if data.get("resize_hw"):
        frame = T.resize(frame, tuple(data.resize_hw))
    if data.get("image_hw"):
        _check_fits(frame, tuple(data.image_hw), resized=bool(data.get("resize_hw")))
    if settings["scale"] != 1.0:
        frame = T.rescale(frame, settings["scale"])
    if data.get("image_hw"):
        hw = tuple(data.image_hw)
        h, w = frame["images"].shape[1:3]
        # Images larger than the output are cropped at the clip's random position.
        fy, fx = settings.get("crop", (0.0, 0.0))
        top = int(round(fy * max(h - hw[0], 0)))
        left = int(round(fx * max(w - hw[1], 0)))
        frame = T.crop(frame, top, left, hw)
    else:
        frame = T.pad_to_multiple(frame, 32)
    if settings["flip"]:
        frame = T.flip_rig(frame)
    if photometric and rng is not None:
        frame = T.photometric_distortion(frame, rng)
    return frame


def _check_fits(frame: dict, image_hw: tuple[int, int], *, resized: bool) -> None:
    """Raise unless the frame's cameras `[N, H, W, 3]` fit in `image_hw` (padding only)."""
    h, w = frame["images"].shape[1:3]
    if h <= image_hw[0] and w <= image_hw[1]:
        return
    where = f"frame {frame.get('sample_token', '(no sample_token)')}"
    if "log_time_ns" in frame:
        where += f" (log time {int(frame['log_time_ns'])} ns)"
    size = f"{h}x{w}" + (" after config.data.resize_hw" if resized else "")
    raise ValueError(
        f"{where}: the camera images are {size}, larger than config.data.image_hw="
        f"{tuple(image_hw)}, so padding to it would crop them: set config.data.resize_hw "
        "to a size within image_hw"
    )


def filter_and_pad_gt(
    frame: dict, max_gt: int, *, keep_empty: bool, pc_range=PC_RANGE, nan_velocity=0.0
) -> dict:
    """GT inside the (x, y) range (and with points unless `keep_empty`), padded to `max_gt`.

    Beyond `max_gt` the boxes nearest the BEV origin (x, y) are kept, in their order;
    `gt_count` is the number kept, `gt_truncated` the number dropped for `max_gt` (boxes
    outside the range or without points are not counted).
    """
    boxes = np.asarray(frame["gt_boxes"], np.float32)
    keep = (
        (boxes[:, 0] >= pc_range[0])
        & (boxes[:, 0] <= pc_range[3])
        & (boxes[:, 1] >= pc_range[1])
        & (boxes[:, 1] <= pc_range[4])
    )
    if not keep_empty and "gt_num_pts" in frame:
        keep &= np.asarray(frame["gt_num_pts"]) > 0
    idx = np.flatnonzero(keep)
    truncated = max(len(idx) - max_gt, 0)
    if truncated:
        distance = np.hypot(boxes[idx, 0], boxes[idx, 1])
        idx = np.sort(idx[np.argsort(distance, kind="stable")[:max_gt]])
    out = dict(frame)
    kept = boxes[idx].copy()
    if nan_velocity is not None:
        kept[:, 7:9] = np.where(np.isnan(kept[:, 7:9]), nan_velocity, kept[:, 7:9])
    padded = np.zeros((max_gt, 9), np.float32)
    padded[: len(idx)] = kept
    out["gt_boxes"] = padded
    for key in GT_INT_KEYS + tuple(k for k in OPTIONAL_GT_INT_KEYS if k in frame):
        values = np.full(max_gt, -1, np.int32)
        if key in frame:
            values[: len(idx)] = np.asarray(frame[key])[idx]
        out[key] = values
    out["gt_count"] = np.int32(len(idx))
    out["gt_truncated"] = np.int32(truncated)
    return out


def device_arrays(arrays: Mapping[str, Any], skip: Collection[str] = ()) -> dict[str, np.ndarray]:
    """The numeric values of `arrays` in device dtypes: floats -> float32, uint8 and bool
    as they are (images, masks), other integers -> int32. Strings and other non-numeric
    values, and the keys in `skip`, are left out (they stay on the host)."""
    out = {}
    for key, value in arrays.items():
        if key in skip:
            continue
        value = np.asarray(value)
        if value.dtype.kind == "f":
            value = value.astype(np.float32)
        elif value.dtype == np.uint8 or value.dtype == np.bool_:  # images, masks
            pass
        elif value.dtype.kind in "iu":
            value = value.astype(np.int32)
        else:
            continue  # strings
        out[key] = value
    return out


# ------------------------------------------------------------------ grain parts
class _FrameIndices:
    """A grain data source of frame indices 0..n-1 (the records of the sampler)."""

    def __init__(self, n: int):
        self._n = n

    def __len__(self) -> int:
        return self._n

    def __getitem__(self, index: int) -> int:
        return int(index)

    def __repr__(self) -> str:
        # grain checks a restored iterator state against repr(data_source).
        return f"_FrameIndices(n={self._n})"


class ClipTransform(grain.RandomMapTransform):
    """Frame index -> training clip `[T, ...]` (runs in grain worker processes).

    `data.clip_sampling` ('bevjax' | 'reference', see `clips`) picks the history; `window`
    is used by 'bevjax' only.
    """

    def __init__(
        self, source, data: ml_collections.ConfigDict, length: int, window: int, pc_range=PC_RANGE
    ):
        self.source = source
        self.pc_range = tuple(pc_range)  # GT kept inside the model's (x, y) range
        self.data = ml_collections.ConfigDict(data.to_dict())  # picklable snapshot
        self.length = length
        self.window = window
        self.sampling = data.get("clip_sampling", "bevjax")
        if self.sampling not in clips_lib.CLIP_SAMPLINGS:
            raise ValueError(
                f"config.data.clip_sampling must be one of {clips_lib.CLIP_SAMPLINGS}, "
                f"got {self.sampling!r}"
            )
        self.starts = clips_lib.scene_starts(source.scene_ids)

    def random_map(self, index: int, rng: np.random.Generator) -> dict:
        if self.sampling == "reference":
            frames, valid = clips_lib.reference_training_clip(index, self.starts, rng, self.length)
        else:
            frames, valid = clips_lib.training_clip(
                index, self.starts, rng, self.length, self.window
            )
        settings = augment_settings(self.data, rng)
        out = []
        for f, ok in zip(frames, valid, strict=True):
            frame = prepare_frame(
                self.source[int(f)],
                self.data,
                settings,
                rng,
                photometric=bool(self.data.get("photometric", False)),
            )
            frame = filter_and_pad_gt(
                frame,
                int(self.data.max_gt),
                keep_empty=not self.data.get("filter_empty_gt", True),
                pc_range=self.pc_range,
            )
            frame = device_arrays(frame, skip=HOST_KEYS)
            frame["valid"] = np.bool_(ok)
            frame["frame_index"] = np.int32(f)
            if not ok:
                frame["scene_id"] = np.int32(-1)
            out.append(frame)
        return {k: np.stack([fr[k] for fr in out]) for k in out[-1]}


class ProcessSliceSampler:
    """The training order of process `shard_index` of `shard_count`: local position i is
    position (i // B) * B * shard_count + shard_index * B + i % B of the one-process order
    (`grain.IndexSampler`, shuffled by `seed`), B the per-process batch. Records keep the
    global position's random generator, so augmentation follows the record's place in
    the global order, not the process that reads it.

    Only for shard_count > 1: one process keeps the plain IndexSampler, whose repr and
    positions its existing checkpoints store.
    """

    def __init__(self, num_records: int, seed: int, shard_index: int, shard_count: int, batch: int):
        self._order = grain.IndexSampler(
            num_records=num_records,
            shard_options=grain.NoSharding(),
            shuffle=True,
            num_epochs=None,
            seed=seed,
        )
        self.num_records, self.seed = num_records, seed
        self.shard_index, self.shard_count, self.batch = shard_index, shard_count, batch

    def __len__(self) -> int:
        return len(self._order)

    def global_position(self, index: int) -> int:
        step, offset = divmod(int(index), self.batch)
        return (step * self.shard_count + self.shard_index) * self.batch + offset

    def __getitem__(self, index: int):
        record = self._order[self.global_position(index)]
        return type(record)(index=int(index), record_key=record.record_key, rng=record.rng)

    def __repr__(self) -> str:  # grain checks it against a restored iterator state
        return (
            f"ProcessSliceSampler(num_records={self.num_records}, seed={self.seed}, "
            f"shard_index={self.shard_index}, shard_count={self.shard_count}, "
            f"batch={self.batch})"
        )


def _shards(shard_index: int | None, shard_count: int | None) -> tuple[int, int]:
    if shard_index is None or shard_count is None:
        import jax  # main process only

        shard_index = jax.process_index() if shard_index is None else shard_index
        shard_count = jax.process_count() if shard_count is None else shard_count
    if not 0 <= shard_index < shard_count:
        raise ValueError(f"shard_index must be in [0, {shard_count}), got {shard_index}")
    return int(shard_index), int(shard_count)


def _check_flip(config: ml_collections.ConfigDict, source) -> None:
    """Refuse the random flip with the 'reference' CAN-bus layout.

    `transforms.flip_rig` mirrors the BEV frame and the relative CAN-bus motion with it.
    The reference layout holds the absolute world pose (translation, quaternion, patch
    angle) that the official model reads as is; a flipped frame would need a mirrored
    world pose the official pipeline (which never flips) has no definition of, so the
    flip is refused rather than invented.
    """
    layouts = {
        getattr(source, "can_bus_layout", "relative"),
        config.get("model", ml_collections.ConfigDict()).get("can_bus_mode", "relative"),
    }
    flip_prob = float(config.data.get("flip_prob", 0.0))
    if "reference" in layouts and flip_prob > 0:
        raise ValueError(
            f"config.data.flip_prob={flip_prob} with the 'reference' CAN-bus layout "
            "(config.model.can_bus_mode='reference'): flipping mirrors the BEV frame, "
            "not the absolute world pose the reference layout carries (the official "
            "pipeline has no flip); set config.data.flip_prob=0"
        )


def make_train_loader(
    config: ml_collections.ConfigDict,
    source,
    *,
    seed: int,
    shard_index: int | None = None,
    shard_count: int | None = None,
    worker_count: int | None = None,
) -> grain.DataLoader:
    """The training DataLoader over `source` (any random-access frame source).

    Shards default to (jax.process_index(), jax.process_count()). The per-host batch is
    `config.train.batch_size // shard_count`, this shard's slice of each global batch
    (`ProcessSliceSampler`). `iter(loader)` yields batches forever.
    """
    shard_index, shard_count = _shards(shard_index, shard_count)
    _check_flip(config, source)
    global_batch = int(config.train.batch_size)
    if global_batch % shard_count:
        raise ValueError(
            f"config.train.batch_size={global_batch} is not divisible by shard_count={shard_count}"
        )
    if len(source) == 0:
        raise ValueError("the frame source is empty")
    data = config.data
    local_batch = global_batch // shard_count
    if shard_count == 1:  # as before multi-host support: existing checkpoints stay valid
        sampler = grain.IndexSampler(
            num_records=len(source),
            shard_options=grain.ShardOptions(shard_index=0, shard_count=1, drop_remainder=True),
            shuffle=True,
            num_epochs=None,
            seed=int(seed) % 2**32,
        )
    else:
        sampler = ProcessSliceSampler(
            len(source), int(seed) % 2**32, shard_index, shard_count, local_batch
        )
    operations = [
        ClipTransform(
            source,
            data,
            int(config.train.clip_length),
            int(data.clip_window),
            pc_range=config.get("model", {}).get("pc_range", PC_RANGE),
        ),
        grain.Batch(batch_size=local_batch, drop_remainder=True),
    ]
    workers = int(data.get("num_workers", 0)) if worker_count is None else worker_count
    if workers > 0:
        from absl import flags

        # grain's worker processes read absl flags; outside absl.app (tests, notebooks)
        # nobody has parsed them, and the defaults are what we want.
        if not flags.FLAGS.is_parsed():
            flags.FLAGS.mark_as_parsed()
    return grain.DataLoader(
        data_source=_FrameIndices(len(source)),
        sampler=sampler,
        operations=operations,
        # The sampler already gives this process's records: grain must not shard again.
        shard_options=grain.ShardOptions(shard_index=0, shard_count=1, drop_remainder=True),
        worker_count=workers,
        worker_buffer_size=int(data.get("worker_buffer_size", 2)),
        # grain's defaults (16 threads, 500 records ahead) suit tiny records; a record here
        # is a decoded clip of six-camera frames, so keep a few in flight per process.
        read_options=grain.ReadOptions(
            num_threads=int(data.get("read_threads", 2)),
            prefetch_buffer_size=int(data.get("prefetch_buffer_size", 4)),
        ),
    )


def make_eval_iterator(
    config: ml_collections.ConfigDict,
    source,
    *,
    batch_size: int | None = None,
    shard_index: int | None = None,
    shard_count: int | None = None,
) -> Iterator[dict]:
    """Frame batches `[B, ...]` in streaming order: every frame of this shard once.

    Unsharded (every frame) unless `shard_index` and `shard_count` are given: evaluation
    gathers no results across processes, so under multi-host process 0 evaluates all.
    Scenes are split over shards (round robin by scene), then dealt to B lanes; a lane's
    padding steps repeat its last frame with `valid False` (and scene_id -1). No random
    augmentation; resize and pad as in training. GT is padded (not filtered: evaluation
    applies its own filters) to `config.data.max_gt_eval` (default: the most in a frame).
    """
    if shard_index is None and shard_count is None:
        shard_index, shard_count = 0, 1
    shard_index, shard_count = _shards(shard_index, shard_count)
    batch = int(batch_size or config.get("eval", {}).get("batch_size", 1) or 1)
    scene_ids = np.asarray(source.scene_ids)
    unique = list(dict.fromkeys(scene_ids.tolist()))
    mine = set(unique[shard_index::shard_count])
    frame_ids = np.flatnonzero(np.isin(scene_ids, list(mine)))
    lanes = clips_lib.evaluation_lanes(scene_ids[frame_ids], batch)
    data = config.data
    max_gt = data.get("max_gt_eval") or 0

    def frames() -> Iterator[dict]:
        for step in range(lanes.shape[1]):
            rows, last_real = [], {}
            for lane in range(batch):
                k = lanes[lane, step]
                valid = k >= 0
                if not valid:
                    real = lanes[lane, :step][lanes[lane, :step] >= 0]
                    k = real[-1] if len(real) else lanes[lanes >= 0][0]
                f = int(frame_ids[k])
                if f not in last_real:
                    frame = prepare_frame(source[f], data, {"scale": 1.0, "flip": False})
                    last_real[f] = frame
                frame = dict(last_real[f])
                frame["valid"] = np.bool_(valid)
                frame["frame_index"] = np.int32(f)
                if not valid:
                    frame["scene_id"] = np.int32(-1)
                rows.append(frame)
            cap = max(max_gt, max(len(r["gt_boxes"]) for r in rows), 1)
            rows = [
                filter_and_pad_gt(
                    r,
                    cap,
                    keep_empty=True,
                    pc_range=(-np.inf,) * 3 + (np.inf,) * 3,
                    nan_velocity=None,
                )
                for r in rows
            ]
            out = {}
            for key in rows[0]:
                values = [r[key] for r in rows]
                out[key] = np.asarray(values) if isinstance(values[0], str) else np.stack(values)
            yield out

    return frames()


def split_host_keys(batch: dict) -> tuple[dict, dict]:
    """(device batch: numeric keys in float32 / int32 / bool, host batch: the rest)."""
    host = {k: v for k, v in batch.items() if k in HOST_KEYS}
    return device_arrays(batch, skip=HOST_KEYS), host
