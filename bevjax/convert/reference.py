"""The reference-compatible configuration and the official head's call convention.

`reference_config(preset)` is bevjax configured as the official BEVFormer
(fundamentalvision/BEVFormer 66b65f3, or the 2022 release 68e6af5 with
`legacy_shift=True`): every compatibility switch of SPEC 9 on. `reference_head` and
`reference_image_features` run bevjax's own modules (the same code as training and
`predict`) behind the official `BEVFormerHead.forward` / `extract_img_feat` layouts, so
the official code's dumps (`../shared/reference/`) check bevjax stage by stage.

The switches, each a plain config field that bevjax's own defaults leave off:
- model.history_alignment 'reference': the previous BEV is rotated by can_bus[17]
  degrees about model.rotate_center = (100, 100) with nearest sampling and the history's
  TSA reference points are shifted (`geometry.reference_rotate_history`,
  `reference_history_shift`); model.legacy_shift: the 68e6af5 in-place shift of both
  halves.
- model.can_bus_mode 'reference': the official 18 values (absolute quaternion and yaw,
  world-frame translation delta, yaw delta in degrees; `model.reference_can_bus`).
- data.bev_frame 'lidar' (the official shift formula assumes the LIDAR_TOP axes),
  data.clip_sampling 'reference', model.sca_capacity 0 (no SCA hit is ever dropped).
- data.can_bus_reference_pick: can_bus[7:16] from the first CAN-bus pose message after
  the sample, as the official converter's `_get_can_bus_info` reads them.
"""

from __future__ import annotations

import functools
import json
from collections.abc import Sequence
from typing import Any

import jax
import jax.numpy as jnp
import ml_collections
import numpy as np

from bevjax.config import apply_reference_switches
from bevjax.convert.keymap import official_box_code

OFFICIAL_PRESETS = ("tiny", "small", "base")


def reference_config(
    preset: str,
    bev_size: int | None = None,
    num_query: int | None = None,
    legacy_shift: bool = False,
) -> ml_collections.ConfigDict:
    """The official BEVFormer `preset` ('tiny' | 'small' | 'base') as a bevjax config, with
    every reference-compatibility switch on.

    bev_size sets bev_h = bev_w; num_query the object queries (and max_detections =
    min(300, 10 * num_query), as the official `NMSFreeCoder.max_num`). A caller may then
    shrink `config.model.embed_dims / num_heads / ffn_dims / num_encoder_layers /
    num_decoder_layers / num_cams / image_hw / backbone_base_channels` to match a shrunk
    checkpoint.
    """
    from bevjax.config import get_config

    if preset not in OFFICIAL_PRESETS:
        raise ValueError(
            f"reference_config: preset must be one of {OFFICIAL_PRESETS}, got {preset!r}"
        )
    config = get_config(preset)
    apply_reference_switches(config, legacy_shift)
    if bev_size is not None:
        config.model.bev_hw = (int(bev_size), int(bev_size))
    if num_query is not None:
        config.model.num_queries = int(num_query)
        config.model.max_detections = min(300, 10 * int(num_query))
    return config


# ------------------------------------------------------------------ the head
def _applied(model, variables, *args, method, capture: bool):
    """model.apply(...) -> (output, intermediates or None)."""
    if not capture:
        return model.apply(variables, *args, method=method), None
    out, state = model.apply(
        variables, *args, method=method, capture_intermediates=True, mutable=["intermediates"]
    )
    return out, state["intermediates"]


@functools.lru_cache(maxsize=16)
def _head_fn(config_json: str, img_hw: tuple[int, int], only_bev: bool, capture: bool):
    """A jitted official-layout head for one (config, image size, only_bev, capture)."""
    from bevjax import model as model_lib

    config = ml_collections.ConfigDict(json.loads(config_json))
    config.model.image_hw = img_hw
    model = model_lib.build_model(config)

    def run(variables, features, lidar2img, can_bus, prev_bev, has_history):
        batch = lidar2img.shape[0]
        identity = jnp.broadcast_to(jnp.eye(4, dtype=jnp.float32), (batch, 4, 4))
        history, shift = model_lib.history_for_frame(prev_bev, identity, identity, can_bus, config)
        valid = jnp.broadcast_to(has_history, (batch,))
        (bev, _), captured = _applied(
            model,
            variables,
            features,
            lidar2img,
            can_bus,
            history,
            valid,
            shift,
            method=model.encode_bev,
            capture=capture,
        )
        out = {"bev_embed": bev.astype(jnp.float32)}
        if not only_bev:
            (cls_logits, box_code), head_captured = _applied(
                model, variables, bev, method=model.detect, capture=capture
            )
            out["all_cls_scores"] = cls_logits
            out["all_bbox_preds"] = official_box_code(box_code)
            if capture:
                captured = {**captured, **head_captured}
        return out, captured

    return jax.jit(run)


