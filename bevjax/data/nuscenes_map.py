"""The nuScenes map expansion (v1.3) as BEV segmentation masks (numpy + opencv only).

Layout on disk, as the devkit's `NuScenesMap` reads it:
`<map_root>/maps/expansion/<location>.json`, one file per `log.location`
('boston-seaport', 'singapore-onenorth', 'singapore-hollandvillage',
'singapore-queenstown'). Each file is one JSON object with a string 'version' (the
devkit refuses maps below '1.3'; a file without one is 1.0) and the layers read here:
  node:  [{token, x, y}]  global coordinates (m);
  line:  [{token, node_tokens}];
  polygon: [{token, exterior_node_tokens, holes: [{node_tokens}]}];
  drivable_area: [{token, polygon_tokens}];
  road_divider, lane_divider: [{token, line_token}];
  ped_crossing: [{token, polygon_token}].

`load_map_expansion(map_root, location)` turns one file into a `MapExpansion` of numpy
vertex arrays (what grain workers receive, without the JSON); `map_masks` rasterises its
road / lane / ped_crossing channels on any BEV grid and `segmentation_masks` adds the
car / vehicles box footprints: `gt_seg [5, H, W] uint8` in SEG_CLASSES order, exactly
the layout of the synthetic world's masks (the shared rasteriser of `common`).

This is its own file (not part of `nuscenes.py`) because the map expansion is its own
file format with its own validation and geometry, used by the nuScenes reader only when
a segmentation head asks for masks.
"""

from __future__ import annotations

import dataclasses
import os
from collections.abc import Sequence

import numpy as np

from bevjax import poses
from bevjax.data.common import (
    DataFormatError,
    bev_pixel_mapper,
    draw_polylines,
    fill_convex_polygons,
    fill_polygons_with_holes,
    read_json,
)

MIN_MAP_VERSION = (1, 3)
MAP_LAYERS = ("node", "line", "polygon", "drivable_area", "road_divider", "lane_divider")
MAP_LAYERS += ("ped_crossing",)
# Dividers are drawn this many cells wide on every grid (the paper's 'lane' class).
LANE_THICKNESS_CELLS = 2
# The LSS evaluation setting (Philion and Fidler 2020; the BEVFormer appendix's map
# segmentation follows it): 200 x 200 cells of 0.5 m over [-50, 50] m in the ego frame.
LSS_BEV_HW = (200, 200)
LSS_PC_RANGE = (-50.0, -50.0, -5.0, 50.0, 50.0, 3.0)

Polygon = tuple[np.ndarray, list[np.ndarray]]  # exterior [V, 2], holes [[V_k, 2]] (global)


@dataclasses.dataclass
class MapExpansion:
    """One location's map layers as global (x, y) vertex arrays.

    drivable_area / ped_crossing: polygons (exterior `[V, 2]`, holes); dividers: the
    road_divider and lane_divider lines `[V, 2]`. `*_bounds [K, 4]` are each feature's
    (x_min, y_min, x_max, y_max), for culling to a frame's view.
    """

    location: str
    path: str
    drivable_area: list[Polygon]
    dividers: list[np.ndarray]
    ped_crossing: list[Polygon]
    drivable_area_bounds: np.ndarray
    dividers_bounds: np.ndarray
    ped_crossing_bounds: np.ndarray


def map_expansion_path(map_root: str, location: str) -> str:
    """`<map_root>/maps/expansion/<location>.json` (the devkit's layout)."""
    return os.path.join(map_root, "maps", "expansion", f"{location}.json")


def _parse_version(path: str, value) -> tuple[int, ...]:
    try:
        return tuple(int(p) for p in str(value).split("."))
    except ValueError:
        raise DataFormatError(
            f"{path}: map version {value!r} is not a version number like '1.3'"
        ) from None


