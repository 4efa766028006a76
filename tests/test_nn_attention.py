"""Attention modules against slow, loop-by-loop numpy references.

The references re-derive every layer from the SPEC 2/3 text with their own bilinear
sampler (grid_sample, align_corners=False, zero padding) and plain loops over batch,
query, camera, head, level and point, so they share no code with the vectorised modules
(nor with the compaction of hit queries or the packed deformable gather).
"""

import math

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from bevjax.nn import attention

B, BEV_H, BEV_W, C, HEADS = 2, 3, 4, 8, 2
Q = BEV_H * BEV_W
N_CAMS, DEPTH = 3, 2
SHAPES = ((4, 5), (2, 3))


def perturbed(variables, seed):
    """Random parameters (the zero-initialised offset kernels would hide bugs)."""
    rng = np.random.default_rng(seed)
    return jax.tree.map(lambda x: jnp.asarray(0.4 * rng.normal(size=x.shape), x.dtype), variables)


def bilinear_np(value, height, width, loc):
    """value [H*W, c] at normalised loc (x, y) -> [c]; zero outside."""
    x = loc[0] * width - 0.5
    y = loc[1] * height - 0.5
    x0, y0 = math.floor(x), math.floor(y)
    out = np.zeros(value.shape[1])
    for xi, yi, w in (
        (x0, y0, (x0 + 1 - x) * (y0 + 1 - y)),
        (x0 + 1, y0, (x - x0) * (y0 + 1 - y)),
        (x0, y0 + 1, (x0 + 1 - x) * (y - y0)),
        (x0 + 1, y0 + 1, (x - x0) * (y - y0)),
    ):
        if 0 <= xi < width and 0 <= yi < height:
            out += w * value[yi * width + xi]
    return out


def dense_np(p, x):
    return x @ np.asarray(p["kernel"], np.float64) + np.asarray(p["bias"], np.float64)


def softmax_np(x):
    e = np.exp(x - x.max(-1, keepdims=True))
    return e / e.sum(-1, keepdims=True)


def as_np(tree):
    return jax.tree.map(lambda x: np.asarray(x, np.float64), tree)


@pytest.fixture(scope="module")
def sca_inputs():
    r = np.random.default_rng(1)
    query = r.normal(size=(B, Q, C)).astype(np.float32)
    features = r.normal(size=(B, N_CAMS, sum(h * w for h, w in SHAPES), C)).astype(np.float32)
    reference_cam = r.uniform(-0.1, 1.1, size=(B, N_CAMS, Q, DEPTH, 2)).astype(np.float32)
    hit_heights = r.uniform(size=(B, N_CAMS, Q, DEPTH)) < 0.4
    hit_heights[0, :, 0] = False  # a query that sees no camera
    hit_heights[1, :, 5] = True  # one that sees all of them
    # Batch elements differ in their masks: the reference's batch-0 mask would be wrong.
    assert (hit_heights[0].any(-1) != hit_heights[1].any(-1)).any()
    return query, features, reference_cam, hit_heights


def sca_reference(params, inputs, mode, points, kept=None):
    query, features, reference_cam, hit_heights = (np.asarray(x, np.float64) for x in inputs)
    hits = hit_heights.astype(bool).any(-1) if kept is None else kept
    p = as_np(params)
    dh = C // HEADS
    levels = len(SHAPES)
    starts = np.cumsum([0] + [h * w for h, w in SHAPES])
    if mode != "global":
        value = dense_np(p["value_proj"], features)
    if mode == "local":
        offsets = dense_np(p["sampling_offsets"], query).reshape(B, Q, HEADS, levels, points, 2)
        weights = softmax_np(
            dense_np(p["attention_weights"], query).reshape(B, Q, HEADS, levels * points)
        ).reshape(B, Q, HEADS, levels, points)
    out = np.zeros((B, Q, C))
    for b in range(B):
        for q in range(Q):
            views = [n for n in range(N_CAMS) if hits[b, n, q]]
            for n in views:
                if mode == "global":
                    kernel, bias = p["in_proj"]["kernel"], p["in_proj"]["bias"]
                    qv = query[b, q] @ kernel[:, :C] + bias[:C]
                    kv = features[b, n] @ kernel[:, C : 2 * C] + bias[C : 2 * C]
                    vv = features[b, n] @ kernel[:, 2 * C :] + bias[2 * C :]
                    for h in range(HEADS):
                        sl = slice(h * dh, (h + 1) * dh)
                        attn = softmax_np(kv[:, sl] @ qv[sl] / math.sqrt(dh))
                        out[b, q, sl] += attn @ vv[:, sl]
                    continue
                for h in range(HEADS):
                    sl = slice(h * dh, (h + 1) * dh)
                    for level, (height, width) in enumerate(SHAPES):
                        v = value[b, n, starts[level] : starts[level + 1], sl]
                        if mode == "local":
                            for pt in range(points):
                                anchor = reference_cam[b, n, q, pt % DEPTH]
                                loc = anchor + offsets[b, q, h, level, pt] / np.array(
                                    [width, height]
                                )
                                out[b, q, sl] += weights[b, q, h, level, pt] * bilinear_np(
                                    v, height, width, loc
                                )
                        else:  # points: uniform over levels x pillar heights
                            for z in range(DEPTH):
                                out[b, q, sl] += bilinear_np(
                                    v, height, width, reference_cam[b, n, q, z]
                                ) / (levels * DEPTH)
            out[b, q] /= max(len(views), 1)
    return dense_np(p["output_proj"], out) + query


