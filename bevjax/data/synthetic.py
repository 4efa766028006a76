"""A procedural multi-camera driving world, deterministic by seed (no download needed).

One *scene* is a road (a centreline of straight and curved pieces, four lanes, parking
strips and sidewalks, side streets with pedestrian crossings) with objects of the ten
nuScenes classes on it, and an ego vehicle driving in the right-hand lane at 0-15 m/s.
Keyframes come at 2 Hz; each of the six cameras of the nuScenes-like rig (SPEC 7,
`poses.nuscenes_like_rig`) fires at its own small time offset from the keyframe (the
"LiDAR" time), so the ego pose differs per camera as in nuScenes.

Rendering (opencv, per camera):
- ground: every pixel's ray (precomputed once per camera with
  `geometry.unproject_pixels`, so distorted cameras work) is intersected with z = 0 and
  the road texture is sampled there (`cv2.remap`); rays above the horizon are sky, far
  ground fades into haze;
- objects: shaded box faces, back faces culled, clipped at the near plane, painted far to
  near (painter's algorithm; boxes stand on the ground, so the ground never hides them);
  the front face is lighter and the back face darker so the heading is visible;
- sensor noise: a per-camera gain and Gaussian pixel noise.

Ground truth per keyframe: the boxes of all objects within `annotation_range` of the ego,
with a visibility fraction from the rendering (visible pixels / projected pixels, summed
over the cameras) mapped to nuScenes levels 1-4, and a LiDAR point-count stand-in
(proportional to the visible pixels, 0 when no camera sees the object, so evaluation's
zero-point filter matters). `bev_segmentation` rasterises car / vehicles / road / lane /
ped_crossing masks on a BEV grid.

`generate_synthetic` writes scenes as nuScenes tables + JPEGs, MCAP files and / or Waymo
v2 Parquet contexts.
"""

from __future__ import annotations

import concurrent.futures
import dataclasses
import json
import math
import multiprocessing
import os
import time
from collections.abc import Callable, Sequence

import cv2
import numpy as np

from bevjax import geometry, poses
from bevjax.constants import PC_RANGE
from bevjax.data.common import (
    ATTRIBUTE_NAMES,
    CLASS_NAMES,
    bev_pixel_mapper,
    draw_polylines,
    encode_jpeg,
    fill_convex_polygons,
)
from bevjax.data.splits import deterministic_split

SYNTHETIC_VERSION = "v1.0-synthetic"
# The generator's version, recorded in WORLD_FILE: a dataset written by another version
# holds another world (its images and boxes no longer match this code's scenes, which
# the BEV masks are rebuilt from). 2: stopped queues in the oncoming lanes face their
# lane's way (version 1 had them facing the ego's).
WORLD_VERSION = 2
# What generate_synthetic writes: nuScenes tables + JPEGs, one MCAP file per scene, one
# Waymo v2 context per scene (`waymo.SceneWaymoWriter`: five of the six cameras).
FORMATS = ("nuscenes", "mcap", "waymo")
WORLD_FILE = "synthetic_world.json"

# Class-typical sizes (w, l, h in m; close to nuScenes means) and colours (RGB). Colours
# are distinct from each other and from the ground so the world is learnable.
CLASS_SIZES = {
    "car": (1.95, 4.60, 1.72),
    "truck": (2.50, 6.90, 2.85),
    "construction_vehicle": (2.80, 6.40, 3.20),
    "bus": (2.95, 11.20, 3.50),
    "trailer": (2.90, 12.30, 3.90),
    "barrier": (2.50, 0.50, 0.98),
    "motorcycle": (0.77, 2.11, 1.47),
    "bicycle": (0.60, 1.70, 1.28),
    "pedestrian": (0.67, 0.73, 1.77),
    "traffic_cone": (0.41, 0.41, 1.07),
}
CLASS_COLOURS = {
    "car": (30, 70, 200),
    "truck": (250, 150, 20),
    "construction_vehicle": (235, 215, 30),
    "bus": (200, 25, 40),
    "trailer": (120, 70, 35),
    "barrier": (30, 200, 200),
    "motorcycle": (150, 40, 175),
    "bicycle": (20, 210, 80),
    "pedestrian": (250, 140, 175),
    "traffic_cone": (255, 55, 0),
}
GROUND_COLOURS = {
    "grass": (85, 115, 60),
    "sidewalk": (165, 162, 150),
    "road": (88, 88, 92),
    "marking": (235, 235, 230),
    "centre_line": (230, 190, 40),
    "sky": (160, 195, 235),
}
# BEV segmentation (`SEG_CLASSES`, paper appendix): 'vehicles' is every wheeled class.
VEHICLE_CLASSES = (
    "car",
    "truck",
    "construction_vehicle",
    "bus",
    "trailer",
    "motorcycle",
    "bicycle",
)

LANE_WIDTH = 3.5  # m; two lanes each way
PARKING_WIDTH = 2.5  # m, outside the lanes
SIDEWALK_WIDTH = 3.5  # m
ROAD_HALF_WIDTH = 2 * LANE_WIDTH + PARKING_WIDTH  # drivable area, m from the centreline
EGO_LATERAL = -0.5 * LANE_WIDTH  # ego keeps to the right-hand inner lane
LIDAR2EGO_TRANSLATION = (0.94, 0.0, 1.84)
# nuScenes' LIDAR_TOP is turned by -90 deg: its x axis points to the ego's right.
LIDAR2EGO_YAW = -0.5 * math.pi
# Camera trigger offsets from the keyframe (LiDAR) time, s, in CAMERA_NAMES order.
CAMERA_TIME_OFFSETS = (0.010, 0.025, -0.005, -0.040, -0.025, 0.040)


@dataclasses.dataclass(frozen=True)
class WorldConfig:
    """Everything that shapes a synthetic scene besides the seed."""

    image_scale: float = 0.25  # of nuScenes' 1600x900
    samples_per_scene: int = 40
    sample_period: float = 0.5  # s (2 Hz keyframes)
    ego_speed_range: tuple[float, float] = (0.0, 15.0)  # m/s
    annotation_range: float = 60.0  # m from the ego; farther objects are not annotated
    render_range: float = 75.0  # m; farther objects are not drawn
    object_density: float = 1.0  # multiplies every kind of object
    random_objects: bool = True
    noise_sigma: float = 2.5  # pixel noise (uint8 levels)
    texture_resolution: float = 0.15  # m per texture pixel
    distortion_model: str = "pinhole"  # camera model of every camera (geometry names)
    distortion: tuple[float, ...] = ()  # its coefficients D
    jpeg_quality: int = 92


@dataclasses.dataclass(frozen=True)
class ObjectSpec:
    """A static object placed by hand, in the ego frame of the scene's first keyframe."""

    name: str
    x: float
    y: float
    yaw: float = 0.0
    size_wlh: tuple[float, float, float] | None = None
    colour: tuple[float, float, float] | None = None  # RGB; default: the class colour


