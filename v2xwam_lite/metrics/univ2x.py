"""The UniV2X evaluation protocol, reproduced for a second measured row group of the report tables.

It follows UniV2X's planning metric, occupancy label generator and data converter: their 0.5 m
raster over [-50, 50] m, the unrotated ego footprint on it, box polygons with corners snapped to
the lattice, track gaps interpolated before rasterizing. :class:`UniV2XMetricAccumulator` lists
how it differs from the project's own protocol (:mod:`v2xwam_lite.metrics.protocol`); its
occupied IoU's ``avg`` pools the horizons.
"""
from __future__ import annotations

import math

import cv2
import numpy as np
import torch

from ..config import OCC_THRESHOLD, GridConfig
from ..geometry import (
    EGO_CENTER_AHEAD,
    EGO_LENGTH,
    EGO_WIDTH,
    BEVGrid,
    box_corners_2d,
    points_in_boxes_2d,
    wrap_angle,
)
from .base import DEFAULT_STEPS, _check_steps, _f64, _ratio, _shape, _table, horizon_label, transmission_cost

# The UniV2X / UniAD planning evaluation raster: 0.5 m cells over [-50, 50] m on both axes.
UNIV2X_RES = 0.5
UNIV2X_RANGE = 50.0
UNIV2X_CELLS = round(2 * UNIV2X_RANGE / UNIV2X_RES)                          # 200 along each axis
UNIV2X_GRID = GridConfig(x_min=-UNIV2X_RANGE, x_max=UNIV2X_RANGE, y_min=-UNIV2X_RANGE, y_max=UNIV2X_RANGE,
                         nx=UNIV2X_CELLS, ny=UNIV2X_CELLS)
# Their occupancy IoU is also reported on the central 30 x 30 m square (cells 70:130 of 200).
UNIV2X_NEAR = 30.0


def _univ2x_offsets(device) -> tuple[torch.Tensor, torch.Tensor]:
    """Cell indices covered by the unrotated footprint at the origin (cell centres inside)."""
    n = UNIV2X_CELLS
    centres = -UNIV2X_RANGE + (torch.arange(n, dtype=torch.float64, device=device) + 0.5) * UNIV2X_RES
    x_lo, x_hi = EGO_CENTER_AHEAD - EGO_LENGTH / 2, EGO_CENTER_AHEAD + EGO_LENGTH / 2
    ki = torch.nonzero((centres >= x_lo) & (centres <= x_hi)).flatten()
    kj = torch.nonzero(centres.abs() <= EGO_WIDTH / 2).flatten()
    gi, gj = torch.meshgrid(ki, kj, indexing="ij")
    return gi.flatten().double(), gj.flatten().double()                        # (F,), (F,)


def _univ2x_footprint_cells(traj) -> tuple[torch.Tensor, torch.Tensor]:
    """(B, T, F) x and y cell indices (float64) of the UniV2X footprint at each waypoint.

    The cells of the footprint at the origin are shifted by waypoint / 0.5 m, truncated to
    integer cells and clipped to the 200 x 200 lattice over [-50, 50] m.
    """
    oi, oj = _univ2x_offsets(traj.device)
    t = traj.double()
    ii = torch.floor(oi + t[..., 0, None] / UNIV2X_RES).clamp(0, UNIV2X_CELLS - 1)   # (B, T, F)
    jj = torch.floor(oj + t[..., 1, None] / UNIV2X_RES).clamp(0, UNIV2X_CELLS - 1)
    return ii, jj


