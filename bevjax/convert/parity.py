"""Stage-by-stage comparison of bevjax with a dump of the official code.

A dump is what `../shared/reference/make_ref.py` writes: `meta.json` (sizes, stages,
float64 tolerance floors), `official_ref.npz` (inputs, every stage's outputs and
intermediates, a float64 run of the same code) and `official_ckpt.pth` (the weights in an
official checkpoint). `compare_dump` imports the checkpoint, runs bevjax on every stage's
inputs through `reference_head` (and `reference_image_features` for the backbone stage)
and returns one row per compared quantity: the largest difference to the official float32
result, to the float64 result where the dump has it, and the tolerance.

Tolerances come from the floor the dump records: floor = max|f32 - f64| of the official
code itself. An output passes when |bevjax - f64| <= FLOOR_MULTIPLE * floor, or, where
the dump has no float64 copy, |bevjax - f32| <= 2 * FLOOR_MULTIPLE * floor (both float32
results may sit a floor's multiple from the float64 one). Intermediates have no floor of
their own: they take the largest relative floor (max_abs / ref_max_abs) of their stage's
outputs times their own magnitude. Integer and boolean quantities (rotation source
indices, hit masks) must be equal. Used by tests/test_reference_parity.py and
scripts/check_reference.py.
"""

from __future__ import annotations

import dataclasses
import json
import math
import os
from typing import Any

import jax.numpy as jnp
import ml_collections
import numpy as np

FLOOR_MULTIPLE = 4.0


@dataclasses.dataclass
class Dump:
    """One make_ref.py output directory, loaded."""

    path: str
    meta: dict[str, Any]
    arrays: Any  # np.lib.npyio.NpzFile or dict[str, np.ndarray]
    state_dict: dict[str, np.ndarray]

    def has(self, key: str) -> bool:
        return key in self.arrays

    def get(self, key: str) -> np.ndarray:
        return np.asarray(self.arrays[key])


@dataclasses.dataclass
class Row:
    stage: str
    name: str
    shape: tuple[int, ...]
    diff_f32: float  # max |bevjax - official float32|
    diff_f64: float  # max |bevjax - official float64| (nan where the dump has no f64 copy)
    tolerance: float  # for the f64 difference; the f32 one gets tolerance + f32 floor share
    floor: float  # the official code's own max |f32 - f64| this row's tolerance comes from

    @property
    def ok(self) -> bool:
        if not math.isnan(self.diff_f64):
            return self.diff_f64 <= self.tolerance
        return self.diff_f32 <= self.tolerance + FLOOR_MULTIPLE * self.floor


class _Merged:
    """A subset dump's arrays over its base dump's (inputs the two releases share)."""

    def __init__(self, own, base):
        self.own, self.base = own, base

    def __contains__(self, key: str) -> bool:
        return key in self.own or (key.startswith("inputs.") and key in self.base)

    def __getitem__(self, key: str) -> np.ndarray:
        return self.own[key] if key in self.own else self.base[key]


def load_dump(path: str, arrays_file: str = "official_ref.npz", base: str | None = None) -> Dump:
    """Read a dump directory (meta.json, `arrays_file`, official_ckpt.pth).

    `base`: a dump of the same seed and sizes whose weights (official_ckpt.pth) and
    `inputs.*` a subset dump shares (the 68e6af5 fixture is 66b65f3's weights and inputs
    with its own outputs).
    """
    from bevjax.convert.torch_reader import read_torch_checkpoint

    weights_dir = base or path
    required = [os.path.join(path, "meta.json"), os.path.join(path, arrays_file)]
    required.append(os.path.join(weights_dir, "official_ckpt.pth"))
    for name in required:
        if not os.path.isfile(name):
            raise FileNotFoundError(f"{name}: not part of a make_ref.py dump")
    with open(os.path.join(path, "meta.json")) as f:
        meta = json.load(f)
    arrays = np.load(os.path.join(path, arrays_file))
    if base is not None:
        arrays = _Merged(arrays, np.load(os.path.join(base, "official_ref.npz")))
    state_dict = read_torch_checkpoint(os.path.join(weights_dir, "official_ckpt.pth"))
    return Dump(path, meta, arrays, state_dict)