# ---------------------------------------------------------------------- the road
@dataclasses.dataclass
class Road:
    """Centreline sampled every `ds` m: arc length `s`, position `xy`, heading."""

    s: np.ndarray  # [P]
    xy: np.ndarray  # [P, 2] world
    heading: np.ndarray  # [P] unwrapped
    crossings_s: np.ndarray  # [C] arc positions of the side streets

    def at(self, s: np.ndarray, lateral: np.ndarray | float = 0.0) -> tuple[np.ndarray, np.ndarray]:
        """World position `[..., 2]` and heading `[...]` at arc length s, offset to the left."""
        s = np.asarray(s, np.float64)
        x = np.interp(s, self.s, self.xy[:, 0])
        y = np.interp(s, self.s, self.xy[:, 1])
        h = np.interp(s, self.s, self.heading)
        lateral = np.asarray(lateral, np.float64)
        pos = np.stack([x - np.sin(h) * lateral, y + np.cos(h) * lateral], axis=-1)
        return pos, h


def _make_road(rng: np.random.Generator, length: float, origin: np.ndarray) -> Road:
    ds = 0.5
    s = np.arange(0.0, length + ds, ds)
    curvature = np.zeros_like(s)
    position = 0.0
    while position < length:
        piece = rng.uniform(40.0, 110.0)
        if rng.uniform() < 0.45:
            radius = rng.uniform(45.0, 160.0)
            curvature[(s >= position) & (s < position + piece)] = rng.choice([-1, 1]) / radius
        position += piece
    heading = rng.uniform(-math.pi, math.pi) + np.concatenate(
        [[0.0], np.cumsum(curvature[:-1] * ds)]
    )
    steps = np.stack([np.cos(heading), np.sin(heading)], axis=-1) * ds
    xy = origin[None, :] + np.concatenate([np.zeros((1, 2)), np.cumsum(steps[:-1], axis=0)])
    return Road(s=s, xy=xy, heading=heading, crossings_s=np.zeros(0))


# ------------------------------------------------------------------- the objects
@dataclasses.dataclass
class Objects:
    """All objects of a scene. Motion: along the road (s0 + speed t, lateral offset) or free.

    A road object's heading follows the road (turned by pi when it drives against s) plus
    `yaw_offset`; a free object moves at `velocity` from `position0` with fixed `yaw0`.
    """

    label: np.ndarray  # [O] int, SPEC 6 class index
    size: np.ndarray  # [O, 3] w, l, h
    colour: np.ndarray  # [O, 3] float RGB
    attribute: np.ndarray  # [O] int index in ATTRIBUTE_NAMES, -1 none
    on_road: np.ndarray  # [O] bool
    s0: np.ndarray  # [O]
    speed: np.ndarray  # [O] signed, along s
    lateral: np.ndarray  # [O]
    yaw_offset: np.ndarray  # [O]
    position0: np.ndarray  # [O, 2] free objects
    velocity: np.ndarray  # [O, 2] free objects
    yaw0: np.ndarray  # [O] free objects

    def __len__(self) -> int:
        return len(self.label)

    def poses(self, road: Road, t: float) -> tuple[np.ndarray, np.ndarray]:
        """Centres `[O, 3]` (world, on the ground) and yaws `[O]` at time t (s)."""
        pos_road, heading = road.at(self.s0 + self.speed * t, self.lateral)
        yaw_road = heading + np.where(self.speed < 0, math.pi, 0.0) + self.yaw_offset
        pos_free = self.position0 + self.velocity * t
        xy = np.where(self.on_road[:, None], pos_road, pos_free)
        yaw = np.where(self.on_road, yaw_road, self.yaw0)
        centre = np.concatenate([xy, 0.5 * self.size[:, 2:3]], axis=1)
        return centre, yaw


def _attribute(name: str, moving: bool, stopped_vehicle: bool = False) -> int:
    if name in ("barrier", "traffic_cone"):
        return -1
    if name == "pedestrian":
        key = "pedestrian.moving" if moving else "pedestrian.standing"
    elif name in ("bicycle", "motorcycle"):
        key = "cycle.with_rider" if moving or stopped_vehicle else "cycle.without_rider"
    elif moving:
        key = "vehicle.moving"
    else:
        key = "vehicle.stopped" if stopped_vehicle else "vehicle.parked"
    return ATTRIBUTE_NAMES.index(key)


def _make_objects(
    rng: np.random.Generator, road: Road, s_range: tuple[float, float], density: float
) -> list[dict]:
    """Random objects along [s_lo, s_hi] of the road (as dicts of per-object fields)."""
    s_lo, s_hi = s_range
    out: list[dict] = []

    def add(name, *, s0, speed=0.0, lateral=0.0, yaw_offset=0.0, stopped=False):
        w, l, h = (np.asarray(CLASS_SIZES[name]) * rng.uniform(0.9, 1.1, 3)).tolist()
        colour = np.clip(np.asarray(CLASS_COLOURS[name]) * rng.uniform(0.9, 1.1), 0, 255)
        moving = abs(speed) > 0.3
        out.append(
            dict(
                name=name,
                size=(w, l, h),
                colour=colour,
                s0=s0,
                speed=speed,
                lateral=lateral,
                yaw_offset=yaw_offset,
                attribute=_attribute(name, moving, stopped),
            )
        )

    def spaced(gap_lo, gap_hi):
        positions, s = [], s_lo + rng.uniform(0, gap_hi)
        while s < s_hi:
            positions.append(s)
            s += rng.uniform(gap_lo, gap_hi) / density
        return positions

    traffic = ["car"] * 12 + ["truck"] * 3 + ["bus"] * 2 + ["motorcycle", "bicycle"]
    traffic += ["construction_vehicle"]
    # Three lanes of traffic besides the ego's: each lane one flow speed (so no collisions);
    # a stopped lane is a queue of stopped vehicles.
    for lateral, direction in (
        (-1.5 * LANE_WIDTH, 1),
        (0.5 * LANE_WIDTH, -1),
        (1.5 * LANE_WIDTH, -1),
    ):
        flow = 0.0 if rng.uniform() < 0.15 else rng.uniform(3.0, 14.0)
        # A stopped queue faces its lane's way too (its speed, -0.0, does not say so).
        facing = math.pi if direction < 0 and flow == 0.0 else 0.0
        for s0 in spaced(14.0, 45.0):
            name = traffic[rng.integers(len(traffic))]
            add(
                name,
                s0=s0,
                speed=direction * flow,
                lateral=lateral,
                yaw_offset=facing,
                stopped=flow == 0.0,
            )
    # Pedestrians on the sidewalks, walking (slowly) or standing.
    for side in (-1, 1):
        for s0 in spaced(6.0, 30.0):
            lateral = side * (ROAD_HALF_WIDTH + rng.uniform(0.7, SIDEWALK_WIDTH - 0.7))
            if rng.uniform() < 0.65:
                add(
                    "pedestrian",
                    s0=s0,
                    speed=rng.choice([-1, 1]) * rng.uniform(0.6, 1.7),
                    lateral=lateral,
                )
            else:
                add("pedestrian", s0=s0, lateral=lateral, yaw_offset=rng.uniform(-math.pi, math.pi))
    # Works zones: cones and barriers along a parking strip, sometimes a machine; they
    # keep their stretch of the strip free of parked vehicles.
    zones: dict[int, list[tuple[float, float]]] = {-1: [], 1: []}
    for s0 in spaced(60.0, 160.0):
        side = int(rng.choice([-1, 1]))
        lateral = side * (ROAD_HALF_WIDTH - 0.6)
        kind = "traffic_cone" if rng.uniform() < 0.6 else "barrier"
        count = int(rng.integers(3, 8))
        step = 2.2 if kind == "traffic_cone" else 2.8  # barriers are 2.5 m wide
        for k in range(count):
            add(
                kind,
                s0=s0 + step * k,
                lateral=lateral,
                yaw_offset=0.0 if kind == "traffic_cone" else math.pi / 2 + rng.normal(0, 0.05),
            )
        end = s0 + step * count
        if rng.uniform() < 0.4:
            add("construction_vehicle", s0=end + 6.0, lateral=side * (2 * LANE_WIDTH + 1.2))
            end += 10.0
        zones[side].append((s0 - 8.0, end + 8.0))
    # Parking strips: parked vehicles (some long ones) both sides, bumper to bumper at
    # the closest, outside the works zones.
    parked = ["car"] * 10 + ["truck", "trailer", "construction_vehicle", "bus", "motorcycle"]
    parked += ["bicycle"]
    for side in (-1, 1):
        lateral = side * (2 * LANE_WIDTH + 0.5 * PARKING_WIDTH)
        free_from = -np.inf
        for s0 in spaced(7.0, 30.0):
            if rng.uniform() < 0.35:
                continue
            name = parked[rng.integers(len(parked))]
            half = 0.55 * CLASS_SIZES[name][1]
            if s0 - half < free_from or any(lo < s0 < hi for lo, hi in zones[side]):
                continue
            free_from = s0 + half + 0.8
            add(name, s0=s0, lateral=lateral, yaw_offset=math.pi if rng.uniform() < 0.3 else 0.0)
    # Pedestrians on the crossings next to side streets (walking across or waiting).
    for s_cross in road.crossings_s:
        for _ in range(int(rng.integers(0, 4))):
            s0 = s_cross + rng.choice([-1, 1]) * 11.0 + rng.uniform(-1.0, 1.0)
            lateral = rng.choice([-1, 1]) * (ROAD_HALF_WIDTH + rng.uniform(0.5, 2.5))
            add("pedestrian", s0=s0, lateral=lateral, yaw_offset=rng.uniform(-math.pi, math.pi))
    return out


