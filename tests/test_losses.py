"""Detection losses: the in-graph matcher against scipy, loss minimality, gradients, and
equality of the global normalisation under one device, jit sharding and pmap."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest
import scipy.optimize
from jax.sharding import NamedSharding, PartitionSpec

from bevjax import geometry, losses
from bevjax.config import get_config

NUM_LAYERS, NUM_QUERIES, NUM_CLASSES, MAX_GT = 2, 16, 10, 6


@pytest.fixture(scope="module")
def config():
    return get_config("nano")


@pytest.fixture(scope="module")
def jitted_assign():
    return jax.jit(jax.vmap(losses.assign))


def _random_gt(rng, batch, max_gt, num_valid):
    """gt_boxes [B, M, 9], gt_labels [B, M] with num_valid[b] real boxes, then padding."""
    boxes = np.zeros((batch, max_gt, 9), np.float32)
    labels = np.full((batch, max_gt), -1, np.int32)
    for b in range(batch):
        n = num_valid[b]
        boxes[b, :n, 0:2] = rng.uniform(-40, 40, (n, 2))
        boxes[b, :n, 2] = rng.uniform(-2, 1, n)
        boxes[b, :n, 3:6] = rng.uniform(0.5, 5, (n, 3))
        boxes[b, :n, 6] = rng.uniform(-np.pi, np.pi, n)
        boxes[b, :n, 7:9] = rng.uniform(-10, 10, (n, 2))
        labels[b, :n] = rng.integers(0, NUM_CLASSES, n)
    return boxes, labels


def _perfect_prediction(gt_boxes, gt_labels, query_of_gt):
    """Outputs where query query_of_gt[b, m] predicts GT m exactly, all else background."""
    batch = gt_boxes.shape[0]
    code = np.asarray(losses.gt_box_targets(jnp.asarray(gt_boxes))[0])
    logits = np.full((NUM_LAYERS, batch, NUM_QUERIES, NUM_CLASSES), -12.0, np.float32)
    box = np.zeros((NUM_LAYERS, batch, NUM_QUERIES, 10), np.float32)
    box[..., 3] = 1.0  # unmatched queries: some arbitrary box
    for b in range(batch):
        for m in np.flatnonzero(gt_labels[b] >= 0):
            q = query_of_gt[b, m]
            logits[:, b, q, gt_labels[b, m]] = 12.0
            box[:, b, q] = code[b, m]
    return logits, box


# ----------------------------------------------------------------------------- matcher
@pytest.mark.parametrize("num_valid", [6, 4, 1, 0])
def test_assign_matches_scipy_optimum_with_padding(jitted_assign, num_valid):
    """Same optimal total cost as scipy's linear_sum_assignment on the real GT columns."""
    rng = np.random.default_rng(num_valid)
    batch = 5
    cost = rng.normal(size=(batch, NUM_QUERIES, MAX_GT)).astype(np.float32)
    gt_valid = np.zeros((batch, MAX_GT), bool)
    gt_valid[:, :num_valid] = True
    # Padding anywhere, not only at the end.
    gt_valid = np.stack([rng.permutation(row) for row in gt_valid])
    matched = np.asarray(jitted_assign(jnp.asarray(cost), jnp.asarray(gt_valid)))
    for b in range(batch):
        real = np.flatnonzero(gt_valid[b])
        rows, cols = scipy.optimize.linear_sum_assignment(cost[b][:, real])
        expected_total = cost[b][rows, real[cols]].sum()
        queries = np.flatnonzero(matched[b] >= 0)
        # Every real GT matched exactly once, no padded GT matched.
        assert sorted(matched[b][queries].tolist()) == real.tolist()
        total = cost[b][queries, matched[b][queries]].sum()
        np.testing.assert_allclose(total, expected_total, rtol=1e-5, atol=1e-5)


