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

from typing import Any

import jax
import jax.numpy as jnp
import ml_collections
import numpy as np
import optax
from jax import lax
from jax.sharding import Mesh, PartitionSpec

from bevjax import geometry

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
