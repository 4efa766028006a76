"""scripts/convert_to_mcap.py and bevjax.data.to_mcap: a nuScenes-table dataset (the
synthetic world's export) and a Waymo v2 fixture converted to MCAP read back by
`McapSource` as the same frames as their own readers give; bad input and interrupted
writes leave no file that looks complete."""

import json
import os
import shutil
import subprocess
import sys

import numpy as np
import pytest
from test_data_formats import _assert_same_frames
from test_data_waymo import write_context

from bevjax.data import DataFormatError, splits, synthetic, to_mcap
from bevjax.data import waymo as W
from bevjax.data.mcap_io import KeyframeMcapWriter, McapSource
from bevjax.data.nuscenes import NuScenesSource

REPO = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
VERSION = synthetic.SYNTHETIC_VERSION
DISTORTED = {0: -0.2, 3: 0.1}  # Waymo camera index -> k1 of the fixture's second context


@pytest.fixture(scope="module")
def nuscenes_mcap(small_synthetic_dataset, tmp_path_factory):
    out = str(tmp_path_factory.mktemp("nuscenes_mcap"))
    paths = to_mcap.convert_nuscenes(small_synthetic_dataset, VERSION, out)
    return out, paths


@pytest.mark.parametrize("bev_frame", ["ego", "lidar"])
def test_nuscenes_tables_to_mcap_give_the_same_frames(
    small_synthetic_dataset, nuscenes_mcap, bev_frame
):
    out, paths = nuscenes_mcap
    assert [os.path.basename(p) for p in paths] == ["scene-0000.mcap", "scene-0001.mcap"]
    assert sorted(os.listdir(out)) == ["scene-0000.mcap", "scene-0001.mcap", "splits.json"]
    nus = NuScenesSource(small_synthetic_dataset, VERSION, bev_frame=bev_frame)
    mc = McapSource(out, bev_frame=bev_frame)
    assert len(nus) == len(mc) == 6 and mc.cameras == nus.cameras
    for i in range(len(nus)):
        a, b = nus[i], mc[i]
        _assert_same_frames(a, b, f"{bev_frame} frame {i}")  # images bit-identical
        # The same instances (numbered differently: table index vs order in the file).
        pairs = set(zip(a["gt_instance"].tolist(), b["gt_instance"].tolist(), strict=True))
        assert len({p for p, _ in pairs}) == len({q for _, q in pairs}) == len(pairs)


def test_nuscenes_conversion_copies_the_jpeg_bytes_and_records_the_split(
    small_synthetic_dataset, nuscenes_mcap
):
    from mcap.reader import make_reader
    from mcap_protobuf.decoder import DecoderFactory

    out, paths = nuscenes_mcap
    nus = NuScenesSource(small_synthetic_dataset, VERSION)
    with open(paths[0], "rb") as f:
        reader = make_reader(f, decoder_factories=[DecoderFactory()])
        first = next(reader.iter_decoded_messages(topics=["/CAM_BACK/image_rect_compressed"]))
    with open(nus._frames[0]["image_paths"][3], "rb") as f:  # CAM_BACK of the first sample
        assert first.decoded_message.data == f.read()
    names = ["scene-0000", "scene-0001"]
    for split in ("train", "val"):
        expected = splits.split_scene_names(small_synthetic_dataset, VERSION, split, names)
        assert splits.split_scene_names(out, "mcap", split, names) == expected
    assert json.load(open(os.path.join(out, "splits.json")))["mcap"]["val"] == ["scene-0001"]


@pytest.fixture(scope="module")
def waymo_mcap(tmp_path_factory):
    root = str(tmp_path_factory.mktemp("waymo_v2"))
    write_context(root, "training", "ctx_a", visibility="projected")
    write_context(root, "training", "ctx_b", visibility="none", distortion=DISTORTED.items())
    out = str(tmp_path_factory.mktemp("waymo_mcap"))
    paths = to_mcap.convert_waymo(root, "train", out)
    return root, out, paths


def test_waymo_contexts_to_mcap_give_the_same_frames(waymo_mcap):
    root, out, paths = waymo_mcap
    assert [os.path.basename(p) for p in paths] == ["ctx_a.mcap", "ctx_b.mcap"]
    way = W.WaymoSource(root, "train", classes="all", visible_only=False)
    raw = W.WaymoSource(root, "train", classes="all", visible_only=False, undistort=False)
    mc = McapSource(out)  # the cameras come from the files' metadata
    assert mc.cameras == tuple(f"CAM_{c}" for c in W.WAYMO_CAMERAS)
    assert len(way) == len(mc) == 6
    plain = [c for c in range(5) if c not in DISTORTED]
    for i in range(len(way)):
        a, b = way[i], mc[i]
        assert b["images"].shape == (5, 64, 96, 3)  # side cameras padded, as WaymoSource
        _assert_same_frames(
            {**a, "images": a["images"][plain]}, {**b, "images": b["images"][plain]}, f"{i}"
        )
        np.testing.assert_array_equal(a["gt_instance"] > -1, b["gt_instance"] > -1)
        if a["scene_id"] == 1:  # distorted cameras: rectified by McapSource, not cv2's map
            for c in DISTORTED:
                diff = a["images"][c].astype(np.float64) - b["images"][c]
                psnr = 10 * np.log10(255.0**2 / max(np.mean(diff**2), 1e-12))
                assert psnr > 40, (i, c, psnr)
                assert np.any(raw[i]["images"][c] != b["images"][c])  # it was rectified
    # The walker's measured speed (vehicle frame) survives, not a centre difference.
    walker = np.flatnonzero(way.annotations(1)["gt_labels"] == 8)
    np.testing.assert_allclose(mc[1]["gt_boxes"][walker, 7:9], [[1.0, 0.0]], atol=1e-5)
    names = ["ctx_a", "ctx_b"]
    assert splits.split_scene_names(out, "mcap", "train", names) == names


