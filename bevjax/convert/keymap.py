"""Official BEVFormer state dicts -> bevjax variables, one key at a time (SPEC 8, 9).

`import_state_dict(state_dict, config)` maps every key of an official checkpoint (the
names of fundamentalvision/BEVFormer's `BEVFormer` detector: `img_backbone.*`,
`img_neck.*`, `pts_bbox_head.*`; or `backbone.*` / `neck.*` of an mmdet3d FCOS3D
checkpoint; or a bare torchvision / mmdet ResNet; or a VoVNet-99 of DD3D
(`backbone.bottom_up.*`), DETR3D (`img_backbone.*`) or vovnet-detectron2 (bare)) onto the
parameter tree of
`bevjax.model.BEVFormer` built from `config`, and reports what matched.

Layouts: PyTorch Conv2d weights are [out, in, kh, kw] (Flax [kh, kw, in, out]), Linear
weights [out, in] (Flax [in, out]), `nn.MultiheadAttention.in_proj_weight` [3C, C] with
rows q | k | v (Flax's packed kernel [C, 3C]); BatchNorm weight / bias / running_mean /
running_var become scale / bias and the 'batch_stats' mean / var.

Two values change on the way in, both exactly (negation and reordering):
- the official `level_embeds` table has 4 rows (`num_feature_levels`) whatever the number
  of FPN levels used; the model reads row l for level l, so only the used rows come in;
- box code slots 6, 7 (sin, cos of the yaw): the official head regresses the mmdet3d 0.17
  LiDAR yaw, yaw_official = -yaw - pi / 2 of the devkit / bevjax yaw (the length axis
  along (cos yaw, sin yaw)). Then sin(yaw) = -cos(yaw_official) and cos(yaw) =
  -sin(yaw_official), so the last layer of every regression branch gets its rows 6 and 7
  swapped and negated: the imported head regresses bevjax's code directly, and its
  detections, losses and the devkit-exact metrics see the right yaw. Sizes (w, l, h) and
  velocities (vx, vy) are in the same order and frame in both. `official_box_code`
  undoes it for comparisons with the official outputs.
"""

from __future__ import annotations

import dataclasses
import functools
import json
import re
from collections.abc import Callable, Mapping
from typing import Any

import jax
import numpy as np

# Buffers that hold no weight: consumed knowingly, reported neither as used nor unused.
IGNORED_BUFFERS = re.compile(r"(^|\.)(num_batches_tracked|code_weights)$")


@dataclasses.dataclass
class ImportReport:
    """What `import_state_dict` did.

    imported: official key -> bevjax path ('params/...' or 'batch_stats/...') it filled.
    missing: bevjax paths no official key filled (they keep a fresh initialisation).
    unused: official keys nothing reads (besides the ignored buffers).
    ignored: the buffers consumed knowingly (num_batches_tracked, code_weights).
    """

    imported: dict[str, str] = dataclasses.field(default_factory=dict)
    missing: list[str] = dataclasses.field(default_factory=list)
    unused: list[str] = dataclasses.field(default_factory=list)
    ignored: list[str] = dataclasses.field(default_factory=list)

    def summary(self) -> str:
        """A few lines for a terminal."""
        lines = [
            f"imported {len(self.imported)} tensors, ignored {len(self.ignored)} buffers, "
            f"{len(self.missing)} bevjax parameters missing, {len(self.unused)} keys unused"
        ]
        for title, items in (("missing", self.missing), ("unused", self.unused)):
            shown = items[:20]
            lines += [f"  {title}: {item}" for item in shown]
            if len(items) > len(shown):
                lines.append(f"  ... and {len(items) - len(shown)} more {title}")
        return "\n".join(lines)


class CheckpointMismatchError(ValueError):
    """An official tensor whose shape does not fit the bevjax parameter it maps to."""


# ------------------------------------------------------------------ transforms
def _conv(w: np.ndarray) -> np.ndarray:
    return np.transpose(w, (2, 3, 1, 0))  # [out, in, kh, kw] -> [kh, kw, in, out]


