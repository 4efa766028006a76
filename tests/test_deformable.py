"""bevjax.ops.deformable against an independent slow reference in plain numpy loops.

The reference follows grid_sample(bilinear, padding_mode='zeros', align_corners=False)
written corner by corner; the op under test packs corners, levels and points into gathers.
The benchmark's other gather layouts (experiments/benchmarks/ops.py) are
held to the same reference, so their timings compare implementations of one function.
"""

import math

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from jax.test_util import check_grads

from bevjax.ops import bilinear_sample, deformable, multi_scale_deformable_attention
from experiments.benchmarks.ops import IMPLS, VARIANTS

SHAPES = ((3, 4), (2, 5))  # two levels, H != W so a row/column mix-up shows
BS, NQ, HEADS, POINTS, DH = 2, 5, 2, 3, 4
TOTAL = sum(h * w for h, w in SHAPES)


# ---------------------------------------------------------------- slow reference


def reference_bilinear(value_hwc: np.ndarray, x: float, y: float) -> np.ndarray:
    """One point of grid_sample, align_corners=False, zeros outside. value [H, W, C]."""
    height, width, channels = value_hwc.shape
    px = x * width - 0.5
    py = y * height - 0.5
    x0 = math.floor(px)
    y0 = math.floor(py)
    fx = px - x0
    fy = py - y0
    out = np.zeros(channels, np.float64)
    for col, row, weight in (
        (x0, y0, (1 - fx) * (1 - fy)),
        (x0 + 1, y0, fx * (1 - fy)),
        (x0, y0 + 1, (1 - fx) * fy),
        (x0 + 1, y0 + 1, fx * fy),
    ):
        if 0 <= col < width and 0 <= row < height:
            out += weight * value_hwc[row, col]
    return out


def reference_msda(value, shapes, locations, weights) -> np.ndarray:
    """Loops over batch, query, head, level and point. Shapes as the op; returns float64."""
    bs, _, heads, dh = value.shape
    nq, points = locations.shape[1], locations.shape[4]
    out = np.zeros((bs, nq, heads, dh), np.float64)
    starts = np.cumsum([0] + [h * w for h, w in shapes])
    for b in range(bs):
        for h in range(heads):
            for level, (height, width) in enumerate(shapes):
                level_map = value[b, starts[level] : starts[level + 1], h].reshape(
                    height, width, dh
                )
                for q in range(nq):
                    for p in range(points):
                        x, y = locations[b, q, h, level, p]
                        sample = reference_bilinear(level_map.astype(np.float64), x, y)
                        out[b, q, h] += weights[b, q, h, level, p] * sample
    return out.reshape(bs, nq, heads * dh)


# ---------------------------------------------------------------- inputs


def tricky_locations(rng: np.random.Generator, shape: tuple, height: int, width: int):
    """[..., 2] locations mixing random points (also outside [0, 1]), exact pixel centres,
    exact pixel borders (including 0 and 1) and points one pixel beyond the map."""
    n = int(np.prod(shape))

    def axis(size: int) -> np.ndarray:
        kind = rng.integers(0, 3, n)
        random = rng.uniform(-0.3, 1.3, n)
        centre = (rng.integers(-1, size + 1, n) + 0.5) / size
        border = rng.integers(-1, size + 2, n) / size
        return np.where(kind == 0, random, np.where(kind == 1, centre, border))

    return np.stack([axis(width), axis(height)], -1).reshape(*shape, 2).astype(np.float32)


@pytest.fixture(scope="module")
def inputs():
    rng = np.random.default_rng(1)
    value = rng.normal(size=(BS, TOTAL, HEADS, DH)).astype(np.float32)
    locations = np.stack(
        [tricky_locations(rng, (BS, NQ, HEADS, POINTS), h, w) for h, w in SHAPES], axis=3
    )
    weights = rng.uniform(size=(BS, NQ, HEADS, len(SHAPES), POINTS)).astype(np.float32)
    return value, locations, weights


@pytest.fixture(scope="module")
def msda_jit():
    return jax.jit(multi_scale_deformable_attention, static_argnums=(1,))


# ---------------------------------------------------------------- bilinear_sample


def test_bilinear_sample_matches_reference():
    rng = np.random.default_rng(2)
    height, width, channels = 3, 5, 4
    value = rng.normal(size=(height * width, channels)).astype(np.float32)
    locations = tricky_locations(rng, (64,), height, width)
    got = np.asarray(jax.jit(bilinear_sample, static_argnums=1)(value, (height, width), locations))
    grid = value.reshape(height, width, channels)
    want = np.stack([reference_bilinear(grid, x, y) for x, y in locations])
    np.testing.assert_allclose(got, want, atol=1e-5, rtol=0)


