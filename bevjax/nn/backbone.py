"""Image backbones: ResNet-18/50/101 (pytorch and caffe style) and a small CNN for tests.

Layout follows the reference (mmdet ResNet) one to one so a PyTorch checkpoint maps onto the
parameter tree: `conv1`/`bn1` (the stem), then `layer{s}_{b}` blocks with `conv1..3`,
`bn1..3` and `downsample_conv`/`downsample_bn`. Numerics of SPEC 8: BatchNorm eps 1e-5 with
frozen running statistics (kept in the 'batch_stats' collection and never updated), explicit
symmetric padding as PyTorch pads, a 7x7/2 stem conv -> BN -> ReLU -> 3x3/2 max-pool with
padding 1. Caffe-style bottlenecks put the stride on the first 1x1 conv, pytorch-style ones
on the 3x3.

Feature maps are NHWC: images [B, H, W, 3] -> features [B, H/s, W/s, C] for the stages named
by `out_indices` (0-based: 0 = C2 at stride 4, ..., 3 = C5 at stride 32).

DCNv2 (small/base, stages 3-4) replaces `Bottleneck.conv2` with `ModulatedDeformConv`, which
samples through the same deformable-attention primitive as the encoder
(`bevjax.ops.multi_scale_deformable_attention`): no custom kernel, so it runs on TPU.
"""

from __future__ import annotations

from collections.abc import Sequence

import flax.linen as nn
import jax
import jax.numpy as jnp

from bevjax.ops import multi_scale_deformable_attention

BN_EPS = 1e-5

# torchvision / mmdet initialise convs with Kaiming normal (fan_out, ReLU gain).
_conv_init = nn.initializers.variance_scaling(2.0, "fan_out", "normal")

RESNET_STAGE_BLOCKS = {18: (2, 2, 2, 2), 50: (3, 4, 6, 3), 101: (3, 4, 23, 3)}


def _conv(features: int, kernel: int, stride: int, name: str, dtype, use_bias: bool = False):
    """A conv with PyTorch's symmetric padding (kernel // 2 on each side)."""
    pad = kernel // 2
    return nn.Conv(
        features,
        (kernel, kernel),
        strides=(stride, stride),
        padding=((pad, pad), (pad, pad)),
        use_bias=use_bias,
        kernel_init=_conv_init,
        dtype=dtype,
        name=name,
    )


def _frozen_bn(name: str, dtype, scale_init=nn.initializers.ones):
    # Running statistics only (never batch statistics): the reference trains with norm_eval.
    return nn.BatchNorm(
        use_running_average=True, epsilon=BN_EPS, dtype=dtype, scale_init=scale_init, name=name
    )


def _group_norm(name: str, dtype, channels: int):
    # Trainable normalisation for backbones trained from scratch (no statistics to freeze).
    return nn.GroupNorm(num_groups=min(8, channels), epsilon=BN_EPS, dtype=dtype, name=name)


class ModulatedDeformConv(nn.Module, kw_only=True):
    """DCNv2: a modulated deformable k x k conv with one deformable group and no bias, as
    mmcv's `ModulatedDeformConv2dPack` (the reference backbone's DCNv2).

    x [B, H, W, C] -> [B, H_out, W_out, features], H_out = (H + 2 * (k // 2) - k) // stride + 1.

    A k x k conv `conv_offset` (initialised to zero, with bias) predicts for every output
    pixel and kernel tap t = i * k + j an offset (dy, dx) in input pixels and a mask logit.
    In its 3 k^2 output channels, [0, k^2) and [k^2, 2 k^2) concatenated are the offsets read
    as (dy, dx) pairs per tap and [2 k^2, 3 k^2) the mask logits (mmcv's layout, so its
    checkpoints map on). Tap t reads the input bilinearly at (y_out * stride - pad + i + dy,
    x_out * stride - pad + j + dx) (zero outside the map), scaled by sigmoid(mask); the taps
    are contracted with `kernel` [k, k, C, features] as in a regular conv. At initialisation
    (zero offsets, mask 0.5) it is half the regular conv.

    Every (output pixel, tap) is one point of the deformable-attention op with one head, one
    level and the mask as its attention weight, so the sampling, its bounded memory and its
    scatter-add gradient are the encoder's. Offsets and sampling stay float32.
    """

    features: int
    kernel_size: int = 3
    stride: int = 1
    dtype: jnp.dtype = jnp.float32

    @nn.compact
    def __call__(self, x: jax.Array) -> jax.Array:
        batch, height, width, channels = x.shape
        k, stride = self.kernel_size, self.stride
        taps, pad = k * k, k // 2
        raw = nn.Conv(
            3 * taps,
            (k, k),
            strides=(stride, stride),
            padding=((pad, pad), (pad, pad)),
            kernel_init=nn.initializers.zeros,
            dtype=self.dtype,
            name="conv_offset",
        )(x).astype(jnp.float32)
        out_h, out_w = raw.shape[1:3]
        offsets = jnp.concatenate([raw[..., :taps], raw[..., taps : 2 * taps]], axis=-1)
        offsets = offsets.reshape(batch, out_h, out_w, taps, 2)  # (dy, dx) per tap
        mask = jax.nn.sigmoid(raw[..., 2 * taps :])  # [B, H_out, W_out, taps]

        tap_i, tap_j = jnp.divmod(jnp.arange(taps), k)
        rows = (jnp.arange(out_h) * stride - pad)[:, None, None] + tap_i[None, None, :]
        cols = (jnp.arange(out_w) * stride - pad)[None, :, None] + tap_j[None, None, :]
        # [B, H_out, W_out, taps] input pixel coordinates
        y = rows[None].astype(jnp.float32) + offsets[..., 0]
        x_px = cols[None].astype(jnp.float32) + offsets[..., 1]
        # Pixel centre p sits at normalised (p + 0.5) / size (align_corners=False).
        locations = jnp.stack([(x_px + 0.5) / width, (y + 0.5) / height], axis=-1)
        queries = out_h * out_w * taps
        samples = multi_scale_deformable_attention(
            x.reshape(batch, height * width, 1, channels),
            ((height, width),),
            locations.reshape(batch, queries, 1, 1, 1, 2),
            mask.reshape(batch, queries, 1, 1, 1),
        )  # [B, H_out * W_out * taps, C], each tap already scaled by its mask
        kernel = self.param("kernel", _conv_init, (k, k, channels, self.features), jnp.float32)
        samples = samples.reshape(batch, out_h, out_w, taps, channels).astype(self.dtype)
        kernel = kernel.reshape(taps, channels, self.features).astype(self.dtype)
        return jnp.einsum("bhwtc,tco->bhwo", samples, kernel)