def _objects_from_dicts(items: list[dict], free: list[dict]) -> Objects:
    items = items + free
    n = len(items)

    def column(key, default, width=None):
        values = [it.get(key, default) for it in items]
        arr = np.asarray(values, np.float64)
        if width is not None:
            arr = arr.reshape(n, width)
        return arr

    return Objects(
        label=np.asarray([CLASS_NAMES.index(it["name"]) for it in items], np.int64),
        size=column("size", (1.0, 1.0, 1.0), 3),
        colour=column("colour", (0, 0, 0), 3),
        attribute=np.asarray([it.get("attribute", -1) for it in items], np.int64),
        on_road=np.asarray([not it.get("free", False) for it in items], bool),
        s0=column("s0", 0.0),
        speed=column("speed", 0.0),
        lateral=column("lateral", 0.0),
        yaw_offset=column("yaw_offset", 0.0),
        position0=column("position0", (0.0, 0.0), 2),
        velocity=column("velocity", (0.0, 0.0), 2),
        yaw0=column("yaw0", 0.0),
    )


# -------------------------------------------------------------------- the scene
@dataclasses.dataclass
class Scene:
    """One synthetic scene: road, objects, ego motion, rig, texture, sensor timing."""

    name: str
    index: int
    seed: int
    config: WorldConfig
    road: Road
    objects: Objects
    ego_s: Callable[[np.ndarray], np.ndarray]  # time (s from the first keyframe) -> arc length
    rig: dict
    lidar2ego: np.ndarray  # [4, 4]
    texture: np.ndarray  # [Ht, Wt, 3] uint8
    texture_origin: tuple[float, float]  # world (x_min, y_max) of texture pixel (0, 0)
    map_layers: dict  # world-frame vector map: road polylines, lane lines, crossings
    light: np.ndarray  # [3] unit sun direction (world)
    sample_times: np.ndarray  # [S] s from the first keyframe
    start_time_us: int

    def ego2global(self, t: float | np.ndarray) -> np.ndarray:
        """Ego pose(s) `[..., 4, 4]` at time(s) t (s from the first keyframe)."""
        pos, heading = self.road.at(self.ego_s(np.asarray(t, np.float64)), EGO_LATERAL)
        c, s = np.cos(heading), np.sin(heading)
        T = np.zeros((*np.shape(heading), 4, 4))
        T[..., 0, 0], T[..., 0, 1], T[..., 1, 0], T[..., 1, 1] = c, -s, s, c
        T[..., 2, 2] = T[..., 3, 3] = 1.0
        T[..., :2, 3] = pos
        return T

    def camera_times(self, sample: int) -> np.ndarray:
        """Trigger times `[6]` (s) of the cameras at keyframe `sample`."""
        return self.sample_times[sample] + np.asarray(CAMERA_TIME_OFFSETS)

    def sensor_time_us(self, t: float) -> int:
        return self.start_time_us + int(round(t * 1e6))


def _ego_speed_profile(rng: np.random.Generator, duration: float, speed_range) -> Callable:
    """Arc length of the ego as a function of time: piecewise speed targets, |a| <= 2."""
    lo, hi = speed_range
    dt = 0.01
    times = np.arange(0.0, duration + 1.0, dt)
    speed = np.empty_like(times)
    v = rng.uniform(lo, hi) if rng.uniform() < 0.85 else lo
    target, next_change = v, 0.0
    for i, t in enumerate(times):
        if t >= next_change:
            target = rng.uniform(lo, hi) if rng.uniform() < 0.85 else lo
            next_change = t + rng.uniform(3.0, 7.0)
        v += np.clip(target - v, -2.0 * dt, 2.0 * dt)
        speed[i] = v
    arc = np.concatenate([[0.0], np.cumsum(speed[:-1]) * dt])

    def ego_s(t):
        return np.interp(t, times, arc)

    return ego_s


def _lidar2ego() -> np.ndarray:
    R = poses.quat_to_matrix(poses.yaw_to_quat(LIDAR2EGO_YAW))
    return poses.make_transform(R, np.asarray(LIDAR2EGO_TRANSLATION))