def test_assign_guards_nonfinite_cost(config):
    """NaN logits or boxes give a finite cost, and every real GT still gets a query."""
    rng = np.random.default_rng(1)
    gt_boxes, gt_labels = _random_gt(rng, 1, MAX_GT, [4])
    logits = rng.normal(size=(NUM_QUERIES, NUM_CLASSES)).astype(np.float32)
    box = rng.normal(size=(NUM_QUERIES, 10)).astype(np.float32)
    logits[3] = np.nan
    box[5, 2] = np.inf
    code, _ = losses.gt_box_targets(jnp.asarray(gt_boxes[0]))
    cost = losses.matching_cost(
        jnp.asarray(logits), jnp.asarray(box), code, jnp.asarray(gt_labels[0]), config.train.loss
    )
    assert np.all(np.isfinite(np.asarray(cost)))
    matched = np.asarray(losses.assign(cost, jnp.asarray(gt_labels[0] >= 0)))
    assert sorted(matched[matched >= 0].tolist()) == [0, 1, 2, 3]


# -------------------------------------------------------------------------- elementwise
def test_focal_loss_hand_computed():
    """FL = -alpha_t (1 - p_t)^gamma log p_t on a few values, computed by hand."""
    logits = np.array([-2.0, 0.0, 1.5, 3.0], np.float32)
    targets = np.array([0.0, 1.0, 1.0, 0.0], np.float32)
    p = 1 / (1 + np.exp(-logits.astype(np.float64)))
    p_t = np.where(targets == 1, p, 1 - p)
    alpha_t = np.where(targets == 1, 0.25, 0.75)
    expected = -alpha_t * (1 - p_t) ** 2 * np.log(p_t)
    got = losses.sigmoid_focal_loss(jnp.asarray(logits), jnp.asarray(targets))
    np.testing.assert_allclose(np.asarray(got), expected, rtol=1e-5)


def test_focal_cost_is_focal_loss_difference():
    """Cost[q, m] = FL(q, class_m | positive) - FL(q, class_m | negative)."""
    rng = np.random.default_rng(2)
    logits = rng.normal(size=(5, NUM_CLASSES)).astype(np.float32) * 3
    labels = np.array([0, 9, 3, -1])
    cost = np.asarray(losses.focal_cost(jnp.asarray(logits), jnp.asarray(labels)))
    clipped = np.clip(labels, 0, NUM_CLASSES - 1)
    positive = np.asarray(losses.sigmoid_focal_loss(jnp.asarray(logits), jnp.ones_like(logits)))
    negative = np.asarray(losses.sigmoid_focal_loss(jnp.asarray(logits), jnp.zeros_like(logits)))
    np.testing.assert_allclose(cost, (positive - negative)[:, clipped], rtol=1e-5, atol=1e-6)


def test_nan_velocity_target_is_zero():
    boxes = np.array([[1.0, 2.0, 0.0, 2.0, 4.0, 1.5, 0.3, np.nan, np.nan]], np.float32)
    code, finite = losses.gt_box_targets(jnp.asarray(boxes))
    assert bool(finite[0])
    np.testing.assert_array_equal(np.asarray(code)[0, 8:], [0.0, 0.0])
    np.testing.assert_allclose(
        np.asarray(code)[0],
        np.asarray(geometry.encode_boxes(jnp.asarray(np.nan_to_num(boxes))))[0],
        rtol=1e-6,
    )


# --------------------------------------------------------------------------------- loss
@pytest.fixture(scope="module")
def loss_fn(config):
    return jax.jit(lambda c, b, g, l: losses.detection_loss(c, b, g, l, config))


def test_perfect_prediction_is_minimal(loss_fn):
    """A planted perfect prediction: matched as planted, lower loss than any perturbation."""
    rng = np.random.default_rng(3)
    batch = 3
    gt_boxes, gt_labels = _random_gt(rng, batch, MAX_GT, [6, 3, 0])
    gt_boxes[0, 1, 7:9] = np.nan  # unknown velocity
    query_of_gt = np.stack([rng.permutation(NUM_QUERIES)[:MAX_GT] for _ in range(batch)])
    logits, box = _perfect_prediction(gt_boxes, gt_labels, query_of_gt)
    perfect, aux = loss_fn(logits, box, gt_boxes, gt_labels)
    assert float(aux["num_gt"]) == 9
    matched = np.asarray(aux["matched_gt"])
    for b in range(batch):
        for m in np.flatnonzero(gt_labels[b] >= 0):
            assert matched[b, query_of_gt[b, m]] == m
        assert (matched[b] >= 0).sum() == (gt_labels[b] >= 0).sum()
    assert np.isfinite(float(perfect)) and float(perfect) < 1e-3
    for scale in (0.01, 0.1, 1.0):
        noisy_box = box + scale * rng.normal(size=box.shape).astype(np.float32)
        noisy_logits = logits + 10 * scale * rng.normal(size=logits.shape).astype(np.float32)
        assert float(loss_fn(logits, noisy_box, gt_boxes, gt_labels)[0]) > float(perfect)
        assert float(loss_fn(noisy_logits, box, gt_boxes, gt_labels)[0]) > float(perfect)


