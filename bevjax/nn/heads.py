"""Detection head (SPEC 3): a DETR decoder over the BEV with iterative box refinement,
the NMS-free top-K decode to the detection contract, and the map segmentation head
(SPEC 4).

Object queries come from one (Q, 2C) table: the first C columns are the positional part,
the rest the content. The initial reference point is sigmoid(Linear(C -> 3)(positional)).
Each decoder layer (self-attention -> LN -> deformable cross-attention on the BEV at the
reference (x, y) -> LN -> FFN -> LN) has its own classification and regression branch;
after every layer the reference is refined in logit space and stop-gradiented.

`query_init='heatmap'` (not in the paper; a training aid for small budgets, like the
auxiliary heatmap head it needs) replaces the table by queries placed at the top-Q peaks
of that head's centre heatmap (two-stage Deformable DETR / CenterFormer style): the
reference starts at the peak cell, the content is the BEV feature there plus an
embedding of the peak's class, the positional part an MLP of the reference.
"""

from __future__ import annotations

from collections.abc import Sequence

import flax.linen as nn
import jax
import jax.numpy as jnp
import numpy as np

from bevjax import constants, geometry
from bevjax.nn.attention import (
    DecoderCrossAttention,
    MultiHeadSelfAttention,
    feed_forward_and_norm,
    layer_norm,
    learned_bev_positions,
)
from bevjax.ops import bilinear_sample

LOGIT_EPS = 1e-5
# Focal-loss prior: sigmoid(bias) = 0.01 at initialisation.
CLS_BIAS_INIT = -4.59511985013459


def inverse_sigmoid(x: jax.Array, eps: float = LOGIT_EPS) -> jax.Array:
    """logit(x) with x clamped to [eps, 1 - eps] (the reference `inverse_sigmoid`)."""
    x = jnp.clip(x, 0.0, 1.0)
    return jnp.log(jnp.maximum(x, eps) / jnp.maximum(1.0 - x, eps))


class DecoderLayer(nn.Module, kw_only=True):
    """query [B, Q, C], pos [B, Q, C], bev [B, H*W, C], reference [B, Q, 2] -> [B, Q, C]."""

    embed_dims: int = 256
    num_heads: int = 8
    ffn_dims: int = 512
    num_points: int = 4
    dropout: float = 0.1
    dtype: jnp.dtype = jnp.float32

    @nn.compact
    def __call__(self, query, pos, bev, bev_hw, reference, deterministic=True):
        c = self.embed_dims
        x = MultiHeadSelfAttention(
            embed_dims=c,
            num_heads=self.num_heads,
            dropout=self.dropout,
            dtype=self.dtype,
            name="self_attn",
        )(query, pos, deterministic)
        x = layer_norm("norm1", self.dtype)(x)
        x = DecoderCrossAttention(
            embed_dims=c,
            num_heads=self.num_heads,
            num_points=self.num_points,
            dropout=self.dropout,
            dtype=self.dtype,
            name="cross_attn",
        )(x, pos, bev, bev_hw, reference, deterministic)
        x = layer_norm("norm2", self.dtype)(x)
        return feed_forward_and_norm(
            x,
            ffn_dims=self.ffn_dims,
            dropout=self.dropout,
            dtype=self.dtype,
            deterministic=deterministic,
        )


class ClassBranch(nn.Module, kw_only=True):
    """Linear, LN, ReLU, Linear, LN, ReLU, Linear(num_classes)."""

    embed_dims: int = 256
    num_classes: int = 10
    dtype: jnp.dtype = jnp.float32

    @nn.compact
    def __call__(self, x):
        for i in range(2):
            x = nn.Dense(self.embed_dims, dtype=self.dtype, name=f"linear{i}")(x)
            x = nn.relu(layer_norm(f"norm{i}", self.dtype)(x))
        bias_init = nn.initializers.constant(CLS_BIAS_INIT)
        return nn.Dense(self.num_classes, bias_init=bias_init, dtype=self.dtype, name="logits")(x)


class RegressionBranch(nn.Module, kw_only=True):
    """Linear, ReLU, Linear, ReLU, Linear(code_size)."""

    embed_dims: int = 256
    code_size: int = 10
    dtype: jnp.dtype = jnp.float32

    @nn.compact
    def __call__(self, x):
        for i in range(2):
            x = nn.relu(nn.Dense(self.embed_dims, dtype=self.dtype, name=f"linear{i}")(x))
        return nn.Dense(self.code_size, dtype=self.dtype, name="code")(x)


