"""Detection losses of BEVFormer (SPEC 3) with the matching solved inside the graph.

Every decoder layer is matched to the ground truth on its own (DETR style) and gets the
same loss: a sigmoid focal loss over all queries and classes plus an L1 loss on the box
code of the matched queries, both normalised by the number of GT boxes in the *global*
batch. Matching cost per (query, GT): focal cost (weight 2.0) + L1 on the first 8 code
values (weight 0.25); the exact linear assignment comes from
`optax.assignment.hungarian_algorithm`, vmapped per example, on a stop-gradient,
NaN-guarded cost.

Shapes: L decoder layers, B clips, Q object queries, C classes, M padded GT boxes
(`gt_labels == -1` marks padding).

Parallelism. The loss must give the same number and gradients whether the batch lives
on one device, is sharded by `jax.jit` over a mesh, or is split by `jax.pmap`:
- jit + NamedSharding: arrays are global, so a plain sum over B is already the global
  sum. Pass `mesh` so the matcher (a while loop per example) runs per device through
  `jax.shard_map` instead of being left to the SPMD partitioner.
- pmap: pass `axis_name`; the GT count is `lax.psum`-ed over it, so each device returns
  its share of the global loss and the caller sums (psum) losses and gradients.
"""

from __future__ import annotations

import math
from typing import Any

import jax
import jax.numpy as jnp
import ml_collections
import numpy as np
import optax
from jax import lax
from jax.sharding import Mesh, PartitionSpec

from bevjax import constants, geometry

# Cost given to NaN / inf entries of the matching cost (the reference's nan_to_num value).
_NONFINITE_COST = 100.0
# Cost of every (query, padded GT) pair. Any constant works: all padded columns are
# matched to *some* query and the sum of their costs does not depend on which, so the
# optimal assignment of the real columns is unchanged (as long as M <= Q). Their matches
# are then ignored.
_PADDED_GT_COST = 0.0


# ------------------------------------------------------------------------- elementwise
def sigmoid_focal_loss(
    logits: jax.Array, targets: jax.Array, gamma: float = 2.0, alpha: float = 0.25
) -> jax.Array:
    """Elementwise sigmoid focal loss (Lin et al.), as mmdet's `FocalLoss(use_sigmoid)`.

    logits [...], targets [...] in {0, 1} (float) -> loss [...] (not reduced).
    """
    logits = logits.astype(jnp.float32)
    targets = targets.astype(jnp.float32)
    prob = jax.nn.sigmoid(logits)
    cross_entropy = optax.sigmoid_binary_cross_entropy(logits, targets)
    prob_of_wrong = prob * (1.0 - targets) + (1.0 - prob) * targets
    alpha_t = alpha * targets + (1.0 - alpha) * (1.0 - targets)
    return alpha_t * prob_of_wrong**gamma * cross_entropy


def focal_cost(
    logits: jax.Array, gt_labels: jax.Array, gamma: float = 2.0, alpha: float = 0.25
) -> jax.Array:
    """Classification matching cost (mmdet `FocalLossCost`).

    logits [Q, C], gt_labels [M] int (padding allowed, clipped) -> cost [Q, M]:
    the focal loss of calling query q "class of GT m" minus that of calling it background.
    """
    logits = logits.astype(jnp.float32)
    prob = jax.nn.sigmoid(logits)
    # -log(p) = softplus(-x) and -log(1 - p) = softplus(x): stable where p saturates.
    neg_cost = jax.nn.softplus(logits) * (1.0 - alpha) * prob**gamma
    pos_cost = jax.nn.softplus(-logits) * alpha * (1.0 - prob) ** gamma
    labels = jnp.clip(gt_labels, 0, logits.shape[-1] - 1)
    return jnp.take(pos_cost - neg_cost, labels, axis=-1)


def l1_cost(pred_code: jax.Array, gt_code: jax.Array) -> jax.Array:
    """Pairwise L1 distance of box codes: pred_code [Q, K], gt_code [M, K] -> [Q, M]."""
    return jnp.abs(pred_code[:, None, :] - gt_code[None, :, :]).sum(-1)


