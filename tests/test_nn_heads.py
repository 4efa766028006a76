"""The map segmentation head (SPEC 4): masks from the attention maps of class queries."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from bevjax.nn.heads import BEVSegmentationHead

HW, C, HEADS = (4, 5), 8, 2


@pytest.fixture(scope="module")
def head_and_variables():
    head = BEVSegmentationHead(
        seg_classes=5, embed_dims=C, num_heads=HEADS, ffn_dims=16, seg_layers=2, dropout=0.0
    )
    bev = jnp.zeros((2, HW[0] * HW[1], C))
    return head, head.init(jax.random.key(0), bev, HW)


def test_first_mask_is_a_combination_of_the_attention_logits(head_and_variables):
    """Layer 0's mask logit at cell n is w . (q_s . k_n / sqrt(d))_heads + b, with
    q = W_q (query + query_pos), k = W_k (bev + [row_embed | col_embed]); numpy reference."""
    head, variables = head_and_variables
    bev = np.random.default_rng(0).normal(size=(2, HW[0] * HW[1], C)).astype(np.float32)
    masks = np.asarray(head.apply(variables, jnp.asarray(bev), HW))
    assert masks.shape == (2, 2, 5, HW[0] * HW[1])
    p = jax.tree.map(lambda x: np.asarray(x, np.float64), variables["params"])
    rows, cols = p["positional_row"], p["positional_col"]  # the encoder's encoding
    pos = np.concatenate(
        [np.repeat(cols[None], HW[0], 0), np.repeat(rows[:, None], HW[1], 1)], -1
    ).reshape(-1, C)
    table = p["class_queries"]
    layer = p["layers_0"]
    q = (table[:, C:] + table[:, :C]) @ layer["q_proj"]["kernel"] + layer["q_proj"]["bias"]
    k = (bev + pos) @ layer["k_proj"]["kernel"] + layer["k_proj"]["bias"]  # [B, N, C]
    d = C // HEADS
    logits = np.stack(
        [
            np.einsum("sd,bnd->bsn", q[:, h * d : (h + 1) * d], k[..., h * d : (h + 1) * d])
            for h in range(HEADS)
        ],
        -1,
    ) / np.sqrt(d)  # [B, S, N, heads]
    expected = logits @ p["mask_0"]["kernel"][:, 0] + p["mask_0"]["bias"][0]
    np.testing.assert_allclose(masks[0], expected, rtol=1e-4, atol=1e-4)


def test_examples_are_independent_and_gradients_reach_the_bev(head_and_variables):
    head, variables = head_and_variables
    r = np.random.default_rng(1)
    bev = r.normal(size=(2, HW[0] * HW[1], C)).astype(np.float32)
    both = np.asarray(head.apply(variables, jnp.asarray(bev), HW))
    other = bev.copy()
    other[1] = r.normal(size=other[1].shape)
    changed = np.asarray(head.apply(variables, jnp.asarray(other), HW))
    np.testing.assert_allclose(changed[:, 0], both[:, 0], rtol=1e-6, atol=1e-6)
    assert not np.allclose(changed[:, 1], both[:, 1])
    grad = jax.grad(lambda x: jnp.sum(head.apply(variables, x, HW)[-1, :, 2]))(jnp.asarray(bev))
    assert np.all(np.abs(np.asarray(grad)).sum(-1) > 0)  # every cell influences the masks
    with pytest.raises(ValueError, match="bev"):
        head.apply(variables, jnp.asarray(bev[:, :-1]), HW)


# ------------------------------------------------------------ heatmap-placed queries
def test_heatmap_peaks_by_hand():
    """Local maxima of the best class score (3x3), best first; the class is the peak's
    argmax; with fewer peaks than asked, the best other cells follow."""
    from bevjax.nn.heads import heatmap_peaks

    h, w, k = 4, 5, 3
    heat = np.full((1, h * w, 2), -5.0, np.float32)
    heat[0, 1 * w + 1, 0] = 3.0  # peak of class 0 at (row 1, col 1)
    heat[0, 1 * w + 2, 1] = 2.0  # neighbour of it: not a peak
    heat[0, 3 * w + 4, 1] = 1.0  # peak of class 1 at the corner (row 3, col 4)
    cells, labels = heatmap_peaks(jnp.asarray(heat), (h, w), k)
    cells, labels = np.asarray(cells)[0], np.asarray(labels)[0]
    assert cells[:2].tolist() == [1 * w + 1, 3 * w + 4]
    assert labels[:2].tolist() == [0, 1]
    # Cells of the flat -5 background equal their neighbourhood's maximum, so they count
    # as peaks and rank above the non-peak (1, 2) despite its higher score.
    assert heat[0, cells[2]].max() == -5.0
    # On a rising background only the two real peaks remain; the best other cell, (1, 2),
    # fills the third slot.
    ramp = -5.0 + 1e-3 * np.arange(h * w, dtype=np.float32)[None, :, None]
    cells, _ = heatmap_peaks(jnp.asarray(np.maximum(heat, ramp)), (h, w), k)
    assert np.asarray(cells)[0].tolist() == [1 * w + 1, 3 * w + 4, 1 * w + 2]


def test_heatmap_queries_sit_at_the_peaks_and_gradients_reach_the_bev():
    from bevjax.nn.heads import DetectionHead, HeatmapQueries

    h, w, c, q = 6, 6, 16, 4
    head = DetectionHead(
        num_queries=q,
        embed_dims=c,
        num_heads=2,
        ffn_dims=32,
        num_decoder_layers=1,
        num_classes=3,
        query_init="heatmap",
    )
    rng = np.random.default_rng(0)
    bev = jnp.asarray(rng.normal(size=(2, h * w, c)), jnp.float32)
    heat = np.full((2, h * w, 3), -4.0, np.float32)
    peaks = [[7, 20, 33, 11], [0, 14, 27, 35]]  # flat cells, no two adjacent
    for b, cells in enumerate(peaks):
        for rank, cell in enumerate(cells):
            heat[b, cell, rank % 3] = 5.0 - rank
    variables = head.init(jax.random.key(0), bev, (h, w), True, jnp.asarray(heat))
    assert "query_embedding" not in variables["params"]  # no learned table in this mode

    # The placement, through the query module with the head's own parameters.
    module = HeatmapQueries(num_queries=q, embed_dims=c, num_classes=3)
    params = {"params": variables["params"]["heatmap_queries"]}
    _, _, reference, _ = module.apply(params, bev, jnp.asarray(heat), (h, w))
    for b, cells in enumerate(peaks):
        rows, cols = np.divmod(np.asarray(cells), w)
        np.testing.assert_allclose(np.asarray(reference)[b, :, 0], (cols + 0.5) / w, atol=1e-6)
        np.testing.assert_allclose(np.asarray(reference)[b, :, 1], (rows + 0.5) / h, atol=1e-6)
    np.testing.assert_allclose(np.asarray(reference)[..., 2], 0.5)  # z prior at init

    def loss(bev):
        logits, code = head.apply(variables, bev, (h, w), True, jnp.asarray(heat))
        return jnp.sum(logits**2) + jnp.sum(code**2)

    grad = np.asarray(jax.grad(loss)(bev))
    assert np.all(np.isfinite(grad))
    assert np.abs(grad[0, peaks[0]]).sum() > 0  # the content read at the peaks trains


def test_heatmap_queries_start_from_the_dense_velocity_at_their_peak():
    """With a dense velocity, each query's velocity is that of its peak cell plus the
    regression: shifting the dense velocity field by a constant shifts every output
    velocity by it, and nothing else."""
    from bevjax.nn.heads import DetectionHead

    h, w, c = 5, 5, 8
    head = DetectionHead(
        num_queries=3, embed_dims=c, num_heads=2, ffn_dims=16, num_decoder_layers=2,
        num_classes=2, query_init="heatmap",
    )  # fmt: skip
    rng = np.random.default_rng(1)
    bev = jnp.asarray(rng.normal(size=(1, h * w, c)), jnp.float32)
    heat = jnp.asarray(rng.normal(size=(1, h * w, 2)), jnp.float32)
    velocity = jnp.asarray(rng.normal(size=(1, h * w, 2)), jnp.float32)
    variables = head.init(jax.random.key(0), bev, (h, w), True, heat, velocity)
    _, code = head.apply(variables, bev, (h, w), True, heat, velocity)
    _, shifted = head.apply(
        variables, bev, (h, w), True, heat, velocity + jnp.array([[[2.0, -1.0]]])
    )
    np.testing.assert_allclose(
        shifted[..., 8:10] - code[..., 8:10],
        np.broadcast_to([2.0, -1.0], code[..., 8:10].shape),
        atol=1e-5,
    )
    np.testing.assert_allclose(shifted[..., :8], code[..., :8], atol=1e-6)


def test_motion_velocity_reads_the_history_locally():
    """With `velocity_from_history` the velocity branch sees the previous BEV beside the
    current one: a change of the history at one cell moves the velocity only within the
    branch's receptive field (+-3 cells: a 3x3 conv, then a 3x3 of dilation 2), leaves the
    centre logits alone, and no history is the same as a zero history."""
    from bevjax.nn.heads import BEVHeatmapHead

    h, w, c = 9, 9, 4
    head = BEVHeatmapHead(num_classes=2, embed_dims=c, heatmap_velocity=True,
                          velocity_from_history=True)  # fmt: skip
    rng = np.random.default_rng(0)
    bev = jnp.asarray(rng.normal(size=(2, h * w, c)), jnp.float32)
    history = jnp.asarray(rng.normal(size=(2, h * w, c)), jnp.float32)
    variables = head.init(jax.random.key(0), bev, (h, w), history)
    out = head.apply(variables, bev, (h, w), history)
    poked = history.at[0, 4 * w + 4].add(10.0)  # example 0, cell (row 4, col 4)
    moved = head.apply(variables, bev, (h, w), poked)
    np.testing.assert_array_equal(moved["logits"], out["logits"])
    changed = np.abs(np.asarray(moved["velocity"] - out["velocity"])).max(-1) > 1e-6
    rows, cols = np.nonzero(changed[0].reshape(h, w))
    assert changed[0].any() and not changed[1].any()
    assert np.abs(rows - 4).max() <= 3 and np.abs(cols - 4).max() <= 3
    assert np.abs(rows - 4).max() == 3  # the dilated conv reaches 3 cells away
    none = head.apply(variables, bev, (h, w), None)
    zero = head.apply(variables, bev, (h, w), jnp.zeros_like(history))
    np.testing.assert_array_equal(none["velocity"], zero["velocity"])


def test_detached_motion_velocity_does_not_train_the_bev():
    """`velocity_detached`: the velocity branch's loss reaches its own weights but neither
    the BEV nor the history; the centre logits still train the BEV."""
    from bevjax.nn.heads import BEVHeatmapHead

    h, w, c = 4, 4, 4
    head = BEVHeatmapHead(num_classes=2, embed_dims=c, heatmap_velocity=True,
                          velocity_from_history=True, velocity_detached=True)  # fmt: skip
    rng = np.random.default_rng(0)
    bev = jnp.asarray(rng.normal(size=(1, h * w, c)), jnp.float32)
    history = jnp.asarray(rng.normal(size=(1, h * w, c)), jnp.float32)
    variables = head.init(jax.random.key(0), bev, (h, w), history)

    def part(key, params, bev, history):
        return head.apply({"params": params}, bev, (h, w), history)[key].sum()

    params = variables["params"]
    g_params, g_bev, g_hist = jax.grad(part, argnums=(1, 2, 3))("velocity", params, bev, history)
    assert not np.asarray(g_bev).any() and not np.asarray(g_hist).any()
    assert np.asarray(g_params["motion_conv"]["kernel"]).any()
    assert np.asarray(jax.grad(part, argnums=2)("logits", params, bev, history)).any()


def test_heatmap_box_prior_round_trips_the_gt_boxes():
    """With the dense box branch's output equal to its targets and the decoder's
    regression zeroed, every layer decodes exactly the GT box at each peak: the reference
    sits at the regressed centre (cell + offset, z) and sizes and yaw are the priors."""
    from bevjax import constants, geometry, losses
    from bevjax.nn.heads import DetectionHead

    h, w, c = 8, 8, 8
    boxes = np.zeros((1, 3, 9), np.float32)
    boxes[0, 0] = (3.1, -20.7, -0.4, 1.9, 4.6, 1.7, 0.6, 0.0, 0.0)
    boxes[0, 1] = (-31.0, 14.2, 0.8, 0.7, 0.7, 1.8, -2.5, 0.0, 0.0)
    boxes[0, 2] = (40.3, 40.9, -1.2, 2.5, 0.5, 1.0, 1.6, 0.0, 0.0)
    labels = jnp.asarray([[0, 1, 2]], jnp.int32)
    cell, targets, present = losses.heatmap_box_targets(
        jnp.asarray(boxes), labels, (h, w), constants.PC_RANGE
    )
    assert bool(np.all(present))
    box_map = np.zeros((1, h * w, 8), np.float32)
    heat = np.full((1, h * w, 3), -4.0, np.float32)
    for k, flat in enumerate(np.asarray(cell)[0]):
        box_map[0, flat] = np.asarray(targets)[0, k]
        heat[0, flat, k] = 5.0 - k
    head = DetectionHead(
        num_queries=3, embed_dims=c, num_heads=2, ffn_dims=16, num_decoder_layers=2,
        num_classes=3, query_init="heatmap",
    )  # fmt: skip
    bev = jnp.asarray(np.random.default_rng(0).normal(size=(1, h * w, c)), jnp.float32)
    args = (bev, (h, w), True, jnp.asarray(heat), None, jnp.asarray(box_map))
    variables = head.init(jax.random.key(0), *args)
    params = {
        name: jax.tree.map(jnp.zeros_like, tree) if name.startswith("reg_branches") else tree
        for name, tree in variables["params"].items()
    }
    _, code = head.apply({"params": params}, *args)  # [L, 1, Q, 10]
    decoded = np.asarray(geometry.decode_boxes(code))
    for layer in range(2):
        np.testing.assert_allclose(decoded[layer, 0, :, :7], boxes[0, :, :7], atol=1e-4)


def test_bev_correlation_peaks_at_the_displacement():
    """A map that moved by (dy, dx) cells matches itself best in channel (dy, dx) of the
    correlation volume, at every cell whose source is inside the map; the soft-argmax of a
    sharpened volume recovers the displacement, and a zero history gives displacement 0."""
    from bevjax.nn.heads import bev_correlation, soft_argmax_displacement

    radius, h, w = 3, 12, 10
    rng = np.random.default_rng(0)
    previous = rng.normal(size=(2, h, w, 64)).astype(np.float32)
    moves = [(1, -2), (-3, 0)]  # per example: rows, columns
    current = np.zeros_like(previous)
    for b, (dy, dx) in enumerate(moves):
        current[b] = np.roll(previous[b], (dy, dx), axis=(0, 1))
    cost = np.asarray(bev_correlation(jnp.asarray(current), jnp.asarray(previous), radius))
    assert cost.shape == (2, h, w, (2 * radius + 1) ** 2)
    for b, (dy, dx) in enumerate(moves):
        expected = (dy + radius) * (2 * radius + 1) + (dx + radius)
        # cells whose source (i - dy, j - dx) lies inside the map (no wrap-around)
        inside = cost[b, max(dy, 0) : h + min(dy, 0), max(dx, 0) : w + min(dx, 0)]
        assert (inside.argmax(-1) == expected).all()
        np.testing.assert_allclose(
            inside[..., expected], (current[b] ** 2).sum(-1)[max(dy, 0) : h + min(dy, 0),
            max(dx, 0) : w + min(dx, 0)] / 8.0, rtol=1e-5)  # fmt: skip
        displacement = np.asarray(soft_argmax_displacement(jnp.asarray(inside) * 10.0, radius))
        np.testing.assert_allclose(displacement, np.broadcast_to([dy, dx], displacement.shape),
                                   atol=1e-4)  # fmt: skip
    # a hand-computed cell: channel (0, 1) at (0, 0) reads previous[0, -1], outside: zero
    np.testing.assert_array_equal(cost[:, 0, 0, radius * (2 * radius + 1) + radius + 1], 0.0)
    none = soft_argmax_displacement(
        bev_correlation(jnp.asarray(current), jnp.zeros_like(previous), radius), radius
    )
    np.testing.assert_allclose(np.asarray(none), 0.0, atol=1e-6)  # uniform weights


def test_correlation_velocity_branch_reads_the_history_locally():
    """`velocity_correlation` adds the correlation volume to the history-reading branch:
    the velocity still changes only within +-3 cells of a poked history cell plus the
    branch's own +-3 (correlation radius 3, then the +-3 of the convs), the logits not at
    all, and no history equals a zero history."""
    from bevjax.nn.heads import BEVHeatmapHead

    h, w, c = 15, 15, 4
    head = BEVHeatmapHead(num_classes=2, embed_dims=c, heatmap_velocity=True,
                          velocity_from_history=True, velocity_correlation=True)  # fmt: skip
    rng = np.random.default_rng(1)
    bev = jnp.asarray(rng.normal(size=(2, h * w, c)), jnp.float32)
    history = jnp.asarray(rng.normal(size=(2, h * w, c)), jnp.float32)
    variables = head.init(jax.random.key(0), bev, (h, w), history)
    assert variables["params"]["motion_key"]["kernel"].shape == (c, 32)
    out = head.apply(variables, bev, (h, w), history)
    poked = history.at[0, 7 * w + 7].add(10.0)
    moved = head.apply(variables, bev, (h, w), poked)
    np.testing.assert_array_equal(moved["logits"], out["logits"])
    changed = np.abs(np.asarray(moved["velocity"] - out["velocity"])).max(-1) > 1e-6
    rows, cols = np.nonzero(changed[0].reshape(h, w))
    assert changed[0].any() and not changed[1].any()
    assert np.abs(rows - 7).max() == 6 and np.abs(cols - 7).max() <= 6
    none = head.apply(variables, bev, (h, w), None)
    zero = head.apply(variables, bev, (h, w), jnp.zeros_like(history))
    np.testing.assert_array_equal(none["velocity"], zero["velocity"])


def test_history_only_velocity_reads_the_current_bev_only_through_the_match():
    """`velocity_history_only`: without a history (zero correlation) every current BEV
    gives the same velocity, so no one-frame prior can be learned; with one, the
    velocity follows the current BEV (through the correlation), and the logits are the
    maps' alone."""
    from bevjax.nn.heads import BEVHeatmapHead

    h, w, c = 12, 13, 8
    head = BEVHeatmapHead(num_classes=2, embed_dims=c, heatmap_velocity=True,
                          velocity_from_history=True, velocity_correlation=True,
                          velocity_history_only=True)  # fmt: skip
    rng = np.random.default_rng(3)
    bev, other, history = (
        jnp.asarray(rng.normal(size=(2, h * w, c)), jnp.float32) for _ in range(3)
    )
    variables = head.init(jax.random.key(0), bev, (h, w), history)
    # the branch's first conv sees the (2r+1)^2 costs and the 2 displacements only
    assert variables["params"]["motion_conv"]["kernel"].shape[2] == 7 * 7 + 2
    blank_a = head.apply(variables, bev, (h, w), None)["velocity"]
    blank_b = head.apply(variables, other, (h, w), jnp.zeros_like(history))["velocity"]
    np.testing.assert_allclose(np.asarray(blank_a), np.asarray(blank_b), atol=1e-6)
    seen_a = head.apply(variables, bev, (h, w), history)
    seen_b = head.apply(variables, other, (h, w), history)
    assert np.abs(np.asarray(seen_a["velocity"] - seen_b["velocity"])).max() > 1e-3
    plain = BEVHeatmapHead(num_classes=2, embed_dims=c)
    logits = plain.apply({"params": {k: variables["params"][k] for k in ("conv", "logits")}},
                         bev, (h, w))["logits"]  # fmt: skip
    np.testing.assert_array_equal(np.asarray(seen_a["logits"]), np.asarray(logits))


