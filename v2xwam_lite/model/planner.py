"""Sec. 3.3 multimodal action proposal: K trajectory candidates around a constant-velocity prior.

Pipeline (eq:planning_query .. eq:action_sequence):

1. queries ``q^(0)_{k,tau} = e^mode_k + e^time_tau + lambda_z z_bar`` for all K modes and T steps;
2. one self-attention block over the K * T queries, then ``planner_layers`` cross-attention
   blocks to the scene latents Z (pre-norm, MLP, residuals) give the planning tokens q_{k,tau};
3. each candidate is the constant-velocity prior scaled by a progress factor rho_k plus a bounded
   residual that grows with the horizon, clipped to the planning range [-s_p, s_p];
4. a mode-scoring head gives l_k; the argmax candidate is the preliminary plan P^(0), whose
   waypoint increments are the prospective actions A-hat.

The residual head f_res and the progress head f_rho have zero-initialised output layers, so at
initialisation every candidate equals the constant-velocity prior with rho = 1: training starts
from the physical prior and learns departures from it, instead of from random trajectories that
can be tens of metres off.

Frames and units: ego frame (x forward, y left), metres; velocities in m/s; T steps of
``step_dt`` seconds.
"""
from __future__ import annotations

import torch
import torch.nn as nn

from ..config import ModelConfig


def cv_prior(velocity: torch.Tensor, T: int, dt: float) -> torch.Tensor:
    """Constant-velocity prior p^cv_tau = tau dt v_t (eq:cv_prior).

    Args:
        velocity: (B, 2) current physical ego velocity (vx, vy), m/s, ego frame.
        T: number of future steps.
        dt: seconds per step.
    Returns:
        (B, T, 2) waypoints in metres for tau = 1..T.
    """
    if velocity.dim() != 2 or velocity.shape[-1] != 2:
        raise ValueError(f"cv_prior: velocity must be (B, 2), got {tuple(velocity.shape)}")
    tau = torch.arange(1, T + 1, device=velocity.device, dtype=velocity.dtype)  # (T,)
    return tau[None, :, None] * dt * velocity[:, None, :]  # (B, T, 2)


def action_sequence(traj: torch.Tensor) -> torch.Tensor:
    """Waypoint increments a_tau = p_tau - p_{tau-1} with p_0 = 0 (eq:action_sequence).

    Args:
        traj: (..., T, 2) waypoints in metres.
    Returns:
        (..., T, 2) actions in metres per step; they sum to the final waypoint.
    """
    if traj.dim() < 2 or traj.shape[-1] != 2:
        raise ValueError(f"action_sequence: traj must be (..., T, 2), got {tuple(traj.shape)}")
    prev = torch.cat([torch.zeros_like(traj[..., :1, :]), traj[..., :-1, :]], dim=-2)  # (..., T, 2)
    return traj - prev


def horizon_fraction(T: int, device=None, dtype=torch.float32) -> torch.Tensor:
    """Normalised horizon h_tau = tau / T for tau = 1..T, shape (T,)."""
    return torch.arange(1, T + 1, device=device, dtype=dtype) / T


def edit_plan(traj: torch.Tensor, speed_scale: float = 1.0, lateral_offset: float = 0.0) -> torch.Tensor:
    """An edited prospective plan p'_tau = s p_tau + h_tau [0, lateral_offset], h_tau = tau / T.

    ``speed_scale`` s stretches every waypoint along the plan (s = 0.5 covers half the distance in
    the same time, 0 stands still); ``lateral_offset`` (metres, + left) grows linearly to its full
    value at the last step, so the edited plan still starts at the ego origin.

    Args:
        traj: (..., T, 2) waypoints, metres.
    Returns:
        (..., T, 2) edited waypoints, metres.
    """
    h = horizon_fraction(traj.shape[-2], traj.device, traj.dtype)  # (T,)
    return speed_scale * traj + torch.stack([torch.zeros_like(h), lateral_offset * h], dim=-1)  # (..., T, 2)


