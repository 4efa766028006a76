"""The Waymo Open Dataset v2 reader (bevjax/data/waymo.py) on a tiny dataset written
here in the release's own format: the file layout, Parquet column names and nested
types of the v2 components (waymo_open_dataset/v2/perception/*.py, flattened as its
component.py does). Hand-computed projections, the length / width mapping, bev2global,
the visibility filter from each of its three sources, undistortion against
`geometry.distort`, bad files, and the fixture through training and the evaluate CLI.
"""

import json
import os
import subprocess
import sys

import cv2
import numpy as np
import pyarrow as pa
import pyarrow.parquet as pq
import pytest

from bevjax import config as config_lib
from bevjax import poses
from bevjax.data import DataFormatError, make_source
from bevjax.data import waymo as W

REPO = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
T0 = 1_557_000_000_000_000  # micros
F, CX_FRONT, CY_FRONT, CY_SIDE = 60.0, 48.0, 32.0, 22.0
# (name, id, yaw deg, position, (H, W)): Waymo's rig, shrunk (side cameras shorter).
RIG = (
    ("FRONT", 1, 0.0, (1.5, 0.0, 2.0), (64, 96)),
    ("FRONT_LEFT", 2, 45.0, (1.4, 0.2, 2.0), (64, 96)),
    ("FRONT_RIGHT", 3, -45.0, (1.4, -0.2, 2.0), (64, 96)),
    ("SIDE_LEFT", 4, 90.0, (1.2, 0.3, 2.0), (44, 96)),
    ("SIDE_RIGHT", 5, -90.0, (1.2, -0.3, 2.0), (44, 96)),
)
# Boxes in the vehicle frame: (id, type, centre, size (l, w, h), heading, speed, points).
BOXES = (
    ("car_front", 1, (20.0, 2.0, 1.0), (4.5, 2.0, 1.6), 0.3, (3.0, 0.5), 120),
    ("car_behind", 1, (-20.0, 0.0, 1.0), (4.5, 2.0, 1.6), 0.0, (0.0, 0.0), 80),  # no camera
    ("car_sparse", 1, (15.0, -14.0, 1.0), (4.0, 1.8, 1.5), -0.5, (0.0, 0.0), 3),  # LEVEL_2
    ("walker", 2, (10.0, -3.0, 0.9), (0.8, 0.8, 1.8), 0.0, (1.0, 0.0), 40),
    ("sign", 3, (12.0, 5.0, 2.0), (0.1, 0.8, 0.8), 0.0, (0.0, 0.0), 10),
)


def _yaw(deg: float) -> np.ndarray:
    c, s = np.cos(np.radians(deg)), np.sin(np.radians(deg))
    return np.array([[c, -s, 0], [s, c, 0], [0, 0, 1.0]])


def extrinsic(cam) -> np.ndarray:
    _, _, yaw, position, _ = cam
    return poses.make_transform(_yaw(yaw), np.asarray(position))


def world_from_vehicle(k: int) -> np.ndarray:
    return poses.make_transform(_yaw(30.0 + 2.0 * k), np.array([100.0 + 1.5 * k, 50.0, 3.0]))


def write_context(root, split, context, frames=3, visibility="projected", distortion=()):
    """One context of `frames` 10 Hz frames through the library's `WaymoContextWriter`:
    camera_image (row groups of 4 rows, so frames straddle them), camera_calibration,
    lidar_box, vehicle_pose, plus projected_lidar_box ('projected') or
    lidar_camera_synced_box ('synced') or neither ('none': the reader projects).
    `distortion` = (camera index, k1) pairs."""
    times = [T0 + 100_000 * k for k in range(frames)]
    D = np.zeros((len(RIG), 5))
    for c, k1 in distortion:
        D[c, 0] = k1
    cameras = [
        W.WaymoCamera(
            camera_id=cam[1],
            K=np.array(
                [[F, 0, CX_FRONT], [0, F, CY_FRONT if cam[4][0] == 64 else CY_SIDE], [0, 0, 1.0]]
            ),  # fmt: skip
            extrinsic=extrinsic(cam),
            hw=cam[4],
            distortion=D[i],
        )
        for i, cam in enumerate(RIG)
    ]
    seen = {"car_front": [1, 2], "car_sparse": [3, 5], "walker": [1], "sign": [1]}
    writer = W.WaymoContextWriter(
        root, split, context, cameras, visibility=visibility, row_group_size=4
    )
    for k, t in enumerate(times):
        images = []
        for c, cam in enumerate(RIG):
            h, w = cam[4]
            image = np.zeros((h, w, 3), np.uint8)
            image[..., 0] = 40 * cam[1]
            image[..., 1] = np.arange(w, dtype=np.uint8)[None] * 2
            image[..., 2] = 10 * ((k * len(RIG) + c) % 7)
            images.append(cv2.imencode(".jpg", cv2.cvtColor(image, cv2.COLOR_RGB2BGR))[1].tobytes())
        # Every box moves with its speed from frame to frame (0.1 s).
        boxes = W.WaymoBoxes(
            object_ids=[b[0] for b in BOXES],
            types=np.array([b[1] for b in BOXES]),
            center=np.array([b[2] for b in BOXES])
            + 0.1 * k * np.array([(*b[5], 0.0) for b in BOXES]),
            size_lwh=np.array([b[3] for b in BOXES]),
            heading=np.array([b[4] for b in BOXES]),
            num_points=np.array([b[6] for b in BOXES]),
            speed=np.array([b[5] for b in BOXES]),
            cameras=[seen.get(b[0], []) for b in BOXES],
            camera_boxes=[[(10.0, 10.0, 5.0, 5.0)] * len(seen.get(b[0], [])) for b in BOXES],
        )
        writer.add_frame(t, world_from_vehicle(k), images, boxes)
    writer.close()


