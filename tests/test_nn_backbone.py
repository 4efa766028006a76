"""Backbone and FPN numerics that reference checkpoints depend on (SPEC 8): PyTorch's
symmetric conv padding, caffe/pytorch stride placement, frozen BatchNorm, nearest
upsampling and the FPN's top-down / extra-level wiring, against numpy references."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from bevjax.nn import backbone, neck


def conv_np(x, kernel, bias, stride, pad):
    """x [H, W, Cin], kernel [kh, kw, Cin, Cout]: PyTorch Conv2d with symmetric padding."""
    kh, kw = kernel.shape[:2]
    x = np.pad(x, ((pad, pad), (pad, pad), (0, 0)))
    out_h = (x.shape[0] - kh) // stride + 1
    out_w = (x.shape[1] - kw) // stride + 1
    out = np.zeros((out_h, out_w, kernel.shape[3]))
    for i in range(out_h):
        for j in range(out_w):
            patch = x[i * stride : i * stride + kh, j * stride : j * stride + kw]
            out[i, j] = np.einsum("hwc,hwco->o", patch, kernel)
    return out + (0 if bias is None else bias)


def test_strided_convs_pad_symmetrically_like_pytorch():
    r = np.random.default_rng(0)
    for kernel_size, size in ((3, 9), (7, 11), (3, 8)):
        conv = backbone._conv(4, kernel_size, 2, "conv", jnp.float32)
        x = r.normal(size=(1, size, size, 3)).astype(np.float32)
        variables = conv.init(jax.random.key(0), x)
        out = np.asarray(conv.apply(variables, x))[0]
        kernel = np.asarray(variables["params"]["kernel"], np.float64)
        expected = conv_np(x[0].astype(np.float64), kernel, None, 2, kernel_size // 2)
        np.testing.assert_allclose(out, expected, rtol=1e-5, atol=1e-5)


def test_stride_placement_caffe_vs_pytorch():
    x = jnp.zeros((1, 8, 8, 16))
    for style, strided in (("pytorch", "conv2"), ("caffe", "conv1")):
        block = backbone.Bottleneck(planes=4, stride=2, downsample=True, style=style)
        variables = block.init(jax.random.key(0), x)
        _, state = block.apply(variables, x, capture_intermediates=True, mutable=["intermediates"])
        inter = state["intermediates"]
        sizes = {name: inter[name]["__call__"][0].shape[1] for name in ("conv1", "conv2", "conv3")}
        expected = {"conv1": 8 if style == "pytorch" else 4, "conv2": 4, "conv3": 4}
        assert sizes == expected, (style, sizes)
        assert inter[strided]["__call__"][0].shape[1] == 4


def test_frozen_batchnorm_uses_running_statistics():
    r = np.random.default_rng(1)
    x = r.normal(size=(2, 3, 3, 4)).astype(np.float32)
    bn = backbone._frozen_bn("bn", jnp.float32)
    variables = bn.init(jax.random.key(0), x)
    mean, var = r.normal(size=4), r.uniform(0.5, 2.0, size=4)
    scale, bias = r.normal(size=4), r.normal(size=4)
    variables = {
        "params": {"scale": jnp.asarray(scale, "f4"), "bias": jnp.asarray(bias, "f4")},
        "batch_stats": {"mean": jnp.asarray(mean, "f4"), "var": jnp.asarray(var, "f4")},
    }
    out, updates = bn.apply(variables, x, mutable=["batch_stats"])
    expected = (x - mean) / np.sqrt(var + 1e-5) * scale + bias
    np.testing.assert_allclose(out, expected, rtol=1e-5, atol=1e-5)
    np.testing.assert_allclose(updates["batch_stats"]["mean"], mean, rtol=1e-6)  # never updated


def test_resnet_stages_and_stem():
    images = jnp.zeros((1, 64, 96, 3))
    for depth, style, indices, channels in (
        (50, "pytorch", (3,), (2048,)),
        (101, "caffe", (1, 2, 3), (512, 1024, 2048)),
        (18, "pytorch", (0, 3), (64, 512)),
    ):
        model = backbone.ResNet(depth=depth, style=style, out_indices=indices)
        outputs = jax.eval_shape(lambda m=model: m.init_with_output(jax.random.key(0), images))[0]
        strides = [4 * 2**i for i in indices]
        assert [o.shape for o in outputs] == [
            (1, 64 // s, 96 // s, c) for s, c in zip(strides, channels, strict=True)
        ]


def test_nearest_resize_is_pytorch_nearest():
    x = jnp.arange(3.0).reshape(1, 3, 1, 1)
    out = neck.nearest_resize(x, (7, 2))
    # floor(i * 3 / 7) for i = 0..6
    np.testing.assert_array_equal(out[0, :, 0, 0], [0, 0, 0, 1, 1, 2, 2])
    assert out.shape == (1, 7, 2, 1)
    np.testing.assert_array_equal(neck.nearest_resize(x, (6, 1))[0, :, 0, 0], [0, 0, 1, 1, 2, 2])


def test_fpn_matches_numpy_reference():
    r = np.random.default_rng(2)
    channels, out_channels = (3, 5, 6), 4
    sizes = ((9, 10), (5, 5), (3, 3))  # odd sizes: the upsampling target is the finer shape
    features = [
        r.normal(size=(1, h, w, c)).astype(np.float32)
        for (h, w), c in zip(sizes, channels, strict=True)
    ]
    fpn = neck.FPN(out_channels=out_channels, num_outs=5)
    variables = fpn.init(jax.random.key(0), features)
    params = jax.tree.map(
        lambda x: jnp.asarray(r.normal(size=x.shape), x.dtype), variables["params"]
    )
    outs = fpn.apply({"params": params}, features)

    p = jax.tree.map(lambda x: np.asarray(x, np.float64), params)
    laterals = [
        conv_np(
            f[0].astype(np.float64),
            p[f"lateral_convs_{i}"]["kernel"],
            p[f"lateral_convs_{i}"]["bias"],
            1,
            0,
        )
        for i, f in enumerate(features)
    ]
    for i in (2, 1):
        h, w = laterals[i - 1].shape[:2]
        src_h, src_w = laterals[i].shape[:2]
        rows = np.floor(np.arange(h) * src_h / h).astype(int)
        cols = np.floor(np.arange(w) * src_w / w).astype(int)
        laterals[i - 1] = laterals[i - 1] + laterals[i][rows][:, cols]
    expected = [
        conv_np(lat, p[f"fpn_convs_{i}"]["kernel"], p[f"fpn_convs_{i}"]["bias"], 1, 1)
        for i, lat in enumerate(laterals)
    ]
    # P6 reads the P5 output without ReLU; P7 reads ReLU(P6).
    expected.append(
        conv_np(expected[2], p["fpn_convs_3"]["kernel"], p["fpn_convs_3"]["bias"], 2, 1)
    )
    expected.append(
        conv_np(
            np.maximum(expected[3], 0), p["fpn_convs_4"]["kernel"], p["fpn_convs_4"]["bias"], 2, 1
        )
    )
    assert len(outs) == 5
    for got, want in zip(outs, expected, strict=True):
        np.testing.assert_allclose(np.asarray(got)[0], want, rtol=1e-4, atol=1e-4)


def test_small_cnn_strides_and_group_norm():
    """Output stride = product of `strides`; GroupNorm after every conv (no statistics
    to keep), so the features do not depend on the input's scale (bias-free convs) and
    keep a healthy magnitude at initialisation."""
    x = np.random.default_rng(1).normal(size=(2, 32, 48, 3)).astype(np.float32)
    for strides, out_hw in (((), (2, 3)), ((2, 2, 2, 1), (4, 6)), ((2, 1, 1, 1), (16, 24))):
        cnn = backbone.SmallCNN(widths=(8, 16, 16, 32), strides=strides)
        variables = cnn.init(jax.random.key(0), x)
        assert set(variables) == {"params"}
        (out,) = cnn.apply(variables, x)
        assert out.shape == (2, *out_hw, 32), (strides, out.shape)
        (scaled,) = cnn.apply(variables, 7.0 * x)
        np.testing.assert_allclose(np.asarray(scaled), np.asarray(out), rtol=1e-4, atol=1e-4)
        assert 0.3 < float(jnp.std(out)) < 3.0
    with pytest.raises(ValueError, match="strides"):
        backbone.SmallCNN(widths=(8, 16), strides=(2, 3)).init(jax.random.key(0), x)


def modulated_deform_conv_np(x, offset_params, kernel, stride):
    """mmcv ModulatedDeformConv2dPack (one deformable group, no bias), written out per output
    pixel and tap: x [H, W, C]; offset_params (kernel [3, 3, C, 27], bias [27]); kernel
    [3, 3, C, O]. Bilinear reads with zero outside, as mmcv's dmcn_im2col_bilinear."""
    height, width, _ = x.shape
    raw = conv_np(x, offset_params[0], offset_params[1], stride, 1)  # [Ho, Wo, 27]
    out = np.zeros(raw.shape[:2] + (kernel.shape[3],))

    def pixel(r, c):
        return x[r, c] if 0 <= r < height and 0 <= c < width else np.zeros(x.shape[2])

    for ho in range(raw.shape[0]):
        for wo in range(raw.shape[1]):
            for i in range(3):
                for j in range(3):
                    t = 3 * i + j
                    offsets = np.concatenate([raw[ho, wo, :9], raw[ho, wo, 9:18]])
                    dy, dx = offsets[2 * t], offsets[2 * t + 1]
                    mask = 1.0 / (1.0 + np.exp(-raw[ho, wo, 18 + t]))
                    y, xx = ho * stride - 1 + i + dy, wo * stride - 1 + j + dx
                    y0, x0 = int(np.floor(y)), int(np.floor(xx))
                    fy, fx = y - y0, xx - x0
                    sample = (
                        (1 - fy) * (1 - fx) * pixel(y0, x0)
                        + (1 - fy) * fx * pixel(y0, x0 + 1)
                        + fy * (1 - fx) * pixel(y0 + 1, x0)
                        + fy * fx * pixel(y0 + 1, x0 + 1)
                    )
                    out[ho, wo] += mask * sample @ kernel[i, j]
    return out


