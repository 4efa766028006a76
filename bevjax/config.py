"""Named presets of the whole bevjax configuration (ml_collections).

`get_config(preset)` returns one `ConfigDict` with the sections `model`, `data`,
`train`, `parallel`, `eval` and the top-level `seed`. Presets: `nano` (a small CNN and a
50x50 BEV that train on a CPU), and the paper's `tiny`, `small`, `base` (SPEC 1).
"""

from __future__ import annotations

import ast
import numbers
from collections.abc import Mapping, Sequence
from typing import Any

import ml_collections

from bevjax import constants

PRESETS = ("nano", "tiny", "small", "base")


# ---------------------------------------------------------------- model section
def _model_config(preset: str) -> ml_collections.ConfigDict:
    """Architecture, ablation switches and state rules (SPEC 1-3). nano is a CPU-sized
    model (small CNN, 50x50 BEV, 2 + 2 layers, 6 x 128x224 images); tiny/small/base are
    the reference configurations."""
    m = ml_collections.ConfigDict()
    m.preset = preset
    m.num_cams = 6
    m.num_classes = 10
    # Padded input size (H, W); lidar2img maps to pixels of this image.
    m.image_hw = {"nano": (128, 224), "tiny": (480, 800), "small": (736, 1280)}.get(
        preset, (928, 1600)
    )
    # Backbone (BACKBONES): 'cnn' (nano) | 'resnet18' | 'resnet50' | 'resnet101' |
    # 'vovnet99' (V2-99 eSE, the paper's test-set backbone, from DD3D / DETR3D weights; set
    # image_mean (103.53, 116.28, 123.675), image_std (57.375, 57.12, 58.395), image_bgr
    # True to normalise as DETR3D's V2-99 configs do). style and dcn are the ResNets'.
    m.backbone = {"nano": "cnn", "tiny": "resnet50"}.get(preset, "resnet101")
    m.backbone_style = "pytorch" if preset in ("nano", "tiny") else "caffe"
    m.backbone_out_indices = (1, 2, 3) if preset == "base" else (3,)  # 3 = C5
    m.backbone_dcn = preset in ("small", "base")  # DCNv2 in stages 3-4 (SPEC 1)
    m.backbone_base_channels = 64  # stem width; VoVNet scales every width by base / 64
    m.cnn_widths = (16, 32, 64, 128)  # SmallCNN stages
    m.cnn_strides = ()  # SmallCNN stride per stage (output stride = product); () = all 2
    m.fpn_levels = 4 if preset == "base" else 1
    # The camera image inside the padding (= data.resize_hw): padded pixels are exactly 0
    # after normalisation, as the official pipeline pads normalised images.
    m.image_valid_hw = {
        "nano": (126, 224),
        "tiny": (450, 800),
        "small": (720, 1280),
    }.get(preset, (900, 1600))
    # GridMask on the trained frame (the official applies it inside the model to
    # normalised images: holes are 0; one mask per sample for all its cameras).
    m.grid_mask_prob = 0.0 if preset == "nano" else 0.7
    # Normalisation inside the model (uint8 RGB in); caffe style is BGR with std 1.
    if m.backbone_style == "caffe":
        m.image_mean, m.image_std, m.image_bgr = (103.53, 116.28, 123.675), (1.0, 1.0, 1.0), True
    else:
        m.image_mean = (123.675, 116.28, 103.53)
        m.image_std = (58.395, 57.12, 57.375)
        m.image_bgr = False

    m.embed_dims = 64 if preset == "nano" else 256
    m.num_heads = 4 if preset == "nano" else 8
    m.ffn_dims = 2 * m.embed_dims
    m.bev_hw = {"nano": (50, 50), "tiny": (50, 50), "small": (150, 150)}.get(preset, (200, 200))
    m.num_encoder_layers = {"nano": 2, "base": 6}.get(preset, 3)
    m.num_decoder_layers = 2 if preset == "nano" else 6
    m.num_queries = 200 if preset == "nano" else 900
    m.tsa_points = 4
    m.sca_points = 8
    m.decoder_points = 4
    m.num_pillar_heights = 4
    m.pc_range = constants.PC_RANGE
    m.post_center_range = constants.POST_CENTER_RANGE
    m.max_detections = 300
    # Decoding: a detection faster than this (m/s) that faces away from its own velocity is
    # turned around (a vehicle drives forwards; 0: off, as in the paper). The model's
    # velocity knows the direction of travel where its sin / cos heading confuses front
    # and back (synthetic nano turns it on; docs/temporal_gain.md round 12).
    m.heading_from_motion_mps = 0.0
    m.dropout = 0.1
    # Auxiliary BEV centre-heatmap head (CenterPoint-style, not in the paper): dense
    # supervision of the encoder that speeds up early training; nano turns it on.
    m.heatmap_head = False
    # ... with a velocity branch (L1 at each GT centre cell): the BEV must carry motion.
    m.heatmap_velocity = False
    # ... whose branch also reads the aligned previous BEV, concatenated with the current
    # one (BEVDet4D's adjacent-frame fusion, at the velocity branch only; not in the
    # paper): the motion is then a local displacement between two maps, not something
    # TSA must first write into the current BEV. Needs heatmap_velocity; a static model
    # (temporal=False) has no history and builds the BEV-only branch instead.
    m.velocity_from_history = False
    # ... and with velocity_detached, that branch's inputs are under stop_gradient: the
    # velocity loss trains the branch, not the BEV that detection reads.
    m.velocity_detached = False
    # ... and with velocity_correlation, that branch also reads a local correlation volume
    # of the two maps (+-3 cells) and its soft-argmax displacement: the motion as a
    # matching cost (FlowNet / RAFT) instead of something the convs must learn to compare.
    m.velocity_correlation = False
    # ... and with velocity_from_displacement, that branch's velocity is the soft-argmax
    # displacement in metres over the time between the two frames, plus the convs'
    # correction: the velocity loss then trains the matching itself (GC-Net's soft-argmin).
    m.velocity_from_displacement = False
    # ... and with velocity_history_only, that branch reads only the correlation volume and
    # its displacement, not the two maps: no one-frame prior (the lane's speed) is open to it.
    # Temporal nano, 1200 steps, seed 0: mAVE 3.37 (2.60 with train.loss.motion_match_weight
    # 1.0) against 1.70 with the maps (docs/temporal_gain.md round 9). Off.
    m.velocity_history_only = False
    # ... and with motion_match_source='heatmap', the correlation compares the two maps'
    # class heatmaps (the centre logits of the current and of the previous BEV) instead of
    # a learned projection of the maps: the current BEV has the history mixed in by TSA,
    # its heatmap peaks only where the objects are now (CenterTrack's previous heatmap).
    # With velocity_history_only, 1200 steps, seed 0: 6.49 m/s on moving vehicles against
    # 6.27 for the BEV match; on this grid a cell-level match cannot measure the motion
    # (docs/temporal_gain.md round 10). Off.
    m.motion_match_source = "bev"
    # ... and with velocity_line_match, that branch's velocity gives only the direction of
    # travel: the speed is measured by matching this map's class heatmap against the
    # previous map's at points behind each cell along that direction (0-8 m, a 1-D search
    # like stereo's along the epipolar line), or kept from the branch where nothing matches.
    # Temporal nano, 1200 steps, seed 0: speed 2.79 m/s off (one-frame floor 3.92) where its
    # direction is right, but dense error 5.11 against 4.91 and mAP 0.028 against 0.043
    # overall (docs/temporal_gain.md round 11). Off.
    m.velocity_line_match = False
    # ... and with velocity_line_gate_mps > 0, that branch's own velocity gets its own loss
    # and gives the line's direction under stop_gradient (the match's loss cannot turn
    # it), and cells where the branch is slower than this keep the branch's velocity (a
    # still object is not searched for). Temporal nano, 1200 steps, 0.5 m/s, 3 seeds: the
    # moving vehicles' dense velocity 3.94 m/s off against 4.42 without it (seed 0 3.49,
    # under the one-frame floor of 3.68), but mAVE 1.938 against 1.906, NDS 0.116 against
    # 0.131 and mAP 0.045 against 0.056 (docs/temporal_gain.md round 13). Off (0).
    m.velocity_line_gate_mps = 0.0
    # ... with a box branch: each centre cell regresses its box (offset of the centre in
    # the cell, log sizes, z, sin / cos yaw; L1 at each GT centre cell, CenterPoint's
    # regression heads). With query_init='heatmap' each query starts from its peak's box
    # (the reference at the offset centre, the sizes and yaw as priors the decoder
    # refines: Deformable DETR's two-stage proposals). Not in the paper.
    m.heatmap_box = False
    # Object queries: 'learned' (the paper's table of Q queries and reference points) or
    # 'heatmap' (at the top-Q peaks of the heatmap head, which it needs; not in the paper).
    m.query_init = "learned"
    # Map segmentation head (SPEC 4; paper Table 5): a mask decoder with one query per
    # class of bevjax.constants.SEG_CLASSES, trained where the data has BEV masks
    # (the synthetic world; nuScenes with its map expansion, config.data.map_root).
    m.seg_head = False
    m.seg_classes = 5
    m.seg_layers = 2 if preset == "nano" else 6  # Panoptic SegFormer's mask decoder: 6
    # SCA offset-bias init scale (1: the reference ring of up to 8 feature pixels).
    m.sca_offset_init_scale = 1.0
    m.dtype = "float32"  # compute dtype: 'float32' | 'bfloat16' (params stay float32)

    # Ablations (paper tables): sca 'local' | 'points' | 'global'; temporal False is
    # BEVFormer-S; align_history False is ablation A; offsets_from 'query' is ablation B.
    m.sca = "local"
    m.temporal = True
    m.align_history = True
    m.offsets_from = "query_and_history"
    # The view transformer between the FPN and the heads (paper Tables 4, 5): 'bevformer'
    # (the encoder above), or the paper's baselines 'lss' (Lift-Splat) and 'vpn'
    # (bevjax/nn/view_transforms.py). Those two are static (temporal=False) and read one
    # feature level (fpn_levels=1); lss_extra_convs 3x3 convs go before Lift-Splat's
    # depthnet (the paper's Lift-Splat* has 2, the official Lift-Splat none).
    m.encoder = "bevformer"
    m.lss_extra_convs = 0
    # Hit queries per (sample, camera) kept by spatial cross-attention; more are dropped
    # and counted in outputs['diagnostics']['sca_overflow']. 0 = dense masked form.
    # Default H*W / 2: the busiest camera of the nuScenes-like rig (CAM_BACK) hits 25 % of
    # the queries, so this leaves 2x margin and halves the work of the dense form.
    m.sca_capacity = {"nano": 1250, "tiny": 1250, "small": 11250}.get(preset, 20000)

    # History state: 'relative' recomputes CAN-bus slots 0:7 and 16:18 from the poses;
    # 'reference' is the official layout: the data gives absolute values (ego translation,
    # quaternion, patch angle; bevjax.data.common.reference_can_bus_vectors) and the model
    # turns [0:3] and [17] into deltas to the previous frame (model.reference_can_bus).
    # Reset where the scene changes, the time gap exceeds max_time_gap (s) or the pose
    # jumps more than these bounds.
    m.can_bus_mode = "relative"
    # How the previous BEV is brought onto the current grid: 'exact' (SE(3) warp of the
    # BEV frames, any grid) or 'reference' (the official approximation, needed for
    # official checkpoints: rotation by can_bus[17] about the fixed pixel rotate_center
    # with nearest sampling, plus a shift of the history's TSA reference points; needs
    # can_bus_mode 'reference' and the nuScenes LIDAR_TOP BEV frame).
    m.history_alignment = "exact"
    m.rotate_center = (100.0, 100.0)  # (col, row) pixel; the official default for every grid
    m.legacy_shift = False  # the 2022 release (68e6af5) shifts both TSA halves
    m.max_time_gap = 2.0
    m.max_pose_jump_m = 20.0
    m.max_pose_jump_deg = 45.0
    return m