@pytest.fixture(scope="module")
def waymo_root(tmp_path_factory) -> str:
    """training: ctx_a (projected_lidar_box), ctx_b (lidar_camera_synced_box);
    validation: ctx_c (neither: the reader projects), 3 frames each."""
    root = str(tmp_path_factory.mktemp("waymo_v2"))
    write_context(root, "training", "ctx_a", visibility="projected")
    write_context(root, "training", "ctx_b", visibility="synced")
    write_context(root, "validation", "ctx_c", visibility="none", distortion=((0, -0.2),))
    return root


def _source(root, split="train", **kwargs):
    return W.WaymoSource(root, split, undistort=False, **kwargs)


def test_frames_keys_shapes_and_order(waymo_root):
    source = _source(waymo_root)
    assert len(source) == 6 and source.scene_ids.tolist() == [0, 0, 0, 1, 1, 1]
    np.testing.assert_allclose(source.timestamps[:3], [0.0, 0.1, 0.2])
    frame = source[1]
    assert frame["images"].shape == (5, 64, 96, 3) and frame["images"].dtype == np.uint8
    assert frame["lidar2img"].shape == (5, 4, 4) and frame["lidar2img"].dtype == np.float32
    assert frame["sample_token"] == f"ctx_a:{T0 + 100_000}"
    # Side cameras (44 rows) are padded below with zeros; the red channel is 40 * camera id.
    assert np.all(frame["images"][3, 44:] == 0)
    np.testing.assert_allclose(
        frame["images"][:, 10, 10, 0].astype(float), [40, 80, 120, 160, 200], atol=8
    )
    with pytest.raises(IndexError):
        source[6]


def test_lidar2img_projects_vehicle_points_to_hand_computed_pixels(waymo_root):
    frame = _source(waymo_root).annotations(0)
    lidar2img = frame["lidar2img"].astype(np.float64)

    def pixel(cam, point):
        p = lidar2img[cam] @ np.append(point, 1.0)
        return p[:2] / p[2], p[2]

    # FRONT at (1.5, 0, 2): a point 20 m ahead, 2 m left, 1 m up is at pinhole
    # (x right, y down, z forward) = (-2, -1, 20): u = 60 * -0.1 + 48, v = 60 * -0.05 + 32.
    uv, depth = pixel(0, (21.5, 2.0, 3.0))
    np.testing.assert_allclose(uv, [42.0, 29.0], atol=1e-9)
    assert depth == pytest.approx(20.0)
    # FRONT_LEFT looks 45 deg left: 10 m along its axis is the principal point, 1 m
    # higher 6 px up, 1 m to its right 6 px right.
    axis = np.array([np.cos(np.pi / 4), np.sin(np.pi / 4), 0.0])
    right = np.array([np.sin(np.pi / 4), -np.cos(np.pi / 4), 0.0])
    origin = np.array([1.4, 0.2, 2.0])
    np.testing.assert_allclose(pixel(1, origin + 10 * axis)[0], [48, 32], atol=1e-9)
    np.testing.assert_allclose(pixel(1, origin + 10 * axis + [0, 0, 1])[0], [48, 26], atol=1e-9)
    np.testing.assert_allclose(pixel(1, origin + 10 * axis + right)[0], [54, 32], atol=1e-9)
    # SIDE_RIGHT (principal point row 22): a point 5 m to its right.
    np.testing.assert_allclose(pixel(4, (1.2, -5.3, 2.0))[0], [48, 22], atol=1e-9)