def _linear(w: np.ndarray) -> np.ndarray:
    return np.transpose(w)  # [out, in] -> [in, out]


def _same(w: np.ndarray) -> np.ndarray:
    return w


def _yaw_rows(x: np.ndarray) -> np.ndarray:
    """Box code slots (6, 7) = (sin, cos) of the official yaw -> of bevjax's yaw."""
    out = np.array(x, copy=True)
    out[..., 6], out[..., 7] = -x[..., 7], -x[..., 6]
    return out


def _yaw_linear(w: np.ndarray) -> np.ndarray:
    return _yaw_rows(_linear(w))


def official_box_code(code: np.ndarray | jax.Array) -> np.ndarray | jax.Array:
    """bevjax box code [..., 10] -> the official one (mmdet3d 0.17 yaw); its own inverse
    up to the sign flip: official (sin, cos) = (-cos, -sin) of bevjax's."""
    sin, cos = code[..., 6], code[..., 7]
    if isinstance(code, np.ndarray):
        out = code.copy()
        out[..., 6], out[..., 7] = -cos, -sin
        return out
    return code.at[..., 6].set(-cos).at[..., 7].set(-sin)


# ----------------------------------------------------------------------- rules
Transform = Callable[[np.ndarray], np.ndarray]
_BN = {"weight": ("params", "scale"), "bias": ("params", "bias")}
_BN_STATS = {"running_mean": ("batch_stats", "mean"), "running_var": ("batch_stats", "var")}