def test_gradients_flow(config):
    """Finite, non-zero gradients into logits of every query and box codes of matched ones
    only; none through the matching."""
    rng = np.random.default_rng(4)
    gt_boxes, gt_labels = _random_gt(rng, 2, MAX_GT, [3, 5])
    logits = rng.normal(size=(NUM_LAYERS, 2, NUM_QUERIES, NUM_CLASSES)).astype(np.float32)
    box = rng.normal(size=(NUM_LAYERS, 2, NUM_QUERIES, 10)).astype(np.float32)

    def loss_of(c, b):
        return losses.detection_loss(c, b, gt_boxes, gt_labels, config)

    (_, aux), (grad_cls, grad_box) = jax.jit(
        jax.value_and_grad(loss_of, argnums=(0, 1), has_aux=True)
    )(logits, box)
    grad_cls, grad_box = np.asarray(grad_cls), np.asarray(grad_box)
    assert np.all(np.isfinite(grad_cls)) and np.all(np.isfinite(grad_box))
    assert np.all(np.abs(grad_cls).sum(-1) > 0)  # every query is a positive or a negative
    matched_last = np.asarray(aux["matched_gt"]) >= 0
    box_moves = np.abs(grad_box[-1]).sum(-1) > 0
    np.testing.assert_array_equal(box_moves, matched_last)


def test_global_normalisation_one_device_vs_jit_vs_pmap(config, num_fake_devices):
    """Loss and gradients over a batch of 8 are the same on one device, jit-sharded over
    8 devices (shard_map matcher) and pmap over 8 devices (psum of the GT count)."""
    rng = np.random.default_rng(5)
    batch = 8
    gt_boxes, gt_labels = _random_gt(rng, batch, MAX_GT, [0, 1, 2, 6, 3, 0, 5, 4])
    logits = rng.normal(size=(NUM_LAYERS, batch, NUM_QUERIES, NUM_CLASSES)).astype(np.float32)
    box = rng.normal(size=(NUM_LAYERS, batch, NUM_QUERIES, 10)).astype(np.float32)

    def value_and_grad(mesh=None, axis_name=None):
        def loss_of(c, b, g, l):
            return losses.detection_loss(c, b, g, l, config, mesh=mesh, axis_name=axis_name)[0]

        return jax.value_and_grad(loss_of, argnums=(0, 1))

    loss_1, (gc_1, gb_1) = jax.jit(value_and_grad())(logits, box, gt_boxes, gt_labels)

    mesh = jax.make_mesh(
        (8,), ("data",), axis_types=(jax.sharding.AxisType.Auto,), devices=jax.devices()[:8]
    )
    layer_axis = NamedSharding(mesh, PartitionSpec(None, "data"))
    batch_axis = NamedSharding(mesh, PartitionSpec("data"))
    args = [
        jax.device_put(logits, layer_axis),
        jax.device_put(box, layer_axis),
        jax.device_put(gt_boxes, batch_axis),
        jax.device_put(gt_labels, batch_axis),
    ]
    loss_j, (gc_j, gb_j) = jax.jit(value_and_grad(mesh=mesh))(*args)

    def per_device(c, b, g, l):
        loss, grads = value_and_grad(axis_name="data")(c, b, g, l)
        return jax.lax.psum(loss, "data"), grads

    def split(x, axis):  # [.., B, ..] -> [8, .., B/8, ..]
        return np.stack(np.split(x, 8, axis=axis))

    loss_p, (gc_p, gb_p) = jax.pmap(per_device, axis_name="data", devices=jax.devices()[:8])(
        split(logits, 1), split(box, 1), split(gt_boxes, 0), split(gt_labels, 0)
    )
    gc_p = np.concatenate(list(np.asarray(gc_p)), axis=1)
    gb_p = np.concatenate(list(np.asarray(gb_p)), axis=1)

    np.testing.assert_allclose(float(loss_j), float(loss_1), rtol=1e-5)
    np.testing.assert_allclose(float(loss_p[0]), float(loss_1), rtol=1e-5)
    for got in (gc_j, gc_p):
        np.testing.assert_allclose(np.asarray(got), np.asarray(gc_1), rtol=1e-5, atol=1e-7)
    for got in (gb_j, gb_p):
        np.testing.assert_allclose(np.asarray(got), np.asarray(gb_1), rtol=1e-5, atol=1e-7)