def gt_box_targets(gt_boxes: jax.Array) -> tuple[jax.Array, jax.Array]:
    """Regression targets of GT boxes.

    gt_boxes [..., 9] (x, y, z, w, l, h, yaw, vx, vy; NaN velocity where unknown) ->
    (code [..., 10] float32 with unknown velocities set to 0 as the reference dataset
    does, finite [...] bool: every code value finite, so the box can be regressed).
    """
    boxes = gt_boxes.astype(jnp.float32)
    velocity = boxes[..., 7:9]
    boxes = jnp.concatenate([boxes[..., :7], jnp.where(jnp.isnan(velocity), 0.0, velocity)], -1)
    code = geometry.encode_boxes(boxes).astype(jnp.float32)
    finite = jnp.all(jnp.isfinite(code), axis=-1)
    return jnp.where(finite[..., None], code, 0.0), finite


# ------------------------------------------------------------------------------ matching
def matching_cost(
    cls_logits: jax.Array,
    box_code: jax.Array,
    gt_code: jax.Array,
    gt_labels: jax.Array,
    loss_config: ml_collections.ConfigDict,
) -> jax.Array:
    """The SPEC 3 matching cost of one example, stop-gradient and NaN-guarded.

    cls_logits [Q, C], box_code [Q, 10], gt_code [M, 10], gt_labels [M] -> cost [Q, M]
    (padded columns hold finite values of no meaning; `assign` replaces them).
    """
    cls_logits = lax.stop_gradient(cls_logits.astype(jnp.float32))
    box_code = lax.stop_gradient(box_code.astype(jnp.float32))
    cost = loss_config.match_cls_weight * focal_cost(
        cls_logits, gt_labels, loss_config.focal_gamma, loss_config.focal_alpha
    ) + loss_config.match_box_weight * l1_cost(box_code[:, :8], gt_code[:, :8])
    return jnp.nan_to_num(
        cost, nan=_NONFINITE_COST, posinf=_NONFINITE_COST, neginf=-_NONFINITE_COST
    )


def assign(cost: jax.Array, gt_valid: jax.Array) -> jax.Array:
    """Optimal one-to-one assignment of GT boxes to queries for one example.

    cost [Q, M] (M <= Q), gt_valid [M] bool -> matched_gt [Q] int32: the index of the GT
    box query q is matched to, -1 for unmatched queries and for matches to padding.
    """
    num_queries, num_gt = cost.shape
    if num_gt > num_queries:
        raise ValueError(f"cost: more GT slots ({num_gt}) than queries ({num_queries})")
    if num_gt == 0:
        return jnp.full((num_queries,), -1, jnp.int32)
    cost = jnp.where(gt_valid[None, :], cost, _PADDED_GT_COST)
    # Rows = GT: the solver then scans M rows (M is the short side, no transpose).
    gt_index, query_index = optax.assignment.hungarian_algorithm(cost.T)
    gt_index = jnp.where(gt_valid[gt_index], gt_index, -1).astype(jnp.int32)
    return jnp.full((num_queries,), -1, jnp.int32).at[query_index].set(gt_index)


def match_layers(cost: jax.Array, gt_valid: jax.Array, mesh: Mesh | None = None) -> jax.Array:
    """`assign` for every layer and example.

    cost [L, B, Q, M], gt_valid [B, M] -> matched_gt [L, B, Q] int32. With `mesh`, the
    batch axis is split over its 'data' axis by `jax.shard_map` so that each device solves
    its own examples.
    """
    per_example = jax.vmap(assign, in_axes=(0, 0))  # over B
    per_layer = jax.vmap(per_example, in_axes=(0, None))  # over L

    if mesh is None or mesh.shape.get("data", 1) == 1:
        return per_layer(cost, gt_valid)
    return jax.shard_map(
        per_layer,
        mesh=mesh,
        in_specs=(PartitionSpec(None, "data"), PartitionSpec("data")),
        out_specs=PartitionSpec(None, "data"),
        check_vma=False,
    )(cost, gt_valid)


