"""Rasterization onto the BEV grid: LiDAR channels, boxes, the drivable map, flow targets.

Every metre <-> cell conversion goes through :class:`~v2xwam_lite.geometry.BEVGrid`.
Rasters are numpy arrays indexed ``[i, j]`` (i along x, j along y, docs/DESIGN.md section 3).

Polygons are filled with OpenCV ``fillPoly`` on continuous cell coordinates. OpenCV's
pixel ``(col, row)`` is our ``(j, i)`` and its pixel centres sit on integers, so a
continuous cell coordinate ``c`` becomes the pixel coordinate ``c - 0.5``. ``fillPoly``
rounds each scan line's ends outwards (it fills pixels up to half a pixel outside the
polygon), so for boxes it only proposes cells: a box covers the cells whose centre lies
inside it, and the cell holding a box's centre is always marked, so a pedestrian smaller
than a cell still occupies one cell. Map polygons likewise cover the cells whose centre
lies inside them.
"""
from __future__ import annotations

import math

import cv2
import numpy as np

from ..config import GridConfig
from ..geometry import BEVGrid, Transform3D, box_corners_2d, points_in_boxes_2d, points_in_polygon

_SHIFT = 8                # fillPoly fixed-point fraction bits: 1/256 of a cell
_SCALE = float(1 << _SHIFT)


def as_grid(grid: GridConfig | BEVGrid | None) -> BEVGrid:
    """Accept a GridConfig, a BEVGrid or None (the paper grid) and return a BEVGrid."""
    if grid is None:
        return BEVGrid()
    if isinstance(grid, BEVGrid):
        return grid
    if isinstance(grid, GridConfig):
        return BEVGrid(grid)
    raise TypeError(f"grid must be a GridConfig or BEVGrid, got {type(grid).__name__}")


# --------------------------------------------------------------------------- LiDAR channels
def points_to_bev(points: np.ndarray, grid: GridConfig | BEVGrid | None = None) -> np.ndarray:
    """LiDAR points -> the three BEV channels of docs/DESIGN.md section 3.

    Channel 0 occupancy (1 where any point falls in the cell), channel 1 normalized
    maximum height ``(z_max - z_min_range) / (z_max_range - z_min_range)`` (0 where
    empty), channel 2 log-normalized density ``log(1 + n) / log(1 + n_ref)`` clipped to 1
    with ``n_ref = GridConfig.density_ref``. Only points inside the x, y and z ranges count
    (x in [x_min, x_max), y in [y_min, y_max), z in [z_min, z_max]).

    Args:
        points: (N, >=3) x, y, z (metres, ego frame); extra columns are ignored.
        grid: the BEV grid.
    Returns:
        (3, nx, ny) float32.
    """
    g = as_grid(grid)
    pts = np.asarray(points)
    if pts.ndim != 2 or pts.shape[1] < 3:
        raise ValueError(f"points must be (N, >=3), got shape {pts.shape}")
    x, y, z = (pts[:, k].astype(np.float64) for k in range(3))
    i, j, inside = g.cell_index(x, y)
    keep = inside & (z >= g.z_min) & (z <= g.z_max)
    flat = i[keep] * g.ny + j[keep]                                        # (M,) cell ids
    z_norm = (z[keep] - g.z_min) / (g.z_max - g.z_min)                     # (M,) in [0, 1]
    count = np.bincount(flat, minlength=g.nx * g.ny)                       # (nx*ny,)
    height = np.zeros(g.nx * g.ny)
    np.maximum.at(height, flat, z_norm)                                    # max over each cell's points
    density = np.minimum(np.log1p(count) / math.log1p(g.cfg.density_ref), 1.0)
    bev = np.stack([count > 0, height, density]).astype(np.float32)        # (3, nx*ny)
    return bev.reshape(3, g.nx, g.ny)


# --------------------------------------------------------------------------- boxes
def _as_boxes(boxes) -> np.ndarray:
    b = np.asarray(boxes, dtype=np.float64)
    if b.size == 0:
        return np.zeros((0, 5))
    if b.ndim != 2 or b.shape[1] < 5:
        raise ValueError(f"boxes must be (N, 5) x, y, length, width, yaw; got shape {b.shape}")
    return b[:, :5]


def _pixel_coords(g: BEVGrid, x, y) -> np.ndarray:
    """Metric points (...) -> OpenCV pixel coordinates (..., 2) ordered (col, row) = (j, i)."""
    ci, cj = g.metric_to_cell(x, y)
    return np.stack([cj - 0.5, ci - 0.5], axis=-1)


