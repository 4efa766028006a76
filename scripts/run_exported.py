r"""Run an exported bevjax predict with jax and numpy only (no bevjax, no Flax).

  python scripts/run_exported.py --artifact runs/demo/exported              # synthetic clip
  python scripts/run_exported.py --artifact DIR --frames clip.npz --save detections.npz

The artifact is the directory `scripts/export_predict.py` writes. Its predict.json names
every input: the frame keys [B, ...] with their dtypes, the history state's fields and
the detection outputs. One call is

    detections, state = exported.call(params, state, frame)

with params the flat dict of params.npz and state starting from initial_state.npz; the
state returned goes into the next frame's call (the history; reset it by passing the
initial state again, or let the model reset itself on a new scene_id).

--frames is an .npz of arrays [T, B, ...] named by the frame keys; without it a
synthetic clip (random pixels, a six-camera pinhole rig around an ego car driving
forward) is made here. Each frame's detections above --score_threshold are printed;
--save writes every frame's detections as DETECTION_KEY [T, B, ...] to an .npz.
"""

from __future__ import annotations

import argparse
import json
import os
import time

import jax
import numpy as np


def load_artifact(directory: str):
    """-> (exported, manifest, params {name: device array}, initial state {field: array})."""
    manifest_path = os.path.join(directory, "predict.json")
    if not os.path.exists(manifest_path):
        raise FileNotFoundError(f"{directory}: no predict.json (not an exported predict)")
    with open(manifest_path) as f:
        manifest = json.load(f)
    if manifest.get("format") != "bevjax-exported-predict/1":
        raise ValueError(f"{manifest_path}: format {manifest.get('format')!r} is not supported")
    with open(os.path.join(directory, manifest["artifact"]), "rb") as f:
        exported = jax.export.deserialize(bytearray(f.read()))
    with np.load(os.path.join(directory, manifest["params_file"])) as data:
        # On the device once: numpy arguments would be copied to it again on every call.
        params = jax.device_put({name: data[name] for name in data.files})
    with np.load(os.path.join(directory, manifest["initial_state_file"])) as data:
        state = {name: data[name] for name in data.files}
    return exported, manifest, params, state


def check_frame(frame: dict[str, np.ndarray], manifest: dict) -> dict[str, np.ndarray]:
    """The frame's keys in the artifact's shapes and dtypes (a wrong one raises, naming it)."""
    out = {}
    for key, spec in manifest["frame"].items():
        if key not in frame:
            raise KeyError(f"frame lacks {key!r}; the artifact reads {list(manifest['frame'])}")
        value = np.asarray(frame[key])
        if list(value.shape) != spec["shape"]:
            raise ValueError(f"frame[{key!r}] must be {spec['shape']}, got {list(value.shape)}")
        if value.dtype.kind != np.dtype(spec["dtype"]).kind:
            raise ValueError(f"frame[{key!r}] must be {spec['dtype']}, got {value.dtype}")
        out[key] = value.astype(spec["dtype"])
    return out


def _pinhole_rig(image_hw: tuple[int, int], num_cams: int) -> np.ndarray:
    """lidar2img [N, 4, 4]: cameras 1.5 m up, looking out at yaw 360 k / N degrees, 70 deg
    horizontal field of view; ego frame x forward, y left, z up; camera x right, y down."""
    height, width = image_hw
    focal = 0.5 * width / np.tan(np.radians(35.0))
    intrinsics = np.array([[focal, 0, width / 2, 0], [0, focal, height / 2, 0], [0, 0, 1, 0]])
    intrinsics = np.vstack([intrinsics, [0, 0, 0, 1]])
    rig = []
    for k in range(num_cams):
        yaw = 2 * np.pi * k / num_cams
        forward = np.array([np.cos(yaw), np.sin(yaw), 0.0])
        right = np.array([np.sin(yaw), -np.cos(yaw), 0.0])
        down = np.array([0.0, 0.0, -1.0])
        rotation = np.stack([right, down, forward])  # rows: camera axes in the ego frame
        extrinsics = np.eye(4)
        extrinsics[:3, :3] = rotation
        extrinsics[:3, 3] = -rotation @ np.array([0.0, 0.0, 1.5])
        rig.append(intrinsics @ extrinsics)
    return np.stack(rig).astype(np.float32)