# --------------------------------------------------------------------------------- loss
def detection_loss(
    cls_logits: jax.Array,
    box_code: jax.Array,
    gt_boxes: jax.Array,
    gt_labels: jax.Array,
    config: ml_collections.ConfigDict,
    *,
    axis_name: str | None = None,
    mesh: Mesh | None = None,
) -> tuple[jax.Array, dict[str, Any]]:
    """Sum over decoder layers of focal + L1 detection losses (SPEC 3).

    Args:
      cls_logits: [L, B, Q, C] classification logits of every decoder layer.
      box_code: [L, B, Q, 10] box codes (SPEC 3 layout, centres in metres).
      gt_boxes: [B, M, 9] GT boxes in the BEV frame (NaN velocity where unknown).
      gt_labels: [B, M] int class indices, -1 for padding.
      config: the full config; weights are read from `config.train.loss`.
      axis_name: pmap axis to sum the GT count over (None under jit / one device).
      mesh: the jit mesh; the matcher then runs per device over its 'data' axis.

    Returns:
      (loss [], aux) where aux holds per-layer `loss_cls` [L] and `loss_box` [L], the
      global `num_gt` [], and the last layer's `matched_gt` [B, Q] (-1 unmatched).
      Under pmap the loss is this device's share: psum it (and the gradients) over
      `axis_name` to get the global value.
    """
    if cls_logits.ndim != 4:
        raise ValueError(f"cls_logits: expected [L, B, Q, C], got shape {cls_logits.shape}")
    num_layers, batch, num_queries, num_classes = cls_logits.shape
    if box_code.shape != (num_layers, batch, num_queries, 10):
        raise ValueError(
            f"box_code: expected [L, B, Q, 10] = {(num_layers, batch, num_queries, 10)}, "
            f"got {box_code.shape}"
        )
    if gt_boxes.ndim != 3 or gt_boxes.shape[0] != batch or gt_boxes.shape[2] != 9:
        raise ValueError(f"gt_boxes: expected [B={batch}, M, 9], got {gt_boxes.shape}")
    if gt_labels.shape != gt_boxes.shape[:2]:
        raise ValueError(
            f"gt_labels: expected [B, M] = {gt_boxes.shape[:2]}, got {gt_labels.shape}"
        )
    loss_config = config.train.loss
    cls_logits = cls_logits.astype(jnp.float32)
    box_code = box_code.astype(jnp.float32)

    gt_labels = gt_labels.astype(jnp.int32)
    gt_code, gt_finite = gt_box_targets(gt_boxes)  # [B, M, 10], [B, M]
    gt_valid = gt_labels >= 0  # [B, M]

    # Global normaliser: the number of GT boxes (all of them get matched since M <= Q).
    num_gt = gt_valid.sum().astype(jnp.float32)
    if axis_name is not None:
        num_gt = lax.psum(num_gt, axis_name)
    normaliser = jnp.maximum(num_gt, 1.0)

    def example_cost(logits, code, target, labels):  # one layer, one example: [Q, M]
        return matching_cost(logits, code, target, labels, loss_config)

    cost_fn = jax.vmap(jax.vmap(example_cost), in_axes=(0, 0, None, None))  # over B, then L
    cost = cost_fn(cls_logits, box_code, gt_code, gt_labels)  # [L, B, Q, M]
    matched_gt = lax.stop_gradient(match_layers(cost, gt_valid, mesh))  # [L, B, Q]
    is_matched = matched_gt >= 0
    safe_index = jnp.maximum(matched_gt, 0)

    # Classification: one-hot of the matched GT's class, all-zero (background) elsewhere.
    def gather_gt(values: jax.Array) -> jax.Array:  # values [B, M, ...] -> [L, B, Q, ...]
        return jax.vmap(jax.vmap(lambda v, i: v[i]), in_axes=(None, 0))(values, safe_index)

    matched_label = jnp.where(is_matched, gather_gt(gt_labels), -1)  # [L, B, Q]
    targets = jax.nn.one_hot(matched_label, num_classes, dtype=jnp.float32)  # -1 -> zeros
    focal = sigmoid_focal_loss(
        cls_logits, targets, loss_config.focal_gamma, loss_config.focal_alpha
    )
    loss_cls = loss_config.cls_weight * focal.sum((1, 2, 3)) / normaliser  # [L]

    # Box regression on matched queries whose target code is finite.
    target_code = gather_gt(gt_code)  # [L, B, Q, 10]
    box_mask = is_matched & gather_gt(gt_finite)  # [L, B, Q]
    code_weights = jnp.asarray(np.asarray(loss_config.code_weights, np.float32))
    if code_weights.shape != (10,):
        raise ValueError(
            f"config.train.loss.code_weights: expected 10 values, got {code_weights.shape}"
        )
    weights = box_mask[..., None].astype(jnp.float32) * code_weights[None, None, None, :]
    abs_error = jnp.abs(box_code - target_code)
    loss_box = loss_config.box_weight * (abs_error * weights).sum((1, 2, 3)) / normaliser  # [L]

    loss = (loss_cls + loss_box).sum()
    aux = {
        "loss_cls": loss_cls,
        "loss_box": loss_box,
        "num_gt": num_gt,
        "matched_gt": matched_gt[-1],
    }
    return loss, aux