# ----------------------------------------------------------------- data section
def _data_config(preset: str) -> ml_collections.ConfigDict:
    """Sources, image sizes, augmentation, clips, GT padding, workers (bevjax/data)."""
    d = ml_collections.ConfigDict()
    d.source = "synthetic"  # 'synthetic' | 'nuscenes' | 'mcap' | 'waymo'
    d.root = ""  # dataset directory; for 'synthetic' generated there when missing
    d.version = "v1.0-trainval"  # nuScenes table version ('nuscenes' source)
    d.bev_frame = "lidar"  # 'lidar' (reference frame, nuScenes LIDAR_TOP) or 'ego'
    # MCAP: skip a damaged or truncated chunk (CRC or framing error) with a warning and keep
    # the intact frames around it, instead of stopping at the first damage
    d.allow_truncated = False
    # nuScenes expansions ('nuscenes' source). The map (maps/expansion/<location>.json,
    # v1.3) under map_root ('' = root) gives gt_seg when model.seg_head is on; the CAN bus
    # (<scene>_pose.json) under can_bus_root ('' = <root>/can_bus) fills can_bus[7:16].
    d.map_root = ""
    d.can_bus_root = ""
    # can_bus[7:16] from the first pose message after the sample (the official converter's
    # pick, for imported checkpoints) instead of the last one at or before it.
    d.can_bus_reference_pick = False
    # Every camera is resized to resize_hw, then padded (or cropped) to image_hw (SPEC 1:
    # tiny 0.5 scale 450x800 -> 480x800; small 0.8 -> 720x1280 -> 736x1280; base 928x1600;
    # nano 0.14 -> 126x224 -> 128x224). image_hw must equal model.image_hw.
    sizes = {
        "nano": ((126, 224), (128, 224)),
        "tiny": ((450, 800), (480, 800)),
        "small": ((720, 1280), (736, 1280)),
        "base": ((900, 1600), (928, 1600)),
    }
    d.resize_hw, d.image_hw = sizes[preset]
    d.random_scale = (1.0, 1.0)  # extra random rescale of the whole clip (then crop/pad)
    d.flip_prob = 0.0  # horizontal flip of the whole rig, per clip (the reference: none)
    d.photometric = preset != "nano"  # PhotoMetricDistortion on every frame (reference)
    # 'bevjax': T - 1 history frames drawn from the previous `clip_window` keyframes of the
    # scene; 'reference': the official rule, T - 1 of the previous T dataset indices
    # (frames of another scene reset the history).
    d.clip_sampling = "bevjax"
    d.clip_window = 4  # history drawn from the previous 4 keyframes (SPEC 5)
    d.max_gt = 64 if preset == "nano" else 160  # GT boxes padded to this count
    d.max_gt_eval = 0  # 0: the largest count in the batch
    d.filter_empty_gt = True  # training drops GT boxes without LiDAR/radar points
    d.num_workers = 0 if preset == "nano" else 4  # grain worker processes
    d.worker_buffer_size = 2  # batches produced ahead per worker
    d.read_threads = 2  # threads per process turning records into clips
    d.prefetch_buffer_size = 4  # clips in flight per process
    # The synthetic world generated for source 'synthetic' (about a minute on 2 cores).
    d.synthetic = ml_collections.ConfigDict()
    d.synthetic.num_scenes = 10  # 8 train + 2 val (last 20 % of scenes)
    d.synthetic.samples_per_scene = 30
    d.synthetic.scale = 0.14 if preset == "nano" else 0.25  # 224x126 / 400x225 images
    d.synthetic.seed = 0
    d.synthetic.formats = ("nuscenes",)
    return d