@pytest.mark.parametrize("stride", [1, 2])
def test_dcnv2_matches_a_per_pixel_reference(stride):
    """Random offsets of a few pixels (some taps land outside the map) and masks."""
    r = np.random.default_rng(3)
    x = r.normal(size=(2, 7, 6, 3)).astype(np.float32)
    dcn = backbone.ModulatedDeformConv(features=4, stride=stride)
    variables = dcn.init(jax.random.key(0), x)
    params = jax.tree.map(np.asarray, variables["params"])
    params["conv_offset"]["kernel"] = r.normal(size=(3, 3, 3, 27)).astype(np.float32) * 0.5
    params["conv_offset"]["bias"] = r.normal(size=27).astype(np.float32)
    out = np.asarray(dcn.apply({"params": params}, x))
    assert out.shape == (2, (7 - 1) // stride + 1, (6 - 1) // stride + 1, 4)
    offset_params = (params["conv_offset"]["kernel"], params["conv_offset"]["bias"])
    for b in range(2):
        expected = modulated_deform_conv_np(
            x[b].astype(np.float64),
            [p.astype(np.float64) for p in offset_params],
            params["kernel"].astype(np.float64),
            stride,
        )
        np.testing.assert_allclose(out[b], expected, rtol=1e-4, atol=1e-4)


def test_dcnv2_at_init_is_half_the_regular_conv_and_has_gradients():
    """Zero-initialised offsets and mask logits: every tap reads its grid pixel at mask 0.5;
    and the loss reaches the offset conv (the sampling locations are differentiable)."""
    r = np.random.default_rng(4)
    x = r.normal(size=(1, 6, 5, 3)).astype(np.float32)
    dcn = backbone.ModulatedDeformConv(features=2)
    variables = dcn.init(jax.random.key(1), x)
    kernel = np.asarray(variables["params"]["kernel"], np.float64)
    out = np.asarray(dcn.apply(variables, x))[0]
    np.testing.assert_allclose(out, 0.5 * conv_np(x[0], kernel, None, 1, 1), rtol=1e-5, atol=1e-5)
    grads = jax.grad(lambda p: jnp.sum(dcn.apply({"params": p}, x) ** 2))(variables["params"])
    assert float(jnp.abs(grads["conv_offset"]["kernel"]).max()) > 0.0


def test_dcn_bottleneck_keeps_mmcv_parameter_names():
    block = backbone.Bottleneck(planes=4, stride=2, downsample=True, style="pytorch", dcn=True)
    x = jnp.zeros((1, 8, 8, 16))
    variables = block.init(jax.random.key(0), x)
    conv2 = variables["params"]["conv2"]
    assert set(conv2) == {"kernel", "conv_offset"}
    assert conv2["conv_offset"]["kernel"].shape == (3, 3, 4, 27)
    assert block.apply(variables, x).shape == (1, 4, 4, 16)


@pytest.mark.parametrize("stride", [2])
def test_dcnv2_gradients_match_finite_differences_of_the_reference(stride):
    """Gradients of the input, the kernel and the offset / mask conv against central
    differences of the float64 per-pixel mmcv transcription (torchvision's deform_conv2d
    needs compiled ops, which the CPU reference environment lacks)."""
    r = np.random.default_rng(5 + stride)
    x = r.normal(size=(1, 5, 4, 2))
    dcn = backbone.ModulatedDeformConv(features=3, stride=stride)
    variables = dcn.init(jax.random.key(0), x.astype(np.float32))
    params = {
        "kernel": r.normal(size=(3, 3, 2, 3)),
        "conv_offset": {"kernel": 0.4 * r.normal(size=(3, 3, 2, 27)), "bias": r.normal(size=27)},
    }
    assert jax.tree.structure(params) == jax.tree.structure(variables["params"])
    weights = r.normal(size=dcn.apply(variables, x.astype(np.float32)).shape[1:])

    def loss_np(x_, params_):
        out = modulated_deform_conv_np(
            x_[0],
            (params_["conv_offset"]["kernel"], params_["conv_offset"]["bias"]),
            params_["kernel"],
            stride,
        )
        return float(np.sum(out * weights))

    def loss_jax(x_, params_):
        return jnp.sum(dcn.apply({"params": params_}, x_)[0] * weights)

    as32 = lambda t: jax.tree.map(lambda a: jnp.asarray(a, jnp.float32), t)  # noqa: E731
    grad_x, grad_p = jax.grad(loss_jax, argnums=(0, 1))(as32(x), as32(params))
    eps = 1e-6

    def numeric(get, put, count=None):
        flat = get().reshape(-1)
        picks = range(flat.size) if count is None else r.choice(flat.size, count, replace=False)
        out = {}
        for i in picks:
            plus, minus = flat.copy(), flat.copy()
            plus[i] += eps
            minus[i] -= eps
            out[i] = (put(plus) - put(minus)) / (2 * eps)
        return out

    def check(analytic, estimates):
        analytic = np.asarray(analytic, np.float64).reshape(-1)
        for i, value in estimates.items():
            np.testing.assert_allclose(analytic[i], value, rtol=2e-3, atol=2e-3)

    check(grad_x, numeric(lambda: x, lambda v: loss_np(v.reshape(x.shape), params), 16))
    for path, count in (
        (("kernel",), 24),
        (("conv_offset", "bias"), None),
        (("conv_offset", "kernel"), 24),
    ):

        def get(path=path):
            node = params
            for p in path:
                node = node[p]
            return node

        def put(v, path=path):
            changed = jax.tree.map(lambda a: a, params)
            node = changed
            for p in path[:-1]:
                node = node[p]
            node[path[-1]] = v.reshape(get(path).shape)
            return loss_np(x, changed)

        analytic = grad_p
        for p in path:
            analytic = analytic[p]
        check(analytic, numeric(get, put, count))