def run_sca(mode, capacity, inputs, seed=0):
    module = attention.SpatialCrossAttention(
        embed_dims=C, num_heads=HEADS, num_levels=len(SHAPES), num_points=4, mode=mode, dropout=0.0
    )
    query, features, reference_cam, hit_heights = inputs
    views = attention.gather_hit_views(reference_cam, hit_heights, capacity)
    variables = module.init(jax.random.key(0), query, features, SHAPES, views)
    variables = perturbed(variables, seed)

    @jax.jit
    def run(variables, query, features, reference_cam, hit_heights):
        views = attention.gather_hit_views(reference_cam, hit_heights, capacity)
        return module.apply(variables, query, features, SHAPES, views), views.overflow

    out, overflow = run(variables, query, features, reference_cam, hit_heights)
    return variables["params"], np.asarray(out), np.asarray(overflow)


@pytest.mark.parametrize("mode", ["local", "points", "global"])
def test_spatial_cross_attention_matches_loop_reference(sca_inputs, mode):
    max_hits = sca_inputs[3].any(-1).sum(-1).max()
    for capacity in (0, int(max_hits)):  # dense masked form and compacted form
        params, out, overflow = run_sca(mode, capacity, sca_inputs)
        expected = sca_reference(params, sca_inputs, mode, 4)
        np.testing.assert_allclose(out, expected, rtol=2e-5, atol=2e-5, err_msg=f"{capacity=}")
        assert (overflow == 0).all()


def test_spatial_cross_attention_overflow_is_counted_and_dropped(sca_inputs):
    capacity = 3
    params, out, overflow = run_sca("local", capacity, sca_inputs)
    hits = sca_inputs[3].any(-1)  # [B, N, Q]
    np.testing.assert_array_equal(overflow, np.maximum(hits.sum(-1) - capacity, 0).sum(-1))
    assert overflow.sum() > 0
    # The first `capacity` hit queries of each (sample, camera) keep that view.
    kept = hits & (np.cumsum(hits, axis=-1) <= capacity)
    expected = sca_reference(params, sca_inputs, "local", 4, kept=kept)
    np.testing.assert_allclose(out, expected, rtol=2e-5, atol=2e-5)


def test_temporal_self_attention_matches_loop_reference():
    r = np.random.default_rng(2)
    points = 3
    query = r.normal(size=(B, Q, C)).astype(np.float32)
    pos = r.normal(size=(Q, C)).astype(np.float32)
    history = r.normal(size=(B, Q, C)).astype(np.float32)
    current = r.normal(size=(B, Q, C)).astype(np.float32)  # the encoder's input query
    # Per-queue reference points (the history half carries the reference shift).
    ref = r.uniform(size=(B, 2, Q, 2)).astype(np.float32)
    for offsets_from in ("query_and_history", "query"):
        module = attention.TemporalSelfAttention(
            embed_dims=C,
            num_heads=HEADS,
            num_points=points,
            offsets_from=offsets_from,
            dropout=0.0,
        )
        args = (query, pos, history, current, ref, (BEV_H, BEV_W))
        variables = module.init(jax.random.key(0), *args)
        variables = perturbed(variables, 3)
        out = module.apply(variables, *args)

        p = as_np(variables["params"])
        q64, h64 = query.astype(np.float64), history.astype(np.float64)
        positioned = q64 + pos[None]
        source = np.concatenate([h64, positioned], -1) if offsets_from != "query" else positioned
        offsets = dense_np(p["sampling_offsets"], source).reshape(B, Q, HEADS, 2, points, 2)
        weights = softmax_np(
            dense_np(p["attention_weights"], source).reshape(B, Q, HEADS, 2, points)
        )
        # Queue 0 reads the history, queue 1 the given current value (not the query).
        values = [dense_np(p["value_proj"], h64), dense_np(p["value_proj"], current)]
        dh = C // HEADS
        expected = np.zeros((B, Q, C))
        for b in range(B):
            for q in range(Q):
                for h in range(HEADS):
                    sl = slice(h * dh, (h + 1) * dh)
                    for queue in range(2):  # 0 = history, 1 = current value; averaged
                        for pt in range(points):
                            step = offsets[b, q, h, queue, pt] / np.array([BEV_W, BEV_H])
                            loc = ref[b, queue, q] + step
                            sample = bilinear_np(values[queue][b, :, sl], BEV_H, BEV_W, loc)
                            expected[b, q, sl] += 0.5 * weights[b, q, h, queue, pt] * sample
        expected = dense_np(p["output_proj"], expected) + q64
        np.testing.assert_allclose(np.asarray(out), expected, rtol=2e-5, atol=2e-5)