def univ2x_footprint_collisions(traj, agents, agents_valid) -> torch.Tensor:
    """Collision check of the UniV2X (UniAD) planning evaluation, per step.

    The footprint is NOT rotated: the cells whose centres lie in the axis-aligned 4.084 x 1.85 m
    box (0.5 m ahead along +x) at the origin are shifted by waypoint / 0.5 m, truncated to
    integer cells and clipped to the 200 x 200 grid over [-50, 50] m; the step collides when any
    of those cells is occupied. Occupied cells are those whose centre lies inside a valid agent box
    (their own ground-truth raster, one row and column larger, is :func:`univ2x_box_raster`,
    tested against by :func:`univ2x_raster_collisions`).

    Args:
        traj: (B, T, 2) metres. agents: (B, T, N, 5). agents_valid: (B, T, N).
    Returns:
        (B, T) bool.
    """
    if agents.shape[2] == 0:
        return torch.zeros(traj.shape[:2], dtype=torch.bool, device=traj.device)
    ii, jj = _univ2x_footprint_cells(traj)
    cx, cy = -UNIV2X_RANGE + (ii + 0.5) * UNIV2X_RES, -UNIV2X_RANGE + (jj + 0.5) * UNIV2X_RES
    a = agents.double()
    inside = points_in_boxes_2d(cx, cy, a[..., 0], a[..., 1], a[..., 2], a[..., 3], a[..., 4])  # (B, T, F, N)
    return (inside & agents_valid.bool()[:, :, None, :]).any(-1).any(-1)


def interpolate_track_gaps(boxes, valid) -> tuple[torch.Tensor, torch.Tensor]:
    """Boxes of the steps a track misses between two of its annotated steps, interpolated linearly.

    UniV2X's data converter fills such gaps before anything is evaluated: the centre moves
    linearly in time between the two annotated steps around the gap, the yaw turns the shorter
    way, length and width are those of the earlier step. Steps before a track's first or after its
    last annotated step stay empty. The steps of a sample are equally spaced (0.5 s), so the
    interpolation weight is the step fraction.

    Args:
        boxes: (..., S, N, 5) x, y, length, width, yaw of N track slots at S steps.
        valid: (..., S, N) bool, the annotated entries.
    Returns:
        (boxes, valid) of the same shapes; filled entries are valid.
    """
    boxes = torch.as_tensor(boxes)
    valid = _shape(valid, tuple(boxes.shape[:-1]), "valid").bool().to(boxes.device)
    S = boxes.shape[-3]
    s = torch.arange(S, device=boxes.device)[:, None].expand(valid.shape)      # (..., S, N) step index
    prev = torch.where(valid, s, -1).cummax(dim=-2).values                     # last annotated step <= s
    nxt = torch.where(valid, s, S).flip(-2).cummin(dim=-2).values.flip(-2)     # first annotated step >= s
    gap = ~valid & (prev >= 0) & (nxt < S)
    p0 = boxes.gather(-3, prev.clamp(min=0)[..., None].expand(boxes.shape))   # (..., S, N, 5)
    p1 = boxes.gather(-3, nxt.clamp(max=S - 1)[..., None].expand(boxes.shape))
    r = ((s - prev) / (nxt - prev).clamp(min=1)).to(boxes.dtype)[..., None]    # (..., S, N, 1) in (0, 1)
    filled = torch.cat([p0[..., :2] + r * (p1[..., :2] - p0[..., :2]), p0[..., 2:4],
                        wrap_angle(p0[..., 4:] + r * wrap_angle(p1[..., 4:] - p0[..., 4:]))], -1)
    return torch.where(gap[..., None], filled, boxes), valid | gap


