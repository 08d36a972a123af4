"""Sec. 3.2.2 V2X communication: message, channel-wise INT8 quantization, STE, bytes.

The infrastructure feature I is projected into a compact message C^i (C_m x H_m x W_m), which
is quantized channel by channel (eq:quantization). What the roadside unit transmits is the
int8 tensor ``q`` and one float32 scale per channel: ``message_nbytes`` counts exactly those
(C_m H_m W_m + 4 C_m bytes; 12 x 64 x 64 -> 49,200 B, 98,400 B/s at 2 Hz). The ego side
dequantizes and decodes the message into its own feature space (C^d). In training the
dequantized value is reached through the straight-through estimator (eq:ste), so the forward
pass is the quantized communication and the message encoder receives an identity gradient.

``cfg.dense_fusion = True`` is the communication baseline: the message is sent as dense
float32 without quantization (4 C_m H_m W_m bytes, no scales).

For teaching, :func:`quantize_symmetric` is the same channel-wise quantizer at any bit width b
(q_max = 2^(b-1) - 1; at 8 bits exactly :func:`quantize_int8`), and :func:`rate_distortion` counts
the bytes and the reconstruction error of sending a message at b bits with fewer channels.
"""
from __future__ import annotations

import math

import torch
import torch.nn as nn
import torch.nn.functional as F

from ..config import ModelConfig
from .encoder import DWBlock, conv_norm_act

SCALE_FLOOR = 1e-12  # smallest scale s_c: an all-zero channel gets s_c = 1e-12 and q = 0


def quantize_int8(x: torch.Tensor, q_max: int = 127) -> tuple[torch.Tensor, torch.Tensor]:
    """Channel-wise symmetric INT8 quantization, the transmitted part (eq:quantization).

    s_c = max_{h,w} |C_c,h,w| / q_max (floored at ``SCALE_FLOOR``) and
    q = clip(round(C / s_c), -q_max, q_max), separately for every sample and channel.

    Args:
        x: (B, C, ...) float message; any trailing spatial dims.
        q_max: 2^7 - 1.
    Returns:
        q: (B, C, ...) int8 in [-q_max, q_max]; scales: (B, C) float32. No gradient.
    """
    if x.dim() < 2:
        raise ValueError(f"quantize_int8: expected (B, C, ...), got {tuple(x.shape)}")
    q, scales = symmetric_codes(x, q_max)
    return q.to(torch.int8), scales


def symmetric_codes(x: torch.Tensor, q_max: int) -> tuple[torch.Tensor, torch.Tensor]:
    """The arithmetic of eq:quantization for any q_max: float codes clip(round(C / s_c)) and s_c.

    x: (B, C, ...) -> codes (B, C, ...) float32 integers in [-q_max, q_max], scales (B, C). No gradient.
    """
    x = x.detach().float()
    amax = x.abs().flatten(2).amax(dim=2) if x.dim() > 2 else x.abs()  # (B, C)
    scales = (amax / q_max).clamp_min(SCALE_FLOOR)  # s_c (B, C)
    s = scales.reshape(scales.shape + (1,) * (x.dim() - 2))  # (B, C, 1, ...)
    return torch.round(x / s).clamp(-q_max, q_max), scales  # (B, C, ...)


def dequantize_int8(q: torch.Tensor, scales: torch.Tensor) -> torch.Tensor:
    """Reconstruction C_bar = s_c q (eq:quantization).

    Args:
        q: (B, C, ...) int8; scales: (B, C) float32.
    Returns:
        (B, C, ...) float32.
    """
    if scales.shape != q.shape[:2]:
        raise ValueError(f"dequantize_int8: scales {tuple(scales.shape)} do not match q {tuple(q.shape)}")
    s = scales.reshape(scales.shape + (1,) * (q.dim() - 2))  # (B, C, 1, ...)
    return q.float() * s


def straight_through(c: torch.Tensor, c_bar: torch.Tensor) -> torch.Tensor:
    """Straight-through estimator C^q = C + sg(C_bar - C) (eq:ste).

    Forward value C_bar; gradient with respect to C is the identity.
    """
    return c + (c_bar - c).detach()