def make_scene(
    seed: int,
    index: int,
    config: WorldConfig = WorldConfig(),
    objects: Sequence[ObjectSpec] = (),
) -> Scene:
    """Scene `index` of the world of `seed` (deterministic: same arguments, same scene)."""
    rng = np.random.default_rng([seed, index, 7])
    duration = (config.samples_per_scene - 1) * config.sample_period + 0.1
    ego_s_rel = _ego_speed_profile(rng, duration, config.ego_speed_range)
    travel = float(ego_s_rel(duration))
    margin = 320.0  # road behind and beyond the ego: traffic drives in from both ends
    origin = rng.uniform(300.0, 1800.0, 2)  # nuScenes-like large global coordinates
    road = _make_road(rng, travel + 2 * margin, origin)
    ego_start = margin
    crossings = []
    s = ego_start + rng.uniform(-40.0, 60.0)
    while s < ego_start + travel + 120:
        crossings.append(s)
        s += rng.uniform(90.0, 220.0)
    road.crossings_s = np.asarray(crossings)

    def ego_s(t):
        return ego_start + ego_s_rel(t)

    items: list[dict] = []
    if config.random_objects:
        span = (ego_start - 130.0, ego_start + travel + 130.0)
        items = _make_objects(rng, road, span, config.object_density)
        items = [it for it in items if not _blocks_ego_lane(it)]
    free: list[dict] = []
    ego0 = None
    for spec in objects:
        if ego0 is None:
            pos0, heading0 = road.at(ego_s(0.0), EGO_LATERAL)
            ego0 = (pos0, float(heading0))
        c, s_ = math.cos(ego0[1]), math.sin(ego0[1])
        xy = ego0[0] + np.array([c * spec.x - s_ * spec.y, s_ * spec.x + c * spec.y])
        size = spec.size_wlh or CLASS_SIZES[spec.name]
        colour = spec.colour or CLASS_COLOURS[spec.name]
        free.append(
            dict(
                name=spec.name,
                size=size,
                colour=colour,
                free=True,
                position0=xy,
                yaw0=ego0[1] + spec.yaw,
                attribute=_attribute(spec.name, False),
            )
        )
    objs = _objects_from_dicts(items, free)

    rig = poses.nuscenes_like_rig(config.image_scale)
    rig["D"] = np.asarray(config.distortion, np.float64)
    rig["model"] = config.distortion_model
    positions = road.at(ego_s(np.linspace(0.0, duration, 50)), EGO_LATERAL)[0]
    texture, tex_origin, layers = _make_texture(road, positions, config.texture_resolution)
    sun_azimuth = rng.uniform(-math.pi, math.pi)
    light = np.array([math.cos(sun_azimuth), math.sin(sun_azimuth), rng.uniform(1.0, 2.0)])
    sample_times = np.arange(config.samples_per_scene) * config.sample_period
    # Keyframe times jitter by a few ms, as real sensor clocks do.
    sample_times = sample_times + rng.uniform(-0.004, 0.004, len(sample_times))
    sample_times[0] = 0.0
    start_time_us = 1_533_000_000_000_000 + (seed % 1000) * 10**10 + index * 10**8
    return Scene(
        name=scene_name(index),
        index=index,
        seed=seed,
        config=config,
        road=road,
        objects=objs,
        ego_s=ego_s,
        rig=rig,
        lidar2ego=_lidar2ego(),
        texture=texture,
        texture_origin=tex_origin,
        map_layers=layers,
        light=light / np.linalg.norm(light),
        sample_times=sample_times,
        start_time_us=start_time_us,
    )


def scene_name(index: int) -> str:
    return f"scene-{index:04d}"


def _blocks_ego_lane(item: dict) -> bool:
    # The ego lane stays free so the ego never drives through an object.
    half = 0.5 * max(item["size"][0], 0.0)
    return abs(item["lateral"] - EGO_LATERAL) < 0.5 * LANE_WIDTH + half - 0.2


# ------------------------------------------------------------------- the map
def _map_layers(road: Road, s_lo: float, s_hi: float) -> dict:
    """Vector map (world frame) around the ego's stretch of road.

    Returns polylines `[P, 2]` for the road centreline pieces ('road', drawn with the
    drivable width), 'sidewalk' (drawn wider, under the road), 'lanes' (marking
    polylines), 'centre_lines', and 'crossings' (convex quadrilaterals [4, 2] of zebra
    crossings, each with its stripes in 'stripes').
    """
    s = np.arange(s_lo, s_hi, 1.0)
    centre = road.at(s)[0]
    crossings_s = [c for c in road.crossings_s if s_lo < c < s_hi]
    gaps = [(c - ROAD_HALF_WIDTH - 1.0, c + ROAD_HALF_WIDTH + 1.0) for c in crossings_s]

    def without_gaps(values: np.ndarray) -> list[np.ndarray]:
        keep = np.ones(len(values), bool)
        for lo, hi in gaps:
            keep &= ~((s > lo) & (s < hi))
        pieces, start = [], None
        for i, k in enumerate(keep.tolist() + [False]):
            if k and start is None:
                start = i
            elif not k and start is not None:
                if i - start > 1:
                    pieces.append(values[start:i])
                start = None
        return pieces

    def dashed(lateral: float) -> list[np.ndarray]:
        line = road.at(s, lateral)[0]
        dashes = []
        for piece_idx in without_gaps(np.arange(len(s))):
            for k in range(0, len(piece_idx) - 3, 9):  # 3 m painted, 6 m gap
                dashes.append(line[piece_idx[k : k + 4]])
        return dashes

    lanes = dashed(LANE_WIDTH) + dashed(-LANE_WIDTH)
    for lateral in (2 * LANE_WIDTH, -2 * LANE_WIDTH):
        lanes += without_gaps(road.at(s, lateral)[0])
    centre_lines = without_gaps(road.at(s, 0.12)[0]) + without_gaps(road.at(s, -0.12)[0])
    side_streets, crossings, stripes = [], [], []
    for c in crossings_s:
        pos, h = road.at(np.array(c))
        normal = np.array([-math.sin(h), math.cos(h)])
        along = np.array([math.cos(h), math.sin(h)])
        side_streets.append(np.stack([pos - 90.0 * normal, pos + 90.0 * normal]))
        for offset in (-1, 1):
            mid = pos + offset * (ROAD_HALF_WIDTH + 2.0) * along
            quad = np.stack(
                [
                    mid - 1.5 * along - 9.0 * normal,
                    mid + 1.5 * along - 9.0 * normal,
                    mid + 1.5 * along + 9.0 * normal,
                    mid - 1.5 * along + 9.0 * normal,
                ]
            )
            crossings.append(quad)
            for k in np.arange(-8.5, 9.0, 1.0):
                a, b = k - 0.25, k + 0.25
                stripes.append(
                    np.stack(
                        [
                            mid - 1.5 * along + a * normal,
                            mid + 1.5 * along + a * normal,
                            mid + 1.5 * along + b * normal,
                            mid - 1.5 * along + b * normal,
                        ]
                    )
                )
    return {
        "road": [centre] + side_streets,
        "lanes": lanes,
        "centre_lines": centre_lines,
        "crossings": crossings,
        "stripes": stripes,
    }


