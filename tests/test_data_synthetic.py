"""Synthetic world: determinism, rendering vs lidar2img (+-1 px after every transform),
visibility / point counts, BEV segmentation."""

import json
import math

import numpy as np
import pytest

from bevjax import config as config_lib
from bevjax.data import synthetic
from bevjax.data import transforms as T
from bevjax.data.nuscenes import NuScenesSource
from bevjax.poses import box_corners, nuscenes_like_rig

MAGENTA = (255.0, 0.0, 255.0)
# One magenta cube along each camera's optical axis (ego frame of the first keyframe),
# 11-13 m away, so every camera sees exactly one whole box.
CAMERA_YAWS_DEG = (0.0, -55.0, 55.0, 180.0, 110.0, -110.0)


def _probe_objects():
    specs = []
    for k, yaw_deg in enumerate(CAMERA_YAWS_DEG):
        distance = 11.0 + 0.4 * k
        yaw = math.radians(yaw_deg)
        specs.append(
            synthetic.ObjectSpec(
                "truck",
                1.3 + distance * math.cos(yaw),
                distance * math.sin(yaw),
                yaw=0.3 * k,
                size_wlh=(1.6, 2.0, 1.5),
                colour=MAGENTA,
            )
        )
    return specs


@pytest.fixture(scope="module")
def probe_root(tmp_path_factory):
    """A one-scene world with six probe cubes, no noise, ego at 8 m/s, nuScenes format."""
    root = str(tmp_path_factory.mktemp("probe"))
    config = synthetic.WorldConfig(
        image_scale=0.2,
        samples_per_scene=2,
        random_objects=False,
        noise_sigma=0.0,
        ego_speed_range=(8.0, 8.0),
        jpeg_quality=100,
    )
    rig = nuscenes_like_rig(0.2)
    rays = synthetic.camera_rays(rig)
    scene = synthetic.make_scene(3, 0, config, objects=_probe_objects())
    renderer = synthetic.Renderer(scene.rig, rays)
    from bevjax.data import nuscenes

    results = [{"scene": synthetic._scene_summary(scene), "samples": []}]
    for k in range(2):
        rendered = synthetic.render_sample(scene, k, renderer)
        jpegs = [synthetic.encode_jpeg(im, 100) for im in rendered.images]
        nuscenes.write_sample_images(root, scene, rendered, jpegs)
        rendered.images = []
        results[0]["samples"].append(rendered)
    nuscenes.write_tables(root, synthetic.SYNTHETIC_VERSION, results)
    return root


def _magenta_mask(image: np.ndarray) -> np.ndarray:
    img = image.astype(np.int32)
    return (np.minimum(img[..., 0], img[..., 2]) - img[..., 1]) > 40


def _check_projection(frame: dict, name: str, tolerance: float = 1.0) -> int:
    """Every box fully inside a camera: projected corner extent == drawn extent (+-1 px).

    `tolerance` is in output pixels; after upsampling by s the renderer's own pixel grid
    is s output pixels, so callers pass max(1, s).
    """
    boxes = frame["gt_boxes"].astype(np.float64)
    corners = box_corners(boxes)  # [M, 8, 3]
    h, w = frame["images"].shape[1:3]
    checked = 0
    for cam in range(frame["images"].shape[0]):
        mask = _magenta_mask(frame["images"][cam])
        l2i = frame["lidar2img"][cam].astype(np.float64)
        for m in range(len(boxes)):
            p = np.concatenate([corners[m], np.ones((8, 1))], axis=1) @ l2i.T
            if np.any(p[:, 2] < 0.5):
                continue
            uv = p[:, :2] / p[:, 2:3]
            lo, hi = uv.min(axis=0), uv.max(axis=0)
            if lo[0] < 2 or lo[1] < 2 or hi[0] > w - 3 or hi[1] > h - 3:
                continue
            window = np.zeros_like(mask)
            r0, r1 = int(lo[1]) - 4, int(math.ceil(hi[1])) + 5
            c0, c1 = int(lo[0]) - 4, int(math.ceil(hi[0])) + 5
            window[max(r0, 0) : r1, max(c0, 0) : c1] = True
            rows, cols = np.nonzero(mask & window)
            assert len(rows) > 20, f"{name}: camera {cam} box {m}: nothing drawn where projected"
            drawn_lo = np.array([cols.min(), rows.min()])
            drawn_hi = np.array([cols.max(), rows.max()])
            errors = np.abs(np.concatenate([drawn_lo - lo, drawn_hi - hi]))
            assert np.all(errors <= tolerance), f"{name}: camera {cam} box {m}: errors {errors} px"
            checked += 1
    return checked