def univ2x_box_raster(boxes, valid, grid: GridConfig = UNIV2X_GRID) -> torch.Tensor:
    """Occupancy raster of the UniV2X ground truth: box polygons on their lattice, corners snapped to it.

    Each valid box's four corners are rounded to the nearest lattice point, (c - min) / cell as
    their label generator does, and the polygon through them is filled with ``cv2.fillPoly``,
    which includes the boundary: a box aligned with the lattice covers one row and one column
    past its +x and +y edges more than the cells whose centres lie inside it.

    Args:
        boxes: (..., N, 5) x, y, length, width, yaw, metres. valid: (..., N) bool.
        grid: the lattice (default: 0.5 m cells over [-50, 50] m on both axes).
    Returns:
        (..., nx, ny) bool, index i along x and j along y.
    """
    g = BEVGrid(grid)
    boxes = torch.as_tensor(boxes)
    valid = _shape(valid, tuple(boxes.shape[:-1]), "valid")
    lead, n = boxes.shape[:-2], boxes.shape[-2]
    m = math.prod(lead)
    b = _f64(boxes).reshape(m, n, 5)                                           # (M, N, 5)
    corners = box_corners_2d(b[..., 0], b[..., 1], b[..., 2], b[..., 3], b[..., 4])   # (M, N, 4, 2)
    ci, cj = g.metric_to_cell(corners[..., 0], corners[..., 1])
    pts = np.stack([np.round(cj), np.round(ci)], -1).astype(np.int32)         # cv2 points are (column, row)
    out = np.zeros((m, g.nx, g.ny), np.uint8)
    for a, k in zip(*np.nonzero(valid.detach().cpu().bool().reshape(m, n).numpy())):
        cv2.fillPoly(out[a], [pts[a, k]], 1)
    return torch.from_numpy(out.astype(bool)).reshape(*lead, g.nx, g.ny).to(boxes.device)


def univ2x_raster_collisions(traj, raster) -> torch.Tensor:
    """Box collision of the UniV2X evaluation: any cell of the unrotated footprint occupied, per step.

    Args:
        traj: (B, S, 2) waypoints, metres. raster: (B, S, 200, 200) bool occupancy on their lattice
            at the same steps (:func:`univ2x_box_raster`).
    Returns:
        (B, S) bool.
    """
    traj = _shape(traj, (None, None, 2), "traj")
    raster = _shape(raster, (*traj.shape[:2], UNIV2X_CELLS, UNIV2X_CELLS), "raster").bool().to(traj.device)
    ii, jj = _univ2x_footprint_cells(traj)                                     # (B, S, F)
    b = torch.arange(traj.shape[0], device=traj.device)[:, None, None]
    s = torch.arange(traj.shape[1], device=traj.device)[None, :, None]
    return raster[b, s, ii.long(), jj.long()].any(-1)


def univ2x_ground_truth(agents, agents_valid, steps=DEFAULT_STEPS) -> torch.Tensor:
    """UniV2X obstacle raster at the 1-based ``steps``: track gaps filled, then boxes rasterized.

    Args:
        agents: (B, T + 1, N, 5) boxes at steps 0 (present) .. T (batch key ``agents_univ2x``).
        agents_valid: (B, T + 1, N) bool.
    Returns:
        (B, len(steps), 200, 200) bool.
    """
    agents = _shape(agents, (None, None, None, 5), "agents_univ2x")
    _check_steps(steps, agents.shape[1] - 1)
    boxes, valid = interpolate_track_gaps(agents, agents_valid)
    idx = [int(s) for s in steps]                                              # step s sits at index s
    return univ2x_box_raster(boxes[:, idx], valid[:, idx])


def to_univ2x_lattice(x, grid: GridConfig) -> torch.Tensor:
    """A (..., X, Y) map on ``grid`` read at the UniV2X lattice cell centres (nearest cell, 0 outside).

    Returns:
        (..., 200, 200), the dtype of ``x``.
    """
    src, dst = BEVGrid(grid), BEVGrid(UNIV2X_GRID)
    x = _shape(x, (None,) * (x.dim() - 2) + (src.nx, src.ny), "map")
    cx, cy = dst.cell_centers(device=x.device, dtype=torch.float64)            # (200, 200)
    i, j, inside = src.cell_index(cx, cy)
    out = x[..., i.clamp(0, src.nx - 1), j.clamp(0, src.ny - 1)]
    return torch.where(inside, out, torch.zeros((), dtype=x.dtype, device=x.device))


