"""The BEV encoder: learned BEV queries, learned positional encoding, CAN-bus MLP, and
`num_layers` encoder layers (TSA -> LN -> SCA -> LN -> FFN -> LN, post-norm; SPEC 2).

Shapes: B batch, N cameras, Q = H*W BEV queries (flat index row * W + col), C embed dims,
D pillar heights, L feature levels.
"""

from __future__ import annotations

from collections.abc import Sequence

import flax.linen as nn
import jax
import jax.numpy as jnp

from bevjax import constants, geometry
from bevjax.nn import shared_fields
from bevjax.nn.attention import (
    HitViews,
    SpatialCrossAttention,
    TemporalSelfAttention,
    feed_forward_and_norm,
    gather_hit_views,
    layer_norm,
    learned_bev_positions,
)


class EncoderLayer(nn.Module, kw_only=True):
    """One BEVFormer layer: bev [B, Q, C] -> [B, Q, C]."""

    embed_dims: int = 256
    num_heads: int = 8
    ffn_dims: int = 512
    tsa_points: int = 4
    sca_points: int = 8
    fpn_levels: int = 1
    sca: str = "local"
    offsets_from: str = "query_and_history"
    dropout: float = 0.1
    dtype: jnp.dtype = jnp.float32
    sca_offset_init_scale: float = 1.0

    @nn.compact
    def __call__(
        self,
        query: jax.Array,
        *,
        pos: jax.Array,
        history: jax.Array,
        encoder_query: jax.Array,
        history_valid: jax.Array,
        reference_tsa: jax.Array,
        bev_hw: tuple[int, int],
        features: jax.Array,
        spatial_shapes: Sequence[tuple[int, int]],
        views: HitViews,
        deterministic: bool = True,
    ) -> jax.Array:
        """query [B, Q, C] the layer input, pos [Q, C] the BEV positions, history [B, Q, C] aligned
        previous BEV, encoder_query [B, Q, C] the encoder's input query, history_valid [B]
        bool, reference_tsa [B, 2, Q, 2] TSA reference points per queue (history,
        current), features [B, N, S, C], views: the hit views.

        With a history, TSA reads [history, encoder_query] in every layer (the official
        wiring); without one (history_valid False, as at a scene's first frame) it reads
        [query, query] of this layer.
        """
        c = self.embed_dims
        use = history_valid[:, None, None]
        history_value = jnp.where(use, history.astype(query.dtype), query)
        current_value = jnp.where(use, encoder_query.astype(query.dtype), query)
        x = TemporalSelfAttention(
            embed_dims=c,
            num_heads=self.num_heads,
            num_points=self.tsa_points,
            offsets_from=self.offsets_from,
            dropout=self.dropout,
            dtype=self.dtype,
            name="temporal_self_attn",
        )(query, pos, history_value, current_value, reference_tsa, bev_hw, deterministic)
        x = layer_norm("norm1", self.dtype)(x)
        x = SpatialCrossAttention(
            embed_dims=c,
            num_heads=self.num_heads,
            num_levels=self.fpn_levels,
            num_points=self.sca_points,
            mode=self.sca,
            dropout=self.dropout,
            dtype=self.dtype,
            offset_init_scale=self.sca_offset_init_scale,
            name="spatial_cross_attn",
        )(x, features, spatial_shapes, views, deterministic)
        x = layer_norm("norm2", self.dtype)(x)
        return feed_forward_and_norm(
            x,
            ffn_dims=self.ffn_dims,
            dropout=self.dropout,
            dtype=self.dtype,
            deterministic=deterministic,
        )


def tsa_reference_points(
    bev_hw: tuple[int, int], shift: jax.Array, history_valid: jax.Array, legacy_shift: bool
) -> jax.Array:
    """Reference points of the two TSA queues [B, 2, Q, 2] (history, current).

    The history half is shifted by `shift` [B, 2] (normalised (x, y); zero under the exact
    warp, which has already moved the history onto the current grid) where a history is
    used. `legacy_shift` reproduces the 2022 release (68e6af5, the published checkpoints):
    its missing `.clone()` shifts the reference points in place, so both halves move,
    history or not.
    """
    with jax.ensure_compile_time_eval():
        reference = geometry.reference_points_2d(*bev_hw)  # [Q, 2]
    shift = shift.astype(jnp.float32)[:, None, :]  # [B, 1, 2]
    if legacy_shift:
        shifted = reference[None] + shift
        return jnp.stack([shifted, shifted], axis=1)
    history_half = reference[None] + jnp.where(history_valid[:, None, None], shift, 0.0)
    current_half = jnp.broadcast_to(reference[None], history_half.shape)
    return jnp.stack([history_half, current_half], axis=1)


