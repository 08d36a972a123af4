"""Sec. 3.2.2 reliability-aware V2X fusion (eq:spatial_reliability .. eq:world_feature) and F^h.

After decoding, the infrastructure message C^d is weighted by a reliability map
``R = kappa_t R_spa`` (temporal confidence times a learned spatial map) and fused with the ego
representation E and the map encoding F^map into the shared scene feature F^c; a
geometry-dominant feature F^w and a full-grid feature F^h feed the world model.

Absent messages: where ``infra_valid`` is False the effective message C~ is multiplied by 0,
so that sample receives no infrastructure contribution (R reported for it is 0 as well).
``cfg.reliability = False`` ("w/o Reliability"): R = 1 everywhere (neither kappa nor R_spa).
``cfg.use_infra = False`` ("Ego Only"): the modules here are built without the message inputs.

The pair geometry g_t, with the temporal confidence kappa_t as its last entry, is built by the
data pipeline (data/pair.py); the model reads ``kappa_t = g_t[..., KAPPA_INDEX]`` from the batch
(it never recomputes it) and feeds the normalized g_t to a condition token (latent.py).
"""
from __future__ import annotations

import torch
import torch.nn as nn
import torch.nn.functional as F

from ..config import GridConfig, ModelConfig
from ..contract import KAPPA_INDEX
from .encoder import DWBlock, PatchConv, conv_norm_act, feature_stride, norm_groups, upsample_bilinear


# --------------------------------------------------------------------------- g_t as the model reads it
def normalize_pair_geometry(g: torch.Tensor, grid: GridConfig, tau_c: float) -> torch.Tensor:
    """Normalized g_t for the condition token: dx, dy over the grid extent, dt over tau_c.

    Args:
        g: (B, 6) pair geometry. Returns (B, 6).
    """
    scale = g.new_tensor([grid.x_max - grid.x_min, grid.y_max - grid.y_min, 1.0, 1.0, tau_c, 1.0])
    return g / scale


def pair_kappa(g: torch.Tensor) -> torch.Tensor:
    """kappa_t as the batch carries it: the last entry of the pair geometry, (B, 6) -> (B,)."""
    return g[..., KAPPA_INDEX]


