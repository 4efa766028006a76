"""VoVNet-99 eSE (DD3D's / DETR3D's V2-99): PyTorch's ceil-mode max pool by hand, the 99
layout and its parameter count from the channel table (and timm's published counts), the
forward against a numpy reference, and the import of DD3D / DETR3D state dicts written as
.pth files (key by key, exact, missing and extra keys named)."""

import collections

import jax
import jax.numpy as jnp
import mini
import numpy as np
import pytest
from torch_format import tensor_of, write_checkpoint

from bevjax import config as config_lib
from bevjax.convert import CheckpointMismatchError, import_state_dict, read_torch_checkpoint
from bevjax.model import param_labels
from bevjax.nn import backbone

# V-99-eSE as vovnet-detectron2 / DD3D tabulate it (stem, stage convs, stage outputs).
STEM = (64, 64, 128)
STAGE = (128, 160, 192, 224)
CONCAT = (256, 512, 768, 1024)
BLOCKS = (1, 3, 9, 3)
LAYERS = 5


# ----------------------------------------------------------------- ceil-mode max pool
def test_max_pool_ceil_hand_computed():
    # 4x4 -> 2x2 (floor mode: 1x1): the second window per axis overhangs by one pixel,
    # which counts as -inf, so all-negative inputs show a zero padding at once.
    x = -np.arange(16, dtype=np.float32).reshape(1, 4, 4, 1)
    out = np.asarray(backbone.max_pool_ceil(jnp.asarray(x), 3, 2))
    np.testing.assert_array_equal(out[0, :, :, 0], [[0.0, -2.0], [-8.0, -10.0]])
    # padding 1, window 2, stride 2 on 5 rows: windows start at rows -1, 1, 3; a fourth
    # would start at row 5, past the input, so PyTorch drops it: 3 rows, not 4. The single
    # column: windows at -1 (reads column 0) and 1 (past the input, dropped).
    rows = np.array([5.0, -1.0, 7.0, -3.0, 2.0], np.float32).reshape(1, 5, 1, 1)
    out = np.asarray(backbone.max_pool_ceil(jnp.asarray(rows), 2, 2, padding=1))
    np.testing.assert_array_equal(out.reshape(-1), [5.0, 7.0, 2.0])
    # Output sizes (3x3 / 2, ceil_mode) by hand: ceil((n - 3) / 2) + 1.
    sizes = {3: 1, 4: 2, 5: 2, 6: 3, 7: 3, 8: 4, 9: 4, 225: 112, 226: 113}
    for n, expected in sizes.items():
        assert backbone.max_pool_ceil(jnp.zeros((1, n, 2, 1)), 3, 2).shape[1] == expected, n
    with pytest.raises(ValueError, match="too small for a 3-window"):
        backbone.max_pool_ceil(jnp.zeros((1, 2, 1, 1)), 3, 2)


def max_pool_ceil_np(x, k, s, p):
    """x [H, W, C]: windows start at t = -p, -p + s, ... while inside the input (or its left
    padding) and while the window less one stride fits the padded input (ceil_mode)."""

    def starts(n):
        return [t for t in range(-p, n, s) if t + k - s < n + p]

    h, w = x.shape[:2]
    return np.array(
        [
            [
                x[max(r, 0) : min(r + k, h), max(c, 0) : min(c + k, w)].max(axis=(0, 1))
                for c in starts(w)
            ]
            for r in starts(h)
        ]
    )


def test_max_pool_ceil_matches_a_slow_reference(rng):
    x = rng.normal(size=(2, 9, 12, 3)).astype(np.float32)
    for k, s, p in ((3, 2, 0), (3, 2, 1), (2, 2, 1), (3, 3, 0), (1, 2, 0)):
        out = np.asarray(backbone.max_pool_ceil(jnp.asarray(x), k, s, padding=p))
        for b in range(2):
            np.testing.assert_array_equal(out[b], max_pool_ceil_np(x[b], k, s, p), str((k, s, p)))


