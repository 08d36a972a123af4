"""Crop of the written point clouds to what the default sample builder can use (``pcd_crop``).

A cloud reaches the model only through :func:`~v2xwam_lite.data.raster.points_to_bev` of the
samples that hold it in their history, and ``points_to_bev`` ignores every point outside the
grid box (x, y and z ranges) of the sample's current ego frame. The sample builder (paper grid,
H = 4 history and T = 10 future steps at 0.5 s: :class:`~v2xwam_lite.config.ModelConfig`) makes
a sample of every vehicle frame with 1.5 s of past and 5 s of future frames, and takes

* vehicle frame f as history of the current frames at ``t_f + k step_dt`` (k = 0 .. H - 1),
  matched within 0.06 s (``samples.MATCH_TOL``);
* an infrastructure frame as history of the current frames whose infrastructure partner lies
  ``k step_dt`` after it, matched within 0.25 s (``samples.INFRA_MATCH_TOL``), placed with the
  current pair's ``system_error_offset``.

:class:`CropPlan` keeps the points of a cloud that fall in the grid box, grown by a margin, of
at least one such current frame (time windows :data:`VEHICLE_TOL` and :data:`INFRA_TOL` wider
than the matching tolerances). A cloud that no sample holds (the last 5 s of a scene) is written
empty. So that builder makes the same samples with and without the crop; one with a longer
history or horizon does not. The current frames are taken from the whole 10 Hz stream, so a
keyframe-only folder still holds byte-identical copies of the files of a full-rate folder.

The margin (``pcd_crop_margin``, metres) also keeps what a fault study moves into the grid: a
believed calibration off by d metres, or by an angle theta about the roadside LiDAR, moves a
point at range r by d or about r theta, and a stale cloud moves an actor's points by its speed
times the delay, all horizontally. The default 15 m covers the calibration and delay faults of
``faults.default_faults``: 2 m, 5 deg at the 120 m roadside range (10.5 m), 1 s at the 13 m/s top
speed of the traffic. The ``points_half`` fault draws its random half over the points a cloud
holds, so on a cropped cloud it drops other points: the same fault with other draws.
"""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from ...config import GridConfig, ModelConfig
from ...geometry import Transform3D

CROP_GRID = GridConfig()                                    # the paper grid (docs/DESIGN.md section 3)
_BUILDER = ModelConfig()                                    # H, T and step_dt of the sample builder
HISTORY_S = (_BUILDER.history - 1) * _BUILDER.step_dt      # 1.5 s: the oldest BEV history frame
PAST_S = (max(_BUILDER.history, 3) - 1) * _BUILDER.step_dt  # 1.5 s of poses a sample needs (ego state: 3)
FUTURE_S = _BUILDER.horizon * _BUILDER.step_dt             # 5 s of future frames a sample needs
VEHICLE_TOL = 0.1                                           # s, wider than samples.MATCH_TOL (0.06 s)
INFRA_TOL = 0.3                                             # s, wider than samples.INFRA_MATCH_TOL (0.25 s)
# metres above and below the z range: the ground is flat and no calibration error or fault tilts
# a sensor, so a point's height differs between the frames only by float rounding
Z_MARGIN = 0.5


def in_grid_box(points: np.ndarray, to_ego: Transform3D, margin: float,
                grid: GridConfig = CROP_GRID) -> np.ndarray:
    """Which points, moved into an ego frame by ``to_ego``, lie in the grid box grown by ``margin``.

    Args:
        points: (N, >=3) x, y, z in the cloud's sensor frame, metres.
        to_ego: sensor frame -> ego frame.
        margin: metres added on every side of the x and y ranges (the z range gets Z_MARGIN).
    Returns:
        (N,) bool.
    """
    xyz = to_ego.apply(np.asarray(points, dtype=np.float64)[:, :3])      # (N, 3)
    lo = np.array([grid.x_min - margin, grid.y_min - margin, grid.z_min - Z_MARGIN])
    hi = np.array([grid.x_max + margin, grid.y_max + margin, grid.z_max + Z_MARGIN])
    return np.all((xyz >= lo) & (xyz <= hi), axis=1)


def crop_mask(points: np.ndarray, to_egos: list, margin: float) -> np.ndarray:
    """(N,) bool: the points inside the grown grid box of at least one of the ego frames ``to_egos``."""
    keep = np.zeros(len(points), dtype=bool)
    for to_ego in to_egos:
        keep |= in_grid_box(points, to_ego, margin)
    return keep


@dataclass
class CropPlan:
    """Ego poses, times and pair offsets of every 10 Hz frame of a scene, for cropping its clouds.

    Attributes:
        lidar_to_local: per frame, the ego LiDAR -> local (simulation) frame.
        t_veh, t_inf: (F,) vehicle and infrastructure point-cloud times of each frame's pair, s.
        offsets: per frame, the pair's system_error_offset (dx, dy), metres.
        local_to_world: the scene's local -> world transform.
        margin: metres around each grid box.
    """

    @staticmethod
    def sample_frames(t_veh: np.ndarray) -> np.ndarray:
        """(F,) bool: the frames with PAST_S of past and FUTURE_S of future frames (within VEHICLE_TOL)."""
        return (t_veh - t_veh[0] >= PAST_S - VEHICLE_TOL) & (t_veh[-1] - t_veh >= FUTURE_S - VEHICLE_TOL)

    lidar_to_local: list
    t_veh: np.ndarray
    t_inf: np.ndarray
    offsets: list
    local_to_world: Transform3D
    margin: float

    def _users(self, times: np.ndarray, k: int, tol: float) -> np.ndarray:
        """Sample frames whose time lies 0 .. HISTORY_S (within ``tol``) after that of frame k."""
        dt = times - times[k]
        return np.flatnonzero((dt >= -tol) & (dt <= HISTORY_S + tol) & self.sample_frames(self.t_veh))

    def vehicle_points(self, k: int, points: np.ndarray) -> np.ndarray:
        """The points of vehicle frame k's cloud (its LiDAR frame) that a current ego frame can use."""
        to_egos = [self.lidar_to_local[c].inverse() @ self.lidar_to_local[k]
                   for c in self._users(self.t_veh, k, VEHICLE_TOL)]
        return points[crop_mask(points, to_egos, self.margin)]

    def infra_points(self, k: int, points: np.ndarray, written_to_world: Transform3D) -> np.ndarray:
        """The points of frame k's infrastructure cloud that a current ego frame can use.

        Each current frame c places them as the reader does (``SPDLayout.infra_to_vehicle``):
        the written ``virtuallidar_to_world``, world -> vehicle LiDAR of c, plus c's offset.
        """
        to_egos = []
        for c in self._users(self.t_inf, k, INFRA_TOL):
            chain = (self.local_to_world @ self.lidar_to_local[c]).inverse() @ written_to_world
            dx, dy = self.offsets[c]
            to_egos.append(Transform3D(chain.R, chain.t + np.array([dx, dy, 0.0])))
        return points[crop_mask(points, to_egos, self.margin)]
