"""The attention modules of BEVFormer: temporal self-attention, spatial cross-attention
(deformable, 'points' and 'global' variants), decoder deformable cross-attention and
multi-head self-attention.

Shapes: B batch, Q = H*W BEV queries (flat index row * W + col), C embed dims, N cameras,
S = sum(h_l * w_l) feature pixels over levels, D pillar heights. All sampling goes through
`bevjax.ops.multi_scale_deformable_attention` (the one bilinear primitive); sampling
locations are float32 whatever the compute dtype.

Parameter layouts follow the reference (Deformable-DETR / BEVFormer) so checkpoints map one
to one: `sampling_offsets` outputs are laid out (heads, [queues,] levels, points, xy),
`attention_weights` (heads, [queues,] levels, points); initialisation as SPEC 2.
"""

from __future__ import annotations

import math
from collections.abc import Sequence

import flax.linen as nn
import flax.struct
import jax
import jax.numpy as jnp
import numpy as np

from bevjax.ops import multi_scale_deformable_attention

LN_EPS = 1e-5
_xavier = nn.initializers.xavier_uniform()


def ring_offset_bias(num_heads: int, num_groups: int, num_points: int) -> np.ndarray:
    """Deformable-DETR offset bias: head h points along angle 2 pi h / heads (max-abs 1),
    point p scaled by p + 1; repeated over `num_groups` (queues x levels).

    Returns [heads * groups * points * 2] in the (heads, groups, points, xy) layout.
    """
    thetas = np.arange(num_heads) * (2.0 * math.pi / num_heads)
    grid = np.stack([np.cos(thetas), np.sin(thetas)], -1)
    grid = grid / np.abs(grid).max(-1, keepdims=True)
    grid = np.broadcast_to(grid[:, None, None, :], (num_heads, num_groups, num_points, 2))
    grid = grid * (np.arange(num_points) + 1.0)[None, None, :, None]
    return grid.reshape(-1).astype(np.float32)


def _ring_bias_init(num_heads: int, num_groups: int, num_points: int, scale: float = 1.0):
    def init(key, shape, dtype=jnp.float32):
        del key
        bias = scale * ring_offset_bias(num_heads, num_groups, num_points)
        if bias.shape != tuple(shape):
            raise ValueError(f"sampling_offsets bias: expected {shape}, built {bias.shape}")
        return jnp.asarray(bias, dtype)

    return init


def _dense(features: int, name: str, dtype, kernel_init=_xavier, bias_init=nn.initializers.zeros):
    return nn.Dense(features, kernel_init=kernel_init, bias_init=bias_init, dtype=dtype, name=name)


def _offset_dense(
    num_heads: int, num_groups: int, num_points: int, name: str, dtype, scale: float = 1.0
):
    return _dense(
        num_heads * num_groups * num_points * 2,
        name,
        dtype,
        kernel_init=nn.initializers.zeros,
        bias_init=_ring_bias_init(num_heads, num_groups, num_points, scale),
    )


def _weight_dense(features: int, name: str, dtype):
    return _dense(features, name, dtype, kernel_init=nn.initializers.zeros)


def _level_normaliser(spatial_shapes: Sequence[tuple[int, int]]) -> jax.Array:
    """[levels, 2] = (W_l, H_l): offsets are in pixels of each level."""
    return jnp.asarray([[w, h] for h, w in spatial_shapes], jnp.float32)