class BEVEncoder(nn.Module, kw_only=True):
    """Camera features + history -> BEV features [B, H*W, C] and diagnostics."""

    bev_hw: tuple[int, int] = (50, 50)
    embed_dims: int = 256
    num_heads: int = 8
    ffn_dims: int = 512
    num_encoder_layers: int = 3
    fpn_levels: int = 1
    num_cams: int = 6
    tsa_points: int = 4
    sca_points: int = 8
    num_pillar_heights: int = 4
    sca: str = "local"
    sca_capacity: int = 0
    offsets_from: str = "query_and_history"
    pc_range: Sequence[float] = constants.PC_RANGE
    image_hw: tuple[int, int] = (480, 800)
    dropout: float = 0.1
    dtype: jnp.dtype = jnp.float32
    sca_offset_init_scale: float = 1.0
    legacy_shift: bool = False  # the 2022 release shifts both TSA halves (tsa_reference_points)

    @nn.compact
    def __call__(
        self,
        features: Sequence[jax.Array],
        lidar2img: jax.Array,
        can_bus: jax.Array,
        history: jax.Array,
        history_valid: jax.Array,
        history_shift: jax.Array | None = None,
        deterministic: bool = True,
    ) -> tuple[jax.Array, dict[str, jax.Array]]:
        """features: L levels [B, N, h_l, w_l, C]; lidar2img [B, N, 4, 4]; can_bus [B, 18];
        history [B, H*W, C] (aligned previous BEV); history_valid [B] bool; history_shift
        [B, 2] normalised (x, y) shift of the history's TSA reference points (the
        reference alignment; None = zeros, the exact warp).

        Returns bev [B, H*W, C] (compute dtype) and diagnostics {'sca_overflow': [B] int32,
        'sca_hit_pairs': [B] int32}.
        """
        bev_h, bev_w = self.bev_hw
        c = self.embed_dims
        num_query = bev_h * bev_w
        batch = lidar2img.shape[0]
        if len(features) != self.fpn_levels:
            raise ValueError(f"expected {self.fpn_levels} feature levels, got {len(features)}")

        bev_queries = self.param("bev_embedding", nn.initializers.normal(1.0), (num_query, c))
        query_pos = learned_bev_positions(self, (bev_h, bev_w), c)  # [Q, C]

        xavier = nn.initializers.xavier_uniform()
        ego = nn.Dense(c // 2, kernel_init=xavier, dtype=self.dtype, name="can_bus_mlp_0")(
            can_bus.astype(self.dtype)
        )
        ego = nn.Dense(c, kernel_init=xavier, dtype=self.dtype, name="can_bus_mlp_1")(nn.relu(ego))
        ego = layer_norm("can_bus_norm", self.dtype)(nn.relu(ego))  # [B, C]
        query = bev_queries[None].astype(self.dtype) + ego[:, None, :]
        encoder_query = query  # TSA's current-queue value in every layer (with a history)

        level_embeds = self.param("level_embeds", nn.initializers.normal(1.0), (self.fpn_levels, c))
        cams_embeds = self.param("cams_embeds", nn.initializers.normal(1.0), (self.num_cams, c))
        flat, spatial_shapes = [], []
        for level, feat in enumerate(features):
            _, n, h, w, _ = feat.shape
            if n != self.num_cams:
                raise ValueError(f"features[{level}] has {n} cameras, expected {self.num_cams}")
            spatial_shapes.append((h, w))
            feat = feat.reshape(batch, n, h * w, c).astype(self.dtype)
            feat = feat + cams_embeds[None, :, None, :].astype(self.dtype)
            feat = feat + level_embeds[level][None, None, None, :].astype(self.dtype)
            flat.append(feat)
        features_flat = jnp.concatenate(flat, axis=2)  # [B, N, S, C]

        # Geometry in float32: pillar points projected into every camera of every sample.
        depth = self.num_pillar_heights
        with jax.ensure_compile_time_eval():  # static grid: constants, not traced ops
            pillars = geometry.pillar_points(bev_h, bev_w, self.pc_range, depth).reshape(-1, 3)
        uv, valid = jax.vmap(lambda l2i: geometry.project_to_cameras(pillars, l2i, self.image_hw))(
            lidar2img.astype(jnp.float32)
        )
        reference_cam = uv.reshape(batch, self.num_cams, num_query, depth, 2)
        hit_heights = valid.reshape(batch, self.num_cams, num_query, depth)
        # The hit masks are the same in every layer: compact them once.
        views = gather_hit_views(reference_cam, hit_heights, self.sca_capacity)
        if history_shift is None:
            history_shift = jnp.zeros((batch, 2), jnp.float32)
        reference_tsa = tsa_reference_points(
            (bev_h, bev_w), history_shift, history_valid, self.legacy_shift
        )

        layer_fields = shared_fields(EncoderLayer, self)
        for layer in range(self.num_encoder_layers):
            query = EncoderLayer(**layer_fields, name=f"layers_{layer}")(
                query,
                pos=query_pos,
                history=history,
                encoder_query=encoder_query,
                history_valid=history_valid,
                reference_tsa=reference_tsa,
                bev_hw=(bev_h, bev_w),
                features=features_flat,
                spatial_shapes=spatial_shapes,
                views=views,
                deterministic=deterministic,
            )
        hit_pairs = jnp.sum(jnp.any(hit_heights, axis=-1).astype(jnp.int32), axis=(1, 2))
        return query, {"sca_overflow": views.overflow, "sca_hit_pairs": hit_pairs}
