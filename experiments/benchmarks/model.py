"""BEV encoder latency for the paper's model-scale configurations (paper Tab. latency).

  python -m experiments.benchmarks.model                          # 1/4-scale images, CPU
  python -m experiments.benchmarks.model --model_image_scale=1.0 --model_reps=5   # GPU

Times the jitted forward of the BEV encoder alone (BEVFormer column of the table: TSA + SCA
layers, no backbone, no head) on random FPN features of the base model's image pyramid
(strides 8, 16, 32, 64 of the padded image; single-scale configurations keep stride 32
only), with the nuScenes-like camera rig and a valid history. Rows (MS = multi-scale):
  default  MS 200x200 6 layers | A  single-scale 200x200 6 | B  MS 100x100 6 |
  C  MS 200x200 1              | D  single-scale 100x100 1
plus `default_dense` (sca_capacity 0: every query on every camera, masked; any row can
take the suffix), the comparison behind the compacted spatial cross-attention. Each row
reports the fastest of --model_reps runs after one compile, and its ratio to the default
row beside the paper's V100 latencies (130 / 87 / 53 / 25 / 7 ms).
"""

import math
import time

import jax
import jax.numpy as jnp
import numpy as np
from absl import app, flags

from bevjax import poses
from bevjax.config import get_config
from bevjax.model import BEVFormer, build_model

# name: (multi-scale, BEV side, encoder layers, paper latency ms)
PAPER_CONFIGS = {
    "default": (True, 200, 6, 130.0),
    "A": (False, 200, 6, 87.0),
    "B": (True, 100, 6, 53.0),
    "C": (True, 200, 1, 25.0),
    "D": (False, 100, 1, 7.0),
}

flags.DEFINE_list(
    "model_configs",
    list(PAPER_CONFIGS) + ["default_dense"],
    "Rows: default, A, B, C, D; NAME_dense is NAME with the dense masked SCA.",
)
flags.DEFINE_float("model_image_scale", 0.25, "Image size as a fraction of 1600x900.")
flags.DEFINE_integer("model_reps", 1, "Timed runs per row (fastest reported).")
flags.DEFINE_enum("model_dtype", "float32", ["float32", "bfloat16"], "Compute dtype.")


def _row_config(name: str, image_hw: tuple[int, int]):
    config = get_config("base")
    m = config.model
    dense = name.endswith("_dense")
    multi_scale, side, layers, _ = PAPER_CONFIGS[name.removesuffix("_dense")]
    m.bev_hw = (side, side)
    m.num_encoder_layers = layers
    m.fpn_levels = 4 if multi_scale else 1
    m.image_hw = image_hw
    m.dtype = flags.FLAGS.model_dtype
    m.sca_capacity = 0 if dense else side * side // 2
    return config


def _inputs(config, rng):
    m = config.model
    height, width = m.image_hw
    # base pyramid strides 8/16/32 + the extra stride-64 level; single scale is C5 only.
    strides = (8, 16, 32, 64) if m.fpn_levels == 4 else (32,)
    features = [
        jnp.asarray(
            rng.normal(
                size=(1, m.num_cams, math.ceil(height / s), math.ceil(width / s), m.embed_dims)
            ),
            jnp.float32,
        )
        for s in strides
    ]
    rig = poses.nuscenes_like_rig(width / 1600)
    lidar2img = jnp.asarray(rig["ego2img"][None], jnp.float32)
    num_query = m.bev_hw[0] * m.bev_hw[1]
    history = jnp.asarray(rng.normal(size=(1, num_query, m.embed_dims)), jnp.float32)
    return features, lidar2img, jnp.zeros((1, 18), jnp.float32), history, jnp.ones((1,), bool)


def encoder_latency(config, reps: int, rng: np.random.Generator) -> dict[str, float]:
    """The jitted BEV encoder of `config` (TSA + SCA layers, valid history) on random FPN
    features: {'ms' fastest of `reps` runs after the compiling one, 'compile_s',
    'overflow' SCA hit queries beyond capacity}."""
    model: BEVFormer = build_model(config)
    inputs = _inputs(config, rng)
    variables = jax.jit(lambda key, *a: model.init(key, *a, method=BEVFormer.encode_bev))(
        jax.random.key(0), *inputs
    )

    @jax.jit
    def forward(variables, *a):
        return model.apply(variables, *a, method=BEVFormer.encode_bev)

    start = time.perf_counter()
    bev, diagnostics = forward(variables, *inputs)
    jax.block_until_ready(bev)
    compile_s = time.perf_counter() - start
    times = []
    for _ in range(max(reps, 1)):
        start = time.perf_counter()
        jax.block_until_ready(forward(variables, *inputs)[0])
        times.append(time.perf_counter() - start)
    return {
        "ms": 1e3 * min(times),
        "compile_s": compile_s,
        "overflow": int(diagnostics["sca_overflow"][0]),
    }


def main():
    flags_ = flags.FLAGS
    scale = flags_.model_image_scale
    rig_hw = poses.nuscenes_like_rig(scale)["image_hw"]
    image_hw = tuple(int(math.ceil(s / 32) * 32) for s in rig_hw)  # padded to 32
    print(
        f"device: {jax.devices()[0].device_kind} x{jax.device_count()}, "
        f"images {image_hw[0]}x{image_hw[1]} (scale {scale}), dtype {flags_.model_dtype}, "
        f"reps {flags_.model_reps}"
    )
    rows = []
    rng = np.random.default_rng(0)
    for name in flags_.model_configs:
        config = _row_config(name, image_hw)
        result = encoder_latency(config, flags_.model_reps, rng)
        rows.append((name, config, result["ms"] / 1e3, result["compile_s"], result["overflow"]))
        print(
            f"  {name}: {result['ms']:.0f} ms (first call {result['compile_s']:.1f} s)", flush=True
        )

    default_ms = next((r[2] * 1e3 for r in rows if r[0] == "default"), None)
    print()
    print(
        "| config | MS | BEV | layers | SCA capacity | latency (ms) | ratio | paper (ms) | "
        "paper ratio | overflow |"
    )
    print("|---|---|---|---|---|---|---|---|---|---|")
    for name, config, seconds, _, overflow in rows:
        m = config.model
        paper = PAPER_CONFIGS[name.removesuffix("_dense")][3]
        ms = seconds * 1e3
        ratio = f"{ms / default_ms:.2f}" if default_ms else "-"
        label = name.replace("_dense", ", dense SCA")
        print(
            f"| {label} | {'yes' if m.fpn_levels > 1 else 'no'} | {m.bev_hw[0]}x{m.bev_hw[1]} | "
            f"{m.num_encoder_layers} | {m.sca_capacity or 'dense'} | {ms:.0f} | {ratio} | "
            f"{paper:.0f} | {paper / 130.0:.2f} | {overflow} |"
        )


if __name__ == "__main__":
    app.run(lambda argv: main())