# ----------------------------------------------------------------- the 99 layout
def vovnet_param_count(blocks, ese_every_block=True, classes=0):
    """Parameters of V-99-eSE from its channel table: 3x3 / 1x1 conv weights (no bias),
    BatchNorm scale + bias, eSE 1x1 fc weight + bias; optionally a `classes`-way linear
    classifier on the 1024 stage-5 channels (timm's head)."""

    def conv_bn(cin, cout, k):
        return k * k * cin * cout + 2 * cout

    total = conv_bn(3, STEM[0], 3) + conv_bn(STEM[0], STEM[1], 3) + conv_bn(STEM[1], STEM[2], 3)
    cin = STEM[2]
    for mid, out, count in zip(STAGE, CONCAT, blocks, strict=True):
        for block in range(count):
            total += conv_bn(cin, mid, 3) + (LAYERS - 1) * conv_bn(mid, mid, 3)
            total += conv_bn(cin + LAYERS * mid, out, 1)
            if ese_every_block or block == count - 1:
                total += out * out + out
            cin = out
    return total + (CONCAT[-1] * classes + classes if classes else 0)


def test_published_counts_check_the_tally():
    # timm's ese_vovnet99b / ese_vovnet39b (results/*.csv: 63.2 M, 24.57 M with the 1000-way
    # classifier) put eSE only on each stage's last block; DD3D's V-99-eSE has it on all 16.
    assert round(vovnet_param_count(BLOCKS, False, 1000) / 1e6, 1) == 63.2
    assert round(vovnet_param_count((1, 1, 2, 2), False, 1000) / 1e6, 2) == 24.57


@pytest.fixture(scope="module")
def abstract_vovnet99():
    model = backbone.build_backbone("vovnet99", out_indices=(0, 1, 2, 3))
    images = jnp.zeros((1, 64, 64, 3))
    return jax.eval_shape(lambda: model.init_with_output(jax.random.key(0), images))


def test_vovnet99_layout_strides_and_parameter_count(abstract_vovnet99):
    outputs, variables = abstract_vovnet99
    # Stages 2-5 at strides 4 / 8 / 16 / 32 with 256 / 512 / 768 / 1024 channels.
    assert [o.shape for o in outputs] == [
        (1, 16, 16, 256),
        (1, 8, 8, 512),
        (1, 4, 4, 768),
        (1, 2, 2, 1024),
    ]
    params = variables["params"]
    blocks = collections.Counter(name.split("_")[0] for name in params if name.startswith("OSA"))
    assert blocks == {"OSA2": 1, "OSA3": 3, "OSA4": 9, "OSA5": 3}
    assert sorted(n for n in params if n.startswith("stem")) == ["stem_1", "stem_2", "stem_3"]
    block = params["OSA4_5"]
    assert sorted(block) == ["concat", "ese", *(f"layers_{i}" for i in range(5))]
    assert block["layers_0"]["conv"]["kernel"].shape == (3, 3, 768, 192)  # from OSA4_4
    assert params["OSA4_1"]["layers_0"]["conv"]["kernel"].shape == (3, 3, 512, 192)
    assert block["concat"]["conv"]["kernel"].shape == (1, 1, 768 + 5 * 192, 768)
    assert block["ese"]["fc"]["bias"].shape == (768,)
    assert params["stem_1"]["conv"]["kernel"].shape == (3, 3, 3, 64)
    # DD3D's V-99-eSE: 69.52 M parameters counting conv weights, BN scale / bias and the
    # eSE fc (weight + bias); the BN running mean / var (54,144 values) are not parameters.
    count = sum(int(np.prod(leaf.shape)) for leaf in jax.tree.leaves(params))
    assert count == vovnet_param_count(BLOCKS) == 69_523_520
    stats = sum(int(np.prod(leaf.shape)) for leaf in jax.tree.leaves(variables["batch_stats"]))
    per_stage = zip(STAGE, CONCAT, BLOCKS, strict=True)
    norms = 2 * (sum(STEM) + sum(n * (LAYERS * s + c) for s, c, n in per_stage))
    assert stats == norms == 54_144


# ----------------------------------------------------------------- numerics
def conv_np(x, kernel, stride, bias=None):
    """x [H, W, Cin], kernel [k, k, Cin, Cout] float64: PyTorch Conv2d, padding k // 2."""
    k = kernel.shape[0]
    pad = k // 2
    xp = np.pad(x, ((pad, pad), (pad, pad), (0, 0)))
    out_h = (xp.shape[0] - k) // stride + 1
    out_w = (xp.shape[1] - k) // stride + 1
    taps = [
        xp[i : i + stride * (out_h - 1) + 1 : stride, j : j + stride * (out_w - 1) + 1 : stride]
        for i in range(k)
        for j in range(k)
    ]
    out = np.einsum("thwc,tco->hwo", np.stack(taps), kernel.reshape(k * k, *kernel.shape[2:]))
    return out if bias is None else out + bias


