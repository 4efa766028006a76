"""Key names and shapes of the official full-size models (tiny, small, base) and of a
torchvision ResNet-50, read off the official modules built from the official config
files, for tests/test_reference_compat.py. Runs in the official-code venv of
../shared/reference (torch, mmcv, mmdet; see its setup.sh), not in bevjax's:

  /tmp/official-ref-venv/bin/python scripts/official_keys_fixture.py \
      --reference ../shared/reference --src /tmp/bevformer-src \
      --out tests/fixtures/reference/official_keys.json

(`python -m scripts.make_reference_fixture` calls it.) Only module construction runs: no
forward pass, so the DCNv2 layers need no compiled ops.
"""

import argparse
import copy
import json
import sys


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__)
    parser.add_argument("--reference", required=True, help="../shared/reference")
    parser.add_argument("--src", required=True, help="the official tree (setup.sh extracts it)")
    parser.add_argument("--out", required=True)
    args = parser.parse_args()
    sys.path.insert(0, f"{args.reference}/shims")
    import bevref_bootstrap

    bevref_bootstrap.setup(args.src)
    import torchvision
    from mmcv import Config
    from mmdet.models.builder import build_backbone, build_head, build_neck

    def shapes(module, prefix=""):
        return {
            prefix + k: [list(v.shape), str(v.dtype).replace("torch.", "")]
            for k, v in module.state_dict().items()
        }

    out = {}
    for preset in ("tiny", "small", "base"):
        cfg = Config.fromfile(f"{args.src}/projects/configs/bevformer/bevformer_{preset}.py")
        keys = {}
        parts = (
            ("img_backbone.", build_backbone, cfg.model.img_backbone),
            ("img_neck.", build_neck, cfg.model.img_neck),
            ("pts_bbox_head.", build_head, cfg.model.pts_bbox_head),
        )
        for prefix, build, part in parts:
            part = copy.deepcopy(part)
            part.pop("pretrained", None)
            part.pop("init_cfg", None)
            if prefix == "pts_bbox_head.":
                part.train_cfg = None
                part.test_cfg = None
            keys.update(shapes(build(part), prefix))
        out[preset] = keys
    out["torchvision_resnet50"] = shapes(torchvision.models.resnet50())
    with open(args.out, "w") as f:
        json.dump(out, f)
    print({k: len(v) for k, v in out.items()})


if __name__ == "__main__":
    main()