def load_map_expansion(map_root: str, location: str) -> MapExpansion:
    """Read and check the map of `location` under `map_root` (see the module docstring).

    A missing file, a version below 1.3, a missing layer or field, or a token that names
    no record raises `DataFormatError` naming the file (and the location, layer, record).
    """
    path = map_expansion_path(map_root, location)
    if not os.path.isfile(path):
        raise DataFormatError(
            f"missing nuScenes map expansion {path} for location {location!r} "
            "(set config.data.map_root to the directory holding maps/expansion/)"
        )
    data = read_json(path, dict, "a JSON object (a nuScenes map expansion)")
    version = data.get("version", "1.0")  # the devkit: a map without a version is 1.0
    if _parse_version(path, version) < MIN_MAP_VERSION:
        raise DataFormatError(
            f"{path}: map version {version} is outdated, expected >= 1.3 (download the map "
            "expansion v1.3 from nuscenes.org)"
        )
    for layer in MAP_LAYERS:
        if not isinstance(data.get(layer), list):
            raise DataFormatError(f"{path}: no layer {layer!r} (a JSON list of records)")
    reader = _MapReader(path, data)
    drivable = [
        reader.polygon(token, f"drivable_area {rec.get('token')!r}")
        for rec in data["drivable_area"]
        for token in reader.field("drivable_area", rec, "polygon_tokens")
    ]
    dividers = [
        reader.line(reader.field(layer, rec, "line_token"), f"{layer} {rec.get('token')!r}")
        for layer in ("road_divider", "lane_divider")
        for rec in data[layer]
    ]
    crossings = [
        reader.polygon(
            reader.field("ped_crossing", rec, "polygon_token"), f"ped_crossing {rec.get('token')!r}"
        )
        for rec in data["ped_crossing"]
    ]
    return MapExpansion(
        location=location,
        path=path,
        drivable_area=drivable,
        dividers=dividers,
        ped_crossing=crossings,
        drivable_area_bounds=_bounds([p[0] for p in drivable]),
        dividers_bounds=_bounds(dividers),
        ped_crossing_bounds=_bounds([p[0] for p in crossings]),
    )


def _bounds(shapes: Sequence[np.ndarray]) -> np.ndarray:
    """(x_min, y_min, x_max, y_max) `[K, 4]` of each `[V, 2]` shape."""
    if not shapes:
        return np.zeros((0, 4))
    return np.stack([np.r_[s.min(axis=0), s.max(axis=0)] for s in shapes])


class _MapReader:
    """Token lookups of one map file whose errors name the file, layer and record."""

    def __init__(self, path: str, data: dict):
        self.path = path
        self.records = {
            layer: {r["token"]: r for r in data[layer] if isinstance(r, dict) and "token" in r}
            for layer in ("line", "polygon")
        }
        self.xy: dict[str, tuple[float, float]] = {}
        for node in data["node"]:
            try:
                self.xy[node["token"]] = (float(node["x"]), float(node["y"]))
            except (KeyError, TypeError, ValueError):
                raise DataFormatError(
                    f"{path}: node {node!r} is not a record with a token and numbers x, y"
                ) from None

    def field(self, layer: str, record, key: str):
        if not isinstance(record, dict) or key not in record:
            token = record.get("token") if isinstance(record, dict) else record
            raise DataFormatError(f"{self.path}: {layer} record {token!r} has no field {key!r}")
        return record[key]

    def get(self, layer: str, token: str, referrer: str) -> dict:
        record = self.records[layer].get(token)
        if record is None:
            raise DataFormatError(
                f"{self.path}: no {layer} record with token {token!r} (referenced by {referrer})"
            )
        return record

    def vertices(self, tokens, referrer: str) -> np.ndarray:
        """`[V, 2]` global (x, y) of node `tokens`."""
        if not isinstance(tokens, list):
            raise DataFormatError(
                f"{self.path}: {referrer} has node tokens {tokens!r}, expected a list"
            )
        bad = next((t for t in tokens if not isinstance(t, str) or t not in self.xy), None)
        if bad is not None:
            raise DataFormatError(
                f"{self.path}: no node with token {bad!r} (referenced by {referrer})"
            )
        return np.asarray([self.xy[t] for t in tokens], np.float64).reshape(-1, 2)

    def line(self, token: str, referrer: str) -> np.ndarray:
        record = self.get("line", token, referrer)
        return self.vertices(self.field("line", record, "node_tokens"), f"line {token!r}")

    def polygon(self, token: str, referrer: str) -> Polygon:
        record = self.get("polygon", token, referrer)
        ref = f"polygon {token!r}"
        exterior = self.vertices(self.field("polygon", record, "exterior_node_tokens"), ref)
        holes = [
            self.vertices(self.field("polygon hole", hole, "node_tokens"), ref)
            for hole in self.field("polygon", record, "holes")
        ]
        return exterior, [h for h in holes if len(h)]  # the devkit drops empty holes


def _grid_bounds(bev2global: np.ndarray, pc_range: Sequence[float], margin: float) -> np.ndarray:
    """The global (x_min, y_min, x_max, y_max) of the grid's corners, widened by margin."""
    x0, y0, _, x1, y1, _ = pc_range
    corners = np.array([[x0, y0], [x1, y0], [x1, y1], [x0, y1]], np.float64)
    world = corners @ bev2global[:2, :2].T + bev2global[:2, 3]
    return np.r_[world.min(axis=0) - margin, world.max(axis=0) + margin]