# ------------------------------------------------------------- auxiliary BEV heatmap
def gaussian_radius(length: jax.Array, width: jax.Array, min_overlap: float = 0.1) -> jax.Array:
    """CenterNet's heatmap radius (in cells) of a box `length x width` cells: the
    smallest of the three corner-shift radii at which a shifted box keeps IoU
    `min_overlap` (the formulas as CenterNet / CenterPoint use them)."""
    b1 = length + width
    c1 = width * length * (1.0 - min_overlap) / (1.0 + min_overlap)
    r1 = (b1 + jnp.sqrt(jnp.maximum(b1**2 - 4.0 * c1, 0.0))) / 2.0
    b2 = 2.0 * (length + width)
    c2 = (1.0 - min_overlap) * width * length
    r2 = (b2 + jnp.sqrt(jnp.maximum(b2**2 - 16.0 * c2, 0.0))) / 2.0
    a3 = 4.0 * min_overlap
    b3 = -2.0 * min_overlap * (length + width)
    c3 = (min_overlap - 1.0) * width * length
    r3 = (b3 + jnp.sqrt(jnp.maximum(b3**2 - 4.0 * a3 * c3, 0.0))) / 2.0
    return jnp.minimum(jnp.minimum(r1, r2), r3)


def _centre_cells(
    gt_boxes: jax.Array, gt_labels: jax.Array, bev_hw: tuple[int, int], pc_range
) -> tuple[jax.Array, jax.Array, jax.Array, tuple[float, float]]:
    """The BEV cell holding each GT centre: gt_boxes [B, M, 9], gt_labels [B, M] ->
    (col [B, M], row [B, M] float32, present [B, M] bool: a real box with a finite
    centre and size whose centre is on the grid, (cell_x, cell_y) metres)."""
    height, width = bev_hw
    x0, y0 = float(pc_range[0]), float(pc_range[1])
    cell_x, cell_y = geometry.bev_cell_size((height, width), pc_range)
    boxes = gt_boxes.astype(jnp.float32)
    col = jnp.floor((boxes[..., 0] - x0) / cell_x)
    row = jnp.floor((boxes[..., 1] - y0) / cell_y)
    on_grid = (col >= 0) & (col < width) & (row >= 0) & (row < height)
    present = (gt_labels >= 0) & on_grid & jnp.all(jnp.isfinite(boxes[..., :6]), -1)
    return col, row, present, (cell_x, cell_y)


def heatmap_targets(
    gt_boxes: jax.Array,
    gt_labels: jax.Array,
    bev_hw: tuple[int, int],
    num_classes: int,
    pc_range: tuple[float, ...] = constants.PC_RANGE,
    min_radius: int = 2,
    min_overlap: float = 0.1,
) -> tuple[jax.Array, jax.Array]:
    """CenterPoint-style centre heatmaps of one batch.

    gt_boxes [B, M, 9] (BEV frame), gt_labels [B, M] (-1 padding) ->
    (targets [B, H*W, classes] in [0, 1], num_peaks [] float32). Each GT box whose centre
    lies on the grid puts a Gaussian on its class channel, centred on the cell that holds
    its centre (value 1 there), sigma = (2r + 1) / 6 cells and cut to |dx|, |dy| <= r with
    r = max(min_radius, floor(gaussian_radius(l, w))); overlaps keep the maximum.
    """
    height, width = bev_hw
    boxes = gt_boxes.astype(jnp.float32)
    col, row, present, (cell_x, cell_y) = _centre_cells(boxes, gt_labels, bev_hw, pc_range)
    size_w, size_l = boxes[..., 3] / cell_x, boxes[..., 4] / cell_y
    radius = jnp.maximum(float(min_radius), jnp.floor(gaussian_radius(size_l, size_w, min_overlap)))
    radius = jnp.where(present, radius, 0.0)
    sigma = (2.0 * radius + 1.0) / 6.0

    cols = jnp.arange(width, dtype=jnp.float32)
    rows = jnp.arange(height, dtype=jnp.float32)
    dx = cols[None, None, None, :] - col[..., None, None]  # [B, M, 1, W]
    dy = rows[None, None, :, None] - row[..., None, None]  # [B, M, H, 1]
    r = radius[..., None, None]
    inside = (jnp.abs(dx) <= r) & (jnp.abs(dy) <= r) & present[..., None, None]
    value = jnp.exp(-(dx**2 + dy**2) / (2.0 * sigma[..., None, None] ** 2))
    value = jnp.where(inside, value, 0.0).reshape(*boxes.shape[:2], height * width)  # [B,M,HW]
    one_hot = jax.nn.one_hot(jnp.where(present, gt_labels, -1), num_classes)  # [B, M, C]
    targets = jnp.max(value[..., None] * one_hot[:, :, None, :], axis=1)  # [B, HW, C]
    return targets, present.sum().astype(jnp.float32)


