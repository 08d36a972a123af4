"""Shared test helpers: a random batch of the full contract (DESIGN.md section 4).

Import from a test file as ``from utils import random_batch`` (pytest puts ``tests/`` on
``sys.path`` because the folder has no ``__init__.py``).
"""
from __future__ import annotations

import math

import torch

from v2xwam_lite import ModelConfig

N_AGENTS = 3  # padded actor count of the random batch


def _rand(gen, *shape):
    return torch.rand(*shape, generator=gen)


def _randn(gen, *shape):
    return torch.randn(*shape, generator=gen)


def _inputs(cfg: ModelConfig, b: int, gen: torch.Generator) -> dict:
    """Model inputs: images, BEV histories, ego history/state, command, g_t, map, infra_valid."""
    h, s, X, Y = cfg.history, cfg.img_size, cfg.grid.nx, cfg.grid.ny
    bev = lambda: torch.cat([(_rand(gen, b, h, 1, X, Y) < 0.1).float(), _rand(gen, b, h, 2, X, Y)], dim=2)
    speed = 2.0 + 8.0 * _rand(gen, b)  # m/s forward
    steps = torch.arange(-(h - 1), 1, dtype=torch.float32) * cfg.step_dt  # (H,) seconds, last 0
    ego_hist = torch.stack([speed[:, None] * steps, 0.1 * _randn(gen, b, h)], dim=-1)  # (B, H, 2)
    ego_hist[:, -1] = 0.0
    ego_state = torch.cat([speed[:, None], 0.3 * _randn(gen, b, 4)], dim=1)  # (B, 5)
    dt = 0.2 * _randn(gen, b)
    dpsi = math.pi * (2 * _rand(gen, b) - 1)
    geometry = torch.stack([40 * _randn(gen, b), 20 * _randn(gen, b), torch.sin(dpsi), torch.cos(dpsi),
                            dt, torch.exp(-dt.abs() / cfg.tau_c)], dim=1)  # (B, 6)
    return {"img_ego": _rand(gen, b, 3, s, s), "img_inf": _rand(gen, b, 3, s, s),
            "bev_ego": bev(), "bev_inf": bev(), "ego_hist": ego_hist, "ego_state": ego_state,
            "command": torch.randint(0, 4, (b,), generator=gen), "pair_geometry": geometry,
            "drivable": (_rand(gen, b, 1, X, Y) < 0.5).float(),
            "infra_valid": torch.ones(b, dtype=torch.bool)}


def _targets(cfg: ModelConfig, b: int, gen: torch.Generator) -> dict:
    """Targets and masks: trajectory, occupancy, flow, future and present actors."""
    T, X, Y, n = cfg.horizon, cfg.grid.nx, cfg.grid.ny, N_AGENTS
    tau = torch.arange(1, T + 1, dtype=torch.float32) * cfg.step_dt
    traj = torch.stack([6.0 * tau.expand(b, T), 0.2 * _randn(gen, b, T)], dim=-1)  # (B, T, 2)
    agents = torch.cat([60 * _rand(gen, b, T, n, 2) - 20, 4.0 + _rand(gen, b, T, n, 1),
                        1.8 + 0.2 * _rand(gen, b, T, n, 1), math.pi * (2 * _rand(gen, b, T, n, 1) - 1)], -1)
    present = torch.cat([agents[:, 0], 3 * _randn(gen, b, n, 2)], dim=-1)  # (B, N, 7)
    return {"traj": traj, "traj_valid": torch.ones(b, T, dtype=torch.bool),
            "occ_present": (_rand(gen, b, X, Y) < 0.05).float(),
            "occ": (_rand(gen, b, T, X, Y) < 0.05).float(), "world_valid": torch.ones(b, T, dtype=torch.bool),
            "flow": _randn(gen, b, T, 2, X, Y), "flow_valid": _rand(gen, b, T, X, Y) < 0.05,
            "agents": agents, "agents_valid": _rand(gen, b, T, n) < 0.8,
            "agents_present": present, "agents_present_valid": _rand(gen, b, n) < 0.8}


def random_batch(cfg: ModelConfig, batch_size: int = 2, generator: torch.Generator | None = None) -> dict:
    """A random collated batch of the full contract for ``cfg`` (grid cfg.grid, images cfg.img_size).

    Args:
        cfg: model config giving H, T, the grid and the image size.
        batch_size: B.
        generator: torch.Generator for reproducibility (a fresh one seeded 0 when None).
    Returns:
        dict of tensors with batch dimension first, plus ``meta`` (lists, as after collate).
    """
    gen = generator if generator is not None else torch.Generator().manual_seed(0)
    b = batch_size
    batch = {**_inputs(cfg, b, gen), **_targets(cfg, b, gen)}
    batch["meta"] = {"sequence": ["0000"] * b, "vehicle_frame": [f"{i:06d}" for i in range(b)],
                     "infrastructure_frame": [f"{i + 100:06d}" for i in range(b)],
                     "timestamp": [float(i) for i in range(b)]}
    return batch
