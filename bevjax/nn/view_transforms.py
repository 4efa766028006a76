"""The other view transformers of the paper's Tables 4 and 5 (rows marked *): Lift-Splat
and VPN in place of the BEVFormer encoder, behind the same heads (`model.encoder`).

Both take the encoder's inputs (one FPN level [B, N, h, w, C], lidar2img [B, N, 4, 4],
and the CAN bus / history arguments, which they ignore: they are static models) and
return what `BEVEncoder` returns: bev [B, H*W, C] in the compute dtype (flat index
row * W + col, x from the column, y from the row, as `geometry.bev_cell_centres`) and
the same diagnostics keys.

- Lift-Splat (Philion & Fidler 2020): per feature pixel a depth distribution over
  `LSS_DEPTH_BOUND` (41 bins, 4..44 m) and C context features from one 1x1 conv
  ("depthnet"; `lss_extra_convs` 3x3 convs before it: the paper's Lift-Splat* has 2),
  their outer product lifted to the frustum points (feature-pixel centres at each depth,
  through the inverse of lidar2img) and sum-pooled into the BEV pillars (`splat`).
- VPN (Pan et al. 2020): per camera a two-layer MLP over each channel's flattened
  feature map (h*w -> H*W -> H*W, ReLU after each, weights shared across channels, one
  MLP per camera as the official code), summed over the cameras.

Each ends in the same small `BEVTrunk`. Shapes: B batch, N cameras, h x w feature map,
D depth bins, C embed dims, H x W BEV grid, P points.
"""

from __future__ import annotations

import math
from collections.abc import Sequence

import flax.linen as nn
import jax
import jax.numpy as jnp
import numpy as np

from bevjax import constants
from bevjax.nn.attention import layer_norm

# The official Lift-Splat depth bins (dbound = [4.0, 45.0, 1.0]): 4, 5, ..., 44 m.
LSS_DEPTH_BOUND = (4.0, 45.0, 1.0)


def depth_values(bound: Sequence[float] = LSS_DEPTH_BOUND) -> np.ndarray:
    """The depths [D] (metres, numpy float64) of the bins (start, stop, step): arange."""
    start, stop, step = (float(v) for v in bound)
    return np.arange(start, stop, step)


def _group_norm(name: str, channels: int, dtype) -> nn.GroupNorm:
    return nn.GroupNorm(num_groups=math.gcd(8, channels), dtype=dtype, name=name)


def _single_level(features: Sequence[jax.Array], what: str) -> jax.Array:
    if len(features) != 1:
        raise ValueError(
            f"{what} reads one feature level, got {len(features)}: set config.model.fpn_levels=1"
        )
    return features[0]


def _static_diagnostics(batch: int) -> dict[str, jax.Array]:
    """The BEVFormer encoder's diagnostics keys (no spatial cross-attention here: 0)."""
    zeros = jnp.zeros((batch,), jnp.int32)
    return {"sca_overflow": zeros, "sca_hit_pairs": zeros}


# ------------------------------------------------------------------------ Lift-Splat
def frustum_points(
    lidar2img: jax.Array,
    feature_hw: tuple[int, int],
    image_hw: tuple[int, int],
    depths: np.ndarray,
) -> jax.Array:
    """BEV-frame points [N, h, w, D, 3] float32 of each feature pixel at each depth.

    Feature pixel (i, j) of an h x w map of the padded H x W image has its centre at
    u = (j + 0.5) W / w, v = (i + 0.5) H / h pixels (continuous coordinates, pixel k
    spanning [k, k + 1), as the projection and the align_corners=False sampling of the
    encoder). lidar2img [N, 4, 4] maps a homogeneous BEV-frame point to (u d, v d, d, 1)
    with d the depth (its third row's output), so the point at (u, v, d) is
    inv(lidar2img) @ (u d, v d, d, 1).
    """
    height, width = image_hw
    h, w = feature_hw
    u = (np.arange(w) + 0.5) * (width / w)
    v = (np.arange(h) + 0.5) * (height / h)
    d = np.asarray(depths, np.float64)
    uu, vv, dd = np.meshgrid(u, v, d, indexing="xy")  # [h, w, D] each
    homogeneous = np.stack([uu * dd, vv * dd, dd, np.ones_like(dd)], axis=-1)  # [h, w, D, 4]
    img2lidar = jnp.linalg.inv(lidar2img.astype(jnp.float32))  # [N, 4, 4]
    points = jnp.einsum(
        "nij,hwdj->nhwdi", img2lidar[:, :3, :], jnp.asarray(homogeneous, jnp.float32)
    )
    return points


