"""Bilinear sampling of feature rows and multi-scale deformable attention.

One sampling primitive serves the whole model: `bilinear_sample` reads a feature map stored
as rows `value [H*W, C]` (flat index row * W + col) at normalised points `(x, y)` with the
semantics of PyTorch `grid_sample(..., mode='bilinear', padding_mode='zeros',
align_corners=False)`: pixel coordinate = location * size - 0.5, x indexes columns (W), y
indexes rows (H), and a corner that falls outside the map contributes zero.

`multi_scale_deformable_attention` is the same sampler applied per (batch, query, head) over
all levels at once: each sampling point becomes four (row index, weight) pairs, the attention
weight is folded into the bilinear weight, and one gather of rows plus a weighted sum gives
the output. Level offsets and the head are folded into the row index, so the four corners of
every point of every level of every head are read by a single gather ("packed").

The implementation walks the (batch, query) rows in fixed-size chunks so memory stays at
inputs + outputs + one chunk, forward and backward (custom VJP: the value gradient is a
chunked scatter-add). Where all corner indices and weights fit PRECOMPUTE_BYTES they are
computed once before the loop and the forward sums single-row gathers without storing
them (3x less CPU time on the tiny TSA shape, 2x on base SCA; CPU only for now); beyond
that, and on accelerators, each chunk computes its own.
`bilinear_sample` is its one-level, one-head, one-point case. The
unchunked layouts it was measured against (one gather vs four, vmap vs lax.map over heads,
autodiff through a rematerialised scan) live in `experiments/benchmarks/ops.py`.

Precision: corner positions and weights are always computed in float32 (a bfloat16 pixel
coordinate on a 200-pixel-wide map is off by up to half a pixel), and the weighted sum
accumulates in float32. Outputs are returned in the dtype of `value`.
"""

import math
from collections.abc import Sequence
from functools import partial

import jax
import jax.numpy as jnp


def _corner_indices_and_weights(
    locations: jax.Array, height: int, width: int
) -> tuple[jax.Array, jax.Array]:
    """Flat row indices and bilinear weights of the four corners around each point.

    Args:
      locations: [..., 2] normalised (x, y); any real values (outside [0, 1] is fine).
      height, width: the map's static size.

    Returns:
      indices [..., 4] int32 in [0, H*W) (out-of-range corners are clamped to a valid row),
      weights [..., 4] float32 (float64 for float64 inputs), zero for corners outside the map.
      Corner order (x0, y0), (x1, y0), (x0, y1), (x1, y1).
    """
    locations = locations.astype(_at_least_float32(locations.dtype))
    # align_corners=False: the centre of pixel i sits at normalised (i + 0.5) / size.
    x = locations[..., 0] * width - 0.5
    y = locations[..., 1] * height - 0.5
    x0 = jnp.floor(x)
    y0 = jnp.floor(y)
    # Gradients w.r.t. the location flow through the fractional parts only (floor has none).
    fx = x - x0
    fy = y - y0
    x0 = x0.astype(jnp.int32)
    y0 = y0.astype(jnp.int32)
    x1 = x0 + 1
    y1 = y0 + 1
    cols = jnp.stack([x0, x1, x0, x1], axis=-1)
    rows = jnp.stack([y0, y0, y1, y1], axis=-1)
    weights = jnp.stack(
        [(1.0 - fx) * (1.0 - fy), fx * (1.0 - fy), (1.0 - fx) * fy, fx * fy], axis=-1
    )
    inside = (cols >= 0) & (cols < width) & (rows >= 0) & (rows < height)
    weights = jnp.where(inside, weights, 0.0)
    indices = jnp.clip(rows, 0, height - 1) * width + jnp.clip(cols, 0, width - 1)
    return indices, weights


def _at_least_float32(*dtypes) -> jnp.dtype:
    """float32 for bfloat16/float16/float32 inputs; float64 only if an input is float64
    (and x64 is enabled). Chosen explicitly rather than by promotion, which is an error
    between bfloat16 and float32 under jax_numpy_dtype_promotion='strict'."""
    wide = any(jnp.dtype(d) == jnp.float64 for d in dtypes)
    return jax.dtypes.canonicalize_dtype(jnp.float64 if wide else jnp.float32)


