"""The reference-compatibility switches and the official behaviours bevjax now follows
(issue: reference fidelity), each against a hand-computed case or an independent
transcription of the official code; and the checkpoint import path end to end.

The stage-by-stage comparison with the official code's own outputs is
tests/test_reference_parity.py.
"""

from __future__ import annotations

import functools
import math
import os
import subprocess
import sys

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from torch_format import save_state_dict

from bevjax import checkpoint as checkpoint_lib
from bevjax import geometry
from bevjax import model as model_lib
from bevjax.convert import (
    import_state_dict,
    keymap,
    official_box_code,
    parity,
    reference_head,
    reference_image_features,
)
from bevjax.nn import attention

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
PINNED = os.path.join(ROOT, "tests", "fixtures", "reference", "66b65f3")


@pytest.fixture(scope="module")
def pinned():
    return parity.load_dump(PINNED)


# ------------------------------------------------------------------ can_bus
def test_reference_can_bus_forms_the_official_deltas():
    """Absolute dataset values -> deltas of [0:3] and [17] to the previous frame, the rest
    as given; a scene start (no continuation) zeroes only [0:3] and [17]; the yaw change
    is not wrapped (359 -> 1 degrees is -358, as the official MLP sees it)."""
    cur = np.arange(18, dtype=np.float32)[None].repeat(2, 0)
    cur[:, 0:3] = [[1000.5, -200.25, 3.0], [10.0, 20.0, 0.0]]
    cur[:, 17] = [1.0, 90.0]
    prev = np.array([[999.5, -200.75, 3.0, 359.0], [9.0, 19.0, 0.0, 45.0]], np.float32)
    out = np.asarray(model_lib.reference_can_bus(cur, prev, jnp.array([True, False])))
    np.testing.assert_allclose(out[0, 0:3], [1.0, 0.5, 0.0], atol=1e-4)
    assert out[0, 17] == -358.0
    np.testing.assert_array_equal(out[1, 0:3], 0.0)
    assert out[1, 17] == 0.0
    np.testing.assert_array_equal(out[:, 3:17], cur[:, 3:17])


# ------------------------------------------------------------ alignment
def test_reference_rotation_hand_cases():
    rng = np.random.default_rng(0)
    bev = rng.normal(size=(16, 3)).astype(np.float32)
    rotate = jax.jit(geometry.reference_rotate_history, static_argnums=(2, 3))
    # 0 degrees: the identity whatever the centre.
    np.testing.assert_array_equal(rotate(bev, 0.0, (4, 4), (100.0, 100.0)), bev)
    # 90 degrees about the grid centre: cell (r, c) takes (row c, col 3 - r), np.rot90.
    out = np.asarray(rotate(bev, 90.0, (4, 4), (2.0, 2.0))).reshape(4, 4, 3)
    np.testing.assert_array_equal(out, np.rot90(bev.reshape(4, 4, 3), 1))
    # About the official fixed pixel (100, 100) a 4 x 4 grid rotated by 5 degrees reads
    # from ~8 cells away (the rotation equals a centred one plus a translation): outside.
    out = np.asarray(rotate(bev, 5.0, (4, 4), (100.0, 100.0)))
    assert np.count_nonzero(np.all(out == 0, axis=1)) == 16


def test_reference_shift_hand_cases():
    """1 m forward (the ego heading 30 degrees in the world) shifts the history's TSA
    reference points by +1 / 102.4 in y; 1 m to the left by -1 / 102.4 in x (the
    nuScenes LIDAR_TOP axes the official formula assumes)."""
    yaw = math.radians(30.0)
    forward = np.zeros(18, np.float32)
    forward[0:2] = [math.cos(yaw), math.sin(yaw)]
    forward[16] = yaw
    np.testing.assert_allclose(
        geometry.reference_history_shift(forward, (50, 50)), [0.0, 1 / 102.4], atol=1e-7
    )
    left = forward.copy()
    left[0:2] = [-math.sin(yaw), math.cos(yaw)]
    np.testing.assert_allclose(
        geometry.reference_history_shift(left, (50, 50)), [-1 / 102.4, 0.0], atol=1e-7
    )


