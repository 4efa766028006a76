"""Pictures of detections: boxes drawn on the six cameras and on the BEV next to the GT.

Host-side numpy + opencv. Boxes use the frame contract's layout `[M, 9]` (x, y, z centre,
w, l, h, yaw, vx, vy) in the BEV frame; the box length axis points along (cos yaw,
sin yaw). Cameras are drawn through the frame's `lidar2img` (BEV frame -> pixels), so
whatever transform the data applied is what the picture shows.
"""

from __future__ import annotations

from collections.abc import Sequence

import cv2
import numpy as np

from bevjax import poses
from bevjax.constants import PC_RANGE

# One colour per class (RGB), SPEC 6 order: car, truck, construction_vehicle, bus,
# trailer, barrier, motorcycle, bicycle, pedestrian, traffic_cone.
CLASS_COLOURS = (
    (255, 158, 0),
    (255, 99, 71),
    (233, 150, 70),
    (255, 69, 0),
    (255, 140, 0),
    (112, 128, 144),
    (255, 61, 99),
    (220, 20, 60),
    (0, 0, 230),
    (47, 79, 79),
)
GT_COLOUR = (0, 200, 0)
# The 12 edges of the corner order of `poses.box_corners` (bottom 0-3, top 4-7).
_EDGES = (
    (0, 1),
    (1, 2),
    (2, 3),
    (3, 0),
    (4, 5),
    (5, 6),
    (6, 7),
    (7, 4),
    (0, 4),
    (1, 5),
    (2, 6),
    (3, 7),
)


def draw_on_camera(
    image: np.ndarray,
    lidar2img: np.ndarray,
    boxes: np.ndarray,
    colours: Sequence[tuple[int, int, int]],
    thickness: int = 1,
) -> np.ndarray:
    """image [H, W, 3] uint8 RGB with the wireframes of `boxes [M, 9]` drawn through
    `lidar2img [4, 4]`; edges behind the camera are skipped, the front face is crossed."""
    out = np.ascontiguousarray(image.copy())
    corners = poses.box_corners(np.reshape(boxes, (-1, 9)))  # [M, 8, 3]
    if len(corners) == 0:
        return out
    homogeneous = np.concatenate([corners, np.ones(corners.shape[:2] + (1,))], -1)
    projected = homogeneous @ np.asarray(lidar2img, np.float64).T  # [M, 8, 4]
    depth = projected[..., 2]
    pixels = projected[..., :2] / np.maximum(depth, 1e-5)[..., None]
    height, width = out.shape[:2]
    for m in range(len(corners)):
        if not np.any(depth[m] > 0.1):
            continue
        colour = tuple(int(c) for c in colours[m])
        edges = list(_EDGES) + [(0, 7), (3, 4)]  # cross on the front face (corners 0, 3, 7, 4)
        for a, b in edges:
            if depth[m, a] <= 0.1 or depth[m, b] <= 0.1:
                continue
            pa, pb = pixels[m, a], pixels[m, b]
            if max(abs(pa).max(), abs(pb).max()) > 10 * (width + height):
                continue
            cv2.line(
                out,
                (int(pa[0]), int(pa[1])),
                (int(pb[0]), int(pb[1])),
                colour,
                thickness,
                cv2.LINE_AA,
            )
    return out


# Map classes (bevjax.constants.SEG_CLASSES) tinted under the boxes: road,
# lane, ped_crossing, vehicles (car is inside vehicles).
SEG_COLOURS = {2: (70, 70, 70), 3: (0, 160, 90), 4: (0, 170, 200), 1: (40, 60, 200)}


def bev_mask_view(mask: np.ndarray, size_px: int) -> np.ndarray:
    """A BEV grid [H, W] (row = y, column = x of the BEV frame, both increasing) as the
    top view's pixels [size_px, size_px] (x up, y left), nearest-neighbour."""
    view = np.asarray(mask).T[::-1, ::-1]
    return cv2.resize(
        np.ascontiguousarray(view), (size_px, size_px), interpolation=cv2.INTER_NEAREST
    )


