"""The configuration: one mapping from config keys to module fields, validation up front
with errors that name the fields, old configs completed from the defaults, and the one
parser of config-file arguments."""

import json

import ml_collections
import pytest

from bevjax import config as config_lib
from bevjax import model
from bevjax.nn import attention, encoder, heads, module_fields


@pytest.mark.parametrize("preset", config_lib.PRESETS)
def test_every_model_field_is_a_config_key(preset):
    """build_model takes each BEVFormer field from the config key of the same name: a
    field the config lacks would silently keep its class default."""
    keys = set(config_lib.get_config(preset).model)
    assert set(module_fields(model.BEVFormer)) <= keys


def test_children_take_their_fields_from_the_parent_by_name():
    """The encoder, the heads and the encoder layer find every field they have in their
    parent (nothing is left to a class default by a misspelt name)."""
    parent_fields = set(module_fields(model.BEVFormer))
    for child in (encoder.BEVEncoder, heads.DetectionHead, heads.BEVSegmentationHead):
        assert set(module_fields(child)) <= parent_fields, child.__name__
    assert {"heatmap_velocity", "num_classes"} <= set(module_fields(heads.BEVHeatmapHead))
    assert set(module_fields(encoder.EncoderLayer)) <= set(module_fields(encoder.BEVEncoder))


def test_built_model_carries_the_config_values():
    config = config_lib.get_config("tiny")
    config.model.sca, config.model.num_encoder_layers = "points", 5
    config.model.bev_hw = [40, 30]  # a list, as from a JSON-stored config
    module = model.build_model(config)
    assert module.sca == "points" and module.num_encoder_layers == 5
    assert module.bev_hw == (40, 30)  # frozen to a tuple: hashable module fields
    assert module.backbone == "resnet50" and module.fpn_levels == 1


def test_modules_take_keyword_fields_only():
    with pytest.raises(TypeError):
        attention.FeedForward(16, 32, 0.0)  # positional fields are refused


@pytest.mark.parametrize(
    "change, message",
    [
        ({"model.embed_dims": 30}, "divisible by num_heads"),
        ({"model.sca": "nearest"}, r"model\.sca must be one of"),
        ({"model.dtype": "float16"}, r"model\.dtype must be one of"),
        ({"model.history_alignment": "reference"}, "can_bus_mode='reference' too"),
        ({"data.image_hw": (480, 640)}, r"data\.image_hw=\(480, 640\)"),
        ({"data.resize_hw": (400, 800)}, r"image_valid_hw=\(450, 800\)"),
        ({"train.clip_length": 0}, r"clip_length must be a positive integer, got 0"),
        ({"model.num_heads": 0}, r"num_heads must be a positive integer"),
        ({"model.image_hw": None}, r"model\.image_hw must be an \(H, W\) pair, got None"),
        ({"model.query_init": "anchors"}, r"model\.query_init must be one of"),
        ({"model.query_init": "heatmap"}, "heatmap_head=True"),
        ({"model.velocity_from_history": True}, "heatmap_head and heatmap_velocity"),
        ({"model.velocity_detached": True}, "velocity_from_history=True"),
        ({"model.velocity_correlation": True}, "velocity_from_history=True"),
        ({"model.velocity_from_displacement": True}, "velocity_correlation=True"),
        ({"model.velocity_history_only": True}, "velocity_correlation=True"),
        ({"model.motion_match_source": "flow"}, r"model\.motion_match_source must be one of"),
        ({"model.motion_match_source": "heatmap"}, "velocity_correlation=True"),
        ({"model.velocity_line_match": True}, "velocity_from_history=True"),
        ({"train.loss.heatmap_velocity_radius": -1}, "integer >= 0, got -1"),
        ({"train.loss.motion_match_weight": -0.5}, "number >= 0, got -0.5"),
        ({"train.loss.motion_match_weight": 1.0}, "velocity_correlation=True"),
        ({"model.heatmap_box": True}, "branch of the heatmap head"),
        ({"model.heading_from_motion_mps": -1.0}, r"heading_from_motion_mps must be a speed"),
        ({"model.heading_from_motion_mps": float("nan")}, r"speed >= 0 .*got nan"),
        ({"model.velocity_line_gate_mps": -0.5}, r"velocity_line_gate_mps must be a speed"),
        ({"model.velocity_line_gate_mps": 0.5}, "velocity_line_match=True"),
    ],
)
def test_validate_names_the_fields(change, message):
    config = config_lib.get_config("tiny")
    config_lib.apply_overrides(config, change)
    with pytest.raises(ValueError, match=message):
        config_lib.validate(config)


def test_presets_validate():
    for preset in config_lib.PRESETS:
        config_lib.validate(config_lib.get_config(preset))
    for preset in config_lib.SYNTHETIC_PRESETS:
        config_lib.validate(config_lib.synthetic_config(preset))
    config_lib.validate(config_lib.nuscenes_config("base", ["reference", "legacy_shift"]))


def test_complete_fills_what_an_older_config_lacks():
    stored = json.loads(config_lib.get_config("tiny").to_json())
    del stored["model"]["legacy_shift"], stored["data"]["clip_sampling"], stored["eval"]
    stored["model"]["embed_dims"] = 128  # what the old config says is kept
    config = config_lib.complete(ml_collections.ConfigDict(stored))
    assert config.model.legacy_shift is False and config.data.clip_sampling == "bevjax"
    assert config.model.embed_dims == 128
    assert config.eval.segmentation_threshold == 0.5


def test_parse_arg():
    parse = config_lib.parse_arg
    assert parse("nano,steps=5", ("nano",), what="f.py", keyed=("steps",)) == (
        "nano",
        set(),
        {"steps": "5"},
    )
    assert parse("base,mini", ("base",), what="f.py", options=("mini",))[1] == {"mini"}
    with pytest.raises(ValueError, match=r"f\.py: unknown preset 'large'"):
        parse("large", ("base",), what="f.py")
    with pytest.raises(ValueError, match="unknown option 'steps=5'"):
        parse("base,steps=5", ("base",), what="f.py", options=("mini",))


def test_config_files_build_through_the_library():
    """The experiment config files are thin: the same configs as the library's builders."""
    from experiments.configs import bevformer, synthetic

    assert synthetic.get_config("smoke,steps=3,root=/tmp/x").to_json() == (
        config_lib.synthetic_config("smoke", steps=3, root="/tmp/x").to_json()
    )
    assert bevformer.get_config("base,static,mini").to_json() == (
        config_lib.nuscenes_config("base", ["static", "mini"]).to_json()
    )
    with pytest.raises(ValueError, match="legacy_shift is an option of reference"):
        bevformer.get_config("base,legacy_shift")
