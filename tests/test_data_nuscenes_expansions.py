"""nuScenes expansions (issue 13): the map (v1.3) as gt_seg masks and the CAN-bus 'pose'
messages as can_bus[7:16], on hand-made files in the devkit's on-disk layout."""

import json
import math
import os
import re
import shutil
import warnings

import numpy as np
import pytest

from bevjax import config as config_lib
from bevjax import poses
from bevjax.convert.reference import reference_config
from bevjax.data import make_source, nuscenes, nuscenes_map, synthetic
from bevjax.data.common import DataFormatError
from bevjax.data.nuscenes import NuScenesSource
from bevjax.eval import segmentation

VERSION = synthetic.SYNTHETIC_VERSION
LOCATION = "synthetic-city"  # what the synthetic tables' log.location says


# ------------------------------------------------------------------ map files
def _map_json(drivable=(), dividers=(), crossings=(), version="1.3") -> dict:
    """A map expansion object: drivable polygons / crossings as (exterior, holes) of
    global (x, y) vertex lists, dividers as vertex lists (half road, half lane)."""
    out = {"canvas_edge": [100.0, 100.0], "node": [], "line": [], "polygon": []}
    out.update(drivable_area=[], road_divider=[], lane_divider=[], ped_crossing=[])
    if version is not None:
        out["version"] = version

    def nodes(points):
        tokens = []
        for x, y in points:
            tokens.append(f"n{len(out['node'])}")
            out["node"].append({"token": tokens[-1], "x": float(x), "y": float(y)})
        return tokens

    def polygon(exterior, holes):
        token = f"p{len(out['polygon'])}"
        out["polygon"].append(
            {
                "token": token,
                "exterior_node_tokens": nodes(exterior),
                "holes": [{"node_tokens": nodes(h)} for h in holes],
            }
        )
        return token

    for k, (exterior, holes) in enumerate(drivable):
        out["drivable_area"].append(
            {"token": f"d{k}", "polygon_tokens": [polygon(exterior, holes)]}
        )
    for k, line in enumerate(dividers):
        token = f"l{len(out['line'])}"
        out["line"].append({"token": token, "node_tokens": nodes(line)})
        layer = "road_divider" if k % 2 == 0 else "lane_divider"
        out[layer].append({"token": f"{layer}{k}", "line_token": token})
    for k, (exterior, holes) in enumerate(crossings):
        out["ped_crossing"].append({"token": f"c{k}", "polygon_token": polygon(exterior, holes)})
    return out


def _write_map(map_root: str, data: dict, location: str = LOCATION) -> str:
    path = nuscenes_map.map_expansion_path(map_root, location)
    os.makedirs(os.path.dirname(path), exist_ok=True)
    with open(path, "w") as f:
        json.dump(data, f)
    return path


def _square(lo: float, hi: float) -> list:
    return [(lo, lo), (hi, lo), (hi, hi), (lo, hi)]


# A 12 x 12 grid of 1 m cells over [-6, 6] m: cell (row, col) has its centre at
# x = col - 5.5, y = row - 5.5, i.e. pixel (col, row) = (x + 5.5, y + 5.5).
GRID_HW = (12, 12)
GRID_RANGE = (-6.0, -6.0, -5.0, 6.0, 6.0, 3.0)
IDENTITY = np.eye(4)


def test_square_with_a_hole(tmp_path):
    """Exterior x, y in [-3.9, 3.9] m (pixels 1.6 .. 9.4: cells 2..9 have their centre
    inside), hole in [-1.9, 0.9] m (pixels 3.6 .. 6.4: cells 4..6): a ring of ones."""
    path = _write_map(
        str(tmp_path), _map_json(drivable=[(_square(-3.9, 3.9), [_square(-1.9, 0.9)])])
    )
    expansion = nuscenes_map.load_map_expansion(str(tmp_path), LOCATION)
    assert expansion.path == path
    road = nuscenes_map.map_masks(expansion, IDENTITY, GRID_HW, GRID_RANGE)[0]
    expected = np.zeros(GRID_HW, np.uint8)
    expected[2:10, 2:10] = 1
    expected[4:7, 4:7] = 0
    np.testing.assert_array_equal(road, expected)
    # Another drivable polygon that covers the hole fills it: holes are per polygon.
    both = _map_json(
        drivable=[(_square(-3.9, 3.9), [_square(-1.9, 0.9)]), (_square(-1.9, 0.9), [])]
    )
    _write_map(str(tmp_path), both)
    road = nuscenes_map.map_masks(
        nuscenes_map.load_map_expansion(str(tmp_path), LOCATION), IDENTITY, GRID_HW, GRID_RANGE
    )[0]
    expected[4:7, 4:7] = 1
    np.testing.assert_array_equal(road, expected)


