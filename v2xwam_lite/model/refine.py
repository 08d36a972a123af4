"""Sec. 3.5.1-2 world-aware trajectory refinement and cross-task gradient routing.

The refiner pairs each selected planning token q_{k*,tau} with the world token w_tau of the same
step and predicts a bounded correction that grows with the horizon (eq:trajectory_correction);
the refined trajectory is clipped to the planning range (eq:trajectory_refinement) and the
actions are recomputed from it (eq:action_sequence). The output layer of f_ref is zero-initialised,
so refinement starts as the identity and training learns only what the world consequences add.

``route_gradient`` (eq:gradient_routing) keeps a forward value and scales its gradient.
"""
from __future__ import annotations

import torch
import torch.nn as nn

from ..config import ModelConfig
from .planner import action_sequence, horizon_fraction, mlp


def route_gradient(x: torch.Tensor, alpha: float) -> torch.Tensor:
    """G_alpha(x) = sg(x) + alpha (x - sg(x)) (eq:gradient_routing).

    The forward value is exactly x (x - sg(x) is exactly zero); the backward gradient is
    multiplied by alpha (alpha = 0 cuts the path, alpha = 1 leaves it unchanged).
    """
    x_sg = x.detach()
    return x_sg + alpha * (x - x_sg)


class Refiner(nn.Module):
    """f_ref of eq:wam_factorization: (P^(0), q_{k*}, W) -> refined trajectory and actions.

    With ``cfg.coupling`` False ("w/o World-Action Coupling") the correction is zero and the
    refined trajectory is the preliminary one.
    """

    def __init__(self, cfg: ModelConfig):
        super().__init__()
        self.cfg = cfg
        d = cfg.d_model
        # f_ref = LayerNorm over [q; w] (the two tokens come from different branches), then a
        # two-layer MLP whose zero output layer makes the refinement start as the identity
        self.norm = nn.LayerNorm(2 * d)
        self.f_ref = mlp(2 * d, d, 2, zero_last=True)
        self.register_buffer("s_ref", torch.tensor(cfg.s_ref, dtype=torch.float32), persistent=False)
        self.register_buffer("s_plan", torch.tensor(cfg.s_plan, dtype=torch.float32), persistent=False)

    def correction(self, q_selected: torch.Tensor, world_tokens: torch.Tensor) -> torch.Tensor:
        """Delta p_tau = s_ref h_tau^gamma_r tanh(f_ref([q_{k*,tau}; w_tau])) (eq:trajectory_correction).

        q_selected, world_tokens (B, T, d) -> (B, T, 2) metres, |Delta p| <= s_ref h^gamma_r per axis.
        """
        T = q_selected.shape[1]
        h = horizon_fraction(T, q_selected.device, q_selected.dtype)  # (T,)
        bound = self.s_ref * h[:, None] ** self.cfg.gamma_r  # (T, 2)
        feat = self.norm(torch.cat([q_selected, world_tokens], dim=-1))  # (B, T, 2d)
        return bound * torch.tanh(self.f_ref(feat))  # (B, T, 2)

    def forward(self, traj_prelim: torch.Tensor, q_selected: torch.Tensor,
                world_tokens: torch.Tensor) -> dict:
        """Refine P^(0): p_tau = clip(p^(0)_tau + Delta p_tau, -s_p, s_p) (eq:trajectory_refinement).

        Args:
            traj_prelim: (B, T, 2) preliminary trajectory, metres.
            q_selected: (B, T, d) selected planning tokens.
            world_tokens: (B, T, d) world-consequence tokens.
        Returns:
            dict traj (B, T, 2), traj_delta (B, T, 2), and actions (B, T, 2) recomputed from traj
            (eq:action_sequence); metres.
        """
        if traj_prelim.dim() != 3:
            raise ValueError(f"refiner: traj_prelim must be (B, T, 2), got {tuple(traj_prelim.shape)}")
        (B, T, _), d = traj_prelim.shape, self.cfg.d_model
        expected = (("traj_prelim", traj_prelim, (B, T, 2)), ("q_selected", q_selected, (B, T, d)),
                    ("world_tokens", world_tokens, (B, T, d)))
        for name, x, shape in expected:
            if tuple(x.shape) != shape:
                raise ValueError(f"refiner: {name} must have shape {shape}, got {tuple(x.shape)}")
        if self.cfg.coupling:
            delta = self.correction(q_selected, world_tokens)  # (B, T, 2)
        else:
            delta = torch.zeros_like(traj_prelim)  # (B, T, 2)
        traj = torch.clamp(traj_prelim + delta, -self.s_plan, self.s_plan)  # (B, T, 2)
        return dict(traj=traj, traj_delta=delta, actions=action_sequence(traj))