def test_box_corners_land_where_drawn_after_every_transform(probe_root):
    source = NuScenesSource(probe_root, synthetic.SYNTHETIC_VERSION, bev_frame="lidar")
    frame = source[0]
    assert _check_projection(frame, "identity") == 6
    rng = np.random.default_rng(0)
    cases = {
        "resize 0.5": T.resize(frame, (90, 160)),
        "resize anisotropic": T.resize(frame, (150, 300)),
        "rescale 1.4 + crop": T.crop(T.rescale(frame, 1.4), 17, 23, (192, 320)),
        "pad to 32": T.pad_to_multiple(frame, 32),
        "flip": T.flip_rig(frame),
        "flip mirror x": T.flip_rig(frame, mirror_axis=0),
        "flip + resize + pad": T.pad_to_multiple(T.resize(T.flip_rig(frame), (120, 200))),
        "photometric": T.photometric_distortion(
            frame, rng, brightness_delta=0, hue_delta=0, saturation_range=(1, 1)
        ),
    }
    for name, transformed in cases.items():
        tolerance = 1.4 if "1.4" in name else 1.0
        assert _check_projection(transformed, name, tolerance) >= 4, name


def test_flip_permutes_cameras_back_to_their_directions(probe_root):
    frame = NuScenesSource(probe_root, synthetic.SYNTHETIC_VERSION, bev_frame="ego")[0]
    flipped = T.flip_rig(frame)
    before = T.front_axis(frame["lidar2img"])
    after = T.front_axis(flipped["lidar2img"])
    # Ego frame: mirror y. Every slot still looks the way its camera name says.
    np.testing.assert_allclose(after, before, atol=0.05)
    twice = T.flip_rig(flipped)
    np.testing.assert_allclose(twice["lidar2img"], frame["lidar2img"], atol=1e-3)
    np.testing.assert_array_equal(twice["images"], frame["images"])
    np.testing.assert_allclose(twice["gt_boxes"][:, :6], frame["gt_boxes"][:, :6], atol=1e-5)
    np.testing.assert_allclose(
        np.cos(twice["gt_boxes"][:, 6] - frame["gt_boxes"][:, 6]), 1.0, atol=1e-6
    )
    np.testing.assert_allclose(twice["bev2global"], frame["bev2global"], atol=1e-9)
    assert np.isclose(np.linalg.det(flipped["bev2global"][:3, :3]), 1.0)


def test_scene_and_rendering_are_deterministic():
    config = synthetic.WorldConfig(image_scale=0.1, samples_per_scene=2)
    a = synthetic.make_scene(5, 1, config)
    b = synthetic.make_scene(5, 1, config)
    np.testing.assert_array_equal(a.objects.s0, b.objects.s0)
    np.testing.assert_array_equal(a.texture, b.texture)
    rays = synthetic.camera_rays(a.rig)
    ra = synthetic.render_sample(a, 1, synthetic.Renderer(a.rig, rays))
    rb = synthetic.render_sample(b, 1, synthetic.Renderer(b.rig, rays))
    for x, y in zip(ra.images, rb.images, strict=True):
        np.testing.assert_array_equal(x, y)
    np.testing.assert_array_equal(ra.num_lidar_pts, rb.num_lidar_pts)
    c = synthetic.make_scene(6, 1, config)
    assert not np.array_equal(a.texture.shape, c.texture.shape) or not np.array_equal(
        a.objects.s0, c.objects.s0
    )
    # Class sizes and speeds are plausible; pedestrians are slow.
    speed = np.abs(a.objects.speed)
    assert speed.max() <= 15.0
    ped = a.objects.label == synthetic.CLASS_NAMES.index("pedestrian")
    assert np.all(speed[ped] <= 2.0)


