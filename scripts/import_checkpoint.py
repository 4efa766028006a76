r"""Convert an official BEVFormer checkpoint (or a torchvision / FCOS3D backbone) into a
bevjax variables checkpoint.

  python -m scripts.import_checkpoint --preset tiny --checkpoint bevformer_tiny_epoch_24.pth \
      --out ckpts/bevformer_tiny
  # the published checkpoints were trained with the 2022 release (68e6af5):
  python -m scripts.import_checkpoint --preset base --legacy_shift \
      --checkpoint bevformer_r101_dcn_24ep.pth --out ckpts/bevformer_base
  # a pretrained backbone for training (the rest stays freshly initialised):
  python -m scripts.import_checkpoint --preset tiny --checkpoint resnet50-0676ba61.pth \
      --out ckpts/tiny_init --allow_missing

The checkpoint is read without torch and without running any of its pickle's code
(`bevjax.convert.read_torch_checkpoint`); keys map one to one onto the model of
`bevjax.convert.reference_config(preset)` (`--set model.embed_dims=32` etc. for shrunk
models). The import report is printed; missing bevjax parameters are an error unless
`--allow_missing`. The output directory (`bevjax.checkpoint.save_variables`) holds the
variables and the config; `experiments.evaluate --checkpoint DIR`, `experiments.train
--init_from DIR` and `bevjax.checkpoint.load_variables(DIR, config)` (then
`make_predict_fn(config)`) read it; `bevjax.checkpoint.load_config(DIR)` returns the config.
"""

from __future__ import annotations

import json
import os
import sys

from absl import app, flags

_PRESET = flags.DEFINE_enum("preset", None, ["tiny", "small", "base"], "Official model size.")
_CHECKPOINT = flags.DEFINE_string("checkpoint", None, "The .pth file (torch.save zip format).")
_OUT = flags.DEFINE_string("out", None, "Output directory (must not exist unless --overwrite).")
_BEV_SIZE = flags.DEFINE_integer("bev_size", None, "bev_h = bev_w when not the preset's.")
_NUM_QUERY = flags.DEFINE_integer("num_query", None, "Object queries when not 900.")
_LEGACY_SHIFT = flags.DEFINE_bool(
    "legacy_shift", False, "The 2022 release's TSA shift (68e6af5, the published checkpoints)."
)
_SET = flags.DEFINE_multi_string("set", [], "KEY=VALUE config override, e.g. model.embed_dims=32.")
_ALLOW_MISSING = flags.DEFINE_bool(
    "allow_missing", False, "Write the checkpoint even if bevjax parameters have no source."
)
_OVERWRITE = flags.DEFINE_bool("overwrite", False, "Replace an existing --out.")


def main(argv):
    if len(argv) > 1:
        raise app.UsageError(f"unexpected arguments: {argv[1:]}")
    for name in ("preset", "checkpoint", "out"):
        if flags.FLAGS[name].value is None:
            raise app.UsageError(f"--{name} is required")
    from bevjax.checkpoint import import_official_checkpoint
    from bevjax.config import apply_overrides, parse_overrides
    from bevjax.convert import CheckpointMismatchError, reference_config

    config = reference_config(
        _PRESET.value, _BEV_SIZE.value, _NUM_QUERY.value, legacy_shift=_LEGACY_SHIFT.value
    )
    apply_overrides(config, parse_overrides(_SET.value))
    try:
        summary = import_official_checkpoint(
            _CHECKPOINT.value,
            _OUT.value,
            config,
            allow_missing=_ALLOW_MISSING.value,
            overwrite=_OVERWRITE.value,
        )
    except (ValueError, CheckpointMismatchError, FileNotFoundError, FileExistsError) as error:
        print(f"import_checkpoint: {error}", file=sys.stderr)
        sys.exit(1)
    print(summary.pop("report"))
    print(json.dumps({"out": os.path.abspath(_OUT.value), **summary}, indent=1))


if __name__ == "__main__":
    app.run(main)
