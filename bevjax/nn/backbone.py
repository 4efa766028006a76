"""Image backbones: ResNet-18/50/101 (pytorch and caffe style), VoVNet-99 (V2-99 eSE, the
backbone of the paper's test-set entry) and a small CNN for tests.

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

VoVNet-99 follows DD3D's / DETR3D's `VoVNet('V-99-eSE')` (vovnet-detectron2) one to one:
`stem_1..3` (3x3 conv-BN-ReLU, 64/2 - 64 - 128/2 channels), then stages 2-5 of one-shot
aggregation blocks `OSA{stage}_{block}` (5 3x3 conv-BN-ReLU `layers_i`, the concatenation of
the block input and all 5 outputs -> 1x1 conv-BN-ReLU `concat`, eSE attention `ese`, an
identity residual from a stage's second block on); a 3x3/2 max-pool with PyTorch's
`ceil_mode=True` opens stages 3-5. Stage outputs (256/512/768/1024 channels) are at strides
4/8/16/32, selected by `out_indices` as for the ResNets.
"""

from __future__ import annotations

import dataclasses
from collections.abc import Sequence

import flax.linen as nn
import jax
import jax.numpy as jnp
import numpy as np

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


# ------------------------------------------------------------------------------ VoVNet
@dataclasses.dataclass(frozen=True)
class VoVNetSpec:
    """Channel table of a VoVNet (vovnet-detectron2's `_STAGE_SPECS`)."""

    stem: tuple[int, int, int]  # the three stem convs (strides 2, 1, 2)
    stage_channels: tuple[int, ...]  # each 3x3 conv of an OSA block in stages 2-5
    concat_channels: tuple[int, ...]  # the 1x1 aggregation conv = the stage's output
    layers_per_block: int
    blocks_per_stage: tuple[int, ...]


VOVNET_SPECS = {
    # 'V-99-eSE' (DD3D's and DETR3D's V2-99): eSE in every block.
    99: VoVNetSpec((64, 64, 128), (128, 160, 192, 224), (256, 512, 768, 1024), 5, (1, 3, 9, 3)),
}


def max_pool_ceil(x: jax.Array, window: int = 3, stride: int = 2, padding: int = 0) -> jax.Array:
    """PyTorch `MaxPool2d(window, stride, padding, ceil_mode=True)` of x [B, H, W, C].

    Output size per spatial axis: out = floor((H + 2 p - k + s - 1) / s) + 1, less one if
    the last window would start at or past H + p (a window must start inside the input or
    the left padding). The windows that overhang the right / bottom edge see -inf there,
    as the symmetric padding does, so the max is over the input pixels they cover.
    -> [B, out_H, out_W, C].
    """
    pads = []
    for axis in (1, 2):
        size = x.shape[axis]
        out = (size + 2 * padding - window + stride - 1) // stride + 1
        if (out - 1) * stride >= size + padding:
            out -= 1
        if out < 1:
            raise ValueError(
                f"max_pool_ceil: a {size}-pixel axis is too small for a {window}-window "
                f"with padding {padding} (feature map {tuple(x.shape)})"
            )
        # The windows read `span` pixels from the first padded one: -inf past the input,
        # and input pixels past the span (only when window < stride) are never read.
        span = (out - 1) * stride + window
        if span - padding < size:
            x = jax.lax.slice_in_dim(x, 0, span - padding, axis=axis)
        pads.append((padding, max(span - padding - size, 0)))
    return nn.max_pool(x, (window, window), strides=(stride, stride), padding=tuple(pads))


class ConvNormReLU(nn.Module, kw_only=True):
    """k x k conv (no bias, PyTorch padding k // 2) -> frozen BN -> ReLU: `conv`, `norm`
    (vovnet-detectron2's `{name}/conv`, `{name}/norm`). x [B, H, W, C] -> [B, H/s, W/s, F]."""

    features: int
    kernel_size: int = 3
    stride: int = 1
    dtype: jnp.dtype = jnp.float32

    @nn.compact
    def __call__(self, x: jax.Array) -> jax.Array:
        x = _conv(self.features, self.kernel_size, self.stride, "conv", self.dtype)(x)
        return nn.relu(_frozen_bn("norm", self.dtype)(x))


class EffectiveSqueezeExcitation(nn.Module, kw_only=True):
    """eSE (CenterMask / VoVNetV2): x * hard_sigmoid(fc(mean over H, W of x)) with `fc` a
    1x1 conv with bias (C -> C). x [B, H, W, C] -> [B, H, W, C].

    hard_sigmoid(z) = relu6(z + 3) / 6, vovnet-detectron2's `Hsigmoid`.
    """

    dtype: jnp.dtype = jnp.float32

    @nn.compact
    def __call__(self, x: jax.Array) -> jax.Array:
        channels = x.shape[-1]
        pooled = jnp.mean(x.astype(jnp.float32), axis=(1, 2), keepdims=True).astype(self.dtype)
        gate = nn.Conv(channels, (1, 1), kernel_init=_conv_init, dtype=self.dtype, name="fc")(
            pooled
        )
        return x * jax.nn.hard_sigmoid(gate)


