"""Strict settings and shared fixtures for the bevjax test suite.

Eight fake CPU devices are made available before JAX initialises its backends so
that sharding tests (jit + NamedSharding, pmap) run on any machine. Rank promotion
raises, so implicit broadcasting between arrays of different rank is a bug here, and dtype
promotion is strict: mixing two array dtypes (int32 + float32, bfloat16 * float32) needs an
explicit astype. Python scalars still take the array's dtype within its kind (`bf16 * 0.5`
stays bfloat16), but not across kinds (`int32_array * 0.5` raises).
"""

import os

# The suite's time is mostly XLA compilation of small graphs, so LLVM's optimisation of the
# CPU kernels is skipped (no fast-math either way, so the numbers do not change): the
# real-model parity test of test_train_model.py takes 322 s instead of 440 s on 2 cores
# (293 s with the YNNPACK fusions off as well).
# XLA:CPU's YNNPACK fusions are off: in jaxlib 0.10.2 on an AVX2 AMD EPYC, the Lift-Splat
# model's train step segfaults inside YNNPACK's transpose (test_nn_view_transforms.py;
# README, "Known issues"). Subprocesses started by tests inherit these flags.
os.environ["XLA_FLAGS"] = (
    os.environ.get("XLA_FLAGS", "")
    + " --xla_force_host_platform_device_count=8"
    + " --xla_backend_optimization_level=0 --xla_llvm_disable_expensive_passes=true"
    + " --xla_cpu_experimental_ynn_fusion_type="
).strip()
os.environ.setdefault("JAX_PLATFORMS", "cpu")

import jax  # noqa: E402
import mini  # noqa: E402
import ml_collections  # noqa: E402
import numpy as np  # noqa: E402
import pytest  # noqa: E402

jax.config.update("jax_numpy_rank_promotion", "raise")
jax.config.update("jax_numpy_dtype_promotion", "strict")
# Reuse compiled executables between test runs on the same machine (fast local loops).
jax.config.update(
    "jax_compilation_cache_dir",
    os.path.join(os.path.dirname(os.path.dirname(__file__)), ".jax_cache"),
)
jax.config.update("jax_persistent_cache_min_compile_time_secs", 1.0)


@pytest.fixture
def rng() -> np.random.Generator:
    """A fresh, seeded numpy generator per test."""
    return np.random.default_rng(0)


@pytest.fixture
def key() -> jax.Array:
    """A fresh, seeded JAX PRNG key per test."""
    return jax.random.key(0)


@pytest.fixture(scope="module")
def mini_config() -> ml_collections.ConfigDict:
    """`mini.mini_config()` (nano shrunk for model tests), built once per test module.
    Module-scoped parameters and compiled functions are made from it, so do not mutate it:
    build a variant with `mini.mini_config(**model_overrides)`."""
    return mini.mini_config()


@pytest.fixture(scope="session")
def num_fake_devices() -> int:
    n = jax.device_count()
    assert n >= 8, f"tests expect 8 fake CPU devices, found {n}"
    return n


@pytest.fixture(scope="session")
def small_synthetic_dataset(tmp_path_factory) -> str:
    """Two synthetic scenes of three keyframes (scale 0.1), in nuScenes tables and MCAP,
    generated once per session for the data-format tests."""
    from bevjax.data import synthetic

    root = str(tmp_path_factory.mktemp("small_synthetic"))
    synthetic.generate_synthetic(
        root, num_scenes=2, samples_per_scene=3, scale=0.1, seed=4, workers=1
    )
    return root