# ---------------------------------------------------------------- train section
def _train_config(preset: str) -> ml_collections.ConfigDict:
    """Optimiser, schedule, losses, checkpoints (SPEC 1 training, SPEC 3 losses)."""
    t = ml_collections.ConfigDict()
    t.steps = 1000  # optimiser steps of the whole run (also the cosine horizon)
    t.batch_size = 1  # global batch, in clips (the reference: 1 clip per GPU x 8)
    t.clip_length = 4 if preset == "base" else 3  # frames per clip, the last one trained
    # The compute dtype is config.model.dtype (one place); losses always run in float32.
    # AdamW with a lower rate on the backbone; 'frozen' parameters are never updated.
    t.learning_rate = 2e-4
    t.weight_decay = 0.01
    t.backbone_lr_multiplier = 0.1
    t.warmup_steps = 500
    t.warmup_start_factor = 1.0 / 3.0  # linear warm-up from lr / 3
    t.min_lr_factor = 1e-3  # cosine decays to lr x 1e-3 at `steps`
    t.grad_clip_norm = 35.0
    # tiny / small / base refuse to train from a random ResNet unless this is set (or
    # --init_from gives pretrained weights; scripts/import_checkpoint.py converts them).
    t.allow_random_backbone = False
    # Non-finite loss or gradients: the update is skipped and counted; this many in a row
    # stops training (the last good checkpoint stays intact).
    t.max_nonfinite_in_a_row = 5
    # Checkpoints (orbax, asynchronous, atomic) every `checkpoint_every` steps.
    t.checkpoint_every = 500
    t.keep_checkpoints = 3
    t.log_every = 10
    t.eval_every = 0  # 0: evaluate only at the end
    # Detection loss and matching cost (SPEC 3).
    t.loss = ml_collections.ConfigDict()
    t.loss.focal_gamma = 2.0
    t.loss.focal_alpha = 0.25
    t.loss.cls_weight = 2.0
    t.loss.box_weight = 0.25
    t.loss.code_weights = (1.0, 1.0, 1.0, 1.0, 1.0, 1.0, 1.0, 1.0, 0.2, 0.2)
    t.loss.match_cls_weight = 2.0
    t.loss.match_box_weight = 0.25
    t.loss.heatmap_weight = 1.0  # used only with config.model.heatmap_head
    t.loss.heatmap_velocity_weight = 1.0  # used only with config.model.heatmap_velocity
    # ... over the cells within this many of each GT centre's cell (0: that cell only)
    t.loss.heatmap_velocity_radius = 0
    # Cross-entropy of the velocity branch's correlation volume against each GT centre's
    # displacement since the history's frame (model.velocity_correlation; 0: off).
    t.loss.motion_match_weight = 0.0
    t.loss.heatmap_box_weight = 0.25  # used only with config.model.heatmap_box (CenterPoint)
    # Segmentation masks (config.model.seg_head), on every mask-decoder layer: sigmoid
    # focal (gamma 2, alpha 0.25, mean over cells) + dice, per class and example (our
    # choice: the paper's head was never released).
    t.loss.seg_focal_weight = 1.0
    t.loss.seg_dice_weight = 1.0
    return t


def _parallel_config(preset: str) -> ml_collections.ConfigDict:
    """Data parallelism: 'jit' (NamedSharding over a 'data' mesh axis) or 'pmap'."""
    p = ml_collections.ConfigDict()
    p.mode = "jit"
    p.num_devices = 0  # 0: all local devices (times processes)
    # Multi-host: call jax.distributed.initialize() (also when BEVJAX_DISTRIBUTED=1).
    p.distributed = False
    # Its arguments; unset ('' / -1) leaves them to JAX: JAX_COORDINATOR_ADDRESS or a
    # detected cluster (SLURM, Open MPI, ...).
    p.coordinator_address = ""  # host:port of process 0's coordinator
    p.num_processes = -1
    p.process_id = -1
    return p