class UniV2XL2Accumulator:
    """L2 error (m) of the waypoint AT each horizon, as UniV2X's planning metric computes it, over a split.

    An invalid waypoint adds zero error and its sample still counts in the mean (their mask
    multiplies the squared error and the sum is divided by the number of samples).
    """

    def __init__(self, steps=DEFAULT_STEPS, dt: float = 0.5):
        self.steps, self.dt = tuple(steps), dt
        self.err = np.zeros(len(self.steps))
        self.samples = 0

    def update(self, pred, gt, valid=None) -> "UniV2XL2Accumulator":
        """Add a batch. pred, gt: (B, T, 2) metres; valid: (B, T) bool (None: all valid)."""
        gt = _shape(gt, (None, None, 2), "gt")
        B, T = gt.shape[:2]
        pred = _shape(pred, (B, T, 2), "pred").to(gt.dtype)
        valid = torch.ones(B, T, dtype=torch.bool) if valid is None else _shape(valid, (B, T), "valid")
        _check_steps(self.steps, T)
        idx = [s - 1 for s in self.steps]
        err = torch.linalg.vector_norm(pred[:, idx] - gt[:, idx], dim=-1) * valid.bool().to(gt.device)[:, idx]
        self.err += _f64(err).sum(0)                                           # (S,)
        self.samples += B
        return self

    def compute(self) -> dict:
        """dict 1s/2s/3s/avg, metres (avg: mean of the horizons)."""
        return _table(dict(zip(self.steps, _ratio(self.err, self.samples))), self.steps, self.dt)


def univ2x_l2_error(pred, gt, valid=None, steps=DEFAULT_STEPS, dt: float = 0.5) -> dict:
    """L2 error of the waypoint AT each horizon (UniV2X), not averaged over steps 1..h.

    Args:
        pred, gt: (B, T, 2) metres. valid: (B, T) bool or None; an invalid waypoint adds zero
            error and its sample still counts, as in their code.
    Returns:
        dict ``"1s"``, ``"2s"``, ``"3s"``, ``"avg"`` (metres; avg: mean of the horizons).
    """
    return UniV2XL2Accumulator(steps, dt).update(pred, gt, valid).compute()


class UniV2XCollisionAccumulator:
    """Collision rate (%) of UniV2X's planning metric on their raster, per horizon, over a split.

    A sample collides at a horizon when a cell of the unrotated footprint at its waypoint is
    occupied and the footprint at the true waypoint is not (steps the true path collides at are
    not counted); every sample counts in the denominator.
    """

    def __init__(self, steps=DEFAULT_STEPS, dt: float = 0.5):
        self.steps, self.dt = tuple(steps), dt
        self.hits = np.zeros(len(self.steps))
        self.samples = 0

    def update(self, pred, gt, raster) -> "UniV2XCollisionAccumulator":
        """Add a batch. pred, gt: (B, T, 2) metres; raster: (B, len(steps), 200, 200) obstacles."""
        gt = _shape(gt, (None, None, 2), "gt")
        B, T = gt.shape[:2]
        pred = _shape(pred, (B, T, 2), "pred")
        _check_steps(self.steps, T)
        idx = [s - 1 for s in self.steps]
        hit = univ2x_raster_collisions(pred[:, idx], raster) & ~univ2x_raster_collisions(gt[:, idx], raster)
        self.hits += _f64(hit).sum(0)                                          # (S,)
        self.samples += B
        return self

    def compute(self) -> dict:
        """dict 1s/2s/3s/avg, percent (avg: mean of the horizons)."""
        return _table(dict(zip(self.steps, _ratio(self.hits, self.samples, 100.0))), self.steps, self.dt)


def univ2x_collision_rate(pred, gt, agents, agents_valid, steps=DEFAULT_STEPS, dt: float = 0.5) -> dict:
    """Collision rate (%) of the UniV2X evaluation: their footprint on their raster of the obstacles.

    Args:
        pred, gt: (B, T, 2) metres. agents: (B, T + 1, N, 5) obstacle boxes at steps 0 (present)
            .. T, track gaps not yet filled (batch key ``agents_univ2x``). agents_valid: (B, T + 1, N).
    Returns:
        dict ``"1s"``, ``"2s"``, ``"3s"``, ``"avg"``, percent.
    """
    raster = univ2x_ground_truth(agents, agents_valid, steps)
    return UniV2XCollisionAccumulator(steps, dt).update(pred, gt, raster).compute()