def test_bad_shapes_raise(config):
    with pytest.raises(ValueError, match="box_code"):
        losses.detection_loss(
            jnp.zeros((1, 2, 4, 10)),
            jnp.zeros((1, 2, 4, 9)),
            jnp.zeros((2, 3, 9)),
            jnp.zeros((2, 3), jnp.int32),
            config,
        )
    with pytest.raises(ValueError, match="gt_labels"):
        losses.detection_loss(
            jnp.zeros((1, 2, 4, 10)),
            jnp.zeros((1, 2, 4, 10)),
            jnp.zeros((2, 3, 9)),
            jnp.zeros((2, 4), jnp.int32),
            config,
        )


# ----------------------------------------------------------------- auxiliary heatmap
def test_gaussian_radius_hand_computed():
    """10 x 10 cells at overlap 0.1: r1 = (20 + sqrt(400 - 4 * 90 / 1.1)) / 2 = 14.26,
    r2 = (40 + sqrt(1600 - 16 * 90)) / 2 = 26.32, r3 = (-4 + sqrt(16 + 1.6 * 90)) / 2."""
    radius = float(losses.gaussian_radius(jnp.float32(10.0), jnp.float32(10.0), 0.1))
    np.testing.assert_allclose(radius, (-4.0 + np.sqrt(160.0)) / 2.0, rtol=1e-6)


def test_heatmap_targets_hand_computed():
    """Peaks on the cells that hold the centres, Gaussian values sigma = 5/6 cell around
    them (radius 2 for boxes of a few metres on 2.048 m cells), nothing else."""
    boxes = np.zeros((1, 4, 9), np.float32)
    boxes[0, 0, :6] = (0.5, 0.5, 0.0, 1.9, 4.5, 1.5)  # car: cell (row 25, col 25)
    boxes[0, 1, :6] = (10.0, -20.0, 0.0, 0.7, 0.7, 1.7)  # pedestrian: (15, 29)
    boxes[0, 2, :6] = (60.0, 0.0, 0.0, 2.0, 4.0, 1.5)  # off the grid
    labels = np.array([[0, 8, 0, -1]], np.int32)  # the last one is padding
    targets, num_peaks = losses.heatmap_targets(
        jnp.asarray(boxes), jnp.asarray(labels), (50, 50), 10
    )
    targets = np.asarray(targets).reshape(50, 50, 10)
    assert float(num_peaks) == 2
    sigma = 5.0 / 6.0

    def expected(dy, dx):
        return np.exp(-(dx**2 + dy**2) / (2 * sigma**2)) if max(abs(dx), abs(dy)) <= 2 else 0.0

    want = np.zeros_like(targets)
    for (row, col), channel in (((25, 25), 0), ((15, 29), 8)):
        for dy in range(-3, 4):
            for dx in range(-3, 4):
                want[row + dy, col + dx, channel] = expected(dy, dx)
    np.testing.assert_allclose(targets, want, atol=1e-6)