def test_boxes_length_width_velocity_and_bev2global(waymo_root):
    source = _source(waymo_root)
    frame = source.annotations(2)
    # Vehicles only, the one behind the car (no camera) dropped: car_front, car_sparse.
    assert frame["gt_labels"].tolist() == [0, 0]
    front = frame["gt_boxes"][0].astype(np.float64)
    np.testing.assert_allclose(front[:3], [20.0 + 0.2 * 3.0, 2.0 + 0.2 * 0.5, 1.0], atol=1e-6)
    np.testing.assert_allclose(front[3:7], [2.0, 4.5, 1.6, 0.3], atol=1e-6)  # w, l, h, yaw
    np.testing.assert_allclose(front[7:9], [3.0, 0.5], atol=1e-6)
    # The contract: the length axis along (cos yaw, sin yaw).
    corners = poses.box_corners(front[None, :7])[0, :, :2] - front[:2]
    along = corners @ np.array([np.cos(0.3), np.sin(0.3)])
    np.testing.assert_allclose(np.abs(along).max(), 2.25, atol=1e-6)
    assert frame["gt_num_pts"].tolist() == [120, 3]
    assert frame["gt_difficulty"].tolist() == [1, 2]  # <= 5 points: LEVEL_2
    assert frame["gt_num_cams"].tolist() == [2, 2]  # cameras in projected_lidar_box
    np.testing.assert_allclose(frame["bev2global"], world_from_vehicle(2))
    np.testing.assert_allclose(frame["ego_translation"], world_from_vehicle(2)[:3, 3])
    # The relative CAN bus: the motion since the previous frame in this frame's axes.
    delta = world_from_vehicle(2)[:3, :3].T @ (
        world_from_vehicle(2)[:3, 3] - world_from_vehicle(1)[:3, 3]
    )
    np.testing.assert_allclose(frame["can_bus"][:3], delta, atol=1e-5)
    assert frame["gt_instance"][0] == source.annotations(0)["gt_instance"][0]
    # Global position of the box centre through bev2global.
    centre = frame["bev2global"] @ np.append(front[:3], 1.0)
    np.testing.assert_allclose(centre[:3], world_from_vehicle(2)[:3, :3] @ front[:3] + [103, 50, 3])


def test_visibility_from_each_source_and_all_classes(waymo_root):
    # ctx_b has lidar_camera_synced_box: the same two vehicles are kept.
    synced = _source(waymo_root).annotations(3)
    assert synced["gt_num_pts"].tolist() == [120, 3]
    # ctx_c has neither component: projection of the corners; the box behind is dropped.
    projected = _source(waymo_root, "val").annotations(0)
    assert projected["gt_num_pts"].tolist() == [120, 3]
    everything = _source(waymo_root, "val", visible_only=False, classes="all").annotations(0)
    assert everything["gt_labels"].tolist() == [0, 0, 0, 8]  # + car_behind and the walker
    # car_front: FRONT and FRONT_LEFT (its left corners are 6-10 deg left of the car's
    # axis, FRONT_LEFT's view starts at 45 - 38.7 = 6.3); car_sparse: FRONT_RIGHT; the
    # walker (10, -3), 18-19 deg right: FRONT and FRONT_RIGHT.
    assert everything["gt_num_cams"].tolist() == [2, 0, 1, 2]
    # The FRONT camera alone sees car_front only.
    front = _source(waymo_root, "val", cameras=("FRONT",)).annotations(0)
    assert front["gt_num_pts"].tolist() == [120] and front["lidar2img"].shape == (1, 4, 4)


def test_frame_interval_and_the_make_source_branch(waymo_root):
    config = config_lib.waymo_config("base", ["smoke"])
    config.data.root = waymo_root
    config.data.waymo.frame_interval = 2
    train, val = make_source(config, "train"), make_source(config, "val")
    assert [t.split(":")[1] for t in train.sample_tokens] == [str(T0), str(T0 + 200_000)] * 2
    assert len(val) == 3  # eval_frame_interval 1
    assert config_lib.waymo_config().model.bev_hw == (300, 220)