class BasicBlock(nn.Module, kw_only=True):
    """ResNet-18/34 block: 3x3 (stride) -> BN -> ReLU -> 3x3 -> BN, + identity, ReLU.

    `group_norm` swaps the frozen BatchNorms for GroupNorms (the from-scratch small CNN).
    """

    planes: int
    stride: int = 1
    downsample: bool = False
    group_norm: bool = False
    dtype: jnp.dtype = jnp.float32
    expansion = 1

    @nn.compact
    def __call__(self, x: jax.Array) -> jax.Array:
        def norm(name):
            if self.group_norm:
                return _group_norm(name.replace("bn", "gn"), self.dtype, self.planes)
            return _frozen_bn(name, self.dtype)

        identity = x
        out = _conv(self.planes, 3, self.stride, "conv1", self.dtype)(x)
        out = nn.relu(norm("bn1")(out))
        out = _conv(self.planes, 3, 1, "conv2", self.dtype)(out)
        out = norm("bn2")(out)
        if self.downsample:
            identity = _conv(self.planes, 1, self.stride, "downsample_conv", self.dtype)(x)
            identity = norm("downsample_bn")(identity)
        return nn.relu(out + identity)


class Bottleneck(nn.Module, kw_only=True):
    """ResNet-50/101 block: 1x1 -> 3x3 -> 1x1 (x4 channels), + identity, ReLU.

    style 'pytorch' strides the 3x3 conv, 'caffe' strides the first 1x1 conv.
    """

    planes: int
    stride: int = 1
    downsample: bool = False
    style: str = "pytorch"
    dcn: bool = False
    dtype: jnp.dtype = jnp.float32
    expansion = 4

    @nn.compact
    def __call__(self, x: jax.Array) -> jax.Array:
        if self.style not in ("pytorch", "caffe"):
            raise ValueError(f"style must be 'pytorch' or 'caffe', got {self.style!r}")
        stride_1x1, stride_3x3 = (self.stride, 1) if self.style == "caffe" else (1, self.stride)
        identity = x
        out = _conv(self.planes, 1, stride_1x1, "conv1", self.dtype)(x)
        out = nn.relu(_frozen_bn("bn1", self.dtype)(out))
        if self.dcn:  # DCNv2 (mmcv's checkpoint keys: conv2.weight, conv2.conv_offset.*)
            conv2 = ModulatedDeformConv(
                features=self.planes,
                kernel_size=3,
                stride=stride_3x3,
                dtype=self.dtype,
                name="conv2",
            )
        else:
            conv2 = _conv(self.planes, 3, stride_3x3, "conv2", self.dtype)
        out = conv2(out)
        out = nn.relu(_frozen_bn("bn2", self.dtype)(out))
        out = _conv(self.planes * 4, 1, 1, "conv3", self.dtype)(out)
        out = _frozen_bn("bn3", self.dtype)(out)
        if self.downsample:
            identity = _conv(self.planes * 4, 1, self.stride, "downsample_conv", self.dtype)(x)
            identity = _frozen_bn("downsample_bn", self.dtype)(identity)
        return nn.relu(out + identity)