def test_heatmap_loss_is_minimal_for_the_targets(config):
    """Confident peaks and confident background give ~0 loss; any noise gives more."""
    rng = np.random.default_rng(6)
    gt_boxes, gt_labels = _random_gt(rng, 2, MAX_GT, [4, 2])
    targets, _ = losses.heatmap_targets(
        jnp.asarray(gt_boxes), jnp.asarray(gt_labels), tuple(config.model.bev_hw), NUM_CLASSES
    )
    perfect = np.where(np.asarray(targets) >= 1.0, 12.0, -12.0).astype(np.float32)
    loss_of = jax.jit(lambda logits: losses.heatmap_loss(logits, gt_boxes, gt_labels, config))
    best = float(loss_of(perfect))
    assert best < 1e-3
    for scale in (0.3, 3.0):
        noisy = perfect + scale * rng.normal(size=perfect.shape).astype(np.float32)
        assert float(loss_of(noisy)) > best


def test_heatmap_velocity_loss_hand_computed(config):
    """L1 at the cells holding the centres, averaged over the boxes that count: padding,
    off-grid centres and unknown (NaN) velocities are left out."""
    bev_h, bev_w = config.model.bev_hw
    cell = 102.4 / bev_w
    velocity = np.zeros((1, bev_h * bev_w, 2), np.float32)
    velocity[0, 25 * bev_w + 25] = (3.0, -1.0)  # under box 0
    velocity[0, 15 * bev_w + 29] = (0.5, 0.5)  # under box 1
    boxes = np.zeros((1, 5, 9), np.float32)
    boxes[0, :, 3:6] = (2.0, 4.0, 1.5)
    boxes[0, 0, :2], boxes[0, 0, 7:9] = (0.5 * cell, 0.5 * cell), (1.0, 1.0)  # |2| + |-2|
    boxes[0, 1, :2], boxes[0, 1, 7:9] = (4.5 * cell, -9.5 * cell), (0.0, 0.0)  # 0.5 + 0.5
    boxes[0, 2, :2], boxes[0, 2, 7:9] = (2.0, 2.0), (np.nan, np.nan)  # unknown velocity
    boxes[0, 3, :2], boxes[0, 3, 7:9] = (60.0, 0.0), (5.0, 5.0)  # off the grid
    labels = np.array([[0, 8, 0, 0, -1]], np.int32)  # the last one is padding
    loss = losses.heatmap_velocity_loss(
        jnp.asarray(velocity), jnp.asarray(boxes), jnp.asarray(labels), config
    )
    weight = config.train.loss.heatmap_velocity_weight
    np.testing.assert_allclose(float(loss), weight * (4.0 + 1.0) / 2, rtol=1e-6)


def test_heatmap_velocity_loss_radius_hand_computed(config):
    """heatmap_velocity_radius=1: the 3x3 cells around each centre cell take its velocity,
    cut at the grid's edge, and the loss averages over those (box, cell) terms."""
    config = config.copy_and_resolve_references()
    config.train.loss.heatmap_velocity_radius = 1
    bev_h, bev_w = config.model.bev_hw
    cell = 102.4 / bev_w
    velocity = np.zeros((1, bev_h * bev_w, 2), np.float32)
    velocity[0, 25 * bev_w + 25] = (3.0, -1.0)  # the centre cell of box 0
    boxes = np.zeros((1, 2, 9), np.float32)
    boxes[0, :, 3:6] = (2.0, 4.0, 1.5)
    boxes[0, 0, :2], boxes[0, 0, 7:9] = (0.5 * cell, 0.5 * cell), (1.0, 1.0)
    # box 1 in the corner cell (row 0, col 0): 4 of its 9 cells are on the grid
    boxes[0, 1, :2], boxes[0, 1, 7:9] = (-51.2 + 0.5 * cell, -51.2 + 0.5 * cell), (0.5, 0.0)
    labels = np.array([[0, 0]], np.int32)
    loss = losses.heatmap_velocity_loss(
        jnp.asarray(velocity), jnp.asarray(boxes), jnp.asarray(labels), config
    )
    # box 0: centre |3 - 1| + |-1 - 1| = 4, eight neighbours 2 each; box 1: 4 x 0.5
    weight = config.train.loss.heatmap_velocity_weight
    np.testing.assert_allclose(float(loss), weight * (4.0 + 8 * 2.0 + 4 * 0.5) / 13, rtol=1e-6)


