"""Frames and grids: SE(3)/SE(2) transforms, the BEV grid, oriented boxes.

Conventions (docs/DESIGN.md section 3):

* Ego frame: x forward, y left, z up, metres; yaw counter-clockwise from +x, radians.
* A transform ``A_to_B`` maps a point expressed in A into B: ``p_B = R @ p_A + t``.
  ``(a @ b)`` composes: first ``b``, then ``a``.
* BEV tensors are indexed ``[..., i, j]``: ``i`` is the x bin (increasing with x), ``j``
  the y bin (increasing with y). Cell centre ``x = x_min + (i + 0.5) * dx``.
  :class:`BEVGrid` is the only place in the library that converts metres and cells.
"""
from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np
import torch

from .config import GridConfig


# --------------------------------------------------------------------------- transforms
@dataclass(frozen=True)
class Transform3D:
    """A rigid (or near-rigid) transform ``p_B = R p_A + t``.

    Args:
        R: (3, 3) float64 rotation.
        t: (3,) float64 translation in metres.
    """

    R: np.ndarray
    t: np.ndarray

    @staticmethod
    def identity() -> "Transform3D":
        return Transform3D(np.eye(3), np.zeros(3))

    @staticmethod
    def from_rt(R, t) -> "Transform3D":
        """Build from a 3x3 rotation and a translation given flat (3,) or nested (3, 1)."""
        R = np.asarray(R, dtype=np.float64).reshape(3, 3)
        t = np.asarray(t, dtype=np.float64).reshape(3)
        return Transform3D(R, t)

    @staticmethod
    def from_pose2d(x: float, y: float, yaw: float, z: float = 0.0) -> "Transform3D":
        """Planar pose (position and yaw about +z) as a 3-D transform local -> parent."""
        c, s = math.cos(yaw), math.sin(yaw)
        R = np.array([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]])
        return Transform3D(R, np.array([x, y, z], dtype=np.float64))

    def apply(self, points: np.ndarray) -> np.ndarray:
        """Transform (N, 3+) points; columns after the third are passed through."""
        pts = np.asarray(points)
        # einsum, not @: a (N, 3) x (3, 3) product through threaded BLAS is ~8x slower here
        xyz = np.einsum("ij,nj->ni", self.R, pts[:, :3].astype(np.float64)) + self.t
        if pts.shape[1] == 3:
            return xyz
        return np.concatenate([xyz, pts[:, 3:]], axis=1)

    def inverse(self) -> "Transform3D":
        """Exact inverse for a rotation matrix (``R^-1 = R^T``)."""
        Rinv = np.linalg.inv(self.R)
        return Transform3D(Rinv, -Rinv @ self.t)

    def __matmul__(self, other: "Transform3D") -> "Transform3D":
        return Transform3D(self.R @ other.R, self.R @ other.t + self.t)

    def matrix(self) -> np.ndarray:
        """(4, 4) homogeneous matrix."""
        m = np.eye(4)
        m[:3, :3], m[:3, 3] = self.R, self.t
        return m

    @property
    def yaw(self) -> float:
        """Heading of the local +x axis in the parent frame, radians."""
        return math.atan2(self.R[1, 0], self.R[0, 0])


def wrap_angle(a):
    """Wrap angles to (-pi, pi]. Works for floats, numpy arrays and tensors."""
    if isinstance(a, torch.Tensor):
        return torch.atan2(torch.sin(a), torch.cos(a))
    return np.arctan2(np.sin(a), np.cos(a))


# --------------------------------------------------------------------------- oriented boxes
def box_corners_2d(x, y, length, width, yaw):
    """Corners of oriented boxes in the plane, counter-clockwise from front-left.

    Args:
        x, y, length, width, yaw: arrays or tensors of the same shape (...), metres/radians.
    Returns:
        (..., 4, 2) corners, same library (numpy or torch) as the inputs.
    """
    lib = torch if isinstance(x, torch.Tensor) else np
    c, s = lib.cos(yaw), lib.sin(yaw)
    hl, hw = length / 2, width / 2
    sx = lib.stack([hl, -hl, -hl, hl], -1) if lib is torch else np.stack([hl, -hl, -hl, hl], -1)
    sy = lib.stack([hw, hw, -hw, -hw], -1) if lib is torch else np.stack([hw, hw, -hw, -hw], -1)
    cx = x[..., None] + c[..., None] * sx - s[..., None] * sy
    cy = y[..., None] + s[..., None] * sx + c[..., None] * sy
    return lib.stack([cx, cy], -1)


def points_in_boxes_2d(px, py, x, y, length, width, yaw):
    """Boolean mask: is each point (..., P) inside each box (..., N)? Returns (..., P, N)."""
    lib = torch if isinstance(px, torch.Tensor) else np
    dx = px[..., :, None] - x[..., None, :]
    dy = py[..., :, None] - y[..., None, :]
    c, s = lib.cos(yaw)[..., None, :], lib.sin(yaw)[..., None, :]
    lon = c * dx + s * dy
    lat = -s * dx + c * dy
    return (lib.abs(lon) <= length[..., None, :] / 2) & (lib.abs(lat) <= width[..., None, :] / 2)