def _draw_layers(
    canvas: np.ndarray,
    layers: dict,
    world_to_px: Callable[[np.ndarray], np.ndarray],
    px_per_m: float,
    colours: dict,
    only: str | None = None,
) -> None:
    """Rasterise the vector map into `canvas` (texture or one BEV mask), sub-pixel exact
    (the shared rasteriser of `common`)."""

    def px(polys):
        return [world_to_px(p) for p in polys]

    def width(m):
        return max(1, int(round(m * px_per_m)))

    if only in (None, "road"):
        if only is None:
            width_m = 2 * (ROAD_HALF_WIDTH + SIDEWALK_WIDTH)
            draw_polylines(canvas, px(layers["road"]), colours["sidewalk"], width(width_m))
        draw_polylines(canvas, px(layers["road"]), colours["road"], width(2 * ROAD_HALF_WIDTH))
    if only in (None, "lane"):
        draw_polylines(canvas, px(layers["lanes"]), colours["marking"], width(0.15))
        draw_polylines(canvas, px(layers["centre_lines"]), colours["centre_line"], width(0.15))
    if only == "ped_crossing":
        fill_convex_polygons(canvas, px(layers["crossings"]), colours["marking"])
    if only is None:
        fill_convex_polygons(canvas, px(layers["stripes"]), colours["marking"])


def _make_texture(road: Road, ego_positions: np.ndarray, resolution: float):
    """Ground texture around the ego's path: (texture uint8, (x_min, y_max), layers)."""
    view = 95.0
    lo = ego_positions.min(axis=0) - view
    hi = ego_positions.max(axis=0) + view
    # The ego's arc range plus the viewing distance bounds the map that matters.
    s_points = road.s[np.all((road.xy >= lo - 20) & (road.xy <= hi + 20), axis=1)]
    s_lo, s_hi = (float(s_points.min()), float(s_points.max())) if len(s_points) else (0.0, 1.0)
    layers = _map_layers(road, s_lo, s_hi)
    width = int(math.ceil((hi[0] - lo[0]) / resolution))
    height = int(math.ceil((hi[1] - lo[1]) / resolution))
    texture = np.empty((height, width, 3), np.uint8)
    texture[:] = GROUND_COLOURS["grass"]
    origin = (float(lo[0]), float(hi[1]))

    def world_to_px(p):
        p = np.asarray(p)
        return np.stack(
            [(p[..., 0] - origin[0]) / resolution, (origin[1] - p[..., 1]) / resolution], -1
        )

    _draw_layers(texture, layers, world_to_px, 1.0 / resolution, GROUND_COLOURS)
    return texture, origin, layers


def bev_segmentation(
    scene: Scene,
    bev2global: np.ndarray,
    time_s: float,
    bev_hw: tuple[int, int],
    pc_range: Sequence[float] = PC_RANGE,
) -> np.ndarray:
    """BEV segmentation ground truth `[5, H, W] uint8` in SEG_CLASSES order.

    Cell (row, col) covers x = x_min + (col + 0.5) * cell_w, y = y_min + (row + 0.5) *
    cell_h of the BEV frame (as `geometry.bev_cell_centres`). 'car' and 'vehicles' are the
    footprints of the boxes at `time_s`; 'road' the drivable area; 'lane' the markings
    (drawn at least one cell wide); 'ped_crossing' the zebra areas.
    """
    bev_h, bev_w = bev_hw
    x0, y0, _, x1, y1, _ = pc_range
    cell_w, cell_h = (x1 - x0) / bev_w, (y1 - y0) / bev_h
    world_to_px = bev_pixel_mapper(bev2global, bev_hw, pc_range)
    masks = np.zeros((5, bev_h, bev_w), np.uint8)
    ones = {k: 1 for k in ("road", "sidewalk", "marking", "centre_line")}
    px_per_m = 1.0 / min(cell_w, cell_h)
    _draw_layers(masks[2], scene.map_layers, world_to_px, px_per_m, ones, only="road")
    _draw_layers(masks[3], scene.map_layers, world_to_px, px_per_m, ones, only="lane")
    _draw_layers(masks[4], scene.map_layers, world_to_px, px_per_m, ones, only="ped_crossing")
    centres, yaws = scene.objects.poses(scene.road, time_s)
    for k in range(len(scene.objects)):
        name = CLASS_NAMES[scene.objects.label[k]]
        if name not in VEHICLE_CLASSES:
            continue
        box = np.r_[centres[k], scene.objects.size[k], yaws[k]]
        corners = poses.bev_corners(box)
        footprint = [world_to_px(corners)]
        fill_convex_polygons(masks[1], footprint, 1)
        if name == "car":
            fill_convex_polygons(masks[0], footprint, 1)
    return masks


class SegmentationLookup:
    """BEV segmentation ground truth for frames of a generated synthetic dataset.

    `SegmentationLookup(root)(frame, bev_hw)` rebuilds the frame's scene from
    `root/synthetic_world.json` (seed and world settings; scene = frame['scene_id'], time =
    frame['timestamp']) and returns `bev_segmentation` in the frame's BEV frame. Frames
    changed by `transforms.flip_rig` are mirrored worlds: flip the masks' rows (mirror y)
    or columns (mirror x) to match.
    """

    def __init__(self, root: str):
        path = os.path.join(root, WORLD_FILE)
        if not os.path.isfile(path):
            raise FileNotFoundError(f"{path} is missing: not a synthetic dataset root")
        with open(path) as f:
            world = json.load(f)
        config = dict(world["config"])
        for key in ("ego_speed_range", "distortion"):
            config[key] = tuple(config[key])
        self.seed = int(world["seed"])
        self.config = WorldConfig(**config)
        self._scenes: dict[int, Scene] = {}

    def __call__(
        self,
        frame: dict,
        bev_hw: tuple[int, int],
        pc_range: Sequence[float] = PC_RANGE,
    ) -> np.ndarray:
        """`[5, H, W] uint8` masks (SEG_CLASSES) for one frame of the dataset."""
        index = int(frame["scene_id"])
        if index not in self._scenes:
            self._scenes[index] = make_scene(self.seed, index, self.config)
        scene = self._scenes[index]
        bev2global = np.asarray(frame["bev2global"], np.float64)
        return bev_segmentation(scene, bev2global, float(frame["timestamp"]), bev_hw, pc_range)


# ------------------------------------------------------------------ rendering
# Faces as convex vertex cycles of the `poses.box_corners` order (bottom 0-3, top 4-7:
# front-left, back-left, back-right, front-right), with their outward normals in the box
# frame. No bottom: the cameras are above the ground.
_FACES = (
    ((4, 0, 3, 7), (1.0, 0.0, 0.0)),  # front (+x, the heading)
    ((5, 1, 2, 6), (-1.0, 0.0, 0.0)),  # back
    ((4, 0, 1, 5), (0.0, 1.0, 0.0)),  # left
    ((7, 3, 2, 6), (0.0, -1.0, 0.0)),  # right
    ((4, 7, 6, 5), (0.0, 0.0, 1.0)),  # top
)
NEAR_PLANE = 0.05  # m