def test_undistortion_matches_geometry_distort(waymo_root):
    """ctx_c's FRONT camera has k1 = -0.2: the undistorted image at pixel p is the raw
    image at K distort(K^-1 p), the camera model of bevjax.geometry."""
    from bevjax import geometry

    K = np.array([[F, 0, CX_FRONT], [0, F, CY_FRONT], [0, 0, 1.0]])
    D = np.array([-0.2, 0, 0, 0, 0])
    map_x, map_y = W._undistort_maps(tuple(K.ravel()), tuple(D), (64, 96))
    v, u = np.mgrid[0:64:7, 0:96:9].astype(np.float64)
    xy = np.stack([(u - CX_FRONT) / F, (v - CY_FRONT) / F], -1)
    xy_d = np.asarray(geometry.distort(xy, D, "plumb_bob"), np.float64)
    np.testing.assert_allclose(map_x[0:64:7, 0:96:9], xy_d[..., 0] * F + CX_FRONT, atol=2e-3)
    np.testing.assert_allclose(map_y[0:64:7, 0:96:9], xy_d[..., 1] * F + CY_FRONT, atol=2e-3)
    raw = W.WaymoSource(waymo_root, "val", undistort=False)[0]["images"]
    fixed = W.WaymoSource(waymo_root, "val", undistort=True)[0]["images"]
    assert not np.array_equal(raw[0], fixed[0]) and np.array_equal(raw[1], fixed[1])


def test_bad_files_name_the_file_and_what_was_expected(tmp_path):
    with pytest.raises(DataFormatError, match="is not a directory"):
        W.WaymoSource(str(tmp_path / "nowhere"), "train")
    root = str(tmp_path / "w")
    write_context(root, "training", "ctx", frames=2)
    with pytest.raises(DataFormatError, match="validation/camera_image"):
        W.WaymoSource(root, "val")
    lidar = os.path.join(root, "training", "lidar_box", "ctx.parquet")
    table = pq.read_table(lidar)
    heading = "[LiDARBoxComponent].box.heading"
    text = pa.array(["north"] * table.num_rows)
    pq.write_table(table.set_column(table.schema.get_field_index(heading), heading, text), lidar)
    with pytest.raises(DataFormatError, match=r"box.heading' is string, expected numbers"):
        W.WaymoSource(root, "train")
    pq.write_table(table.drop_columns([heading]), lidar)
    with pytest.raises(
        DataFormatError,
        match=r"lidar_box/ctx.parquet: no column '\[LiDARBoxComponent\].box.heading'",
    ):
        W.WaymoSource(root, "train")
    with open(lidar, "wb") as f:
        f.write(b"{not parquet}")
    with pytest.raises(DataFormatError, match="lidar_box/ctx.parquet: not a Parquet file"):
        W.WaymoSource(root, "train")
    os.remove(lidar)
    with pytest.raises(DataFormatError, match="missing Waymo v2 file .*lidar_box/ctx.parquet"):
        W.WaymoSource(root, "train")
    with pytest.raises(ValueError, match="unknown Waymo split"):
        W.WaymoSource(root, "trainval")


def test_train_two_steps_then_evaluate_on_the_cli(waymo_root, tmp_path):
    """The fixture through bevjax.loop (what experiments.train runs) for 2 steps with the
    smoke model, then experiments.evaluate --checkpoint on the command line: the Waymo
    table's numbers are printed and written."""
    from bevjax import loop

    arg = f"5cam,smoke,root={waymo_root}"
    config = __import__("experiments.configs.table_waymo", fromlist=["x"]).get_config(arg)
    workdir = str(tmp_path / "run")
    result = loop.train_and_evaluate(config, workdir)
    assert result["step"] == 2
    assert 0.0 <= result["eval"]["waymo/L2/APH@0.5"] <= 1.0
    assert result["eval"]["waymo/L1/num_gt"] == 3 and result["eval"]["waymo/L2/num_gt"] == 6

    env = dict(os.environ, JAX_PLATFORMS="cpu")
    env["JAX_COMPILATION_CACHE_DIR"] = os.path.join(REPO, ".jax_cache")
    env["PYTHONPATH"] = os.pathsep.join([REPO, env.get("PYTHONPATH", "")])
    out = subprocess.run(
        [sys.executable, "-m", "experiments.evaluate",
         "--config", f"experiments/configs/table_waymo.py:{arg}",
         "--checkpoint", os.path.join(workdir, "checkpoints"), "--out_dir", str(tmp_path / "eval")],
        cwd=REPO, env=env, capture_output=True, text=True,
    )  # fmt: skip
    assert out.returncode == 0, out.stderr[-3000:]
    assert "Waymo (vehicle):" in out.stdout and "NDS_dagger" in out.stdout
    with open(tmp_path / "eval" / "metrics.json") as f:
        metrics = json.load(f)
    for key in ("L1/APH@0.5", "L2/APH@0.7", "NDS_dagger", "AP", "ATE", "ASE", "AOE"):
        assert key in metrics["waymo"]
    np.testing.assert_allclose(
        metrics["waymo"]["L2/APH@0.5"], result["eval"]["waymo/L2/APH@0.5"], rtol=1e-6
    )


