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
only; the paper does not specify it, and a stem on all 3H + 3(H-1) channels at 128 x 128 costs
about 5x more on CPU for little gain, the detail being in the latest frame).

``cfg.temporal = False`` ("w/o Temporal Modeling"): the encoder input is the current frame
``B_t`` alone (3 channels: no history frames, no differences), the per-frame encoder, the
local correlation and ``f_mot`` are not built, and ``G = G_base``. The high-resolution stem
sees only ``B_t``. The ego position history (a condition token, latent.py) is kept.

Tensor index convention: ``[..., i, j]`` with i along x (forward) and j along y (left).
"""
from __future__ import annotations

import torch
import torch.nn as nn
import torch.nn.functional as F
from torch.autograd.function import once_differentiable

from ..config import ModelConfig


# --------------------------------------------------------------------------- building blocks
def norm_groups(channels: int) -> int:
    """Number of GroupNorm groups: the largest of 8, 4, 2, 1 that divides ``channels``."""
    return next(g for g in (8, 4, 2, 1) if channels % g == 0)


def conv_norm_act(c_in: int, c_out: int, kernel: int = 1) -> nn.Sequential:
    """Conv (same padding) + GroupNorm + GELU."""
    return nn.Sequential(nn.Conv2d(c_in, c_out, kernel, padding=kernel // 2, bias=False),
                         nn.GroupNorm(norm_groups(c_out), c_out), nn.GELU())


def space_to_depth(x: torch.Tensor, factor: int) -> torch.Tensor:
    """(B, C, X, Y) -> (B, C k^2, X / k, Y / k), same channel order as ``F.pixel_unshuffle``.

    Written as view + permute + reshape, which runs about twice as fast as ``pixel_unshuffle``
    on CPU.
    """
    b, c, x_, y_ = x.shape
    if x_ % factor or y_ % factor:
        raise ValueError(f"space_to_depth: size {x_}x{y_} is not divisible by {factor}")
    x = x.reshape(b, c, x_ // factor, factor, y_ // factor, factor).permute(0, 1, 3, 5, 2, 4)
    return x.reshape(b, c * factor * factor, x_ // factor, y_ // factor)


class PatchConv(nn.Module):
    """A k x k convolution with stride k (k = ``factor``), computed as space-to-depth + 1 x 1 conv.

    The same function class as ``nn.Conv2d(c_in, c_out, factor, stride=factor)``; the
    space-to-depth form runs about twice as fast on CPU for the few-channel BEV input.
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
    """Cheap residual block: depthwise 3 x 3, GroupNorm, pointwise 1 x 1, GELU, residual."""

    def __init__(self, channels: int):
        super().__init__()
        self.dw = nn.Conv2d(channels, channels, 3, padding=1, groups=channels, bias=False)
        self.norm = nn.GroupNorm(norm_groups(channels), channels)
        self.pw = nn.Conv2d(channels, channels, 1)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        return x + F.gelu(self.pw(self.norm(self.dw(x))))  # (B, C, h, w)


def _upsample2x_adjoint(g: torch.Tensor, dim: int) -> torch.Tensor:
    """Adjoint of 1-D x2 bilinear upsampling (align_corners=False) along ``dim``: 2n -> n cells.

    Output n receives 3/4 of g[2n], g[2n+1] and 1/4 of g[2n-1], g[2n+2]; a border cell's missing
    outer neighbour is the border sample itself (the forward clamps there).
    """
    def sl(s):
        idx = [slice(None)] * g.dim()
        idx[dim] = s
        return tuple(idx)

    even, odd = g[sl(slice(0, None, 2))], g[sl(slice(1, None, 2))]  # g[2n], g[2n+1]
    out = (even + odd).mul_(0.75)
    out[sl(slice(1, None))].add_(odd[sl(slice(None, -1))], alpha=0.25)    # g[2n-1]
    out[sl(slice(None, -1))].add_(even[sl(slice(1, None))], alpha=0.25)   # g[2n+2]
    out[sl(slice(0, 1))].add_(even[sl(slice(0, 1))], alpha=0.25)          # border: g[-1] := g[0]
    out[sl(slice(-1, None))].add_(odd[sl(slice(-1, None))], alpha=0.25)   # border: g[2N] := g[2N-1]
    return out


class _Upsample2x(torch.autograd.Function):
    """Bilinear x2 upsampling (align_corners=False): ``F.interpolate``'s forward, a separable backward.

    The adjoint of x2 bilinear upsampling filters the gradient with [1, 3, 3, 1] / 4 at stride 2
    along each axis (:func:`_upsample2x_adjoint`). As strided slices it beats PyTorch's
    scatter-based backward on CPU (see ``benchmarks/step_kernels.py``), with the same values up
    to float32 rounding.
    """

    @staticmethod
    def forward(ctx, x):
        return F.interpolate(x, size=(2 * x.shape[-2], 2 * x.shape[-1]), mode="bilinear", align_corners=False)

    @staticmethod
    @once_differentiable
    def backward(ctx, grad):
        return _upsample2x_adjoint(_upsample2x_adjoint(grad, -1), -2)  # (N, C, h, w)