def _clip_near(poly: np.ndarray) -> np.ndarray:
    """Sutherland-Hodgman clip of a polygon `[V, 3]` (camera frame) to z >= NEAR_PLANE."""
    out = []
    for i in range(len(poly)):
        a, b = poly[i], poly[(i + 1) % len(poly)]
        a_in, b_in = a[2] >= NEAR_PLANE, b[2] >= NEAR_PLANE
        if a_in:
            out.append(a)
        if a_in != b_in:
            t = (NEAR_PLANE - a[2]) / (b[2] - a[2])
            out.append(a + t * (b - a))
    return np.asarray(out).reshape(-1, 3)


class Renderer:
    """Per-camera precomputed rays and projection for one rig (build once per process)."""

    def __init__(self, rig: dict, rays: np.ndarray | None = None):
        self.rig = rig
        self.image_hw = tuple(rig["image_hw"])
        model = rig.get("model") or "pinhole"
        self.model = "pinhole" if model.lower() in ("pinhole", "none") else model
        self.D = np.asarray(rig.get("D", ()), np.float64)
        self.rays = camera_rays(rig) if rays is None else rays  # [6, H*W, 3] camera frame
        self._project_jit = None
        self._ground: dict[int, tuple] = {}

    def ground_geometry(self, cam: int) -> tuple[np.ndarray, ...]:
        """Per-camera constants: the ground point of every pixel in the ego frame, x and y
        `[H, W] float32` each (far away above the horizon), and the haze weights
        (1 - haze, haze) `[H, W] float32` of the sky blend."""
        if cam not in self._ground:
            h, w = self.image_hw
            cam2ego = self.rig["cam2ego"][cam]
            rays = self.rays[cam].astype(np.float64) @ cam2ego[:3, :3].T
            origin = cam2ego[:3, 3]
            hit = rays[:, 2] < -1e-4
            t = np.where(hit, -origin[2] / np.where(hit, rays[:, 2], -1.0), 1e4)
            ground = origin[:2] + t[:, None] * rays[:, :2]
            gx = ground[:, 0].astype(np.float32).reshape(h, w)
            gy = ground[:, 1].astype(np.float32).reshape(h, w)
            haze = np.clip((t - 35.0) / 90.0, 0.0, 0.85).astype(np.float32).reshape(h, w)
            haze[~hit.reshape(h, w)] = 1.0
            self._ground[cam] = (gx, gy, 1.0 - haze, haze)
        return self._ground[cam]

    def project(self, cam: int, points_cam: np.ndarray) -> np.ndarray:
        """Camera-frame points `[P, 3]` (z >= near) -> pixels `[P, 2]`."""
        K = self.rig["K"][cam]
        if self.model == "pinhole":
            z = points_cam[:, 2:3]
            return (points_cam[:, :2] / z) @ K[:2, :2].T + K[:2, 2]
        if self._project_jit is None:
            import jax

            self._project_jit = jax.jit(geometry.project_camera, static_argnums=3)
        pixels, _ = self._project_jit(points_cam, K, self.D, self.model)
        return np.asarray(pixels, np.float64)


def camera_rays(rig: dict) -> np.ndarray:
    """Unit rays `[6, H*W, 3]` (float32, camera frame) through every pixel centre.

    Uses `geometry.unproject_pixels` (the optimistix inverse of the camera model) once;
    call in the main process and hand the result to workers.
    """
    import jax

    h, w = rig["image_hw"]
    v, u = np.mgrid[0:h, 0:w].astype(np.float64)
    pixels = np.stack([u.ravel(), v.ravel()], -1)
    model = rig.get("model", "pinhole")
    D = np.asarray(rig.get("D", ()), np.float64)
    unproject = jax.jit(geometry.unproject_pixels, static_argnums=3)
    rays = [np.asarray(unproject(pixels, rig["K"][c], D, model)) for c in range(len(rig["K"]))]
    return np.stack(rays).astype(np.float32)


@dataclasses.dataclass
class RenderedSample:
    """A rendered keyframe: images, sensor times and poses, annotations (world frame)."""

    images: list[np.ndarray]  # 6 x [H, W, 3] uint8 RGB
    lidar_time_us: int
    camera_times_us: list[int]
    lidar_ego2global: np.ndarray  # [4, 4]
    camera_ego2global: np.ndarray  # [6, 4, 4]
    instance: np.ndarray  # [M] int object index
    label: np.ndarray  # [M]
    translation: np.ndarray  # [M, 3]
    size_wlh: np.ndarray  # [M, 3]
    yaw: np.ndarray  # [M]
    attribute: np.ndarray  # [M]
    visibility: np.ndarray  # [M] 1..4
    visible_fraction: np.ndarray  # [M]
    num_lidar_pts: np.ndarray  # [M]
    num_radar_pts: np.ndarray  # [M]
    camera_visible_px: np.ndarray | None = None  # [M, 6] visible pixels per camera