def _gather_rows(value: jax.Array, indices: jax.Array) -> jax.Array:
    """value [S, C], indices [...] int32 already in [0, S) -> [..., C]."""
    # Indices are clamped by construction, so skip XLA's bounds handling.
    return value.at[indices].get(mode="promise_in_bounds")


def bilinear_sample(
    value: jax.Array, spatial_shape: tuple[int, int], locations: jax.Array
) -> jax.Array:
    """Bilinearly sample a row-major feature map at normalised points.

    grid_sample semantics with align_corners=False and zero padding: pixel = loc * size - 0.5;
    x indexes W (columns), y indexes H (rows).

    Args:
      value: [H*W, C] feature rows, flat index row * W + col; float32 or bfloat16.
      spatial_shape: static (H, W).
      locations: [P, 2] normalised (x, y) (any leading shape [..., 2] works the same way);
        points outside [0, 1] read zeros where their corners fall outside the map.

    Returns:
      [P, C] (or [..., C]) in value.dtype, accumulated in float32.
    """
    height, width = _check_spatial_shape(spatial_shape, "spatial_shape")
    value, locations = jnp.asarray(value), jnp.asarray(locations)
    if value.ndim != 2 or value.shape[0] != height * width:
        raise ValueError(
            f"value must have shape [H*W, C] = [{height * width}, C] for spatial_shape "
            f"{(height, width)}, got {value.shape}"
        )
    if locations.ndim < 1 or locations.shape[-1] != 2:
        raise ValueError(f"locations must have shape [P, 2] (x, y), got {locations.shape}")
    # The one-level, one-head, one-point case of the chunked deformable attention, so large
    # samplings (BEV warp, DCNv2) get its bounded memory and scatter-add VJP too.
    points = math.prod(locations.shape[:-1])
    out = _msda(
        ((height, width),),
        value.reshape(1, height * width, 1, value.shape[-1]),
        locations.reshape(1, points, 1, 1, 1, 2),
        jnp.ones((1, points, 1, 1, 1), _at_least_float32(locations.dtype)),
    )
    return out.reshape(*locations.shape[:-1], value.shape[-1]).astype(value.dtype)


def _check_spatial_shape(shape: Sequence[int], name: str) -> tuple[int, int]:
    try:
        height, width = (int(s) for s in shape)
    except (TypeError, ValueError):
        raise ValueError(f"{name} must be a static pair (H, W) of ints, got {shape!r}") from None
    if height <= 0 or width <= 0:
        raise ValueError(f"{name} must be positive (H, W), got {(height, width)}")
    return height, width


# ---------------------------------------------------------------- chunked, bounded memory
#
# XLA on CPU does not fuse a gather into the reduction that consumes it, so one gather over
# all queries at once materialises every gathered row ([bs, heads, nq, L*P*4, dh] floats,
# 8 GiB at the base SCA shape) and every corner index and weight (1 GiB more). The chunked
# form walks the (batch, query) rows in chunks with lax.map (a scan) and computes corner
# indices, weights and gathered rows inside the chunk, so no more than one chunk of them is
# ever alive. It reads `value [bs, S, heads, dh]` in place as rows [bs*S*heads, dh] (no
# transpose) and writes [bs*nq, heads*dh] directly in the output layout.
#
# Its custom VJP keeps that bound in the backward pass: per chunk it recomputes indices and
# weights, takes the weight gradient as <gathered row, output cotangent> and pulls it back
# to locations and attention weights, and scatter-adds (weight * cotangent) rows into a
# float32 value-gradient carry. Plain autodiff of the scan with the body rematerialised
# (`chunked_remat` in experiments/benchmarks/ops.py) gives the same numbers;
# without remat it would save every chunk's gathered rows as residuals.

# Gathered floats per chunk; None picks per backend at trace time. On CPU, chunks of about
# 4 MiB of gathered rows were fastest (cache-sized; 2**22 and 2**24 were 1.5-3x slower on
# tiny SCA/TSA); on accelerators every loop trip costs kernel launches, so chunks are large.
CHUNK_ELEMENTS: int | None = None
_CHUNK_ELEMENTS_BY_BACKEND = {"cpu": 2**20}
_CHUNK_ELEMENTS_ACCELERATOR = 2**26