class UniV2XOccupancyAccumulator:
    """Occupied IoU (%) of the UniV2X evaluation code on their raster, over a split.

    Intersections and unions are summed over every kept sample; ``avg`` pools them over the
    horizons too (their IoU is one number over all evaluated frames), and ``near_avg`` is the
    same on the central 30 x 30 m. A sample with an unannotated step up to the last horizon is
    left out entirely.
    """

    def __init__(self, steps=DEFAULT_STEPS, dt: float = 0.5, threshold: float = OCC_THRESHOLD,
                 grid: GridConfig | None = None):
        self.steps, self.dt, self.threshold = tuple(steps), dt, threshold
        self.grid = grid or GridConfig()
        self.inter = np.zeros(len(self.steps))
        self.union = np.zeros(len(self.steps))
        self.near = np.zeros(2)                                                # intersection, union

    def update(self, pred_prob, raster, world_valid) -> "UniV2XOccupancyAccumulator":
        """Add a batch.

        pred_prob: (B, T, X, Y) on ``grid``; raster: (B, len(steps), 200, 200); world_valid: (B, T).
        """
        g = BEVGrid(self.grid)
        pred_prob = _shape(pred_prob, (None, None, g.nx, g.ny), "pred_prob")
        B, T = pred_prob.shape[:2]
        raster = _shape(raster, (B, len(self.steps), UNIV2X_CELLS, UNIV2X_CELLS), "raster")
        world_valid = _shape(world_valid, (B, T), "world_valid").bool().to(pred_prob.device)
        _check_steps(self.steps, T)
        keep = world_valid[:, :max(self.steps)].all(1)                         # (B,)
        p = to_univ2x_lattice(pred_prob[keep][:, [s - 1 for s in self.steps]], self.grid) >= self.threshold
        o = raster.bool().to(pred_prob.device)[keep]                           # (B', S, 200, 200)
        self.inter += _f64((p & o).sum((0, 2, 3)))
        self.union += _f64((p | o).sum((0, 2, 3)))
        a = (UNIV2X_CELLS - round(UNIV2X_NEAR / UNIV2X_RES)) // 2                 # first near cell (70)
        near = (..., slice(a, UNIV2X_CELLS - a), slice(a, UNIV2X_CELLS - a))
        pn, on = p[near], o[near]
        self.near += [float((pn & on).sum()), float((pn | on).sum())]
        return self

    def compute(self) -> dict:
        """dict 1s/2s/3s, avg (pooled over the horizons) and near_avg, percent."""
        out = {horizon_label(s, self.dt): float(v)
               for s, v in zip(self.steps, _ratio(self.inter, self.union, 100.0))}
        out["avg"] = float(_ratio(self.inter.sum(), self.union.sum(), 100.0))
        out["near_avg"] = float(_ratio(self.near[0], self.near[1], 100.0))
        return out