def test_table_waymo_rows_and_the_paper_setting():
    """experiments/configs/table_waymo.py in the sweep's format; every row and option is a
    valid config, and the base row is the paper's Waymo setting."""
    from experiments import sweep

    table = sweep.load_table(os.path.join(REPO, "experiments", "configs", "table_waymo.py"))
    assert set(table.PAPER) == set(table.ROWS) == {"5cam", "front"}
    for arg in ("5cam", "front", "5cam,tiny,static", "front,nano", "5cam,smoke,root=/x"):
        config_lib.validate(table.get_config(arg))
    base = table.get_config("5cam")
    m, d = base.model, base.data
    assert (m.bev_hw, m.pc_range[:2], m.pc_range[3:5]) == ((300, 220), (-35, -75), (75, 75))
    # 0.5 m cells; the ego car at column 70, row 150 (the paper's "(70, 150)").
    assert (75 - -35) / m.bev_hw[1] == 0.5 and (75 - -75) / m.bev_hw[0] == 0.5
    assert (0 - -35) / 0.5 == 70 and (0 - -75) / 0.5 == 150
    assert m.num_cams == 5 and m.num_classes == 1 and d.image_hw == (1280, 1920)
    assert d.source == "waymo" and d.waymo.frame_interval == 5 and d.waymo.classes == "vehicle"
    assert base.eval.waymo_metrics and tuple(base.eval.waymo_iou) == (0.5, 0.7)
    front = table.get_config("front")
    assert tuple(front.data.waymo.cameras) == ("FRONT",) and front.model.num_cams == 1
    assert table.get_config("5cam,smoke,root=/x").data.root == "/x"
    with pytest.raises(ValueError, match="unknown option 'mini'"):
        table.get_config("5cam,mini")


def test_waymo_metrics_levels_heading_and_nds_dagger():
    """Hand cases: a detection of the LEVEL_2 box is a true positive at L1 too (the
    toolkit's rule: L1 AP 1, not the 1/2 of dropping the box), a LEVEL_2 box left unseen
    costs L2 only, a 90-degree heading error halves APH, and NDS-dagger = (5 AP +
    (1 - ASE) + (1 - AOE) + 0 for a NaN AVE) / 10."""
    from bevjax import evaluate as evaluate_lib

    a = [0.0, 0.0, 1.0, 2.0, 4.5, 1.6, 0.0, 0.0, 0.0]
    b = [20.0, 5.0, 1.0, 2.0, 4.5, 1.6, 0.0, 0.0, 0.0]
    turned = list(a)
    turned[6] = np.pi / 2  # the same box turned by 90 degrees: IoU of a 2 x 4.5 cross
    frame = {
        "gt_boxes": np.array([a, b, np.zeros(9)]),
        "gt_labels": np.array([0, 0, -1]),
        "gt_num_pts": np.array([50, 3, -1]),
        "gt_difficulty": np.array([1, 2, -1]),
    }
    detections = {
        "boxes": np.array([b, a, turned]),
        "scores": np.array([0.9, 0.8, 0.1]),
        "labels": np.array([0, 0, 0]),
        "valid": np.array([True, True, False]),
    }
    nuscenes = {"per_class": {"car": {"AP": 0.4, "ATE": 0.5, "ASE": 0.2, "AOE": 0.1,
                                      "AVE": float("nan")}}}  # fmt: skip
    frames = [evaluate_lib.waymo_frame(frame, detections)]
    out = evaluate_lib.waymo_metrics(frames, nuscenes)
    assert out["L2/AP@0.7"] == pytest.approx(1.0) and out["L1/AP@0.7"] == pytest.approx(1.0)
    assert out["L1/num_gt"] == 1 and out["L2/num_gt"] == 2
    assert out["NDS_dagger"] == pytest.approx((5 * 0.4 + 0.8 + 0.9) / 10)
    detections["valid"] = np.array([False, True, False])  # only a (LEVEL_1) is found
    out = evaluate_lib.waymo_metrics([evaluate_lib.waymo_frame(frame, detections)], nuscenes)
    assert out["L1/AP@0.7"] == pytest.approx(1.0) and out["L2/AP@0.7"] == pytest.approx(0.5)
    detections["valid"] = np.array([True, False, False])  # only b (LEVEL_2) is found
    out = evaluate_lib.waymo_metrics([evaluate_lib.waymo_frame(frame, detections)], nuscenes)
    # L1: a true positive, then a still missed: recall 1 / (1 + 1) at precision 1.
    assert out["L1/AP@0.7"] == pytest.approx(0.5) and out["L2/AP@0.7"] == pytest.approx(0.5)
    detections["boxes"] = np.array([turned, b, a])
    detections["valid"] = np.array([True, True, False])
    out = evaluate_lib.waymo_metrics([evaluate_lib.waymo_frame(frame, detections)], nuscenes)
    # The turned box overlaps a in a 2 x 2 square: IoU 4 / (9 + 9 - 4) < 0.5: a false
    # positive; then b is found (recall 1/2 at precision 1/2).
    assert out["L2/AP@0.5"] == pytest.approx(0.25)
    detections["boxes"][0] = np.array(a) + [0, 0, 0, 0, 0, 0, np.pi / 2, 0, 0]
    detections["boxes"][0, 3:5] = [4.5, 2.0]  # the same footprint, heading off by 90 deg
    detections["valid"] = np.array([True, False, False])
    out = evaluate_lib.waymo_metrics([evaluate_lib.waymo_frame(frame, detections)], nuscenes)
    # One true positive of two GT: AP = 1 x 1/2; weighted by heading accuracy 1/2:
    # precision 1/2 at recall 1/4.
    assert out["L2/AP@0.7"] == pytest.approx(0.5) and out["L2/APH@0.7"] == pytest.approx(0.125)