def _rule_table() -> list[tuple[re.Pattern, Callable[[re.Match], tuple[str, Transform]]]]:
    """(pattern on the key with its prefix removed, match -> (bevjax path, transform))."""
    rules: list[tuple[str, Callable[[re.Match], tuple[str, Transform]]]] = []

    def add(pattern: str, build: Callable[[re.Match], tuple[str, Transform]]) -> None:
        rules.append((pattern, build))

    # -- image backbone (mmdet ResNet = torchvision layout), relative to the backbone
    def norm(module: str, leaf: str, collection_root: str = "image_backbone") -> tuple:
        collection, name = {**_BN, **_BN_STATS}[leaf]
        return f"{collection}/{collection_root}/{module}/{name}", _same

    add(r"backbone\.conv1\.weight", lambda m: ("params/image_backbone/conv1/kernel", _conv))
    add(
        r"backbone\.bn1\.(weight|bias|running_mean|running_var)",
        lambda m: norm("bn1", m[1]),
    )
    add(
        r"backbone\.layer(\d)\.(\d+)\.conv(\d)\.weight",
        lambda m: (f"params/image_backbone/layer{m[1]}_{m[2]}/conv{m[3]}/kernel", _conv),
    )
    add(  # DCNv2 (mmcv ModulatedDeformConv2dPack): the offset / mask conv
        r"backbone\.layer(\d)\.(\d+)\.conv2\.conv_offset\.(weight|bias)",
        lambda m: (
            f"params/image_backbone/layer{m[1]}_{m[2]}/conv2/conv_offset/"
            + ("kernel" if m[3] == "weight" else "bias"),
            _conv if m[3] == "weight" else _same,
        ),
    )
    add(
        r"backbone\.layer(\d)\.(\d+)\.bn(\d)\.(weight|bias|running_mean|running_var)",
        lambda m: norm(f"layer{m[1]}_{m[2]}/bn{m[3]}", m[4]),
    )
    add(
        r"backbone\.layer(\d)\.(\d+)\.downsample\.0\.weight",
        lambda m: (f"params/image_backbone/layer{m[1]}_{m[2]}/downsample_conv/kernel", _conv),
    )
    add(
        r"backbone\.layer(\d)\.(\d+)\.downsample\.1\.(weight|bias|running_mean|running_var)",
        lambda m: norm(f"layer{m[1]}_{m[2]}/downsample_bn", m[3]),
    )
    # -- VoVNet-99 (vovnet-detectron2's names, kept by DD3D and DETR3D): `stem.stem_{n}/`,
    # `stage{s}.OSA{s}_{b}.layers.{i}.OSA{s}_{b}_{i}/`, `...concat.OSA{s}_{b}_concat/`, each
    # `conv.weight` + `norm.*`, and `...ese.fc.{weight,bias}`. DD3D's detectron2 FPN holds
    # the network as `bottom_up`; its own FPN keys (`backbone.fpn_*`) stay unused.
    vov = r"backbone\.(?:bottom_up\.)?"
    unit = r"/(?:conv\.(weight)|norm\.(weight|bias|running_mean|running_var))"

    def conv_norm(module: str, m: re.Match) -> tuple[str, Transform]:
        conv_leaf, norm_leaf = m.group(m.re.groups - 1), m.group(m.re.groups)
        if conv_leaf:
            return f"params/image_backbone/{module}/conv/kernel", _conv
        return norm(f"{module}/norm", norm_leaf)

    add(vov + r"stem\.stem_([123])" + unit, lambda m: conv_norm(f"stem_{m[1]}", m))
    osa = vov + r"stage([2-5])\.OSA\1_(\d+)\."  # the block's stage repeats in its name
    add(
        osa + r"layers\.(\d+)\.OSA\1_\2_\3" + unit,
        lambda m: conv_norm(f"OSA{m[1]}_{m[2]}/layers_{m[3]}", m),
    )
    add(osa + r"concat\.OSA\1_\2_concat" + unit, lambda m: conv_norm(f"OSA{m[1]}_{m[2]}/concat", m))
    add(
        osa + r"ese\.fc\.(weight|bias)",
        lambda m: (
            f"params/image_backbone/OSA{m[1]}_{m[2]}/ese/fc/"
            + ("kernel" if m[3] == "weight" else "bias"),
            _conv if m[3] == "weight" else _same,
        ),
    )
    # -- neck (mmdet FPN; ConvModule wraps the conv as `.conv`)
    add(
        r"neck\.(lateral|fpn)_convs\.(\d+)\.conv\.(weight|bias)",
        lambda m: (
            f"params/neck/{m[1]}_convs_{m[2]}/" + ("kernel" if m[3] == "weight" else "bias"),
            _conv if m[3] == "weight" else _same,
        ),
    )

    # -- BEVFormer head
    def dense(path: str, leaf: str, yaw: bool = False) -> tuple[str, Transform]:
        if leaf == "weight":
            return f"params/{path}/kernel", _yaw_linear if yaw else _linear
        return f"params/{path}/bias", _yaw_rows if yaw else _same

    def layer_norm(path: str, leaf: str) -> tuple[str, Transform]:
        return f"params/{path}/" + ("scale" if leaf == "weight" else "bias"), _same

    head = r"head\."
    add(head + r"bev_embedding\.weight", lambda m: ("params/encoder/bev_embedding", _same))
    add(
        head + r"positional_encoding\.(row|col)_embed\.weight",
        lambda m: (f"params/encoder/positional_{m[1]}", _same),
    )
    add(head + r"query_embedding\.weight", lambda m: ("params/head/query_embedding", _same))
    tr = head + r"transformer\."
    add(tr + r"level_embeds", lambda m: ("params/encoder/level_embeds", _same))
    add(tr + r"cams_embeds", lambda m: ("params/encoder/cams_embeds", _same))
    add(tr + r"reference_points\.(weight|bias)", lambda m: dense("head/reference_points", m[1]))
    add(
        tr + r"can_bus_mlp\.(0|2)\.(weight|bias)",
        lambda m: dense(f"encoder/can_bus_mlp_{int(m[1]) // 2}", m[2]),
    )
    add(
        tr + r"can_bus_mlp\.norm\.(weight|bias)", lambda m: layer_norm("encoder/can_bus_norm", m[1])
    )
    enc = tr + r"encoder\.layers\.(\d+)\."
    add(
        enc + r"attentions\.0\.(sampling_offsets|attention_weights|value_proj|output_proj)"
        r"\.(weight|bias)",
        lambda m: dense(f"encoder/layers_{m[1]}/temporal_self_attn/{m[2]}", m[3]),
    )
    add(
        enc + r"attentions\.1\.deformable_attention\."
        r"(sampling_offsets|attention_weights|value_proj)\.(weight|bias)",
        lambda m: dense(f"encoder/layers_{m[1]}/spatial_cross_attn/{m[2]}", m[3]),
    )
    add(
        enc + r"attentions\.1\.output_proj\.(weight|bias)",
        lambda m: dense(f"encoder/layers_{m[1]}/spatial_cross_attn/output_proj", m[2]),
    )
    dec = tr + r"decoder\.layers\.(\d+)\."
    add(
        dec + r"attentions\.0\.attn\.in_proj_(weight|bias)",
        lambda m: dense(f"head/layers_{m[1]}/self_attn/in_proj", m[2]),
    )
    add(
        dec + r"attentions\.0\.attn\.out_proj\.(weight|bias)",
        lambda m: dense(f"head/layers_{m[1]}/self_attn/out_proj", m[2]),
    )
    add(
        dec + r"attentions\.1\.(sampling_offsets|attention_weights|value_proj|output_proj)"
        r"\.(weight|bias)",
        lambda m: dense(f"head/layers_{m[1]}/cross_attn/{m[2]}", m[3]),
    )
    for part, root in (("encoder", "encoder"), ("decoder", "head")):
        layer = tr + part + r"\.layers\.(\d+)\."
        add(
            layer + r"ffns\.0\.layers\.(0\.0|1)\.(weight|bias)",
            lambda m, root=root: dense(
                f"{root}/layers_{m[1]}/ffn/linear{1 if m[2] == '0.0' else 2}", m[3]
            ),
        )
        add(
            layer + r"norms\.(\d)\.(weight|bias)",
            lambda m, root=root: layer_norm(f"{root}/layers_{m[1]}/norm{int(m[2]) + 1}", m[3]),
        )
    cls_names = {"0": "linear0", "1": "norm0", "3": "linear1", "4": "norm1", "6": "logits"}
    add(
        head + r"cls_branches\.(\d+)\.(0|1|3|4|6)\.(weight|bias)",
        lambda m: (layer_norm if m[2] in ("1", "4") else dense)(
            f"head/cls_branches_{m[1]}/{cls_names[m[2]]}", m[3]
        ),
    )
    reg_names = {"0": "linear0", "2": "linear1", "4": "code"}
    add(
        head + r"reg_branches\.(\d+)\.(0|2|4)\.(weight|bias)",
        lambda m: dense(f"head/reg_branches_{m[1]}/{reg_names[m[2]]}", m[3], yaw=m[2] == "4"),
    )
    return [(re.compile(p), b) for p, b in rules]