def message_nbytes(channels: int, height: int, width: int) -> int:
    """Bytes of one INT8 message: C H W int8 values + C float32 scales (12 x 64 x 64 -> 49,200)."""
    return channels * height * width + 4 * channels


def dense_message_nbytes(channels: int, height: int, width: int) -> int:
    """Bytes of one dense float32 message (the baseline): 4 C H W, no scales."""
    return 4 * channels * height * width


def config_message_nbytes(cfg: ModelConfig) -> int:
    """Bytes per transmitted message for a config: 0 ego-only, dense float32 or INT8."""
    if not cfg.use_infra:
        return 0
    size = (cfg.msg_channels, cfg.msg_height, cfg.msg_width)
    return dense_message_nbytes(*size) if cfg.dense_fusion else message_nbytes(*size)


# --------------------------------------------------------------------------- b-bit teaching quantizer
def quantize_symmetric(x: torch.Tensor, bits: int = 8) -> tuple[torch.Tensor, torch.Tensor]:
    """Channel-wise symmetric b-bit quantization (eq:quantization with q_max = 2^(b-1) - 1).

    s_c = max_{h,w} |C_c,h,w| / q_max (floored as in ``quantize_int8``) and
    q = clip(round(C / s_c), -q_max, q_max). At ``bits = 8`` this is ``quantize_int8``.

    Args:
        x: (B, C, ...) float message.
        bits: 2 .. 16.
    Returns:
        q: (B, C, ...) int32 codes in [-q_max, q_max]; scales: (B, C) float32.
    """
    if not 2 <= int(bits) <= 16:
        raise ValueError(f"quantize_symmetric: bits must be in 2..16, got {bits}")
    if x.dim() < 2:
        raise ValueError(f"quantize_symmetric: expected (B, C, ...), got {tuple(x.shape)}")
    q, scales = symmetric_codes(x, 2 ** (int(bits) - 1) - 1)  # (B, C, ...), (B, C)
    return q.to(torch.int32), scales


def dequantize_symmetric(q: torch.Tensor, scales: torch.Tensor) -> torch.Tensor:
    """Reconstruction C_bar = s_c q for codes of any bit width: (B, C, ...) float32."""
    return q.float() * scales.reshape(scales.shape + (1,) * (q.dim() - 2))


def packed_message_nbytes(channels: int, height: int, width: int, bits: int = 8) -> int:
    """Bytes of a b-bit message packed tightly: ceil(C H W b / 8) codes + C float32 scales."""
    return math.ceil(channels * height * width * int(bits) / 8) + 4 * channels


def rate_distortion(message: torch.Tensor, bits: int, channels: int | None = None, hz: float = 2.0) -> dict:
    """Bytes and reconstruction error of sending the first ``channels`` channels at ``bits`` bits.

    Channels not sent are reconstructed as zero, so their whole energy counts as error. This
    shows how bytes scale with C_m and b for ONE trained message; a model trained with a
    narrower message would spread its information differently.

    Args:
        message: (C, H, W) or (1, C, H, W) float message C^i.
        bits: bit width b. channels: channels sent (default all). hz: messages per second.
    Returns:
        dict bits, channels, bytes (per message), bytes_per_s, rel_error (||C_bar - C|| / ||C||),
        rmse.
    """
    m = message if message.dim() == 4 else message[None]  # (1, C, H, W)
    c_all, h, w = m.shape[1:]
    c = c_all if channels is None else int(channels)
    if not 1 <= c <= c_all:
        raise ValueError(f"rate_distortion: channels must be in 1..{c_all}, got {channels}")
    recon = torch.zeros_like(m, dtype=torch.float32)
    recon[:, :c] = dequantize_symmetric(*quantize_symmetric(m[:, :c], bits))  # (1, c, H, W)
    err = (recon - m.float()).flatten()
    nbytes = packed_message_nbytes(c, h, w, bits)
    return {"bits": int(bits), "channels": c, "bytes": nbytes, "bytes_per_s": nbytes * hz,
            "rel_error": float(err.norm() / m.float().norm().clamp_min(1e-12)),
            "rmse": float(err.pow(2).mean().sqrt())}