def heatmap_peaks(
    heatmap: jax.Array, bev_hw: tuple[int, int], k: int
) -> tuple[jax.Array, jax.Array]:
    """The `k` best local maxima of a centre heatmap, best first.

    heatmap [B, H*W, classes] logits (flat index = row * W + col) -> (cells [B, k] int32
    flat indices, labels [B, k] int32 the peak's class). A cell is a peak where its best
    class score is the maximum of its 3x3 neighbourhood (CenterPoint's max-pool NMS); when
    a map has fewer than `k` peaks the rest are its best other cells. No gradient.
    """
    height, width = bev_hw
    heatmap = jax.lax.stop_gradient(heatmap.astype(jnp.float32))
    best = jnp.max(heatmap, axis=-1)  # [B, H*W]
    labels = jnp.argmax(heatmap, axis=-1).astype(jnp.int32)
    grid = best.reshape(-1, height, width)
    pooled = jax.lax.reduce_window(grid, -jnp.inf, jax.lax.max, (1, 3, 3), (1, 1, 1), "SAME")
    is_peak = (grid >= pooled).reshape(best.shape)
    # Non-peaks rank after every peak (logits are far above -1e4), in their own order.
    rank = jnp.where(is_peak, best, best - 1e4)
    _, cells = jax.lax.top_k(rank, k)
    return cells.astype(jnp.int32), jnp.take_along_axis(labels, cells, axis=1)