def dump_config(meta: dict[str, Any]) -> ml_collections.ConfigDict:
    """The `reference_config('tiny')` shrunk to a dump's architecture (meta['arch'])."""
    from bevjax.convert.reference import reference_config

    arch = meta["arch"]
    config = reference_config(
        "tiny",
        bev_size=arch["bev"],
        num_query=arch["num_query"],
        legacy_shift=bool(meta.get("legacy_shift", False)),
    )
    m = config.model
    m.embed_dims = arch["embed_dims"]
    m.num_heads = arch["num_heads"]
    m.ffn_dims = arch["ffn_dims"]
    m.num_encoder_layers = arch["enc_layers"]
    m.num_decoder_layers = arch["dec_layers"]
    m.num_cams = arch["num_cams"]
    m.tsa_points, m.sca_points, m.decoder_points = (
        arch["points"][k] for k in ("tsa", "sca", "dec")
    )
    backbone = arch.get("backbone")
    if backbone:
        m.backbone_base_channels = int(backbone["base_channels"])
        m.image_hw = tuple(backbone["img_hw"])
        m.image_valid_hw = tuple(backbone["img_hw"])
    return config


def _bev_first(x: np.ndarray) -> np.ndarray:
    """[H*W, B, C] (the official full head's layout) -> [B, H*W, C]; [B, ...] unchanged."""
    return np.transpose(x, (1, 0, 2)) if x.ndim == 3 and x.shape[1] == 1 and x.shape[0] > 1 else x


def _intermediate(tree: Any, path: str) -> np.ndarray:
    node = tree
    for part in path.split("/"):
        node = node[part]
    return np.asarray(node["__call__"][0])


def _row(stage, name, ours, ref32, ref64=None, floor=0.0, relative=None) -> Row:
    """One compared quantity. `floor`: its own float64 floor; `relative`: for an
    intermediate, a relative floor that scales with the quantity's magnitude."""
    ours = np.asarray(ours, np.float64)
    ref32 = np.asarray(ref32, np.float64)
    if ours.shape != ref32.shape:
        raise ValueError(f"{stage}.{name}: bevjax shape {ours.shape} vs official {ref32.shape}")
    diff32 = float(np.abs(ours - ref32).max()) if ours.size else 0.0
    diff64 = math.nan
    if ref64 is not None:
        diff64 = float(np.abs(ours - np.asarray(ref64, np.float64)).max())
    if relative is not None:
        floor = relative * max(float(np.abs(ref32).max()), 1e-12)
    return Row(stage, name, ours.shape, diff32, diff64, FLOOR_MULTIPLE * floor, floor)


def _same_layout(x: np.ndarray) -> np.ndarray:
    return x


def _queries_first(x: np.ndarray) -> np.ndarray:
    """bevjax [B, Q, C] -> the official decoder's [Q, B, C]."""
    return np.transpose(x, (1, 0, 2))


def _intermediate_map(num_encoder_layers: int, num_decoder_layers: int) -> list[tuple]:
    """(official dump key, bevjax module path, layout) of the compared module outputs."""
    encoder_l0 = (
        ("tsa_out", "temporal_self_attn"),
        ("norm0", "norm1"),
        ("sca_out", "spatial_cross_attn"),
        ("norm1", "norm2"),
        ("ffn_out", "ffn"),
    )
    decoder_l0 = (
        ("self_attn_out", "self_attn"),
        ("norm0", "norm1"),
        ("cross_attn_out", "cross_attn"),
        ("norm1", "norm2"),
        ("ffn_out", "ffn"),
    )
    pairs = [("can_bus_mlp_out", "encoder/can_bus_norm", _same_layout)]
    pairs += [(f"enc.L0.{k}", f"encoder/layers_0/{p}", _same_layout) for k, p in encoder_l0]
    pairs += [
        (f"enc.L{i}.out", f"encoder/layers_{i}", _same_layout) for i in range(num_encoder_layers)
    ]
    pairs += [(f"dec.L0.{k}", f"head/layers_0/{p}", _queries_first) for k, p in decoder_l0]
    pairs.append(("dec_in.reference_points_logits", "head/reference_points", lambda x: x[None]))
    return pairs