def test_bilinear_sample_hand_cases():
    # 2 x 3 map whose value is 10 * row + col: a pixel centre reads that pixel exactly,
    # the midpoint between two columns averages them, outside reads zero, and the map's
    # edge (x = 0) is half a pixel beyond the first centre, so it reads half of it.
    value = np.array([[10.0 * r + c] for r in range(2) for c in range(3)], np.float32)
    locations = np.array(
        [
            [(2 + 0.5) / 3, (1 + 0.5) / 2],  # centre of row 1, col 2 -> 12
            [1.0 / 3, 0.25],  # between cols 0 and 1 on row 0 -> 0.5
            [-0.5, 0.5],  # far outside -> 0
            [0.0, 0.25],  # left border at row 0 centre -> 0.5 * value(0, 0) = 0
            [0.0, 0.75],  # left border at row 1 centre -> 0.5 * 10
        ],
        np.float32,
    )
    got = np.asarray(bilinear_sample(value, (2, 3), locations))[:, 0]
    np.testing.assert_allclose(got, [12.0, 0.5, 0.0, 0.0, 5.0], atol=1e-6)


def test_bilinear_sample_leading_dims_and_gradients():
    rng = np.random.default_rng(5)
    height, width, channels = 3, 4, 2
    # Fractional pixel parts in [0.15, 0.85]: away from the kinks at integer pixels.
    pixel = rng.integers(-1, 4, (2, 3, 2)) + rng.uniform(0.15, 0.85, (2, 3, 2))
    locations = (pixel + 0.5) / np.array([width, height], np.float64)
    value = rng.normal(size=(height * width, channels))
    sample = jax.jit(lambda v, l: bilinear_sample(v, (height, width), l))
    flat = sample(value.astype(np.float32), locations.reshape(6, 2).astype(np.float32))
    got = sample(value.astype(np.float32), locations.astype(np.float32))
    assert got.shape == (2, 3, channels)
    np.testing.assert_array_equal(np.asarray(got).reshape(6, channels), np.asarray(flat))
    with jax.enable_x64(True):
        check_grads(sample, (jnp.asarray(value), jnp.asarray(locations)), order=1, modes=("rev",))


def test_bilinear_sample_bad_shapes():
    value = jnp.zeros((6, 2))
    with pytest.raises(ValueError, match="value"):
        bilinear_sample(value, (2, 4), jnp.zeros((3, 2)))
    with pytest.raises(ValueError, match="locations"):
        bilinear_sample(value, (2, 3), jnp.zeros((3, 3)))
    with pytest.raises(ValueError, match="spatial_shape"):
        bilinear_sample(value, (2,), jnp.zeros((3, 2)))


# ---------------------------------------------------------------- deformable attention


@pytest.mark.parametrize("impl", IMPLS)
def test_msda_matches_reference(inputs, impl):
    value, locations, weights = inputs
    got = np.asarray(
        jax.jit(VARIANTS[impl], static_argnums=(1,))(value, SHAPES, locations, weights)
    )
    want = reference_msda(value, SHAPES, locations, weights)
    assert got.shape == (BS, NQ, HEADS * DH)
    np.testing.assert_allclose(got, want, atol=1e-5, rtol=0)


def test_msda_vmap_over_extra_batch_axis(inputs, msda_jit):
    value, locations, weights = inputs
    stacked = [np.stack([x, x[::-1]]) for x in (value, locations, weights)]  # [2, bs, ...]
    batched = jax.vmap(lambda v, l, w: multi_scale_deformable_attention(v, SHAPES, l, w))
    got = np.asarray(batched(*stacked))
    for i in range(2):
        want = msda_jit(stacked[0][i], SHAPES, stacked[1][i], stacked[2][i])
        np.testing.assert_allclose(got[i], np.asarray(want), atol=1e-6, rtol=0)


def test_msda_bfloat16_close_to_float32(inputs, msda_jit):
    value, locations, weights = inputs
    want = np.asarray(msda_jit(value, SHAPES, locations, weights))
    got = msda_jit(
        value.astype(jnp.bfloat16),
        SHAPES,
        locations.astype(jnp.bfloat16),
        weights.astype(jnp.bfloat16),
    )
    assert got.dtype == jnp.bfloat16
    # bf16 has 8 mantissa bits: inputs are rounded to ~0.4 % and locations to ~1/256 of
    # the map, so allow a few percent of the output scale.
    scale = np.abs(want).max()
    np.testing.assert_allclose(np.asarray(got, np.float32), want, atol=0.05 * scale, rtol=0)


@pytest.fixture
def small_chunks(monkeypatch):
    """Chunks of 4 (batch, query) rows (the tiny tests have 2 * 5 = 10 rows and neither 4 nor
    3 divides 10, so the last chunk is padded): exercises the chunk loop, the padding and
    the scatter-add carry."""
    floats_per_row = HEADS * len(SHAPES) * POINTS * 4 * DH
    monkeypatch.setattr(deformable, "CHUNK_ELEMENTS", 4 * floats_per_row)
    assert deformable._chunk_rows(BS * NQ, floats_per_row) == (4, 3)