def heatmap_loss(
    logits: jax.Array,
    gt_boxes: jax.Array,
    gt_labels: jax.Array,
    config: ml_collections.ConfigDict,
    *,
    axis_name: str | None = None,
) -> jax.Array:
    """Weighted penalty-reduced focal loss (CenterNet: alpha 2, beta 4) of the auxiliary
    heatmap, normalised by the number of peaks in the global batch.

    logits [B, H*W, classes] from `BEVHeatmapHead`; gt_boxes [B, M, 9]; gt_labels [B, M].
    Returns config.train.loss.heatmap_weight x the loss (this device's share under pmap:
    psum it over `axis_name`).
    """
    m = config.model
    targets, num_peaks = heatmap_targets(
        gt_boxes, gt_labels, tuple(m.bev_hw), logits.shape[-1], tuple(m.pc_range)
    )
    if axis_name is not None:
        num_peaks = lax.psum(num_peaks, axis_name)
    logits = logits.astype(jnp.float32)
    prob = jax.nn.sigmoid(logits)
    log_p, log_not_p = jax.nn.log_sigmoid(logits), jax.nn.log_sigmoid(-logits)
    peak = targets >= 1.0
    pos = -log_p * (1.0 - prob) ** 2
    neg = -log_not_p * prob**2 * (1.0 - targets) ** 4
    total = jnp.where(peak, pos, neg).sum()
    return config.train.loss.heatmap_weight * total / jnp.maximum(num_peaks, 1.0)


def heatmap_velocity_loss(
    velocity: jax.Array,
    gt_boxes: jax.Array,
    gt_labels: jax.Array,
    config: ml_collections.ConfigDict,
    *,
    axis_name: str | None = None,
) -> jax.Array:
    """L1 of the dense velocity at each GT centre's cell (CenterPoint's regression at the
    heatmap peaks), normalised by the number of (box, cell) terms in the global batch.
    With config.train.loss.heatmap_velocity_radius = r > 0, every cell within r of the
    centre's (a (2r + 1)^2 square, cut at the grid's edge) takes the box's velocity too: a
    detection whose peak lands a cell off its object then still reads a trained velocity.

    velocity [B, H*W, 2] from `BEVHeatmapHead`; gt_boxes [B, M, 9] (vx, vy in the BEV
    frame, NaN where unknown: those boxes are left out); gt_labels [B, M].
    Returns config.train.loss.heatmap_velocity_weight x the loss (this device's share
    under pmap: psum it over `axis_name`).
    """
    m = config.model
    height, width = (int(v) for v in m.bev_hw)
    radius = int(config.train.loss.get("heatmap_velocity_radius", 0))
    col, row, present, _ = _centre_cells(gt_boxes, gt_labels, (height, width), m.pc_range)
    target = gt_boxes[..., 7:9].astype(jnp.float32)
    counted = present & jnp.all(jnp.isfinite(target), -1)  # [B, M]
    steps = jnp.arange(-radius, radius + 1, dtype=jnp.float32)
    d_row, d_col = (a.reshape(-1) for a in jnp.meshgrid(steps, steps, indexing="ij"))
    rows = row[..., None] + d_row[None, None]  # [B, M, S]
    cols = col[..., None] + d_col[None, None]
    used = counted[..., None] & (rows >= 0) & (rows < height) & (cols >= 0) & (cols < width)
    cell = jnp.where(used, rows * width + cols, 0).astype(jnp.int32)
    batch, boxes, spots = cell.shape
    predicted = jnp.take_along_axis(
        velocity.astype(jnp.float32), cell.reshape(batch, boxes * spots, 1), axis=1
    ).reshape(batch, boxes, spots, 2)
    error = jnp.abs(predicted - jnp.where(counted[..., None], target, 0.0)[:, :, None]).sum(-1)
    count = used.sum().astype(jnp.float32)
    if axis_name is not None:
        count = lax.psum(count, axis_name)
    total = jnp.where(used, error, 0.0).sum()
    return config.train.loss.heatmap_velocity_weight * total / jnp.maximum(count, 1.0)


