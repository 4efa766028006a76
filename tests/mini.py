"""The one small BEVFormer config the model-level tests build on.

`mini_config()` is nano shrunk until a frame step compiles in seconds on 2 CPU cores; a
test that needs a variant passes the model fields it changes (`mini_config(dtype=
"bfloat16")`). The `mini_config` fixture in conftest.py is `mini_config()` once per module.
"""

from typing import Any

import ml_collections

from bevjax.config import get_config

IMAGE_HW = (32, 56)  # padded camera image (H, W) of the mini config


def mini_config(**model_overrides: Any) -> ml_collections.ConfigDict:
    """nano shrunk: 10x10 BEV, 6 cameras of 32x56, SmallCNN widths (8, 16, 32), 32 channels
    and 2 heads, 2 encoder + 1 decoder layers, 20 object queries (50 detections kept) and
    SCA capacity 40 hit queries per camera.

    Args:
      **model_overrides: fields of config.model to set after shrinking, e.g.
        `temporal=False`; a name config.model lacks raises (a typo would otherwise be a
        silently unused new field).
    """
    config = get_config("nano")
    m = config.model
    m.bev_hw = (10, 10)
    m.image_hw = IMAGE_HW
    m.cnn_widths = (8, 16, 32)
    m.embed_dims, m.num_heads, m.ffn_dims = 32, 2, 64
    m.num_encoder_layers, m.num_decoder_layers = 2, 1
    m.num_queries, m.max_detections = 20, 50
    m.sca_capacity = 40
    unknown = sorted(set(model_overrides) - set(m.keys()))
    if unknown:
        raise KeyError(f"mini_config: config.model has no field(s) {unknown}")
    for key, value in model_overrides.items():
        setattr(m, key, value)
    return config


def loader_config(root: str) -> ml_collections.ConfigDict:
    """nano reading the dataset at `root` through the grain loader: cameras resized to
    64x112 and padded to 64x128, 16 GT boxes, batches of 2 clips of 3 frames."""
    config = get_config("nano")
    config.data.root = root
    config.data.resize_hw = (64, 112)
    config.data.image_hw = (64, 128)
    config.data.max_gt = 16
    config.train.batch_size = 2
    config.train.clip_length = 3
    return config
