"""BEV channels, box rasters, the drivable map and flow targets on analytic inputs."""
from __future__ import annotations

import math
from types import SimpleNamespace

import numpy as np
import pytest
import torch
import torch.nn.functional as F

from v2xwam_lite.config import GridConfig
from v2xwam_lite.data.raster import (
    box_id_raster,
    drivable_raster,
    flow_targets,
    points_to_bev,
    rasterize_boxes,
    rigid_flow,
)
from v2xwam_lite.geometry import BEVGrid, Transform3D, points_in_boxes_2d

# 1 m x 1 m cells: cell (i, j) spans x in [i - 10, i - 9), y in [j - 10, j - 9)
UNIT = GridConfig(x_min=-10.0, x_max=30.0, y_min=-10.0, y_max=10.0, z_min=-2.0, z_max=2.0,
                  nx=40, ny=20, density_ref=3.0)


# --------------------------------------------------------------------------- points_to_bev
def test_points_to_bev_known_channels():
    pts = np.array([
        [0.5, 0.5, -1.0, 7.0], [0.2, 0.9, 0.0, 7.0], [0.7, 0.1, 1.0, 7.0],  # cell (10, 10): 3 points
        [5.5, -3.5, -2.0, 0.0],                                           # cell (15, 6): 1 point at z_min
        [40.0, 0.0, 0.0, 0.0], [0.5, 0.5, 2.5, 0.0], [30.0, 0.0, 0.0, 0.0],  # outside x / z / x_max
        [0.5, -10.5, 0.0, 0.0],                                           # outside y
    ])
    bev = points_to_bev(pts, UNIT)
    assert bev.shape == (3, 40, 20) and bev.dtype == np.float32
    assert bev[:, 10, 10] == pytest.approx([1.0, (1.0 + 2.0) / 4.0, math.log(4) / math.log(4)])
    assert bev[:, 15, 6] == pytest.approx([1.0, 0.0, math.log(2) / math.log(4)])
    others = np.ones((40, 20), bool)
    others[10, 10] = others[15, 6] = False
    assert np.all(bev[:, others] == 0)


def test_points_to_bev_density_clips_and_grid_types_agree():
    pts = np.tile([[0.5, 0.5, 0.0]], (10, 1))                             # 10 points > n_ref = 3
    a, b = points_to_bev(pts, UNIT), points_to_bev(pts, BEVGrid(UNIT))
    assert a[2, 10, 10] == 1.0 and np.array_equal(a, b)
    with pytest.raises(ValueError, match="points"):
        points_to_bev(np.zeros((4, 2)), UNIT)


# --------------------------------------------------------------------------- boxes
def test_axis_aligned_box_covers_exact_cells():
    # x in [1, 4], y in [-1, 1]: cell centres x = 1.5, 2.5, 3.5 (i = 11..13), y = -0.5, 0.5 (j = 9, 10)
    r = rasterize_boxes([[2.5, 0.0, 3.0, 2.0, 0.0]], UNIT)
    expected = np.zeros((40, 20), np.float32)
    expected[11:14, 9:11] = 1.0
    assert np.array_equal(r, expected)


def test_rotated_box_areas_within_one_cell_perimeter():
    g = BEVGrid()                                                          # paper grid, non-square cells
    rng = np.random.default_rng(3)
    cell_area, cell_side = g.dx * g.dy, max(g.dx, g.dy)
    for _ in range(25):
        box = np.array([rng.uniform(-30, 80), rng.uniform(-30, 30), rng.uniform(2, 12),
                        rng.uniform(1.5, 3), rng.uniform(-math.pi, math.pi)])
        area = rasterize_boxes(box[None], g).sum() * cell_area
        perimeter = 2 * (box[2] + box[3])
        assert abs(area - box[2] * box[3]) <= perimeter * cell_side


def test_box_cells_are_those_with_centre_inside():
    g = BEVGrid()
    box = np.array([[20.0, 3.0, 8.0, 2.5, 0.6]])
    cx, cy = g.cell_centers_np()
    inside = points_in_boxes_2d(cx.ravel(), cy.ravel(), *box.T)[:, 0].reshape(g.shape)
    assert np.array_equal(rasterize_boxes(box, g) > 0, inside)