class ResNet(nn.Module, kw_only=True):
    """ResNet-18/50/101 returning the stages in `out_indices` (0 = C2 ... 3 = C5).

    images [B, H, W, 3] (already normalised) -> list of [B, H/s, W/s, C_s].
    """

    depth: int = 50
    style: str = "pytorch"
    out_indices: Sequence[int] = (3,)
    dcn_stages: Sequence[bool] = (False, False, False, False)
    base_channels: int = 64  # stem width; stage s has base * 2**s planes (mmdet's base_channels)
    dtype: jnp.dtype = jnp.float32

    @nn.compact
    def __call__(self, images: jax.Array) -> list[jax.Array]:
        if self.depth not in RESNET_STAGE_BLOCKS:
            raise ValueError(f"depth must be one of {tuple(RESNET_STAGE_BLOCKS)}, got {self.depth}")
        block_cls = BasicBlock if self.depth < 50 else Bottleneck
        base = self.base_channels
        x = _conv(base, 7, 2, "conv1", self.dtype)(images.astype(self.dtype))
        x = nn.relu(_frozen_bn("bn1", self.dtype)(x))
        x = nn.max_pool(x, (3, 3), strides=(2, 2), padding=((1, 1), (1, 1)))
        in_channels = base
        outputs = []
        for stage, num_blocks in enumerate(RESNET_STAGE_BLOCKS[self.depth]):
            planes = base * 2**stage
            for block in range(num_blocks):
                stride = 2 if (block == 0 and stage > 0) else 1
                out_channels = planes * block_cls.expansion
                kwargs = {}
                if block_cls is Bottleneck:
                    kwargs = {"style": self.style, "dcn": bool(self.dcn_stages[stage])}
                x = block_cls(
                    planes=planes,
                    stride=stride,
                    downsample=block == 0 and (stride != 1 or in_channels != out_channels),
                    dtype=self.dtype,
                    name=f"layer{stage + 1}_{block}",
                    **kwargs,
                )(x)
                in_channels = out_channels
            if stage in self.out_indices:
                outputs.append(x)
        return outputs


class SmallCNN(nn.Module, kw_only=True):
    """A few strided BasicBlocks for tests and the CPU demo (nano preset).

    images [B, H, W, 3] -> [[B, H/s, W/s, widths[-1]]] with s = prod(strides) (one level).
    `strides` has one entry per width: the stem conv's, then each block's (1 or 2).
    It trains from scratch, so it normalises with GroupNorm: frozen BatchNorm at its
    initial statistics would be the identity, and with Kaiming fan-out weights the
    features would shrink layer by layer (to std ~0.1 after the FPN), leaving the image
    content a few per cent of the camera embedding they are added to in SCA.
    """

    widths: Sequence[int] = (16, 32, 64, 128)
    strides: Sequence[int] = ()  # () : 2 everywhere (output stride 2^len(widths))
    dtype: jnp.dtype = jnp.float32

    @nn.compact
    def __call__(self, images: jax.Array) -> list[jax.Array]:
        strides = tuple(self.strides) or (2,) * len(self.widths)
        if len(strides) != len(self.widths) or any(s not in (1, 2) for s in strides):
            raise ValueError(
                f"SmallCNN: strides {strides} must be 1 or 2, one per width {tuple(self.widths)}"
            )
        x = _conv(self.widths[0], 3, strides[0], "conv1", self.dtype)(images.astype(self.dtype))
        x = nn.relu(_group_norm("gn1", self.dtype, self.widths[0])(x))
        for stage, (width, stride) in enumerate(zip(self.widths[1:], strides[1:], strict=True)):
            x = BasicBlock(
                planes=width,
                stride=stride,
                downsample=True,
                group_norm=True,
                dtype=self.dtype,
                name=f"layer{stage + 1}_0",
            )(x)
        return [x]


def build_backbone(
    name: str,
    *,
    style: str = "pytorch",
    out_indices: Sequence[int] = (3,),
    dcn: bool = False,
    cnn_widths: Sequence[int] = (16, 32, 64, 128),
    cnn_strides: Sequence[int] = (),
    base_channels: int = 64,
    dtype: jnp.dtype = jnp.float32,
) -> nn.Module:
    """'resnet18' | 'resnet50' | 'resnet101' | 'cnn' -> the backbone module."""
    if name == "cnn":
        return SmallCNN(widths=tuple(cnn_widths), strides=tuple(cnn_strides), dtype=dtype)
    if name.startswith("resnet") and name[6:].isdigit():
        dcn_stages = (False, False, dcn, dcn)
        return ResNet(
            depth=int(name[6:]),
            style=style,
            out_indices=tuple(out_indices),
            dcn_stages=dcn_stages,
            base_channels=base_channels,
            dtype=dtype,
        )
    raise ValueError(f"backbone must be 'resnet18', 'resnet50', 'resnet101' or 'cnn', got {name!r}")
