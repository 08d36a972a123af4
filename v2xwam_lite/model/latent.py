"""Sec. 3.2.3 scene tokenization and latent resampling (eq:scene_resampler).

1. A convolutional tokenizer (kernel = stride = ``cfg.token_patch``) turns F^c into scene
   tokens; each token gets a 2-D coordinate embedding: a learned MLP of Fourier features of its
   centre, in normalized BEV coordinates computed by :class:`BEVGrid`.
2. Three condition tokens: (1) the ego history positions with their first and second
   temporal differences, (2) the ego state with the normalized pair geometry g_t (dx, dy over
   the grid extent, dt over tau_c), (3) an embedding of the route command.
3. N_z learned latent queries Z^(0) cross-attend to all tokens T for L_r layers,
   Z^(l+1) = A_l(Z^(l), T, T), each A_l a pre-norm cross-attention plus MLP with residuals.
"""
from __future__ import annotations

import math

import torch
import torch.nn as nn

from ..config import ModelConfig
from ..contract import N_COMMANDS  # follow, left, right, stop
from ..geometry import BEVGrid
from .encoder import PatchConv, feature_stride

N_FOURIER = 4             # not given in the paper; frequencies 1, 2, 4, 8 resolve a 16 x 16 token grid
# Ego-state scales (vx, vy m/s; ax, ay m/s^2; yaw rate rad/s): not given in the paper; chosen so
# urban values (16 m/s forward, 8 m/s lateral, 4 m/s^2, 1 rad/s) map to about unit size.
STATE_SCALE = (16.0, 8.0, 4.0, 4.0, 1.0)


# --------------------------------------------------------------------------- scene tokens
def token_centres(cfg: ModelConfig) -> torch.Tensor:
    """Normalized (u_x, u_y) in [-1, 1] of each token's centre, (N_s, 2), row-major over (i, j)."""
    grid = BEVGrid(cfg.grid)
    cells = feature_stride(cfg) * cfg.token_patch  # grid cells per token side
    ni, nj = cfg.grid.nx // cells, cfg.grid.ny // cells
    ci = (torch.arange(ni, dtype=torch.float32) + 0.5) * cells  # continuous cell coordinate
    cj = (torch.arange(nj, dtype=torch.float32) + 0.5) * cells
    x, y = grid.cell_to_metric(*torch.meshgrid(ci, cj, indexing="ij"))  # metres, (ni, nj)
    u_y, u_x = grid.metric_to_normalized(x, y)
    return torch.stack([u_x, u_y], dim=-1).reshape(-1, 2)  # (N_s, 2)


def fourier_features(u: torch.Tensor, n_freq: int = N_FOURIER) -> torch.Tensor:
    """[sin(2^k pi u), cos(2^k pi u)] for k < n_freq; (..., D) -> (..., 2 D n_freq)."""
    freqs = math.pi * 2.0 ** torch.arange(n_freq, dtype=u.dtype, device=u.device)  # (F,)
    ang = (u[..., None] * freqs).flatten(-2)  # (..., D F)
    return torch.cat([torch.sin(ang), torch.cos(ang)], dim=-1)


class SceneTokenizer(nn.Module):
    """Conv tokenizer of F^c plus 2-D coordinate embeddings: (B, Cb, h, w) -> (B, N_s, d)."""

    def __init__(self, cfg: ModelConfig):
        super().__init__()
        h, w = cfg.feat_size
        if h % cfg.token_patch or w % cfg.token_patch:
            raise ValueError(f"ModelConfig: token_patch {cfg.token_patch} does not divide the feature size "
                             f"{h}x{w}")
        d = cfg.d_model
        self.patch = PatchConv(cfg.bev_channels, d, cfg.token_patch)
        self.register_buffer("centres", token_centres(cfg), persistent=False)  # (N_s, 2)
        self.coord_mlp = nn.Sequential(nn.Linear(4 * N_FOURIER, d), nn.GELU(), nn.Linear(d, d))

    def forward(self, f_c: torch.Tensor) -> torch.Tensor:
        tokens = self.patch(f_c).flatten(2).transpose(1, 2)  # (B, N_s, d), row-major like centres
        return tokens + self.coord_mlp(fourier_features(self.centres))[None]  # (B, N_s, d)