def test_diagonal_divider_lines(tmp_path):
    """A road divider from cell (1, 1) to cell (10, 10) and a lane divider on the other
    diagonal, thickness 2: opencv fills every cell the 2-cell band touches, so along the
    diagonals the cells 0 and 1 off (|row - col|, or |row + col - 11|) are set, those 3+
    off never (an axis-aligned line is 3 cells across)."""
    a = [(1 - 5.5, 1 - 5.5), (10 - 5.5, 10 - 5.5)]
    b = [(10 - 5.5, 1 - 5.5), (1 - 5.5, 10 - 5.5)]  # (col 10, row 1) -> (col 1, row 10)
    _write_map(str(tmp_path), _map_json(dividers=[a, b]))
    masks = nuscenes_map.map_masks(
        nuscenes_map.load_map_expansion(str(tmp_path), LOCATION), IDENTITY, GRID_HW, GRID_RANGE
    )
    lane = masks[1]
    assert not masks[0].any() and not masks[2].any()
    rows, cols = np.indices(GRID_HW)
    off = np.minimum(np.abs(rows - cols), np.abs(rows + cols - 11))
    inside = (rows >= 1) & (rows <= 10) & (cols >= 1) & (cols <= 10)
    assert lane[inside & (off <= 1)].all()
    assert not lane[off >= 3].any()
    assert (lane == lane.T).all()  # the two diagonals are mirror images
    single = _map_json(dividers=[[(-4.5, 0.0), (4.5, 0.0)]])  # row 5.5: rows 5, 6, 7?
    _write_map(str(tmp_path), single)
    lane = nuscenes_map.map_masks(
        nuscenes_map.load_map_expansion(str(tmp_path), LOCATION), IDENTITY, GRID_HW, GRID_RANGE
    )[1]
    np.testing.assert_array_equal(lane[:, 6], [0, 0, 0, 0, 0, 1, 1, 1, 0, 0, 0, 0])


def test_rotated_ego_pose_puts_a_crossing_at_the_hand_computed_cell(tmp_path):
    """BEV frame at global (100, 200), turned 90 deg (its x axis is global +y). A crossing
    0.3 m wide around global (120, 210): local = R^T (20, 10) = (10, -20) m. On the 50 x 50 grid of
    2.048 m over [-51.2, 51.2]: col = (10 + 51.2) / 2.048 - 0.5 = 29.38 -> 29,
    row = (-20 + 51.2) / 2.048 - 0.5 = 14.73 -> 15."""
    cx, cy = 120.0, 210.0
    crossing = [
        (cx - 0.15, cy - 0.15),
        (cx + 0.15, cy - 0.15),
        (cx + 0.15, cy + 0.15),
        (cx - 0.15, cy + 0.15),
    ]
    _write_map(str(tmp_path), _map_json(crossings=[(crossing, [])]))
    bev2global = poses.make_transform(
        poses.quat_to_matrix(poses.yaw_to_quat(np.float64(0.5 * math.pi))),
        np.array([100.0, 200.0, 0.0]),
    )
    masks = nuscenes_map.map_masks(
        nuscenes_map.load_map_expansion(str(tmp_path), LOCATION),
        bev2global,
        (50, 50),
        (-51.2, -51.2, -5.0, 51.2, 51.2, 3.0),
    )
    assert list(zip(*np.nonzero(masks[2]), strict=True)) == [(15, 29)]