def test_occluded_and_unseen_objects_get_low_visibility_and_zero_points():
    config = synthetic.WorldConfig(
        image_scale=0.1,
        samples_per_scene=1,
        random_objects=False,
        noise_sigma=0.0,
        ego_speed_range=(0.0, 0.0),
    )
    objects = [
        synthetic.ObjectSpec("bus", 14.0, 0.0),  # in front of CAM_FRONT
        synthetic.ObjectSpec("pedestrian", 22.0, 0.0),  # hidden behind the bus
        synthetic.ObjectSpec("car", -12.0, 5.0),  # free view from the back-left camera
    ]
    scene = synthetic.make_scene(0, 0, config, objects=objects)
    rendered = synthetic.render_sample(scene, 0, synthetic.Renderer(scene.rig))
    by_label = {int(lab): i for i, lab in enumerate(rendered.label)}
    bus = by_label[synthetic.CLASS_NAMES.index("bus")]
    ped = by_label[synthetic.CLASS_NAMES.index("pedestrian")]
    car = by_label[synthetic.CLASS_NAMES.index("car")]
    assert rendered.visibility[bus] == 4 and rendered.num_lidar_pts[bus] > 0
    assert rendered.visibility[ped] == 1 and rendered.num_lidar_pts[ped] == 0
    assert rendered.visible_fraction[car] > 0.8 and rendered.num_lidar_pts[car] > 0


def test_bev_segmentation_masks():
    config = synthetic.WorldConfig(image_scale=0.1, samples_per_scene=1, random_objects=False)
    scene = synthetic.make_scene(1, 0, config, objects=[synthetic.ObjectSpec("car", 10.0, -3.5)])
    ego = scene.ego2global(0.0)
    masks = synthetic.bev_segmentation(scene, ego, 0.0, (100, 100))
    assert masks.shape == (5, 100, 100)
    cell = 102.4 / 100

    def at(x, y):
        return int((y + 51.2) / cell), int((x + 51.2) / cell)

    car, vehicles, road, lane, crossing = masks
    assert car[at(10.0, -3.5)] and vehicles[at(10.0, -3.5)]
    assert not car[at(-10.0, 3.5)]
    assert road[at(0.0, 0.0)] and road[at(20.0, 0.0)]
    assert not road[at(0.0, 40.0)]  # 40 m to the side: grass (this seed has no side street there)
    assert lane.sum() > 0 and lane.sum() < road.sum()
    assert crossing.sum() <= road.sum()


def test_distorted_cameras_render_and_rectify_consistently(tmp_path):
    """plumb_bob cameras: ground rays via unproject_pixels, boxes via project_camera; the
    MCAP reader rectifies to K, after which lidar2img (pinhole) matches the drawing."""
    from bevjax.data import mcap_io

    config = synthetic.WorldConfig(
        image_scale=0.1,
        samples_per_scene=1,
        random_objects=False,
        noise_sigma=0.0,
        ego_speed_range=(5.0, 5.0),
        distortion_model="plumb_bob",
        distortion=(-0.15, 0.03, 0.001, -0.001, 0.0),
        jpeg_quality=100,
    )
    scene = synthetic.make_scene(3, 0, config, objects=_probe_objects())
    renderer = synthetic.Renderer(scene.rig)
    rendered = synthetic.render_sample(scene, 0, renderer)
    path = str(tmp_path / "distorted.mcap")
    writer = mcap_io.SceneMcapWriter(path, scene, 1)
    writer.write_sample(0, rendered, [synthetic.encode_jpeg(im, 100) for im in rendered.images])
    writer.close()
    frame = mcap_io.McapSource(path)[0]
    # The raw (distorted) image differs from the rectified one: rectification happened.
    assert not np.array_equal(frame["images"][0], rendered.images[0])
    assert _check_projection(frame, "distorted, rectified") == 6