def vovnet_np(params, stats, image, spec):
    """The V-99-eSE forward in numpy (float64), read off vovnet-detectron2: image [H, W, 3]
    -> the four stage outputs."""

    def unit(p, s, x, stride=1):
        y = conv_np(x, p["conv"]["kernel"], stride)
        y = (y - s["norm"]["mean"]) / np.sqrt(s["norm"]["var"] + 1e-5)
        return np.maximum(y * p["norm"]["scale"] + p["norm"]["bias"], 0.0)

    x = image
    for i, stride in zip((1, 2, 3), (2, 1, 2), strict=True):
        x = unit(params[f"stem_{i}"], stats[f"stem_{i}"], x, stride)
    outputs = []
    for index, count in enumerate(spec.blocks_per_stage):
        stage = index + 2
        if stage > 2:
            x = max_pool_ceil_np(x, 3, 2, 0)
        for b in range(1, count + 1):
            p, s = params[f"OSA{stage}_{b}"], stats[f"OSA{stage}_{b}"]
            features = [x]
            for i in range(spec.layers_per_block):
                features.append(unit(p[f"layers_{i}"], s[f"layers_{i}"], features[-1]))
            y = unit(p["concat"], s["concat"], np.concatenate(features, axis=-1))
            fc = p["ese"]["fc"]
            gate = y.mean(axis=(0, 1)) @ fc["kernel"][0, 0] + fc["bias"]
            y = y * np.clip(gate + 3.0, 0.0, 6.0) / 6.0
            x = y + x if b > 1 else y
        outputs.append(x)
    return outputs


def random_variables(abstract, rng):
    """Random float32 values for an abstract {'params', 'batch_stats'} tree: BN variances
    and scales near 1 (so 16 blocks neither vanish nor explode), the rest normal."""

    def value(path, leaf):
        name = getattr(path[-1], "key", "")
        shape = leaf.shape
        if name == "var":
            return rng.uniform(0.5, 2.0, shape).astype(np.float32)
        if name == "scale":
            return rng.uniform(0.5, 1.5, shape).astype(np.float32)
        if name == "kernel":  # He-normal on the fan-in
            return (rng.normal(size=shape) * np.sqrt(2.0 / np.prod(shape[:-1]))).astype(np.float32)
        return (0.1 * rng.normal(size=shape)).astype(np.float32)

    return jax.tree_util.tree_map_with_path(value, abstract)


def test_narrow_vovnet99_matches_numpy_reference():
    # base_channels 8: every width / 8 (stem 8-8-16, stages 16..28 -> 32..128), the 99
    # layout unchanged. 35x45 images: odd sizes through the stride-2 convs and ceil pools
    # (stage 3 is 4x6 where floor mode would give 4x5).
    model = backbone.build_backbone("vovnet99", out_indices=(0, 1, 2, 3), base_channels=8)
    spec = backbone.vovnet_spec(99, 8)
    assert spec.stem == (8, 8, 16) and spec.concat_channels == (32, 64, 96, 128)
    rng = np.random.default_rng(3)
    images = rng.normal(size=(2, 35, 45, 3)).astype(np.float32)
    abstract = jax.eval_shape(model.init, jax.random.key(0), images)
    variables = random_variables(abstract, rng)
    outputs = jax.jit(model.apply)(variables, images)
    assert [o.shape[1:3] for o in outputs] == [(9, 12), (4, 6), (2, 3), (1, 1)]
    as64 = jax.tree.map(lambda v: np.asarray(v, np.float64), variables)
    for b in range(2):  # each example alone: no batch mixing (eSE pools per example)
        expected = vovnet_np(
            as64["params"], as64["batch_stats"], images[b].astype(np.float64), spec
        )
        for level, (got, want) in enumerate(zip(outputs, expected, strict=True)):
            scale = np.abs(want).max()
            assert scale > 1e-3, level
            np.testing.assert_allclose(np.asarray(got[b]), want, rtol=0, atol=2e-5 * scale)


def test_vovnet_widths_must_scale_to_integers():
    with pytest.raises(ValueError, match="base_channels=7"):
        backbone.vovnet_spec(99, 7)
    with pytest.raises(ValueError, match="VoVNet depth must be one of"):
        backbone.vovnet_spec(98)
    with pytest.raises(ValueError, match="DCNv2"):
        backbone.build_backbone("vovnet99", dcn=True)
    with pytest.raises(ValueError, match=r"out_indices \(4,\) must be stages"):
        backbone.build_backbone("vovnet99", out_indices=(4,)).init(
            jax.random.key(0), jnp.zeros((1, 32, 32, 3))
        )