def test_small_box_keeps_its_centre_cell():
    r = rasterize_boxes([[0.5, 0.5, 0.3, 0.3, 0.4]], UNIT)                 # no cell centre inside
    assert r.sum() == 1.0 and r[10, 10] == 1.0


def test_box_id_raster_later_box_wins_and_values():
    boxes = [[2.5, 0.0, 3.0, 2.0, 0.0], [3.5, 0.0, 3.0, 2.0, 0.0]]         # overlap at i = 12, 13
    ids = box_id_raster(boxes, UNIT)
    assert set(np.unique(ids)) == {-1, 0, 1}
    assert np.all(ids[11, 9:11] == 0) and np.all(ids[12:15, 9:11] == 1)
    vals = rasterize_boxes(boxes, UNIT, values=[2.0, 5.0])
    assert vals[11, 9] == 2.0 and vals[14, 10] == 5.0 and vals.sum() == 2 * 2.0 + 6 * 5.0


def test_empty_and_out_of_grid_boxes():
    assert rasterize_boxes(np.zeros((0, 5)), UNIT).sum() == 0
    assert rasterize_boxes([[100.0, 100.0, 4.0, 2.0, 0.3]], UNIT).sum() == 0
    with pytest.raises(ValueError, match="boxes"):
        rasterize_boxes(np.zeros((2, 3)), UNIT)


# --------------------------------------------------------------------------- drivable map
def _lane(left, right):
    return SimpleNamespace(left_boundary=np.asarray(left, float), right_boundary=np.asarray(right, float))


def test_drivable_lane_and_junction_cells():
    # straight lane x in [0, 20], y in [-2, 2] (boundaries point the same way) and an
    # overlapping square junction x in [15, 25], y in [-5, 5] (overlap must stay filled)
    lane = _lane([[0, 2], [10, 2], [20, 2]], [[0, -2], [10, -2], [20, -2]])
    junction = np.array([[15, -5], [25, -5], [25, 5], [15, 5]], float)
    m = SimpleNamespace(lanes=[lane], junctions=[junction], crosswalks=[])
    r = drivable_raster(m, Transform3D.identity(), UNIT)
    expected = np.zeros((40, 20), np.float32)
    expected[10:30, 8:12] = 1.0                                            # lane
    expected[25:35, 5:15] = 1.0                                            # junction
    assert np.array_equal(r, expected)


def test_drivable_follows_world_to_ego_transform():
    # ego at world (100, 50) heading +90 deg: a world square ahead of it at (100, 60) lands at ego x = 10
    square = np.array([[98, 58], [102, 58], [102, 62], [98, 62]], float)
    m = SimpleNamespace(lanes=[], junctions=[], crosswalks=[square])
    ego_to_world = Transform3D.from_pose2d(100.0, 50.0, math.pi / 2, z=30.0)
    r = drivable_raster(m, ego_to_world.inverse(), UNIT)
    expected = np.zeros((40, 20), np.float32)
    expected[18:22, 8:12] = 1.0                                            # ego x in [8, 12], y in [-2, 2]
    assert np.array_equal(r, expected)


# --------------------------------------------------------------------------- flow
def test_translated_box_gives_its_displacement():
    prev = np.array([[2.0, 1.0, 4.0, 2.0, 0.3]])
    now = prev + np.array([[3.0, -1.0, 0, 0, 0]])
    flow, valid = flow_targets(prev, now, [0], UNIT)
    cells = rasterize_boxes(now, UNIT) > 0
    assert np.array_equal(valid, cells) and cells.sum() > 4
    assert np.allclose(flow[0][cells], 3.0, atol=1e-5) and np.allclose(flow[1][cells], -1.0, atol=1e-5)
    assert np.all(flow[:, ~cells] == 0)