def rate_distortion_table(message: torch.Tensor, bits=(2, 3, 4, 6, 8), channels=None,
                          hz: float = 2.0) -> list[dict]:
    """:func:`rate_distortion` for every (bits, channels) pair; channels default 1..C."""
    c_all = (message if message.dim() == 3 else message[0]).shape[0]
    chans = channels if channels is not None else range(1, c_all + 1)
    return [rate_distortion(message, b, c, hz) for b in bits for c in chans]


# --------------------------------------------------------------------------- the link
class MessageEncoder(nn.Module):
    """Projection of the infrastructure feature I (B, Cb, h, w) into C^i (B, C_m, H_m, W_m).

    A 1 x 1 conv (the paper "projects I into a compact message"); average pooling first when
    the feature and message resolutions differ.
    """

    def __init__(self, cfg: ModelConfig):
        super().__init__()
        self.size = (cfg.msg_height, cfg.msg_width)
        self.net = nn.Conv2d(cfg.bev_channels, cfg.msg_channels, 1)

    def forward(self, feat: torch.Tensor) -> torch.Tensor:
        if tuple(feat.shape[-2:]) != self.size:
            feat = F.adaptive_avg_pool2d(feat, self.size)  # (B, Cb, H_m, W_m)
        return self.net(feat)  # (B, C_m, H_m, W_m)


class MessageDecoder(nn.Module):
    """Decoder of the received message into the ego feature space: C^d (B, Cb, h, w)."""

    def __init__(self, cfg: ModelConfig):
        super().__init__()
        self.size = cfg.feat_size
        self.net = nn.Sequential(conv_norm_act(cfg.msg_channels, cfg.bev_channels, 1),
                                 DWBlock(cfg.bev_channels))

    def forward(self, msg: torch.Tensor) -> torch.Tensor:
        if tuple(msg.shape[-2:]) != tuple(self.size):
            msg = F.interpolate(msg, size=self.size, mode="bilinear", align_corners=False)
        return self.net(msg)  # (B, Cb, h, w)


class V2XChannel(nn.Module):
    """Infrastructure-to-ego link: encode I, quantize (or send dense), decode to C^d."""

    def __init__(self, cfg: ModelConfig):
        super().__init__()
        self.cfg = cfg
        self.encoder = MessageEncoder(cfg)
        self.decoder = MessageDecoder(cfg)
        self.payload_fault = None  # optional (q, scales) -> (q, scales): a faulty link (v2xwam_lite.faults)

    def forward(self, feat: torch.Tensor) -> dict:
        """Transmit the infrastructure feature.

        Args:
            feat: (B, Cb, h, w) infrastructure feature I.
        Returns:
            dict: ``C_i`` (B, C_m, H_m, W_m) float message before quantization; ``q`` int8 and
            ``scales`` (B, C_m) float32, the transmitted payload (None for dense fusion);
            ``C_q`` the value the ego side receives; ``C_d`` (B, Cb, h, w) decoded message;
            ``nbytes`` int bytes per message.
        """
        c_i = self.encoder(feat)  # (B, C_m, H_m, W_m)
        if self.cfg.dense_fusion:
            q, scales, c_q = None, None, c_i.float()  # dense float32 baseline
        else:
            q, scales = quantize_int8(c_i, self.cfg.q_max)  # transmitted payload
            if self.payload_fault is not None:  # what a faulty link delivers instead
                q, scales = self.payload_fault(q, scales)
            c_bar = dequantize_int8(q, scales).to(c_i.dtype)  # (B, C_m, H_m, W_m)
            c_q = straight_through(c_i, c_bar) if c_i.requires_grad else c_bar  # eq:ste
        return {"C_i": c_i, "q": q, "scales": scales, "C_q": c_q, "C_d": self.decoder(c_q),
                "nbytes": config_message_nbytes(self.cfg)}