def test_map_version_below_1_3_and_missing_file_are_errors(tmp_path):
    path = _write_map(str(tmp_path), _map_json(version="1.2"))
    with pytest.raises(
        DataFormatError, match=rf"{path}: map version 1.2 is outdated, expected >= 1.3"
    ):
        nuscenes_map.load_map_expansion(str(tmp_path), LOCATION)
    _write_map(str(tmp_path), _map_json(version=None))  # no version: the devkit's 1.0
    with pytest.raises(DataFormatError, match="map version 1.0 is outdated"):
        nuscenes_map.load_map_expansion(str(tmp_path), LOCATION)
    _write_map(str(tmp_path), _map_json(version="1.10"))  # numbers, not strings, compare
    nuscenes_map.load_map_expansion(str(tmp_path), LOCATION)
    missing = nuscenes_map.map_expansion_path(str(tmp_path), "boston-seaport")
    with pytest.raises(
        DataFormatError, match=rf"missing .*{missing} for location 'boston-seaport'"
    ):
        nuscenes_map.load_map_expansion(str(tmp_path), "boston-seaport")
    data = _map_json(drivable=[(_square(0, 1), [])])
    data["polygon"][0]["exterior_node_tokens"][1] = "nope"
    _write_map(str(tmp_path), data)
    with pytest.raises(DataFormatError, match="no node with token 'nope'"):
        nuscenes_map.load_map_expansion(str(tmp_path), LOCATION)


# ------------------------------------------------------------------ the reader
@pytest.fixture
def nus_root(small_synthetic_dataset, tmp_path) -> str:
    """A root with the synthetic tables (copied, to edit) and its images (linked)."""
    root = str(tmp_path / "nus")
    shutil.copytree(os.path.join(small_synthetic_dataset, VERSION), os.path.join(root, VERSION))
    os.symlink(os.path.join(small_synthetic_dataset, "samples"), os.path.join(root, "samples"))
    return root


def test_source_gt_seg_matches_the_synthetic_world(nus_root, small_synthetic_dataset):
    """nuScenes frames' car / vehicles masks from the tables' vehicle.* boxes equal the
    synthetic world's own masks (one rasteriser) where every box is annotated (< 50 m);
    the map channels come from the map file, under map_root."""
    map_root = os.path.join(nus_root, "elsewhere")
    _write_map(map_root, _map_json(crossings=[(_square(-1e4, 1e4), [])]))  # covers all
    hw = (64, 64)
    source = NuScenesSource(nus_root, VERSION, bev_frame="ego", seg_hw=hw, map_root=map_root)
    lookup = synthetic.SegmentationLookup(small_synthetic_dataset)
    x = -51.2 + (np.arange(hw[1]) + 0.5) * 102.4 / hw[1]  # cell centres (x = y here)
    near = np.hypot(x[None, :], x[:, None]) < 50.0
    for i in (0, len(source) - 1):
        frame = source[i]
        seg = frame["gt_seg"]
        assert seg.shape == (5, *hw) and seg.dtype == np.uint8
        world = lookup(frame, hw)
        assert seg[1].any() and seg[0].any()
        np.testing.assert_array_equal(seg[:2, near], world[:2, near])
        assert seg[4].all() and not seg[2].any() and not seg[3].any()
    # The LSS setting rasterises in the ego frame, whatever the BEV frame of the source.
    lidar = NuScenesSource(nus_root, VERSION, bev_frame="lidar", seg_hw=hw, map_root=map_root)
    lss = (nuscenes_map.LSS_BEV_HW, nuscenes_map.LSS_PC_RANGE)
    ego_lss = source.seg_masks_on_grid(1, *lss, frame="ego")
    assert ego_lss.shape == (5, 200, 200) and ego_lss[1].any()
    np.testing.assert_array_equal(ego_lss, source.seg_masks_on_grid(1, *lss))  # ego = BEV
    np.testing.assert_array_equal(lidar.seg_masks_on_grid(1, *lss, frame="ego"), ego_lss)
    assert not np.array_equal(lidar.seg_masks_on_grid(1, *lss), ego_lss)
    with pytest.raises(DataFormatError, match="missing nuScenes map expansion .* 'synthetic-city'"):
        NuScenesSource(nus_root, VERSION, seg_hw=hw)  # map_root defaults to root: none there