def test_heatmap_match_correlates_the_two_heatmaps():
    """`motion_match_source='heatmap'`: the cost volume is the learned temperature times
    `bev_correlation` of the current heatmap and the heatmap of the previous BEV (the
    same centre logits applied to each, independently recomputed here); no history gives
    a zero cost (not a uniform background match), and the matching does not train the
    centre logits (stop_gradient)."""
    from bevjax.nn.heads import MOTION_RADIUS, BEVHeatmapHead, bev_correlation

    h, w, c = 11, 12, 8
    head = BEVHeatmapHead(num_classes=3, embed_dims=c, heatmap_velocity=True,
                          velocity_from_history=True, velocity_correlation=True,
                          velocity_history_only=True, motion_match_source="heatmap")  # fmt: skip
    rng = np.random.default_rng(5)
    bev, history = (jnp.asarray(rng.normal(size=(2, h * w, c)), jnp.float32) for _ in range(2))
    variables = head.init(jax.random.key(0), bev, (h, w), history)
    assert "motion_key" not in variables["params"]
    out = head.apply(variables, bev, (h, w), history)
    plain = BEVHeatmapHead(num_classes=3, embed_dims=c)
    centre = {"params": {k: variables["params"][k] for k in ("conv", "logits")}}

    def heatmap(maps):
        return jax.nn.sigmoid(plain.apply(centre, maps, (h, w))["logits"]).reshape(-1, h, w, 3)

    temperature = np.exp(float(variables["params"]["motion_log_temperature"]))
    np.testing.assert_allclose(temperature, 20.0, rtol=1e-6)
    expected = temperature * bev_correlation(heatmap(bev), heatmap(history), MOTION_RADIUS)
    expected = np.asarray(expected).reshape(2, h * w, -1)
    np.testing.assert_allclose(np.asarray(out["motion_cost"]), expected, rtol=1e-5, atol=1e-6)
    empty = head.apply(variables, bev, (h, w), None)
    np.testing.assert_array_equal(np.asarray(empty["motion_cost"]), 0.0)

    def match_cost(params):
        cost = head.apply({"params": params}, bev, (h, w), history)["motion_cost"]
        return jnp.sum(cost**2)

    grads = jax.grad(match_cost)(variables["params"])
    assert float(jnp.abs(grads["motion_log_temperature"])) > 0
    for name in ("conv", "logits"):
        assert all(float(jnp.abs(g).max()) == 0 for g in jax.tree.leaves(grads[name]))
    with pytest.raises(ValueError, match="'bev' or 'heatmap'"):
        BEVHeatmapHead(num_classes=3, embed_dims=c, motion_match_source="flow").init(
            jax.random.key(0), bev, (h, w)
        )