def test_decoder_attention_matches_loop_reference():
    r = np.random.default_rng(4)
    nq, points = 5, 4
    query = r.normal(size=(B, nq, C)).astype(np.float32)
    pos = r.normal(size=(B, nq, C)).astype(np.float32)
    bev = r.normal(size=(B, Q, C)).astype(np.float32)
    ref = r.uniform(size=(B, nq, 2)).astype(np.float32)

    cross = attention.DecoderCrossAttention(
        embed_dims=C, num_heads=HEADS, num_points=points, dropout=0.0
    )
    variables = perturbed(cross.init(jax.random.key(0), query, pos, bev, (BEV_H, BEV_W), ref), 5)
    out = cross.apply(variables, query, pos, bev, (BEV_H, BEV_W), ref)
    p = as_np(variables["params"])
    positioned = query.astype(np.float64) + pos
    offsets = dense_np(p["sampling_offsets"], positioned).reshape(B, nq, HEADS, points, 2)
    weights = softmax_np(dense_np(p["attention_weights"], positioned).reshape(B, nq, HEADS, points))
    value = dense_np(p["value_proj"], bev.astype(np.float64))
    dh = C // HEADS
    expected = np.zeros((B, nq, C))
    for b in range(B):
        for q in range(nq):
            for h in range(HEADS):
                sl = slice(h * dh, (h + 1) * dh)
                for pt in range(points):
                    loc = ref[b, q] + offsets[b, q, h, pt] / np.array([BEV_W, BEV_H])
                    expected[b, q, sl] += weights[b, q, h, pt] * bilinear_np(
                        value[b, :, sl], BEV_H, BEV_W, loc
                    )
    expected = dense_np(p["output_proj"], expected) + query
    np.testing.assert_allclose(np.asarray(out), expected, rtol=2e-5, atol=2e-5)

    self_attn = attention.MultiHeadSelfAttention(embed_dims=C, num_heads=HEADS, dropout=0.0)
    variables = perturbed(self_attn.init(jax.random.key(0), query, pos), 6)
    out = self_attn.apply(variables, query, pos)
    p = as_np(variables["params"])
    kernel, bias = p["in_proj"]["kernel"], p["in_proj"]["bias"]
    x = query.astype(np.float64)
    qk_in = x + pos
    qs = qk_in @ kernel[:, :C] + bias[:C]  # packed q | k | v
    ks = qk_in @ kernel[:, C : 2 * C] + bias[C : 2 * C]
    vs = x @ kernel[:, 2 * C :] + bias[2 * C :]
    expected = np.zeros((B, nq, C))
    for h in range(HEADS):
        sl = slice(h * dh, (h + 1) * dh)
        attn = softmax_np(np.einsum("bqd,bkd->bqk", qs[..., sl], ks[..., sl]) / math.sqrt(dh))
        expected[..., sl] = np.einsum("bqk,bkd->bqd", attn, vs[..., sl])
    expected = dense_np(p["out_proj"], expected) + x
    np.testing.assert_allclose(np.asarray(out), expected, rtol=2e-5, atol=2e-5)


def test_ring_offset_bias_is_the_deformable_detr_ring():
    bias = attention.ring_offset_bias(num_heads=8, num_groups=2, num_points=3).reshape(8, 2, 3, 2)
    # head 0 points along +x, head 1 along (1, 1) after max-abs normalisation, head 2 +y.
    np.testing.assert_allclose(bias[0, 0], [[1, 0], [2, 0], [3, 0]], atol=1e-6)
    np.testing.assert_allclose(bias[1, 1], [[1, 1], [2, 2], [3, 3]], atol=1e-6)
    np.testing.assert_allclose(bias[2, 0], [[0, 1], [0, 2], [0, 3]], atol=1e-6)
    np.testing.assert_allclose(bias[4, 1, 0], [-1, 0], atol=1e-6)
    np.testing.assert_array_equal(bias[:, 0], bias[:, 1])  # same ring for every group


def test_compact_hits_matches_nonzero():
    r = np.random.default_rng(7)
    for capacity in (1, 5, 40):
        hits = r.uniform(size=20) < 0.5
        indices, slot_valid, kept, overflow = attention.compact_hits(jnp.asarray(hits), capacity)
        found = np.nonzero(hits)[0][:capacity]
        np.testing.assert_array_equal(np.asarray(indices)[: len(found)], found)
        assert (np.asarray(indices)[len(found) :] == 20).all()
        np.testing.assert_array_equal(np.asarray(slot_valid), np.arange(capacity) < hits.sum())
        np.testing.assert_array_equal(np.nonzero(np.asarray(kept))[0], found)
        assert int(overflow) == max(hits.sum() - capacity, 0)
