"""BEVFormer: the frame step, the clip scan and the explicit history state.

One frame step is the unit: `frame_step(variables, state, frame)` normalises the uint8
images, runs backbone -> FPN -> BEV encoder (TSA on the aligned history, SCA on the
cameras) -> detection head, and returns the outputs with the next `BEVState`. The state
carries the previous BEV, its pose and scene id; nothing is hidden in module state.

Shapes: B batch, T clip length, N cameras, H x W images, Q = bev_h * bev_w, C embed dims,
L decoder layers, K object queries.
"""

from __future__ import annotations

import math
from typing import Any

import flax.linen as nn
import flax.struct
import jax
import jax.numpy as jnp
import ml_collections
import numpy as np

from bevjax import config as config_lib
from bevjax import constants, geometry, poses
from bevjax.nn import shared_fields
from bevjax.nn.backbone import build_backbone
from bevjax.nn.encoder import BEVEncoder
from bevjax.nn.heads import BEVHeatmapHead, BEVSegmentationHead, DetectionHead
from bevjax.nn.neck import FPN
from bevjax.nn.view_transforms import VIEW_TRANSFORMS

# The frame keys the model reads (others, e.g. gt_boxes or sample_token, are ignored).
FRAME_KEYS = ("images", "lidar2img", "bev2global", "can_bus", "timestamp", "scene_id")

_DTYPES = {"float32": jnp.float32, "bfloat16": jnp.bfloat16}


@flax.struct.dataclass
class BEVState:
    """The history a frame step reads and writes.

    bev [B, H*W, C] float32 previous BEV features; bev2global [B, 4, 4] float32 pose of
    the previous BEV frame; scene_id [B] int32; timestamp [B] float32 (seconds since the
    scene start); valid [B] bool (False: no history, e.g. before the first frame);
    can_bus_prev [B, 4] float32 the previous frame's can_bus[0:3] and [17] (under
    `can_bus_mode='reference'` the absolute ego translation and yaw in degrees, from which
    the official deltas are formed).
    """

    bev: jax.Array
    bev2global: jax.Array
    scene_id: jax.Array
    timestamp: jax.Array
    valid: jax.Array
    can_bus_prev: jax.Array


