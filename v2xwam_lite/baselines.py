"""Training-free baselines, scored by the same metric code as the model (Sec. 4.1.3 tables).

Each baseline returns a dict with the model-output keys the metrics read (``traj`` for
planning; ``occ`` and ``flow`` for the world), so :mod:`v2xwam_lite.evaluate` treats it
exactly like a :class:`V2XWAM` output.

* :func:`constant_velocity_plan` -- eq:cv_prior with rho = 1 (the planner's own prior).
* :func:`hold_present_occupancy` -- the present occupancy O*_t held for every horizon, zero flow.
* :func:`extrapolate_present_occupancy` -- each present actor's box moved by its current
  velocity, ``p + v tau dt``, rasterized like the targets (cell centre inside the box, ego
  footprint excluded); its flow is ``v dt`` on the box cells. Only vehicle-class actors
  carry a velocity (``agents_present``), so pedestrians and cyclists are absent from it.
* :func:`dense_fusion_bytes_per_s` -- the byte cost of sending the message as dense float32.
"""
from __future__ import annotations

import numpy as np
import torch

from .config import ModelConfig
from .data.raster import box_id_raster
from .data.samples import EGO_LENGTH, EGO_WIDTH
from .geometry import BEVGrid, trajectory_headings
from .model.comm import dense_message_nbytes
from .model.planner import cv_prior


def constant_velocity_plan(batch: dict, cfg: ModelConfig) -> dict:
    """Constant-velocity planner p_tau = tau dt v_t (eq:cv_prior with rho = 1).

    Args:
        batch: collated batch; ``ego_state`` (B, 5) gives (vx, vy) in m/s.
    Returns:
        {"traj": (B, T, 2) metres, ego frame}.
    """
    return {"traj": cv_prior(batch["ego_state"][:, :2].float(), cfg.horizon, cfg.step_dt)}


def hold_present_occupancy(batch: dict, cfg: ModelConfig) -> dict:
    """Present occupancy held constant: O_tau = O*_t for every tau, flow 0.

    Returns:
        {"occ": (B, T, X, Y) in [0, 1], "flow": (B, T, 2, X, Y) zeros}.
    """
    occ = batch["occ_present"].float()  # (B, X, Y)
    occ_t = occ[:, None].expand(-1, cfg.horizon, -1, -1).contiguous()  # (B, T, X, Y)
    flow = occ.new_zeros(occ.shape[0], cfg.horizon, 2, *occ.shape[1:])  # (B, T, 2, X, Y)
    return {"occ": occ_t, "flow": flow}


def _extrapolated_rasters(agents: np.ndarray, ego: np.ndarray, grid: BEVGrid, horizon: int, dt: float):
    """Occupancy (T, X, Y) and flow (T, 2, X, Y) of boxes moved by their velocity.

    Args:
        agents: (N, 7) x, y, length, width, yaw, vx, vy of the valid present actors.
        ego: (T, 5) ego footprint box per step (NaN rows: no footprint known), cleared.
    """
    occ = np.zeros((horizon, grid.nx, grid.ny), dtype=np.float32)
    flow = np.zeros((horizon, 2, grid.nx, grid.ny), dtype=np.float32)
    step_v = np.concatenate([[[0.0, 0.0]], agents[:, 5:7] * dt]).astype(np.float32)  # (N+1, 2), id -1 -> 0
    for t in range(horizon):
        boxes = agents[:, :5].copy()
        boxes[:, :2] += agents[:, 5:7] * (t + 1) * dt  # p + v tau dt
        ids = box_id_raster(boxes, grid)  # (X, Y), -1 where no box
        if np.isfinite(ego[t]).all():
            ids[box_id_raster(ego[t:t + 1], grid) >= 0] = -1  # ego footprint excluded
        occ[t] = ids >= 0
        flow[t] = np.moveaxis(step_v[ids + 1], -1, 0)  # (2, X, Y): v dt on the box cells
    return occ, flow


def ego_footprints(batch: dict) -> torch.Tensor:
    """Ego footprint per future step as the targets exclude it: (B, T, 5) boxes, NaN where unknown.

    The sample builder centres the 4.084 x 1.85 m footprint on the ego LiDAR at each step with
    the ego's yaw; the batch holds the future positions (``traj``), so the yaw is taken from
    the trajectory's heading (:func:`~v2xwam_lite.geometry.trajectory_headings`).
    """
    traj = batch["traj"].detach().float().cpu()  # (B, T, 2)
    yaw = trajectory_headings(traj)  # (B, T)
    size = torch.tensor([EGO_LENGTH, EGO_WIDTH]).expand(*traj.shape[:2], 2)
    boxes = torch.cat([traj, size, yaw[..., None]], dim=-1)  # (B, T, 5)
    return torch.where(batch["traj_valid"].bool().cpu()[..., None], boxes, torch.nan)


def extrapolate_present_occupancy(batch: dict, cfg: ModelConfig) -> dict:
    """Present actors moved by their current velocity (constant-velocity world baseline).

    Uses ``agents_present`` (B, N, 7) = x, y, length, width, yaw, vx, vy (vehicle-class
    actors) and ``agents_present_valid``. The ego footprint of each step is cleared as in
    the targets (:func:`ego_footprints`).

    Args:
        batch: collated batch.
        cfg: the model config (grid, horizon, step_dt).
    Returns:
        {"occ": (B, T, X, Y) in {0, 1}, "flow": (B, T, 2, X, Y) metres per step}.
    """
    grid = BEVGrid(cfg.grid)
    agents = batch["agents_present"].detach().cpu().double().numpy()  # (B, N, 7)
    valid = batch["agents_present_valid"].detach().cpu().numpy().astype(bool)  # (B, N)
    ego = ego_footprints(batch).double().numpy()  # (B, T, 5)
    rasters = [_extrapolated_rasters(agents[b][valid[b]], ego[b], grid, cfg.horizon, cfg.step_dt)
               for b in range(agents.shape[0])]
    device = batch["agents_present"].device
    occ = torch.from_numpy(np.stack([r[0] for r in rasters])).to(device)  # (B, T, X, Y)
    flow = torch.from_numpy(np.stack([r[1] for r in rasters])).to(device)  # (B, T, 2, X, Y)
    return {"occ": occ, "flow": flow}


def dense_fusion_bytes_per_s(cfg: ModelConfig) -> float:
    """Transmission cost of the dense float32 message: C_m H_m W_m x 4 B x comm_hz (B/s)."""
    return float(dense_message_nbytes(cfg.msg_channels, cfg.msg_height, cfg.msg_width) * cfg.comm_hz)