def _fill(canvas: np.ndarray, polygon_px: np.ndarray, value: float) -> None:
    """Fill one polygon given in float pixel coordinates (P, 2) into ``canvas`` in place."""
    pts = np.round(polygon_px * _SCALE).astype(np.int32)[None]            # (1, P, 2) fixed point
    cv2.fillPoly(canvas, pts, color=float(value), lineType=cv2.LINE_8, shift=_SHIFT)


def _proposed_cells(g: BEVGrid, px: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Cells (i, j) that ``fillPoly`` fills for a polygon in pixel coordinates (P, 2).

    The polygon is filled into a small window around its bounding box, then shifted back.
    ``fillPoly`` rounds each scan line's ends outwards, so these cells are a superset of
    the cells whose centre lies inside the polygon.
    """
    lo = np.maximum(np.floor(px.min(0)).astype(int) - 1, 0)               # (col, row)
    hi = np.minimum(np.ceil(px.max(0)).astype(int) + 2, [g.ny, g.nx])
    if np.any(hi <= lo):
        return np.zeros(0, np.int64), np.zeros(0, np.int64)
    window = np.zeros((hi[1] - lo[1], hi[0] - lo[0]), dtype=np.uint8)     # (rows, cols)
    _fill(window, px - lo, 1)
    ii, jj = np.nonzero(window)
    return ii + lo[1], jj + lo[0]


def _box_cells(g: BEVGrid, box: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Cells (i, j) whose centre lies inside one box (5,): fillPoly proposes, a centre test keeps."""
    corners = box_corners_2d(*box)                                         # (4, 2) metres
    ii, jj = _proposed_cells(g, _pixel_coords(g, corners[:, 0], corners[:, 1]))
    cx, cy = g.cell_to_metric(ii + 0.5, jj + 0.5)
    inside = points_in_boxes_2d(cx, cy, *(np.array([v]) for v in box))[:, 0]
    return ii[inside], jj[inside]


def _polygon_cells(g: BEVGrid, poly_ego: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Cells (i, j) whose centre lies inside a (possibly non-convex) ego-frame polygon (P, 2)."""
    ii, jj = _proposed_cells(g, _pixel_coords(g, poly_ego[:, 0], poly_ego[:, 1]))
    cx, cy = g.cell_to_metric(ii + 0.5, jj + 0.5)
    inside = points_in_polygon(cx, cy, poly_ego)
    return ii[inside], jj[inside]


def box_id_raster(boxes, grid: GridConfig | BEVGrid | None = None) -> np.ndarray:
    """Index of the box covering each cell (-1 where none); later boxes win overlaps.

    Args:
        boxes: (N, 5) x, y, length, width, yaw in ego metres / radians.
        grid: the BEV grid.
    Returns:
        (nx, ny) int64.
    """
    g = as_grid(grid)
    b = _as_boxes(boxes)
    canvas = np.zeros((g.nx, g.ny), dtype=np.int64)                        # box index + 1
    for k in range(len(b)):
        ii, jj = _box_cells(g, b[k])
        canvas[ii, jj] = k + 1
    i, j, inside = g.cell_index(b[:, 0], b[:, 1])
    for k in np.flatnonzero(inside):                                       # centre cell always marked
        if canvas[i[k], j[k]] == 0:
            canvas[i[k], j[k]] = k + 1
    return canvas - 1


def rasterize_boxes(boxes, grid: GridConfig | BEVGrid | None = None, values=None) -> np.ndarray:
    """Rasterize oriented boxes: cells whose centre lies inside a box get its value.

    Args:
        boxes: (N, 5) x, y, length, width, yaw in ego metres / radians.
        grid: the BEV grid.
        values: optional (N,) value per box (default 1); later boxes win overlaps.
    Returns:
        (nx, ny) float32, 0 where no box.
    """
    ids = box_id_raster(boxes, grid)
    n = len(_as_boxes(boxes))
    vals = np.ones(n) if values is None else np.asarray(values, dtype=np.float64).reshape(-1)
    if len(vals) != n:
        raise ValueError(f"values has {len(vals)} entries for {n} boxes")
    table = np.concatenate([[0.0], vals]).astype(np.float32)               # id -1 -> 0
    return table[ids + 1]


# --------------------------------------------------------------------------- map
def _world_to_ego_xy(poly: np.ndarray, world_to_ego: Transform3D) -> np.ndarray:
    """World-frame polygon (P, 2) -> ego-frame (P, 2) metres.

    Map points carry no height; they are placed at the ego's own world height so that a
    slight roll or pitch of the ego pose does not shift them.
    """
    ego_z_world = world_to_ego.inverse().t[2]
    xyz = np.column_stack([poly[:, 0], poly[:, 1], np.full(len(poly), ego_z_world)])
    return world_to_ego.apply(xyz)[:, :2]


def map_polygons(map_data) -> list[np.ndarray]:
    """Drivable polygons of a MapData in world metres: lane areas, junctions, crosswalks.

    A lane's area is its left boundary followed by its reversed right boundary.
    """
    polys = []
    for lane in map_data.lanes:
        left, right = np.asarray(lane.left_boundary), np.asarray(lane.right_boundary)
        if len(left) and len(right):
            polys.append(np.concatenate([left[:, :2], right[::-1, :2]], axis=0))
    polys += [np.asarray(p)[:, :2] for p in map_data.junctions if len(p) >= 3]
    polys += [np.asarray(p)[:, :2] for p in map_data.crosswalks if len(p) >= 3]
    return [p.astype(np.float64) for p in polys if len(p) >= 3]


def drivable_raster(map_data, world_to_ego: Transform3D,
                    grid: GridConfig | BEVGrid | None = None) -> np.ndarray:
    """Drivable-area raster M_drv: lane areas, junction and crosswalk polygons filled.

    A cell is drivable when its centre lies inside any polygon. Each polygon is filled on
    its own (``fillPoly`` given several polygons at once uses the even-odd rule and would
    leave the overlap of two lanes empty).

    Args:
        map_data: a MapData (world frame, metres).
        world_to_ego: world -> current ego frame.
        grid: the BEV grid.
    Returns:
        (nx, ny) float32 in {0, 1}.
    """
    g = as_grid(grid)
    canvas = np.zeros((g.nx, g.ny), dtype=np.float32)
    for poly in map_polygons(map_data):
        ii, jj = _polygon_cells(g, _world_to_ego_xy(poly, world_to_ego))
        canvas[ii, jj] = 1.0
    return canvas


# --------------------------------------------------------------------------- flow
def rigid_flow(px, py, box_prev, box_now):
    """Backward displacement of points of a box moving rigidly from ``box_prev`` to ``box_now``.

    ``p_prev = c_prev + R_prev R_now^T (p - c_now)`` and the flow is ``V = p - p_prev``
    (docs/DESIGN.md section 3: V points from where the point was at tau-1 to where it is at tau).

    Args:
        px, py: (...) metric positions at the current step.
        box_prev, box_now: (5,) x, y, length, width, yaw.
    Returns:
        (vx, vy) arrays of the input shape, metres.
    """
    dyaw = box_prev[4] - box_now[4]                                        # R_prev R_now^T = Rz(dyaw)
    c, s = math.cos(dyaw), math.sin(dyaw)
    rx, ry = px - box_now[0], py - box_now[1]
    prev_x = box_prev[0] + c * rx - s * ry
    prev_y = box_prev[1] + s * rx + c * ry
    return px - prev_x, py - prev_y


def flow_targets(boxes_prev, boxes_now, matched, grid: GridConfig | BEVGrid | None = None):
    """Flow target V*_tau and its mask Gamma from boxes at tau-1 and tau.

    A cell covered by box ``k`` of ``boxes_now`` whose actor is box ``matched[k]`` of
    ``boxes_prev`` gets the rigid-motion flow of :func:`rigid_flow` at its centre; backward
    warping ``O_tau(p) = O_{tau-1}(p - V_tau(p))`` then moves occupancy forward.

    Args:
        boxes_prev: (M, 5) boxes at tau-1 (ego metres / radians).
        boxes_now: (N, 5) boxes at tau.
        matched: (N,) int index into ``boxes_prev`` of the same actor, -1 if unmatched.
        grid: the BEV grid.
    Returns:
        flow (2, nx, ny) float32 metres (dx, dy), zero where invalid; valid (nx, ny) bool.
    """
    g = as_grid(grid)
    prev, now = _as_boxes(boxes_prev), _as_boxes(boxes_now)
    matched = np.asarray(matched, dtype=np.int64).reshape(-1)
    if len(matched) != len(now):
        raise ValueError(f"matched has {len(matched)} entries for {len(now)} boxes")
    if np.any(matched >= len(prev)):
        raise ValueError(f"matched indexes box {matched.max()} of only {len(prev)} previous boxes")
    ids = box_id_raster(now, g)                                            # (nx, ny)
    cx, cy = g.cell_centers_np()                                           # (nx, ny) each
    flow = np.zeros((2, g.nx, g.ny), dtype=np.float32)
    valid = np.zeros((g.nx, g.ny), dtype=bool)
    for k in np.flatnonzero(matched >= 0):
        cells = ids == k
        if cells.any():
            vx, vy = rigid_flow(cx[cells], cy[cells], prev[matched[k]], now[k])
            flow[0][cells], flow[1][cells] = vx, vy
            valid |= cells
    return flow, valid