def test_traffic_faces_its_lanes_way_moving_or_stopped():
    """Every vehicle of a traffic lane faces that lane's direction of travel, also in a
    stopped queue (world version 2; version 1 had oncoming queues facing the ego's way)."""
    lane_way = {-1.5: 1.0, 0.5: -1.0, 1.5: -1.0}  # lateral (lanes) -> along the road or not
    seen = {"moving": 0, "stopped oncoming": 0}
    for index in range(12):
        scene = synthetic.make_scene(0, index)
        objs = scene.objects
        _, yaws = objs.poses(scene.road, 0.0)
        _, heading = scene.road.at(objs.s0, objs.lateral)
        for k in range(len(objs)):
            lane = round(float(objs.lateral[k]) / synthetic.LANE_WIDTH, 2)
            if not objs.on_road[k] or lane not in lane_way or objs.label[k] > 4:
                continue  # (labels 0-4: the vehicle classes)
            facing = math.pi * (lane_way[lane] < 0)
            off = (yaws[k] - heading[k] - facing + math.pi) % (2 * math.pi) - math.pi
            assert abs(off) < 1e-9, (index, k, lane, objs.speed[k])
            if objs.speed[k] != 0.0:
                seen["moving"] += 1
            elif facing:
                seen["stopped oncoming"] += 1
    assert seen["moving"] > 50 and seen["stopped oncoming"] > 0, seen


def test_a_world_of_another_generator_version_is_refused(tmp_path):
    from bevjax.data import DataFormatError, check_world_version, make_source

    root = str(tmp_path)
    synthetic.generate_synthetic(root, 1, 1, 0.1, seed=9, formats=("nuscenes",), workers=1)
    world = tmp_path / synthetic.WORLD_FILE
    assert json.loads(world.read_text())["world_version"] == synthetic.WORLD_VERSION
    check_world_version(root)  # this code's world passes
    stale = json.loads(world.read_text())
    del stale["world_version"]  # as version 1 wrote it
    world.write_text(json.dumps(stale))
    config = config_lib.synthetic_config("smoke")
    config.data.root = root
    with pytest.raises(DataFormatError, match=r"written by version 1 of the generator.*delete"):
        make_source(config, "train")
    assert world.exists() and (tmp_path / synthetic.SYNTHETIC_VERSION).is_dir()  # kept


def test_segmentation_lookup_matches_frame_boxes(tmp_path):
    root = str(tmp_path)
    synthetic.generate_synthetic(root, 1, 2, 0.1, seed=9, formats=("nuscenes",), workers=1)
    frame = NuScenesSource(root, synthetic.SYNTHETIC_VERSION, bev_frame="ego")[1]
    masks = synthetic.SegmentationLookup(root)(frame, (128, 128))
    cell = 102.4 / 128
    cars = frame["gt_labels"] == synthetic.CLASS_NAMES.index("car")
    inside = np.all(np.abs(frame["gt_boxes"][:, :2]) < 50, axis=1) & cars
    assert inside.sum() > 0
    rows = ((frame["gt_boxes"][inside, 1] + 51.2) / cell).astype(int)
    cols = ((frame["gt_boxes"][inside, 0] + 51.2) / cell).astype(int)
    assert np.all(masks[0][rows, cols] == 1)  # every car centre lies on the car mask
    assert masks[2][64, 64] == 1  # the ego stands on the road


def test_segmentation_source_masks_follow_the_flipped_world(tmp_path):
    """Frames of `SegmentationSource` carry the masks; `flip_rig` mirrors them with the
    boxes, so every car centre stays on the car mask in both worlds."""
    root = str(tmp_path)
    synthetic.generate_synthetic(root, 1, 2, 0.1, seed=9, formats=("nuscenes",), workers=1)
    source = synthetic.SegmentationSource(
        NuScenesSource(root, synthetic.SYNTHETIC_VERSION, bev_frame="ego"), root, (128, 128)
    )
    assert len(source) == 2 and list(source.scene_ids) == [0, 0]
    cell = 102.4 / 128
    for frame in (source[1], T.flip_rig(source[1], mirror_axis=1)):
        masks = frame["gt_seg"]
        assert masks.shape == (5, 128, 128) and masks.dtype == np.uint8
        cars = (frame["gt_labels"] == synthetic.CLASS_NAMES.index("car")) & np.all(
            np.abs(frame["gt_boxes"][:, :2]) < 50, axis=1
        )
        assert cars.sum() > 0
        rows = ((frame["gt_boxes"][cars, 1] + 51.2) / cell).astype(int)
        cols = ((frame["gt_boxes"][cars, 0] + 51.2) / cell).astype(int)
        assert np.all(masks[0][rows, cols] == 1)
    flipped = T.flip_rig(source[1], mirror_axis=1)["gt_seg"]
    assert not np.array_equal(flipped, source[1]["gt_seg"])  # the world is not symmetric