def splat(
    values: jax.Array,
    points: jax.Array,
    bev_hw: tuple[int, int],
    pc_range: Sequence[float] = constants.PC_RANGE,
) -> tuple[jax.Array, jax.Array]:
    """Sum-pool point features into the BEV pillars: values [B, P, C], points [B, P, 3]
    (BEV frame, metres) -> (bev [B, H*W, C] float32, kept [B, P] bool).

    One pillar per cell spanning the whole z range of `pc_range`. As the official
    Lift-Splat, a point's cell is (coordinate - lower bound) / cell size truncated toward
    zero, so a point less than one cell below a lower bound (x, y or z) lands in the first
    cell; points outside the grid otherwise (and non-finite ones) are dropped: they go to
    one extra segment that is sliced off.
    """
    batch, num_points, channels = values.shape
    bev_h, bev_w = bev_hw
    x_min, y_min, z_min, x_max, y_max, z_max = (float(v) for v in pc_range)
    # Cell coordinates in cell units; truncation toward zero keeps (-1, n).
    fcol = (points[..., 0] - x_min) / ((x_max - x_min) / bev_w)
    frow = (points[..., 1] - y_min) / ((y_max - y_min) / bev_h)
    fz = (points[..., 2] - z_min) / (z_max - z_min)
    kept = (fcol > -1) & (fcol < bev_w) & (frow > -1) & (frow < bev_h) & (fz > -1) & (fz < 1)
    col = jnp.trunc(jnp.where(kept, fcol, 0.0)).astype(jnp.int32)
    row = jnp.trunc(jnp.where(kept, frow, 0.0)).astype(jnp.int32)
    cells = bev_h * bev_w
    offset = (jnp.arange(batch, dtype=jnp.int32) * cells)[:, None]
    segment = jnp.where(kept, offset + row * bev_w + col, batch * cells)  # [B, P]
    pooled = jax.ops.segment_sum(
        values.reshape(batch * num_points, channels).astype(jnp.float32),
        segment.reshape(-1),
        num_segments=batch * cells + 1,
    )
    return pooled[: batch * cells].reshape(batch, cells, channels), kept


def lift_splat(
    depth: jax.Array,
    context: jax.Array,
    lidar2img: jax.Array,
    image_hw: tuple[int, int],
    bev_hw: tuple[int, int],
    pc_range: Sequence[float] = constants.PC_RANGE,
    depth_bound: Sequence[float] = LSS_DEPTH_BOUND,
) -> tuple[jax.Array, jax.Array]:
    """Lift and splat: depth [B, N, h, w, D] (a distribution over the bins per pixel),
    context [B, N, h, w, C], lidar2img [B, N, 4, 4] -> (bev [B, H*W, C] float32, number of
    frustum points inside the grid [B] int32). Each frustum point carries depth x context
    (the outer product) and is pooled by `splat`."""
    batch, cams, h, w, num_depths = depth.shape
    depths = depth_values(depth_bound)
    if num_depths != len(depths):
        raise ValueError(f"depth: expected {len(depths)} bins of {depth_bound}, got {depth.shape}")
    channels = context.shape[-1]
    points = jax.vmap(lambda l2i: frustum_points(l2i, (h, w), image_hw, depths))(lidar2img)
    lifted = depth[..., :, None].astype(jnp.float32) * context[..., None, :].astype(jnp.float32)
    bev, kept = splat(
        lifted.reshape(batch, -1, channels), points.reshape(batch, -1, 3), bev_hw, pc_range
    )
    return bev, jnp.sum(kept.astype(jnp.int32), axis=1)


class BEVTrunk(nn.Module, kw_only=True):
    """The small BEV encoder after either view transform: bev [B, H*W, C] -> [B, H*W, C].

    One residual block (3x3 conv, GroupNorm, ReLU, 3x3 conv, GroupNorm, + input, ReLU), a
    1x1 conv and a LayerNorm, so the heads see features at the scale of the BEVFormer
    encoder's post-norm output (the official Lift-Splat's ResNet-18 BEV trunk would be
    larger than the rest of the model at nano size).
    """

    embed_dims: int = 256
    dtype: jnp.dtype = jnp.float32

    @nn.compact
    def __call__(self, bev: jax.Array, bev_hw: tuple[int, int]) -> jax.Array:
        batch, cells, channels = bev.shape
        c = self.embed_dims
        x = bev.reshape(batch, *bev_hw, channels).astype(self.dtype)
        y = nn.Conv(c, (3, 3), padding=1, use_bias=False, dtype=self.dtype, name="conv1")(x)
        y = nn.relu(_group_norm("gn1", c, self.dtype)(y))
        y = nn.Conv(c, (3, 3), padding=1, use_bias=False, dtype=self.dtype, name="conv2")(y)
        y = nn.relu(_group_norm("gn2", c, self.dtype)(y) + x)
        y = nn.Conv(c, (1, 1), dtype=self.dtype, name="out")(y)
        return layer_norm("norm", self.dtype)(y).reshape(batch, cells, c)