def _in_view(bounds: np.ndarray, view: np.ndarray) -> np.ndarray:
    """Which features `[K]` bool have bounds `[K, 4]` overlapping the box `view [4]`."""
    return (
        (bounds[:, 0] <= view[2])
        & (bounds[:, 2] >= view[0])
        & (bounds[:, 1] <= view[3])
        & (bounds[:, 3] >= view[1])
    )


def map_masks(
    expansion: MapExpansion,
    bev2global: np.ndarray,
    bev_hw: tuple[int, int],
    pc_range: Sequence[float],
) -> np.ndarray:
    """Road, lane, ped_crossing masks `[3, H, W] uint8` (0 / 1) on an explicit grid.

    The grid is `bev_hw` = (H, W) cells over `pc_range` in the frame of `bev2global
    [4, 4]` (frame -> global): the model's BEV grid (`model.bev_hw`, `model.pc_range`,
    the frame's `bev2global`) or the LSS setting (`LSS_BEV_HW`, `LSS_PC_RANGE`, the
    ego2global pose). Row = y, column = x of that frame (`common.bev_pixel_mapper`).
    road: drivable_area polygons (holes empty); lane: road_divider + lane_divider lines
    `LANE_THICKNESS_CELLS` wide; ped_crossing: its polygons.
    """
    bev2global = np.asarray(bev2global, np.float64)
    world_to_px = bev_pixel_mapper(bev2global, bev_hw, pc_range)
    view = _grid_bounds(bev2global, pc_range, margin=1.0)
    masks = np.zeros((3, int(bev_hw[0]), int(bev_hw[1])), np.uint8)

    def polygons(items, bounds):
        keep = np.flatnonzero(_in_view(bounds, view))
        return [(world_to_px(items[k][0]), [world_to_px(h) for h in items[k][1]]) for k in keep]

    fill_polygons_with_holes(
        masks[0], polygons(expansion.drivable_area, expansion.drivable_area_bounds), 1
    )
    lines = [
        world_to_px(expansion.dividers[k])
        for k in np.flatnonzero(_in_view(expansion.dividers_bounds, view))
    ]
    draw_polylines(masks[1], lines, 1, LANE_THICKNESS_CELLS)
    fill_polygons_with_holes(
        masks[2], polygons(expansion.ped_crossing, expansion.ped_crossing_bounds), 1
    )
    return masks


def box_footprints(
    translation: np.ndarray, size_wlh: np.ndarray, rotation_wxyz: np.ndarray
) -> np.ndarray:
    """Global footprints `[M, 4, 2]` of nuScenes boxes (centres `[M, 3]`, sizes `[M, 3]`
    w, l, h, rotations `[M, 4]` w, x, y, z; the length axis is the box's x axis)."""
    translation = np.asarray(translation, np.float64).reshape(-1, 3)
    yaw = poses.yaw_of(poses.quat_to_matrix(np.asarray(rotation_wxyz, np.float64)))
    boxes = np.concatenate(
        [translation, np.asarray(size_wlh, np.float64).reshape(-1, 3), yaw.reshape(-1, 1)], 1
    )
    return poses.bev_corners(boxes).reshape(-1, 4, 2)


def segmentation_masks(
    expansion: MapExpansion,
    footprints: np.ndarray,
    is_car: np.ndarray,
    bev2global: np.ndarray,
    bev_hw: tuple[int, int],
    pc_range: Sequence[float],
) -> np.ndarray:
    """`gt_seg [5, H, W] uint8` in SEG_CLASSES order (car, vehicles, road, lane,
    ped_crossing) on the grid of `map_masks`.

    footprints `[V, 4, 2]` global corners of the frame's vehicle.* boxes (`box_footprints`),
    is_car `[V]` bool: the vehicle.car ones (channel 0; all of them are channel 1).
    """
    world_to_px = bev_pixel_mapper(np.asarray(bev2global, np.float64), bev_hw, pc_range)
    masks = np.zeros((5, int(bev_hw[0]), int(bev_hw[1])), np.uint8)
    footprints_px = [world_to_px(f) for f in np.asarray(footprints).reshape(-1, 4, 2)]
    fill_convex_polygons(masks[1], footprints_px, 1)
    fill_convex_polygons(
        masks[0], [f for f, car in zip(footprints_px, is_car, strict=True) if car], 1
    )
    masks[2:] = map_masks(expansion, bev2global, bev_hw, pc_range)
    return masks
