"""Sec. 3.2.1 temporal multimodal agent encoding (eq:bev_difference .. eq:semantic_gate).

For each agent a in {ego, infrastructure} the SAME encoders run (the two agents are stacked
along the batch axis and encoded in one call):

1. the BEV history ``B_{t-H+1:t}`` (already in the current ego frame) is augmented with its
   consecutive differences ``dB_j = B_j - B_{j-1}`` and the channel concatenation
   ``[B_{t-H+1:t}; dB_{t-H+2:t}]`` (3H + 3(H-1) channels) is encoded into ``G_base`` at the
   feature resolution (``cfg.feat_size``, half the grid for the presets);
2. the two latest frames are encoded separately by a shared small conv into ``U^-`` and
   ``U^+``; their local correlation over the (2r+1)^2 displacements of Omega, the current
   feature, the signed difference and its magnitude are fused by ``f_mot`` and added to
   ``G_base``, giving ``G`` (eq:temporal_feature);
3. the current camera image goes through a small CNN trained from scratch (no pretrained
   weights), strided, then a 1 x 1 projection and a bilinear resize to the resolution of G.
   The camera view is NOT geometrically lifted to BEV (the paper does not lift it either):
   the resized map is a feature map the fusion convolutions can read, not a metric BEV map;
4. ego: ``E = fuse([G^e; img^e])``; infrastructure: ``I_sem = fuse([G^i; img^i])`` and the
   semantic gate ``I = (1 - a) G^i + a I_sem`` with ``a = sigmoid(eta_sem)`` (eq:semantic_gate).

The full-grid "high-resolution ego BEV feature" used for F^h (Sec. 3.2.2) is a shallow
full-resolution 3 x 3 stem on the current frame and its latest difference [B_t; dB_t] (ego
only; not given in the paper; chosen because the full-resolution detail is in the latest frame,
and a stem on all 3H + 3(H-1) channels costs far more: benchmarks/README.md).

``cfg.temporal = False`` ("w/o Temporal Modeling"): the encoder input is the current frame
``B_t`` alone (3 channels: no history frames, no differences), the per-frame encoder, the
local correlation and ``f_mot`` are not built, and ``G = G_base``. The high-resolution stem
sees only ``B_t``. The ego position history (a condition token, latent.py) is kept.

Tensor index convention: ``[..., i, j]`` with i along x (forward) and j along y (left).

Kernels (kernels.py, each equal to the plain expression it names): :func:`space_to_depth`,
:func:`channel_normalize`, the correlation volume, and the bilinear upsampling shared with fusion.py.
"""
from __future__ import annotations

import torch
import torch.nn as nn
import torch.nn.functional as F

from ..config import ModelConfig
from .kernels import channel_normalize, shifted_inner_products, space_to_depth, upsample_bilinear  # noqa: F401

# upsample_bilinear is not used here: fusion.py takes it from here with the other shared blocks


# --------------------------------------------------------------------------- building blocks
def norm_groups(channels: int) -> int:
    """Number of GroupNorm groups: the largest of 8, 4, 2, 1 that divides ``channels``."""
    return next(g for g in (8, 4, 2, 1) if channels % g == 0)