# ------------------------------------------------------------- the synthetic world
# Synthetic classes written as Waymo vehicles (SPEC 6 indices of car .. trailer).
SYNTHETIC_VEHICLES = (0, 1, 2, 3, 4)


@pytest.fixture(scope="module")
def synthetic_waymo_root(tmp_path_factory) -> str:
    """Two synthetic scenes of three keyframes written as nuScenes tables and as Waymo
    contexts from the same renders (scene-0000 train, scene-0001 val)."""
    from bevjax.data import synthetic

    root = str(tmp_path_factory.mktemp("synthetic_waymo"))
    synthetic.generate_synthetic(
        root, num_scenes=2, samples_per_scene=3, scale=0.1, seed=4, workers=1,
        formats=("nuscenes", "waymo"),
    )  # fmt: skip
    return root


def _order(boxes: np.ndarray) -> np.ndarray:
    """Indices sorting boxes by x, then y (the two readers list them differently)."""
    return np.lexsort((boxes[:, 1], boxes[:, 0]))


def test_synthetic_waymo_export_agrees_with_the_nuscenes_export(synthetic_waymo_root):
    """The same renders through both readers, BEV frame = the ego frame: the images of
    the five shared cameras are identical (the same JPEG bytes), bev2global is equal, and
    lidar2img agrees once the nuScenes one's camera-time ego motion is put in: nuScenes
    projects through the ego pose at each camera's trigger time, Waymo's static
    calibration through the keyframe's (the images' own poses are camera_image's pose
    column). Boxes: the vehicle classes are the Waymo vehicles, equal in position, size
    and yaw; velocities agree only roughly, as nuScenes' is the devkit's difference of the
    annotations 0.5 s apart (one-sided at the ends) and Waymo's the world's at the frame."""
    from bevjax.data.nuscenes import NuScenesSource
    from bevjax.data.synthetic import SYNTHETIC_VERSION

    root = synthetic_waymo_root
    rig_cameras = [W.SYNTHETIC_CAMERAS[c] for c in W.WAYMO_CAMERAS]
    for split, context in (("train", "scene-0000"), ("val", "scene-0001")):
        nus = NuScenesSource(root, SYNTHETIC_VERSION, split, bev_frame="ego")
        way = W.WaymoSource(root, split, visible_only=False, classes="all", undistort=False)
        assert len(nus) == len(way) == 3
        assert way.sample_tokens[0].startswith(f"{context}:")
        image_path = W.component_path(root, W.SPLIT_DIRS[split], "camera_image", context)
        table = pq.read_table(image_path)
        image_pose = {
            (t, c): np.asarray(p).reshape(4, 4)
            for t, c, p in zip(
                table.column(W.KEY_TIME).to_pylist(),
                table.column(W.KEY_CAMERA).to_pylist(),
                table.column("[CameraImageComponent].pose.transform").to_pylist(),
                strict=True,
            )
        }
        rig = [nus.cameras.index(c) for c in rig_cameras]
        for i in range(3):
            a, b = nus[i], way[i]
            np.testing.assert_allclose(
                b["timestamp"], a["timestamp"] - nus[0]["timestamp"], atol=1e-6
            )  # s: nuScenes times are absolute float64 seconds
            np.testing.assert_allclose(b["bev2global"], a["bev2global"], atol=1e-9)
            assert np.array_equal(b["images"], a["images"][rig])
            t = int(b["sample_token"].split(":")[1])
            for c, r in enumerate(rig):
                cam_pose = image_pose[(t, W.CAMERA_IDS[W.WAYMO_CAMERAS[c]])]
                moved = b["lidar2img"][c].astype(np.float64) @ (
                    np.linalg.inv(cam_pose) @ b["bev2global"]
                )
                np.testing.assert_allclose(moved, a["lidar2img"][r], rtol=1e-5, atol=1e-3)
            # Boxes of the vehicle classes: Waymo vehicles (label 0, 'car').
            vehicles = np.isin(a["gt_labels"], SYNTHETIC_VEHICLES)
            mine, vehicles = b["gt_labels"] == 0, np.isin(a["gt_labels"], SYNTHETIC_VEHICLES)
            order_b, order_a = _order(b["gt_boxes"][mine]), _order(a["gt_boxes"][vehicles])
            ours, theirs = b["gt_boxes"][mine][order_b], a["gt_boxes"][vehicles][order_a]
            assert len(ours) == len(theirs) > 0
            np.testing.assert_allclose(ours[:, :6], theirs[:, :6], atol=1e-4)
            yaw_diff = np.angle(np.exp(1j * (ours[:, 6] - theirs[:, 6])))
            np.testing.assert_allclose(yaw_diff, 0.0, atol=1e-5)
            finite = np.isfinite(theirs[:, 7])
            assert finite.any() and np.all(np.isfinite(ours[:, 7:9]))
            np.testing.assert_allclose(ours[finite, 7:9], theirs[finite, 7:9], atol=1.0)
            # LiDAR points: the same stand-in (nuScenes' count adds up to 3 radar points).
            pts_b, pts_a = b["gt_num_pts"][mine][order_b], a["gt_num_pts"][vehicles][order_a]
            assert np.all((pts_b <= pts_a) & (pts_a <= pts_b + 3) & ((pts_a == 0) == (pts_b == 0)))
            # Pedestrians stay pedestrians; bicycles and motorcycles are cyclists.
            assert np.sum(b["gt_labels"] == 8) == np.sum(a["gt_labels"] == 8)
            assert np.sum(b["gt_labels"] == 7) == np.sum(np.isin(a["gt_labels"], (6, 7)))


