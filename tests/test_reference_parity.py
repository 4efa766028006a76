"""bevjax against the official BEVFormer code itself (SPEC 9).

The fixtures under tests/fixtures/reference/ were written by ../shared/reference/make_ref.py
(the official fundamentalvision/BEVFormer code, unmodified, CPU, seeded random weights;
`python -m scripts.make_reference_fixture` rewrites them) at a small size: 32 dims, 4 heads,
an 8 x 8 BEV, 20 queries, 2 cameras, a ResNet-50 of base width 8. Every stage (encoder
without / with history, with motion, the full head, ResNet + FPN) and its intermediates
must agree within a multiple of the float64 floor that the dump records
(`bevjax.convert.parity`). The 2022 release (68e6af5, the published checkpoints) differs
only in the TSA shift (`legacy_shift`); its fixture shares 66b65f3's weights and inputs.
"""

from __future__ import annotations

import os

import numpy as np
import pytest

from bevjax.convert import import_state_dict, parity, reference_head

FIXTURES = os.path.join(os.path.dirname(__file__), "fixtures", "reference")
PINNED = os.path.join(FIXTURES, "66b65f3")
RELEASE_2022 = os.path.join(FIXTURES, "68e6af5")


@pytest.fixture(scope="module")
def pinned():
    return parity.load_dump(PINNED)


@pytest.fixture(scope="module")
def release_2022():
    return parity.load_dump(RELEASE_2022, "official_ref_subset.npz", base=PINNED)


@pytest.fixture(scope="module")
def pinned_rows(pinned):
    return parity.compare_dump(pinned)


def failures(rows):
    bad = [r for r in rows if not r.ok]
    return parity.format_rows(bad) if bad else ""


def test_import_is_one_to_one(pinned):
    config = parity.dump_config(pinned.meta)
    _, report = import_state_dict(pinned.state_dict, config)
    assert report.missing == [] and report.unused == []
    buffers = [k for k in pinned.state_dict if k.endswith("num_batches_tracked")]
    assert sorted(report.ignored) == sorted(buffers + ["pts_bbox_head.code_weights"])
    assert len(report.imported) == len(pinned.state_dict) - len(report.ignored)


def test_pinned_commit_matches_every_stage(pinned_rows):
    assert not failures(pinned_rows), failures(pinned_rows)
    # The comparison really covered every stage, output and layer-0 intermediate.
    names = {(r.stage, r.name) for r in pinned_rows}
    stages = [f"stage{i}" for i in ("1", "2", "3", "3b", "4", "5", "6", "7")]
    for stage in stages:
        assert (stage, "bev_embed") in names and (stage, "enc.L0.sca_out") in names
        assert (stage, "bev_mask") in names
    for stage in ("stage2", "stage3", "stage3b", "stage5", "stage6", "stage7"):
        assert (stage, "rotate_src_index") in names and (stage, "enc_in.shift") in names
        assert (stage, "enc.L2.out") in names  # every layer reads the same TSA value
    for stage in ("stage4", "stage5", "stage7"):
        for name in (
            "all_cls_scores",
            "all_bbox_preds",
            "dec_out.inter_states",
            "decode.yaw (devkit)",
        ):
            assert (stage, name) in names
    for name in ("img_feats0", "layer1", "layer4"):
        assert ("backbone", name) in names
    # Against the float64 run, bevjax's float32 is as close as the official float32 is.
    outputs = [r for r in pinned_rows if not np.isnan(r.diff_f64)]
    assert len(outputs) >= 15
    assert all(r.diff_f64 <= parity.FLOOR_MULTIPLE * r.floor for r in outputs)


def test_2022_release_matches_with_legacy_shift(release_2022):
    assert release_2022.meta["legacy_shift"] is True
    rows = parity.compare_dump(release_2022)
    assert not failures(rows), failures(rows)
    assert sum(r.name == "all_bbox_preds" for r in rows) == 3


def test_the_release_switch_is_needed(release_2022):
    """The 2022 release's outputs are reproduced only with its own shift rule: where the
    ego moves (stages 3, 3b, 5, 6, 7) the pinned commit's rule misses."""
    wrong = parity.dump_config(release_2022.meta)
    wrong.model.legacy_shift = False
    rows = parity.compare_dump(release_2022, config=wrong)
    missed = {r.stage for r in rows if not r.ok and r.name == "bev_embed"}
    assert missed == {"stage3", "stage3b", "stage5", "stage6", "stage7"}


ENCODER = "pts_bbox_head.transformer.encoder.layers."


@pytest.mark.parametrize(
    "key, index",
    [
        (ENCODER + "1.attentions.0.sampling_offsets.weight", (5, 7)),
        ("pts_bbox_head.reg_branches.5.4.bias", (6,)),  # the official sin(yaw), last layer
        ("img_backbone.layer3.0.conv2.weight", (1, 2, 1, 0)),
    ],
)
def test_a_perturbed_weight_fails(pinned, key, index):
    state_dict = dict(pinned.state_dict)
    weights = np.array(state_dict[key], copy=True)
    weights[index] += 1e-3
    state_dict[key] = weights
    config = parity.dump_config(pinned.meta)
    variables, _ = import_state_dict(state_dict, config)
    rows = parity.compare_dump(pinned, variables=variables)
    assert not all(r.ok for r in rows), f"perturbing {key}{index} went unnoticed"


def test_reference_head_rejects_a_bevjax_config_and_bad_prev_bev(pinned):
    from bevjax.config import get_config

    variables, _ = import_state_dict(pinned.state_dict, parity.dump_config(pinned.meta))
    feats = [pinned.get("inputs.mlvl_feats0")]
    l2i = pinned.get("inputs.lidar2img")[None]
    can_bus = pinned.get("stage1.in.can_bus")[None]
    with pytest.raises(ValueError, match="reference config"):
        reference_head(variables, get_config("tiny"), feats, l2i, (480, 800), can_bus)
    with pytest.raises(ValueError, match="prev_bev must be"):
        reference_head(
            variables,
            parity.dump_config(pinned.meta),
            feats,
            l2i,
            (480, 800),
            can_bus,
            prev_bev=np.zeros((1, 63, 32), np.float32),
        )