class BEVFormer(nn.Module, kw_only=True):
    """images [B, N, H, W, 3] uint8 (+ geometry and history) -> outputs dict."""

    # backbone and neck
    backbone: str = "resnet50"
    backbone_style: str = "pytorch"
    backbone_out_indices: tuple[int, ...] = (3,)
    backbone_dcn: bool = False
    cnn_widths: tuple[int, ...] = (16, 32, 64, 128)
    cnn_strides: tuple[int, ...] = ()  # SmallCNN strides, () = 2 at every stage
    backbone_base_channels: int = 64  # ResNet stem width (64 = the standard ResNets)
    fpn_levels: int = 1
    image_mean: tuple[float, float, float] = (123.675, 116.28, 103.53)
    image_std: tuple[float, float, float] = (58.395, 57.12, 57.375)
    image_bgr: bool = False
    image_hw: tuple[int, int] = (480, 800)
    # The image inside the padding (top-left (h, w)); pixels outside are 0 after
    # normalisation, as the official pipeline pads normalised images. () = no padding.
    image_valid_hw: tuple[int, ...] = ()
    # GridMask (official: in the model, on normalised images, training only): probability.
    grid_mask_prob: float = 0.0
    num_cams: int = 6
    # transformer
    embed_dims: int = 256
    num_heads: int = 8
    ffn_dims: int = 512
    bev_hw: tuple[int, int] = (50, 50)
    num_encoder_layers: int = 3
    num_decoder_layers: int = 6
    num_queries: int = 900
    num_classes: int = 10
    tsa_points: int = 4
    sca_points: int = 8
    decoder_points: int = 4
    num_pillar_heights: int = 4
    sca: str = "local"
    sca_capacity: int = 0
    offsets_from: str = "query_and_history"
    pc_range: tuple[float, ...] = constants.PC_RANGE
    dropout: float = 0.1
    heatmap_head: bool = False  # auxiliary BEV centre heatmap (training aid, not in the paper)
    heatmap_velocity: bool = False  # ... and a velocity per centre cell
    velocity_from_history: bool = False  # ... read from the current and the previous BEV
    velocity_detached: bool = False  # ... whose loss does not train the BEV
    velocity_correlation: bool = False  # ... which also reads the two maps' correlation
    velocity_from_displacement: bool = False  # ... whose soft-argmax motion it starts from
    velocity_history_only: bool = False  # ... which reads only the correlation, not the maps
    motion_match_source: str = "bev"  # ... correlating the maps ('bev') or their heatmaps
    velocity_line_match: bool = False  # ... whose speed a match along its direction measures
    velocity_line_gate_mps: float = 0.0  # ... only where the branch moves faster (own loss)
    heatmap_box: bool = False  # ... and a box per centre cell (the queries' priors)
    query_init: str = "learned"  # 'heatmap': object queries at the heatmap's peaks
    seg_head: bool = False  # map segmentation head (SPEC 4)
    seg_classes: int = 5
    seg_layers: int = 2
    sca_offset_init_scale: float = 1.0
    legacy_shift: bool = False  # 2022 release: both TSA halves shifted (reference alignment)
    # The view transformer: 'bevformer' | 'lss' | 'vpn' (bevjax.nn.view_transforms; those
    # two static, on one feature level). Its submodule is `self.bev_encoder`.
    encoder: str = "bevformer"
    lss_extra_convs: int = 0
    dtype: Any = jnp.float32  # build_model: config.model.dtype ('float32' | 'bfloat16')

    def setup(self):
        self.image_backbone = build_backbone(
            self.backbone,
            style=self.backbone_style,
            out_indices=self.backbone_out_indices,
            dcn=self.backbone_dcn,
            cnn_widths=self.cnn_widths,
            cnn_strides=self.cnn_strides,
            base_channels=self.backbone_base_channels,
            dtype=self.dtype,
        )
        self.neck = FPN(out_channels=self.embed_dims, num_outs=self.fpn_levels, dtype=self.dtype)
        # Each part takes the fields it shares with this module, by name (bevjax.nn).
        # The view transformer: parameters under 'encoder' whichever it is, same call.
        encoders = {"bevformer": BEVEncoder, **VIEW_TRANSFORMS}
        if self.encoder not in encoders:
            raise ValueError(f"encoder must be one of {tuple(encoders)}, got {self.encoder!r}")
        encoder_cls = encoders[self.encoder]
        self.bev_encoder = encoder_cls(**shared_fields(encoder_cls, self), name="encoder")
        self.head = DetectionHead(**shared_fields(DetectionHead, self))
        if self.seg_head:
            self.segmentation = BEVSegmentationHead(**shared_fields(BEVSegmentationHead, self))
        if self.heatmap_head:
            self.heatmap = BEVHeatmapHead(**shared_fields(BEVHeatmapHead, self))

    def image_features(self, images: jax.Array, train: bool = False) -> list[jax.Array]:
        """images [B, N, H, W, 3] uint8 RGB -> levels [B, N, h_l, w_l, C]."""
        return self.backbone_features(self.normalise_images(images, train))

    def normalise_images(self, images: jax.Array, train: bool = False) -> jax.Array:
        """images [B, N, H, W, 3] uint8 RGB -> [B, N, H, W, 3] normalised (compute dtype).

        Mean / std (BGR for caffe style); the padding outside `image_valid_hw` and, when
        training, GridMask's holes (rng stream 'augment') are exactly 0 afterwards, as in
        the official pipeline (normalise, pad with 0, GridMask on normalised images).
        """
        batch, cams, height, width, _ = images.shape
        x = images.astype(jnp.float32)
        if self.image_bgr:
            x = x[..., ::-1]
        mean = jnp.asarray(self.image_mean, jnp.float32)[None, None, None, None, :]
        std = jnp.asarray(self.image_std, jnp.float32)[None, None, None, None, :]
        x = (x - mean) / std
        if self.image_valid_hw:
            valid_h, valid_w = self.image_valid_hw
            inside = (np.arange(height)[:, None] < valid_h) & (np.arange(width)[None, :] < valid_w)
            x = jnp.where(inside[None, None, :, :, None], x, 0.0)
        if train and self.grid_mask_prob > 0:
            keys = jax.random.split(self.make_rng("augment"), batch)
            keep = jax.vmap(lambda k: grid_mask_keep(k, (height, width), self.grid_mask_prob))(keys)
            x = jnp.where(keep[:, None, :, :, None], x, 0.0)
        return x.astype(self.dtype)

    def backbone_features(self, normalised: jax.Array) -> list[jax.Array]:
        """normalised images [B, N, H, W, 3] -> FPN levels [B, N, h_l, w_l, C]."""
        batch, cams, height, width, _ = normalised.shape
        x = normalised.reshape(batch * cams, height, width, 3).astype(self.dtype)
        levels = self.neck(self.image_backbone(x))
        return [f.reshape(batch, cams, *f.shape[1:]) for f in levels]

    def encode_bev(
        self,
        features: list[jax.Array],
        lidar2img: jax.Array,
        can_bus: jax.Array,
        history: jax.Array,
        history_valid: jax.Array,
        history_shift: jax.Array | None = None,
        train: bool = False,
    ) -> tuple[jax.Array, dict[str, jax.Array]]:
        """The BEV encoder alone on given FPN levels [B, N, h_l, w_l, C]: a public entry
        point for callers with their own image features (and the reference head)."""
        return self.bev_encoder(
            features, lidar2img, can_bus, history, history_valid, history_shift, not train
        )

    def detect(self, bev: jax.Array, train: bool = False) -> tuple[jax.Array, jax.Array]:
        """The detection head alone: bev [B, H*W, C] -> (cls_logits, box_code)."""
        dense = self.heatmap(bev, tuple(self.bev_hw)) if self.heatmap_head else {}
        return self.head(
            bev,
            tuple(self.bev_hw),
            not train,
            dense.get("logits"),
            dense.get("velocity"),
            dense.get("box"),
        )

    def __call__(
        self,
        images: jax.Array,
        lidar2img: jax.Array,
        can_bus: jax.Array,
        history: jax.Array,
        history_valid: jax.Array,
        history_shift: jax.Array | None = None,
        train: bool = False,
        with_head: bool = True,
        history_gap: jax.Array | None = None,
    ) -> dict[str, Any]:
        """images [B, N, H, W, 3] uint8, lidar2img [B, N, 4, 4], can_bus [B, 18], history
        [B, Q, C] (already aligned), history_valid [B] bool, history_shift [B, 2] or None
        (the reference alignment's TSA shift), history_gap [B] seconds since the history's
        frame or None (read by `velocity_from_displacement` only).

        Returns {'bev': [B, Q, C] float32, 'diagnostics': {...}} and, with the head,
        'cls_logits' [L, B, K, classes], 'box_code' [L, B, K, 10] (float32), and with
        `heatmap_head` 'bev_heatmap' [B, H*W, classes] logits (+ 'bev_velocity' [B, H*W, 2]
        with `heatmap_velocity`, 'bev_box' [B, H*W, 8] with `heatmap_box`, and with
        `velocity_correlation` and a history_gap 'bev_motion_cost' [B, H*W, 49], the
        correlation volume, and 'history_gap' [B] s, 0 without history), and with
        `seg_head` 'seg_logits' [L, B, S, H*W] (mask logits per mask-decoder layer).
        """
        deterministic = not train
        features = self.image_features(images, train)
        bev, diagnostics = self.encode_bev(
            features, lidar2img, can_bus, history, history_valid, history_shift, train
        )
        outputs = {"bev": bev.astype(jnp.float32), "diagnostics": diagnostics}
        if with_head:
            dense = {}
            if self.heatmap_head:
                # The aligned previous BEV where there is one, zeros elsewhere.
                previous = jnp.where(history_valid[:, None, None], history, 0.0)
                rate = None
                if history_gap is not None:
                    gap = history_gap.astype(jnp.float32)
                    rate = jnp.where(history_valid & (gap > 0), 1.0 / jnp.maximum(gap, 1e-3), 0.0)
                dense = self.heatmap(bev, tuple(self.bev_hw), previous, rate)
                if "motion_cost" in dense and history_gap is not None:
                    outputs["bev_motion_cost"] = dense["motion_cost"]
                    outputs["history_gap"] = jnp.where(rate > 0, history_gap, 0.0)
            if dense:
                outputs["bev_heatmap"] = dense["logits"]
                if "velocity" in dense:
                    outputs["bev_velocity"] = dense["velocity"]
                if "velocity_branch" in dense:
                    outputs["bev_velocity_branch"] = dense["velocity_branch"]
                if "box" in dense:
                    outputs["bev_box"] = dense["box"]
            cls_logits, box_code = self.head(
                bev,
                tuple(self.bev_hw),
                deterministic,
                dense.get("logits"),
                dense.get("velocity"),
                dense.get("box"),
            )
            outputs["cls_logits"] = cls_logits
            outputs["box_code"] = box_code
            if self.seg_head:
                outputs["seg_logits"] = self.segmentation(bev, tuple(self.bev_hw), deterministic)
        return outputs