def synthetic_clip(manifest: dict, num_frames: int, seed: int = 0) -> list[dict]:
    """`num_frames` frames in the artifact's layout: random pixels, the pinhole rig, the ego
    driving 5 m/s forward at 2 Hz, one scene."""
    rng = np.random.default_rng(seed)
    spec = manifest["frame"]
    batch = manifest["batch_size"]
    rig = _pinhole_rig(tuple(manifest["model"]["image_hw"]), manifest["model"]["num_cams"])
    frames = []
    for t in range(num_frames):
        bev2global = np.tile(np.eye(4, dtype=np.float32), (batch, 1, 1))
        bev2global[:, 0, 3] = 2.5 * t
        can_bus = np.zeros((batch, 18), np.float32)
        can_bus[:, 0] = 2.5 * t  # translation
        can_bus[:, 13] = 5.0  # forward speed
        frame = {
            "images": rng.integers(0, 256, spec["images"]["shape"], dtype=np.uint8),
            "lidar2img": np.broadcast_to(rig, spec["lidar2img"]["shape"]),
            "bev2global": bev2global,
            "can_bus": can_bus,
            "timestamp": np.full((batch,), 0.5 * t, np.float32),
            "scene_id": np.zeros((batch,), np.int32),
        }
        frames.append(check_frame(frame, manifest))
    return frames


def frames_from_npz(path: str, manifest: dict) -> list[dict]:
    """An .npz of FRAME_KEY [T, B, ...] -> T frames (checked against the artifact)."""
    with np.load(path) as data:
        arrays = {name: data[name] for name in data.files}
    lengths = {key: len(value) for key, value in arrays.items() if key in manifest["frame"]}
    if len(set(lengths.values())) != 1:
        raise ValueError(f"{path}: the frame keys have different clip lengths {lengths}")
    num_frames = next(iter(lengths.values()))
    return [check_frame({k: v[t] for k, v in arrays.items()}, manifest) for t in range(num_frames)]


def run_clip(exported, params: dict, state: dict, frames: list[dict]):
    """Every frame through the artifact, the state carried -> (detections per frame as numpy
    dicts, seconds per call)."""
    results, seconds = [], []
    for frame in frames:
        start = time.perf_counter()
        detections, state = exported.call(params, state, frame)
        detections = jax.tree.map(np.asarray, detections)
        seconds.append(time.perf_counter() - start)
        results.append(detections)
    return results, seconds


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("--artifact", required=True, help="Directory from export_predict.")
    parser.add_argument("--frames", help="Clip .npz of FRAME_KEY [T, B, ...] (default synthetic).")
    parser.add_argument("--num_frames", type=int, default=3, help="Synthetic clip length.")
    parser.add_argument("--score_threshold", type=float, default=0.2)
    parser.add_argument("--save", help="Write the detections [T, B, ...] to this .npz.")
    args = parser.parse_args()

    exported, manifest, params, state = load_artifact(args.artifact)
    if args.frames:
        frames = frames_from_npz(args.frames, manifest)
    else:
        frames = synthetic_clip(manifest, args.num_frames)
    results, seconds = run_clip(exported, params, state, frames)
    names = manifest["model"]["class_names"]
    for t, (detections, sec) in enumerate(zip(results, seconds, strict=True)):
        keep = detections["valid"] & (detections["scores"] >= args.score_threshold)
        note = ", compiling" if t == 0 else ""
        count = int(keep.sum())
        print(f"frame {t}: {count} detections >= {args.score_threshold} ({sec:.3f} s{note})")
        for b, k in zip(*np.nonzero(keep), strict=True):
            x, y, z = detections["boxes"][b, k, :3]
            label = names[int(detections["labels"][b, k])]
            score = detections["scores"][b, k]
            print(f"  [{b}] {label:<20} {score:.2f} at ({x:.1f}, {y:.1f}, {z:.1f})")
    if args.save:
        stacked = {k: np.stack([r[k] for r in results]) for k in results[0]}
        np.savez(args.save, **stacked)
        print(f"detections of {len(results)} frames -> {args.save}")


if __name__ == "__main__":
    main()