# ----------------------------------------------------------------- config
def test_config_backbone_option_is_validated():
    assert config_lib.BACKBONES == backbone.BACKBONES
    config = mini.mini_config(backbone="vovnet99", backbone_base_channels=8)
    config_lib.validate_model(config.model)
    for overrides, message in (
        ({"backbone": "vovnet98"}, r"config.model.backbone must be one of .*'vovnet99'"),
        ({"backbone": "vovnet99", "backbone_dcn": True}, "DCNv2 exists only in the ResNets"),
        ({"backbone": "vovnet99", "backbone_out_indices": (2, 4)}, "backbone_out_indices"),
        ({"backbone": "resnet50", "backbone_style": "tf"}, "backbone_style"),
    ):
        with pytest.raises(ValueError, match=message):
            config_lib.validate_model(mini.mini_config(**overrides).model)


# ----------------------------------------------------------------- DD3D import
def dd3d_state_dict(params, stats, spec, prefix="backbone.bottom_up.", bn_counters=False):
    """bevjax VoVNet variables -> a state dict named as vovnet-detectron2's VoVNet (torch
    layouts: conv [out, in, kh, kw]), the names written out from its module structure."""
    out = collections.OrderedDict()

    def unit(torch_name, p, s):
        out[f"{torch_name}/conv.weight"] = np.transpose(p["conv"]["kernel"], (3, 2, 0, 1))
        norm = {
            "weight": p["norm"]["scale"],
            "bias": p["norm"]["bias"],
            "running_mean": s["norm"]["mean"],
            "running_var": s["norm"]["var"],
        }
        out.update({f"{torch_name}/norm.{k}": v for k, v in norm.items()})
        if bn_counters:  # torch.nn.BatchNorm2d (DETR3D); detectron2's FrozenBN has none
            out[f"{torch_name}/norm.num_batches_tracked"] = np.array(0, np.int64)

    for i in (1, 2, 3):
        unit(f"{prefix}stem.stem_{i}", params[f"stem_{i}"], stats[f"stem_{i}"])
    for index, count in enumerate(spec.blocks_per_stage):
        stage = index + 2
        for b in range(1, count + 1):
            name = f"OSA{stage}_{b}"
            head = f"{prefix}stage{stage}.{name}."
            p, s = params[name], stats[name]
            for i in range(spec.layers_per_block):
                unit(f"{head}layers.{i}.{name}_{i}", p[f"layers_{i}"], s[f"layers_{i}"])
            unit(f"{head}concat.{name}_concat", p["concat"], s["concat"])
            out[f"{head}ese.fc.weight"] = np.transpose(p["ese"]["fc"]["kernel"], (3, 2, 0, 1))
            out[f"{head}ese.fc.bias"] = p["ese"]["fc"]["bias"]
    return out


@pytest.fixture(scope="module")
def narrow_config():
    return mini.mini_config(backbone="vovnet99", backbone_base_channels=8)


@pytest.fixture(scope="module")
def abstract_model(narrow_config):
    from bevjax import predict

    return jax.eval_shape(lambda r: predict.init_params(narrow_config, r), jax.random.key(0))


@pytest.fixture(scope="module")
def dd3d_checkpoint(abstract_model, tmp_path_factory):
    """Random bevjax VoVNet variables and the DD3D-style .pth (detectron2's {'model': ...}
    with the FPN's own keys beside the network) written from them."""
    abstract = abstract_model
    backbone_abstract = {c: abstract[c]["image_backbone"] for c in ("params", "batch_stats")}
    variables = random_variables(backbone_abstract, np.random.default_rng(5))
    spec = backbone.vovnet_spec(99, 8)
    state = dd3d_state_dict(variables["params"], variables["batch_stats"], spec)
    state["backbone.fpn_lateral5.weight"] = np.zeros((32, 128, 1, 1), np.float32)
    tensors = collections.OrderedDict(
        (k, tensor_of(str(i), v)) for i, (k, v) in enumerate(state.items())
    )
    path = tmp_path_factory.mktemp("dd3d") / "dd3d_v99.pth"
    write_checkpoint(path, {"model": tensors, "iteration": 7})
    return variables, state, path