def grid_mask_stripes(
    period: jax.Array,
    stripe: jax.Array,
    start_h: jax.Array,
    start_w: jax.Array,
    image_hw: tuple[int, int],
) -> jax.Array:
    """The official GridMask pattern (use_h, use_w, no rotation, mode 1) as keep [H, W] bool.

    On a canvas of int(1.5 H) x int(1.5 W), rows [period i + start_h, + stripe) for
    i < canvas_h // period, and columns likewise (canvas_w // period stripes), are the
    stripes; mode 1 keeps the stripes and zeroes the squares between them; the image is
    the canvas' centre crop ((canvas - size) // 2 offsets).
    """
    height, width = image_hw
    canvas_h, canvas_w = int(1.5 * height), int(1.5 * width)

    def on_stripe(coords, start, canvas):
        u = coords - start
        return (u >= 0) & (u // period < canvas // period) & (u % period < stripe)

    rows = jnp.arange(height) + (canvas_h - height) // 2
    cols = jnp.arange(width) + (canvas_w - width) // 2
    return on_stripe(rows, start_h, canvas_h)[:, None] | on_stripe(cols, start_w, canvas_w)[None]


def grid_mask_keep(
    key: jax.Array, image_hw: tuple[int, int], prob: float, ratio: float = 0.5
) -> jax.Array:
    """The official GridMask (ratio 0.5, prob 0.7 in BEVFormer) drawn from `key`: keep
    [H, W] bool, one mask for all cameras of a sample.

    With probability `prob` (the official skips when rand() > prob): period d ~ U{2, ...,
    H - 1}, stripe l = min(max(int(d * ratio + 0.5), 1), d - 1), phases ~ U{0, ..., d - 1}
    (`grid_mask_stripes`); otherwise everything is kept.
    """
    height, _ = image_hw
    k_apply, k_d, k_h, k_w = jax.random.split(key, 4)
    period = jax.random.randint(k_d, (), 2, height)
    stripe = (period.astype(jnp.float32) * ratio + 0.5).astype(jnp.int32)
    stripe = jnp.minimum(jnp.maximum(stripe, 1), period - 1)
    start_h = jax.random.randint(k_h, (), 0, period)
    start_w = jax.random.randint(k_w, (), 0, period)
    keep = grid_mask_stripes(period, stripe, start_h, start_w, image_hw)
    return keep | (jax.random.uniform(k_apply) > prob)


def _frozen(value: Any) -> Any:
    """Config values as hashable module fields: lists (e.g. from a JSON-stored config)
    become tuples."""
    if isinstance(value, (list, tuple)):
        return tuple(_frozen(v) for v in value)
    return value


def build_model(config: ml_collections.ConfigDict) -> BEVFormer:
    """The BEVFormer module of `config.model`: every module field is the config key of
    the same name (validated first; a key an older config lacks keeps the field's
    default)."""
    m = config.model
    config_lib.validate_model(m)
    fields = {name: _frozen(value) for name, value in shared_fields(BEVFormer, m).items()}
    fields["dtype"] = _DTYPES[m.dtype]
    # A static model (temporal=False, e.g. a paper-table row on nano) has no history: its
    # velocity branch reads the current BEV only, whatever velocity_from_history says.
    if "velocity_from_history" in fields:
        fields["velocity_from_history"] = bool(m.velocity_from_history and m.temporal)
    return BEVFormer(**fields)


# ------------------------------------------------------------------------- state
def init_state(config: ml_collections.ConfigDict, batch_size: int) -> BEVState:
    """An empty state (valid False everywhere) for `batch_size` streams."""
    m = config.model
    num_query = m.bev_hw[0] * m.bev_hw[1]
    return BEVState(
        bev=jnp.zeros((batch_size, num_query, m.embed_dims), jnp.float32),
        bev2global=jnp.broadcast_to(jnp.eye(4, dtype=jnp.float32), (batch_size, 4, 4)),
        scene_id=jnp.full((batch_size,), -1, jnp.int32),
        timestamp=jnp.zeros((batch_size,), jnp.float32),
        valid=jnp.zeros((batch_size,), bool),
        can_bus_prev=jnp.zeros((batch_size, 4), jnp.float32),
    )


def _relative_motion(prev: jax.Array, cur: jax.Array) -> poses.RelativeMotion:
    """`poses.relative_motion` of poses prev, cur [B, 4, 4] (BEV -> world), in their dtype:
    fields [B, ...] (delta [B, 3], rotation [B, 3, 3], angle [B], yaw [B], ...)."""
    return jax.vmap(lambda p, c: poses.relative_motion(p, c, xp=jnp))(prev, cur)


def scene_continues(
    state: BEVState, frame: dict[str, jax.Array], config: ml_collections.ConfigDict
) -> jax.Array:
    """[B] bool: the state is valid and finite and this frame continues its sequence
    (same scene, |time gap| <= max_time_gap, translation <= max_pose_jump_m, rotation <=
    max_pose_jump_deg). A non-finite history (e.g. from a NaN input upstream) is no
    history: it would otherwise spread to every later frame of the scene."""
    m = config.model
    angle = _relative_motion(state.bev2global, frame["bev2global"]).angle
    step = state.bev2global[:, :3, 3] - frame["bev2global"][:, :3, 3]
    distance = jnp.sqrt(jnp.sum(step * step, axis=-1))
    gap = jnp.abs(frame["timestamp"] - state.timestamp)
    finite = jnp.all(jnp.isfinite(state.bev), axis=(1, 2)) & jnp.all(
        jnp.isfinite(state.bev2global), axis=(1, 2)
    )
    return (
        state.valid
        & finite
        & (frame["scene_id"] == state.scene_id)
        & (gap <= m.max_time_gap)
        & (distance <= m.max_pose_jump_m)
        & (angle <= math.radians(m.max_pose_jump_deg))
    )


def relative_can_bus(
    can_bus: jax.Array, prev_bev2global: jax.Array, cur_bev2global: jax.Array, continues: jax.Array
) -> jax.Array:
    """can_bus [B, 18] with slots 0:3 (translation delta), 3:7 (relative rotation, wxyz)
    and 16:18 (relative yaw rad, deg) recomputed from the poses; zeros where the sequence
    does not continue (all 18 values, as at a scene's first frame). The same math as the
    host's `data.common.can_bus_vectors` ('relative' layout), from `bevjax.poses`."""
    motion = _relative_motion(prev_bev2global, cur_bev2global)
    quaternion = poses.matrix_to_quat(motion.rotation, xp=jnp)
    yaw = motion.yaw[:, None]
    can_bus = jnp.concatenate(
        [motion.delta, quaternion, can_bus[:, 7:16], yaw, jnp.degrees(yaw)], axis=-1
    )
    return jnp.where(continues[:, None], can_bus, 0.0)


def reference_can_bus(
    can_bus: jax.Array, can_bus_prev: jax.Array, continues: jax.Array
) -> jax.Array:
    """The official can_bus [B, 18] from the dataset's absolute one (SPEC 9): [0:3] becomes
    the ego translation since the previous frame (world frame) and [17] the yaw change in
    degrees (previous values in `can_bus_prev` [B, 4] = [0:3] and [17]); both are 0 where
    the sequence does not continue, as the official model does at a scene start. The
    other slots (absolute quaternion, CAN-bus motion, absolute yaw in radians) pass as
    given. The yaw change is not wrapped: the official MLP sees +-358 at the 0/360 wrap.
    """
    keep = continues[:, None]
    delta_pos = jnp.where(keep, can_bus[:, 0:3] - can_bus_prev[:, 0:3], 0.0)
    delta_yaw = jnp.where(keep, can_bus[:, 17:18] - can_bus_prev[:, 3:4], 0.0)
    return jnp.concatenate([delta_pos, can_bus[:, 3:17], delta_yaw], axis=-1)


def history_for_frame(
    bev: jax.Array,
    prev_bev2global: jax.Array,
    cur_bev2global: jax.Array,
    can_bus: jax.Array,
    config: ml_collections.ConfigDict,
) -> tuple[jax.Array, jax.Array]:
    """The previous BEV [B, Q, C] brought onto the current grid, and the TSA shift [B, 2].

    'exact' (default): the SE(3) warp `geometry.align_history` between the two BEV frames,
    shift 0. 'reference': the official approximation, rotation of the previous BEV by
    can_bus[17] degrees about `rotate_center` (nearest) and the shift of the history's
    reference points from can_bus (`geometry.reference_rotate_history` /
    `reference_history_shift`). `align_history=False` (paper ablation A): as stored, no
    shift. `can_bus` is the model's (official layout in reference mode).
    """
    m = config.model
    bev_hw, pc_range = tuple(m.bev_hw), tuple(m.pc_range)
    no_shift = jnp.zeros((bev.shape[0], 2), jnp.float32)
    if not m.align_history:
        return bev, no_shift
    if m.history_alignment == "reference":
        center = tuple(float(c) for c in m.rotate_center)
        rotated = jax.vmap(
            lambda b, angle: geometry.reference_rotate_history(b, angle, bev_hw, center)
        )(bev, can_bus[:, 17])
        shift = jax.vmap(lambda c: geometry.reference_history_shift(c, bev_hw, pc_range))(can_bus)
        return rotated, shift
    aligned = jax.vmap(lambda b, prev, cur: geometry.align_history(b, prev, cur, bev_hw, pc_range))(
        bev, prev_bev2global, cur_bev2global
    )
    return aligned, no_shift


def _prepare_frame(frame: dict[str, Any]) -> dict[str, jax.Array]:
    """The model's keys with device dtypes (geometry float32)."""
    missing = [k for k in FRAME_KEYS if k not in frame]
    if missing:
        raise KeyError(f"frame is missing keys {missing}; expected {FRAME_KEYS}")
    return {
        "images": jnp.asarray(frame["images"]),
        "lidar2img": jnp.asarray(frame["lidar2img"], jnp.float32),
        "bev2global": jnp.asarray(frame["bev2global"], jnp.float32),
        "can_bus": jnp.asarray(frame["can_bus"], jnp.float32),
        "timestamp": jnp.asarray(frame["timestamp"], jnp.float32),
        "scene_id": jnp.asarray(frame["scene_id"], jnp.int32),
    }


# -------------------------------------------------------------------- frame step
def frame_step(
    variables: dict[str, Any],
    state: BEVState,
    frame: dict[str, Any],
    *,
    config: ml_collections.ConfigDict,
    train: bool = False,
    rng: jax.Array | None = None,
    with_head: bool = True,
) -> tuple[dict[str, Any], BEVState]:
    """One frame of a batch of streams: (outputs, next state).

    frame: batched [B, ...] FRAME_KEYS (see DESIGN.md). The history is used where
    `scene_continues`, warped onto the current grid by `geometry.align_history` (or as is,
    `align_history=False`); elsewhere each encoder layer uses its own query. With
    `temporal=False` (BEVFormer-S, and the static Lift-Splat / VPN encoders, which
    config.validate_model requires it of) the state is ignored.

    Returns outputs {'cls_logits' [L, B, K, 10], 'box_code' [L, B, K, 10] (SPEC 3 code,
    centres in metres), 'bev' [B, Q, C], 'diagnostics' {'sca_overflow', 'sca_hit_pairs',
    'history_used' [B] bool}} and the state of this frame.
    """
    m = config.model
    model = build_model(config)
    frame = _prepare_frame(frame)
    if train and (m.dropout > 0 or m.grid_mask_prob > 0) and rng is None:
        raise ValueError("frame_step(train=True) needs rng (dropout or GridMask is on)")

    continues = scene_continues(state, frame, config)
    if not m.temporal:
        continues = jnp.zeros_like(continues)
    if m.can_bus_mode == "relative":
        can_bus = relative_can_bus(
            frame["can_bus"], state.bev2global, frame["bev2global"], continues
        )
    else:  # 'reference' (config.validate_model has checked the mode)
        can_bus = reference_can_bus(frame["can_bus"], state.can_bus_prev, continues)
    history, history_shift = history_for_frame(
        state.bev, state.bev2global, frame["bev2global"], can_bus, config
    )

    rngs = {}
    if train and rng is not None:  # dropout keeps `rng` itself; GridMask gets its own stream
        rngs = {"dropout": rng, "augment": jax.random.fold_in(rng, 0x6D61736B)}
    outputs = model.apply(
        variables,
        frame["images"],
        frame["lidar2img"],
        can_bus,
        history,
        continues,
        history_shift,
        train=train,
        with_head=with_head,
        history_gap=frame["timestamp"] - state.timestamp,
        rngs=rngs,
    )
    outputs["diagnostics"]["history_used"] = continues
    new_state = BEVState(
        bev=outputs["bev"],
        bev2global=frame["bev2global"],
        scene_id=frame["scene_id"],
        timestamp=frame["timestamp"],
        valid=jnp.ones_like(state.valid),
        can_bus_prev=frame["can_bus"][:, jnp.array([0, 1, 2, 17])],
    )
    return outputs, new_state


def encode_clip(
    variables: dict[str, Any],
    clip: dict[str, Any],
    state: BEVState,
    *,
    config: ml_collections.ConfigDict,
    train: bool = True,
    rng: jax.Array | None = None,
) -> tuple[dict[str, Any], BEVState]:
    """Run a clip [B, T, ...]: frames 0..T-2 build the history (lax.scan, forward only:
    stop_gradient, deterministic, no head), frame T-1 is the trainable frame step.

    Training memory is one frame's forward + backward whatever T: the scan carries only
    the state and nothing inside it is differentiated.
    """
    missing = [k for k in FRAME_KEYS if k not in clip]
    if missing:
        raise KeyError(f"clip is missing keys {missing}; expected {FRAME_KEYS}")
    clip = {k: clip[k] for k in FRAME_KEYS}
    num_frames = clip["images"].shape[1]
    if num_frames < 1:
        raise ValueError(f"clip must have at least one frame, got images {clip['images'].shape}")
    frozen = jax.lax.stop_gradient(variables)

    if num_frames > 1:
        history_frames = jax.tree.map(
            lambda x: jnp.swapaxes(jnp.asarray(x)[:, : num_frames - 1], 0, 1), clip
        )

        def history_step(carry, frame):
            _, next_state = frame_step(
                frozen, carry, frame, config=config, train=False, with_head=False
            )
            return next_state, None

        state, _ = jax.lax.scan(history_step, state, history_frames)
        state = jax.lax.stop_gradient(state)
    last = {k: jnp.asarray(v)[:, num_frames - 1] for k, v in clip.items()}
    return frame_step(variables, state, last, config=config, train=train, rng=rng)


# ---------------------------------------------------------------- optimiser labels
def param_labels(params: Any) -> Any:
    """Same-structure pytree of 'frozen' | 'backbone' | 'head' for the optimiser.

    'frozen': ResNet stem (conv1, bn1), stage 1 (layer1_*) and every BatchNorm scale and
    bias (the official `frozen_stages=1`, `norm_cfg=dict(requires_grad=False)`,
    `norm_eval=True`: BN never trains; its running statistics are never updated either,
    they live in 'batch_stats'); the small CNN of nano trains from scratch (GroupNorm), so
    nothing of it is frozen. In a VoVNet (DETR3D's V2-99, `frozen_stages=1`) the stem,
    stage 2 (OSA2_*) and every BatchNorm ('norm') are frozen. 'backbone': the
    rest of the image backbone (lr x 0.1). 'head': everything else (neck, encoder, head).
    """

    tree = params.get("params", params) if hasattr(params, "get") else params
    # Every ResNet stage 1 has >= 2 blocks; the small CNN has one block per stage.
    is_resnet = "layer1_1" in tree.get("image_backbone", {})
    is_vovnet = "stem_1" in tree.get("image_backbone", {})

    def label(path, _):
        keys = [getattr(k, "key", str(k)) for k in path]
        if "image_backbone" not in keys:
            return "head"
        position = keys.index("image_backbone") + 1
        inner = keys[position] if position < len(keys) else ""
        if is_resnet and (inner in ("conv1", "bn1") or inner.startswith("layer1_")):
            return "frozen"
        if is_resnet and any(k.startswith("bn") or k == "downsample_bn" for k in keys[position:]):
            return "frozen"
        if is_vovnet and (inner.startswith(("stem_", "OSA2_")) or "norm" in keys[position:]):
            return "frozen"
        return "backbone"

    return jax.tree_util.tree_map_with_path(label, params)