# --------------------------------------------------------------------------- reliability
class SpatialReliability(nn.Module):
    """R_spa = sigmoid(f_rel([G^e; C^d])) (eq:spatial_reliability); (B, 1, h, w)."""

    def __init__(self, channels: int):
        super().__init__()
        hidden = max(channels // 2, 4)
        self.f_rel = nn.Sequential(conv_norm_act(2 * channels, hidden, 1), nn.Conv2d(hidden, 1, 3, padding=1))

    def forward(self, g_ego: torch.Tensor, c_dec: torch.Tensor) -> torch.Tensor:
        return torch.sigmoid(self.f_rel(torch.cat([g_ego, c_dec], dim=1)))  # (B, 1, h, w)


def effective_message(c_dec, r_spa, kappa, valid, reliability: bool = True):
    """R = kappa_t R_spa and C~ = R * C^d (eq:effective_message), zero where no message arrived.

    Args:
        c_dec: (B, C, h, w) decoded message C^d.
        r_spa: (B, 1, h, w) spatial reliability.
        kappa: (B,) temporal confidence.
        valid: (B,) bool, an infrastructure frame was paired.
        reliability: False gives R = 1 ("w/o Reliability").
    Returns:
        (C~ (B, C, h, w), R (B, 1, h, w)); R includes the validity mask.
    """
    mask = valid.to(c_dec.dtype)[:, None, None, None]  # (B, 1, 1, 1)
    if reliability:
        r = kappa.to(c_dec.dtype)[:, None, None, None] * r_spa  # (B, 1, h, w)
    else:
        r = torch.ones_like(r_spa)
    r = r * mask
    return r * c_dec, r  # (B, C, h, w), (B, 1, h, w)


# --------------------------------------------------------------------------- fusion
class MapEncoder(nn.Module):
    """F^map: the drivable raster (B, 1, X, Y) encoded at the feature resolution (B, Cb, h, w).

    A strided patch conv, GroupNorm, GELU; spatial context comes from f_fus after it.
    """

    def __init__(self, cfg: ModelConfig):
        super().__init__()
        cb = cfg.bev_channels
        self.net = nn.Sequential(PatchConv(1, cb, feature_stride(cfg)), nn.GroupNorm(norm_groups(cb), cb),
                                 nn.GELU())

    def forward(self, drivable: torch.Tensor) -> torch.Tensor:
        return self.net(drivable)  # (B, Cb, h, w)


class SceneFusion(nn.Module):
    """F^c = E + f_fus([E; C~; F^map]) (eq:scene_fusion); without infrastructure [E; F^map]."""

    def __init__(self, channels: int, use_infra: bool = True):
        super().__init__()
        n_in = 3 if use_infra else 2
        self.f_fus = nn.Sequential(conv_norm_act(n_in * channels, channels, 1), DWBlock(channels))

    def forward(self, e, f_map, c_eff=None) -> torch.Tensor:
        parts = [e, f_map] if c_eff is None else [e, c_eff, f_map]
        return e + self.f_fus(torch.cat(parts, dim=1))  # (B, Cb, h, w)


class WorldFeature(nn.Module):
    """F^w = f_geo([G^e; C~]) + alpha_w F^c, alpha_w = sigmoid(eta_w) (eq:world_feature).

    F^c is mapped to the world width by a 1 x 1 conv only when ``world_channels`` differs from
    ``bev_channels`` (the presets keep them equal, so the residual is exactly alpha_w F^c).
    """

    def __init__(self, cfg: ModelConfig):
        super().__init__()
        cb, cw = cfg.bev_channels, cfg.world_channels
        n_in = 2 if cfg.use_infra else 1
        self.f_geo = nn.Sequential(conv_norm_act(n_in * cb, cw, 1), DWBlock(cw))
        self.eta_w = nn.Parameter(torch.tensor(0.0))  # alpha_w = 0.5 at start: not given in the paper
        self.fc_proj = nn.Identity() if cw == cb else nn.Conv2d(cb, cw, 1)

    @property
    def alpha(self) -> torch.Tensor:
        return torch.sigmoid(self.eta_w)

    def forward(self, g_ego, f_c, c_eff=None) -> torch.Tensor:
        parts = [g_ego] if c_eff is None else [g_ego, c_eff]
        return self.f_geo(torch.cat(parts, dim=1)) + self.alpha * self.fc_proj(f_c)  # (B, Cw, h, w)


class HighResFeature(nn.Module):
    """F^h at the full grid: fuse the high-res ego BEV feature, up(C~) and up(F^w) (Sec. 3.2.2).

    ``F^h = GELU(W_e hr_e + up(W_c C~ + W_w F^w))`` with 1 x 1 projections. The projections of
    C~ and F^w run at the feature resolution before the bilinear upsampling (a 1 x 1 conv
    commutes with bilinear interpolation), so the full-grid work is a few passes over
    ``hr_channels`` channels; the spatial detail comes from the 3 x 3 high-resolution stem, and
    the world decoder applies its own depthwise 3 x 3 after fusing with F^h.
    """

    def __init__(self, cfg: ModelConfig):
        super().__init__()
        ch = cfg.hr_channels
        self.proj_ego = nn.Conv2d(ch, ch, 1)
        self.proj_msg = nn.Conv2d(cfg.bev_channels, ch, 1, bias=False) if cfg.use_infra else None
        self.proj_world = nn.Conv2d(cfg.world_channels, ch, 1, bias=False)

    def forward(self, hr_ego, f_w, c_eff=None) -> torch.Tensor:
        """hr_ego (B, Chr, X, Y), f_w (B, Cw, h, w), c_eff (B, Cb, h, w) or None -> (B, Chr, X, Y)."""
        low = self.proj_world(f_w)  # (B, Chr, h, w)
        if c_eff is not None:
            low = low + self.proj_msg(c_eff)
        up = upsample_bilinear(low, hr_ego.shape[-2:])  # (B, Chr, X, Y)
        return F.gelu(self.proj_ego(hr_ego) + up)  # (B, Chr, X, Y)