class UniV2XMetricAccumulator:
    """Tables 2 and 3 under the UniV2X evaluation code, beside :class:`MetricAccumulator`'s protocol.

    It follows UniV2X's planning metric, occupancy label generator and data converter. Where
    it differs from the project's own protocol (:class:`MetricAccumulator`):

    1. L2 at 1, 2 and 3 s is the error of the waypoint at that step, not the mean error over
       steps 1..h; an invalid waypoint adds zero error and its sample still counts in the mean.
    2. Collisions use the unrotated ego footprint on the 0.5 m lattice over [-50, 50] m
       (:func:`univ2x_raster_collisions`), not an exact test of the footprint oriented along the
       trajectory; the rate is per step, not "any collision so far"; a step at which the true
       path also collides is not counted but stays in the denominator, and the validity of the
       true waypoint is not used.
    3. The obstacles are a raster whose boxes are filled with ``cv2.fillPoly`` on corners
       snapped to the lattice (:func:`univ2x_box_raster`: one more row and column on the +x
       and +y sides), not the boxes themselves.
    4. Cyclists are obstacles: the boxes are those of the vehicle classes and of Cyclist,
       Tricyclist, Motorcyclist and Barrowlist (their converter maps all four to "bicycle"),
       batch key ``agents_univ2x``; ours are the vehicle classes only. Pedestrians are
       obstacles in neither.
    5. Track gaps are interpolated (:func:`interpolate_track_gaps`) over the present and future
       steps before rasterizing.
    6. Occupied IoU is measured against that same raster (vehicles and cyclists, no
       pedestrians), with the prediction read at the centres of their 0.5 m cells, so the
       50..100 m ahead of our grid is not scored; ``iou_avg`` pools intersections and unions
       over the horizons instead of averaging three IoUs; a sample with an unannotated step up
       to the last horizon is left out entirely; ``iou_near_avg`` is the same on the central
       30 x 30 m. Flow EPE is not part of their evaluation and is not computed.

    Kept from the project: the horizons (steps 2, 4, 6) and the occupancy decision threshold
    0.30 (Sec. 4.1.2); UniV2X's 0.1 thresholds the scores of their own instance head.

    ``update(outputs, batch)`` reads outputs traj, occ, message_bytes and batch traj,
    traj_valid, agents_univ2x, agents_univ2x_valid, world_valid. ``compute()`` returns the flat
    table l2_1s .. l2_avg, collision_1s .. collision_avg, iou_1s .. iou_avg, iou_near_avg,
    bytes_per_s.
    """

    def __init__(self, steps=DEFAULT_STEPS, dt: float = 0.5, threshold: float = OCC_THRESHOLD,
                 hz: float = 2.0, grid: GridConfig | None = None):
        self.steps, self.dt, self.threshold, self.hz, self.grid = tuple(steps), dt, threshold, hz, grid
        self.reset()

    def reset(self) -> None:
        self.l2 = UniV2XL2Accumulator(self.steps, self.dt)
        self.col = UniV2XCollisionAccumulator(self.steps, self.dt)
        self.iou = UniV2XOccupancyAccumulator(self.steps, self.dt, self.threshold, self.grid)
        self.bytes, self.samples = 0.0, 0

    def update(self, outputs: dict, batch: dict) -> None:
        """Add one batch of model outputs and its batch dict."""
        for name, d, keys in (("outputs", outputs, ("traj", "occ")),
                              ("batch", batch, ("traj", "traj_valid", "agents_univ2x", "agents_univ2x_valid",
                                                "world_valid"))):
            missing = [k for k in keys if k not in d]
            if missing:
                raise ValueError(f"UniV2XMetricAccumulator.update: {name} lacks key(s) {missing}")
        with torch.no_grad():
            raster = univ2x_ground_truth(batch["agents_univ2x"], batch["agents_univ2x_valid"], self.steps)
            self.l2.update(outputs["traj"], batch["traj"], batch["traj_valid"])
            self.col.update(outputs["traj"], batch["traj"], raster)
            self.iou.update(outputs["occ"], raster, batch["world_valid"])
        B = int(batch["traj"].shape[0])
        self.bytes += float(outputs.get("message_bytes", 0) or 0) * B
        self.samples += B

    def compute(self) -> dict:
        """The flat metric table (floats)."""
        parts = (("l2", self.l2), ("collision", self.col), ("iou", self.iou))
        table = {f"{prefix}_{k}": v for prefix, acc in parts for k, v in acc.compute().items()}
        mean_bytes = self.bytes / self.samples if self.samples else math.nan
        table["bytes_per_s"] = transmission_cost(mean_bytes, self.hz)
        return table