def test_line_match_scores_peak_at_the_distance_travelled():
    """A class-1 peak 2 m behind a class-1 cell along its direction of travel: the line's
    score is 1 at the sample 2 m back, 0.5 halfway between cells (bilinear), 0 for
    another class or the other direction; a half-length direction finds it twice as far
    in samples. (1 m cells: 12 x 8 m over 12 x 8 cells; 0.25 m samples.)"""
    from bevjax.nn.heads import line_match_scores

    h, w, pc_range = 8, 12, (-6.0, -4.0, -5.0, 6.0, 4.0, 3.0)
    now = np.zeros((1, h, w, 3), np.float32)
    now[0, 4, 8, 1] = 1.0
    then = np.zeros_like(now)
    then[0, 4, 6, 1] = 1.0  # two cells (2 m) towards -x
    along_x = np.broadcast_to(np.float32([1.0, 0.0]), (1, h, w, 2))

    def scores(then, direction):
        out = line_match_scores(jnp.asarray(now), jnp.asarray(then), jnp.asarray(direction),
                                (h, w), pc_range, samples=33, step_m=0.25)  # fmt: skip
        return np.asarray(out)[0, 4, 8]

    line = scores(then, along_x)
    assert line.argmax() == 8 and line[8] == pytest.approx(1.0, abs=1e-6)
    assert line[6] == pytest.approx(0.5, abs=1e-6) and line[0] == 0.0
    np.testing.assert_allclose(scores(np.roll(then, 1, axis=-1), along_x), 0.0, atol=1e-7)
    np.testing.assert_allclose(scores(then, -along_x), 0.0, atol=1e-7)
    assert scores(then, 0.5 * along_x).argmax() == 16