class HeatmapQueries(nn.Module, kw_only=True):
    """Object queries at heatmap peaks: bev [B, H*W, C], heatmap [B, H*W, classes] ->
    (query [B, Q, C], query_pos [B, Q, C], reference [B, Q, 3] in [0, 1], cells [B, Q]
    the peaks' flat BEV indices).

    reference (x, y) is the peak cell's centre; z is sigmoid of a learned per-class value
    (0.5, the middle of the z range, at initialisation). The content is a projection of
    the BEV feature at the peak (normalised) plus a learned embedding of the peak's class;
    the positional part is an MLP of the reference (x, y).
    """

    num_queries: int = 900
    embed_dims: int = 256
    num_classes: int = 10
    dtype: jnp.dtype = jnp.float32

    @nn.compact
    def __call__(self, bev: jax.Array, heatmap: jax.Array, bev_hw: tuple[int, int]):
        height, width = bev_hw
        c = self.embed_dims
        cells, labels = heatmap_peaks(heatmap, bev_hw, self.num_queries)  # [B, Q]
        row = (cells // width).astype(jnp.float32)
        col = (cells % width).astype(jnp.float32)
        xy = jnp.stack([(col + 0.5) / width, (row + 0.5) / height], -1)
        z_logit = nn.Embed(self.num_classes, 1, embedding_init=nn.initializers.zeros, name="z")
        reference = jnp.concatenate([xy, jax.nn.sigmoid(z_logit(labels))], -1)

        feature = jnp.take_along_axis(bev, cells[..., None], axis=1).astype(self.dtype)
        content = layer_norm("content_norm", self.dtype)(
            nn.Dense(c, dtype=self.dtype, name="content")(feature)
        )
        query = content + nn.Embed(self.num_classes, c, name="class_embedding")(labels).astype(
            self.dtype
        )
        pos = nn.relu(nn.Dense(c, dtype=self.dtype, name="pos0")(2.0 * xy - 1.0))
        query_pos = nn.Dense(c, dtype=self.dtype, name="pos1")(pos)
        return query, query_pos, reference, cells


class DetectionHead(nn.Module, kw_only=True):
    """bev [B, H*W, C] -> cls_logits [L, B, Q, classes], box_code [L, B, Q, 10] (float32).

    box_code holds the SPEC 3 code with centres (cx, cy, cz) in metres: sigmoid of
    (regression + logit(reference)) scaled to `pc_range`; sizes are log sizes; velocities
    per second as regressed. With `query_init='heatmap'` the queries come from the peaks
    of `heatmap` [B, H*W, classes] (`HeatmapQueries`) instead of the learned table, and
    where the heatmap head also gives `velocity` [B, H*W, 2] (m/s), each query's velocity
    is the dense velocity at its peak plus what its regression branch adds (CenterPoint's
    velocity, refined by the decoder). Likewise where it gives `box` [B, H*W, 8]
    (`losses.heatmap_box_targets` layout): each query's reference sits at its peak's
    regressed centre (offset in the cell, z) and its log sizes and sin / cos yaw are the
    peak's plus what the regression branch adds (Deformable DETR's two-stage proposals).
    """

    num_queries: int = 900
    embed_dims: int = 256
    num_heads: int = 8
    ffn_dims: int = 512
    num_decoder_layers: int = 6
    decoder_points: int = 4
    num_classes: int = 10
    pc_range: Sequence[float] = constants.PC_RANGE
    dropout: float = 0.1
    query_init: str = "learned"  # 'learned' (the paper's table) | 'heatmap'
    dtype: jnp.dtype = jnp.float32

    @nn.compact
    def __call__(
        self,
        bev: jax.Array,
        bev_hw: tuple[int, int],
        deterministic: bool = True,
        heatmap: jax.Array | None = None,
        velocity: jax.Array | None = None,
        box: jax.Array | None = None,
    ):
        batch = bev.shape[0]
        c, q = self.embed_dims, self.num_queries
        lo = jnp.asarray(self.pc_range[:3], jnp.float32)
        extent = jnp.asarray(self.pc_range[3:], jnp.float32) - lo
        prior = None  # [B, Q, 10] the peaks' dense outputs, added to the regression's code
        if self.query_init == "heatmap":
            if heatmap is None:
                raise ValueError("DetectionHead(query_init='heatmap') needs the heatmap logits")
            query, query_pos, reference, cells = HeatmapQueries(
                num_queries=q,
                embed_dims=c,
                num_classes=self.num_classes,
                dtype=self.dtype,
                name="heatmap_queries",
            )(bev, heatmap, bev_hw)
            prior = jnp.zeros((batch, q, 10), jnp.float32)
            if velocity is not None:
                at_peak = jnp.take_along_axis(velocity.astype(jnp.float32), cells[..., None], 1)
                prior = prior.at[..., 8:10].set(at_peak)
            if box is not None:
                peak = jnp.take_along_axis(box.astype(jnp.float32), cells[..., None], axis=1)
                # The reference's (x, y) is the cell's centre: move it to the offset.
                height, width = bev_hw
                cell_size = jnp.asarray([[[1.0 / width, 1.0 / height]]], jnp.float32)
                xy = reference[..., :2] + (peak[..., :2] - 0.5) * cell_size
                z = (peak[..., 4:5] - lo[2]) / extent[2]
                reference = jnp.clip(jnp.concatenate([xy, z], -1), 0.0, 1.0)
                sizes_and_yaw = [2, 3, 5, 6, 7]  # log w, log l, log h, sin, cos
                prior = prior.at[..., sizes_and_yaw].set(peak[..., sizes_and_yaw])
        else:
            table = self.param("query_embedding", nn.initializers.normal(1.0), (q, 2 * c))
            query_pos = jnp.broadcast_to(table[None, :, :c], (batch, q, c)).astype(self.dtype)
            query = jnp.broadcast_to(table[None, :, c:], (batch, q, c)).astype(self.dtype)
            reference = nn.Dense(
                3,
                kernel_init=nn.initializers.xavier_uniform(),
                bias_init=nn.initializers.zeros,
                name="reference_points",
            )(table[:, :c])
            reference = jnp.broadcast_to(jax.nn.sigmoid(reference)[None], (batch, q, 3))

        all_logits, all_codes = [], []
        for layer in range(self.num_decoder_layers):
            query = DecoderLayer(
                embed_dims=c,
                num_heads=self.num_heads,
                ffn_dims=self.ffn_dims,
                num_points=self.decoder_points,
                dropout=self.dropout,
                dtype=self.dtype,
                name=f"layers_{layer}",
            )(query, query_pos, bev, bev_hw, reference[..., :2], deterministic)
            logits = ClassBranch(
                embed_dims=c,
                num_classes=self.num_classes,
                dtype=self.dtype,
                name=f"cls_branches_{layer}",
            )(query)
            code = RegressionBranch(
                embed_dims=c, code_size=10, dtype=self.dtype, name=f"reg_branches_{layer}"
            )(query)
            code = code.astype(jnp.float32)
            if prior is not None:
                code = code + prior
            # Refine in logit space: code slots (0, 1) move (x, y), slot 4 moves z.
            centre_logit = jnp.stack([code[..., 0], code[..., 1], code[..., 4]], -1)
            centre = jax.nn.sigmoid(centre_logit + inverse_sigmoid(reference))  # [B, Q, 3]
            metres = centre * extent[None, None, :] + lo[None, None, :]
            code = jnp.concatenate(
                [metres[..., :2], code[..., 2:4], metres[..., 2:3], code[..., 5:10]], axis=-1
            )
            all_logits.append(logits.astype(jnp.float32))
            all_codes.append(code)
            reference = jax.lax.stop_gradient(centre)
        return jnp.stack(all_logits), jnp.stack(all_codes)


# Heatmap prior: sigmoid(bias) = 0.1 at initialisation (CenterPoint's -2.19).
HEATMAP_BIAS_INIT = -2.19


# The correlation of the history-reading velocity branch: displacements up to 3 cells each
# way (a 12 m/s object between 0.5 s keyframes on the nano grid's 2.05 m cells), keys of
# 32 channels.
MOTION_RADIUS = 3
MOTION_KEY_DIMS = 32
# Initial scale of the heatmap correlation (`motion_match_source='heatmap'`): two
# probability-0.5 peaks in one of 10 classes give a cost of 0.25 / sqrt(10) x 20 = 1.6.
MOTION_HEATMAP_TEMPERATURE = 20.0


def bev_correlation(current: jax.Array, previous: jax.Array, radius: int) -> jax.Array:
    """Local correlation volume of two BEV maps (FlowNet / RAFT's matching cost).

    current, previous [B, H, W, D] -> cost [B, H, W, (2r+1)^2] float32: channel
    k = (dy + r) * (2r + 1) + (dx + r) holds <current[i, j], previous[i - dy, j - dx]> /
    sqrt(D), i.e. how well cell (i, j) now matches the cell it would have come from had it
    moved by (dy, dx) cells (rows, columns) since the previous map; zero outside the map.
    """
    _, height, width, dims = current.shape
    if previous.shape != current.shape:
        raise ValueError(f"previous {previous.shape} must have current's shape {current.shape}")
    padded = jnp.pad(previous, ((0, 0), (radius, radius), (radius, radius), (0, 0)))
    span = 2 * radius + 1
    costs = []
    for dy in range(-radius, radius + 1):
        for dx in range(-radius, radius + 1):
            source = padded[
                :, radius - dy : radius - dy + height, radius - dx : radius - dx + width
            ]
            costs.append(
                jnp.einsum("bhwd,bhwd->bhw", current, source, preferred_element_type=jnp.float32)
            )
    assert len(costs) == span * span
    return jnp.stack(costs, axis=-1) / np.sqrt(dims)


def soft_argmax_displacement(cost: jax.Array, radius: int) -> jax.Array:
    """cost [B, H, W, (2r+1)^2] (`bev_correlation` layout) -> [B, H, W, 2] (dy, dx) in
    cells: the displacement expected under softmax(cost), sub-cell; 0 where the costs are
    equal (e.g. no history)."""
    steps = jnp.arange(-radius, radius + 1, dtype=jnp.float32)
    offsets = jnp.stack(jnp.meshgrid(steps, steps, indexing="ij"), axis=-1).reshape(-1, 2)
    weights = jax.nn.softmax(cost.astype(jnp.float32), axis=-1)
    return (weights @ offsets).astype(cost.dtype)


def displacement_velocity(
    displacement: jax.Array,
    history_rate: jax.Array | None,
    bev_hw: tuple[int, int],
    pc_range: Sequence[float],
) -> jax.Array:
    """displacement [B, H, W, 2] (dy, dx) in cells (`soft_argmax_displacement`),
    history_rate [B] 1/s (None: zeros) -> velocity [B, H, W, 2] (vx, vy) in m/s of the BEV
    frame: columns run along x and rows along y, each cell (x_max - x_min) / W by
    (y_max - y_min) / H metres."""
    cell = jnp.asarray(geometry.bev_cell_size(bev_hw, pc_range), jnp.float32)  # (x, y) m
    if history_rate is None:
        return jnp.zeros(displacement.shape, jnp.float32)
    metres = displacement.astype(jnp.float32)[..., ::-1] * cell[None, None, None]  # (dx, dy) m
    return metres * history_rate.astype(jnp.float32)[:, None, None, None]


# The line search of `velocity_line_match`: 0 to 8 m back along the direction of travel
# in 0.25 m steps (16 m/s over a 0.5 s keyframe gap).
LINE_MATCH_STEP_M = 0.25
LINE_MATCH_SAMPLES = 33
# Its scores are divided by the line's best plus a floor (a typical peak's product is
# 0.1-0.3), so the best sample of a clear match gets a logit near the temperature, while
# a line with nothing on it stays near 0 and the "no match" bin (the branch's own speed)
# wins: e^4 against 33 samples at e^0. Initial values; both are learned.
LINE_MATCH_FLOOR = 0.05
LINE_MATCH_TEMPERATURE = 10.0
LINE_MATCH_NULL_LOGIT = 4.0
# `velocity_line_gate_mps`: the line's direction is the branch's unit direction at every
# speed (the gate, not a shorter line, handles the still ones).
UNIT_DIRECTION_EPS = 1e-6


def line_match_scores(
    now: jax.Array,
    then: jax.Array,
    direction: jax.Array,
    bev_hw: tuple[int, int],
    pc_range: Sequence[float],
    samples: int = LINE_MATCH_SAMPLES,
    step_m: float = LINE_MATCH_STEP_M,
) -> jax.Array:
    """How well each cell's current heatmap matches the previous heatmap at points behind
    it along its direction of travel (a 1-D search, as stereo's along the epipolar line):
    the direction comes from one frame, the match only finds the distance.

    now, then [B, H, W, K] class heatmaps (then: the previous frame's, aligned on this
    grid), direction [B, H, W, 2] (x, y) of travel (any length; the search runs over
    direction x s) -> scores [B, H, W, samples] float32: sum_k now[i, j, k] x
    then(p - s_n direction)[k] with p the cell's centre, s_n = n x step_m metres, and then(.)
    sampled bilinearly (zeros off the map).
    """
    batch, height, width, classes = then.shape
    if now.shape != then.shape or direction.shape != (batch, height, width, 2):
        raise ValueError(
            f"now {now.shape} and then {then.shape} must match, direction "
            f"{direction.shape} must be [B, H, W, 2]"
        )
    cell_x, cell_y = geometry.bev_cell_size((height, width), pc_range)
    distance = jnp.arange(samples, dtype=jnp.float32) * step_m  # [S] metres
    centre_x = (jnp.arange(width, dtype=jnp.float32) + 0.5) / width
    centre_y = (jnp.arange(height, dtype=jnp.float32) + 0.5) / height
    # normalised (x, y) = centre - s direction / extent (extent: cell size x cells)
    back = (
        direction.astype(jnp.float32)[..., None, :] * distance[None, None, None, :, None]
    )  # [B, H, W, S, 2]
    locations = jnp.stack(
        [
            centre_x[None, None, :, None] - back[..., 0] / (cell_x * width),
            centre_y[None, :, None, None] - back[..., 1] / (cell_y * height),
        ],
        axis=-1,
    )
    sampled = jax.vmap(lambda v, loc: bilinear_sample(v, (height, width), loc))(
        then.astype(jnp.float32).reshape(batch, height * width, classes), locations
    )  # [B, H, W, S, K]
    return jnp.einsum("bhwk,bhwsk->bhws", now.astype(jnp.float32), sampled)


def travel_direction(velocity: jax.Array, still_mps: float = 0.1) -> jax.Array:
    """velocity [..., 2] -> the direction of travel [..., 2]: unit length above
    `still_mps`, proportionally shorter below it (a still branch searches no line)."""
    speed = jnp.sqrt(jnp.sum(velocity.astype(jnp.float32) ** 2, -1, keepdims=True) + 1e-12)
    return velocity / jnp.maximum(speed, still_mps)


def line_matched_velocity(
    velocity: jax.Array,
    scores: jax.Array,
    null_logit: jax.Array,
    history_rate: jax.Array | None,
    step_m: float = LINE_MATCH_STEP_M,
    direction: jax.Array | None = None,
) -> jax.Array:
    """The speed of `velocity` measured by the line match (`velocity_line_match`).

    velocity [B, N, 2] m/s (the branch's: its direction, and its speed as the fallback),
    scores [B, N, S] scaled `line_match_scores` (sample n at n x step_m metres back),
    null_logit [] (the "no match" bin's logit), history_rate [B] 1/s (None or 0: no
    history) -> [B, N, 2] m/s: the direction x the distance expected under
    softmax([scores, null]) (the null bin's distance: the branch's speed x the gap) x rate;
    rows without a history keep `velocity`. direction [B, N, 2]: the one the scores were
    searched along (None: `travel_direction(velocity)`).
    """
    batch, cells, _ = velocity.shape
    velocity = velocity.astype(jnp.float32)
    speed = jnp.sqrt(jnp.sum(velocity**2, -1, keepdims=True) + 1e-12)  # [B, N, 1]
    if direction is None:
        direction = travel_direction(velocity)
    logits = jnp.concatenate(
        [scores.astype(jnp.float32), jnp.broadcast_to(null_logit, (batch, cells, 1))], axis=-1
    )
    weights = jax.nn.softmax(logits, axis=-1)
    if history_rate is None:
        history_rate = jnp.zeros((batch,), jnp.float32)
    rate = history_rate.astype(jnp.float32)[:, None, None]  # [B, 1, 1]
    distance = jnp.arange(scores.shape[-1], dtype=jnp.float32) * step_m
    own = speed / jnp.maximum(rate, 1e-6)  # metres over the gap at the branch's speed
    travelled = (weights[..., :-1] * distance[None, None]).sum(-1, keepdims=True)
    travelled = travelled + weights[..., -1:] * own
    return jnp.where(rate > 0, direction * travelled * rate, velocity)


class BEVHeatmapHead(nn.Module, kw_only=True):
    """Auxiliary dense head (not in the paper): per-class object-centre logits on the BEV,
    and optionally each centre cell's velocity.

    bev [B, H*W, C] (flat index = row * W + col) -> {'logits': [B, H*W, num_classes],
    'velocity': [B, H*W, 2] (m/s, BEV frame; with `velocity`), 'box': [B, H*W, 8] (with
    `heatmap_box`: `losses.heatmap_box_targets` layout), 'motion_cost' [B, H*W, (2r+1)^2]
    (with `velocity_correlation`: the `bev_correlation` volume, for
    `losses.motion_match_loss`)}, float32. Each output is
    its own 3x3 conv -> ReLU -> 1x1 conv branch (CenterPoint's separate heads), trained by
    `losses.heatmap_loss`, `losses.heatmap_velocity_loss` and `losses.heatmap_box_loss`.
    It gives every BEV cell a target from the first step, where the DETR head's one-to-one
    matching supervises only ~one query per object; it speeds up early training of small
    models (the nano demo) and is off in the paper presets. The velocity branch makes the
    BEV itself carry motion, which only the history can show.
    """

    num_classes: int = 10
    embed_dims: int = 256
    heatmap_velocity: bool = False
    velocity_from_history: bool = False
    # The velocity branch's inputs under stop_gradient: its loss then trains the branch
    # only, not the BEV the detection reads.
    velocity_detached: bool = False
    # The history-reading branch also gets a local correlation volume between the two maps
    # and its soft-argmax displacement (`bev_correlation`): motion as a matching cost.
    velocity_correlation: bool = False
    # The velocity is the correlation's soft-argmax displacement in metres over the time
    # between the two maps (`history_rate`), plus what the branch's convs add: the
    # matching cost is then trained by the velocity loss itself (GC-Net's soft-argmin
    # regression), and a model starts from the motion it measures.
    velocity_from_displacement: bool = False
    # The branch reads only the history's evidence (the correlation volume and its
    # soft-argmax displacement), not the two maps themselves: the current BEV then reaches
    # the velocity only through how well it matches the previous one, so the branch cannot
    # learn a one-frame prior (the lane's typical speed; docs/temporal_gain.md round 9).
    velocity_history_only: bool = False
    # What the correlation compares: 'bev', a learned 32-d projection of the two maps;
    # 'heatmap', the class heatmaps of the two maps (this head's centre logits applied to
    # the previous BEV too, as sigmoid probabilities under stop_gradient, times a learned
    # temperature): CenterTrack's previous-frame heatmap, matched instead of stacked. The
    # current BEV has the history mixed in by temporal self-attention; its heatmap is
    # trained to peak only where the objects are now.
    motion_match_source: str = "bev"
    # The branch's velocity gives only the direction of travel; the speed is measured by
    # `line_match_scores` between this map's class heatmap and the previous map's (the
    # centre logits applied to each, under stop_gradient): the soft-argmax distance over
    # the line's samples, or the branch's own speed through a learned "no match" bin,
    # over the time between the maps (`history_rate`). Without a history, the branch's
    # velocity as it is.
    velocity_line_match: bool = False
    # With the line match, above 0: the branch's own velocity is an output of its own
    # ('velocity_branch', for its own loss); the line runs along its unit direction under
    # stop_gradient, so the match's loss cannot turn the direction; and cells where the
    # branch is slower than this (m/s) keep the branch's velocity (a still object is not
    # searched for, so the previous frame's peak a cell away cannot give it a speed).
    velocity_line_gate_mps: float = 0.0
    pc_range: Sequence[float] = constants.PC_RANGE
    # A box per centre cell (`losses.heatmap_box_targets` layout), the queries' priors.
    heatmap_box: bool = False
    dtype: jnp.dtype = jnp.float32

    @nn.compact
    def __call__(
        self,
        bev: jax.Array,
        bev_hw: tuple[int, int],
        history: jax.Array | None = None,
        history_rate: jax.Array | None = None,
    ) -> dict[str, jax.Array]:
        """history [B, H*W, C]: the previous BEV aligned on this grid, zeros where there
        is none (read only with `velocity_from_history`; None counts as zeros).
        history_rate [B]: 1 / (seconds between the previous map and this one), 0 where
        there is no history (read only with `velocity_from_displacement`; None counts as
        zeros)."""
        batch, cells, channels = bev.shape
        height, width = bev_hw
        if cells != height * width:
            raise ValueError(
                f"bev: expected {height}x{width} = {height * width} cells, got {cells}"
            )
        x = bev.reshape(batch, height, width, channels).astype(self.dtype)

        def branch(name: str, conv: str, out: int, bias_init=nn.initializers.zeros):
            """The conv -> ReLU -> 1x1 conv branch as a function of its [B, H, W, C] input."""
            hidden = nn.Conv(self.embed_dims, (3, 3), padding=1, dtype=self.dtype, name=conv)
            head = nn.Conv(out, (1, 1), bias_init=bias_init, dtype=self.dtype, name=name)
            return lambda inputs: head(nn.relu(hidden(inputs)))

        def flat(y: jax.Array) -> jax.Array:
            return y.reshape(batch, cells, y.shape[-1]).astype(jnp.float32)

        if self.motion_match_source not in ("bev", "heatmap"):
            raise ValueError(
                f"motion_match_source must be 'bev' or 'heatmap', got {self.motion_match_source!r}"
            )
        # (parameter names 'conv' / 'logits' as before the velocity branch existed)
        centre_logits = branch(
            "logits", "conv", self.num_classes, nn.initializers.constant(HEATMAP_BIAS_INIT)
        )
        logits = centre_logits(x)
        outputs = {"logits": flat(logits)}
        if self.heatmap_velocity and self.velocity_from_history:
            # The current and the aligned previous BEV side by side, then a 3x3 conv and a
            # 3x3 conv of dilation 2: a receptive field of +-3 cells, the displacement of a
            # 12 m/s object between 0.5 s keyframes on the nano grid (2.05 m cells).
            previous = jnp.zeros_like(x) if history is None else history.reshape(x.shape)
            previous = previous.astype(self.dtype)
            if self.velocity_history_only and not self.velocity_correlation:
                raise ValueError(
                    "velocity_history_only reads the correlation volume: set velocity_correlation"
                )
            y = jnp.concatenate([x, previous], axis=-1)
            measured = None
            if self.motion_match_source == "heatmap" or self.velocity_line_match:
                # The class heatmaps of both maps; a zero history (none there) matches
                # nothing, not a uniform background.
                present = jnp.any(previous != 0, axis=(1, 2, 3))[:, None, None, None]
                now = jax.nn.sigmoid(jax.lax.stop_gradient(logits).astype(jnp.float32))
                then = jax.nn.sigmoid(
                    jax.lax.stop_gradient(centre_logits(previous)).astype(jnp.float32)
                )
                then = jnp.where(present, then, 0.0)
            if self.velocity_correlation:
                if self.motion_match_source == "heatmap":
                    log_temperature = self.param(
                        "motion_log_temperature",
                        nn.initializers.constant(np.log(MOTION_HEATMAP_TEMPERATURE)),
                        (),
                    )
                    cost = jnp.exp(log_temperature) * bev_correlation(now, then, MOTION_RADIUS)
                else:
                    # One projection for both maps, no bias: a zero history matches nothing.
                    key = nn.Dense(
                        MOTION_KEY_DIMS, use_bias=False, dtype=self.dtype, name="motion_key"
                    )
                    cost = bev_correlation(key(x), key(previous), MOTION_RADIUS)
                displacement = soft_argmax_displacement(cost, MOTION_RADIUS)  # (dy, dx) cells
                evidence = [cost, displacement]
                y = jnp.concatenate(
                    evidence if self.velocity_history_only else [y, *evidence], axis=-1
                )
                outputs["motion_cost"] = cost.reshape(batch, cells, -1).astype(jnp.float32)
                if self.velocity_from_displacement:
                    measured = displacement_velocity(
                        displacement, history_rate, (height, width), self.pc_range
                    )
            if self.velocity_detached:
                y = jax.lax.stop_gradient(y)
            y = nn.Conv(self.embed_dims, (3, 3), padding=1, dtype=self.dtype, name="motion_conv")(y)
            y = nn.Conv(
                self.embed_dims,
                (3, 3),
                padding=2,
                kernel_dilation=2,
                dtype=self.dtype,
                name="motion_conv_dilated",
            )(nn.relu(y))
            y = nn.Conv(2, (1, 1), dtype=self.dtype, name="velocity")(nn.relu(y))
            velocity = y.reshape(batch, cells, 2).astype(jnp.float32)
            if measured is not None:
                velocity = velocity + measured.reshape(batch, cells, 2)
            if self.velocity_line_match:
                gated = self.velocity_line_gate_mps > 0
                if gated:
                    outputs["velocity_branch"] = velocity
                    direction = travel_direction(
                        jax.lax.stop_gradient(velocity), still_mps=UNIT_DIRECTION_EPS
                    )
                else:
                    direction = travel_direction(velocity)
                scores = line_match_scores(
                    now,
                    then,
                    direction.reshape(batch, height, width, 2),
                    (height, width),
                    self.pc_range,
                ).reshape(batch, cells, -1)
                log_temperature = self.param(
                    "line_log_temperature",
                    nn.initializers.constant(np.log(LINE_MATCH_TEMPERATURE)),
                    (),
                )
                null_logit = self.param(
                    "line_null_logit", nn.initializers.constant(LINE_MATCH_NULL_LOGIT), ()
                )
                scores = scores / (scores.max(-1, keepdims=True) + LINE_MATCH_FLOOR)
                matched = line_matched_velocity(
                    velocity,
                    jnp.exp(log_temperature) * scores,
                    null_logit,
                    history_rate,
                    direction=direction,
                )
                if gated:
                    speed = jnp.sqrt(jnp.sum(velocity**2, -1, keepdims=True))
                    matched = jnp.where(speed > self.velocity_line_gate_mps, matched, velocity)
                velocity = matched
            outputs["velocity"] = velocity
        elif self.heatmap_velocity:
            outputs["velocity"] = flat(branch("velocity", "velocity_conv", 2)(x))
        if self.heatmap_box:
            # Offsets start at the cell's centre, the rest at 0 (1 m sizes, no yaw).
            def box_bias(key, shape, dtype=jnp.float32):
                del key
                return jnp.zeros(shape, dtype).at[:2].set(0.5)

            outputs["box"] = flat(branch("box", "box_conv", 8, box_bias)(x))
        return outputs


# Mask prior sigmoid(bias) = 0.1 at initialisation (most cells are empty in most classes).
_mask_bias_init = nn.initializers.constant(-2.19)


class MaskDecoderLayer(nn.Module, kw_only=True):
    """One layer of the mask decoder: class queries [B, S, C] attend to the BEV keys /
    values [B, H*W, C] with vanilla multi-head attention -> LN -> self-attention -> LN ->
    FFN -> LN. Returns (queries [B, S, C], attention logits [B, heads, S, H*W] float32)."""

    embed_dims: int = 256
    num_heads: int = 8
    ffn_dims: int = 512
    dropout: float = 0.1
    dtype: jnp.dtype = jnp.float32

    @nn.compact
    def __call__(self, query, query_pos, keys, values, deterministic=True):
        c, heads = self.embed_dims, self.num_heads
        split = lambda t: t.reshape(*t.shape[:-1], heads, c // heads)  # noqa: E731
        q = split(nn.Dense(c, dtype=self.dtype, name="q_proj")(query + query_pos))
        k = split(nn.Dense(c, dtype=self.dtype, name="k_proj")(keys))
        v = split(nn.Dense(c, dtype=self.dtype, name="v_proj")(values))
        logits = jnp.einsum("bshd,bnhd->bhsn", q, k).astype(jnp.float32) / np.sqrt(c // heads)
        weights = jax.nn.softmax(logits, axis=-1).astype(self.dtype)
        attended = jnp.einsum("bhsn,bnhd->bshd", weights, v).reshape(query.shape)
        attended = nn.Dense(c, dtype=self.dtype, name="out_proj")(attended)
        query = query + nn.Dropout(self.dropout)(attended, deterministic=deterministic)
        query = layer_norm("norm1", self.dtype)(query)
        query = MultiHeadSelfAttention(
            embed_dims=c, num_heads=heads, dropout=self.dropout, dtype=self.dtype, name="self_attn"
        )(query, query_pos, deterministic)
        query = layer_norm("norm2", self.dtype)(query)
        query = feed_forward_and_norm(
            query,
            ffn_dims=self.ffn_dims,
            dropout=self.dropout,
            dtype=self.dtype,
            deterministic=deterministic,
        )
        return query, logits


class BEVSegmentationHead(nn.Module, kw_only=True):
    """Map segmentation head (paper appendix; SPEC 4): Panoptic SegFormer's mask decoder
    with one fixed, learned query per class.

    bev [B, H*W, C] (flat index = row * W + col) -> mask logits [L, B, S, H*W] float32, one
    set per decoder layer (deep supervision; the last is the prediction), S = num_classes
    in `bevjax.constants.SEG_CLASSES` order.

    The BEV is the keys (plus its own learned positional encoding, as the encoder's) and
    the values. The masks come from the attention maps: layer l's mask logit
    of class s at cell n is a learned 1x1 combination of the attention logits
    q_s . k_n / sqrt(d) of every head of layers 1..l. No classification branch: every query
    is its class.
    """

    seg_classes: int = 5
    embed_dims: int = 256
    num_heads: int = 8
    ffn_dims: int = 512
    seg_layers: int = 2
    dropout: float = 0.1
    dtype: jnp.dtype = jnp.float32

    @nn.compact
    def __call__(
        self, bev: jax.Array, bev_hw: tuple[int, int], deterministic: bool = True
    ) -> jax.Array:
        batch, cells, channels = bev.shape
        height, width = bev_hw
        if cells != height * width or channels != self.embed_dims:
            raise ValueError(
                f"bev: expected [B, {height}x{width}={height * width}, {self.embed_dims}], "
                f"got {bev.shape}"
            )
        pos = learned_bev_positions(self, bev_hw, self.embed_dims)  # [H*W, C]
        values = bev.astype(self.dtype)
        keys = (bev + pos[None]).astype(self.dtype)
        table = self.param(
            "class_queries", nn.initializers.normal(1.0), (self.seg_classes, 2 * channels)
        )
        query_pos = jnp.broadcast_to(table[None, :, :channels], (batch, self.seg_classes, channels))
        query = jnp.broadcast_to(table[None, :, channels:], (batch, self.seg_classes, channels))
        query_pos, query = query_pos.astype(self.dtype), query.astype(self.dtype)
        maps, masks = [], []
        for layer in range(self.seg_layers):
            query, logits = MaskDecoderLayer(
                embed_dims=self.embed_dims,
                num_heads=self.num_heads,
                ffn_dims=self.ffn_dims,
                dropout=self.dropout,
                dtype=self.dtype,
                name=f"layers_{layer}",
            )(query, query_pos, keys, values, deterministic)
            maps.append(logits)
            stacked = jnp.concatenate(maps, axis=1)  # [B, (l + 1) * heads, S, H*W]
            mask = nn.Dense(1, bias_init=_mask_bias_init, dtype=jnp.float32, name=f"mask_{layer}")(
                jnp.moveaxis(stacked, 1, -1)
            )
            masks.append(mask[..., 0])
        return jnp.stack(masks)


def decode_detections(
    cls_logits: jax.Array,
    box_code: jax.Array,
    max_detections: int = 300,
    post_center_range: Sequence[float] = constants.POST_CENTER_RANGE,
    heading_from_motion_mps: float = 0.0,
) -> dict[str, jax.Array]:
    """NMS-free decode of one layer's outputs (use the last).

    cls_logits [B, Q, classes], box_code [B, Q, 10] -> boxes [B, K, 9], scores [B, K],
    labels [B, K] int32, valid [B, K] bool with K = min(max_detections, Q * classes): the top
    K sigmoid scores over queries x classes (label = index % classes, query = index //
    classes); valid marks centres inside `post_center_range`. With
    `heading_from_motion_mps` > 0, boxes faster than that which face away from their own
    velocity are turned around (`geometry.face_direction_of_travel`; not in the paper).
    """
    batch, num_queries, num_classes = cls_logits.shape
    k = min(max_detections, num_queries * num_classes)
    scores = jax.nn.sigmoid(cls_logits.astype(jnp.float32)).reshape(batch, -1)
    top_scores, top_index = jax.lax.top_k(scores, k)
    labels = (top_index % num_classes).astype(jnp.int32)
    query_index = top_index // num_classes
    codes = jnp.take_along_axis(box_code.astype(jnp.float32), query_index[..., None], axis=1)
    boxes = geometry.decode_boxes(codes)
    if heading_from_motion_mps > 0.0:
        boxes = geometry.face_direction_of_travel(boxes, heading_from_motion_mps)
    lo = jnp.asarray(post_center_range[:3], jnp.float32)
    hi = jnp.asarray(post_center_range[3:], jnp.float32)
    valid = jnp.all(
        (boxes[..., :3] >= lo[None, None]) & (boxes[..., :3] <= hi[None, None]), axis=-1
    )
    return {"boxes": boxes, "scores": top_scores, "labels": labels, "valid": valid}