def test_heatmap_box_loss_hand_computed(config):
    """Targets at the cells holding the centres: the centre's offset inside its cell, log
    sizes, z, sin / cos yaw; the loss is the L1 sum over the 8 slots, averaged over the
    boxes on the grid (padding and off-grid centres left out), and 0 at the targets."""
    bev_h, bev_w = config.model.bev_hw
    cell = 102.4 / bev_w
    boxes = np.zeros((1, 3, 9), np.float32)
    boxes[0, 0, :7] = (0.25 * cell, -9.75 * cell, -0.5, 2.0, 4.0, 1.5, 0.3)
    boxes[0, 1, :7] = (60.0, 0.0, 0.0, 2.0, 4.0, 1.5, 0.0)  # off the grid
    labels = np.array([[0, 0, -1]], np.int32)  # the last one is padding
    flat, targets, present = losses.heatmap_box_targets(
        jnp.asarray(boxes), jnp.asarray(labels), (bev_h, bev_w), config.model.pc_range
    )
    assert np.asarray(present).tolist() == [[True, False, False]]
    assert int(flat[0, 0]) == 15 * bev_w + 25  # row 15 (y = -9.75 cells), col 25
    want = (0.25, 0.25, np.log(2.0), np.log(4.0), -0.5, np.log(1.5), np.sin(0.3), np.cos(0.3))
    np.testing.assert_allclose(np.asarray(targets)[0, 0], want, atol=1e-5)
    box = np.zeros((1, bev_h * bev_w, 8), np.float32)
    box[0, int(flat[0, 0])] = np.asarray(targets)[0, 0]
    loss_of = jax.jit(lambda b: losses.heatmap_box_loss(b, boxes, labels, config))
    assert float(loss_of(jnp.asarray(box))) < 1e-6
    box[0, int(flat[0, 0]), 2] += 0.5  # log w off by 0.5
    box[0, int(flat[0, 0]), 6] -= 0.25  # sin yaw off by 0.25
    weight = config.train.loss.heatmap_box_weight
    np.testing.assert_allclose(float(loss_of(jnp.asarray(box))), weight * 0.75, rtol=1e-5)


def test_segmentation_loss_hand_computed(config):
    """Per layer, class and example: focal averaged over cells + dice (numpy, written out),
    then the mean over classes and examples, summed over layers."""
    rng = np.random.default_rng(5)
    layers, batch, classes, height, width = 2, 3, 5, 4, 3
    logits = rng.normal(size=(layers, batch, classes, height * width)).astype(np.float32)
    gt = rng.integers(0, 2, (batch, classes, height, width)).astype(np.uint8)
    gt[0, 1] = 0  # an empty mask: dice falls back on the smoothing term
    t = gt.reshape(batch, classes, -1).astype(np.float64)
    p = 1.0 / (1.0 + np.exp(-logits.astype(np.float64)))
    ce = -(t * np.log(p) + (1 - t) * np.log(1 - p))
    p_wrong = np.where(t == 1, 1 - p, p)
    alpha = np.where(t == 1, 0.25, 0.75)
    focal = (alpha * p_wrong**2 * ce).mean(-1)
    dice = 1 - (2 * (p * t).sum(-1) + 1) / (p.sum(-1) + t.sum(-1) + 1)
    w = config.train.loss
    expected = (w.seg_focal_weight * focal + w.seg_dice_weight * dice).sum() / (classes * batch)
    loss = losses.segmentation_loss(jnp.asarray(logits), jnp.asarray(gt), config)
    np.testing.assert_allclose(float(loss), expected, rtol=1e-5)
    # Confident correct masks cost ~0; the same confidence on the wrong side costs a lot.
    sure = np.where(t[None] == 1, 12.0, -12.0).astype(np.float32)
    assert float(losses.segmentation_loss(jnp.asarray(sure), jnp.asarray(gt), config)) < 1e-3
    assert float(losses.segmentation_loss(jnp.asarray(-sure), jnp.asarray(gt), config)) > 1.0
    with pytest.raises(ValueError, match="gt_seg"):
        losses.segmentation_loss(jnp.asarray(logits), jnp.asarray(gt[:, :4]), config)