# ----------------------------------------------------------------- eval section
def _eval_config(preset: str) -> ml_collections.ConfigDict:
    """Evaluation over a split (`bevjax.evaluate`): the nuScenes detection config
    (detection_cvpr_2019, SPEC 6; `bevjax.eval.detection.DetectionConfig(**detection)`)
    and the BEV IoU threshold."""
    del preset  # the metrics do not depend on the model size
    e = ml_collections.ConfigDict()
    e.detection = ml_collections.ConfigDict(
        {
            "dist_ths": (0.5, 1.0, 2.0, 4.0),
            "dist_th_tp": 2.0,
            "min_recall": 0.1,
            "min_precision": 0.1,
            "max_boxes_per_sample": 500,
            "mean_ap_weight": 5.0,
        }
    )
    e.segmentation_threshold = 0.5  # BEV IoU: a cell is positive at probability >= this
    return e


def get_config(preset: str = "nano") -> ml_collections.ConfigDict:
    """The full configuration of `preset` (one of PRESETS)."""
    if preset not in PRESETS:
        raise ValueError(f"unknown preset {preset!r}; expected one of {PRESETS}")
    config = ml_collections.ConfigDict()
    config.seed = 0
    config.model = _model_config(preset)
    config.data = _data_config(preset)
    config.train = _train_config(preset)
    config.parallel = _parallel_config(preset)
    config.eval = _eval_config(preset)
    return config


def complete(config: ml_collections.ConfigDict) -> ml_collections.ConfigDict:
    """`config` (e.g. stored with an older checkpoint) with every key it lacks taken from
    `get_config(config.model.preset)` (nano when it names none), in place and returned:
    the defaults live in this file only, readers index keys directly."""
    preset = config.get("model", {}).get("preset", "nano")
    defaults = get_config(preset if preset in PRESETS else "nano")

    def fill(node: ml_collections.ConfigDict, default: ml_collections.ConfigDict) -> None:
        for key, value in default.items():
            if key not in node:
                node[key] = value
            elif isinstance(value, ml_collections.ConfigDict) and isinstance(
                node[key], ml_collections.ConfigDict
            ):
                fill(node[key], value)

    with config.unlocked():
        fill(config, defaults)
    return config


# ------------------------------------------------------------------ overrides
def parse_overrides(items: Sequence[str]) -> dict[str, Any]:
    """KEY=VALUE strings (sweep's and import_checkpoint's --set) -> a dict, values read as
    Python literals where they are one, else as strings: ['train.steps=100',
    'data.root=/x'] -> {'train.steps': 100, 'data.root': '/x'}."""
    overrides = {}
    for item in items:
        key, sep, text = item.partition("=")
        if not sep or not key:
            raise ValueError(f"--set wants KEY=VALUE, got {item!r}")
        try:
            overrides[key] = ast.literal_eval(text)
        except (ValueError, SyntaxError):
            overrides[key] = text
    return overrides


def apply_overrides(config: ml_collections.ConfigDict, overrides: Mapping[str, Any]) -> None:
    """Set dotted fields of `config`; a field it does not have is a KeyError."""
    for key, value in overrides.items():
        *parents, leaf = key.split(".")
        node = config
        for part in parents:
            if part not in node:
                raise KeyError(f"--set {key}: the config has no field {part!r}")
            node = node[part]
        if leaf not in node:
            raise KeyError(f"--set {key}: the config has no field {leaf!r}")
        if isinstance(node[leaf], tuple) and isinstance(value, list):
            value = tuple(value)
        try:
            node[leaf] = value
        except TypeError as e:  # ml_collections names only the leaf
            raise ValueError(f"--set {key}={value!r}: {e}") from None


# ------------------------------------------------------------------ validation
# bevjax.nn.backbone.BACKBONES (kept here so that configs validate without building models).
BACKBONES = ("cnn", "resnet18", "resnet50", "resnet101", "vovnet99")
BACKBONE_STYLES = ("pytorch", "caffe")
HISTORY_ALIGNMENTS = ("exact", "reference")
CAN_BUS_MODES = ("relative", "reference")
QUERY_INITS = ("learned", "heatmap")
MOTION_MATCH_SOURCES = ("bev", "heatmap")
DTYPES = ("float32", "bfloat16")
SCA_MODES = ("local", "points", "global")
OFFSETS_FROM = ("query_and_history", "query")
ENCODERS = ("bevformer", "lss", "vpn")
# VPN's second MLP layer has (H*W)^2 weights per camera: above 100x100 cells (1e8 per
# camera) it does not fit in memory; the paper runs it at 50x50.
VPN_MAX_BEV_CELLS = 100 * 100


def _one_of(name: str, value: Any, choices: Sequence[Any]) -> None:
    if value not in choices:
        raise ValueError(f"config.{name} must be one of {tuple(choices)}, got {value!r}")


def _positive_int(name: str, value: Any) -> None:
    if isinstance(value, bool) or not isinstance(value, numbers.Integral) or value < 1:
        raise ValueError(f"config.{name} must be a positive integer, got {value!r}")


def _size(name: str, value: Any, allow_empty: bool = False) -> None:
    """An (H, W) pair of positive integers (or () / None where allowed)."""
    if allow_empty and not value:
        return
    if not isinstance(value, (tuple, list)) or len(value) != 2:
        raise ValueError(f"config.{name} must be an (H, W) pair, got {value!r}")
    for v in value:
        _positive_int(name, v)