def _chunk_rows(num_rows: int, floats_per_row: int) -> tuple[int, int]:
    """(rows_per_chunk, num_chunks) within the CHUNK_ELEMENTS budget. Prefers a chunk size
    that divides num_rows (down to half the budget) so the inputs need no padded copy."""
    budget = CHUNK_ELEMENTS
    if budget is None:
        budget = _CHUNK_ELEMENTS_BY_BACKEND.get(jax.default_backend(), _CHUNK_ELEMENTS_ACCELERATOR)
    cap = max(1, min(num_rows, budget // max(1, floats_per_row)))
    rows_per_chunk = next((d for d in range(cap, cap // 2, -1) if num_rows % d == 0), cap)
    num_chunks = -(-num_rows // rows_per_chunk)
    return rows_per_chunk, num_chunks


def _chunked(x: jax.Array, rows_per_chunk: int, num_chunks: int) -> jax.Array:
    """[R, ...] -> [num_chunks, rows_per_chunk, ...], zero-padded at the end (a padded row
    has zero attention weight, so it reads nothing and adds no gradient)."""
    pad = num_chunks * rows_per_chunk - x.shape[0]
    if pad:
        x = jnp.pad(x, [(0, pad)] + [(0, 0)] * (x.ndim - 1))
    return x.reshape(num_chunks, rows_per_chunk, *x.shape[1:])


def _unchunked(x: jax.Array, num_rows: int) -> jax.Array:
    return x.reshape(-1, *x.shape[2:])[:num_rows]


def _row_weights_and_indices(
    spatial_shapes: tuple[tuple[int, int], ...],
    value_shape: tuple[int, ...],
    batch_index: jax.Array,
    locations: jax.Array,
    attention_weights: jax.Array,
) -> tuple[jax.Array, jax.Array]:
    """Combined weights and flat value rows for a chunk of (batch, query) rows.

    batch_index [r] int32, locations [r, heads, L, P, 2], attention_weights [r, heads, L, P]
    -> weights [r, heads, L*P*4] (float32 or wider), indices [r, heads, L*P*4] int32 into
    value viewed as rows [bs*S*heads, dh]: ((b * S + level_start + pixel) * heads + head).
    """
    _, length, heads, _ = value_shape
    rows = locations.shape[0]
    level_indices, level_weights = [], []
    start = 0
    for level, (height, width) in enumerate(spatial_shapes):
        idx, w = _corner_indices_and_weights(locations[:, :, level], height, width)
        level_indices.append(idx + start)
        level_weights.append(w)
        start += height * width
    pixel = jnp.stack(level_indices, axis=2)  # [r, heads, L, P, 4]
    weights = jnp.stack(level_weights, axis=2)
    weights = weights * attention_weights.astype(weights.dtype)[..., None]
    token = batch_index.reshape(rows, 1, 1, 1, 1) * length + pixel
    head = jnp.arange(heads, dtype=jnp.int32).reshape(1, heads, 1, 1, 1)
    indices = token * heads + head
    return weights.reshape(rows, heads, -1), indices.reshape(rows, heads, -1)


def _chunk_forward(spatial_shapes, value, batch_index, locations, attention_weights):
    """One chunk: -> [r, heads*dh] float32 (or wider)."""
    bs, length, heads, dh = value.shape
    weights, indices = _row_weights_and_indices(
        spatial_shapes, value.shape, batch_index, locations, attention_weights
    )
    accumulate = _at_least_float32(value.dtype, weights.dtype)
    rows = _gather_rows(value.reshape(bs * length * heads, dh), indices).astype(accumulate)
    out = jnp.einsum("rhk,rhkd->rhd", weights, rows, precision=jax.lax.Precision.HIGHEST)
    return out.reshape(out.shape[0], heads * dh)


def _rows_and_chunks(value, sampling_locations, attention_weights):
    """Flatten (batch, query) into rows and cut rows and per-row inputs into chunks."""
    bs, _, heads, dh = value.shape
    nq, levels, points = (
        sampling_locations.shape[1],
        sampling_locations.shape[3],
        sampling_locations.shape[4],
    )
    num_rows = bs * nq
    rows_per_chunk, num_chunks = _chunk_rows(num_rows, heads * levels * points * 4 * dh)
    batch_index = jnp.repeat(jnp.arange(bs, dtype=jnp.int32), nq)
    chunks = tuple(
        _chunked(x, rows_per_chunk, num_chunks)
        for x in (
            batch_index,
            sampling_locations.reshape(num_rows, *sampling_locations.shape[2:]),
            attention_weights.reshape(num_rows, *attention_weights.shape[2:]),
        )
    )
    return num_rows, rows_per_chunk, num_chunks, chunks


def _msda_scan(spatial_shapes, value, sampling_locations, attention_weights):
    bs, _, heads, dh = value.shape
    nq = sampling_locations.shape[1]
    num_rows, _, _, chunks = _rows_and_chunks(value, sampling_locations, attention_weights)

    def body(chunk):
        return _chunk_forward(spatial_shapes, value, *chunk)

    out = jax.lax.map(body, chunks)
    return _unchunked(out, num_rows).reshape(bs, nq, heads * dh)


@partial(jax.custom_vjp, nondiff_argnums=(0,))
def _msda_chunked(spatial_shapes, value, sampling_locations, attention_weights):
    return _msda_scan(spatial_shapes, value, sampling_locations, attention_weights)


def _msda_chunked_fwd(spatial_shapes, value, sampling_locations, attention_weights):
    out = _msda_scan(spatial_shapes, value, sampling_locations, attention_weights)
    return out, (value, sampling_locations, attention_weights)


def _msda_chunked_bwd(spatial_shapes, residuals, cotangent):
    value, sampling_locations, attention_weights = residuals
    bs, length, heads, dh = value.shape
    num_rows, rows_per_chunk, num_chunks, chunks = _rows_and_chunks(*residuals)
    cotangent_chunks = _chunked(cotangent.reshape(num_rows, heads, dh), rows_per_chunk, num_chunks)
    value_rows = value.reshape(bs * length * heads, dh)
    accumulate = _at_least_float32(value.dtype, sampling_locations.dtype, attention_weights.dtype)

    def step(value_grad, chunk):
        batch_index, locations, weights_in, out_grad = chunk
        out_grad = out_grad.astype(accumulate)  # [r, heads, dh]
        weights, pullback, indices = jax.vjp(
            lambda l, a: _row_weights_and_indices(spatial_shapes, value.shape, batch_index, l, a),
            locations,
            weights_in,
            has_aux=True,
        )
        rows = _gather_rows(value_rows, indices).astype(accumulate)  # [r, heads, K, dh]
        weight_grad = jnp.einsum(
            "rhkd,rhd->rhk", rows, out_grad, precision=jax.lax.Precision.HIGHEST
        )
        location_grad, attention_grad = pullback(weight_grad.astype(weights.dtype))
        updates = weights.astype(accumulate)[..., None] * out_grad[:, :, None, :]
        value_grad = value_grad.at[indices].add(updates, mode="promise_in_bounds")
        return value_grad, (location_grad, attention_grad)

    value_grad, (location_grad, attention_grad) = jax.lax.scan(
        step, jnp.zeros(value_rows.shape, accumulate), (*chunks[:], cotangent_chunks)
    )
    return (
        value_grad.reshape(value.shape).astype(value.dtype),
        _unchunked(location_grad, num_rows)
        .reshape(sampling_locations.shape)
        .astype(sampling_locations.dtype),
        _unchunked(attention_grad, num_rows)
        .reshape(attention_weights.shape)
        .astype(attention_weights.dtype),
    )


_msda_chunked.defvjp(_msda_chunked_fwd, _msda_chunked_bwd)


# ------------------------------------------------- precomputed corners, unrolled gathers
#
# Where the corner indices and weights of all points fit PRECOMPUTE_BYTES (every shape of
# the presets: tiny to base SCA and TSA, the decoder, the BEV warp) they are computed
# once, vectorised, before the chunk loop, and the loop only gathers. Two things made the
# in-loop form slow on CPU (measured in the XLA CPU profile of the tiny TSA shape, issue
# 16): XLA fuses the index arithmetic into the gather, so it is recomputed for every one
# of the dh floats of a row;
# and the gathered rows [r, heads, K, dh] are written out and read back by a batched dot.
# Here the forward sums K = L*P*4 single-row gathers weighted in one elementwise loop, so
# no gathered row is ever stored (K is at most UNROLL_MAX; wider ops keep the dot). The
# backward gathers, dots and scatter-adds per chunk as before, but pulls the weight
# gradient back to locations and attention weights once after the loop, with the sum over
# the four corners written out: XLA CPU's fused reduce over a minor axis of size 4 ran at
# a fraction of memory speed there. Measured on CPU only: on accelerators (budget 0 until
# measured there) the per-chunk form stays, where recomputing an index is cheap.
# The CPU budget admits base SCA (6 x 10000 x 8 x 4 x 8 x 4 corners, 491 MiB; its op plans
# 1.35 GiB against 0.42 GiB per-chunk) and UNROLL_MAX its K = 128: base SCA forward 3.1 s
# against 5.3-7.2 s per-chunk and 8.3 s for torch grid_sample (issue 16, 2-core CPU).
PRECOMPUTE_BYTES: int | None = None
_PRECOMPUTE_BYTES_BY_BACKEND = {"cpu": 2**30}
UNROLL_MAX = 128


def _precomputable(value_shape, sampling_shape) -> bool:
    budget = PRECOMPUTE_BYTES
    if budget is None:
        budget = _PRECOMPUTE_BYTES_BY_BACKEND.get(jax.default_backend(), 0)
    bs, _, heads, _ = value_shape
    nq, levels, points = sampling_shape[1], sampling_shape[3], sampling_shape[4]
    # int32 index + float32 weight per (row, head, level, point, corner)
    return bs * nq * heads * levels * points * 4 * 8 <= budget


def _corner_rows(
    spatial_shapes: tuple[tuple[int, int], ...],
    value_shape: tuple[int, ...],
    sampling_locations: jax.Array,
) -> tuple[jax.Array, jax.Array]:
    """Rows and bilinear weights of every corner of every point, all at once.

    sampling_locations [bs, nq, heads, L, P, 2] -> indices [bs, nq, heads, L, P, 4] int32
    into value viewed as rows [bs*S*heads, dh] ((b * S + level_start + pixel) * heads +
    head), bilinear weights [bs, nq, heads, L, P, 4] (float32 or wider; attention weights
    not applied).
    """
    bs, length, heads, _ = value_shape
    pixel, weights = level_corners(spatial_shapes, sampling_locations)
    batch = jnp.arange(bs, dtype=jnp.int32).reshape(bs, 1, 1, 1, 1, 1)
    head = jnp.arange(heads, dtype=jnp.int32).reshape(1, 1, heads, 1, 1, 1)
    return (batch * length + pixel) * heads + head, weights


def level_corners(
    spatial_shapes: tuple[tuple[int, int], ...], sampling_locations: jax.Array
) -> tuple[jax.Array, jax.Array]:
    """sampling_locations [bs, nq, heads, L, P, 2] -> indices [bs, nq, heads, L, P, 4] int32
    of the four corners into the concatenated levels (level_start + pixel), and their
    bilinear weights [bs, nq, heads, L, P, 4]."""
    level_indices, level_weights = [], []
    start = 0
    for level, (height, width) in enumerate(spatial_shapes):
        idx, w = _corner_indices_and_weights(sampling_locations[:, :, :, level], height, width)
        level_indices.append(idx + start)
        level_weights.append(w)
        start += height * width
    return jnp.stack(level_indices, axis=3), jnp.stack(level_weights, axis=3)


def _take_rows(rows: jax.Array, indices: jax.Array) -> jax.Array:
    """rows [N, dh], indices [...] int32 already in [0, N) -> [..., dh]. lax.gather directly:
    jnp indexing would add a negative-index fix-up to every gathered element."""
    dims = jax.lax.GatherDimensionNumbers(
        offset_dims=(indices.ndim,), collapsed_slice_dims=(0,), start_index_map=(0,)
    )
    return jax.lax.gather(
        rows,
        indices[..., None],
        dims,
        (1, rows.shape[1]),
        mode=jax.lax.GatherScatterMode.PROMISE_IN_BOUNDS,
    )


def _add_rows(rows: jax.Array, indices: jax.Array, updates: jax.Array) -> jax.Array:
    """rows [N, dh] + scatter of updates [..., dh] at indices [...] (in [0, N))."""
    dims = jax.lax.ScatterDimensionNumbers(
        update_window_dims=(indices.ndim,),
        inserted_window_dims=(0,),
        scatter_dims_to_operand_dims=(0,),
    )
    return jax.lax.scatter_add(
        rows,
        indices[..., None],
        updates,
        dims,
        mode=jax.lax.GatherScatterMode.PROMISE_IN_BOUNDS,
    )


def _precomputed_chunks(spatial_shapes, value, sampling_locations, attention_weights):
    """(num_rows, rows_per_chunk, num_chunks, indices and combined weights [C, r, heads, K],
    bilinear weights [bs, nq, heads, L, P, 4], attention weights in their dtype)."""
    bs, _, heads, dh = value.shape
    nq, levels, points = (sampling_locations.shape[i] for i in (1, 3, 4))
    num_rows, k = bs * nq, levels * points * 4
    rows_per_chunk, num_chunks = _chunk_rows(num_rows, heads * k * dh)
    indices, bilinear = _corner_rows(spatial_shapes, value.shape, sampling_locations)
    attention = attention_weights.astype(bilinear.dtype)
    weights = bilinear * attention[..., None]
    chunks = tuple(
        _chunked(x.reshape(num_rows, heads, k), rows_per_chunk, num_chunks)
        for x in (indices, weights)
    )
    return num_rows, rows_per_chunk, num_chunks, chunks, bilinear, attention


def _msda_precomputed_forward(spatial_shapes, value, sampling_locations, attention_weights):
    bs, _, heads, dh = value.shape
    nq = sampling_locations.shape[1]
    num_rows, _, _, chunks, bilinear, _ = _precomputed_chunks(
        spatial_shapes, value, sampling_locations, attention_weights
    )
    accumulate = _at_least_float32(value.dtype, bilinear.dtype)
    value_rows = value.reshape(-1, dh)

    def body(chunk):
        indices, weights = chunk  # [r, heads, K]
        weights = weights.astype(accumulate)
        if indices.shape[-1] > UNROLL_MAX:
            rows = _take_rows(value_rows, indices).astype(accumulate)
            return jnp.einsum("rhk,rhkd->rhd", weights, rows, precision=jax.lax.Precision.HIGHEST)
        # One elementwise loop over the output: sum_k w_k * value[index_k], nothing stored.
        out = None
        for k in range(indices.shape[-1]):
            term = weights[..., k, None] * _take_rows(value_rows, indices[..., k]).astype(
                accumulate
            )
            out = term if out is None else out + term
        return out

    out = jax.lax.map(body, chunks)  # [C, r, heads, dh]
    return _unchunked(out, num_rows).reshape(bs, nq, heads * dh)


@partial(jax.custom_vjp, nondiff_argnums=(0,))
def _msda_precomputed(spatial_shapes, value, sampling_locations, attention_weights):
    return _msda_precomputed_forward(spatial_shapes, value, sampling_locations, attention_weights)


def _msda_precomputed_fwd(spatial_shapes, value, sampling_locations, attention_weights):
    out = _msda_precomputed_forward(spatial_shapes, value, sampling_locations, attention_weights)
    return out, (value, sampling_locations, attention_weights)


def _msda_precomputed_bwd(spatial_shapes, residuals, cotangent):
    value, sampling_locations, attention_weights = residuals
    _, _, heads, dh = value.shape
    num_rows, rows_per_chunk, num_chunks, chunks, bilinear, attention = _precomputed_chunks(
        spatial_shapes, *residuals
    )
    accumulate = _at_least_float32(value.dtype, bilinear.dtype)
    cotangent_chunks = _chunked(
        cotangent.reshape(num_rows, heads, dh).astype(accumulate), rows_per_chunk, num_chunks
    )
    value_rows = value.reshape(-1, dh)

    def step(value_grad, chunk):
        indices, weights, out_grad = chunk  # [r, heads, K], [r, heads, K], [r, heads, dh]
        rows = _take_rows(value_rows, indices).astype(accumulate)  # [r, heads, K, dh]
        weight_grad = jnp.einsum(
            "rhkd,rhd->rhk", rows, out_grad, precision=jax.lax.Precision.HIGHEST
        )
        updates = weights.astype(accumulate)[..., None] * out_grad[:, :, None, :]
        return _add_rows(value_grad, indices, updates), weight_grad

    value_grad, weight_grad = jax.lax.scan(
        step,
        jnp.zeros(value_rows.shape, accumulate),
        (*chunks, cotangent_chunks),
    )
    weight_grad = _unchunked(weight_grad, num_rows).reshape(bilinear.shape).astype(bilinear.dtype)
    # d out / d attention = the bilinear weights; the corner sum spelt out (see above).
    attention_grad = sum(weight_grad[..., c] * bilinear[..., c] for c in range(4))
    _, pullback = jax.vjp(
        lambda l: _corner_rows(spatial_shapes, value.shape, l)[1], sampling_locations
    )
    (location_grad,) = pullback(weight_grad * attention[..., None])
    return (
        value_grad.reshape(value.shape).astype(value.dtype),
        location_grad.astype(sampling_locations.dtype),
        attention_grad.astype(attention_weights.dtype),
    )


_msda_precomputed.defvjp(_msda_precomputed_fwd, _msda_precomputed_bwd)


def _msda(spatial_shapes, value, sampling_locations, attention_weights):
    """The precomputed-corner form where its indices fit PRECOMPUTE_BYTES, else the chunked
    form that computes them per chunk (bounded memory at any size). -> [bs, nq, heads*dh]."""
    if _precomputable(value.shape, sampling_locations.shape):
        return _msda_precomputed(spatial_shapes, value, sampling_locations, attention_weights)
    return _msda_chunked(spatial_shapes, value, sampling_locations, attention_weights)


def multi_scale_deformable_attention(
    value: jax.Array,
    spatial_shapes: Sequence[tuple[int, int]],
    sampling_locations: jax.Array,
    attention_weights: jax.Array,
) -> jax.Array:
    """Multi-scale deformable attention (the reference `multi_scale_deformable_attn_pytorch`).

    For every query, head, level and point, samples that level's map of the head's value
    bilinearly (grid_sample, align_corners=False, zero padding) and sums the samples weighted
    by `attention_weights` (used as given; the caller applies the softmax).

    Args:
      value: [bs, sum(H_l*W_l), heads, dh], levels concatenated in `spatial_shapes` order,
        each level row-major (row * W_l + col). float32 or bfloat16.
      spatial_shapes: static sequence of (H_l, W_l), one per level.
      sampling_locations: [bs, nq, heads, levels, points, 2] normalised (x, y).
      attention_weights: [bs, nq, heads, levels, points].

    Returns:
      [bs, nq, heads * dh] in value.dtype (heads major, then dh), accumulated in float32.
    """
    shapes = tuple(
        _check_spatial_shape(s, f"spatial_shapes[{i}]") for i, s in enumerate(spatial_shapes)
    )
    if not shapes:
        raise ValueError("spatial_shapes must name at least one level (H_l, W_l)")
    value = jnp.asarray(value)
    sampling_locations = jnp.asarray(sampling_locations)
    attention_weights = jnp.asarray(attention_weights)
    total = sum(h * w for h, w in shapes)
    levels = len(shapes)
    if value.ndim != 4 or value.shape[1] != total:
        raise ValueError(
            f"value must have shape [bs, sum(H_l*W_l)={total}, heads, dh] for spatial_shapes "
            f"{shapes}, got {value.shape}"
        )
    bs, _, heads, _ = value.shape
    if (
        sampling_locations.ndim != 6
        or sampling_locations.shape[0] != bs
        or sampling_locations.shape[2] != heads
        or sampling_locations.shape[3] != levels
        or sampling_locations.shape[5] != 2
    ):
        raise ValueError(
            f"sampling_locations must have shape [bs={bs}, nq, heads={heads}, "
            f"levels={levels}, points, 2], got {sampling_locations.shape}"
        )
    nq, points = sampling_locations.shape[1], sampling_locations.shape[4]
    expected = (bs, nq, heads, levels, points)
    if attention_weights.shape != expected:
        raise ValueError(
            f"attention_weights must have shape [bs, nq, heads, levels, points] = "
            f"{list(expected)}, got {attention_weights.shape}"
        )

    out = _msda(shapes, value, sampling_locations, attention_weights)
    return out.astype(value.dtype)
