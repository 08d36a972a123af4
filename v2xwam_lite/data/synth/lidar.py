"""LiDAR by ray casting against the ground plane, every actor box, the buildings and the pole.

The ego LiDAR sits on the roof (1.8 m above ground, -25..+10 deg); the RSU LiDAR on a 6 m
pole looks down (``rsu_fov_deg`` wide, x into the junction, x-y plane level). Rays are cast
with vectorized slab tests (no loop over rays), with range noise, dropout and intensity by
material (asphalt, pavement, paint, body classes) on a 0-255 scale.
"""
from __future__ import annotations

import math

import numpy as np

from .options import SynthOptions
from .world import Junction

_GROUND_INTENSITY = ((12.0, 3.0), (30.0, 5.0), (160.0, 20.0))   # asphalt, pavement, paint: mean, sigma


def ego_beam_elevations(opt: SynthOptions) -> np.ndarray:
    """(ego_beams,) elevations of the roof LiDAR's beams, degrees, ascending.

    ``ego_dense_fraction`` of the beams lie evenly in ``ego_dense_band_deg`` (as in rotating
    LiDARs whose channels crowd around the horizon, where distant actors are); the rest lie evenly
    over the remainder of ``ego_elevation_deg``, shared below and above the band by angular extent.
    With fraction 0 the beams are spaced evenly over the whole field.
    """
    low, high = opt.ego_elevation_deg
    n_band = int(round(opt.ego_dense_fraction * opt.ego_beams))
    if n_band == 0:
        return np.linspace(low, high, opt.ego_beams)
    band_lo, band_hi = opt.ego_dense_band_deg
    n_out = opt.ego_beams - n_band
    n_below = int(round(n_out * (band_lo - low) / max((band_lo - low) + (high - band_hi), 1e-9)))
    below = np.linspace(low, band_lo, n_below, endpoint=False)
    above = np.linspace(high, band_hi, n_out - n_below, endpoint=False)[::-1]
    return np.concatenate([below, np.linspace(band_lo, band_hi, n_band), above])


def ego_beam_dirs(opt: SynthOptions) -> np.ndarray:
    """(R, 3) float32 unit ray directions of the roof LiDAR in its own frame (x forward)."""
    el = np.radians(ego_beam_elevations(opt))
    az = np.radians(np.arange(0.0, 360.0, opt.ego_az_step_deg))
    E, A = np.meshgrid(el, az, indexing="ij")
    return (np.stack([np.cos(E) * np.cos(A), np.cos(E) * np.sin(A), np.sin(E)], -1)
            .reshape(-1, 3).astype(np.float32))