class LiftSplatEncoder(nn.Module, kw_only=True):
    """Lift-Splat in place of the BEVFormer encoder (same call, static: no history)."""

    bev_hw: tuple[int, int] = (50, 50)
    embed_dims: int = 256
    num_cams: int = 6
    pc_range: Sequence[float] = constants.PC_RANGE
    image_hw: tuple[int, int] = (480, 800)
    lss_extra_convs: int = 0  # 3x3 conv + GN + ReLU layers before the depthnet (paper: 2)
    dtype: jnp.dtype = jnp.float32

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
        """features: one level [B, N, h, w, C]; lidar2img [B, N, 4, 4]; the CAN bus and
        history arguments are ignored. Returns bev [B, H*W, C] (compute dtype) and
        diagnostics {'sca_overflow', 'sca_hit_pairs': [B] int32 zeros,
        'lss_points_in_grid': [B] int32 frustum points that landed in the grid}."""
        del can_bus, history, history_valid, history_shift, deterministic
        feat = _single_level(features, "Lift-Splat")
        batch, cams, h, w, channels = feat.shape
        if cams != self.num_cams:
            raise ValueError(f"features have {cams} cameras, expected {self.num_cams}")
        c = self.embed_dims
        num_depths = len(depth_values())
        x = feat.reshape(batch * cams, h, w, channels).astype(self.dtype)
        for i in range(self.lss_extra_convs):
            x = nn.Conv(c, (3, 3), padding=1, use_bias=False, dtype=self.dtype, name=f"conv{i}")(x)
            x = nn.relu(_group_norm(f"gn{i}", c, self.dtype)(x))
        x = nn.Conv(num_depths + c, (1, 1), dtype=self.dtype, name="depthnet")(x)
        x = x.reshape(batch, cams, h, w, num_depths + c)
        depth = jax.nn.softmax(x[..., :num_depths].astype(jnp.float32), axis=-1)
        bev, in_grid = lift_splat(
            depth, x[..., num_depths:], lidar2img, self.image_hw, self.bev_hw, self.pc_range
        )
        bev = BEVTrunk(embed_dims=c, dtype=self.dtype, name="trunk")(
            bev.astype(self.dtype), self.bev_hw
        )
        return bev, {**_static_diagnostics(batch), "lss_points_in_grid": in_grid}


# ------------------------------------------------------------------------------- VPN
def _torch_linear_init(fan_in: int):
    """U(-1/sqrt(fan_in), 1/sqrt(fan_in)), PyTorch's nn.Linear default (official VPN)."""
    bound = 1.0 / math.sqrt(fan_in)

    def init(key, shape, dtype=jnp.float32):
        return jax.random.uniform(key, shape, dtype, -bound, bound)

    return init


class VPNViewTransform(nn.Module, kw_only=True):
    """features [B, N, h, w, C] -> bev [B, H*W, C]: per camera n and channel c,
    relu(relu(f_nc W1_n + b1_n) W2_n + b2_n) with f_nc the flattened h*w map, W1_n
    [h*w, H*W], W2_n [H*W, H*W] (shared across channels), summed over the cameras."""

    bev_hw: tuple[int, int] = (50, 50)
    num_cams: int = 6
    dtype: jnp.dtype = jnp.float32

    @nn.compact
    def __call__(self, features: jax.Array) -> jax.Array:
        batch, cams, h, w, channels = features.shape
        if cams != self.num_cams:
            raise ValueError(f"features have {cams} cameras, expected {self.num_cams}")
        pixels, cells = h * w, self.bev_hw[0] * self.bev_hw[1]
        w1 = self.param("fc1_kernel", _torch_linear_init(pixels), (cams, pixels, cells))
        b1 = self.param("fc1_bias", _torch_linear_init(pixels), (cams, cells))
        w2 = self.param("fc2_kernel", _torch_linear_init(cells), (cams, cells, cells))
        b2 = self.param("fc2_bias", _torch_linear_init(cells), (cams, cells))
        x = features.reshape(batch, cams, pixels, channels).astype(self.dtype)
        y = jnp.einsum("bnsc,nsq->bnqc", x, w1.astype(self.dtype))
        y = nn.relu(y + b1[None, :, :, None].astype(self.dtype))
        y = jnp.einsum("bnqc,nqr->bnrc", y, w2.astype(self.dtype))
        y = nn.relu(y + b2[None, :, :, None].astype(self.dtype))
        return jnp.sum(y, axis=1)  # [B, H*W, C]


class VPNEncoder(nn.Module, kw_only=True):
    """VPN in place of the BEVFormer encoder (same call, static: no history)."""

    bev_hw: tuple[int, int] = (50, 50)
    embed_dims: int = 256
    num_cams: int = 6
    dtype: jnp.dtype = jnp.float32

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
        """features: one level [B, N, h, w, C]; the geometry, CAN bus and history are
        ignored (VPN learns the view transform). Returns bev [B, H*W, C] (compute dtype)
        and diagnostics {'sca_overflow', 'sca_hit_pairs': [B] int32 zeros}."""
        del lidar2img, can_bus, history, history_valid, history_shift, deterministic
        feat = _single_level(features, "VPN")
        bev = VPNViewTransform(
            bev_hw=self.bev_hw, num_cams=self.num_cams, dtype=self.dtype, name="view_transform"
        )(feat)
        bev = BEVTrunk(embed_dims=self.embed_dims, dtype=self.dtype, name="trunk")(bev, self.bev_hw)
        return bev, _static_diagnostics(feat.shape[0])


VIEW_TRANSFORMS = {"lss": LiftSplatEncoder, "vpn": VPNEncoder}