_RULES = _rule_table()

# Official prefixes -> the rule namespace ('backbone.', 'neck.', 'head.').
_PREFIXES = (
    ("img_backbone.", "backbone."),
    ("img_neck.", "neck."),
    ("pts_bbox_head.", "head."),
    ("backbone.", "backbone."),  # mmdet3d FCOS3D / mmdet detectors
    ("neck.", "neck."),
)
# A torchvision ResNet or a vovnet-detectron2 VoVNet saved without a prefix.
_BARE_BACKBONE = re.compile(r"^(conv1|bn1|layer\d|fc|stem|stage[2-5])\.")


def _canonical_key(key: str) -> str | None:
    """The rule-namespace name of an official key, or None when no part of bevjax reads it."""
    if key.startswith("module."):  # (Distributed)DataParallel wrappers
        key = key[len("module.") :]
    for prefix, namespace in _PREFIXES:
        if key.startswith(prefix):
            return namespace + key[len(prefix) :]
    if _BARE_BACKBONE.match(key):  # e.g. torchvision resnet*.pth: the backbone alone
        return "backbone." + key
    return None


def _path_of(path: tuple) -> str:
    return "/".join(str(getattr(k, "key", k)) for k in path)


def _set(tree: dict, path: str, value: np.ndarray) -> None:
    node = tree
    parts = path.split("/")
    for part in parts[:-1]:
        node = node.setdefault(part, {})
    node[parts[-1]] = value