# --------------------------------------------------------------------------- ego footprint
EGO_LENGTH = 4.084        # metres, the ego footprint of the UniAD/UniV2X planning evaluation
EGO_WIDTH = 1.85          # metres, same source
EGO_CENTER_AHEAD = 0.5    # metres: footprint centre ahead of the waypoint along the heading, same source
# not given in the paper; chosen because below 5 cm per 0.5 s step (0.1 m/s) a heading is pose jitter
HEADING_MIN_STEP = 0.05


def points_in_polygon(px, py, polygon) -> np.ndarray:
    """Whether each point lies inside a simple (possibly non-convex) polygon, by the even-odd rule.

    A ray from each point towards +x crosses the polygon's edges; an odd number of crossings means
    inside. Each edge is half-open in y, so a vertex on the ray is counted once.

    Args:
        px, py: (M,) point coordinates. polygon: (P, 2) vertices in order (closing edge implied).
    Returns:
        (M,) bool.
    """
    px, py = np.asarray(px, dtype=np.float64), np.asarray(py, dtype=np.float64)
    v = np.asarray(polygon, dtype=np.float64)
    x0, y0 = v[:, 0], v[:, 1]                                              # (P,) edge starts
    x1, y1 = np.roll(x0, -1), np.roll(y0, -1)                              # (P,) edge ends
    straddles = (y0[None] > py[:, None]) != (y1[None] > py[:, None])       # (M, P)
    with np.errstate(divide="ignore", invalid="ignore"):
        x_cross = x0 + (py[:, None] - y0) * (x1 - x0) / (y1 - y0)          # (M, P)
    crossings = straddles & (px[:, None] < x_cross)
    return crossings.sum(axis=1) % 2 == 1


def trajectory_headings(traj: torch.Tensor, min_step: float = HEADING_MIN_STEP) -> torch.Tensor:
    """Yaw of each waypoint from consecutive waypoints, ``p_0 = 0`` (the current ego origin).

    Where a displacement is shorter than ``min_step`` the previous heading is kept (0 at the
    start), so a standing vehicle keeps its last direction.

    Args:
        traj: (..., T, 2) waypoints in metres.
    Returns:
        (..., T) yaw in radians (counter-clockwise from +x).
    """
    prev = torch.cat([torch.zeros_like(traj[..., :1, :]), traj[..., :-1, :]], dim=-2)
    d = traj - prev                                                  # (..., T, 2)
    moving = torch.linalg.vector_norm(d, dim=-1) > min_step          # (..., T)
    safe = torch.where(moving[..., None], d, torch.tensor([1.0, 0.0], dtype=d.dtype, device=d.device))
    raw = torch.atan2(safe[..., 1], safe[..., 0])                    # (..., T)
    yaw, out = torch.zeros_like(raw[..., 0]), []
    for t in range(raw.shape[-1]):
        yaw = torch.where(moving[..., t], raw[..., t], yaw)
        out.append(yaw)
    return torch.stack(out, dim=-1)


def ego_boxes(traj: torch.Tensor, min_step: float = HEADING_MIN_STEP) -> torch.Tensor:
    """Ego footprints along a trajectory as oriented boxes (x, y, length, width, yaw).

    The 4.084 x 1.85 m footprint is centred ``EGO_CENTER_AHEAD`` metres ahead of each waypoint
    along the heading of :func:`trajectory_headings`.

    Args:
        traj: (..., T, 2) waypoints in metres.
    Returns:
        (..., T, 5) boxes.
    """
    yaw = trajectory_headings(traj, min_step)                        # (..., T)
    cx = traj[..., 0] + EGO_CENTER_AHEAD * torch.cos(yaw)
    cy = traj[..., 1] + EGO_CENTER_AHEAD * torch.sin(yaw)
    length = torch.full_like(cx, EGO_LENGTH)
    width = torch.full_like(cx, EGO_WIDTH)
    return torch.stack([cx, cy, length, width, yaw], dim=-1)


def box_overlap_depth(a: torch.Tensor, b: torch.Tensor) -> torch.Tensor:
    """Separating-axis overlap of oriented boxes: the smallest overlap over the four box axes.

    Positive values are the penetration depth (metres) along the axis of least overlap and the
    boxes intersect exactly when it is > 0; negative values mean a separating axis exists
    (their magnitude is a lower bound on the gap). Differentiable almost everywhere.

    Args:
        a, b: (..., 5) boxes x, y, length, width, yaw (broadcastable).
    Returns:
        (...) overlap depth in metres.
    """
    ua = torch.stack([torch.cos(a[..., 4]), torch.sin(a[..., 4])], -1)   # (..., 2) a's length axis
    ub = torch.stack([torch.cos(b[..., 4]), torch.sin(b[..., 4])], -1)
    va, vb = torch.stack([-ua[..., 1], ua[..., 0]], -1), torch.stack([-ub[..., 1], ub[..., 0]], -1)
    centre = b[..., :2] - a[..., :2]                                     # (..., 2)
    depths = []
    for n in torch.broadcast_tensors(ua, va, ub, vb):
        ra = a[..., 2] / 2 * (ua * n).sum(-1).abs() + a[..., 3] / 2 * (va * n).sum(-1).abs()
        rb = b[..., 2] / 2 * (ub * n).sum(-1).abs() + b[..., 3] / 2 * (vb * n).sum(-1).abs()
        depths.append(ra + rb - (centre * n).sum(-1).abs())
    return torch.stack(depths, -1).amin(-1)