# --------------------------------------------------------------------------- condition tokens
def history_features(ego_hist: torch.Tensor) -> torch.Tensor:
    """Ego history positions with their first and second temporal differences.

    Args:
        ego_hist: (B, H, 2) past ego positions, metres, current ego frame.
    Returns:
        (B, 2 (H + (H-1) + (H-2))) = [P; dP; d2P] flattened.
    """
    d1 = ego_hist[:, 1:] - ego_hist[:, :-1]  # (B, H-1, 2)
    d2 = d1[:, 1:] - d1[:, :-1]  # (B, H-2, 2)
    return torch.cat([ego_hist.flatten(1), d1.flatten(1), d2.flatten(1)], dim=1)


def _mlp(d_in: int, d: int) -> nn.Sequential:
    return nn.Sequential(nn.Linear(d_in, d), nn.GELU(), nn.Linear(d, d))


class ConditionTokens(nn.Module):
    """The three condition tokens: history, ego state + normalized g_t, route command; (B, 3, d)."""

    def __init__(self, cfg: ModelConfig):
        super().__init__()
        h, d = cfg.history, cfg.d_model
        self.history = _mlp(2 * (h + max(h - 1, 0) + max(h - 2, 0)), d)
        self.state = _mlp(len(STATE_SCALE) + 6, d)
        self.command = nn.Embedding(N_COMMANDS, d)
        # metres per step: history positions and differences are measured in action units s_a
        self.register_buffer("hist_scale", torch.tensor(cfg.s_act, dtype=torch.float32), persistent=False)
        self.register_buffer("state_scale", torch.tensor(STATE_SCALE, dtype=torch.float32), persistent=False)

    def forward(self, ego_hist, ego_state, geometry_norm, command) -> torch.Tensor:
        """ego_hist (B, H, 2) m; ego_state (B, 5); geometry_norm (B, 6); command (B,) long -> (B, 3, d)."""
        t_hist = self.history(history_features(ego_hist / self.hist_scale))  # (B, d)
        t_state = self.state(torch.cat([ego_state / self.state_scale, geometry_norm], dim=1))  # (B, d)
        return torch.stack([t_hist, t_state, self.command(command)], dim=1)  # (B, 3, d)


# --------------------------------------------------------------------------- eq:scene_resampler
class CrossAttentionBlock(nn.Module):
    """A_l(Q, K, V): pre-norm multi-head cross-attention and MLP, each with a residual."""

    def __init__(self, d: int, heads: int, mlp_ratio: int = 4):
        super().__init__()
        self.norm_q, self.norm_kv, self.norm_mlp = nn.LayerNorm(d), nn.LayerNorm(d), nn.LayerNorm(d)
        self.attn = nn.MultiheadAttention(d, heads, batch_first=True)
        self.mlp = nn.Sequential(nn.Linear(d, mlp_ratio * d), nn.GELU(), nn.Linear(mlp_ratio * d, d))

    def forward(self, z: torch.Tensor, tokens: torch.Tensor) -> torch.Tensor:
        """z (B, N_z, d), tokens (B, N_t, d) -> (B, N_z, d)."""
        kv = self.norm_kv(tokens)  # (B, N_t, d)
        z = z + self.attn(self.norm_q(z), kv, kv, need_weights=False)[0]
        return z + self.mlp(self.norm_mlp(z))  # (B, N_z, d)


class SceneResampler(nn.Module):
    """Z^(l+1) = A_l(Z^(l), T, T) for l < L_r, from N_z learned queries (eq:scene_resampler)."""

    def __init__(self, cfg: ModelConfig):
        super().__init__()
        if cfg.d_model % cfg.heads:
            raise ValueError(f"ModelConfig: d_model {cfg.d_model} is not divisible by heads {cfg.heads}")
        self.queries = nn.Parameter(0.02 * torch.randn(cfg.n_latents, cfg.d_model))  # Z^(0)
        self.blocks = nn.ModuleList(CrossAttentionBlock(cfg.d_model, cfg.heads)
                                    for _ in range(cfg.resampler_layers))

    def forward(self, tokens: torch.Tensor) -> torch.Tensor:
        """tokens T (B, N_t, d) -> Z (B, N_z, d)."""
        z = self.queries[None].expand(tokens.shape[0], -1, -1)  # (B, N_z, d)
        for block in self.blocks:
            z = block(z, tokens)
        return z