def upsample_bilinear(x: torch.Tensor, size) -> torch.Tensor:
    """``F.interpolate(x, size, mode="bilinear", align_corners=False)``; x2 with a faster backward."""
    if tuple(size) == (2 * x.shape[-2], 2 * x.shape[-1]):
        return _Upsample2x.apply(x)
    return F.interpolate(x, size=size, mode="bilinear", align_corners=False)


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


class _ShiftedInnerProducts(torch.autograd.Function):
    """sum_c a_c(x) b_c(x + delta) for every delta in Omega, with zero padding outside the map.

    A custom backward accumulates both gradients in place over the displacements; autograd
    through 2 (2r+1)^2 slices would allocate a zero-padded gradient per slice (4x slower on CPU).
    """

    @staticmethod
    def forward(ctx, a, b, radius: int):
        h, w = a.shape[-2:]
        padded = F.pad(b, (radius, radius, radius, radius))  # (B, C, h+2r, w+2r)
        out = a.new_empty(a.shape[0], (2 * radius + 1) ** 2, h, w)  # (B, |Omega|, h, w)
        for k, (di, dj) in enumerate(displacements(radius)):
            shifted = padded[..., radius + di:radius + di + h, radius + dj:radius + dj + w]  # b(x + delta)
            torch.sum(a * shifted, dim=1, out=out[:, k])
        ctx.save_for_backward(a, padded)
        ctx.radius = radius
        return out

    @staticmethod
    @once_differentiable
    def backward(ctx, grad):
        a, padded = ctx.saved_tensors
        r, (h, w) = ctx.radius, a.shape[-2:]
        grad_a, grad_padded = torch.zeros_like(a), torch.zeros_like(padded)
        for k, (di, dj) in enumerate(displacements(r)):
            window = (Ellipsis, slice(r + di, r + di + h), slice(r + dj, r + dj + w))
            grad_a.addcmul_(grad[:, k:k + 1], padded[window])
            grad_padded[window].addcmul_(grad[:, k:k + 1], a)
        return grad_a, grad_padded[..., r:r + h, r:r + w], None


def channel_normalize(x: torch.Tensor, eps: float = 1e-12) -> torch.Tensor:
    """N(x) = x / max(||x||_2, eps) over the channel axis (B, C, h, w), as ``F.normalize(x, dim=1)``.

    The norm is written as a square root of a channel sum: on CPU, ``F.normalize``'s vector-norm
    reduction over a non-innermost axis of a few channels is ~5x slower, forward and backward
    (``benchmarks/step_kernels.py``). The two agree to float32 rounding. The clamp comes before the root (sqrt(max(s, eps^2)) =
    max(sqrt(s), eps)) so that an all-zero cell gets gradient 0, not 0 / 0.
    """
    return x / x.square().sum(dim=1, keepdim=True).clamp_min(eps * eps).sqrt()


def local_correlation(u_plus: torch.Tensor, u_minus: torch.Tensor, radius: int) -> torch.Tensor:
    """Local correlation K(x, delta) = <N(U^+(x)), N(U^-(x + delta))> (eq:local_correlation).

    N is channel-wise L2 normalization; U^- is read with zero padding outside the map, so
    displacements that leave the map give 0. One loop over the (2r+1)^2 displacements, none
    over pixels.

    Args:
        u_plus, u_minus: (B, C, h, w) features of the latest and the previous BEV frame.
        radius: r; Omega has (2r+1)^2 displacements ordered as :func:`displacements`.
    Returns:
        (B, (2r+1)^2, h, w) cosine similarities in [-1, 1]; channel k is displacement
        ``displacements(radius)[k]`` = (di, dj) in cells of the feature map.
    """
    n_plus, n_minus = channel_normalize(u_plus), channel_normalize(u_minus)  # (B, C, h, w)
    return _ShiftedInnerProducts.apply(n_plus, n_minus, radius)  # (B, (2r+1)^2, h, w)


# --------------------------------------------------------------------------- temporal BEV encoder
class FrameEncoder(nn.Module):
    """Shared per-frame encoder of one BEV frame into U at the feature resolution.

    A strided patch conv, GroupNorm and GELU: U describes the local BEV pattern of each
    feature cell, which is what the correlation compares between the two frames.
    """

    def __init__(self, c_in: int, channels: int, stride: int):
        super().__init__()
        self.net = nn.Sequential(PatchConv(c_in, channels, stride), nn.GroupNorm(norm_groups(channels), channels),
                                 nn.GELU())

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
            layers += [nn.Conv2d(c, c, 3, stride=2, padding=1, bias=False), nn.GroupNorm(norm_groups(c), c), nn.GELU()]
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