def test_line_matched_velocity_by_hand():
    """A match at 2 m over a 0.5 s gap is 4 m/s along the branch's direction; a winning
    "no match" bin keeps the branch's velocity; no history keeps it too."""
    from bevjax.nn.heads import line_matched_velocity

    velocity = jnp.asarray([[[3.0, 4.0], [0.0, 0.0]]])  # [B=1, N=2, 2]
    scores = jnp.full((1, 2, 33), -1e9).at[:, :, 8].set(0.0)  # bin 8: 2 m back
    matched = line_matched_velocity(velocity, scores, jnp.float32(-1e9), jnp.asarray([2.0]))
    np.testing.assert_allclose(np.asarray(matched[0, 0]), [2.4, 3.2], rtol=1e-5)
    np.testing.assert_allclose(np.asarray(matched[0, 1]), 0.0, atol=1e-6)  # still: no line
    kept = line_matched_velocity(velocity, scores - 1e9, jnp.float32(0.0), jnp.asarray([2.0]))
    np.testing.assert_allclose(np.asarray(kept), np.asarray(velocity), rtol=1e-5, atol=1e-6)
    alone = line_matched_velocity(velocity, scores, jnp.float32(-1e9), None)
    np.testing.assert_array_equal(np.asarray(alone), np.asarray(velocity))