@functools.lru_cache(maxsize=8)
def _expected_shapes(config_json: str) -> tuple[tuple[str, tuple[int, ...]], ...]:
    """(bevjax path, shape) of every variable of the model of a config (as JSON): traced
    once per config, since tracing a whole model costs seconds on a CPU."""
    import ml_collections

    from bevjax import predict

    config = ml_collections.ConfigDict(json.loads(config_json))
    abstract = jax.eval_shape(lambda r: predict.init_params(config, r), jax.random.key(0))
    return tuple(
        (_path_of(path), tuple(leaf.shape))
        for path, leaf in jax.tree_util.tree_flatten_with_path(abstract)[0]
    )


def import_state_dict(
    state_dict: Mapping[str, np.ndarray],
    config: Any,
    *,
    init_variables: Mapping[str, Any] | None = None,
    fill_missing: bool = True,
) -> tuple[dict[str, Any], ImportReport]:
    """Official tensors -> bevjax variables {'params', 'batch_stats'} of `config.model`.

    Args:
      state_dict: official key -> array (`read_torch_checkpoint`); any subset of a full
        checkpoint: a backbone alone leaves the rest `missing`.
      config: the bevjax config whose model receives the weights (e.g. `reference_config`).
      init_variables: values for the parameters no key fills (default: a fresh
        `init_params(config, config.seed)`, made only when something is missing).
      fill_missing: False leaves the missing parameters out of the returned tree (a
        caller that refuses an incomplete import need not initialise a model).

    Returns:
      (variables, report) with float32 numpy leaves (batch_stats too). Keys that nothing
      reads are in `report.unused`; `num_batches_tracked` and the head's `code_weights`
      buffers in `report.ignored`.

    Raises:
      CheckpointMismatchError: a tensor's shape differs from the parameter it maps to
        (names the key, both shapes and the likely cause).
    """
    from bevjax import predict  # late: keeps the key map importable without building models

    expected = dict(_expected_shapes(config.to_json()))
    report = ImportReport()
    values: dict[str, np.ndarray] = {}
    for key in sorted(state_dict):
        if IGNORED_BUFFERS.search(key):
            report.ignored.append(key)
            continue
        canonical = _canonical_key(key)
        target = None
        if canonical is not None:
            for pattern, build in _RULES:
                match = pattern.fullmatch(canonical)
                if match:
                    target = build(match)
                    break
        if target is None or target[0] not in expected:
            report.unused.append(key)
            continue
        path, transform = target
        array = np.asarray(state_dict[key])
        if path == "params/encoder/level_embeds":
            rows = expected[path][0]
            if array.shape[0] < rows:
                raise CheckpointMismatchError(
                    f"{key}: {array.shape[0]} level embeddings for {rows} feature levels"
                )
            array = array[:rows]  # the official table has num_feature_levels (4) rows
        value = np.ascontiguousarray(transform(array), dtype=np.float32)
        if value.shape != tuple(expected[path]):
            raise CheckpointMismatchError(
                f"{key}: official shape {tuple(array.shape)} -> {value.shape} does not fit "
                f"bevjax's {path} {tuple(expected[path])}; is the config the checkpoint's "
                "(preset, embed_dims, num_heads, bev size, num_query, num_cams, backbone "
                "(resnet / vovnet) depth / base channels, points)?"
            )
        if path in values:
            raise CheckpointMismatchError(f"{key}: a second source for {path}")
        values[path] = value
        report.imported[key] = path
    report.missing = sorted(p for p in expected if p not in values)

    if report.missing and fill_missing:
        if init_variables is None:
            init_variables = predict.init_params(config, int(config.get("seed", 0)))
        fresh = {
            _path_of(path): np.asarray(leaf)
            for path, leaf in jax.tree_util.tree_flatten_with_path(init_variables)[0]
        }
        for path in report.missing:
            values[path] = np.asarray(fresh[path], np.float32)
    variables: dict[str, Any] = {}
    for path, value in values.items():
        _set(variables, path, value)
    return variables, report