def test_make_source_wires_the_expansions(nus_root, fresh_warning):
    config = config_lib.get_config("nano")
    config.data.source, config.data.root, config.data.version = "nuscenes", nus_root, VERSION
    config.model.seg_head = True
    _write_map(nus_root, _map_json(drivable=[(_square(-1e4, 1e4), [])]))
    with pytest.warns(RuntimeWarning, match=re.escape(os.path.join(nus_root, "can_bus"))):
        frame = make_source(config, None)[0]  # the default <root>/can_bus: no files there
    assert frame["gt_seg"].shape == (5, *config.model.bev_hw) and frame["gt_seg"][2].all()
    assert config.data.can_bus_reference_pick is False
    assert reference_config("tiny").data.can_bus_reference_pick is True


# ------------------------------------------------------------------ CAN bus
def _pose_message(utime: int, k: float) -> dict:
    """A 'pose' message whose values encode k (keys in the real files' order)."""
    return {
        "accel": [k, 0.0, 0.0],
        "orientation": [1.0, 0.0, 0.0, 0.0],
        "pos": [0.0, 0.0, 0.0],
        "rotation_rate": [0.0, 0.0, 10 * k],
        "utime": utime,
        "vel": [100 * k, 0.0, 0.0],
    }


def _samples_us(root: str) -> dict[str, list[int]]:
    with open(os.path.join(root, VERSION, "scene.json")) as f:
        scenes = {s["token"]: s["name"] for s in json.load(f)}
    with open(os.path.join(root, VERSION, "sample.json")) as f:
        samples = json.load(f)
    out: dict[str, list[int]] = {}
    for s in samples:
        out.setdefault(scenes[s["scene_token"]], []).append(s["timestamp"])
    return {k: sorted(v) for k, v in out.items()}


def _write_poses(can_root: str, scene: str, messages) -> str:
    os.makedirs(can_root, exist_ok=True)
    path = nuscenes.can_bus_pose_path(can_root, scene)
    with open(path, "w") as f:
        json.dump(messages, f) if not isinstance(messages, str) else f.write(messages)
    return path


def test_can_bus_message_pick_both_modes():
    utime = np.array([100.0, 200.0, 300.0, 400.0])
    pick = nuscenes.can_bus_message_index
    assert pick(utime, 250.0, False) == 1 and pick(utime, 250.0, True) == 2
    assert pick(utime, 300.0, False) == 2 and pick(utime, 300.0, True) == 3  # at: not after
    assert pick(utime, 50.0, False) == 0 and pick(utime, 50.0, True) == 0  # all later
    assert pick(utime, 500.0, False) == 3 and pick(utime, 500.0, True) == 3  # all earlier


@pytest.fixture
def fresh_warning(monkeypatch):
    monkeypatch.setattr(nuscenes, "_warned_missing_can_bus", False)