def validate_model(m: ml_collections.ConfigDict) -> None:
    """The switches of `config.model` that build_model and the frame step read."""
    for name in ("embed_dims", "num_heads", "num_queries", "num_encoder_layers"):
        _positive_int(f"model.{name}", m[name])
    _size("model.image_hw", m.image_hw)
    _size("model.bev_hw", m.bev_hw)
    _size("model.image_valid_hw", m.image_valid_hw, allow_empty=True)
    _one_of("model.dtype", m.dtype, DTYPES)
    _validate_backbone(m)
    _one_of("model.sca", m.sca, SCA_MODES)
    _one_of("model.offsets_from", m.offsets_from, OFFSETS_FROM)
    _one_of("model.history_alignment", m.history_alignment, HISTORY_ALIGNMENTS)
    _one_of("model.can_bus_mode", m.can_bus_mode, CAN_BUS_MODES)
    _one_of("model.query_init", m.get("query_init", "learned"), QUERY_INITS)
    for setting in ("heading_from_motion_mps", "velocity_line_gate_mps"):
        speed = m.get(setting, 0.0)
        if isinstance(speed, bool) or not isinstance(speed, numbers.Real) or not (speed >= 0.0):
            raise ValueError(
                f"config.model.{setting} must be a speed >= 0 (m/s; 0 turns it off), got {speed!r}"
            )
    _one_of("model.motion_match_source", m.get("motion_match_source", "bev"), MOTION_MATCH_SOURCES)
    # Switches of the history-reading velocity branch that refine another switch.
    for setting, active, needed, reason in (
        ("velocity_detached", m.get("velocity_detached", False), "velocity_from_history",
         "applies to the history-reading velocity branch"),
        ("velocity_correlation", m.get("velocity_correlation", False), "velocity_from_history",
         "applies to the history-reading velocity branch"),
        ("velocity_from_displacement", m.get("velocity_from_displacement", False),
         "velocity_correlation", "reads the correlation's displacement"),
        ("motion_match_source='heatmap'", m.get("motion_match_source", "bev") == "heatmap",
         "velocity_correlation", "chooses what the correlation volume compares"),
        ("velocity_history_only", m.get("velocity_history_only", False),
         "velocity_correlation", "reads only the correlation volume"),
        ("velocity_line_match", m.get("velocity_line_match", False), "velocity_from_history",
         "measures the speed of the history-reading velocity branch"),
        ("velocity_line_gate_mps", m.get("velocity_line_gate_mps", 0.0) != 0,
         "velocity_line_match", "gates the line match"),
    ):  # fmt: skip
        if active and not m.get(needed, False):
            raise ValueError(f"config.model.{setting} {reason}: set config.model.{needed}=True")
    if m.get("velocity_from_history", False) and not (m.heatmap_head and m.heatmap_velocity):
        raise ValueError(
            "config.model.velocity_from_history feeds the history to the heatmap head's "
            "velocity branch: set config.model.heatmap_head and heatmap_velocity"
        )
    if m.get("heatmap_box", False) and not m.heatmap_head:
        raise ValueError(
            "config.model.heatmap_box is a branch of the heatmap head: set "
            "config.model.heatmap_head=True"
        )
    if m.get("query_init", "learned") == "heatmap" and not m.heatmap_head:
        raise ValueError(
            "config.model.query_init='heatmap' places the object queries at the peaks of "
            "the heatmap head: set config.model.heatmap_head=True"
        )
    if m.embed_dims % m.num_heads:
        raise ValueError(
            f"config.model.embed_dims ({m.embed_dims}) must be divisible by num_heads "
            f"({m.num_heads})"
        )
    _validate_encoder(m)
    if m.history_alignment == "reference" and m.can_bus_mode != "reference":
        raise ValueError(
            "config.model.history_alignment='reference' reads the official can_bus (world "
            "translation delta, absolute yaw, yaw delta in degrees): set "
            "config.model.can_bus_mode='reference' too"
        )


def _validate_backbone(m: ml_collections.ConfigDict) -> None:
    """model.backbone and the fields that go with it."""
    _one_of("model.backbone", m.backbone, BACKBONES)
    _one_of("model.backbone_style", m.get("backbone_style", "pytorch"), BACKBONE_STYLES)
    _positive_int("model.backbone_base_channels", m.get("backbone_base_channels", 64))
    if m.backbone == "cnn":
        return
    indices = tuple(m.get("backbone_out_indices", (3,)))
    if not indices or any(isinstance(i, bool) or i not in (0, 1, 2, 3) for i in indices):
        raise ValueError(
            f"config.model.backbone_out_indices must be stages among 0-3 (0 = stride 4 ... "
            f"3 = stride 32) of {m.backbone!r}, got {indices!r}"
        )
    if m.backbone.startswith("vovnet") and m.get("backbone_dcn", False):
        raise ValueError(
            f"config.model.backbone_dcn=True: DCNv2 exists only in the ResNets, not in "
            f"{m.backbone!r}; set config.model.backbone_dcn=False"
        )


def _validate_encoder(m: ml_collections.ConfigDict) -> None:
    """model.encoder and the fields the Lift-Splat / VPN baselines need."""
    encoder = m.get("encoder", "bevformer")
    _one_of("model.encoder", encoder, ENCODERS)
    extra = m.get("lss_extra_convs", 0)
    if isinstance(extra, bool) or not isinstance(extra, numbers.Integral) or extra < 0:
        raise ValueError(f"config.model.lss_extra_convs must be an integer >= 0, got {extra!r}")
    if encoder == "bevformer":
        return
    if m.temporal:
        raise ValueError(
            f"config.model.encoder={encoder!r} is a static model (no temporal self-attention "
            "over the history BEV): set config.model.temporal=False"
        )
    if m.fpn_levels != 1:
        raise ValueError(
            f"config.model.encoder={encoder!r} reads one feature level: set "
            f"config.model.fpn_levels=1 (got {m.fpn_levels}; e.g. backbone_out_indices=(3,))"
        )
    cells = m.bev_hw[0] * m.bev_hw[1]
    if encoder == "vpn" and cells > VPN_MAX_BEV_CELLS:
        raise ValueError(
            f"config.model.encoder='vpn' with bev_hw={tuple(m.bev_hw)}: its MLP has "
            f"(H*W)^2 = {cells * cells:.2g} weights per camera; use at most "
            f"{VPN_MAX_BEV_CELLS} cells (the paper's VPN* runs at 50x50)"
        )


def validate(config: ml_collections.ConfigDict) -> None:
    """Check a whole configuration once, before any work: the model switches, and that
    the data feeds what the model expects. A ValueError names the fields."""
    validate_model(config.model)
    m, d = config.model, config.data
    _size("data.image_hw", d.image_hw)
    _size("data.resize_hw", d.resize_hw, allow_empty=True)
    _positive_int("train.clip_length", config.train.clip_length)
    radius = config.train.loss.get("heatmap_velocity_radius", 0)
    if isinstance(radius, bool) or not isinstance(radius, numbers.Integral) or radius < 0:
        raise ValueError(
            f"config.train.loss.heatmap_velocity_radius must be an integer >= 0, got {radius!r}"
        )
    match = config.train.loss.get("motion_match_weight", 0.0)
    if not isinstance(match, numbers.Real) or isinstance(match, bool) or not match >= 0:
        raise ValueError(
            f"config.train.loss.motion_match_weight must be a number >= 0, got {match!r}"
        )
    if match > 0 and not (m.get("velocity_correlation", False) and m.temporal):
        raise ValueError(
            "config.train.loss.motion_match_weight trains the velocity branch's correlation "
            "volume: set config.model.velocity_correlation=True (a temporal model)"
        )
    data_hw, model_hw = tuple(d.image_hw), tuple(m.image_hw)
    if data_hw != model_hw:
        raise ValueError(
            f"config.data.image_hw={data_hw} (what the loader produces) differs from "
            f"config.model.image_hw={model_hw} (what the model expects)"
        )
    valid_hw = tuple(m.image_valid_hw or ())
    if d.resize_hw and valid_hw and tuple(d.resize_hw) != valid_hw:
        raise ValueError(
            f"config.model.image_valid_hw={valid_hw} (the image inside the padding, zeroed "
            f"outside after normalisation) differs from config.data.resize_hw="
            f"{tuple(d.resize_hw)} (what the loader resizes to before padding)"
        )


