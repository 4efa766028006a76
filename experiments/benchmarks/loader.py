"""Loader throughput: frames/s through JPEG decode + transforms at the tiny preset's size.

  python -m experiments.benchmarks.loader
  python -m experiments.benchmarks.loader --loader_workers=0,1,2 --loader_batches=20
  python -m experiments.benchmarks.loader --loader_root=/data/nuscenes --loader_source=nuscenes

Without --loader_root a small synthetic set is generated first (in a temporary
directory) with 800x450 images (scale 0.5), the size the tiny preset trains on, so the
decode cost matches nuScenes at tiny scale. A frame is the six cameras of one keyframe.
Rows:
  decode          NuScenesSource[i]: read + decode six JPEGs (one process)
  decode+transform  + resize / pad to config.data.image_hw, photometric distortion
                    (one process; GridMask runs on the device, in the model)
  loader w=K      make_train_loader with K grain worker processes, clips of T frames,
                  batch B (after a warm-up batch that absorbs process start-up)
"""

import os
import tempfile
import time

import numpy as np
from absl import app, flags

from bevjax.config import get_config
from bevjax.data import generate_synthetic, loader, make_source

flags.DEFINE_string("loader_root", None, "Dataset root (default: generate a synthetic one).")
flags.DEFINE_string("loader_source", "synthetic", "config.data.source for --loader_root.")
flags.DEFINE_string("loader_preset", "tiny", "Config preset giving image sizes and augmentation.")
flags.DEFINE_list("loader_workers", ["0", "2"], "grain worker counts to measure.")
flags.DEFINE_integer("loader_batches", 8, "Timed batches per loader row.")
flags.DEFINE_integer("loader_batch_size", 1, "Clips per batch.")
flags.DEFINE_integer("loader_frames", 24, "Frames timed in the single-process rows.")
FLAGS = flags.FLAGS


def _rate(count: int, seconds: float) -> str:
    return f"{count / seconds:8.1f}"


def main() -> None:
    config = get_config(FLAGS.loader_preset)
    tmp = None
    if FLAGS.loader_root is None:
        tmp = tempfile.TemporaryDirectory(prefix="bevjax_loader_bench_")
        root = tmp.name
        t = time.perf_counter()
        generate_synthetic(
            root, num_scenes=2, samples_per_scene=12, scale=0.5, seed=0, formats=("nuscenes",)
        )
        print(f"generated 2 x 12 synthetic keyframes (800x450) in {time.perf_counter() - t:.1f} s")
        config.data.source = "synthetic"
    else:
        root = FLAGS.loader_root
        config.data.source = FLAGS.loader_source
    config.data.root = root
    config.train.batch_size = FLAGS.loader_batch_size
    source = make_source(config, None)
    clip = int(config.train.clip_length)
    h, w = config.data.image_hw
    print(
        f"source: {len(source)} frames, preset {FLAGS.loader_preset}: images -> {h}x{w}, "
        f"clip T={clip}, batch B={FLAGS.loader_batch_size}, cpus={os.cpu_count()}, "
        f"load average {os.getloadavg()[0]:.1f}"
    )
    rows = []
    n = min(FLAGS.loader_frames, len(source))
    source[0]  # warm the file cache
    t = time.perf_counter()
    frames = [source[i % len(source)] for i in range(n)]
    rows.append(("decode", n, time.perf_counter() - t))
    rng = np.random.default_rng(0)
    t = time.perf_counter()
    for frame in frames:
        settings = loader.augment_settings(config.data, rng)
        loader.prepare_frame(
            frame,
            config.data,
            settings,
            rng,
            photometric=bool(config.data.photometric),
        )
    transform_time = time.perf_counter() - t
    rows.append(("decode+transform", n, rows[0][2] + transform_time))
    for workers in [int(x) for x in FLAGS.loader_workers]:
        it = iter(
            loader.make_train_loader(
                config, source, seed=0, shard_index=0, shard_count=1, worker_count=workers
            )
        )
        next(it)  # warm-up: worker start-up
        t = time.perf_counter()
        for _ in range(FLAGS.loader_batches):
            next(it)
        count = FLAGS.loader_batches * FLAGS.loader_batch_size * clip
        rows.append((f"loader w={workers}", count, time.perf_counter() - t))
        del it
    print(f"{'row':<18} {'frames':>7} {'seconds':>8} {'frames/s':>9}")
    for name, count, seconds in rows:
        print(f"{name:<18} {count:>7d} {seconds:8.2f} {_rate(count, seconds)}")
    if tmp is not None:
        tmp.cleanup()


if __name__ == "__main__":
    app.run(lambda argv: main())