def backbone_leaves(tree, nested=True):
    """{'params/image_backbone/...': array} of a model's variables (nested) or of the
    backbone's own."""
    leaves = {}
    for collection in ("params", "batch_stats"):
        node = tree[collection]["image_backbone"] if nested else tree[collection]
        flat = jax.tree_util.tree_flatten_with_path(node)[0]
        for path, leaf in flat:
            keys = "/".join(getattr(k, "key", str(k)) for k in path)
            leaves[f"{collection}/image_backbone/{keys}"] = np.asarray(leaf)
    return leaves


def test_dd3d_checkpoint_round_trips_exactly(narrow_config, dd3d_checkpoint):
    variables, state, path = dd3d_checkpoint
    read = read_torch_checkpoint(path)
    assert list(read) == list(state)
    imported, report = import_state_dict(read, narrow_config, fill_missing=False)
    assert report.unused == ["backbone.fpn_lateral5.weight"]
    assert not any("image_backbone" in p for p in report.missing), report.summary()
    assert any(p.startswith("params/neck/") for p in report.missing)  # the rest: not in it
    original, got = backbone_leaves(variables, nested=False), backbone_leaves(imported)
    assert len(report.imported) == len(original) == len(state) - 1
    assert got.keys() == original.keys()
    for path, value in original.items():
        assert got[path].dtype == np.float32
        np.testing.assert_array_equal(got[path], value, err_msg=path)
    # One official key per bevjax leaf, and the torch names say which.
    assert report.imported["backbone.bottom_up.stage4.OSA4_9.ese.fc.weight"] == (
        "params/image_backbone/OSA4_9/ese/fc/kernel"
    )
    assert report.imported["backbone.bottom_up.stem.stem_3/norm.running_var"] == (
        "batch_stats/image_backbone/stem_3/norm/var"
    )


def test_detr3d_names_import_the_same(narrow_config, dd3d_checkpoint):
    # DETR3D's mmdet3d VoVNet: `img_backbone.` prefix, torch BatchNorm2d counters.
    variables, _, _ = dd3d_checkpoint
    spec = backbone.vovnet_spec(99, 8)
    state = dd3d_state_dict(
        variables["params"], variables["batch_stats"], spec, "img_backbone.", bn_counters=True
    )
    imported, report = import_state_dict(state, narrow_config, fill_missing=False)
    assert report.unused == [] and len(report.ignored) == 3 + 16 * 6
    original, got = backbone_leaves(variables, nested=False), backbone_leaves(imported)
    assert all(np.array_equal(got[p], v) for p, v in original.items())


def test_missing_extra_and_misshapen_keys_are_named(narrow_config, dd3d_checkpoint):
    _, state, _ = dd3d_checkpoint
    state = dict(state)
    dropped = "backbone.bottom_up.stage4.OSA4_7.layers.2.OSA4_7_2/norm.running_var"
    del state[dropped]
    extra = [  # a 10th stage-4 block, a stage / block-name mismatch, a sixth layer
        "backbone.bottom_up.stage4.OSA4_10.ese.fc.bias",
        "backbone.bottom_up.stage3.OSA4_1.ese.fc.bias",
        "backbone.bottom_up.stage2.OSA2_1.layers.5.OSA2_1_5/conv.weight",
    ]
    for key in extra:
        state[key] = np.zeros(3, np.float32)
    _, report = import_state_dict(state, narrow_config, fill_missing=False)
    backbone_missing = [p for p in report.missing if "image_backbone" in p]
    assert backbone_missing == ["batch_stats/image_backbone/OSA4_7/layers_2/norm/var"]
    assert sorted(report.unused) == sorted([*extra, "backbone.fpn_lateral5.weight"])
    assert "OSA4_7/layers_2/norm/var" in report.summary()
    bad = {"backbone.bottom_up.stage5.OSA5_2.ese.fc.bias": np.zeros(7, np.float32)}
    with pytest.raises(CheckpointMismatchError, match=r"OSA5_2\.ese\.fc\.bias.*\(7,\)"):
        import_state_dict(bad, narrow_config, fill_missing=False)


def test_param_labels_freeze_vovnet_stem_stage2_and_batchnorm(abstract_model):
    labels = param_labels(abstract_model["params"])["image_backbone"]
    for name in ("stem_1", "stem_3", "OSA2_1"):
        assert set(jax.tree.leaves(labels[name])) == {"frozen"}, name
    block = labels["OSA4_3"]
    assert set(jax.tree.leaves(block["layers_1"]["norm"])) == {"frozen"}
    assert set(jax.tree.leaves(block["layers_1"]["conv"])) == {"backbone"}
    assert set(jax.tree.leaves(block["ese"])) == {"backbone"}