def _checked_reference(config: ml_collections.ConfigDict) -> ml_collections.ConfigDict:
    m = config.model
    if m.get("history_alignment") != "reference" or m.get("can_bus_mode") != "reference":
        raise ValueError(
            "reference_head needs a reference config (history_alignment and can_bus_mode "
            "'reference'): build it with bevjax.convert.reference_config"
        )
    return config


def reference_head(
    variables: dict[str, Any],
    config: ml_collections.ConfigDict,
    mlvl_feats: Sequence[np.ndarray | jax.Array],
    lidar2img: np.ndarray | jax.Array,
    img_hw: Sequence[int],
    can_bus: np.ndarray | jax.Array,
    prev_bev: np.ndarray | jax.Array | None = None,
    only_bev: bool = False,
    *,
    return_intermediates: bool = False,
) -> dict[str, jax.Array] | tuple[dict[str, jax.Array], dict[str, Any]]:
    """The official `BEVFormerHead.forward` (or `get_bev_features` with `only_bev`) on
    bevjax's modules, in the official layouts and units.

    Args:
      variables: bevjax variables (e.g. from `import_state_dict`).
      config: a `reference_config` (shrunk as the checkpoint).
      mlvl_feats: FPN levels, each [B, N, C, h, w] (official layout).
      lidar2img: [B, N, 4, 4] lidar -> padded-image pixels.
      img_hw: (H, W) of the padded input image (u is divided by W, v by H).
      can_bus: [B, 18] the official vector as the head receives it (deltas in [0:3] and
        [17], absolute quaternion and yaw).
      prev_bev: None (first frame) or the previous bev_embed [B, H*W, C] in official cell
        order (row * W + col), not yet rotated.
      return_intermediates: also return every bevjax module's output (flax
        `capture_intermediates`: {'encoder': {'layers_0': {'temporal_self_attn':
        {'__call__': (out,)}, ...}}, 'head': ...}), for stage-by-stage checks.
    Returns:
      {'bev_embed': [B, H*W, C]} and unless `only_bev` 'all_cls_scores' [L, B, Q, 10]
      (logits) and 'all_bbox_preds' [L, B, Q, 10] (cx, cy, w, l, cz, h as the official
      code: centres in metres, log sizes, sin / cos of the official mmdet3d yaw, vx, vy).
      BEV tensors are batch-first (the official full head returns [H*W, B, C]).
    """
    config = _checked_reference(config)
    m = config.model
    features = [jnp.transpose(jnp.asarray(f, jnp.float32), (0, 1, 3, 4, 2)) for f in mlvl_feats]
    lidar2img = jnp.asarray(lidar2img, jnp.float32)
    can_bus = jnp.asarray(can_bus, jnp.float32)
    batch = lidar2img.shape[0]
    num_query = m.bev_hw[0] * m.bev_hw[1]
    if prev_bev is None:
        history = jnp.zeros((batch, num_query, m.embed_dims), jnp.float32)
    else:
        history = jnp.asarray(prev_bev, jnp.float32)
        if history.shape != (batch, num_query, m.embed_dims):
            raise ValueError(
                f"prev_bev must be [B, H*W, C] = {[batch, num_query, m.embed_dims]}, got "
                f"{list(history.shape)}"
            )
    run = _head_fn(
        config.to_json(),
        (int(img_hw[0]), int(img_hw[1])),
        bool(only_bev),
        bool(return_intermediates),
    )
    out, captured = run(
        variables, features, lidar2img, can_bus, history, jnp.asarray(prev_bev is not None)
    )
    return (out, captured) if return_intermediates else out


@functools.lru_cache(maxsize=8)
def _image_fn(config_json: str, capture: bool):
    from bevjax import model as model_lib

    model = model_lib.build_model(ml_collections.ConfigDict(json.loads(config_json)))

    def run(variables, images):
        return _applied(model, variables, images, method=model.backbone_features, capture=capture)

    return jax.jit(run)


def reference_image_features(
    variables: dict[str, Any],
    config: ml_collections.ConfigDict,
    imgs: np.ndarray | jax.Array,
    *,
    return_intermediates: bool = False,
) -> list[jax.Array] | tuple[list[jax.Array], dict[str, Any]]:
    """The official `extract_img_feat` after normalisation: imgs [B, N, 3, H, W] (already
    normalised and padded) -> FPN levels, each [B, N, C, h, w] (and with
    `return_intermediates` the backbone's / neck's module outputs, NHWC over B * N)."""
    images = jnp.transpose(jnp.asarray(imgs, jnp.float32), (0, 1, 3, 4, 2))
    levels, captured = _image_fn(config.to_json(), bool(return_intermediates))(variables, images)
    levels = [jnp.transpose(level, (0, 1, 4, 2, 3)) for level in levels]
    return (levels, captured) if return_intermediates else levels