def test_synthetic_waymo_visibility_and_the_paper_filter(synthetic_waymo_root):
    """Boxes no Waymo camera sees are dropped (the paper's filter): every kept box has
    LiDAR points and is seen by 1..5 cameras; boxes without points are all dropped."""
    everything = W.WaymoSource(synthetic_waymo_root, None, visible_only=False, undistort=False)
    seen = W.WaymoSource(synthetic_waymo_root, None, undistort=False)
    dropped = 0
    for i in range(len(seen)):
        a, b = everything.annotations(i), seen.annotations(i)
        assert np.all(b["gt_num_pts"] > 0) and np.all(
            (b["gt_num_cams"] >= 1) & (b["gt_num_cams"] <= 5)
        )
        assert np.sum(a["gt_num_cams"] > 0) == len(b["gt_boxes"])
        assert np.all(a["gt_num_cams"][a["gt_num_pts"] == 0] == 0)
        dropped += len(a["gt_boxes"]) - len(b["gt_boxes"])
    assert dropped > 0
    # The image boxes of projected_lidar_box lie inside the 160 x 90 images.
    path = W.component_path(synthetic_waymo_root, "training", "projected_lidar_box", "scene-0000")
    table = pq.read_table(path)
    cu, cv, su, sv = (
        table.column(f"[ProjectedLiDARBoxComponent].box.{k}").to_numpy()
        for k in ("center.x", "center.y", "size.x", "size.y")
    )
    # An object seen at the image border may project just outside from the keyframe's
    # pose (the camera fired a few ms off it): zero width, then.
    assert table.num_rows > 0 and np.all((su >= 0) & (sv >= 0)) and np.mean(su * sv > 0) > 0.9
    assert np.all((cu - su / 2 >= 0) & (cu + su / 2 <= 160))
    assert np.all((cv - sv / 2 >= 0) & (cv + sv / 2 <= 90))