def test_unmatched_box_is_invalid():
    prev = np.array([[2.0, 1.0, 4.0, 2.0, 0.0]])
    now = np.array([[5.0, 1.0, 4.0, 2.0, 0.0], [15.0, -5.0, 4.0, 2.0, 0.0]])
    flow, valid = flow_targets(prev, now, [0, -1], UNIT)
    assert np.array_equal(valid, box_id_raster(now, UNIT) == 0)
    assert np.all(flow[:, box_id_raster(now, UNIT) == 1] == 0)
    with pytest.raises(ValueError, match="matched"):
        flow_targets(prev, now, [0], UNIT)


def test_rigid_flow_maps_cells_into_previous_box():
    prev = np.array([5.0, 0.0, 4.5, 1.9, 0.0])
    now = np.array([7.0, 1.0, 4.5, 1.9, 0.5])                              # turned by 0.5 rad
    # the box centre moves with the centre; the front corner moves with the rotation
    vx, vy = rigid_flow(np.array([7.0]), np.array([1.0]), prev, now)
    assert (vx[0], vy[0]) == pytest.approx((2.0, 1.0))
    front = np.array([7.0 + 2.25 * math.cos(0.5)]), np.array([1.0 + 2.25 * math.sin(0.5)])
    vx, vy = rigid_flow(*front, prev, now)
    assert (front[0][0] - vx[0], front[1][0] - vy[0]) == pytest.approx((5.0 + 2.25, 0.0))


def _warp(occ: np.ndarray, flow: np.ndarray, grid: BEVGrid, mode: str) -> np.ndarray:
    """Backward warp O_tau(p) = O_{tau-1}(p - V(p)) with grid_sample via BEVGrid.sampling_grid."""
    v = torch.from_numpy(flow)[None]                                       # (1, 2, X, Y)
    sg = grid.sampling_grid(offset_x=-v[:, 0], offset_y=-v[:, 1])          # (1, X, Y, 2)
    src = torch.from_numpy(occ)[None, None]                                # (1, 1, X, Y)
    return F.grid_sample(src, sg, mode=mode, padding_mode="zeros", align_corners=False)[0, 0].numpy()


def test_warping_present_occupancy_reproduces_next_for_whole_cell_motion():
    g = BEVGrid()
    prev = np.array([[20.0 + 0.3, 4.0 + 0.2, 4.5, 1.9, 0.4], [60.0, -20.0, 10.0, 2.5, -1.0]])
    shift = np.array([3 * g.dx, -2 * g.dy, 0.0, 0.0, 0.0])                 # whole cells
    now = prev + shift
    occ_prev, occ_now = rasterize_boxes(prev, g), rasterize_boxes(now, g)
    flow, valid = flow_targets(prev, now, [0, 1], g)
    warped = _warp(occ_prev, flow, g, "bilinear")
    assert valid.sum() == occ_now.sum() > 0
    assert np.allclose(warped[valid], occ_now[valid], atol=1e-5)


def test_warping_present_occupancy_reproduces_interior_of_rotating_actor():
    g = BEVGrid()
    prev = np.array([[30.0, 2.0, 12.0, 3.0, 0.1]])
    now = np.array([[36.0, 4.0, 12.0, 3.0, 0.35]])                         # bus turning left
    flow, valid = flow_targets(prev, now, [0], g)
    warped = _warp(rasterize_boxes(prev, g), flow, g, "nearest")
    cx, cy = g.cell_centers_np()
    px, py = cx - flow[0], cy - flow[1]                                    # where each cell was
    # a cell whose source point lies at least half a cell diagonal inside the previous box reads 1
    margin = 0.5 * math.hypot(g.dx, g.dy)
    lon = (px - prev[0, 0]) * math.cos(0.1) + (py - prev[0, 1]) * math.sin(0.1)
    lat = -(px - prev[0, 0]) * math.sin(0.1) + (py - prev[0, 1]) * math.cos(0.1)
    deep = valid & (np.abs(lon) <= 6.0 - margin) & (np.abs(lat) <= 1.5 - margin)
    assert deep.sum() >= 0.4 * valid.sum()
    assert np.all(warped[deep] == 1.0)