def test_missing_image_is_an_error_naming_it_and_writes_nothing(small_synthetic_dataset, tmp_path):
    root = str(tmp_path / "copy")
    shutil.copytree(small_synthetic_dataset, root, ignore=shutil.ignore_patterns("mcap"))
    nus = NuScenesSource(root, VERSION)
    missing = nus._frames[4]["image_paths"][2]  # scene-0001, the second scene
    os.remove(missing)
    out = str(tmp_path / "out")
    with pytest.raises(DataFormatError, match="missing image file") as err:
        to_mcap.convert_nuscenes(root, VERSION, out)
    assert missing in str(err.value) and "\n" not in str(err.value)
    assert not os.path.exists(out) or os.listdir(out) == []


def test_an_interrupted_conversion_leaves_no_mcap(small_synthetic_dataset, tmp_path, monkeypatch):
    calls = []
    original = KeyframeMcapWriter.write_keyframe

    def interrupted(self, *args, **kwargs):
        calls.append(1)
        if len(calls) == 5:  # the second keyframe of the second scene
            raise KeyboardInterrupt
        return original(self, *args, **kwargs)

    monkeypatch.setattr(KeyframeMcapWriter, "write_keyframe", interrupted)
    out = str(tmp_path / "out")
    with pytest.raises(KeyboardInterrupt):
        to_mcap.convert_nuscenes(small_synthetic_dataset, VERSION, out)
    assert os.listdir(out) == ["scene-0000.mcap"]  # the complete one; no scene-0001.mcap.tmp
    assert len(McapSource(out)) == 3


def test_script_converts_a_split(small_synthetic_dataset, tmp_path):
    out = str(tmp_path / "out")
    result = subprocess.run(
        [sys.executable, "-m", "scripts.convert_to_mcap", "--source=nuscenes",
         f"--root={small_synthetic_dataset}", f"--version={VERSION}", "--split=val",
         f"--out={out}"],
        cwd=REPO, capture_output=True, text=True, timeout=120,
    )  # fmt: skip
    assert result.returncode == 0, result.stderr[-2000:]
    assert "1 MCAP files" in result.stdout
    assert sorted(os.listdir(out)) == ["scene-0001.mcap", "splits.json"]


def test_waymo_subset_of_contexts_and_visible_boxes(waymo_mcap, tmp_path):
    root = waymo_mcap[0]
    out = str(tmp_path / "out")
    paths = to_mcap.convert_waymo(root, "training", out, contexts=["ctx_a"], visible_only=True)
    assert [os.path.basename(p) for p in paths] == ["ctx_a.mcap"]
    way = W.WaymoSource(root, "train", classes="all", contexts=["ctx_a"], undistort=False)
    mc = McapSource(out)
    assert len(mc) == len(way) == 3
    for i in range(3):  # car_behind (no camera) and the sign are not written
        assert mc[i]["gt_labels"].tolist() == way.annotations(i)["gt_labels"].tolist() == [0, 0, 8]
    with pytest.raises(DataFormatError, match="ctx_zzz"):
        to_mcap.convert_waymo(root, "train", str(tmp_path / "none"), contexts=["ctx_a", "ctx_zzz"])


def test_a_malformed_velocity_is_an_error_naming_the_annotation():
    from foxglove_schemas_protobuf.KeyValuePair_pb2 import KeyValuePair
    from foxglove_schemas_protobuf.SceneEntity_pb2 import SceneEntity

    from bevjax.data import mcap_io

    entity = SceneEntity(
        id="inst-7",
        metadata=[
            KeyValuePair(key="category", value="vehicle.car"),
            KeyValuePair(key="velocity", value="1.0,2.0"),
        ],
    )
    with pytest.raises(ValueError, match="'inst-7' has velocity '1.0,2.0', expected three"):
        mcap_io._entity_boxes(entity)
    entity.metadata[1].value = "1.5,nan,0"
    entity.cubes.add().pose.orientation.w = 1.0
    (box,) = mcap_io._entity_boxes(entity)
    np.testing.assert_array_equal(box["velocity"], [1.5, np.nan, 0.0])
