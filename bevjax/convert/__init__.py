"""Official BEVFormer checkpoints in bevjax, and the reference-compatible model (SPEC 8, 9).

    sd = read_torch_checkpoint(path)        # dict[str, np.ndarray]; unwraps 'state_dict'
    config = reference_config("tiny")       # every official-compatibility switch on
    variables, report = import_state_dict(sd, config)   # report.missing, report.unused
    out = reference_head(variables, config, mlvl_feats, lidar2img, img_hw, can_bus,
                         prev_bev=None, only_bev=False)
    feats = reference_image_features(variables, config, imgs)

`read_torch_checkpoint` reads torch.save zip files without torch, through a restricted
unpickler (a checkpoint never runs code), memory-mapping the tensors. The key map and the
two value changes on import (the unused level-embedding rows, the box-yaw convention) are
documented in `bevjax.convert.keymap`; the switches in `bevjax.convert.reference`.
"""

from bevjax.convert.keymap import (
    CheckpointMismatchError,
    ImportReport,
    import_state_dict,
    official_box_code,
)
from bevjax.convert.reference import (
    apply_reference_switches,
    reference_config,
    reference_head,
    reference_image_features,
)
from bevjax.convert.torch_reader import UnsafeCheckpointError, read_torch_checkpoint

__all__ = [
    "CheckpointMismatchError",
    "ImportReport",
    "UnsafeCheckpointError",
    "apply_reference_switches",
    "import_state_dict",
    "official_box_code",
    "read_torch_checkpoint",
    "reference_config",
    "reference_head",
    "reference_image_features",
]
