"""Clip sampling (SPEC 5): which frames make a training clip or an evaluation stream.

A source's frames are grouped by scene and in time order (`scene_ids [F]`). Two ways to
draw a training clip (`CLIP_SAMPLINGS`, `config.data.clip_sampling`), both returning frame
indices `[T]` (the last one the current frame) and `valid [T]`; the loader gives invalid
frames `scene_id -1`, so the model's state resets at the first valid one. In both, the
valid frames are the last ones, of one scene, in time order (non-decreasing indices).

- `training_clip` ('bevjax'): never crosses a scene boundary: the current frame t plus
  `length - 1` frames drawn at random (without replacement) from the previous `window`
  keyframes of the same scene, in time order (SPEC 5: length 4 = t + 3 of the previous
  4). Near a scene start, where fewer than `length - 1` earlier frames exist, the clip is
  front-padded: padding slots repeat the clip's earliest frame and are marked invalid
  (`valid False`); the loader gives them `scene_id -1`, so a model that resets its state
  on a scene change starts afresh at the first real frame.
- `reference_training_clip` ('reference'): the official
  `CustomNuScenesDataset.prepare_train_data`: the T raw indices before t less one
  dropped at random, in order, then t; each index clamped to >= 0, so near the
  dataset start an index repeats (valid: real frames of the same scene, as the official
  queue keeps them with its history on). Indices of another scene stay in the clip,
  invalid, as the official `union2one` resets the history where the scene changes.
- `evaluation_lanes`: every frame exactly once, each scene in time order, scenes dealt to
  `num_lanes` parallel streams (batch rows) so a streaming model keeps its state per row.
"""

from __future__ import annotations

import numpy as np

CLIP_SAMPLINGS = ("bevjax", "reference")


def scene_starts(scene_ids: np.ndarray) -> np.ndarray:
    """For every frame, the index of the first frame of its scene `[F]`."""
    scene_ids = np.asarray(scene_ids)
    starts = np.zeros(len(scene_ids), np.int64)
    for f in range(1, len(scene_ids)):
        starts[f] = starts[f - 1] if scene_ids[f] == scene_ids[f - 1] else f
    return starts


def training_clip(
    index: int,
    scene_starts_: np.ndarray,
    rng: np.random.Generator,
    length: int = 4,
    window: int = 4,
) -> tuple[np.ndarray, np.ndarray]:
    """Frame indices `[length]` of the training clip ending at `index`, and `valid [length]`.

    Args:
      index: the current (trained) frame.
      scene_starts_: `scene_starts(scene_ids)`.
      rng: the random generator of this example (the history choice).
      length: frames per clip, the last one being `index`.
      window: history frames are drawn from the previous `window` keyframes.
    """
    if length < 1 or window < length - 1:
        raise ValueError(f"need length >= 1 and window >= length - 1, got {length}, {window}")
    first = max(int(scene_starts_[index]), index - window)
    candidates = np.arange(first, index)
    need = length - 1
    if len(candidates) > need:
        history = np.sort(rng.choice(candidates, size=need, replace=False))
    else:
        history = candidates
    frames = np.concatenate([history, [index]]).astype(np.int64)
    pad = length - len(frames)
    valid = np.concatenate([np.zeros(pad, bool), np.ones(len(frames), bool)])
    frames = np.concatenate([np.full(pad, frames[0], np.int64), frames])
    return frames, valid


def reference_training_clip(
    index: int, scene_starts_: np.ndarray, rng: np.random.Generator, length: int = 4
) -> tuple[np.ndarray, np.ndarray]:
    """Frame indices `[length]` and `valid [length]` as the official queue sampling.

    The official queue length is the clip length T (tiny 3, base 4): the raw indices
    index - T .. index - 1 are shuffled, the first is dropped, the rest sorted, `index`
    appended, every index clamped to >= 0. `valid` is False on frames of another scene
    than `index`'s (a prefix; repeats from the clamp are valid). There is no window: the
    history always comes from the previous T raw indices.

    Args:
      index: the current (trained) frame.
      scene_starts_: `scene_starts(scene_ids)`.
      rng: the random generator of this example (the shuffle).
      length: T, frames per clip, the last one being `index`.
    """
    if length < 1:
        raise ValueError(f"need length >= 1, got {length}")
    queue = rng.permutation(np.arange(index - length, index, dtype=np.int64))
    frames = np.maximum(np.concatenate([np.sort(queue[1:]), [index]]), 0).astype(np.int64)
    valid = np.asarray(scene_starts_)[frames] == scene_starts_[index]
    return frames, valid


def evaluation_lanes(scene_ids: np.ndarray, num_lanes: int) -> np.ndarray:
    """Frames dealt to `num_lanes` streams: `[num_lanes, steps]` indices, -1 = padding.

    Whole scenes go to the lane with the fewest frames so far (longest scenes first, ties
    by scene order), so every lane sees each of its scenes from the first frame in order.
    """
    if num_lanes < 1:
        raise ValueError(f"num_lanes must be >= 1, got {num_lanes}")
    scene_ids = np.asarray(scene_ids)
    starts = np.flatnonzero(np.concatenate([[True], scene_ids[1:] != scene_ids[:-1]]))
    ends = np.concatenate([starts[1:], [len(scene_ids)]])
    scenes = sorted(zip(starts, ends, strict=True), key=lambda se: (-(se[1] - se[0]), se[0]))
    lanes: list[list[int]] = [[] for _ in range(num_lanes)]
    for start, end in scenes:
        lane = min(range(num_lanes), key=lambda k: (len(lanes[k]), k))
        lanes[lane].extend(range(int(start), int(end)))
    steps = max((len(lane) for lane in lanes), default=0)
    out = np.full((num_lanes, steps), -1, np.int64)
    for k, lane in enumerate(lanes):
        out[k, : len(lane)] = lane
    return out
