"""What the metrics of both protocols share: horizons, ratios of sums, shape checks, transmission cost.

Horizons are 1-based steps (2, 4, 6 at 0.5 s = 1, 2, 3 s); results are keyed ``"1s"``, ``"2s"``,
``"3s"``, ``"avg"`` (the arithmetic mean of the horizons) and ``"per_step"`` where it applies. A
value without any valid sample is ``nan``.
"""
from __future__ import annotations

import numpy as np
import torch

DEFAULT_STEPS = (2, 4, 6)


def horizon_label(step: int, dt: float = 0.5) -> str:
    """Name of a 1-based step as a time, e.g. step 4 at 0.5 s -> ``"2s"``."""
    return f"{step * dt:g}s"


def _check_steps(steps, horizon: int) -> tuple:
    steps = tuple(int(s) for s in steps)
    if not steps or min(steps) < 1 or max(steps) > horizon:
        raise ValueError(f"steps={steps} must be 1-based steps within 1..{horizon}")
    return steps


def _ratio(num, den, scale: float = 1.0):
    """Elementwise ``scale * num / den`` with nan where ``den`` is 0 (numpy float64)."""
    num, den = np.asarray(num, dtype=np.float64), np.asarray(den, dtype=np.float64)
    with np.errstate(invalid="ignore", divide="ignore"):
        return np.where(den > 0, scale * num / np.where(den > 0, den, 1.0), np.nan)


def _table(values: dict, steps, dt: float) -> dict:
    """Horizon dict ``{"1s": .., "2s": .., "avg": ..}`` from {step: value}."""
    out = {horizon_label(s, dt): float(values[s]) for s in steps}
    out["avg"] = float(np.mean([values[s] for s in steps]))
    return out


def _f64(x: torch.Tensor) -> np.ndarray:
    return x.detach().to("cpu", torch.float64).numpy()


def _shape(x, shape: tuple, name: str) -> torch.Tensor:
    """Tensor of ``x`` checked against ``shape`` (None = any size)."""
    x = torch.as_tensor(x)
    if x.dim() != len(shape) or any(s is not None and s != g for s, g in zip(shape, x.shape)):
        raise ValueError(f"{name} has shape {tuple(x.shape)}, expected {shape}")
    return x


def transmission_cost(message_bytes: float, hz: float = 2.0) -> float:
    """Transmission cost in B/s: bytes per message (payload + scales) times the message rate."""
    return float(message_bytes) * float(hz)

