"""bevjax.poses.box_corners by hand; bevjax.viz: wireframes land where lidar2img projects them."""

import numpy as np

from bevjax import viz
from bevjax.poses import box_corners, nuscenes_like_rig


def test_box_corners_hand_computed():
    box = np.array([[1.0, 2.0, 1.0, 2.0, 4.0, 2.0, np.pi / 2, 0.0, 0.0]])  # length along +y
    corners = box_corners(box)[0]
    expected_footprint = {(2.0, 4.0), (0.0, 4.0), (0.0, 0.0), (2.0, 0.0)}
    assert {tuple(np.round(c[:2], 6)) for c in corners[:4]} == expected_footprint
    np.testing.assert_allclose(corners[0, :2], [0.0, 4.0], atol=1e-9)  # front-left first
    np.testing.assert_allclose(corners[:4, 2], 0.0)
    np.testing.assert_allclose(corners[4:, 2], 2.0)


def test_wireframe_drawn_at_projected_corners():
    """A front camera of the nuScenes-like rig (scaled): each visible corner's projected
    pixel is painted in the box colour."""
    rig = nuscenes_like_rig(0.1)
    lidar2img = rig["ego2img"][0]  # CAM_FRONT, ego frame
    height, width = rig["image_hw"]
    image = np.zeros((height, width, 3), np.uint8)
    box = np.array([[15.0, 0.5, 0.8, 2.0, 4.0, 1.6, 0.3, 0.0, 0.0]])
    drawn = viz.draw_on_camera(image, lidar2img, box, [(255, 0, 0)])
    corners = box_corners(box)[0]
    projected = np.concatenate([corners, np.ones((8, 1))], 1) @ lidar2img.T
    pixels = projected[:, :2] / projected[:, 2:3]
    for u, v in pixels:
        col, row = int(u), int(v)
        patch = drawn[max(row - 1, 0) : row + 2, max(col - 1, 0) : col + 2, 0]
        assert patch.max() > 100, (u, v)
    assert drawn[..., 1:].max() == 0  # only the box colour was used


def test_detection_figure_layout():
    rig = nuscenes_like_rig(0.1)
    height, width = rig["image_hw"]
    frame = {
        "images": np.zeros((6, height, width, 3), np.uint8),
        "lidar2img": rig["ego2img"],
        "gt_boxes": np.array([[10.0, 0.0, 0.8, 2.0, 4.0, 1.6, 0.0, 0.0, 0.0]] * 2),
        "gt_labels": np.array([0, -1]),
    }
    boxes = np.array([[10.5, 0.2, 0.8, 2.0, 4.0, 1.6, 0.1, 0.0, 0.0]])
    figure = viz.detection_figure(frame, boxes, np.array([0]), np.array([0.9]), camera_width=160)
    tile_height = int(round(height * 160 / width))
    assert figure.shape == (2 * tile_height, 3 * 160 + 2 * tile_height, 3)
    assert figure.dtype == np.uint8


def test_bev_masks_land_where_the_boxes_are_drawn():
    """A map cell at BEV (x, y) is tinted at the pixel `draw_bev` puts a box centre at
    (x, y): x up, y left, as the boxes."""
    bev_hw, size = (50, 50), 200
    cell = 102.4 / 50
    for x, y in ((40.0, 20.0), (-30.0, 10.0), (5.0, -45.0)):
        mask = np.zeros(bev_hw, bool)
        mask[int((y + 51.2) / cell), int((x + 51.2) / cell)] = True
        view = viz.bev_mask_view(mask, size)
        col, row = int((51.2 - y) * size / 102.4), int((51.2 - x) * size / 102.4)
        assert view[row, col], (x, y)
        assert view.sum() == (size // 50) ** 2
    seg = np.zeros((5, *bev_hw), np.float32)
    seg[2, 25, 25] = 0.9  # road under the ego
    canvas = viz.draw_bev(np.zeros((0, 9)), np.zeros(0), np.zeros((0, 9)), size_px=size, seg=seg)
    assert tuple(canvas[size // 2 - 2, size // 2 - 2]) == viz.SEG_COLOURS[2]  # x, y ~ +1 m
    assert tuple(canvas[size // 2 + 2, size // 2 + 10]) == (30, 30, 30)  # x, y ~ -1, -5 m
