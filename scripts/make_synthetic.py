"""Generate the synthetic multi-camera world (nuScenes tables + JPEGs and/or MCAP).

  python -m scripts.make_synthetic --root=/tmp/bevjax_synthetic --scenes=10 \
      --samples_per_scene=40 --scale=0.25 --seed=0 --formats=nuscenes,mcap

Layout under --root: v1.0-synthetic/*.json, samples/CAM_*/*.jpg, mcap/scene-NNNN.mcap,
splits.json. Read it back with `bevjax.data.nuscenes.NuScenesSource(root,
'v1.0-synthetic', split)` or `bevjax.data.mcap_io.McapSource(root + '/mcap')`.
"""

from __future__ import annotations

from absl import app, flags
from tqdm import tqdm

from bevjax.data import generate_synthetic

flags.DEFINE_string("root", None, "Output directory.", required=True)
flags.DEFINE_integer("scenes", 10, "Number of scenes.")
flags.DEFINE_integer("samples_per_scene", 40, "Keyframes (2 Hz) per scene.")
flags.DEFINE_float("scale", 0.25, "Image scale of nuScenes' 1600x900 (0.25 -> 400x225).")
flags.DEFINE_integer("seed", 0, "World seed (same seed, same data).")
flags.DEFINE_list("formats", ["nuscenes", "mcap"], "Any of nuscenes, mcap.")
flags.DEFINE_integer("workers", None, "Rendering processes (default: min(scenes, CPUs)).")
FLAGS = flags.FLAGS


def main(argv) -> None:
    del argv
    bar = tqdm(total=FLAGS.scenes, unit="scene", desc="rendering")

    def progress(done: int, total: int) -> None:
        bar.update(done - bar.n)

    summary = generate_synthetic(
        FLAGS.root,
        FLAGS.scenes,
        FLAGS.samples_per_scene,
        FLAGS.scale,
        FLAGS.seed,
        tuple(FLAGS.formats),
        workers=FLAGS.workers,
        progress=progress,
    )
    bar.close()
    print(
        f"wrote {summary['scenes']} scenes, {summary['samples']} keyframes, "
        f"{summary['images']} images "
        f"to {summary['root']} in {summary['seconds']:.1f} s "
        f"(train {len(summary['split']['train'])} / val {len(summary['split']['val'])} scenes)"
    )


if __name__ == "__main__":
    app.run(main)