def motion_match_loss(
    cost: jax.Array,
    history_gap: jax.Array,
    gt_boxes: jax.Array,
    gt_labels: jax.Array,
    config: ml_collections.ConfigDict,
    *,
    axis_name: str | None = None,
) -> jax.Array:
    """Cross-entropy of the correlation volume at each GT centre's cell against the GT
    displacement since the history's frame (flow supervision of the matching cost, as in
    stereo / flow networks that classify disparity): the target spreads the displacement
    d = (vy, vx) x gap / cell (in cells, clipped to the volume's +-r) bilinearly over the
    four nearest displacement bins, so its mean is d. Normalised by the number of boxes
    counted in the global batch; boxes without a history (gap 0) or a finite velocity
    are left out.

    cost [B, H*W, (2r+1)^2] (`heads.bev_correlation` layout: bin (dy + r) * (2r + 1) +
    dx + r), history_gap [B] s, gt_boxes [B, M, 9], gt_labels [B, M].
    Returns config.train.loss.motion_match_weight x the loss (this device's share under
    pmap: psum it over `axis_name`).
    """
    m = config.model
    height, width = (int(v) for v in m.bev_hw)
    span = int(round(np.sqrt(cost.shape[-1])))
    radius = (span - 1) // 2
    if span * span != cost.shape[-1]:
        raise ValueError(f"cost: expected (2r+1)^2 displacement bins, got {cost.shape[-1]}")
    col, row, present, (cell_x, cell_y) = _centre_cells(
        gt_boxes, gt_labels, (height, width), m.pc_range
    )
    velocity = gt_boxes[..., 7:9].astype(jnp.float32)
    gap = history_gap.astype(jnp.float32)[:, None]  # [B, 1]
    counted = present & jnp.all(jnp.isfinite(velocity), -1) & (gap > 0)  # [B, M]
    velocity = jnp.where(counted[..., None], velocity, 0.0)
    d_row = jnp.clip(velocity[..., 1] * gap / cell_y, -radius, radius)
    d_col = jnp.clip(velocity[..., 0] * gap / cell_x, -radius, radius)
    bins = jnp.arange(-radius, radius + 1, dtype=jnp.float32)
    w_row = jnp.maximum(0.0, 1.0 - jnp.abs(bins[None, None] - d_row[..., None]))  # [B, M, span]
    w_col = jnp.maximum(0.0, 1.0 - jnp.abs(bins[None, None] - d_col[..., None]))
    target = (w_row[..., :, None] * w_col[..., None, :]).reshape(*counted.shape, span * span)
    cell = jnp.where(counted, row * width + col, 0).astype(jnp.int32)
    at_centre = jnp.take_along_axis(cost.astype(jnp.float32), cell[..., None], axis=1)
    error = -(target * jax.nn.log_softmax(at_centre, axis=-1)).sum(-1)  # [B, M]
    count = counted.sum().astype(jnp.float32)
    if axis_name is not None:
        count = lax.psum(count, axis_name)
    total = jnp.where(counted, error, 0.0).sum()
    return config.train.loss.motion_match_weight * total / jnp.maximum(count, 1.0)


def heatmap_box_targets(
    gt_boxes: jax.Array, gt_labels: jax.Array, bev_hw: tuple[int, int], pc_range
) -> tuple[jax.Array, jax.Array, jax.Array]:
    """The dense box targets at each GT centre's cell: gt_boxes [B, M, 9], gt_labels [B, M]
    -> (cell [B, M] int32 flat index row * W + col, targets [B, M, 8] float32, present
    [B, M] bool).

    targets are the SPEC 3 code's first eight slots with (x, y) replaced by the centre's
    offset inside its cell, in cells ([0, 1) each): (offset x, offset y, log w, log l, z,
    log h, sin yaw, cos yaw). `DetectionHead` reads a prediction of this layout back into
    a query's reference and priors.
    """
    width = int(bev_hw[1])
    x0, y0 = float(pc_range[0]), float(pc_range[1])
    boxes = gt_boxes.astype(jnp.float32)
    col, row, present, (cell_x, cell_y) = _centre_cells(boxes, gt_labels, bev_hw, pc_range)
    safe = jnp.where(present[..., None], boxes, 1.0)  # no log of a padding row's size
    code = geometry.encode_boxes(safe)[..., :8]
    offset = jnp.stack(
        [(safe[..., 0] - x0) / cell_x - col, (safe[..., 1] - y0) / cell_y - row], axis=-1
    )
    targets = jnp.concatenate([offset, code[..., 2:]], axis=-1)
    cell = jnp.where(present, row * width + col, 0).astype(jnp.int32)
    return cell, targets, present