# ---------------------------------------------------------- experiment presets
def parse_arg(
    arg: str,
    choices: Sequence[str],
    *,
    what: str,
    kind: str = "preset",
    options: Sequence[str] = (),
    keyed: Sequence[str] = (),
) -> tuple[str, set[str], dict[str, str]]:
    """A config file's argument `NAME[,OPTION...][,KEY=VALUE...]` -> (name, options,
    {key: value}), with errors that name the file (`what`) and what it accepts. The one
    parser of every config file's argument (`FILE.py:ARG`)."""
    name, *parts = arg.split(",")
    if name not in choices:
        raise ValueError(f"{what}: unknown {kind} {name!r} (one of: {', '.join(choices)})")
    flags, values = set(), {}
    for part in parts:
        key, sep, value = part.partition("=")
        if sep and key in keyed:
            values[key] = value
        elif not sep and part in options:
            flags.add(part)
        else:
            accepted = [*options, *(f"{k}=..." for k in keyed)]
            raise ValueError(f"{what}: unknown option {part!r} in {arg!r} (options: {accepted})")
    return name, flags, values


# Image size the synthetic world is rendered at: 1600x900 x 0.14 = 224x126, padded to the
# nano model's 224x128 input (no resize on the host).
SYNTHETIC_NANO_SCALE = 0.14
SYNTHETIC_PRESETS = ("nano", "nano_static", "smoke")


def synthetic_config(
    preset: str = "nano", steps: int | None = None, root: str | None = None
) -> ml_collections.ConfigDict:
    """BEVFormer nano on the synthetic world (experiments/configs/synthetic.py): 'nano'
    (temporal, with the map segmentation head: the demo's model), 'nano_static' (no
    history, single frames) or 'smoke' (a shrunk model on a tiny world, for tests)."""
    _one_of("synthetic preset", preset, SYNTHETIC_PRESETS)
    config = get_config("nano")
    config.seed = 0

    # -- data: the synthetic world, rendered at the model's input size
    d = config.data
    d.source = "synthetic"
    d.bev_frame = "ego"
    d.synthetic.num_scenes = 10
    d.synthetic.samples_per_scene = 30
    d.synthetic.scale = SYNTHETIC_NANO_SCALE
    d.synthetic.seed = 0
    d.synthetic.formats = ("nuscenes", "mcap")  # MCAP too: the demo's detections MCAP
    d.resize_hw = None
    d.image_hw = config.model.image_hw
    d.num_workers = 0
    d.root = "data/synthetic_nano"

    # -- model: nano with 100 object queries (a synthetic frame has ~20 GT boxes)
    m = config.model
    m.temporal = preset != "nano_static"
    m.num_queries = 100
    m.max_detections = 100
    # What makes nano learn in minutes on a CPU (measured, static nano, 800 steps; see
    # the README): features at stride 8 instead of 16 (16x28 per camera: depth along a
    # camera ray is read from where a pillar's anchors land, which needs rows), the dense
    # auxiliary BEV centre heatmap (every cell supervised from step one), and SCA offsets
    # initialised at a quarter of the reference ring (on a 16x28 map the reference's
    # up-to-8-pixel ring spreads one query's samples over much of the image).
    m.cnn_strides = (2, 2, 2, 1)
    m.heatmap_head = True
    m.sca_offset_init_scale = 0.25
    # Object queries at the heatmap's top peaks instead of the learned table: the DETR
    # decoder then starts next to the objects and only refines (temporal nano, 1200
    # steps, seed 0: NDS 0.117 / mAP 0.079 against 0.077 / 0.026; docs/temporal_gain.md).
    m.query_init = "heatmap"
    # The velocity: a dense velocity branch on the heatmap head, from which each query
    # starts; in the temporal model it reads the current and the aligned previous BEV and
    # their correlation volume (the motion as a matching cost). Temporal nano, 1200 steps,
    # 3 seeds: mAVE 2.05 against 3.21 with the velocities zeroed and 2.67 with the history
    # zeroed, NDS 0.119 against 0.099 for the static model (docs/temporal_gain.md, round 5).
    m.heatmap_velocity = True
    m.velocity_from_history = m.velocity_correlation = m.temporal
    # Detections that move faster than 0.5 m/s face the way their velocity points: the
    # heading regression gets a box's axis right but its front and back wrong about half
    # the time (temporal nano, 1200 steps, seed 0, the same checkpoint scored both ways:
    # mAOE 1.140 -> 0.895, NDS 0.102 -> 0.113, car AOE 1.56 -> 0.97; docs/temporal_gain.md
    # round 12).
    m.heading_from_motion_mps = 0.5
    # Detection and map segmentation trained jointly (paper Table 4; the world has BEV
    # masks). Temporal nano, 1200 steps, one run each: NDS 0.077 / mAP 0.035 with the
    # head against 0.066 / 0.021 without.
    m.seg_head = True

    # -- train: short CPU runs want a short warm-up and a higher rate than the paper's;
    # nano's small CNN starts from scratch (no ImageNet weights), so its backbone
    # trains at the full rate instead of the reference's x0.1.
    t = config.train
    t.batch_size = 1
    # One history frame: enough for velocity, cheaper than 3; the static model has none.
    t.clip_length = 1 if preset == "nano_static" else 2
    # The history frame is the previous keyframe (0.5 s), as at evaluation. SPEC 5 draws it
    # from the previous 4, which with one history frame makes the time gap 0.5-2 s at
    # random: the displacement the model sees no longer fixes the velocity (car AVE 5.2 vs
    # 3.4 m/s with window 1, temporal nano at 800 steps, one run each).
    d.clip_window = 1
    t.steps = 1000
    t.learning_rate = 1e-3
    t.backbone_lr_multiplier = 1.0
    t.warmup_steps = 50
    t.checkpoint_every = 200
    t.log_every = 10
    t.eval_every = 0
    config.parallel.mode = "jit"
    config.parallel.num_devices = 1

    if preset == "smoke":
        _shrink_for_smoke(config)
        d.root = "data/synthetic_smoke"
    if steps is not None:
        t.steps = int(steps)
    if root is not None:
        d.root = root
    return config