def test_can_bus_slots_from_the_pose_file(nus_root, fresh_warning):
    """Scene 0 has messages 10 ms before (k = 1) and after (k = 2) each sample: bevjax
    takes k = 1, the reference pick k = 2; scene 1 has no file: zeros and one warning."""
    can_root = os.path.join(nus_root, "can_bus")
    times = _samples_us(nus_root)
    messages = []
    for t in times["scene-0000"]:
        messages += [_pose_message(t - 10_000, 1.0 + t % 7), _pose_message(t + 10_000, 2.0 + t % 7)]
    _write_poses(can_root, "scene-0000", messages)
    with pytest.warns(RuntimeWarning, match="1 of 2 scenes have no CAN-bus pose messages") as rec:
        ref = NuScenesSource(nus_root, VERSION, can_bus_layout="reference", can_bus_root=can_root)
    assert len(rec) == 1
    with warnings.catch_warnings():
        warnings.simplefilter("error")  # once per process: no second warning
        pick = NuScenesSource(
            nus_root,
            VERSION,
            can_bus_layout="reference",
            can_bus_root=can_root,
            can_bus_reference_pick=True,
        )
        rel = NuScenesSource(nus_root, VERSION, bev_frame="lidar", can_bus_root=can_root)
    for i, t in enumerate(times["scene-0000"]):
        k = 1.0 + t % 7
        np.testing.assert_array_equal(
            ref[i]["can_bus"][7:16], [k, 0, 0, 0, 0, 10 * k, 100 * k, 0, 0]
        )
        np.testing.assert_array_equal(
            pick[i]["can_bus"][7:16], np.array([1, 0, 0, 0, 0, 10, 100, 0, 0]) * (k + 1)
        )
        # LIDAR_TOP's x axis is the ego's right (-y): ego forward (1, 0, 0) is lidar +y.
        np.testing.assert_allclose(
            rel[i]["can_bus"][7:16], [0, k, 0, 0, 0, 10 * k, 0, 100 * k, 0], atol=1e-5
        )
    assert ref.scene_ids[3] == 1
    np.testing.assert_array_equal(ref[3]["can_bus"][7:16], 0)
    np.testing.assert_array_equal(rel[3]["can_bus"][7:16], 0)
    # Without can_bus_root the slots are the layout's own (pose estimates, or zeros).
    plain = NuScenesSource(nus_root, VERSION, bev_frame="lidar")
    np.testing.assert_array_equal(plain[4]["can_bus"][:7], rel[4]["can_bus"][:7])


@pytest.mark.parametrize(
    "content, message",
    [
        ("{not json", "not valid JSON"),
        ({"utime": 1}, "expected a JSON list of CAN-bus pose messages"),
        ([5], "message 0 is a int, not an object"),
        (
            [{"utime": 1, "accel": [0, 0, 0], "rotation_rate": [0, 0, 0]}],
            "message 0 has no field 'vel'",
        ),
        (
            [{"utime": 1, "accel": [0, 0], "rotation_rate": [0, 0, 0], "vel": [0, 0, 0]}],
            "message 0 has accel=\\[0, 0\\], expected 3 finite",
        ),
        (
            [{"utime": "x", "accel": [0, 0, 0], "rotation_rate": [0, 0, 0], "vel": [0, 0, 0]}],
            "message 0 has utime='x', expected a finite number",
        ),
    ],
)
def test_malformed_pose_file_names_the_file(nus_root, content, message, fresh_warning):
    path = _write_poses(os.path.join(nus_root, "can_bus"), "scene-0001", content)
    with pytest.raises(DataFormatError, match=re.escape(path) + ": " + message):
        NuScenesSource(nus_root, VERSION, can_bus_root=os.path.join(nus_root, "can_bus"))


# ------------------------------------------------------------------ LSS evaluation grid
def test_lss_grid_resampling_of_predictions():
    """A model-grid prediction resampled onto the LSS grid (200 x 200, 0.5 m, ego frame)
    lands where the same world point is: a 90-deg turned model frame, one hot cell."""
    model_hw, model_range = (50, 50), (-51.2, -51.2, -5.0, 51.2, 51.2, 3.0)
    bev2global = poses.make_transform(
        poses.quat_to_matrix(poses.yaw_to_quat(np.float64(0.5 * math.pi))), np.zeros(3)
    )
    pred = np.zeros((5, *model_hw), np.float32)
    pred[2, 15, 29] = 1.0  # model cell centre: x = 29.5 * 2.048 - 51.2 = 9.216, y = -19.456
    lss = segmentation.resample_to_grid(
        pred,
        bev2global,
        model_hw,
        model_range,
        np.eye(4),
        nuscenes_map.LSS_BEV_HW,
        nuscenes_map.LSS_PC_RANGE,
    )
    assert lss.shape == (5, 200, 200)
    # Global = ego: R (9.216, -19.456) = (19.456, 9.216) -> col 19.456 / 0.5 + 100 - 0.5 =
    # 138.4, row 9.216 / 0.5 + 99.5 = 117.9.
    row, col = np.unravel_index(np.argmax(lss[2]), (200, 200))
    assert abs(row - 117.9) <= 1.5 and abs(col - 138.4) <= 1.5
    assert not lss[[0, 1, 3, 4]].any()