def test_line_match_branch_without_history_is_the_branch():
    """`velocity_line_match` adds two scalars (the match's temperature and its "no match"
    logit); without a history the velocity is the plain branch's with the same weights,
    with one it is measured (it changes)."""
    from bevjax.nn.heads import BEVHeatmapHead

    h, w, c = 10, 11, 8
    fields = dict(num_classes=3, embed_dims=c, heatmap_velocity=True, velocity_from_history=True)
    head = BEVHeatmapHead(**fields, velocity_line_match=True)
    rng = np.random.default_rng(7)
    bev, history = (jnp.asarray(rng.normal(size=(2, h * w, c)), jnp.float32) for _ in range(2))
    rate = jnp.asarray([2.0, 2.0])
    variables = head.init(jax.random.key(0), bev, (h, w), history, rate)
    params = dict(variables["params"])
    assert params.pop("line_log_temperature").shape == ()
    assert params.pop("line_null_logit").shape == ()
    plain = BEVHeatmapHead(**fields).apply({"params": params}, bev, (h, w), None)
    alone = head.apply(variables, bev, (h, w), None)
    np.testing.assert_allclose(np.asarray(alone["velocity"]), np.asarray(plain["velocity"]),
                               rtol=1e-6, atol=1e-6)  # fmt: skip
    seen = head.apply(variables, bev, (h, w), history, rate)["velocity"]
    unmatched = BEVHeatmapHead(**fields).apply({"params": params}, bev, (h, w), history)
    assert np.abs(np.asarray(seen - unmatched["velocity"])).max() > 1e-4


