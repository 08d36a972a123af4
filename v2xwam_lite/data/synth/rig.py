"""Sensor rig (beam patterns, mounting, intrinsics) and the RSU's timing and calibration errors.

* Time: the RSU frame paired with a vehicle frame is simulated at its own timestamp,
  offset from the vehicle frame by tens of milliseconds and, in stale episodes, by
  150-600 ms. The latency drifts slowly (a per-scene base plus AR(1) jitter), so
  consecutive 2 Hz keyframes keep their RSU frames about 0.5 s apart, as a history lookup
  at 0.5 s steps expects outside stale episodes.
* Calibration: a fraction of RSU frames carries a calibration error in the
  ``virtuallidar_to_world`` written to disk (0.5-2 m, 1-5 deg) while the rays used the
  truth. Some scenes carry a ``system_error_offset``; the written calibration is shifted
  so that ``SPDLayout.infra_to_vehicle(..., offset)`` maps RSU points onto their true
  vehicle-frame positions in every frame without an injected error.
"""
from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from ...geometry import Transform3D
from .camera import camera_to_parent, ground_layers, intrinsics
from .lidar import ego_beam_dirs, rsu_beam_dirs
from .options import LIDAR_ON_NOVATEL, SynthOptions
from .world import Junction


# --------------------------------------------------------------------------- sensor rig
@dataclass
class Rig:
    """Sensor geometry shared by every frame of a scene."""

    ego_dirs: np.ndarray
    rsu_dirs: np.ndarray
    lidar_to_novatel: Transform3D
    ego_cam_to_lidar: Transform3D
    rsu_cam_to_lidar: Transform3D
    ego_K: np.ndarray
    rsu_K: np.ndarray
    layers: list


def make_rig(j: Junction) -> Rig:
    """Beam patterns, mounting transforms, intrinsics and ground layers of a scene."""
    o = j.opt
    return Rig(ego_beam_dirs(o), rsu_beam_dirs(o),
               Transform3D(np.eye(3), np.array([LIDAR_ON_NOVATEL[0], LIDAR_ON_NOVATEL[1],
                                                o.ego_lidar_height])),
               camera_to_parent([0.7, 0.0, -0.35], 0.0, math.radians(3.0)),
               camera_to_parent([0.2, 0.0, 0.3], 0.0, math.radians(20.0)),
               intrinsics(o.image_width, o.image_height, o.ego_hfov_deg),
               intrinsics(o.image_width, o.image_height, o.rsu_hfov_deg), ground_layers(j))


def ego_lidar_pose(x: float, y: float, yaw: float, opt: SynthOptions) -> Transform3D:
    """Ego LiDAR -> local frame for an ego box centre pose (x, y, yaw)."""
    c, s = math.cos(yaw), math.sin(yaw)
    dx, dy = LIDAR_ON_NOVATEL
    return Transform3D.from_pose2d(x + c * dx - s * dy, y + s * dx + c * dy, yaw, opt.ego_lidar_height)


def rsu_lidar_pose(j: Junction) -> Transform3D:
    """RSU virtual LiDAR -> local frame (level, x into the junction)."""
    return Transform3D.from_pose2d(j.rsu_xy[0], j.rsu_xy[1], j.rsu_yaw, j.opt.rsu_height)


# --------------------------------------------------------------------------- timing and calibration
def _fresh_latency(rng: np.random.Generator, n: int) -> np.ndarray:
    """(n,) fresh t_inf - t_veh: a scene base of 20-80 ms (a lag three times in four) plus slow
    AR(1) jitter (13 ms stationary sigma, 0.95 per frame), kept within 10-90 ms in magnitude."""
    sign = -1.0 if rng.random() < 0.75 else 1.0
    base, jitter, x = rng.uniform(0.02, 0.08), np.empty(n), 0.0
    for k in range(n):
        x = jitter[k] = 0.95 * x + rng.normal(0.0, 0.004)
    return sign * np.clip(base + jitter, 0.01, 0.09)


def infra_time_offsets(rng: np.random.Generator, n: int, stale_fraction: float) -> np.ndarray:
    """(n,) t_inf - t_veh in seconds for consecutive 10 Hz vehicle frames.

    Fresh frames follow :func:`_fresh_latency`: latency changes slowly, so consecutive 2 Hz
    keyframes keep infra frames 0.5 s apart. Stale episodes (0.8-2 s, about
    ``stale_fraction`` of the frames) drift to a lag of 150-600 ms at most 50 ms per frame,
    so infrastructure timestamps keep increasing by >= 50 ms.
    """
    # episodes average 14 frames of which about 12 lag >= 150 ms (the first ones ramp down)
    start = stale_fraction / max(1e-9, (1 - stale_fraction) * 12.0)
    fresh = _fresh_latency(rng, n)
    out, prev, left, target = np.empty(n), -math.inf, 0, 0.0
    for k in range(n):
        if left == 0 and rng.random() < start:
            left, target = int(rng.integers(8, 21)), -rng.uniform(0.15, 0.6)
        want = target if left > 0 else fresh[k]
        left = max(0, left - 1)
        prev = out[k] = max(want, prev - 0.05)
    return out


def calibration_errors(rng: np.random.Generator, n: int, fraction: float) -> list:
    """Per 10 Hz frame: None or (dx, dy, dyaw) of an injected virtuallidar_to_world error (m, m, rad)."""
    out = []
    for _ in range(n):
        if rng.random() < fraction:
            mag, ang = rng.uniform(0.5, 2.0), rng.uniform(-math.pi, math.pi)
            dyaw = math.radians(rng.uniform(1.0, 5.0)) * (1 if rng.random() < 0.5 else -1)
            out.append((mag * math.cos(ang), mag * math.sin(ang), dyaw))
        else:
            out.append(None)
    return out


def written_infra_calib(true_inf_to_world: Transform3D, veh_lidar_to_world: Transform3D, offset,
                        error=None) -> Transform3D:
    """The virtuallidar_to_world that makes chain + offset the truth (docs/V2X_SEQ_SPD_FORMAT.md section 4.4).

    ``T_world->veh(T_written p) + [dx, dy, 0] = T_world->veh(T_true p)`` requires shifting
    the true transform by ``-R_veh->world [dx, dy, 0]``. An injected ``error`` (dx, dy, dyaw)
    then rotates it about the sensor and shifts it in the world.
    """
    shift = veh_lidar_to_world.R @ np.array([offset[0], offset[1], 0.0])
    T = Transform3D(true_inf_to_world.R, true_inf_to_world.t - shift)
    if error is None:
        return T
    ex, ey, dyaw = error
    Rz = Transform3D.from_pose2d(0.0, 0.0, dyaw).R
    return Transform3D(Rz @ T.R, T.t + np.array([ex, ey, 0.0]))


def scene_offset(rng, fraction: float):
    """A scene's base system_error_offset (dx, dy) in metres, or None."""
    if rng.random() >= fraction:
        return None
    mag, ang = rng.uniform(0.1, 0.8), rng.uniform(-math.pi, math.pi)
    return mag * math.cos(ang), mag * math.sin(ang)
