"""Paper-table configs (each row changes exactly what the paper's row says) and the sweep
runner (rows resume / are read back, partial tables say so)."""

import json
import os

import pytest

from bevjax import config as config_lib
from bevjax import constants, model
from experiments import sweep

TABLES = "experiments/configs"


def flat(config):
    out = {}

    def walk(node, prefix):
        for key, value in node.items():
            if hasattr(value, "items"):
                walk(value, f"{prefix}{key}.")
            else:
                out[f"{prefix}{key}"] = value

    walk(config, "")
    return out


def row_changes(table, row, options=()):
    base = flat(config_lib.table_base_config(list(options)))
    config = flat(table.get_config(",".join([row, *options])))
    assert set(config) == set(base)
    return {k: v for k, v in config.items() if v != base[k]}


def test_ablation_rows_change_one_design_each():
    table = sweep.load_table(f"{TABLES}/table_ablation.py")
    assert row_changes(table, "1") == {"model.align_history": False}
    assert row_changes(table, "2") == {"data.clip_window": 3}  # base clips: 4 frames
    assert row_changes(table, "3") == {"model.offsets_from": "query"}
    assert row_changes(table, "4") == {}
    # The same rows on the synthetic world (nano: clips of 2 frames, window 1 already).
    assert row_changes(table, "1", ["synthetic"]) == {"model.align_history": False}
    assert row_changes(table, "2", ["synthetic"]) == {}


def test_frame_rows_and_encoder_rows():
    frames = sweep.load_table(f"{TABLES}/table_frames.py")
    assert row_changes(frames, "4") == {}  # the default: 3 history frames from 4
    assert row_changes(frames, "2") == {"train.clip_length": 2, "data.clip_window": 2}
    assert row_changes(frames, "1") == {
        "train.clip_length": 1,
        "data.clip_window": 1,
        "model.temporal": False,
    }
    encoders = sweep.load_table(f"{TABLES}/table_encoders.py")
    static = row_changes(encoders, "local")
    assert static == row_changes(frames, "1")
    assert row_changes(encoders, "points") == {**static, "model.sca": "points"}
    assert row_changes(encoders, "global") == {
        **static,
        "model.sca": "global",
        "model.dtype": "bfloat16",
        "model.backbone_out_indices": (3,),
        "model.fpn_levels": 1,
        "model.bev_hw": (100, 100),
    }
    single_scale = {"model.backbone_out_indices": (3,), "model.fpn_levels": 1}
    assert row_changes(encoders, "vpn") == {
        **static,
        **single_scale,
        "model.encoder": "vpn",
        "model.bev_hw": (50, 50),  # the paper's VPN* grid (appendix)
    }
    assert row_changes(encoders, "lss") == {
        **static,
        **single_scale,
        "model.encoder": "lss",
        "model.lss_extra_convs": 2,  # Lift-Splat*: +2 convs in the camera encoder
    }
    static_synthetic = row_changes(frames, "1", ["synthetic"])
    assert row_changes(encoders, "vpn", ["synthetic"]) == {
        **static_synthetic,
        "model.encoder": "vpn",
    }
    with pytest.raises(ValueError, match="unknown row"):
        encoders.get_config("deformable")
    with pytest.raises(ValueError, match="unknown option 'fast'"):
        encoders.get_config("local,fast")