class TemporalSelfAttention(nn.Module, kw_only=True):
    """Deformable self-attention over two queues of values: the aligned history BEV and
    the current BEV query (SPEC 2).

    Offsets (2 queues x heads x points x 2) and weights (2 x heads x points, softmax over
    the points of each queue) come from concat(history, query + pos) (or query + pos only,
    `offsets_from='query'`, paper ablation B); the two queue outputs are averaged, then
    output projection, dropout and the residual.

    With a history the official encoder gives every layer the same two values, built once
    before the layer loop: the aligned previous BEV and the encoder's input query
    (learned queries + CAN-bus MLP), not the layer's own input. At a scene's first frame
    both values are the layer's query. The caller chooses (`EncoderLayer`).
    """

    embed_dims: int = 256
    num_heads: int = 8
    num_points: int = 4
    offsets_from: str = "query_and_history"
    dropout: float = 0.1
    dtype: jnp.dtype = jnp.float32
    num_queues = 2

    @nn.compact
    def __call__(
        self,
        query: jax.Array,
        query_pos: jax.Array,
        history: jax.Array,
        current: jax.Array,
        reference_2d: jax.Array,
        bev_hw: tuple[int, int],
        deterministic: bool = True,
    ) -> jax.Array:
        """query [B, Q, C] (the layer input, also the residual), query_pos [Q, C], history
        [B, Q, C] queue-0 value (aligned previous BEV), current [B, Q, C] queue-1 value,
        reference_2d [Q, 2] or [B, 2, Q, 2] normalised (x, y) reference points per queue
        -> [B, Q, C]."""
        if self.offsets_from not in ("query", "query_and_history"):
            raise ValueError(
                f"offsets_from must be 'query' or 'query_and_history', got {self.offsets_from!r}"
            )
        batch, num_query, channels = query.shape
        heads, points, queues = self.num_heads, self.num_points, self.num_queues
        history = history.astype(query.dtype)
        positioned = query + query_pos[None].astype(query.dtype)
        if self.offsets_from == "query_and_history":
            offset_input = jnp.concatenate([history, positioned], -1)
        else:
            offset_input = positioned

        # Queue 0 is the history, queue 1 the current query (reference order).
        value = jnp.stack([history, current.astype(query.dtype)], axis=1)  # [B, 2, Q, C]
        value = _dense(channels, "value_proj", self.dtype)(value)
        value = value.reshape(batch * queues, num_query, heads, channels // heads)

        offsets = _offset_dense(heads, queues, points, "sampling_offsets", self.dtype)(offset_input)
        offsets = offsets.astype(jnp.float32).reshape(batch, num_query, heads, queues, points, 2)
        logits = _weight_dense(heads * queues * points, "attention_weights", self.dtype)(
            offset_input
        )
        logits = logits.astype(jnp.float32).reshape(batch, num_query, heads, queues, points)
        weights = jax.nn.softmax(logits, axis=-1)

        # -> [B*2, Q, heads, levels=1, points, ...]
        offsets = offsets.transpose(0, 3, 1, 2, 4, 5).reshape(
            batch * queues, num_query, heads, 1, points, 2
        )
        weights = weights.transpose(0, 3, 1, 2, 4).reshape(
            batch * queues, num_query, heads, 1, points
        )
        reference = jnp.asarray(reference_2d, jnp.float32)
        if reference.ndim == 2:
            reference = jnp.broadcast_to(reference, (batch, queues, num_query, 2))
        reference = reference.reshape(batch * queues, num_query, 2)
        normaliser = _level_normaliser([bev_hw])  # [1, 2]
        locations = reference[:, :, None, None, None, :] + (
            offsets / normaliser[None, None, None, :, None, :]
        )
        out = multi_scale_deformable_attention(value, (tuple(bev_hw),), locations, weights)
        out = out.reshape(batch, queues, num_query, channels).mean(axis=1)
        out = _dense(channels, "output_proj", self.dtype)(out)
        out = nn.Dropout(self.dropout)(out, deterministic=deterministic)
        return out + query


def compact_hits(
    hits: jax.Array, capacity: int
) -> tuple[jax.Array, jax.Array, jax.Array, jax.Array]:
    """Indices of the first `capacity` True entries of `hits` (in order), static size.

    hits [Q] bool -> (indices [capacity] int32 with Q in unused slots, slot_valid [capacity]
    bool, kept [Q] bool the hits that got a slot, overflow [] int32 hits without one).
    """
    num = hits.shape[0]
    position = jnp.cumsum(hits.astype(jnp.int32)) - 1
    kept = hits & (position < capacity)
    target = jnp.where(kept, position, capacity)  # slot `capacity` is out of range: dropped
    indices = jnp.full((capacity,), num, jnp.int32)
    indices = indices.at[target].set(jnp.arange(num, dtype=jnp.int32), mode="drop")
    total = jnp.sum(hits.astype(jnp.int32))
    slot_valid = jnp.arange(capacity) < total
    return indices, slot_valid, kept, jnp.maximum(total - capacity, 0)


def _gather_queries(x: jax.Array, indices: jax.Array) -> jax.Array:
    """x [B, Q, ...], indices [B, N, K] (Q means empty) -> [B, N, K, ...] (zeros for empty)."""

    def per_batch(x_b, idx_b):
        return jnp.take(x_b, idx_b, axis=0, mode="fill", fill_value=0)

    return jax.vmap(per_batch)(x, indices)


@flax.struct.dataclass
class HitViews:
    """The (query, camera) pairs spatial cross-attention works on, shared by all layers.

    indices [B, N, K] int32 query of each slot (Q in empty slots), slot_valid [B, N, K]
    bool, reference [B, N, K, D, 2] float32 projected pillar points of each slot, count
    [B, Q] float32 number of attended views per query (at least 1), overflow [B] int32 hit
    pairs dropped by the capacity. compacted (static): K is a capacity < Q; otherwise K = Q
    and every query visits every camera, masked.
    """

    indices: jax.Array
    slot_valid: jax.Array
    reference: jax.Array
    count: jax.Array
    overflow: jax.Array
    compacted: bool = flax.struct.field(pytree_node=False, default=False)


def gather_hit_views(reference_cam: jax.Array, hit_heights: jax.Array, capacity: int) -> HitViews:
    """reference_cam [B, N, Q, D, 2], hit_heights [B, N, Q, D] bool -> HitViews.

    A query uses camera n if any of its pillar heights projects into it (its hit views).
    capacity in (0, Q) compacts the hit queries of every (sample, camera) into `capacity`
    slots, so the cost grows with hit pairs rather than queries x cameras; hits beyond the
    capacity are dropped (and counted). capacity 0 (or >= Q) keeps the dense masked form.
    """
    batch, num_cams, num_query = hit_heights.shape[:3]
    hits = jnp.any(hit_heights, axis=-1)  # [B, N, Q]
    reference_cam = reference_cam.astype(jnp.float32)
    if 0 < capacity < num_query:
        indices, slot_valid, hits, overflow = jax.vmap(
            jax.vmap(lambda h: compact_hits(h, capacity))
        )(hits)
        reference = jax.vmap(jax.vmap(lambda x, i: jnp.take(x, i, axis=0, mode="clip")))(
            reference_cam, indices
        )
        overflow = jnp.sum(overflow, axis=1)
        compacted = True
    else:
        indices = jnp.broadcast_to(jnp.arange(num_query, dtype=jnp.int32), hits.shape)
        slot_valid, reference = hits, reference_cam
        overflow = jnp.zeros((batch,), jnp.int32)
        compacted = False
    # Average over the views actually attended (all hit views unless over capacity).
    count = jnp.maximum(jnp.sum(hits.astype(jnp.float32), axis=1), 1.0)
    return HitViews(indices, slot_valid, reference, count, overflow, compacted)


class SpatialCrossAttention(nn.Module, kw_only=True):
    """Each BEV query reads the camera features of its hit views; results are averaged over
    the hit views, projected, dropped out and added to the query.

    mode 'local': deformable attention, `num_points` per head per level, point p offset
    from pillar height anchor p % D (SPEC 2). 'points': sample only the projected pillar
    points, no learned offsets, uniform weights. 'global': vanilla multi-head attention of
    each query over all feature pixels of each hit view.

    The hit views come compacted (or dense) from `gather_hit_views`, see there.
    """

    embed_dims: int = 256
    num_heads: int = 8
    num_levels: int = 1
    num_points: int = 8
    mode: str = "local"
    dropout: float = 0.1
    dtype: jnp.dtype = jnp.float32
    # Scale of the ring offset-bias init (1 = the reference: up to `num_points` feature
    # pixels). Small feature maps (nano's 8x14) want less: at 1 the samples of one query
    # spread over the whole image.
    offset_init_scale: float = 1.0

    @nn.compact
    def __call__(
        self,
        query: jax.Array,
        features: jax.Array,
        spatial_shapes: Sequence[tuple[int, int]],
        views: HitViews,
        deterministic: bool = True,
    ) -> jax.Array:
        """query [B, Q, C]; features [B, N, S, C] (camera and level embeddings added);
        views: the hit views of `gather_hit_views` (shared by all layers) -> [B, Q, C]."""
        if self.mode not in ("local", "points", "global"):
            raise ValueError(f"sca mode must be 'local', 'points' or 'global', got {self.mode!r}")
        channels = query.shape[-1]
        spatial_shapes = tuple(tuple(int(s) for s in hw) for hw in spatial_shapes)
        if len(spatial_shapes) != self.num_levels:
            raise ValueError(f"expected {self.num_levels} feature levels, got {spatial_shapes}")

        if self.mode == "global":
            in_proj = PackedInProjection(embed_dims=channels, dtype=self.dtype, name="in_proj")
            indices = views.indices if views.compacted else None
            out = _global_attention(in_proj, query, features, indices, self.num_heads)
        else:
            value = _dense(channels, "value_proj", self.dtype)(features)
            if self.mode == "local":
                locations, weights = self._deformable_points(query, views, spatial_shapes)
            else:
                locations, weights = _pillar_points(
                    views.reference, self.num_heads, self.num_levels
                )
            out = _sample_views(value, spatial_shapes, locations, weights, self.num_heads)
        averaged = _average_over_views(out, views, query.shape[1]).astype(self.dtype)
        averaged = _dense(channels, "output_proj", self.dtype)(averaged)
        averaged = nn.Dropout(self.dropout)(averaged, deterministic=deterministic)
        return averaged + query

    def _deformable_points(
        self, query: jax.Array, views: HitViews, spatial_shapes: tuple[tuple[int, int], ...]
    ) -> tuple[jax.Array, jax.Array]:
        """'local' mode: learned offsets around each pillar anchor and softmax weights.

        query [B, Q, C] -> locations [B, N, K, heads, L, P, 2] (normalised x, y) and
        weights [B, N, K, heads, L, P]; point p = a * D + z is anchored at height z.
        Called from `__call__` (its dense layers are this module's parameters).
        """
        batch, num_query, _ = query.shape
        heads, levels, points = self.num_heads, self.num_levels, self.num_points
        reference = views.reference  # [B, N, K, D, 2]
        num_cams, slots, depth = reference.shape[1], reference.shape[2], reference.shape[3]
        if points % depth:
            raise ValueError(f"num_points ({points}) must be a multiple of D ({depth})")
        offsets = _offset_dense(
            heads, levels, points, "sampling_offsets", self.dtype, self.offset_init_scale
        )(query)
        logits = _weight_dense(heads * levels * points, "attention_weights", self.dtype)(query)
        # Offsets and weights depend only on the query: computed once, gathered per view.
        offsets = offsets.astype(jnp.float32).reshape(batch, num_query, heads, levels, points, 2)
        weights = jax.nn.softmax(
            logits.astype(jnp.float32).reshape(batch, num_query, heads, levels * points), axis=-1
        ).reshape(batch, num_query, heads, levels, points)
        offsets = _per_view(offsets, views, num_cams)
        weights = _per_view(weights, views, num_cams)
        offsets = offsets / _level_normaliser(spatial_shapes)[None, None, None, None, :, None, :]
        offsets = offsets.reshape(batch, num_cams, slots, heads, levels, points // depth, depth, 2)
        locations = reference[:, :, :, None, None, None, :, :] + offsets
        return locations.reshape(batch, num_cams, slots, heads, levels, points, 2), weights


def _per_view(x: jax.Array, views: HitViews, num_cams: int) -> jax.Array:
    """x [B, Q, ...] per query -> [B, N, K, ...] per (camera, slot) of the hit views."""
    if views.compacted:
        return _gather_queries(x, views.indices)
    return jnp.broadcast_to(x[:, None], (x.shape[0], num_cams, *x.shape[1:]))


def _pillar_points(reference: jax.Array, heads: int, levels: int) -> tuple[jax.Array, jax.Array]:
    """'points' mode: the projected pillar points themselves, uniform weights.

    reference [B, N, K, D, 2] -> locations [B, N, K, heads, L, D, 2], weights [..., D]."""
    batch, num_cams, slots, depth, _ = reference.shape
    locations = jnp.broadcast_to(
        reference[:, :, :, None, None, :, :], (batch, num_cams, slots, heads, levels, depth, 2)
    )
    weights = jnp.full((batch, num_cams, slots, heads, levels, depth), 1.0 / (levels * depth))
    return locations, weights


def _sample_views(
    value: jax.Array,
    spatial_shapes: tuple[tuple[int, int], ...],
    locations: jax.Array,
    weights: jax.Array,
    heads: int,
) -> jax.Array:
    """Deformable sampling of every camera's features at the slots' points.

    value [B, N, S, C], locations [B, N, K, heads, L, P, 2], weights [B, N, K, heads, L, P]
    -> [B, N, K, C] (the op runs with the B * N (sample, camera) pairs as its batch)."""
    batch, num_cams, num_pixels, channels = value.shape
    slots, levels, points = locations.shape[2], locations.shape[4], locations.shape[5]
    out = multi_scale_deformable_attention(
        value.reshape(batch * num_cams, num_pixels, heads, channels // heads),
        spatial_shapes,
        locations.reshape(batch * num_cams, slots, heads, levels, points, 2),
        weights.reshape(batch * num_cams, slots, heads, levels, points),
    )
    return out.reshape(batch, num_cams, slots, channels)


def _average_over_views(out: jax.Array, views: HitViews, num_query: int) -> jax.Array:
    """out [B, N, K, C] per (camera, slot) -> [B, Q, C] float32: each query's mean over
    the views it attended (empty slots contribute nothing)."""
    channels = out.shape[-1]
    out = jnp.where(views.slot_valid[..., None], out, jnp.zeros((), out.dtype))
    if views.compacted:
        accumulated = jax.vmap(
            lambda o, i: (
                jnp.zeros((num_query, channels), jnp.float32)
                .at[i.reshape(-1)]
                .add(o.reshape(-1, channels).astype(jnp.float32), mode="drop")
            )
        )(out, views.indices)
    else:
        accumulated = jnp.sum(out.astype(jnp.float32), axis=1)
    return accumulated / views.count[..., None]


def _global_attention(in_proj, query, features, indices, heads):
    """Multi-head attention of each (compacted) query over all pixels of each view.

    query [B, Q, C], features [B, N, S, C], indices [B, N, K] or None (all queries)
    -> [B, N, K, C].
    """
    batch, num_query, channels = query.shape
    q, _, _ = in_proj(query, None, None)
    _, k, v = in_proj(None, features, features)
    if indices is not None:
        q = _gather_queries(q, indices)  # [B, N, K, C]
    else:
        q = jnp.broadcast_to(q[:, None], (batch, features.shape[1], num_query, channels))

    def split(x):
        return x.reshape(*x.shape[:-1], heads, channels // heads)

    attended = nn.dot_product_attention(split(q), split(k), split(v))
    return attended.reshape(*q.shape[:-1], channels)


class PackedInProjection(nn.Module, kw_only=True):
    """q | k | v projections packed in one [C, 3C] kernel (torch `in_proj_weight` order)."""

    embed_dims: int = 256
    dtype: jnp.dtype = jnp.float32

    @nn.compact
    def __call__(self, q_in, k_in, v_in):
        c = self.embed_dims
        kernel = self.param("kernel", _xavier, (c, 3 * c))
        bias = self.param("bias", nn.initializers.zeros, (3 * c,))

        def project(x, part):
            if x is None:
                return None
            w = kernel[:, part * c : (part + 1) * c].astype(self.dtype)
            b = bias[part * c : (part + 1) * c].astype(self.dtype)
            out = jnp.einsum("...i,io->...o", x.astype(self.dtype), w)
            return out + b.reshape((1,) * (out.ndim - 1) + (c,))

        return project(q_in, 0), project(k_in, 1), project(v_in, 2)


class MultiHeadSelfAttention(nn.Module, kw_only=True):
    """torch nn.MultiheadAttention as mmcv uses it: q = k = x + pos, v = x; residual.

    mmcv's `MultiheadAttention(dropout=p)` drops both the attention probabilities (inside
    torch's module) and the projected output (its dropout layer) with p.
    """

    embed_dims: int = 256
    num_heads: int = 8
    dropout: float = 0.1
    dtype: jnp.dtype = jnp.float32

    @nn.compact
    def __call__(self, x: jax.Array, pos: jax.Array, deterministic: bool = True) -> jax.Array:
        """x [B, Q, C], pos [B, Q, C] -> [B, Q, C]."""
        c, heads = self.embed_dims, self.num_heads
        positioned = x + pos
        q, k, v = PackedInProjection(embed_dims=c, dtype=self.dtype, name="in_proj")(
            positioned, positioned, x
        )
        split = lambda t: t.reshape(*t.shape[:-1], heads, c // heads)  # noqa: E731
        drop_attention = not deterministic and self.dropout > 0
        out = nn.dot_product_attention(
            split(q),
            split(k),
            split(v),
            dropout_rng=self.make_rng("dropout") if drop_attention else None,
            dropout_rate=self.dropout if drop_attention else 0.0,
            deterministic=not drop_attention,
        )
        out = out.reshape(*x.shape[:-1], c)
        out = _dense(c, "out_proj", self.dtype)(out)
        out = nn.Dropout(self.dropout)(out, deterministic=deterministic)
        return out + x


class DecoderCrossAttention(nn.Module, kw_only=True):
    """Deformable cross-attention of object queries on the BEV (one level).

    query [B, Q, C] + pos predicts offsets and weights around reference [B, Q, 2]; value is
    the BEV [B, H*W, C]; output projection, dropout, residual.
    """

    embed_dims: int = 256
    num_heads: int = 8
    num_points: int = 4
    dropout: float = 0.1
    dtype: jnp.dtype = jnp.float32

    @nn.compact
    def __call__(
        self,
        query: jax.Array,
        query_pos: jax.Array,
        bev: jax.Array,
        bev_hw: tuple[int, int],
        reference: jax.Array,
        deterministic: bool = True,
    ) -> jax.Array:
        batch, num_query, channels = query.shape
        heads, points = self.num_heads, self.num_points
        positioned = query + query_pos
        value = _dense(channels, "value_proj", self.dtype)(bev.astype(self.dtype))
        value = value.reshape(batch, bev.shape[1], heads, channels // heads)
        offsets = _offset_dense(heads, 1, points, "sampling_offsets", self.dtype)(positioned)
        offsets = offsets.astype(jnp.float32).reshape(batch, num_query, heads, 1, points, 2)
        logits = _weight_dense(heads * points, "attention_weights", self.dtype)(positioned)
        weights = jax.nn.softmax(
            logits.astype(jnp.float32).reshape(batch, num_query, heads, points), axis=-1
        ).reshape(batch, num_query, heads, 1, points)
        normaliser = _level_normaliser([bev_hw])
        locations = reference.astype(jnp.float32)[:, :, None, None, None, :] + (
            offsets / normaliser[None, None, None, :, None, :]
        )
        out = multi_scale_deformable_attention(value, (tuple(bev_hw),), locations, weights)
        out = _dense(channels, "output_proj", self.dtype)(out)
        out = nn.Dropout(self.dropout)(out, deterministic=deterministic)
        return out + query


class FeedForward(nn.Module, kw_only=True):
    """Linear -> ReLU -> dropout -> Linear -> dropout, + residual (mmcv FFN)."""

    embed_dims: int = 256
    hidden_dims: int = 512
    dropout: float = 0.1
    dtype: jnp.dtype = jnp.float32

    @nn.compact
    def __call__(self, x: jax.Array, deterministic: bool = True) -> jax.Array:
        h = nn.relu(_dense(self.hidden_dims, "linear1", self.dtype)(x))
        h = nn.Dropout(self.dropout)(h, deterministic=deterministic)
        h = _dense(self.embed_dims, "linear2", self.dtype)(h)
        h = nn.Dropout(self.dropout)(h, deterministic=deterministic)
        return x + h


def learned_bev_positions(module: nn.Module, bev_hw: tuple[int, int], dims: int) -> jax.Array:
    """The reference's LearnedPositionalEncoding on the BEV grid, as `module`'s parameters
    'positional_row' [H, dims/2] and 'positional_col' [W, dims/2] (uniform(0, 1) init):
    -> [H*W, dims] float32, concat(column table, row table) per cell (row-major)."""
    bev_h, bev_w = bev_hw
    half = dims // 2
    row_table = module.param("positional_row", nn.initializers.uniform(1.0), (bev_h, half))
    col_table = module.param("positional_col", nn.initializers.uniform(1.0), (bev_w, half))
    return jnp.concatenate(
        [
            jnp.broadcast_to(col_table[None, :, :], (bev_h, bev_w, half)),
            jnp.broadcast_to(row_table[:, None, :], (bev_h, bev_w, half)),
        ],
        axis=-1,
    ).reshape(bev_h * bev_w, 2 * half)


def layer_norm(name: str, dtype) -> nn.LayerNorm:
    return nn.LayerNorm(epsilon=LN_EPS, dtype=dtype, name=name)


def feed_forward_and_norm(
    x: jax.Array, *, ffn_dims: int, dropout: float, dtype, deterministic: bool
) -> jax.Array:
    """The closing block of every post-norm transformer layer here: `FeedForward` 'ffn'
    then LayerNorm 'norm3' (parameters of the calling module). x [..., C] -> [..., C]."""
    x = FeedForward(
        embed_dims=x.shape[-1], hidden_dims=ffn_dims, dropout=dropout, dtype=dtype, name="ffn"
    )(x, deterministic)
    return layer_norm("norm3", dtype)(x)