def mlp(d_in: int, d_hidden: int, d_out: int, zero_last: bool = False) -> nn.Sequential:
    """Two-layer GELU MLP; ``zero_last`` zero-initialises the output layer (weights and bias)."""
    net = nn.Sequential(nn.Linear(d_in, d_hidden), nn.GELU(), nn.Linear(d_hidden, d_out))
    if zero_last:
        nn.init.zeros_(net[-1].weight)
        nn.init.zeros_(net[-1].bias)
    return net


class AttentionBlock(nn.Module):
    """Pre-norm attention block: x + Attn(LN(x), LN(kv)), then x + MLP(LN(x)).

    With ``kv=None`` it is self-attention over x; otherwise cross-attention from x to kv.
    """

    def __init__(self, d: int, heads: int, mlp_ratio: int = 4):
        super().__init__()
        self.norm_q = nn.LayerNorm(d)
        self.norm_kv = nn.LayerNorm(d)
        self.attn = nn.MultiheadAttention(d, heads, batch_first=True)
        self.norm_mlp = nn.LayerNorm(d)
        self.mlp = mlp(d, mlp_ratio * d, d)

    def forward(self, x: torch.Tensor, kv: torch.Tensor | None = None) -> torch.Tensor:
        """x (B, N, d), kv (B, M, d) or None -> (B, N, d)."""
        q = self.norm_q(x)  # (B, N, d)
        src = q if kv is None else self.norm_kv(kv)  # (B, M, d)
        x = x + self.attn(q, src, src, need_weights=False)[0]  # (B, N, d)
        return x + self.mlp(self.norm_mlp(x))  # (B, N, d)