def draw_bev(
    pred_boxes: np.ndarray,
    pred_labels: np.ndarray,
    gt_boxes: np.ndarray,
    pc_range: Sequence[float] = PC_RANGE,
    size_px: int = 512,
    seg: np.ndarray | None = None,
) -> np.ndarray:
    """A top view [size_px, size_px, 3] uint8: GT footprints in green, predictions in
    their class colours, ego at the centre, x up (forward), y left; with `seg`
    ([S, H, W] map probabilities) the cells at >= 0.5 tinted in SEG_COLOURS below."""
    canvas = np.full((size_px, size_px, 3), 30, np.uint8)
    if seg is not None:
        for index, colour in SEG_COLOURS.items():
            if index < len(seg):
                canvas[bev_mask_view(np.asarray(seg[index]) >= 0.5, size_px)] = colour
    x_min, y_min, _, x_max, y_max, _ = pc_range
    scale_x, scale_y = size_px / (x_max - x_min), size_px / (y_max - y_min)

    def to_px(xy: np.ndarray) -> np.ndarray:  # metres [..., 2] -> pixel (col, row)
        col = (y_max - xy[..., 1]) * scale_y
        row = (x_max - xy[..., 0]) * scale_x
        return np.stack([col, row], -1).round().astype(np.int32)

    for radius in (10, 20, 30, 40, 50):
        cv2.circle(canvas, tuple(to_px(np.zeros(2))), int(radius * scale_x), (60, 60, 60), 1)
    for boxes, colours, thickness in (
        (gt_boxes, [GT_COLOUR] * len(gt_boxes), 2),
        (pred_boxes, [CLASS_COLOURS[int(c) % 10] for c in pred_labels], 1),
    ):
        corners = poses.bev_corners(np.reshape(boxes, (-1, 9)))  # [M, 4, 2]
        for m in range(len(corners)):
            polygon = to_px(corners[m])
            cv2.polylines(canvas, [polygon], True, tuple(int(c) for c in colours[m]), thickness)
            front = to_px(corners[m, [0, 3]].mean(0))
            cv2.line(
                canvas,
                tuple(to_px(np.asarray(boxes[m][:2]))),
                tuple(front),
                tuple(int(c) for c in colours[m]),
                thickness,
            )
    ego = to_px(np.array([[2.0, 0.0], [-2.0, 1.0], [-2.0, -1.0]]))
    cv2.fillPoly(canvas, [ego], (255, 255, 255))
    return canvas


def detection_figure(
    frame: dict,
    boxes: np.ndarray,
    labels: np.ndarray,
    scores: np.ndarray,
    score_threshold: float = 0.3,
    camera_width: int = 400,
    pc_range: Sequence[float] = PC_RANGE,
    seg: np.ndarray | None = None,
) -> np.ndarray:
    """One frame's picture [H', W', 3] uint8 RGB: the six cameras (2 x 3: front left,
    front, front right / back left, back, back right; predictions in class colours, GT
    in green) and, to the right, the BEV (predictions vs GT).

    frame: one frame of the contract (`images [N, H, W, 3]`, `lidar2img [N, 4, 4]`,
    optional `gt_boxes [M, 9]`, `gt_labels [M]` with -1 padding); boxes [K, 9],
    labels [K], scores [K]: detections (those with score >= score_threshold are drawn);
    seg [S, H, W]: the map segmentation, tinted on the BEV (see `draw_bev`).
    """
    images = np.asarray(frame["images"])
    lidar2img = np.asarray(frame["lidar2img"], np.float64)
    keep = np.asarray(scores) >= score_threshold
    boxes, labels = np.asarray(boxes)[keep], np.asarray(labels)[keep]
    gt_boxes = np.zeros((0, 9))
    if "gt_boxes" in frame:
        gt_labels = np.asarray(frame.get("gt_labels", np.zeros(len(frame["gt_boxes"]))))
        gt_boxes = np.asarray(frame["gt_boxes"])[gt_labels >= 0]
    colours = [CLASS_COLOURS[int(c) % 10] for c in labels]
    tiles = []
    # nuScenes camera order (front, front right, front left, back, back left, back
    # right) laid out as a driver sees it: front left | front | front right on top.
    order = (2, 0, 1, 4, 3, 5) if images.shape[0] == 6 else range(images.shape[0])
    for cam in order:
        tile = draw_on_camera(images[cam], lidar2img[cam], gt_boxes, [GT_COLOUR] * len(gt_boxes))
        tile = draw_on_camera(tile, lidar2img[cam], boxes, colours, thickness=2)
        height = int(round(tile.shape[0] * camera_width / tile.shape[1]))
        tiles.append(cv2.resize(tile, (camera_width, height), interpolation=cv2.INTER_AREA))
    while len(tiles) % 3:
        tiles.append(np.zeros_like(tiles[0]))
    rows = [np.concatenate(tiles[i : i + 3], axis=1) for i in range(0, len(tiles), 3)]
    cameras = np.concatenate(rows, axis=0)
    bev = draw_bev(boxes, labels, gt_boxes, pc_range, size_px=cameras.shape[0], seg=seg)
    return np.concatenate([cameras, bev], axis=1)


def save_png(path: str, image: np.ndarray) -> None:
    """Write an RGB uint8 image as PNG (opencv wants BGR)."""
    if not cv2.imwrite(path, cv2.cvtColor(np.ascontiguousarray(image), cv2.COLOR_RGB2BGR)):
        raise OSError(f"could not write {path}")