def rsu_beam_dirs(opt: SynthOptions) -> np.ndarray:
    """(R, 3) float32 ray directions of the pole LiDAR: beams spaced evenly in log ground distance.

    Most beams look down and meet the ground from 4 m to 1.2 x the range out; a tenth look
    slightly up (to 3 deg) for tall vehicles and facades.
    """
    n_up = max(1, opt.rsu_beams // 10)
    ground = np.geomspace(4.0, 1.2 * opt.rsu_range, opt.rsu_beams - n_up)
    el = np.concatenate([-np.arctan(opt.rsu_height / ground), np.radians(np.linspace(-0.5, 3.0, n_up))])
    az = np.radians(np.arange(-opt.rsu_fov_deg / 2, opt.rsu_fov_deg / 2 + 1e-9, opt.rsu_az_step_deg))
    E, A = np.meshgrid(np.sort(el), az, indexing="ij")
    return (np.stack([np.cos(E) * np.cos(A), np.cos(E) * np.sin(A), np.sin(E)], -1)
            .reshape(-1, 3).astype(np.float32))


def ray_box_distances(origin: np.ndarray, dirs: np.ndarray, boxes: np.ndarray) -> np.ndarray:
    """Entry distance of every ray into every yaw-rotated box (slab test); inf where it misses.

    Args:
        origin: (3,) ray origin outside the boxes; dirs: (R, 3) unit directions;
        boxes: (B, 7) cx, cy, cz, l, w, h, yaw (same frame as the rays).
    Returns:
        (B, R) float32 metres.
    """
    boxes = boxes.astype(np.float32)
    c, s = np.cos(boxes[:, 6:7]), np.sin(boxes[:, 6:7])                        # (B, 1)
    rel = (origin.astype(np.float32)[None, :] - boxes[:, :3])                  # (B, 3)
    o = (c[:, 0] * rel[:, 0] + s[:, 0] * rel[:, 1], -s[:, 0] * rel[:, 0] + c[:, 0] * rel[:, 1], rel[:, 2])
    d = (c * dirs[None, :, 0] + s * dirs[None, :, 1], -s * dirs[None, :, 0] + c * dirs[None, :, 1],
         np.broadcast_to(dirs[None, :, 2], (len(boxes), len(dirs))))        # 3 x (B, R)
    t_near = np.full((len(boxes), len(dirs)), -np.inf, dtype=np.float32)
    t_far = np.full_like(t_near, np.inf)
    with np.errstate(divide="ignore", invalid="ignore"):
        for k in range(3):
            inv = 1.0 / np.where(np.abs(d[k]) < 1e-9, np.float32(1e-9), d[k])
            half = boxes[:, 3 + k:4 + k] / 2
            t1, t2 = (-half - o[k][:, None]) * inv, (half - o[k][:, None]) * inv
            t_near = np.maximum(t_near, np.minimum(t1, t2))
            t_far = np.minimum(t_far, np.maximum(t1, t2))
    return np.where((t_far >= t_near) & (t_near > 1e-3), t_near, np.inf)


def lidar_scan(origin: np.ndarray, yaw: float, dirs: np.ndarray, boxes: np.ndarray, intensity: np.ndarray,
               junction: Junction, rng: np.random.Generator, max_range: float):
    """Ray cast one sweep against the ground plane z = 0 and the boxes (local frame).

    Args:
        origin: (3,) sensor position; yaw: sensor heading (the sensor frame is level);
        dirs: (R, 3) directions in the sensor frame; boxes: (B, 7); intensity: (B,) 0-255
        mean return of each box; rng: sensor-noise generator; max_range: metres.
    Returns:
        points (N, 4) float32 x, y, z, intensity in the SENSOR frame, and hit (N,) int64:
        the box index of each return, -1 for the ground.
    """
    opt = junction.opt
    c, s = math.cos(yaw), math.sin(yaw)
    world_dirs = dirs @ np.array([[c, s, 0], [-s, c, 0], [0, 0, 1]], dtype=np.float32)   # (R, 3)
    with np.errstate(divide="ignore"):
        t = np.where(world_dirs[:, 2] < -1e-6, -origin[2] / world_dirs[:, 2], np.inf).astype(np.float32)
    hit = np.full(len(dirs), -1, dtype=np.int64)
    reach = (np.hypot(boxes[:, 0] - origin[0], boxes[:, 1] - origin[1])
             - np.hypot(boxes[:, 3], boxes[:, 4]) / 2)
    near = np.flatnonzero(reach < max_range)
    if near.size:
        tb = ray_box_distances(origin, world_dirs, boxes[near])               # (B', R)
        kb = np.argmin(tb, axis=0)
        t_box = tb[kb, np.arange(len(dirs))]
        hit = np.where(t_box < t, near[kb], -1)
        t = np.minimum(t, t_box)
    keep = (t < max_range) & (rng.random(len(dirs)) >= opt.dropout)
    noise = rng.normal(0.0, opt.range_noise, len(dirs)).astype(np.float32)
    t, hit = (t + noise)[keep], hit[keep]
    xyz = dirs[keep] * t[:, None]                                            # (N, 3) sensor frame
    return np.column_stack([xyz, _intensity(origin, world_dirs[keep] * t[:, None], hit, intensity, junction,
                                            rng)]).astype(np.float32), hit


def _intensity(origin, offsets, hit, box_intensity, junction: Junction, rng) -> np.ndarray:
    """(N,) 0-255 return intensity by material: ground by asphalt/pavement/paint, boxes by class."""
    out = np.empty(len(hit), dtype=np.float32)
    ground = hit < 0
    mat = junction.ground_material(origin[None, :2] + offsets[ground, :2])
    mean, sigma = np.array(_GROUND_INTENSITY).T
    out[ground] = mean[mat] + sigma[mat] * rng.standard_normal(int(ground.sum()))
    out[~ground] = box_intensity[hit[~ground]] + 5.0 * rng.standard_normal(int((~ground).sum()))
    return np.clip(np.round(out), 0, 255)
