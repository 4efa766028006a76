"""Feature pyramid network (mmdet FPN with `add_extra_convs='on_output'`).

features [B, H_i, W_i, C_i] (finest first) -> `num_outs` maps [B, H_l, W_l, out_channels]:
1x1 lateral convs (with bias), top-down nearest upsampling to the finer level's shape and
addition, a 3x3 output conv per level; levels beyond the inputs come from 3x3/2 convs, the
first reading the last output (P5) without ReLU, later ones after a ReLU
(`relu_before_extra_convs`). Parameter names mirror the reference: `lateral_convs_{i}`,
`fpn_convs_{i}`.
"""

from __future__ import annotations

from collections.abc import Sequence

import flax.linen as nn
import jax
import jax.numpy as jnp
import numpy as np

# mmcv ConvModule without norm uses Xavier-uniform weights and zero bias in FPN.
_fpn_init = nn.initializers.xavier_uniform()


def nearest_resize(x: jax.Array, size: tuple[int, int]) -> jax.Array:
    """PyTorch `F.interpolate(mode='nearest')`: x [B, h, w, C] -> [B, H, W, C].

    Source index = floor(dst * in / out), the legacy 'nearest' rule (static indices).
    """
    in_h, in_w = x.shape[1], x.shape[2]
    rows = np.minimum(np.floor(np.arange(size[0]) * (in_h / size[0])).astype(np.int32), in_h - 1)
    cols = np.minimum(np.floor(np.arange(size[1]) * (in_w / size[1])).astype(np.int32), in_w - 1)
    return jnp.take(jnp.take(x, rows, axis=1), cols, axis=2)


class FPN(nn.Module, kw_only=True):
    """features: list of [B, H_i, W_i, C_i] (finest first) -> list of `num_outs` levels."""

    out_channels: int = 256
    num_outs: int = 1
    dtype: jnp.dtype = jnp.float32

    def _conv(self, kernel: int, stride: int, name: str) -> nn.Conv:
        pad = kernel // 2
        return nn.Conv(
            self.out_channels,
            (kernel, kernel),
            strides=(stride, stride),
            padding=((pad, pad), (pad, pad)),
            kernel_init=_fpn_init,
            dtype=self.dtype,
            name=name,
        )

    @nn.compact
    def __call__(self, features: Sequence[jax.Array]) -> list[jax.Array]:
        if self.num_outs < len(features):
            raise ValueError(
                f"num_outs ({self.num_outs}) must be >= the number of inputs ({len(features)})"
            )
        laterals = [
            self._conv(1, 1, f"lateral_convs_{i}")(f.astype(self.dtype))
            for i, f in enumerate(features)
        ]
        for i in range(len(laterals) - 1, 0, -1):
            finer = laterals[i - 1]
            laterals[i - 1] = finer + nearest_resize(laterals[i], finer.shape[1:3])
        outs = [self._conv(3, 1, f"fpn_convs_{i}")(lat) for i, lat in enumerate(laterals)]
        for i in range(len(laterals), self.num_outs):
            source = outs[-1] if i == len(laterals) else nn.relu(outs[-1])
            outs.append(self._conv(3, 2, f"fpn_convs_{i}")(source))
        return outs