def test_segmentation_table_rows_change_encoder_and_heads():
    """Table 4: METHOD_TASK rows, the method as Table 5's rows (or BEVFormer-S / the
    default), the task the heads and losses; every row on every world validates."""
    table = sweep.load_table(f"{TABLES}/table_seg.py")
    encoders = sweep.load_table(f"{TABLES}/table_encoders.py")
    frames = sweep.load_table(f"{TABLES}/table_frames.py")
    assert len(table.ROWS) == 12 and set(table.PAPER) == set(table.ROWS)
    assert table.PAPER["bevformer_joint"] == pytest.approx(
        {
            "NDS": 0.520,
            "mAP": 0.412,
            "IoU_car": 0.468,
            "IoU_vehicles": 0.467,
            "IoU_road": 0.775,
            "IoU_lane": 0.239,
        }
    )
    seg_only = {
        "model.seg_head": True,
        "train.loss.cls_weight": 0.0,
        "train.loss.box_weight": 0.0,
        "train.loss.heatmap_weight": 0.0,
        "train.loss.heatmap_velocity_weight": 0.0,
    }
    tasks = {"det": {}, "joint": {"model.seg_head": True}, "seg": seg_only}  # base: no seg
    methods = {
        "bevformer": {},
        "static": row_changes(frames, "1"),
        "vpn": row_changes(encoders, "vpn"),
        "lss": row_changes(encoders, "lss"),
    }
    for method, method_changes in methods.items():
        for task, task_changes in tasks.items():
            row = f"{method}_{task}"
            assert row_changes(table, row) == {**method_changes, **task_changes}, row
    # nano on the synthetic world already has the segmentation head.
    assert row_changes(table, "lss_det", ["synthetic"]) == {
        **row_changes(encoders, "lss", ["synthetic"]),
        "model.seg_head": False,
    }
    assert row_changes(table, "bevformer_joint", ["synthetic"]) == {}
    for options in ([], ["synthetic"], ["smoke"], ["tiny"]):
        for row in table.ROWS:
            config = table.get_config(",".join([row, *options]))
            config_lib.validate(config)
            assert model.build_model(config).encoder == config.model.encoder
    for row in encoders.ROWS:
        config_lib.validate(encoders.get_config(row))


def test_overrides_are_typed_and_checked():
    config = sweep.row_config(
        sweep.load_table(f"{TABLES}/table_frames.py"),
        "3",
        ["tiny"],
        config_lib.parse_overrides(
            ["train.steps=12", "data.root=/data/nuscenes", "model.bev_hw=[4,4]"]
        ),
    )
    assert config.train.steps == 12 and config.data.root == "/data/nuscenes"
    assert config.model.bev_hw == (4, 4) and config.model.preset == "tiny"
    with pytest.raises(KeyError, match="trian"):
        config_lib.apply_overrides(config, {"trian.steps": 1})
    with pytest.raises(ValueError, match="KEY=VALUE"):
        config_lib.parse_overrides(["train.steps"])


def test_interrupted_sweep_marks_pending_rows_and_resumes(tmp_path):
    table = sweep.load_table(f"{TABLES}/table_ablation.py")
    workdir = str(tmp_path)
    calls = []

    def fake_train(crash_row):
        def train(config, rundir):
            calls.append(os.path.basename(rundir))
            if os.path.basename(rundir) == crash_row:
                raise RuntimeError("killed")
            # What experiments.train leaves behind: the final evaluation file.
            metrics = {k: 0.1 * len(calls) for k in constants.METRIC_KEYS}
            os.makedirs(rundir, exist_ok=True)
            with open(os.path.join(rundir, f"eval_{config.train.steps}.json"), "w") as f:
                json.dump(metrics, f)
            return {"eval": metrics}

        return train

    with pytest.raises(RuntimeError):
        sweep.run_sweep(table, workdir, ["1", "3"], ["smoke"], train_fn=fake_train("3"))
    text = open(os.path.join(workdir, "table.md")).read()
    assert "(1 of 2 rows done)" in text and "| 3 | pending | 0.513 |" in text
    assert "| 1 | 0.100 | 0.510 | 0.100 | 0.410 |" in text  # ours, paper (NDS, mAP)
    calls.clear()
    results = sweep.run_sweep(table, workdir, ["1", "3"], ["smoke"], train_fn=fake_train(None))
    assert calls == ["3"]  # row 1 is read back from its evaluation file, not retrained
    assert results["1"]["NDS"] == pytest.approx(0.1) and results["3"]["NDS"] == pytest.approx(0.1)
    text = open(os.path.join(workdir, "table.md")).read()
    assert "(2 of 2 rows done)" in text and "pending" not in text
    assert json.load(open(os.path.join(workdir, "table.json")))["rows"] == ["1", "3"]


def test_one_real_row_on_the_smoke_world(tmp_path):
    """The sweep drives experiments.train for real: a 2-step smoke row of Table 6b."""
    table = sweep.load_table(f"{TABLES}/table_ablation.py")
    overrides = {"train.steps": 2, "data.root": str(tmp_path / "data")}
    results = sweep.run_sweep(table, str(tmp_path / "runs"), ["1"], ["smoke"], overrides)
    assert 0.0 <= results["1"]["NDS"] <= 1.0
    assert os.path.isfile(tmp_path / "runs" / "1" / "eval_2.json")