class MultimodalPlanner(nn.Module):
    """f_plan of eq:wam_factorization: Z, v_t -> K candidates, scores, P^(0), A-hat, tokens Q."""

    def __init__(self, cfg: ModelConfig):
        super().__init__()
        self.cfg = cfg
        d, K, T = cfg.d_model, cfg.modes, cfg.horizon
        # learnable mode and horizon embeddings of eq:planning_query; small normal init as for
        # transformer position embeddings, so that distinct modes start from distinct queries
        self.mode_emb = nn.Parameter(0.02 * torch.randn(K, d))  # (K, d)
        self.time_emb = nn.Parameter(0.02 * torch.randn(T, d))  # (T, d)
        self.self_block = AttentionBlock(d, cfg.heads)
        self.cross_blocks = nn.ModuleList(AttentionBlock(d, cfg.heads)
                                          for _ in range(cfg.planner_layers))
        self.norm_out = nn.LayerNorm(d)
        self.f_rho = mlp(d, d, 1, zero_last=True)    # eq:progress_factor, starts at rho = 1
        self.f_res = mlp(d, d, 2, zero_last=True)    # eq:trajectory_candidate, starts at zero residual
        self.f_score = mlp(d, d, 1)                  # mode-scoring head l_k (eq:mode_selection)
        self.register_buffer("s_res", torch.tensor(cfg.s_res, dtype=torch.float32), persistent=False)
        self.register_buffer("s_plan", torch.tensor(cfg.s_plan, dtype=torch.float32), persistent=False)

    def initial_queries(self, z_bar: torch.Tensor) -> torch.Tensor:
        """q^(0)_{k,tau} = e^mode_k + e^time_tau + lambda_z z_bar (eq:planning_query).

        Args:
            z_bar: (B, d) mean-pooled scene latent.
        Returns:
            (B, K, T, d) initial planning queries.
        """
        q = self.mode_emb[:, None, :] + self.time_emb[None, :, :]  # (K, T, d)
        return q[None] + self.cfg.lambda_z * z_bar[:, None, None, :]  # (B, K, T, d)

    def plan_tokens(self, Z: torch.Tensor) -> torch.Tensor:
        """Self-attention over all K * T queries, then cross-attention blocks to Z.

        Args:
            Z: (B, Nz, d) scene latents.
        Returns:
            (B, K, T, d) planning tokens q_{k,tau}.
        """
        B, K, T, d = Z.shape[0], self.cfg.modes, self.cfg.horizon, self.cfg.d_model
        q = self.initial_queries(Z.mean(dim=1)).reshape(B, K * T, d)  # (B, K*T, d)
        q = self.self_block(q)  # (B, K*T, d)
        for block in self.cross_blocks:
            q = block(q, Z)  # (B, K*T, d)
        return self.norm_out(q).reshape(B, K, T, d)  # (B, K, T, d)

    def progress_factor(self, q: torch.Tensor) -> torch.Tensor:
        """rho_k = 1 + lambda_rho tanh(f_rho(q_bar_k)) (eq:progress_factor); q (B, K, T, d) -> (B, K)."""
        q_bar = q.mean(dim=2)  # (B, K, d)
        return 1.0 + self.cfg.lambda_rho * torch.tanh(self.f_rho(q_bar).squeeze(-1))  # (B, K)

    def candidates(self, q: torch.Tensor, rho: torch.Tensor, prior: torch.Tensor) -> torch.Tensor:
        """p^(k)_tau = rho_k p^cv_tau + s_res h_tau^gamma_p tanh(f_res(q)) (eq:trajectory_candidate).

        Each candidate is then clipped to the planning range [-s_p, s_p] per axis.

        Args:
            q: (B, K, T, d) planning tokens; rho: (B, K); prior: (B, T, 2) metres.
        Returns:
            (B, K, T, 2) candidate waypoints, metres.
        """
        h = horizon_fraction(self.cfg.horizon, q.device, q.dtype)  # (T,)
        bound = self.s_res * h[:, None] ** self.cfg.gamma_p  # (T, 2)
        residual = bound * torch.tanh(self.f_res(q))  # (B, K, T, 2)
        p = rho[:, :, None, None] * prior[:, None] + residual  # (B, K, T, 2)
        return torch.clamp(p, -self.s_plan, self.s_plan)  # (B, K, T, 2)

    @staticmethod
    def select(modes: torch.Tensor, logits: torch.Tensor, q: torch.Tensor):
        """k* = argmax_k l_k, P^(0) = P^(k*) (eq:mode_selection).

        Args:
            modes: (B, K, T, 2); logits: (B, K); q: (B, K, T, d).
        Returns:
            (k* (B,) long, P^(0) (B, T, 2), q_{k*} (B, T, d)).
        """
        k_star = logits.argmax(dim=1)  # (B,)
        batch = torch.arange(modes.shape[0], device=modes.device)  # (B,)
        return k_star, modes[batch, k_star], q[batch, k_star]

    def forward(self, Z: torch.Tensor, velocity: torch.Tensor) -> dict:
        """Plan K candidates and select the preliminary one.

        Args:
            Z: (B, Nz, d) scene latents.
            velocity: (B, 2) current ego velocity (vx, vy), m/s, ego frame.
        Returns:
            dict with modes (B, K, T, 2), mode_logits (B, K), mode_index (B,) long, rho (B, K),
            cv_prior (B, T, 2), traj_prelim (B, T, 2), actions_prelim (B, T, 2),
            queries (B, K, T, d), q_selected (B, T, d). Positions in metres.
        """
        self._check(Z, velocity)
        q = self.plan_tokens(Z)  # (B, K, T, d)
        prior = cv_prior(velocity, self.cfg.horizon, self.cfg.step_dt)  # (B, T, 2)
        rho = self.progress_factor(q)  # (B, K)
        modes = self.candidates(q, rho, prior)  # (B, K, T, 2)
        logits = self.f_score(q.mean(dim=2)).squeeze(-1)  # (B, K)
        k_star, traj_prelim, q_sel = self.select(modes, logits, q)
        return dict(modes=modes, mode_logits=logits, mode_index=k_star, rho=rho, cv_prior=prior,
                    traj_prelim=traj_prelim, actions_prelim=action_sequence(traj_prelim),
                    queries=q, q_selected=q_sel)

    def _check(self, Z: torch.Tensor, velocity: torch.Tensor) -> None:
        """Raise ValueError on wrongly shaped planner inputs."""
        if Z.dim() != 3 or Z.shape[-1] != self.cfg.d_model:
            raise ValueError(f"planner: Z must be (B, Nz, {self.cfg.d_model}), got {tuple(Z.shape)}")
        if velocity.shape != (Z.shape[0], 2):
            raise ValueError(f"planner: velocity must be ({Z.shape[0]}, 2), got {tuple(velocity.shape)}")