def test_line_matched_velocity_along_a_given_direction():
    """Given the direction the line was searched along, the speed goes along it, not
    along the branch's own velocity (which still gives the no-match bin's speed)."""
    from bevjax.nn.heads import line_matched_velocity

    velocity = jnp.asarray([[[3.0, 4.0]]])  # 5 m/s
    along_x = jnp.asarray([[[1.0, 0.0]]])
    scores = jnp.full((1, 1, 33), -1e9).at[:, :, 8].set(0.0)  # 2 m back
    matched = line_matched_velocity(
        velocity, scores, jnp.float32(-1e9), jnp.asarray([2.0]), direction=along_x
    )
    np.testing.assert_allclose(np.asarray(matched), [[[4.0, 0.0]]], rtol=1e-5, atol=1e-6)
    kept = line_matched_velocity(
        velocity, scores - 1e9, jnp.float32(0.0), jnp.asarray([2.0]), direction=along_x
    )
    np.testing.assert_allclose(np.asarray(kept), [[[5.0, 0.0]]], rtol=1e-5, atol=1e-6)


def test_gated_line_match_keeps_slow_cells_and_cannot_turn_the_direction():
    """`velocity_line_gate_mps`: the branch's own velocity is an output (the plain
    branch's, same weights); cells slower than the gate keep it exactly, faster ones are
    measured along it; and the match's output has no gradient that turns the direction
    (it has one without the gate)."""
    from bevjax.nn.heads import BEVHeatmapHead

    h, w, c = 10, 11, 8
    fields = dict(num_classes=3, embed_dims=c, heatmap_velocity=True, velocity_from_history=True)
    rng = np.random.default_rng(3)
    bev, history = (jnp.asarray(rng.normal(size=(2, h * w, c)), jnp.float32) for _ in range(2))
    rate = jnp.asarray([2.0, 2.0])
    probe = BEVHeatmapHead(**fields, velocity_line_match=True, velocity_line_gate_mps=1e-3)
    variables = probe.init(jax.random.key(0), bev, (h, w), history, rate)
    branch = probe.apply(variables, bev, (h, w), history, rate)["velocity_branch"]
    params = {k: v for k, v in variables["params"].items() if not k.startswith("line_")}
    plain = BEVHeatmapHead(**fields).apply({"params": params}, bev, (h, w), history)
    np.testing.assert_allclose(np.asarray(branch), np.asarray(plain["velocity"]),
                               rtol=1e-6, atol=1e-6)  # fmt: skip
    speed = np.linalg.norm(np.asarray(branch), axis=-1)
    gate = float(np.median(speed))
    gated = BEVHeatmapHead(**fields, velocity_line_match=True, velocity_line_gate_mps=gate)
    out = np.asarray(gated.apply(variables, bev, (h, w), history, rate)["velocity"])
    slow, fast = speed <= gate, speed > gate
    assert slow.sum() > 10 and fast.sum() > 10
    np.testing.assert_array_equal(out[slow], np.asarray(branch)[slow])
    cross = out[..., 0] * np.asarray(branch)[..., 1] - out[..., 1] * np.asarray(branch)[..., 0]
    np.testing.assert_allclose(cross, 0.0, atol=1e-4)  # measured along the branch's direction
    assert np.abs(out[fast] - np.asarray(branch)[fast]).max() > 1e-3

    # The component across the branch's (fixed) direction at the measured cells: zero;
    # its gradient with respect to the branch's output bias is what would turn the
    # direction there (the slow cells are the branch's own velocity, trained as such).
    unit = np.asarray(branch) / np.maximum(speed[..., None], 1e-6)
    across = jnp.asarray(np.stack([-unit[..., 1], unit[..., 0]], -1) * fast[..., None])

    def turning(head, bias):
        p = dict(variables["params"])
        p["velocity"] = dict(p["velocity"], bias=bias)
        velocity = head.apply({"params": p}, bev, (h, w), history, rate)["velocity"]
        return jnp.sum(velocity * across)

    bias = variables["params"]["velocity"]["bias"]
    free = BEVHeatmapHead(**fields, velocity_line_match=True)
    assert np.abs(np.asarray(jax.grad(lambda b: turning(free, b))(bias))).max() > 1e-3
    np.testing.assert_allclose(
        np.asarray(jax.grad(lambda b: turning(gated, b))(bias)), 0.0, atol=1e-5
    )


