"""Pair geometry g_t and temporal confidence kappa_t of a vehicle-infrastructure pair (Sec. 3.2.2).

The sample builder stores g_t with kappa_t as its last entry
(:data:`v2xwam_lite.contract.KAPPA_INDEX`); the model reads kappa_t from the batch and never
recomputes it.
"""
from __future__ import annotations

import math

import numpy as np
import torch

from ..geometry import Transform3D


def temporal_confidence(dt, tau_c: float):
    """Temporal confidence kappa_t = exp(-|dt| / tau_c) (eq:temporal_confidence).

    Args:
        dt: sensor timestamp difference in seconds (float, numpy array or tensor).
        tau_c: time constant in seconds (``ModelConfig.tau_c``).
    Returns:
        kappa in (0, 1], same type as ``dt``.
    """
    if tau_c <= 0:
        raise ValueError(f"temporal_confidence: tau_c must be > 0, got {tau_c}")
    if isinstance(dt, torch.Tensor):
        return torch.exp(-dt.abs() / tau_c)
    if isinstance(dt, (int, float)):
        return math.exp(-abs(dt) / tau_c)
    return np.exp(-np.abs(dt) / tau_c)


def pair_geometry(dx, dy, dpsi, dt, tau_c: float) -> torch.Tensor:
    """Pair geometry g_t = [dx, dy, sin dpsi, cos dpsi, dt, kappa_t] (eq:pair_geometry).

    Computed in float64 and returned as float32.

    Args:
        dx, dy: infrastructure LiDAR position in the ego frame, metres (floats or tensors (...)).
        dpsi: its yaw in the ego frame, radians; dt: t_inf - t_veh, seconds.
        tau_c: time constant of :func:`temporal_confidence`, seconds.
    Returns:
        (..., 6) float32 tensor.
    """
    dx, dy, dpsi, dt = (torch.as_tensor(v, dtype=torch.float64) for v in (dx, dy, dpsi, dt))
    g = torch.stack([dx, dy, torch.sin(dpsi), torch.cos(dpsi), dt, temporal_confidence(dt, tau_c)], dim=-1)
    return g.float()


def pose_pair_geometry(inf_to_ego: Transform3D, dt: float, tau_c: float) -> np.ndarray:
    """:func:`pair_geometry` of the infrastructure LiDAR pose in the current ego frame.

    Args:
        inf_to_ego: infrastructure LiDAR -> current ego frame; (dx, dy) is its translation
            and dpsi its yaw.
        dt: t_inf - t_veh, seconds. tau_c: seconds.
    Returns:
        (6,) float32.
    """
    return pair_geometry(inf_to_ego.t[0], inf_to_ego.t[1], inf_to_ego.yaw, dt, tau_c).numpy()