# --------------------------------------------------------------------------- BEV grid
class BEVGrid:
    """Metric <-> cell conversions for the BEV grid of a :class:`GridConfig`.

    Index ``i`` runs along x (forward), ``j`` along y (left). Cells may be non-square
    (the paper grid is 1.171875 m along x and 0.78125 m along y).
    """

    def __init__(self, cfg: GridConfig | None = None):
        self.cfg = cfg or GridConfig()
        c = self.cfg
        self.x_min, self.x_max, self.y_min, self.y_max = c.x_min, c.x_max, c.y_min, c.y_max
        self.z_min, self.z_max = c.z_min, c.z_max
        self.nx, self.ny = c.nx, c.ny
        self.dx = (c.x_max - c.x_min) / c.nx  # metres per cell along x
        self.dy = (c.y_max - c.y_min) / c.ny  # metres per cell along y

    @property
    def shape(self) -> tuple[int, int]:
        return (self.nx, self.ny)

    def __repr__(self) -> str:
        return (f"BEVGrid(x=[{self.x_min}, {self.x_max}], y=[{self.y_min}, {self.y_max}], "
                f"{self.nx}x{self.ny}, cell {self.dx:g} x {self.dy:g} m)")

    # --- metric <-> continuous cell coordinates
    def metric_to_cell(self, x, y):
        """Continuous cell coordinates (i, j); a cell's centre sits at integer + 0.5."""
        return (x - self.x_min) / self.dx, (y - self.y_min) / self.dy

    def cell_to_metric(self, i, j):
        """Metric position of continuous cell coordinates (inverse of metric_to_cell)."""
        return self.x_min + i * self.dx, self.y_min + j * self.dy

    def cell_index(self, x, y):
        """Integer cell indices of metric points and a mask of those inside the grid.

        Returns:
            (i, j, inside): int64 arrays/tensors of the input shape and a boolean mask.
        """
        fi, fj = self.metric_to_cell(x, y)
        lib = torch if isinstance(fi, torch.Tensor) else np
        i, j = lib.floor(fi), lib.floor(fj)
        inside = (i >= 0) & (i < self.nx) & (j >= 0) & (j < self.ny)
        if lib is torch:
            return i.long(), j.long(), inside
        return i.astype(np.int64), j.astype(np.int64), inside

    def cell_centers(self, device=None, dtype=torch.float32):
        """Metric centres of every cell as two (nx, ny) tensors (x, y)."""
        xs = self.x_min + (torch.arange(self.nx, device=device, dtype=dtype) + 0.5) * self.dx
        ys = self.y_min + (torch.arange(self.ny, device=device, dtype=dtype) + 0.5) * self.dy
        return torch.meshgrid(xs, ys, indexing="ij")

    def cell_centers_np(self):
        """Metric centres of every cell as two (nx, ny) float64 arrays (x, y)."""
        xs = self.x_min + (np.arange(self.nx) + 0.5) * self.dx
        ys = self.y_min + (np.arange(self.ny) + 0.5) * self.dy
        return np.meshgrid(xs, ys, indexing="ij")

    # --- for torch.nn.functional.grid_sample (align_corners=False)
    def metric_to_normalized(self, x, y):
        """Normalized sampling coordinates of metric points for ``grid_sample``.

        ``grid_sample`` on a (..., nx, ny) tensor reads ``grid[..., 0]`` along the last
        axis (j, y) and ``grid[..., 1]`` along i (x). Returns ``(u_y, u_x)`` in [-1, 1]
        at the grid's edges (``align_corners=False``).
        """
        u_y = 2.0 * (y - self.y_min) / (self.y_max - self.y_min) - 1.0
        u_x = 2.0 * (x - self.x_min) / (self.x_max - self.x_min) - 1.0
        return u_y, u_x

    def sampling_grid(self, offset_x=None, offset_y=None, device=None, dtype=torch.float32):
        """``grid_sample`` grid that reads each cell centre shifted by a metric offset.

        Args:
            offset_x, offset_y: optional (B, nx, ny) metric offsets (metres) added to
                the cell centres; sampling at ``p + offset``.
        Returns:
            (B or 1, nx, ny, 2) grid for ``F.grid_sample(input (B, C, nx, ny), grid)``.
        """
        cx, cy = self.cell_centers(device=device, dtype=dtype)
        cx, cy = cx[None], cy[None]
        if offset_x is not None:
            cx = cx + offset_x
        if offset_y is not None:
            cy = cy + offset_y
        u_y, u_x = self.metric_to_normalized(cx, cy)
        return torch.stack([u_y, u_x], dim=-1)