def test_displacement_velocity_by_hand():
    """(dy, dx) cells over the gap -> (vx, vy) m/s: columns are x, rows are y, each with
    its own cell size (a 25 x 50 grid over 102.4 m: 4.096 m rows, 2.048 m columns)."""
    from bevjax.nn.heads import displacement_velocity

    pc_range = (-51.2, -51.2, -5.0, 51.2, 51.2, 3.0)
    displacement = jnp.zeros((2, 25, 50, 2)).at[:, 3, 4].set(jnp.array([1.0, 2.0]))
    rate = jnp.array([2.0, 0.0])  # 0.5 s between the maps; no history
    velocity = np.asarray(displacement_velocity(displacement, rate, (25, 50), pc_range))
    np.testing.assert_allclose(velocity[0, 3, 4], [2 * 2.048 * 2, 1 * 4.096 * 2], rtol=1e-6)
    assert np.count_nonzero(velocity[0]) == 2 and np.count_nonzero(velocity[1]) == 0
    none = displacement_velocity(displacement, None, (25, 50), pc_range)
    np.testing.assert_array_equal(np.asarray(none), 0.0)


def test_velocity_from_displacement_measures_a_known_shift():
    """With the branch's own correction zeroed, `velocity_from_displacement` returns the
    motion the correlation measures: a history that is this map moved by (1, 2) cells
    0.5 s ago reads (2 x 2.048, 1 x 2.048) / 0.5 m/s wherever the match is on the grid;
    without a history (rate 0) the measured part is 0."""
    from bevjax.nn.heads import BEVHeatmapHead

    h, w, c = 14, 16, 32
    head = BEVHeatmapHead(num_classes=2, embed_dims=c, heatmap_velocity=True,
                          velocity_from_history=True, velocity_correlation=True,
                          velocity_from_displacement=True)  # fmt: skip
    rng = np.random.default_rng(2)
    current = rng.normal(size=(1, h, w, c)).astype(np.float32)
    previous = np.roll(current, shift=(-1, -2), axis=(1, 2))  # previous[i-1, j-2] = now[i, j]
    bev, history = (jnp.asarray(a.reshape(1, h * w, c)) for a in (current, previous))
    variables = head.init(jax.random.key(0), bev, (h, w), history, jnp.array([2.0]))
    params = jax.tree.map(jnp.asarray, variables["params"])
    params["motion_key"]["kernel"] = 3.0 * jnp.eye(c, 32)  # a sharp matching cost
    params["velocity"] = jax.tree.map(jnp.zeros_like, params["velocity"])  # no correction
    out = head.apply({"params": params}, bev, (h, w), history, jnp.array([2.0]))
    velocity = np.asarray(out["velocity"]).reshape(h, w, 2)
    cell_x, cell_y = 102.4 / w, 102.4 / h
    inner = velocity[3 : h - 3, 3 : w - 3]
    np.testing.assert_allclose(inner[..., 0], 2 * cell_x * 2.0, atol=1e-3)
    np.testing.assert_allclose(inner[..., 1], 1 * cell_y * 2.0, atol=1e-3)
    still = head.apply({"params": params}, bev, (h, w), history, jnp.array([0.0]))
    np.testing.assert_array_equal(np.asarray(still["velocity"]), 0.0)