@pytest.mark.parametrize("impl", ["chunked", "inloop", "chunked_remat"])
def test_msda_small_chunks_match_reference(inputs, small_chunks, impl):
    value, locations, weights = inputs
    got = VARIANTS[impl](value, SHAPES, locations, weights)
    want = reference_msda(value, SHAPES, locations, weights)
    np.testing.assert_allclose(np.asarray(got), want, atol=1e-5, rtol=0)


@pytest.fixture(scope="module")
def grad_inputs():
    # float64 so finite differences are meaningful; locations keep their pixel coordinate's
    # fractional part in [0.15, 0.85] because bilinear sampling has kinks at integer pixels.
    # Pixels range over [-1, 3] so some corners fall outside the maps (zero padding).
    rng = np.random.default_rng(3)
    shapes = ((2, 3), (3, 2))
    total = sum(h * w for h, w in shapes)
    bs, nq, heads, points, dh = 1, 3, 2, 2, 2
    sizes = np.array([[w, h] for h, w in shapes], np.float64)  # [levels, 2] as (W, H)
    sample_shape = (bs, nq, heads, len(shapes), points, 2)
    pixel = rng.integers(-1, 3, sample_shape) + rng.uniform(0.15, 0.85, sample_shape)
    locations = (pixel + 0.5) / sizes[None, None, None, :, None, :]
    value = rng.normal(size=(bs, total, heads, dh))
    weights = rng.uniform(size=(bs, nq, heads, len(shapes), points))
    return shapes, value, locations, weights


# packed_map / corners_vmap differ from these only by lax.map vs vmap (forward parity above).
@pytest.mark.parametrize(
    "impl", ["chunked", "inloop", "chunked_remat", "packed_vmap", "corners_map"]
)
def test_msda_gradients(grad_inputs, impl, monkeypatch):
    shapes, value, locations, weights = grad_inputs
    # 2 (batch, query) rows per chunk (3 rows in all) so the chunked VJP loops and pads.
    _, _, heads, dh = value.shape
    floats_per_row = heads * len(shapes) * locations.shape[4] * 4 * dh
    monkeypatch.setattr(deformable, "CHUNK_ELEMENTS", 2 * floats_per_row)
    assert deformable._chunk_rows(locations.shape[1], floats_per_row) == (2, 2)
    with jax.enable_x64(True):
        args = tuple(jnp.asarray(a) for a in (value, locations, weights))

        @jax.jit
        def op(v, l, w):
            return VARIANTS[impl](v, shapes, l, w)

        assert op(*args).dtype == jnp.float64
        custom_vjp = impl in ("chunked", "inloop")
        modes = ("rev",) if custom_vjp else ("rev", "fwd")  # custom_vjp: reverse only
        check_grads(op, args, order=1, modes=modes)


# The library's three paths: precomputed corners with the unrolled forward (the default at
# these sizes), precomputed with the gather + dot forward (ops wider than UNROLL_MAX), and
# per-chunk corners (inputs over PRECOMPUTE_BYTES).
@pytest.mark.parametrize(
    "path", [{}, {"UNROLL_MAX": 0}, {"PRECOMPUTE_BYTES": 0}], ids=["unrolled", "dot", "inloop"]
)
def test_chunked_vjp_matches_autodiff(inputs, small_chunks, monkeypatch, path):
    # The custom VJP against autodiff of the unchunked gather, float32, all three inputs.
    for name, setting in path.items():
        monkeypatch.setattr(deformable, name, setting)
    value, locations, weights = inputs
    out = multi_scale_deformable_attention(value, SHAPES, locations, weights)
    want = reference_msda(value, SHAPES, locations, weights)
    np.testing.assert_allclose(np.asarray(out), want, atol=1e-5, rtol=0)
    cotangent = np.random.default_rng(4).normal(size=(BS, NQ, HEADS * DH)).astype(np.float32)

    def pullback(msda):
        def op(v, l, w):
            return msda(v, SHAPES, l, w)

        return jax.jit(lambda *a: jax.vjp(op, *a)[1](cotangent))(value, locations, weights)

    got_grads = pullback(multi_scale_deformable_attention)
    for got, want in zip(got_grads, pullback(VARIANTS["packed_vmap"]), strict=True):
        np.testing.assert_allclose(np.asarray(got), np.asarray(want), atol=1e-5, rtol=1e-5)


def test_msda_bad_shapes(inputs):
    value, locations, weights = inputs
    op = multi_scale_deformable_attention
    with pytest.raises(ValueError, match="value"):
        op(value[:, :-1], SHAPES, locations, weights)
    with pytest.raises(ValueError, match="value"):
        op(value[..., 0], SHAPES, locations, weights)
    with pytest.raises(ValueError, match="sampling_locations"):
        op(value, SHAPES, locations[:, :, :1], weights)
    with pytest.raises(ValueError, match="sampling_locations"):
        op(value, SHAPES, locations[..., :1], weights)
    with pytest.raises(ValueError, match="attention_weights"):
        op(value, SHAPES, locations, weights[..., :-1])
    with pytest.raises(ValueError, match="spatial_shapes"):
        op(value, ((3, 4),), locations, weights)