def _shrink_for_smoke(config: ml_collections.ConfigDict) -> None:
    m = config.model
    m.image_hw = (64, 96)
    m.cnn_widths = (8, 8, 16, 16)
    m.embed_dims, m.num_heads, m.ffn_dims = 16, 2, 32
    m.bev_hw = (8, 8)
    m.num_encoder_layers, m.num_decoder_layers = 1, 1
    m.num_queries = 40
    m.max_detections = 40
    m.sca_capacity = 0
    m.seg_head, m.seg_layers = True, 1  # the map segmentation path runs in CI too
    d = config.data
    d.synthetic.num_scenes, d.synthetic.samples_per_scene = 3, 5
    d.synthetic.scale = 0.06  # 96x54 images, padded to 96x64
    d.image_hw = m.image_hw
    d.max_gt = 32
    t = config.train
    t.steps, t.warmup_steps = 6, 2
    t.checkpoint_every, t.log_every = 2, 1
    t.clip_length = 2


NUSCENES_TRAIN_SAMPLES = 28130  # nuScenes v1.0-trainval train split keyframes
NUSCENES_EPOCHS = 24
NUSCENES_OPTIONS = ("static", "mini", "local", "reference", "legacy_shift")


def nuscenes_config(preset: str = "tiny", options: Sequence[str] = ()) -> ml_collections.ConfigDict:
    """BEVFormer tiny / small / base on nuScenes, the reference schedule
    (experiments/configs/bevformer.py). Options: 'static' (BEVFormer-S), 'mini'
    (v1.0-mini), 'local' (a few steps on one device), 'reference' (every official-
    compatibility switch, `apply_reference_switches`), 'legacy_shift' (with 'reference':
    the 2022 release)."""
    _one_of("nuScenes preset", preset, ("tiny", "small", "base"))
    unknown = set(options) - set(NUSCENES_OPTIONS)
    if unknown:
        raise ValueError(f"nuScenes config: unknown options {sorted(unknown)}")
    if "legacy_shift" in options and "reference" not in options:
        raise ValueError("nuScenes config: legacy_shift is an option of reference")
    config = get_config(preset)
    config.seed = 0
    if "reference" in options:
        apply_reference_switches(config, legacy_shift="legacy_shift" in options)

    d = config.data
    d.source = "nuscenes"
    d.root = ""  # set --config.data.root=/path/to/nuscenes
    d.version = "v1.0-mini" if "mini" in options else "v1.0-trainval"
    d.bev_frame = "lidar"  # the reference frame (needed to import reference checkpoints)

    config.model.temporal = "static" not in options

    t = config.train
    t.batch_size = 8
    t.steps = NUSCENES_EPOCHS * NUSCENES_TRAIN_SAMPLES // t.batch_size
    t.learning_rate = 2e-4
    t.warmup_steps = 500
    t.checkpoint_every = 2000
    t.keep_checkpoints = 3
    t.log_every = 50
    t.eval_every = NUSCENES_TRAIN_SAMPLES // t.batch_size * 4  # every 4 epochs
    config.parallel.mode = "jit"
    config.parallel.num_devices = 0  # all devices

    if "local" in options:
        t.batch_size = 1
        t.steps, t.warmup_steps = 10, 2
        t.checkpoint_every, t.log_every, t.eval_every = 5, 1, 0
        config.parallel.num_devices = 1
    return config


def apply_reference_switches(
    config: ml_collections.ConfigDict, legacy_shift: bool = False
) -> ml_collections.ConfigDict:
    """Turn every reference-compatibility switch of `config` on (in place; returned):
    what official checkpoints need (`bevjax.convert.reference_config`)."""
    m, d = config.model, config.data
    m.history_alignment = "reference"
    m.can_bus_mode = "reference"
    m.rotate_center = (100.0, 100.0)
    m.legacy_shift = bool(legacy_shift)
    m.align_history = True
    m.temporal = True
    m.sca = "local"
    m.sca_capacity = 0
    m.offsets_from = "query_and_history"
    m.heatmap_head = False
    m.heatmap_velocity = False
    m.heatmap_box = False
    m.seg_head = False
    m.dropout = 0.1
    d.bev_frame = "lidar"
    d.clip_sampling = "reference"
    d.flip_prob = 0.0
    d.can_bus_reference_pick = True
    return config


# ------------------------------------------------------------------ paper tables
TABLE_PRESETS = ("tiny", "small", "base")
TABLE_WORLDS = ("synthetic", "smoke")
TABLE_OPTIONS = (*TABLE_PRESETS, *TABLE_WORLDS, "mini")


def table_row_config(
    arg: str, rows: Sequence[str], table: str
) -> tuple[str, set[str], ml_collections.ConfigDict]:
    """A paper-table file's argument `ROW[,OPTION...]` -> (row, options, the experiment
    before the row's change, `table_base_config(options)`)."""
    row, options, _ = parse_arg(arg, rows, what=table, kind="row", options=TABLE_OPTIONS)
    return row, options, table_base_config(options)


def table_base_config(options: Sequence[str] = ()) -> ml_collections.ConfigDict:
    """The experiment a paper-table row modifies: BEVFormer on nuScenes (base unless one
    of `TABLE_PRESETS` is named; `mini` for v1.0-mini), or nano / smoke on the synthetic
    world (`synthetic` / `smoke`: the table's rows at CPU size, or for tests)."""
    if "smoke" in options:
        return synthetic_config("smoke")
    if "synthetic" in options:
        return synthetic_config("nano")
    presets = [o for o in TABLE_PRESETS if o in options] or ["base"]
    if len(presets) > 1:
        raise ValueError(f"name one preset of {TABLE_PRESETS}, got {presets}")
    return nuscenes_config(presets[0], ["mini"] if "mini" in options else [])


def set_frames(config: ml_collections.ConfigDict, frames: int, window: int | None = None) -> None:
    """Clips of `frames` frames whose history is drawn from the previous `window`
    keyframes (default `frames`: SPEC 5 draws 3 of the previous 4 for 4 frames); one
    frame is the static model (nothing to attend to in time)."""
    config.train.clip_length = frames
    config.data.clip_window = frames if window is None else window
    if frames == 1:
        config.model.temporal = False


