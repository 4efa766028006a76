"""Named presets of the whole bevjax configuration (ml_collections).

`get_config(preset)` returns one `ConfigDict` with the sections `model`, `data`,
`train`, `parallel`, `eval` and the top-level `seed`. Presets: `nano` (a small CNN and a
50x50 BEV that train on a CPU), and the paper's `tiny`, `small`, `base` (SPEC 1).
"""

from __future__ import annotations

import ast
from collections.abc import Mapping, Sequence
from typing import Any

import ml_collections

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
    # Backbone: 'cnn' (nano) | 'resnet18' | 'resnet50' | 'resnet101'.
    m.backbone = {"nano": "cnn", "tiny": "resnet50"}.get(preset, "resnet101")
    m.backbone_style = "pytorch" if preset in ("nano", "tiny") else "caffe"
    m.backbone_out_indices = (1, 2, 3) if preset == "base" else (3,)  # 3 = C5
    m.backbone_dcn = preset in ("small", "base")  # DCNv2 in stages 3-4 (SPEC 1)
    m.backbone_base_channels = 64  # ResNet stem width (narrower only for test fixtures)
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
    m.pc_range = (-51.2, -51.2, -5.0, 51.2, 51.2, 3.0)  # = geometry.PC_RANGE
    m.post_center_range = (-61.2, -61.2, -10.0, 61.2, 61.2, 10.0)  # = POST_CENTER_RANGE
    m.max_detections = 300
    m.dropout = 0.1
    # Auxiliary BEV centre-heatmap head (CenterPoint-style, not in the paper): dense
    # supervision of the encoder that speeds up early training; nano turns it on.
    m.heatmap_head = False
    # ... with a velocity branch (L1 at each GT centre cell): the BEV must carry motion.
    m.heatmap_velocity = False
    # Map segmentation head (SPEC 4; paper Table 5): a mask decoder with one query per
    # class of bevjax.eval.segmentation.SEG_CLASSES, trained where the data has BEV masks
    # (the synthetic world; nuScenes map rasters are not read yet).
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
    d.source = "synthetic"  # 'synthetic' | 'nuscenes' | 'mcap'
    d.root = ""  # dataset directory; for 'synthetic' generated there when missing
    d.version = "v1.0-trainval"  # nuScenes table version ('nuscenes' source)
    d.bev_frame = "lidar"  # 'lidar' (reference frame, nuScenes LIDAR_TOP) or 'ego'
    d.allow_truncated = False  # MCAP: keep the intact frames before a truncation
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
    d.clip_length = 0  # 0: config.train.clip_length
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
    return p


# ----------------------------------------------------------------- eval section
def _eval_config(preset: str) -> ml_collections.ConfigDict:
    """Evaluation: nuScenes detection (detection_cvpr_2019, SPEC 6), BEV IoU, visibility
    recall, extrinsics noise. `bevjax.eval.detection.DetectionConfig(**detection)`."""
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
    e.visibility_dist_th = 2.0  # m, recall by visibility bin
    e.visibility_max_predictions = 300
    e.noise_level = 0  # camera-extrinsics noise level i (paper appendix); 0: none
    e.noise_seed = 0
    e.waymo_iou_thresholds = (0.5, 0.7)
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
        node[leaf] = value