def compare_dump(
    dump: Dump,
    variables: dict[str, Any] | None = None,
    config: ml_collections.ConfigDict | None = None,
) -> list[Row]:
    """Every stage of `dump` against bevjax: weights imported from its checkpoint unless
    `variables` is given, `dump_config(dump.meta)` unless `config` is. Returns the rows;
    `all(r.ok for r in rows)` is parity."""
    from bevjax import geometry
    from bevjax.convert import keymap, reference
    from bevjax.nn import heads

    meta = dump.meta
    config = config if config is not None else dump_config(meta)
    m = config.model
    if variables is None:
        variables, report = keymap.import_state_dict(dump.state_dict, config)
        if report.missing or report.unused:
            raise ValueError(f"import of {dump.path} is not one to one:\n{report.summary()}")
    floors = meta["tolerance_floor"]
    bev_hw = tuple(m.bev_hw)
    feats = [dump.get("inputs.mlvl_feats0")]
    lidar2img = dump.get("inputs.lidar2img")[None]
    img_hw = tuple(int(v) for v in dump.get("inputs.img_shape_hw"))
    rows: list[Row] = []

    def f64(key: str):
        return dump.get(key) if dump.has(key) else None

    for stage, info in meta["stages"].items():
        floor = floors[stage]
        can_bus = dump.get(f"{stage}.in.can_bus")[None]
        prev = None
        if info["prev_bev"]:
            prev = _bev_first(dump.get(f"{stage}.in.prev_bev"))
        # One compiled call per config: the full head with its module outputs; get_bev_features
        # stages compare its bev_embed (the encoder does not depend on the decoder).
        out, intermediates = reference.reference_head(
            variables, config, feats, lidar2img, img_hw, can_bus, prev, return_intermediates=True
        )
        if not info["full_head"]:
            out = {"bev_embed": out["bev_embed"]}
        for name, value in out.items():
            rows.append(
                _row(
                    stage,
                    name,
                    value,
                    _bev_first(dump.get(f"{stage}.out.{name}")),
                    None
                    if f64(f"f64.{stage}.{name}") is None
                    else _bev_first(f64(f"f64.{stage}.{name}")),
                    floor[name]["max_abs"],
                )
            )
        # Intermediates: the largest relative floor of this stage's outputs.
        relative = max(f["max_abs"] / max(f["ref_max_abs"], 1e-12) for f in floor.values())

        # -- geometry and alignment (exact integer / boolean quantities where they can be)
        if dump.has(f"{stage}.enc_in.shift"):
            shift = geometry.reference_history_shift(can_bus[0], bev_hw, tuple(m.pc_range))
            official = dump.get(f"{stage}.enc_in.shift")
            rows.append(_row(stage, "enc_in.shift", np.asarray(shift)[None], official, floor=1e-7))
        if dump.has(f"{stage}.rotate_src_index"):
            # Rotate a map of (col + 1, row + 1): the copied cell of every output, 0 = fill.
            cols, rows_ = np.meshgrid(np.arange(bev_hw[1]), np.arange(bev_hw[0]), indexing="xy")
            index_map = np.stack([cols, rows_], -1).reshape(-1, 2).astype(np.float32) + 1
            rotated = geometry.reference_rotate_history(
                jnp.asarray(index_map), can_bus[0, 17], bev_hw, tuple(m.rotate_center)
            )
            ours = np.asarray(rotated).reshape(*bev_hw, 2) - 1
            official = dump.get(f"{stage}.rotate_src_index")
            rows.append(_row(stage, "rotate_src_index", ours, official))
        if dump.has(f"{stage}.bev_mask"):
            depth = m.num_pillar_heights
            pillars = geometry.pillar_points(*bev_hw, tuple(m.pc_range), depth)
            uv, valid = geometry.project_to_cameras(pillars.reshape(-1, 3), lidar2img[0], img_hw)
            num_cams = lidar2img.shape[1]
            hits = dump.get(f"{stage}.bev_mask")
            valid = np.asarray(valid).reshape(num_cams, 1, -1, depth)
            rows.append(_row(stage, "bev_mask", valid, hits))
            uv = np.asarray(uv).reshape(num_cams, 1, -1, depth, 2)
            official = dump.get(f"{stage}.reference_points_cam")
            hit = hits[..., None] & np.ones(2, bool)  # behind-camera points are not compared
            rows.append(
                _row(stage, "reference_points_cam (hits)", uv[hit], official[hit], relative=1e-6)
            )

        # -- module outputs, captured from bevjax's modules in the same call
        for key, path, layout in _intermediate_map(m.num_encoder_layers, m.num_decoder_layers):
            if dump.has(f"{stage}.{key}") and (info["full_head"] or not key.startswith("dec")):
                ours = layout(_intermediate(intermediates, path))
                rows.append(_row(stage, key, ours, dump.get(f"{stage}.{key}"), relative=relative))
        if info["full_head"]:
            if dump.has(f"{stage}.dec_out.inter_states"):
                states = np.stack(
                    [
                        _queries_first(_intermediate(intermediates, f"head/layers_{i}"))
                        for i in range(m.num_decoder_layers)
                    ]
                )
                official = dump.get(f"{stage}.dec_out.inter_states")
                rows.append(
                    _row(stage, "dec_out.inter_states", states, official, relative=relative)
                )
            if dump.has(f"{stage}.decode.bboxes_gravity"):
                rows.extend(_decode_rows(stage, out, dump, m, heads, floor))
    if dump.has("backbone.out.img_feats0"):
        rows.extend(_backbone_rows(dump, variables, config, floors["backbone"]["img_feats0"]))
    return rows