def _motion_match_reference(cost, gap, boxes, labels, bev_hw, radius, weight):
    """Box by box, bin by bin: the bilinear target of the clipped displacement against
    log_softmax of the volume at the centre cell."""
    height, width = bev_hw
    cell_x, cell_y = 102.4 / width, 102.4 / height
    span = 2 * radius + 1
    terms = []
    for b in range(boxes.shape[0]):
        for m in range(boxes.shape[1]):
            box = boxes[b, m]
            if labels[b, m] < 0 or gap[b] <= 0 or not np.all(np.isfinite(box[7:9])):
                continue
            col = int(np.floor((box[0] + 51.2) / cell_x))
            row = int(np.floor((box[1] + 51.2) / cell_y))
            if not (0 <= col < width and 0 <= row < height):
                continue
            d_row = np.clip(box[8] * gap[b] / cell_y, -radius, radius)
            d_col = np.clip(box[7] * gap[b] / cell_x, -radius, radius)
            logits = cost[b, row * width + col].astype(np.float64)
            log_p = logits - np.log(np.sum(np.exp(logits - logits.max()))) - logits.max()
            ce = 0.0
            for i, dy in enumerate(range(-radius, radius + 1)):
                for j, dx in enumerate(range(-radius, radius + 1)):
                    w = max(0.0, 1 - abs(dy - d_row)) * max(0.0, 1 - abs(dx - d_col))
                    ce -= w * log_p[i * span + j]
            terms.append(ce)
    return weight * (np.sum(terms) / max(len(terms), 1))


def test_motion_match_loss_matches_a_slow_reference(config):
    """Between-bin, clipped and backward displacements; padding, unknown velocity and a
    frame without history (gap 0) left out; against a box-by-box loop."""
    config = config.copy_and_resolve_references()
    config.model.bev_hw = (10, 12)
    config.train.loss.motion_match_weight = 0.5
    rng = np.random.default_rng(0)
    cost = rng.normal(size=(2, 120, 49)).astype(np.float32)
    boxes = np.zeros((2, 5, 9), np.float32)
    boxes[..., 3:6] = (2.0, 4.0, 1.5)
    boxes[0, :, :2] = [(3.0, 4.0), (-20.0, 30.0), (40.0, -45.0), (0.0, 0.0), (5.0, 5.0)]
    boxes[0, :, 7:9] = [(25.0, -7.0), (100.0, 3.0), (-12.0, -30.0), (np.nan, np.nan), (1, 1)]
    boxes[1, :, :2], boxes[1, :, 7:9] = (1.0, 1.0), (10.0, 0.0)
    labels = np.array([[0, 1, 8, 0, -1], [0, 0, 0, 0, 0]], np.int32)
    gap = np.array([0.5, 0.0], np.float32)  # example 1 has no history
    got = losses.motion_match_loss(cost, gap, boxes, labels, config)
    want = _motion_match_reference(cost, gap, boxes, labels, (10, 12), 3, 0.5)
    assert float(got) == pytest.approx(want, rel=1e-5)
    assert want > 0


def test_motion_match_loss_is_minimal_at_the_target(config):
    """A volume whose softmax is the bilinear target has the least loss: here a motion of
    exactly one cell to the right, for which a sharp logit at that bin gives ~0."""
    config = config.copy_and_resolve_references()
    config.train.loss.motion_match_weight = 1.0
    bev_h, bev_w = config.model.bev_hw
    cell = 102.4 / bev_w
    boxes = np.zeros((1, 1, 9), np.float32)
    boxes[0, 0, 3:6] = (2.0, 4.0, 1.5)
    boxes[0, 0, :2], boxes[0, 0, 7:9] = (0.5 * cell, 0.5 * cell), (cell / 0.5, 0.0)
    cost = np.zeros((1, bev_h * bev_w, 49), np.float32)
    centre = (bev_h // 2) * bev_w + bev_w // 2
    cost[0, centre, 3 * 7 + 4] = 50.0  # dy = 0, dx = +1
    loss = losses.motion_match_loss(
        cost, np.array([0.5], np.float32), boxes, np.zeros((1, 1), np.int32), config
    )
    assert float(loss) < 1e-6
    cost[0, centre, 3 * 7 + 2] = 60.0  # dx = -1 now wins: the loss is large
    loss = losses.motion_match_loss(
        cost, np.array([0.5], np.float32), boxes, np.zeros((1, 1), np.int32), config
    )
    assert float(loss) > 9.0
