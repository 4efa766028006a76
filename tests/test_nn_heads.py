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