# ------------------------------------------------------------------------- Waymo
# The paper's Waymo setting (Sec. 4.2): a 300 x 220 BEV of 0.5 m cells over x in
# [-35, 75] m and y in [-75, 75] m (the ego car at column 70, row 150); rows run along y
# and columns along x, so bev_hw = (H, W) = (300, 220). The z range is the reference
# Waymo dataset config's ([-2, 4] m: the vehicle frame's origin is on the ground).
WAYMO_PC_RANGE = (-35.0, -75.0, -2.0, 75.0, 75.0, 4.0)
WAYMO_POST_CENTER_RANGE = (-45.0, -85.0, -10.0, 85.0, 85.0, 10.0)
WAYMO_BEV_HW = (300, 220)
# Waymo cameras are 1920 wide; the front three 1280 tall, the side two 886 (the reader
# zero-pads them at the bottom to 1280, which moves no pixel). The paper gives no image
# size; the reference Waymo config feeds the native images padded to a multiple of 32,
# so base keeps 1280 x 1920, and tiny / small scale them by SPEC 1's 0.5 / 0.8.
WAYMO_IMAGE_HW = {
    "tiny": (640, 960),
    "small": (1024, 1536),
    "base": (1280, 1920),
}
WAYMO_TRAIN_FRAMES = 158081  # frames of the 798 training contexts (v1.4 / v2)
WAYMO_FRAME_INTERVAL = 5  # the paper trains on every 5th frame
WAYMO_OPTIONS = ("static", "front", "local", "smoke")


def waymo_config(preset: str = "base", options: Sequence[str] = ()) -> ml_collections.ConfigDict:
    """BEVFormer on the Waymo Open Dataset v2 (paper Table 2; experiments/configs/
    table_waymo.py): `preset` tiny / small / base with the paper's Waymo BEV and ranges, 5
    cameras, vehicles only (one class, labelled 'car'), boxes no camera sees removed,
    every 5th training frame, evaluated with the Waymo 3D AP / APH (IoU 0.5 and 0.7, L1
    and L2) and the nuScenes metrics. Options: 'static' (BEVFormer-S), 'front' (the
    paper's starred row: the FRONT camera only and its labels), 'local' (a few steps on
    one device), 'smoke' (a shrunk model for tests and CPUs; any preset)."""
    _one_of("Waymo preset", preset, ("tiny", "small", "base"))
    unknown = set(options) - set(WAYMO_OPTIONS)
    if unknown:
        raise ValueError(f"Waymo config: unknown options {sorted(unknown)}")
    config = get_config(preset)
    cameras = ("FRONT",) if "front" in options else (
        "FRONT", "FRONT_LEFT", "FRONT_RIGHT", "SIDE_LEFT", "SIDE_RIGHT",
    )  # fmt: skip

    d = config.data
    d.source = "waymo"
    d.root = ""  # set --config.data.root=/path/to/waymo_open_dataset_v_2_0_0
    d.bev_frame = "ego"  # the vehicle frame of each frame
    d.resize_hw = d.image_hw = WAYMO_IMAGE_HW[preset]
    d.waymo = ml_collections.ConfigDict(
        {
            "frame_interval": WAYMO_FRAME_INTERVAL,  # training split
            "eval_frame_interval": 1,  # validation: every frame
            "classes": "vehicle",
            "visible_only": True,  # the paper drops boxes no camera sees (train and val)
            "undistort": True,  # images resampled to the pinhole K of lidar2img
            "cameras": cameras,
        }
    )

    m = config.model
    m.num_cams = len(cameras)
    m.num_classes = 1
    m.image_hw = m.image_valid_hw = d.image_hw
    m.bev_hw = WAYMO_BEV_HW
    m.pc_range = WAYMO_PC_RANGE
    m.post_center_range = WAYMO_POST_CENTER_RANGE
    m.temporal = "static" not in options
    # About one hit query in four per camera, as the nuScenes rig's busiest camera; the
    # front camera alone (50 deg) sees fewer.
    m.sca_capacity = WAYMO_BEV_HW[0] * WAYMO_BEV_HW[1] // 2

    config.eval.waymo_metrics = True
    config.eval.waymo_iou = (0.5, 0.7)

    t = config.train
    t.batch_size = 8
    samples = WAYMO_TRAIN_FRAMES // WAYMO_FRAME_INTERVAL
    t.steps = NUSCENES_EPOCHS * samples // t.batch_size  # the paper's 24 epochs
    t.checkpoint_every = 2000
    t.log_every = 50
    t.eval_every = samples // t.batch_size * 4
    config.parallel.num_devices = 0

    if "local" in options:
        t.batch_size = 1
        t.steps, t.warmup_steps = 10, 2
        t.checkpoint_every, t.log_every, t.eval_every = 5, 1, 0
        config.parallel.num_devices = 1
    if "smoke" in options:
        _shrink_for_waymo_smoke(config)
    return config


def _shrink_for_waymo_smoke(config: ml_collections.ConfigDict) -> None:
    """nano-sized parts on a small BEV over the Waymo range, 64 x 96 images (the test
    fixture's size), a few steps on one device."""
    m = config.model
    m.backbone, m.backbone_style = "cnn", "pytorch"
    m.backbone_out_indices, m.backbone_dcn, m.fpn_levels = (3,), False, 1
    m.cnn_widths = (8, 16)  # output stride 4: 16 x 24 features
    m.image_mean, m.image_std, m.image_bgr = (
        (123.675, 116.28, 103.53),
        (58.395, 57.12, 57.375),
        False,
    )
    m.embed_dims, m.num_heads, m.ffn_dims = 16, 2, 32
    m.bev_hw = (10, 8)
    m.num_encoder_layers, m.num_decoder_layers = 1, 1
    m.num_queries = m.max_detections = 10
    m.sca_capacity = 0
    m.grid_mask_prob = 0.0
    m.image_hw = m.image_valid_hw = (64, 96)
    d = config.data
    d.resize_hw = d.image_hw = (64, 96)
    d.photometric = False
    d.num_workers = 0
    d.max_gt = 8  # at most the number of queries
    d.waymo.frame_interval = 1
    t = config.train
    # One-frame clips: the test's compile time is the train step's (the history is still
    # carried frame to frame at evaluation).
    t.batch_size, t.clip_length = 1, 1
    t.steps, t.warmup_steps = 2, 1
    t.checkpoint_every, t.log_every, t.eval_every = 2, 1, 0
    t.allow_random_backbone = True
    t.learning_rate, t.backbone_lr_multiplier = 1e-3, 1.0
    config.parallel.num_devices = 1