def test_table_waymo_synthetic_rows_build_and_read_the_export(synthetic_waymo_root, tmp_path):
    """The sweep's `--options synthetic` rows: the paper's Waymo setting on the synthetic
    world's Waymo export (range x0.8, 2 m cells, every keyframe), the world's renders
    fitting the model's input; make_source reads an existing export without regenerating
    and refuses a world written without it."""
    from experiments import sweep

    table = sweep.load_table(os.path.join(REPO, "experiments", "configs", "table_waymo.py"))
    for row in table.ROWS:
        config = sweep.row_config(table, row, ["synthetic"], {"train.steps": 2})
        config_lib.validate(config)
        m, d = config.model, config.data
        assert d.source == "waymo" and d.waymo.synthetic and d.synthetic.formats == ("waymo",)
        assert d.root == "data/synthetic_waymo" and d.waymo.frame_interval == 1
        assert m.pc_range == (-28.0, -60.0, -2.0, 60.0, 60.0, 4.0) and m.bev_hw == (60, 44)
        assert (60 - -28) / 44 == (60 - -60) / 60 == 2.0 and (28 / 2, 60 / 2) == (14, 30)
        assert m.num_cams == (5 if row == "5cam" else 1) and m.num_classes == 1
        assert config.eval.waymo_metrics and config.train.steps == 2
        rendered = tuple(round(v * d.synthetic.scale) for v in (900, 1600))
        assert rendered == tuple(m.image_valid_hw) and d.resize_hw is None
    for arg in ("front,synthetic,smoke", "5cam,synthetic,static"):
        config_lib.validate(table.get_config(arg))
    with pytest.raises(ValueError, match="drop nano"):
        table.get_config("5cam,synthetic,nano")
    # The real rows are the paper's setting, untouched by the option.
    assert table.get_config("5cam").to_dict() == config_lib.waymo_config("base").to_dict()

    config = table.get_config(f"5cam,synthetic,root={synthetic_waymo_root}")
    source = make_source(config, "train")
    assert len(source) == 3 and source.sample_tokens[0].startswith("scene-0000:")
    assert len(make_source(config, "val")) == 3
    other = tmp_path / "nuscenes_only"
    other.mkdir()
    (other / "synthetic_world.json").write_text(json.dumps({"seed": 0, "formats": ["nuscenes"]}))
    config.data.root = str(other)
    with pytest.raises(DataFormatError, match="synthetic_world.json: .* without the Waymo export"):
        make_source(config, "train")
    (other / "synthetic_world.json").write_text(json.dumps({"seed": 0, "formats": ["waymo"]}))
    with pytest.raises(DataFormatError, match="written by version 1 of the generator"):
        make_source(config, "train")  # an export of an older world
    config.data.synthetic.formats = ("nuscenes",)
    with pytest.raises(ValueError, match="formats must include 'waymo'"):
        make_source(config, "train")


def test_synthetic_waymo_world_generated_by_the_loop_feeds_the_model(tmp_path):
    """`synthetic,smoke` with an empty directory: the loop's input (make_train_iterator)
    generates the world's Waymo export there and yields clips of the model's shapes; the
    held-out frames come from the validation contexts with LEVEL_1 / 2 vehicle GT."""
    from bevjax import evaluate as evaluate_lib
    from bevjax import loop

    table = __import__("experiments.configs.table_waymo", fromlist=["x"])
    root = str(tmp_path / "world")
    config = table.get_config(f"5cam,synthetic,smoke,root={root}")
    batch = next(loop.make_train_iterator(config))
    assert sorted(os.listdir(os.path.join(root, "training", "camera_image"))) == [
        "scene-0000.parquet",
        "scene-0001.parquet",
    ]
    assert batch["images"].shape == (1, 1, 5, 64, 96, 3)
    assert np.all(batch["images"][..., 54:, :, :] == 0)  # 54 rendered rows, zero padded
    assert batch["lidar2img"].shape == (1, 1, 5, 4, 4)
    frames = list(evaluate_lib.eval_frames(config))
    assert len(frames) == 5 and all(f["sample_token"][0].startswith("scene-0002:") for f in frames)
    labels = np.concatenate([np.asarray(f["gt_labels"]).ravel() for f in frames])
    assert np.all(np.isin(labels, (-1, 0))) and np.sum(labels == 0) > 0