def _decode_rows(stage, out, dump, m, heads, floor) -> list[Row]:
    """The top-K decode of the last layer vs the official NMSFreeCoder output.

    The selected scores must agree as sorted lists (ties between near-equal random scores
    may swap places). Each official box is traced to its query through the official
    `all_bbox_preds` (exact: the same tensor decoded) and compared with bevjax's decoded
    box of that query; the yaw in the devkit convention (bevjax's), yaw = -yaw_official
    - pi / 2.
    """
    from bevjax import geometry
    from bevjax.convert.keymap import official_box_code

    logits = np.asarray(out["all_cls_scores"][-1, 0])  # [Q, K]
    code = official_box_code(np.asarray(out["all_bbox_preds"][-1, 0]))  # bevjax's code
    detections = heads.decode_detections(
        jnp.asarray(logits)[None],
        jnp.asarray(code)[None],
        int(m.max_detections),
        tuple(m.post_center_range),
    )
    valid = np.asarray(detections["valid"][0])
    scores = np.sort(np.asarray(detections["scores"][0])[valid])[::-1]
    ref_boxes = dump.get(f"{stage}.decode.bboxes_gravity").astype(np.float64)
    ref_scores = dump.get(f"{stage}.decode.scores")
    # The official boxes of every query (its own preds, decoded as NMSFreeCoder does).
    official = dump.get(f"{stage}.out.all_bbox_preds")[-1, 0].astype(np.float64)
    official_boxes = np.concatenate(
        [
            official[:, [0, 1, 4]],
            np.exp(official[:, [2, 3, 5]]),
            np.arctan2(official[:, 6:7], official[:, 7:8]),
            official[:, 8:10],
        ],
        axis=-1,
    )
    query = np.argmin(np.abs(ref_boxes[:, None, :] - official_boxes[None]).sum(-1), axis=1)
    ours = np.asarray(geometry.decode_boxes(jnp.asarray(code)))[query]
    expected = ref_boxes.copy()
    expected[:, 6] = -expected[:, 6] - np.pi / 2  # official yaw -> devkit / bevjax yaw
    yaw_error = np.abs(np.angle(np.exp(1j * (ours[:, 6] - expected[:, 6]))))
    box_floor = floor["all_bbox_preds"]["max_abs"]
    count = len(scores)
    return [
        Row(stage, "decode.count", (1,), float(abs(count - len(ref_scores))), math.nan, 0.0, 0.0),
        _row(
            stage,
            "decode.scores (sorted)",
            scores[: len(ref_scores)],
            ref_scores,
            None,
            floor["all_cls_scores"]["max_abs"],
        ),
        _row(
            stage,
            "decode.centre_size_velocity",
            ours[:, [0, 1, 2, 3, 4, 5, 7, 8]],
            expected[:, [0, 1, 2, 3, 4, 5, 7, 8]],
            None,
            box_floor,
        ),
        Row(
            stage, "decode.yaw (devkit)", (len(query),), float(yaw_error.max()), math.nan, 1e-4, 0.0
        ),
    ]


def _backbone_rows(dump, variables, config, floor) -> list[Row]:
    from bevjax.convert import reference

    imgs = dump.get("backbone.in.imgs")
    feats, captured = reference.reference_image_features(
        variables, config, imgs, return_intermediates=True
    )
    rows = [
        _row(
            "backbone",
            "img_feats0",
            feats[0],
            dump.get("backbone.out.img_feats0"),
            dump.get("f64.backbone.img_feats0") if dump.has("f64.backbone.img_feats0") else None,
            floor["max_abs"],
        )
    ]
    backbone = captured["image_backbone"]  # [B * N, h, w, c]: image 0 is row 0
    relative = floor["max_abs"] / floor["ref_max_abs"]
    for stage in range(1, 5):
        blocks = sorted(k for k in backbone if k.startswith(f"layer{stage}_"))
        last = max(blocks, key=lambda k: int(k.split("_")[1]))
        ours = np.transpose(np.asarray(backbone[last]["__call__"][0][:1]), (0, 3, 1, 2))
        key = f"backbone.layer{stage}"
        if dump.has(key):
            rows.append(_row("backbone", f"layer{stage}", ours, dump.get(key), relative=relative))
    return rows


def format_rows(rows: list[Row]) -> str:
    """A markdown table of the rows."""
    lines = [
        "| stage | quantity | shape | max abs vs f32 | max abs vs f64 | tolerance | ok |",
        "|---|---|---|---|---|---|---|",
    ]
    for r in rows:
        f64 = "-" if math.isnan(r.diff_f64) else f"{r.diff_f64:.2e}"
        lines.append(
            f"| {r.stage} | {r.name} | {list(r.shape)} | {r.diff_f32:.2e} | {f64} | "
            f"{r.tolerance:.2e} | {'yes' if r.ok else 'NO'} |"
        )
    return "\n".join(lines)