# ------------------------------------------------------------ images
def official_grid_mask_np(height, width, d, st_h, st_w, ratio=0.5):
    """The official GridMask.forward (use_h, use_w, rotate 1, mode 1), transcribed."""
    hh, ww = int(1.5 * height), int(1.5 * width)
    stripe = min(max(int(d * ratio + 0.5), 1), d - 1)
    mask = np.ones((hh, ww), np.float32)
    for i in range(hh // d):
        s = d * i + st_h
        mask[s : min(s + stripe, hh), :] *= 0
    for i in range(ww // d):
        s = d * i + st_w
        mask[:, s : min(s + stripe, ww)] *= 0
    mask = mask[(hh - height) // 2 : (hh - height) // 2 + height, (ww - width) // 2 :]
    return 1 - mask[:, :width]  # mode 1: keep the stripes


def test_grid_mask_pattern_matches_the_official_loops():
    rng = np.random.default_rng(1)
    stripes = jax.jit(model_lib.grid_mask_stripes, static_argnums=4)
    for height, width in ((480, 800), (37, 61), (64, 96)):
        for _ in range(6):
            d = int(rng.integers(2, height))
            st_h, st_w = int(rng.integers(d)), int(rng.integers(d))
            stripe = min(max(int(d * 0.5 + 0.5), 1), d - 1)
            ours = np.asarray(stripes(d, stripe, st_h, st_w, (height, width)))
            expected = official_grid_mask_np(height, width, d, st_h, st_w)
            np.testing.assert_array_equal(ours, expected.astype(bool))


def test_grid_mask_is_applied_with_its_probability():
    draw = jax.jit(lambda k: jnp.any(~model_lib.grid_mask_keep(k, (32, 48), 0.7)))
    applied = [bool(draw(k)) for k in jax.random.split(jax.random.key(0), 300)]
    assert abs(np.mean(applied) - 0.7) < 0.08


def test_padding_and_grid_mask_holes_are_zero_after_normalisation():
    """The official pipeline normalises, pads with 0 and multiplies GridMask into the
    normalised images; black uint8 pixels would be -mean / std instead."""
    module = model_lib.BEVFormer(
        backbone="cnn", image_hw=(32, 48), image_valid_hw=(28, 40), grid_mask_prob=1.0
    )
    images = jnp.zeros((2, 3, 32, 48, 3), jnp.uint8) + 200
    apply = functools.partial(module.apply, {}, method=module.normalise_images)
    evaluated = np.asarray(apply(images, False))
    assert np.all(evaluated[:, :, 28:] == 0) and np.all(evaluated[:, :, :, 40:] == 0)
    assert np.all(evaluated[:, :, :28, :40] != 0)  # no GridMask outside training
    trained = np.asarray(apply(images, True, rngs={"augment": jax.random.key(3)}))
    holes = np.all(trained == 0, axis=-1)  # [B, N, H, W]
    inside = holes[:, :, :28, :40]
    assert 0 < inside.mean() < 1
    for b in range(2):  # one mask for all cameras of a sample, another sample another one
        assert all(np.array_equal(holes[b, 0], holes[b, n]) for n in range(3))
    assert not np.array_equal(holes[0, 0], holes[1, 0])
    np.testing.assert_array_equal(trained[~holes], evaluated[~holes])


# ------------------------------------------------------- decoder self-attention
def test_decoder_self_attention_drops_attention_probabilities():
    """mmcv MultiheadAttention(dropout=0.1) drops the attention probabilities and the
    projected output. With identical rows, attention is uniform over identical values, so
    without attention dropout every element of the training output would be 0 or the eval
    output / (1 - p); dropped probabilities give other values."""
    module = attention.MultiHeadSelfAttention(embed_dims=16, num_heads=4, dropout=0.5)
    row = np.random.default_rng(2).normal(size=(1, 1, 16)).astype(np.float32)
    x = jnp.asarray(np.repeat(row, 12, axis=1))
    pos = jnp.zeros_like(x)
    variables = module.init(jax.random.key(0), x, pos)
    evaluated = np.asarray(module.apply(variables, x, pos)) - np.asarray(x)
    trained = np.asarray(
        module.apply(variables, x, pos, deterministic=False, rngs={"dropout": jax.random.key(1)})
    ) - np.asarray(x)
    ratio = trained / evaluated
    plain = np.isclose(ratio, 0.0, atol=1e-5) | np.isclose(ratio, 2.0, atol=1e-4)
    assert plain.mean() < 0.9, "only the output was dropped"


# ------------------------------------------------------------ box convention
def test_imported_regression_head_regresses_the_devkit_yaw():
    """yaw_official = -yaw - pi / 2 (mmdet3d 0.17 LiDAR boxes vs the devkit): the last
    layer's rows 6, 7 are swapped and negated on import, so bevjax's code holds
    (sin, cos) of the devkit yaw and `official_box_code` gives the official code back."""
    rng = np.random.default_rng(3)
    weight, bias = rng.normal(size=(10, 8)), rng.normal(size=10)
    features = rng.normal(size=(5, 8))
    official = features @ weight.T + bias  # torch Linear
    ours = features @ keymap._yaw_linear(weight) + keymap._yaw_rows(bias)
    np.testing.assert_allclose(
        ours[:, [0, 1, 2, 3, 4, 5, 8, 9]], official[:, [0, 1, 2, 3, 4, 5, 8, 9]]
    )
    yaw_official = np.arctan2(official[:, 6], official[:, 7])
    yaw = np.arctan2(ours[:, 6], ours[:, 7])
    np.testing.assert_allclose(np.cos(yaw - (-yaw_official - np.pi / 2)), 1.0, atol=1e-12)
    np.testing.assert_allclose(official_box_code(ours), official, atol=1e-12)


# ------------------------------------------------------------ key maps
def test_torchvision_and_fcos3d_backbones_map_onto_the_same_parameters(pinned):
    config = parity.dump_config(pinned.meta)
    full, _ = import_state_dict(pinned.state_dict, config)
    backbone = {k: v for k, v in pinned.state_dict.items() if k.startswith("img_backbone.")}
    torchvision = {k[len("img_backbone.") :]: v for k, v in backbone.items()}
    torchvision["fc.weight"], torchvision["fc.bias"] = np.zeros((10, 256)), np.zeros(10)
    variables, report = import_state_dict(torchvision, config, init_variables=full)
    assert report.unused == ["fc.bias", "fc.weight"]
    assert all(
        p.startswith(("params/neck", "params/encoder", "params/head")) for p in report.missing
    )
    np.testing.assert_array_equal(
        variables["params"]["image_backbone"]["layer3_0"]["conv2"]["kernel"],
        full["params"]["image_backbone"]["layer3_0"]["conv2"]["kernel"],
    )
    fcos3d = {
        k.replace("img_backbone.", "module.backbone.").replace("img_neck.", "neck."): v
        for k, v in pinned.state_dict.items()
        if k.startswith(("img_backbone.", "img_neck."))
    }
    fcos3d["bbox_head.cls_convs.0.conv.weight"] = np.zeros((3, 3, 3, 3))
    variables, report = import_state_dict(fcos3d, config, init_variables=full)
    assert report.unused == ["bbox_head.cls_convs.0.conv.weight"]
    np.testing.assert_array_equal(
        variables["params"]["neck"]["fpn_convs_0"]["kernel"],
        full["params"]["neck"]["fpn_convs_0"]["kernel"],
    )
    bad = dict(pinned.state_dict)
    bad["pts_bbox_head.bev_embedding.weight"] = np.zeros((63, 32), np.float32)
    with pytest.raises(keymap.CheckpointMismatchError, match="bev_embedding"):
        import_state_dict(bad, config)


# ------------------------------------------------------ streaming reference model
def test_streaming_frame_step_is_the_reference_head(pinned):
    """The product path (frame_step with the reference config: uint8 images, absolute
    dataset can_bus, the state carrying the previous BEV and can_bus) equals the official
    call convention (reference_head on the same images' features, official can_bus
    deltas, the previous frame's bev_embed), frame after frame."""
    config = parity.dump_config(pinned.meta)
    m = config.model
    m.image_valid_hw = (60, 96)  # 4 padded rows: zero after normalisation
    variables, _ = import_state_dict(pinned.state_dict, config)
    height, width = m.image_hw
    lidar2img = pinned.get("inputs.lidar2img").astype(np.float64)
    lidar2img[:, 0] *= width / 800.0
    lidar2img[:, 1] *= height / 480.0
    rng = np.random.default_rng(4)
    poses = [(np.array([600.0, 1200.0, 0.5]), 350.0), (np.array([600.9, 1200.4, 0.5]), 358.5)]
    step = jax.jit(functools.partial(model_lib.frame_step, config=config))
    state = model_lib.init_state(config, 1)
    prev_bev, prev_pose = None, None
    for t, (position, yaw_deg) in enumerate(poses):
        images = rng.integers(0, 256, size=(1, 2, height, width, 3), dtype=np.uint8)
        absolute = np.zeros(18)
        absolute[0:3] = position
        absolute[3:7] = [
            math.cos(math.radians(yaw_deg) / 2),
            0,
            0,
            math.sin(math.radians(yaw_deg) / 2),
        ]
        absolute[7:16] = rng.normal(size=9)
        absolute[16], absolute[17] = math.radians(yaw_deg), yaw_deg
        frame = {
            "images": images,
            "lidar2img": lidar2img[None].astype(np.float32),
            "bev2global": np.eye(4, dtype=np.float32)[None],
            "can_bus": absolute[None].astype(np.float32),
            "timestamp": np.array([0.5 * t]),
            "scene_id": np.array([7], np.int32),
        }
        outputs, state = step(variables, state, frame)
        official = absolute.copy()
        if prev_pose is None:
            official[0:3], official[17] = 0.0, 0.0
        else:
            official[0:3] = position - prev_pose[0]
            official[17] = yaw_deg - prev_pose[1]
        normalised = (images.astype(np.float64) - [123.675, 116.28, 103.53]) / [
            58.395,
            57.12,
            57.375,
        ]
        normalised[:, :, 60:] = 0.0
        feats = reference_image_features(
            variables, config, np.transpose(normalised, (0, 1, 4, 2, 3))
        )
        expected = reference_head(
            variables, config, feats, lidar2img[None], (height, width), official[None], prev_bev
        )
        np.testing.assert_allclose(outputs["bev"], expected["bev_embed"], atol=2e-5, rtol=1e-5)
        np.testing.assert_allclose(
            outputs["cls_logits"], expected["all_cls_scores"], atol=2e-5, rtol=1e-5
        )
        np.testing.assert_allclose(
            official_box_code(np.asarray(outputs["box_code"])),
            expected["all_bbox_preds"],
            atol=2e-4,
            rtol=1e-5,
        )
        assert bool(outputs["diagnostics"]["history_used"][0]) == (t > 0)
        prev_bev, prev_pose = np.asarray(outputs["bev"]), (position, yaw_deg)


def test_reference_alignment_needs_the_reference_can_bus():
    from bevjax.config import get_config

    config = get_config("nano")
    config.model.history_alignment = "reference"
    with pytest.raises(ValueError, match="can_bus_mode='reference'"):
        model_lib.build_model(config)
    config.model.history_alignment = "nearest"
    with pytest.raises(ValueError, match="history_alignment must be one of"):
        model_lib.build_model(config)


# ------------------------------------------------------------ import script
def test_import_script_round_trip_and_refusals(pinned, tmp_path):
    """The documented command (a subprocess, as a user runs it), then the refusals through
    the same function it calls."""
    from bevjax.convert import reference_config

    arch = pinned.meta["arch"]
    shrunk = {
        "model.embed_dims": arch["embed_dims"],
        "model.num_heads": arch["num_heads"],
        "model.ffn_dims": arch["ffn_dims"],
        "model.num_cams": arch["num_cams"],
        "model.backbone_base_channels": arch["backbone"]["base_channels"],
        "model.image_hw": tuple(arch["backbone"]["img_hw"]),
        "model.image_valid_hw": tuple(arch["backbone"]["img_hw"]),
    }
    sets = [arg for key, value in shrunk.items() for arg in ("--set", f"{key}={value}")]
    pth = os.path.join(PINNED, "official_ckpt.pth")
    out = tmp_path / "imported"
    sizes = ["--bev_size", str(arch["bev"]), "--num_query", str(arch["num_query"])]
    done = subprocess.run(
        [sys.executable, "-m", "scripts.import_checkpoint", "--preset", "tiny", *sizes, *sets]
        + ["--checkpoint", pth, "--out", str(out)],
        cwd=ROOT,
        capture_output=True,
        text=True,
    )
    assert done.returncode == 0, done.stderr
    assert "0 bevjax parameters missing, 0 keys unused" in done.stdout
    config = checkpoint_lib.load_config(str(out))
    variables, step = checkpoint_lib.load_variables(str(out), config)
    assert step is None
    expected, _ = import_state_dict(pinned.state_dict, parity.dump_config(pinned.meta))
    same = jax.tree.map(lambda a, b: np.array_equal(np.asarray(a), b), variables, expected)
    assert all(jax.tree.leaves(same))
    # A backbone alone: refused without --allow_missing, and nothing written.
    backbone_only = save_state_dict(
        tmp_path / "backbone.pth",
        {k: v for k, v in pinned.state_dict.items() if k.startswith("img_backbone.")},
    )
    refused = tmp_path / "refused"
    with pytest.raises(ValueError, match="--allow_missing"):
        checkpoint_lib.import_official_checkpoint(str(backbone_only), str(refused), config)
    assert not refused.exists() and not list(tmp_path.glob("refused.partial-*"))
    # The wrong size for the checkpoint: a clear error naming the parameter.
    wrong = reference_config("tiny", arch["bev"], arch["num_query"])
    with pytest.raises(keymap.CheckpointMismatchError, match="does not fit"):
        checkpoint_lib.import_official_checkpoint(pth, str(refused), wrong)
    with pytest.raises(FileExistsError):
        checkpoint_lib.import_official_checkpoint(pth, str(out), config)
    config.model.embed_dims = 64
    with pytest.raises(checkpoint_lib.CheckpointError, match="does not fit config.model"):
        checkpoint_lib.load_variables(str(out), config)


@pytest.mark.parametrize("preset", ["tiny", "small", "base"])
def test_full_size_official_keys_map_one_to_one(preset):
    """Every key of the official full-size model (names and shapes read off the official
    modules built from the official config files: ResNet-101 + DCNv2 caffe style, the
    4-level FPN of base, 6 encoder layers, 900 queries) fills exactly one bevjax
    parameter of `reference_config(preset)`, and every bevjax parameter gets one."""
    import json

    from bevjax.convert import reference_config

    with open(os.path.join(ROOT, "tests", "fixtures", "reference", "official_keys.json")) as f:
        keys = json.load(f)
    state_dict = {
        key: np.zeros(shape, dtype=np.dtype(dtype)) for key, (shape, dtype) in keys[preset].items()
    }
    _, report = import_state_dict(state_dict, reference_config(preset), fill_missing=False)
    assert report.missing == [] and report.unused == [], report.summary()
    torchvision = {
        k: np.zeros(s, np.dtype(d)) for k, (s, d) in keys["torchvision_resnet50"].items()
    }
    if preset == "tiny":
        _, report = import_state_dict(torchvision, reference_config(preset), fill_missing=False)
        assert report.unused == ["fc.bias", "fc.weight"]
        assert not any("image_backbone" in p for p in report.missing)