def heatmap_box_loss(
    box: jax.Array,
    gt_boxes: jax.Array,
    gt_labels: jax.Array,
    config: ml_collections.ConfigDict,
    *,
    axis_name: str | None = None,
) -> jax.Array:
    """L1 of the dense box code at each GT centre's cell (CenterPoint's regression heads:
    offset, z, log sizes, sin / cos yaw), summed over the 8 slots and normalised by the
    number of such boxes in the global batch.

    box [B, H*W, 8] from `BEVHeatmapHead` (`heatmap_box_targets` layout); gt_boxes
    [B, M, 9]; gt_labels [B, M]. Returns config.train.loss.heatmap_box_weight x the loss
    (this device's share under pmap: psum it over `axis_name`).
    """
    m = config.model
    cell, target, present = heatmap_box_targets(
        gt_boxes, gt_labels, tuple(m.bev_hw), tuple(m.pc_range)
    )
    predicted = jnp.take_along_axis(box.astype(jnp.float32), cell[..., None], axis=1)
    error = jnp.abs(predicted - target).sum(-1)
    count = present.sum().astype(jnp.float32)
    if axis_name is not None:
        count = lax.psum(count, axis_name)
    total = jnp.where(present, error, 0.0).sum()
    return config.train.loss.heatmap_box_weight * total / jnp.maximum(count, 1.0)


# ------------------------------------------------------------------------- segmentation
def dice_loss(logits: jax.Array, targets: jax.Array, smooth: float = 1.0) -> jax.Array:
    """1 - (2 sum(p t) + smooth) / (sum(p) + sum(t) + smooth) over the last axis.

    logits [..., N], targets [..., N] in {0, 1} -> [...] (p = sigmoid(logits)). The
    smoothing term makes an empty target predicted empty cost ~0 instead of 0 / 0.
    """
    prob = jax.nn.sigmoid(logits.astype(jnp.float32))
    targets = targets.astype(jnp.float32)
    overlap = 2.0 * (prob * targets).sum(-1) + smooth
    return 1.0 - overlap / (prob.sum(-1) + targets.sum(-1) + smooth)


def segmentation_loss(
    seg_logits: jax.Array,
    gt_seg: jax.Array,
    config: ml_collections.ConfigDict,
    *,
    axis_name: str | None = None,
) -> jax.Array:
    """Mask loss of the segmentation head, summed over its decoder layers.

    seg_logits [L, B, S, H*W] from `BEVSegmentationHead`; gt_seg [B, S, H, W] (0 / 1, the
    data's BEV masks; row = y, column = x of the BEV frame). Per layer, class and example:
    seg_focal_weight x the sigmoid focal loss averaged over the cells + seg_dice_weight x
    the dice loss; then the mean over classes and the examples of the global batch
    (this device's share under pmap: psum it over `axis_name`).
    """
    layers, batch, classes, cells = seg_logits.shape
    if gt_seg.shape[:2] != (batch, classes) or math.prod(gt_seg.shape[2:]) != cells:
        raise ValueError(
            f"gt_seg must be [B={batch}, S={classes}, H, W] with H*W = {cells}, got {gt_seg.shape}"
        )
    w = config.train.loss
    targets = gt_seg.reshape(1, batch, classes, cells).astype(jnp.float32)
    targets = jnp.broadcast_to(targets, seg_logits.shape)  # the same masks for every layer
    focal = sigmoid_focal_loss(seg_logits, targets).mean(-1)
    dice = dice_loss(seg_logits, targets)
    per_mask = float(w.seg_focal_weight) * focal + float(w.seg_dice_weight) * dice  # [L, B, S]
    num_examples = jnp.asarray(batch, jnp.float32)
    if axis_name is not None:
        num_examples = lax.psum(num_examples, axis_name)
    return per_mask.sum() / (classes * num_examples)