def conv_norm_act(c_in: int, c_out: int, kernel: int = 1) -> nn.Sequential:
    """Conv (same padding) + GroupNorm + GELU."""
    return nn.Sequential(nn.Conv2d(c_in, c_out, kernel, padding=kernel // 2, bias=False),
                         nn.GroupNorm(norm_groups(c_out), c_out), nn.GELU())


class PatchConv(nn.Module):
    """A k x k convolution with stride k (k = ``factor``), computed as space-to-depth + 1 x 1 conv.

    Equal to ``nn.Conv2d(c_in, c_out, k, stride=k)`` with weight ``proj.weight.view(c_out, c_in, k, k)``
    and the same bias: output channel o at cell (i, j) is b_o + sum_{c,a,b} W_{o,c,a,b} x_c(k i + a, k j + b).
    """

    def __init__(self, c_in: int, c_out: int, factor: int):
        super().__init__()
        self.factor = factor
        self.proj = nn.Conv2d(c_in * factor * factor, c_out, 1)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        if self.factor > 1:
            x = space_to_depth(x, self.factor)  # (B, C k^2, X / k, Y / k)
        return self.proj(x)


class DWBlock(nn.Module):
    """Depthwise-separable residual block: depthwise 3 x 3, GroupNorm, pointwise 1 x 1, GELU, residual."""

    def __init__(self, channels: int):
        super().__init__()
        self.dw = nn.Conv2d(channels, channels, 3, padding=1, groups=channels, bias=False)
        self.norm = nn.GroupNorm(norm_groups(channels), channels)
        self.pw = nn.Conv2d(channels, channels, 1)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        return x + F.gelu(self.pw(self.norm(self.dw(x))))  # (B, C, h, w)


def feature_stride(cfg: ModelConfig) -> int:
    """Integer ratio between the BEV grid and the feature resolution ``cfg.feat_size``."""
    (h, w), (nx, ny) = cfg.feat_size, (cfg.grid.nx, cfg.grid.ny)
    if nx % h or ny % w or nx // h != ny // w:
        raise ValueError(f"ModelConfig: grid {nx}x{ny} is not an integer multiple of the "
                         f"feature size {h}x{w} (msg_height x msg_width) with one stride")
    return nx // h


# --------------------------------------------------------------------------- eq:bev_difference
def bev_differences(bev: torch.Tensor) -> torch.Tensor:
    """Consecutive BEV differences dB_j = B_j - B_{j-1} (eq:bev_difference).

    Args:
        bev: (B, H, C, X, Y) BEV history, oldest first.
    Returns:
        (B, H - 1, C, X, Y) differences for j = t-H+2 .. t.
    """
    return bev[:, 1:] - bev[:, :-1]


def temporal_bev_input(bev: torch.Tensor, temporal: bool = True) -> torch.Tensor:
    """Encoder input: channel concat of B_{t-H+1:t} and dB_{t-H+2:t} (eq:bev_difference).

    Args:
        bev: (B, H, 3, X, Y) BEV history, oldest first.
        temporal: False keeps only the current frame B_t ("w/o Temporal Modeling").
    Returns:
        (B, 3H + 3(H-1), X, Y), or (B, 3, X, Y) when ``temporal`` is False.
    """
    if bev.dim() != 5:
        raise ValueError(f"temporal_bev_input: bev must be (B, H, C, X, Y), got {tuple(bev.shape)}")
    if not temporal:
        return bev[:, -1]  # (B, 3, X, Y)
    b, h, c, x, y = bev.shape
    diff = bev_differences(bev)  # (B, H-1, 3, X, Y)
    return torch.cat([bev.reshape(b, h * c, x, y), diff.reshape(b, (h - 1) * c, x, y)], dim=1)


def high_res_input(bev: torch.Tensor, temporal: bool = True) -> torch.Tensor:
    """Input of the high-resolution stem: [B_t; dB_t] (B, 6, X, Y), or B_t (B, 3, X, Y) without temporal."""
    if not temporal:
        return bev[:, -1]  # (B, 3, X, Y)
    return torch.cat([bev[:, -1], bev[:, -1] - bev[:, -2]], dim=1)  # (B, 6, X, Y)


def encoder_in_channels(cfg: ModelConfig) -> int:
    """Channels of :func:`temporal_bev_input`: 3H + 3(H-1), or 3 without temporal modeling."""
    c, h = cfg.bev_in, cfg.history
    return c * h + c * (h - 1) if cfg.temporal else c


# --------------------------------------------------------------------------- eq:local_correlation
def displacements(radius: int) -> list[tuple[int, int]]:
    """The displacements of Omega, (di, dj) in [-r, r]^2, di (x axis) outer, dj (y axis) inner."""
    return [(di, dj) for di in range(-radius, radius + 1) for dj in range(-radius, radius + 1)]


def local_correlation(u_plus: torch.Tensor, u_minus: torch.Tensor, radius: int) -> torch.Tensor:
    """Local correlation K(x, delta) = <N(U^+(x)), N(U^-(x + delta))> (eq:local_correlation).

    N is channel-wise L2 normalization, N(u) = u / max(||u||_2, eps) (:func:`channel_normalize`);
    U^- is read with zero padding outside the map, so displacements that leave the map give 0.
    The volume is ``sum_c N(U^+)_c(x) N(U^-)_c(x + delta)`` for every delta, computed by
    :func:`~v2xwam_lite.model.kernels.shifted_inner_products`.

    Args:
        u_plus, u_minus: (B, C, h, w) features of the latest and the previous BEV frame.
        radius: r; Omega has (2r+1)^2 displacements ordered as :func:`displacements`.
    Returns:
        (B, (2r+1)^2, h, w) cosine similarities in [-1, 1]; channel k is displacement
        ``displacements(radius)[k]`` = (di, dj) in cells of the feature map.
    """
    n_plus, n_minus = channel_normalize(u_plus), channel_normalize(u_minus)  # (B, C, h, w)
    return shifted_inner_products(n_plus, n_minus, displacements(radius))  # (B, (2r+1)^2, h, w)


# --------------------------------------------------------------------------- temporal BEV encoder
class FrameEncoder(nn.Module):
    """Shared per-frame encoder of one BEV frame into U at the feature resolution.

    A strided patch conv, GroupNorm and GELU: U describes the local BEV pattern of each
    feature cell, which is what the correlation compares between the two frames.
    """

    def __init__(self, c_in: int, channels: int, stride: int):
        super().__init__()
        self.net = nn.Sequential(PatchConv(c_in, channels, stride),
                                 nn.GroupNorm(norm_groups(channels), channels), nn.GELU())

    def forward(self, frame: torch.Tensor) -> torch.Tensor:
        return self.net(frame)  # (B, Cu, h, w)


class MotionFusion(nn.Module):
    """f_mot of eq:temporal_feature: [K; U^+; dU; |dU|] -> the encoder width."""

    def __init__(self, n_disp: int, c_u: int, c_out: int):
        super().__init__()
        self.net = conv_norm_act(n_disp + 3 * c_u, c_out, 1)

    def forward(self, corr, u_plus, u_minus):
        du = u_plus - u_minus  # (B, Cu, h, w)
        return self.net(torch.cat([corr, u_plus, du, du.abs()], dim=1))  # (B, Cb, h, w)


class TemporalBEVEncoder(nn.Module):
    """Temporal BEV encoder: G = G_base + f_mot([K; U^+; dU; |dU|]) (eq:temporal_feature).

    Outputs ``G`` at ``cfg.feat_size`` with ``cfg.bev_channels`` channels and, on request,
    the high-resolution BEV feature at the full grid with ``cfg.hr_channels`` channels.
    G_base: strided patch conv (stride = grid / feature size), GroupNorm, GELU, one
    depthwise-separable residual block. The correlation features U use
    ``max(cfg.bev_channels // 4, 4)`` channels (not given in the paper; a narrow U keeps the
    (2r+1)^2 correlation loop cheap). f_mot is a 1 x 1 conv, GroupNorm, GELU.
    """

    def __init__(self, cfg: ModelConfig):
        super().__init__()
        if cfg.temporal and cfg.history < 2:
            raise ValueError(f"ModelConfig: temporal modeling needs history >= 2, got {cfg.history}")
        self.cfg = cfg
        c_in, cb, stride = encoder_in_channels(cfg), cfg.bev_channels, feature_stride(cfg)
        self.stem = nn.Sequential(PatchConv(c_in, cb, stride), nn.GroupNorm(norm_groups(cb), cb), nn.GELU())
        self.base = DWBlock(cb)
        c_hr_in = 2 * cfg.bev_in if cfg.temporal else cfg.bev_in
        self.hr_stem = nn.Sequential(nn.Conv2d(c_hr_in, cfg.hr_channels, 3, padding=1), nn.GELU())
        if cfg.temporal:
            cu = max(cb // 4, 4)
            self.frame = FrameEncoder(cfg.bev_in, cu, stride)
            self.motion = MotionFusion((2 * cfg.corr_radius + 1) ** 2, cu, cb)

    def forward(self, bev: torch.Tensor, hr_count: int = 0):
        """Encode a BEV history.

        Args:
            bev: (B, H, 3, X, Y) BEV history in the current ego frame, oldest first.
            hr_count: the first ``hr_count`` samples also get the high-resolution feature
                (the ego samples when ego and infrastructure are stacked).
        Returns:
            G (B, Cb, h, w) and the high-resolution feature (hr_count, Chr, X, Y) or None.
        """
        x = temporal_bev_input(bev, self.cfg.temporal)  # (B, 3H + 3(H-1), X, Y)
        g = self.base(self.stem(x))  # G_base (B, Cb, h, w)
        if self.cfg.temporal:
            u = self.frame(bev[:, -2:].flatten(0, 1)).unflatten(0, (bev.shape[0], 2))  # (B, 2, Cu, h, w)
            u_minus, u_plus = u[:, 0], u[:, 1]
            corr = local_correlation(u_plus, u_minus, self.cfg.corr_radius)  # (B, (2r+1)^2, h, w)
            g = g + self.motion(corr, u_plus, u_minus)  # eq:temporal_feature
        hr = None
        if hr_count > 0:
            hr = self.hr_stem(high_res_input(bev[:hr_count], self.cfg.temporal))  # (hr_count, Chr, X, Y)
        return g, hr


# --------------------------------------------------------------------------- image encoder
class ImageEncoder(nn.Module):
    """Shared camera encoder: a small CNN trained from scratch, projected to G's resolution.

    A 4 x 4 stride-4 patch stem and two stride-2 3 x 3 conv stages (stride 16 in all;
    224 -> 14), each with GroupNorm and GELU, then a 1 x 1 projection to ``cfg.bev_channels``
    and a bilinear resize to ``cfg.feat_size``. The perspective view is not lifted to BEV (the
    paper does not lift it either); see the module docstring.
    """

    def __init__(self, cfg: ModelConfig):
        super().__init__()
        c = cfg.img_channels
        if cfg.img_size % 16:
            raise ValueError(f"ModelConfig: img_size {cfg.img_size} must be divisible by 16")
        layers = [PatchConv(3, c, 4), nn.GroupNorm(norm_groups(c), c), nn.GELU()]
        for _ in range(2):
            layers += [nn.Conv2d(c, c, 3, stride=2, padding=1, bias=False), nn.GroupNorm(norm_groups(c), c),
                       nn.GELU()]
        self.cnn = nn.Sequential(*layers)
        self.proj = nn.Conv2d(c, cfg.bev_channels, 1)
        self.out_size = cfg.feat_size

    def forward(self, img: torch.Tensor) -> torch.Tensor:
        """img (B, 3, S, S) in [0, 1] -> (B, Cb, h, w)."""
        f = self.proj(self.cnn(img * 2.0 - 1.0))  # (B, Cb, S/16, S/16)
        return F.interpolate(f, size=self.out_size, mode="bilinear", align_corners=False)  # (B, Cb, h, w)


# --------------------------------------------------------------------------- fusion and gate
class ModalityFusion(nn.Module):
    """Fuse a BEV feature with the projected camera feature: fuse([G; img]) -> (B, Cb, h, w).

    A 1 x 1 conv, GroupNorm, GELU (a per-cell fusion; spatial mixing follows in f_fus).
    """

    def __init__(self, channels: int):
        super().__init__()
        self.net = conv_norm_act(2 * channels, channels, 1)

    def forward(self, g: torch.Tensor, img: torch.Tensor) -> torch.Tensor:
        return self.net(torch.cat([g, img], dim=1))  # (B, Cb, h, w)


class SemanticGate(nn.Module):
    """Semantic gating I = (1 - a) G^i + a I_sem, a = sigmoid(eta_sem) (eq:semantic_gate)."""

    def __init__(self, eta_init: float = 0.0):
        super().__init__()
        # eta_sem = 0 (a = 0.5) at start: not given in the paper; an unbiased interpolation.
        self.eta_sem = nn.Parameter(torch.tensor(float(eta_init)))

    @property
    def alpha(self) -> torch.Tensor:
        return torch.sigmoid(self.eta_sem)

    def forward(self, g_inf: torch.Tensor, i_sem: torch.Tensor) -> torch.Tensor:
        a = self.alpha
        return (1.0 - a) * g_inf + a * i_sem  # (B, Cb, h, w)


class AgentEncoder(nn.Module):
    """Both agents' encodings with shared BEV and image encoders (Sec. 3.2.1).

    The ego and infrastructure inputs are stacked along the batch axis so each shared
    encoder runs once; the fusion after it is agent specific (ego fusion to E, infrastructure
    fusion to I_sem and the semantic gate), as the two branches play different roles.
    """

    def __init__(self, cfg: ModelConfig):
        super().__init__()
        self.cfg = cfg
        self.bev = TemporalBEVEncoder(cfg)
        self.image = ImageEncoder(cfg)
        self.ego_fusion = ModalityFusion(cfg.bev_channels)
        if cfg.use_infra:
            self.inf_fusion = ModalityFusion(cfg.bev_channels)
            self.gate = SemanticGate()

    def forward(self, bev_ego, img_ego, bev_inf=None, img_inf=None) -> dict:
        """Encode the ego agent and, when given, the infrastructure agent.

        Args:
            bev_ego, bev_inf: (B, H, 3, X, Y) BEV histories in the current ego frame.
            img_ego, img_inf: (B, 3, S, S) images in [0, 1].
        Returns:
            dict with ``G_e`` (B, Cb, h, w), ``E`` (B, Cb, h, w), ``hr_e`` (B, Chr, X, Y) and,
            with infrastructure inputs, ``G_i`` and ``I`` (B, Cb, h, w).
        """
        b = bev_ego.shape[0]
        with_inf = bev_inf is not None
        bev = torch.cat([bev_ego, bev_inf]) if with_inf else bev_ego  # (nB, H, 3, X, Y)
        img = torch.cat([img_ego, img_inf]) if with_inf else img_ego  # (nB, 3, S, S)
        g, hr = self.bev(bev, hr_count=b)  # (nB, Cb, h, w), (B, Chr, X, Y)
        f_img = self.image(img)  # (nB, Cb, h, w)
        out = {"G_e": g[:b], "E": self.ego_fusion(g[:b], f_img[:b]), "hr_e": hr}
        if with_inf:
            i_sem = self.inf_fusion(g[b:], f_img[b:])  # (B, Cb, h, w)
            out.update(G_i=g[b:], I=self.gate(g[b:], i_sem))  # eq:semantic_gate
        return out