def render_sample(scene: Scene, sample: int, renderer: Renderer) -> RenderedSample:
    """Render the six cameras of keyframe `sample` and compute its ground truth."""
    config = scene.config
    rig = scene.rig
    h, w = renderer.image_hw
    rng = np.random.default_rng([scene.seed, scene.index, sample, 11])
    t_lidar = float(scene.sample_times[sample])
    cam_times = scene.camera_times(sample)
    lidar_pose = scene.ego2global(t_lidar)
    cam_poses = scene.ego2global(cam_times)

    objs = scene.objects
    num = len(objs)
    camera_visible_px = np.zeros((6, num))
    projected_px = np.zeros(num)
    images = []
    for cam in range(6):
        t_cam = float(cam_times[cam])
        cam2global = cam_poses[cam] @ rig["cam2ego"][cam]
        image = _render_ground(scene, renderer, cam, cam_poses[cam])
        centres, yaws = objs.poses(scene.road, t_cam)
        ids = np.zeros((h, w), np.uint16)
        _render_boxes(scene, renderer, cam, cam2global, centres, yaws, image, ids, projected_px)
        camera_visible_px[cam] = np.bincount(ids.ravel(), minlength=num + 1)[1:]
        if config.noise_sigma > 0:
            noise = np.empty(image.shape, np.int16)
            cv2.setRNGSeed(int(rng.integers(2**31 - 1)))  # opencv's fast generator, seeded
            cv2.randn(noise, 0.0, config.noise_sigma)
            image = cv2.convertScaleAbs(image, alpha=float(rng.uniform(0.92, 1.08)))
            image = cv2.add(image, noise, dtype=cv2.CV_8U)  # saturating
        images.append(image)

    visible_px = camera_visible_px.sum(axis=0)
    centres, yaws = objs.poses(scene.road, t_lidar)
    distance = np.linalg.norm(centres[:, :2] - lidar_pose[:2, 3], axis=1)
    keep = np.nonzero(distance <= config.annotation_range)[0]
    fraction = np.where(projected_px > 0, visible_px / np.maximum(projected_px, 1e-9), 0.0)
    fraction = np.clip(fraction, 0.0, 1.0)
    visibility = 1 + (fraction >= 0.4).astype(int) + (fraction >= 0.6) + (fraction >= 0.8)
    # A LiDAR stand-in: points in proportion to the visible area at full resolution.
    full_res_px = visible_px / config.image_scale**2
    num_lidar = np.where(visible_px > 0, 1 + np.floor(full_res_px / 400.0), 0).astype(np.int64)
    num_radar = np.where(visible_px > 0, (objs.label <= 4) * np.minimum(3, num_lidar // 20), 0)
    return RenderedSample(
        images=images,
        lidar_time_us=scene.sensor_time_us(t_lidar),
        camera_times_us=[scene.sensor_time_us(float(t)) for t in cam_times],
        lidar_ego2global=lidar_pose,
        camera_ego2global=cam_poses,
        instance=keep,
        label=objs.label[keep],
        translation=centres[keep],
        size_wlh=objs.size[keep],
        yaw=yaws[keep],
        attribute=objs.attribute[keep],
        visibility=visibility[keep],
        visible_fraction=fraction[keep],
        num_lidar_pts=num_lidar[keep],
        num_radar_pts=num_radar[keep].astype(np.int64),
        camera_visible_px=camera_visible_px[:, keep].T,
    )


def _render_ground(
    scene: Scene, renderer: Renderer, cam: int, ego2global: np.ndarray
) -> np.ndarray:
    """Ground and sky `[H, W, 3] uint8` of camera `cam` with the ego at `ego2global`."""
    gx, gy, clear, haze = renderer.ground_geometry(cam)
    # The synthetic ego only yaws on flat ground, so each pixel's ground point in the ego
    # frame is fixed; only the planar ego pose moves it in the world: texture coordinates
    # are one affine map of (gx, gy).
    R, t = ego2global[:2, :2], ego2global[:2, 3]
    res = scene.config.texture_resolution
    x0, y1 = scene.texture_origin
    map_x = cv2.addWeighted(gx, R[0, 0] / res, gy, R[0, 1] / res, (t[0] - x0) / res)
    map_y = cv2.addWeighted(gx, -R[1, 0] / res, gy, -R[1, 1] / res, (y1 - t[1]) / res)
    ground = cv2.remap(
        scene.texture,
        map_x,
        map_y,
        cv2.INTER_LINEAR,
        borderMode=cv2.BORDER_CONSTANT,
        borderValue=GROUND_COLOURS["grass"],
    )
    sky = np.empty_like(ground)
    sky[:] = GROUND_COLOURS["sky"]
    return cv2.blendLinear(ground, sky, clear, haze)


def _render_boxes(
    scene: Scene,
    renderer: Renderer,
    cam: int,
    cam2global: np.ndarray,
    centres: np.ndarray,
    yaws: np.ndarray,
    image: np.ndarray,
    ids: np.ndarray,
    projected_px: np.ndarray,
) -> None:
    objs = scene.objects
    h, w = renderer.image_hw
    global2cam = poses.invert_transform(cam2global)
    distance = np.linalg.norm(centres[:, :2] - cam2global[:2, 3], axis=1)
    near = np.nonzero(distance < scene.config.render_range)[0]
    if len(near) == 0:
        return
    boxes = np.concatenate([centres[near], objs.size[near], yaws[near, None]], axis=-1)
    corners = poses.box_corners(boxes)  # [O, 8, 3] world
    corners_cam = corners @ global2cam[:3, :3].T + global2cam[:3, 3]
    image_rect = np.array([[0, 0], [w, 0], [w, h], [0, h]], np.float32) - 0.5
    order = np.argsort(-distance[near])  # far to near
    light = scene.light
    for idx in order:
        k = near[idx]
        pts = corners_cam[idx]
        if np.all(pts[:, 2] < NEAR_PLANE):
            continue
        c, s = math.cos(yaws[k]), math.sin(yaws[k])
        R_box = np.array([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]])
        base = objs.colour[k]
        polygons, colours = [], []
        for face, normal in _FACES:
            n_world = R_box @ np.asarray(normal)
            n_cam = global2cam[:3, :3] @ n_world
            face_pts = pts[list(face)]
            if float(n_cam @ face_pts[0]) >= 0.0:  # any face point: the face is planar
                continue  # back face
            if np.any(face_pts[:, 2] < NEAR_PLANE):
                face_pts = _clip_near(face_pts)
                if len(face_pts) < 3:
                    continue
            if renderer.model != "pinhole":
                face_pts = _subdivide(face_pts, 6)
            uv = renderer.project(cam, face_pts)
            shade = 0.5 + 0.5 * max(0.0, float(n_world @ light))
            colour = base * shade
            if normal[0] > 0:
                colour = 0.6 * colour + 0.4 * 255.0  # lighter front: the heading shows
            elif normal[0] < 0:
                colour = 0.55 * colour
            polygons.append(uv)
            colours.append(colour)
        if not polygons:
            continue
        hull = cv2.convexHull(np.concatenate(polygons).astype(np.float32))
        area, _ = cv2.intersectConvexConvex(hull, image_rect)
        if area <= 0:
            continue
        projected_px[k] += area
        for uv, colour in zip(polygons, colours, strict=True):
            poly = np.round(uv * 16).astype(np.int32)
            if renderer.model != "pinhole":
                poly = cv2.convexHull(poly)
            cv2.fillConvexPoly(image, poly, colour.tolist(), cv2.LINE_8, 4)
            cv2.fillConvexPoly(ids, poly, int(k) + 1, cv2.LINE_8, 4)


def _subdivide(poly: np.ndarray, pieces: int) -> np.ndarray:
    """Polygon `[V, 3]` with every edge split into `pieces` (curved edges under distortion)."""
    out = []
    for i in range(len(poly)):
        a, b = poly[i], poly[(i + 1) % len(poly)]
        for t in np.arange(pieces) / pieces:
            out.append(a + t * (b - a))
    return np.asarray(out)


# ---------------------------------------------------------------- generation
def _generate_scene_worker(args) -> dict:
    (root, seed, index, config, formats, rays, waymo_split) = args
    from bevjax.data import mcap_io, nuscenes, waymo

    scene = make_scene(seed, index, config)
    renderer = Renderer(scene.rig, rays)
    samples = []
    mcap_writer = None
    if "mcap" in formats:
        os.makedirs(os.path.join(root, "mcap"), exist_ok=True)
        mcap_writer = mcap_io.SceneMcapWriter(
            os.path.join(root, "mcap", f"{scene.name}.mcap"),
            scene,
            num_samples=len(scene.sample_times),
        )
    waymo_writer = None
    if "waymo" in formats:
        waymo_writer = waymo.SceneWaymoWriter(root, waymo_split, scene)
    for k in range(len(scene.sample_times)):
        rendered = render_sample(scene, k, renderer)
        jpegs = [encode_jpeg(img, config.jpeg_quality) for img in rendered.images]
        if "nuscenes" in formats:
            nuscenes.write_sample_images(root, scene, rendered, jpegs)
        if mcap_writer is not None:
            mcap_writer.write_sample(k, rendered, jpegs)
        if waymo_writer is not None:
            waymo_writer.write_sample(k, rendered, jpegs)
        rendered.images = []
        samples.append(rendered)
    if mcap_writer is not None:
        mcap_writer.close()
    if waymo_writer is not None:
        waymo_writer.close()
    return {"scene": _scene_summary(scene), "samples": samples}


def _scene_summary(scene: Scene) -> dict:
    """What the table writer needs of a scene (picklable, no texture)."""
    return {
        "name": scene.name,
        "index": scene.index,
        "seed": scene.seed,
        "rig": scene.rig,
        "lidar2ego": scene.lidar2ego,
        "labels": scene.objects.label,
    }


def generate_synthetic(
    root: str,
    num_scenes: int = 10,
    samples_per_scene: int = 40,
    scale: float = 0.25,
    seed: int = 0,
    formats: Sequence[str] = ("nuscenes", "mcap"),
    *,
    workers: int | None = None,
    config: WorldConfig | None = None,
    progress: Callable[[int, int], None] | None = None,
) -> dict:
    """Write a synthetic dataset under `root`; returns a summary (scenes, seconds).

    Layout: nuScenes tables `root/v1.0-synthetic/*.json` and JPEGs `root/samples/CAM_*/`
    ('nuscenes'), one MCAP file per scene `root/mcap/scene-NNNN.mcap` ('mcap'), one Waymo
    v2 context per scene `root/{training,validation}/<component>/scene-NNNN.parquet`
    ('waymo', `waymo.SceneWaymoWriter`: the same JPEGs of five cameras, CAM_BACK
    dropped), and `root/splits.json` (the deterministic split by scene: last 20 % of
    scenes = val; the Waymo split folders follow it). `root/synthetic_world.json`, written
    last, records the seed, the world settings and the formats.

    Args:
      workers: processes rendering scenes in parallel (default: min(scenes, CPUs), or 1
        for small sets).
      config: world settings; `scale` and `samples_per_scene` override its fields.
      progress: called with (scenes done, scenes total) after each scene.
    """
    formats = tuple(formats)
    unknown = set(formats) - set(FORMATS)
    if unknown or not formats:
        raise ValueError(f"formats must be a non-empty subset of {FORMATS}, got {formats}")
    if num_scenes < 1 or samples_per_scene < 1:
        raise ValueError(
            "need num_scenes >= 1 and samples_per_scene >= 1, "
            f"got {num_scenes}, {samples_per_scene}"
        )
    config = dataclasses.replace(
        config or WorldConfig(), image_scale=scale, samples_per_scene=samples_per_scene
    )
    if "nuscenes" in formats and config.distortion_model.lower() not in ("pinhole", "", "none"):
        raise ValueError(
            "nuScenes tables hold only pinhole intrinsics: write distorted cameras "
            "(config.distortion_model) with formats=('mcap',)"
        )
    if "waymo" in formats and config.distortion_model.lower() not in (
        "pinhole",
        "",
        "none",
        "plumb_bob",
    ):
        raise ValueError(
            "Waymo v2 calibrations hold the plumb_bob model only: write "
            f"config.distortion_model={config.distortion_model!r} without 'waymo'"
        )
    start = time.perf_counter()
    os.makedirs(root, exist_ok=True)
    rig = poses.nuscenes_like_rig(scale)
    rig["D"] = np.asarray(config.distortion, np.float64)
    rig["model"] = config.distortion_model
    rays = camera_rays(rig)
    # The split is by scene name alone, so the Waymo contexts can go to their split folder
    # as they are written.
    names = [scene_name(i) for i in range(num_scenes)]
    val = set(deterministic_split(names)["val"])
    jobs = [
        (root, seed, i, config, formats, rays, "val" if names[i] in val else "train")
        for i in range(num_scenes)
    ]
    if workers is None:
        # Starting a process (and importing JAX in it) costs seconds: small sets run inline.
        small = num_scenes * samples_per_scene * scale**2 < 4.0
        workers = 1 if small else min(num_scenes, os.cpu_count() or 1)
    results = []
    if workers <= 1:
        for i, job in enumerate(jobs):
            results.append(_generate_scene_worker(job))
            if progress:
                progress(i + 1, num_scenes)
    else:
        if multiprocessing.parent_process() is not None:
            raise RuntimeError(
                "generate_synthetic(workers > 1) was called while a worker process imported "
                "the main module: call it under `if __name__ == '__main__':`"
            )
        # spawn: the parent has initialised JAX, which does not survive a fork.
        context = multiprocessing.get_context("spawn")
        try:
            with concurrent.futures.ProcessPoolExecutor(workers, mp_context=context) as pool:
                for i, result in enumerate(pool.map(_generate_scene_worker, jobs)):
                    results.append(result)
                    if progress:
                        progress(i + 1, num_scenes)
        except concurrent.futures.process.BrokenProcessPool as e:
            raise RuntimeError(
                "a synthetic-data worker process died; if this was started from a script, "
                "call generate_synthetic under `if __name__ == '__main__':` (or workers=1)"
            ) from e
    if "nuscenes" in formats:
        from bevjax.data import nuscenes

        nuscenes.write_tables(root, SYNTHETIC_VERSION, results)
    split = deterministic_split([r["scene"]["name"] for r in results])
    with open(os.path.join(root, "splits.json"), "w") as f:
        json.dump({SYNTHETIC_VERSION: split, "mcap": split}, f, indent=1)
    # What rebuilds the world (for BEV segmentation ground truth of any frame).
    with open(os.path.join(root, WORLD_FILE), "w") as f:
        world = {"seed": seed, "num_scenes": num_scenes, "config": dataclasses.asdict(config)}
        world["world_version"] = WORLD_VERSION
        json.dump({**world, "formats": list(formats)}, f)
    return {
        "root": root,
        "scenes": num_scenes,
        "samples": num_scenes * samples_per_scene,
        "images": num_scenes * samples_per_scene * 6,
        "seconds": time.perf_counter() - start,
        "split": split,
    }


class SegmentationSource:
    """A frame source of a generated synthetic dataset whose frames also carry
    `gt_seg [5, H, W] uint8` (`SegmentationLookup` on the frame's scene, time and
    bev2global; SEG_CLASSES order, row = y, column = x of the BEV frame).

    Everything else (len, scene_ids, ...) is the wrapped source's. The masks travel with
    the frame through the transforms (`transforms.flip_rig` mirrors them with the world).
    """

    def __init__(
        self,
        source,
        root: str,
        bev_hw: tuple[int, int],
        pc_range: Sequence[float] = PC_RANGE,
    ):
        self.source = source
        self.lookup = SegmentationLookup(root)
        self.bev_hw = (int(bev_hw[0]), int(bev_hw[1]))
        self.pc_range = tuple(float(v) for v in pc_range)

    def __len__(self) -> int:
        return len(self.source)

    def __getitem__(self, index: int) -> dict:
        frame = dict(self.source[index])
        frame["gt_seg"] = self.lookup(frame, self.bev_hw, self.pc_range)
        return frame

    def __getattr__(self, name: str):
        if name == "source":  # not set yet (unpickling): no recursion
            raise AttributeError(name)
        return getattr(self.source, name)