class OSABlock(nn.Module, kw_only=True):
    """One-shot aggregation block with eSE (VoVNetV2). x [B, H, W, C_in] -> [B, H, W, C_out].

    `layers_0..L-1`: 3x3 conv-BN-ReLU of `stage_channels` each, chained; `concat`: 1x1
    conv-BN-ReLU of concat(x, every layer output) to `concat_channels`; `ese`; plus x when
    `identity` (C_in = C_out).
    """

    stage_channels: int
    concat_channels: int
    layers_per_block: int = 5
    identity: bool = False
    dtype: jnp.dtype = jnp.float32

    @nn.compact
    def __call__(self, x: jax.Array) -> jax.Array:
        if self.identity and x.shape[-1] != self.concat_channels:
            raise ValueError(
                f"OSABlock: an identity residual needs {self.concat_channels} input channels, "
                f"got {x.shape[-1]}"
            )
        outputs = [x]
        out = x
        for i in range(self.layers_per_block):
            out = ConvNormReLU(features=self.stage_channels, dtype=self.dtype, name=f"layers_{i}")(
                out
            )
            outputs.append(out)
        out = ConvNormReLU(
            features=self.concat_channels, kernel_size=1, dtype=self.dtype, name="concat"
        )(jnp.concatenate(outputs, axis=-1))
        out = EffectiveSqueezeExcitation(dtype=self.dtype, name="ese")(out)
        return out + x if self.identity else out


class VoVNet(nn.Module, kw_only=True):
    """VoVNet-99 eSE (DD3D's V2-99) returning the stages in `out_indices` (0 = stage 2 at
    stride 4 ... 3 = stage 5 at stride 32).

    images [B, H, W, 3] (already normalised) -> list of [B, H/s, W/s, C_s], C_s =
    256/512/768/1024 (sizes from PyTorch's conv / ceil-mode pooling arithmetic when H, W
    are not multiples of 32). `base_channels` scales every width by base_channels / 64
    (64: the published network; narrower only for test fixtures, like the ResNets').
    """

    depth: int = 99
    out_indices: Sequence[int] = (3,)
    base_channels: int = 64
    dtype: jnp.dtype = jnp.float32

    @nn.compact
    def __call__(self, images: jax.Array) -> list[jax.Array]:
        spec = vovnet_spec(self.depth, self.base_channels)
        stages = range(len(spec.blocks_per_stage))
        if not self.out_indices or any(i not in stages for i in self.out_indices):
            raise ValueError(
                f"VoVNet out_indices {tuple(self.out_indices)} must be stages among "
                f"{tuple(stages)} (0 = stage 2 at stride 4 ... 3 = stage 5 at stride 32)"
            )
        x = images.astype(self.dtype)
        for i, (features, stride) in enumerate(zip(spec.stem, (2, 1, 2), strict=True)):
            x = ConvNormReLU(
                features=features, stride=stride, dtype=self.dtype, name=f"stem_{i + 1}"
            )(x)
        outputs = []
        for index, blocks in enumerate(spec.blocks_per_stage):
            stage = index + 2  # vovnet-detectron2 numbers the stages 2-5
            if stage > 2:
                x = max_pool_ceil(x, 3, 2)
            for block in range(blocks):
                x = OSABlock(
                    stage_channels=spec.stage_channels[index],
                    concat_channels=spec.concat_channels[index],
                    layers_per_block=spec.layers_per_block,
                    identity=block > 0,
                    dtype=self.dtype,
                    name=f"OSA{stage}_{block + 1}",
                )(x)
            if index in self.out_indices:
                outputs.append(x)
        return outputs


def vovnet_spec(depth: int, base_channels: int = 64) -> VoVNetSpec:
    """The channel table of VoVNet-`depth`, every width scaled by base_channels / 64."""
    if depth not in VOVNET_SPECS:
        raise ValueError(f"VoVNet depth must be one of {tuple(VOVNET_SPECS)}, got {depth}")
    spec = VOVNET_SPECS[depth]
    widths = np.array([*spec.stem, *spec.stage_channels, *spec.concat_channels])
    if base_channels < 1 or np.any(widths * base_channels % 64):
        raise ValueError(
            f"VoVNet base_channels={base_channels} must scale every width of the channel "
            f"table {widths.tolist()} by base_channels / 64 to an integer (e.g. 64, 32, 16, 8)"
        )

    def scaled(values: tuple[int, ...]) -> tuple[int, ...]:
        return tuple(int(v) * base_channels // 64 for v in values)

    return dataclasses.replace(
        spec,
        stem=scaled(spec.stem),
        stage_channels=scaled(spec.stage_channels),
        concat_channels=scaled(spec.concat_channels),
    )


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
    """'resnet18' | 'resnet50' | 'resnet101' | 'vovnet99' | 'cnn' -> the backbone module.

    `style` and `dcn` are the ResNets'; `base_channels` is the stem width of a ResNet or
    VoVNet (64 = the published networks).
    """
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
    if name.startswith("vovnet") and name[6:].isdigit() and int(name[6:]) in VOVNET_SPECS:
        if dcn:
            raise ValueError(f"backbone {name!r}: DCNv2 (backbone_dcn) exists only in the ResNets")
        return VoVNet(
            depth=int(name[6:]),
            out_indices=tuple(out_indices),
            base_channels=base_channels,
            dtype=dtype,
        )
    raise ValueError(f"backbone must be one of {BACKBONES}, got {name!r}")


BACKBONES = (
    "cnn",
    *(f"resnet{d}" for d in RESNET_STAGE_BLOCKS),
    *(f"vovnet{d}" for d in VOVNET_SPECS),
)
