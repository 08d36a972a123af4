"""Training augmentations of Sec. 4.1.2, applied to a collated batch (training only).

Photometric image jitter (strength 0.12), spatial BEV block dropout (probability 0.04 per
block), temporally coherent Gaussian BEV noise (std 0.01) and infrastructure dropout
(probability 0.03 per sample); the defaults live in :class:`~v2xwam_lite.config.AugmentConfig`.

Every random number is drawn from the given ``torch.Generator`` in a fixed order, on the
generator's device, and then moved to the batch's device, so a seed gives the same
augmentation on any device. The input batch is never modified: changed entries are new
tensors, the others are shared with the input.
"""
from __future__ import annotations

import torch

from ..config import AugmentConfig

_GRAY = (0.299, 0.587, 0.114)   # ITU-R BT.601 luma weights


def _uniform(gen: torch.Generator, shape, low: float, high: float, device) -> torch.Tensor:
    return (low + (high - low) * torch.rand(shape, generator=gen, device=gen.device)).to(device)


def _gray(img: torch.Tensor) -> torch.Tensor:
    """Luma of (B, 3, S, S) images -> (B, 1, S, S)."""
    w = torch.tensor(_GRAY, dtype=img.dtype, device=img.device).view(1, 3, 1, 1)
    return (img * w).sum(1, keepdim=True)


def photometric_jitter(img: torch.Tensor, strength: float, gen: torch.Generator) -> torch.Tensor:
    """Brightness, contrast and saturation jitter, each factor uniform in [1 - s, 1 + s].

    Args:
        img: (B, 3, S, S) float images in [0, 1].
        strength: s (0.12 in Sec. 4.1.2).
    Returns:
        (B, 3, S, S) jittered images clipped to [0, 1].
    """
    if strength <= 0:
        return img
    b, c, s = (_uniform(gen, (img.shape[0], 1, 1, 1), 1 - strength, 1 + strength, img.device)
               for _ in range(3))                                          # (B, 1, 1, 1) each
    out = img * b                                                          # brightness
    mean = _gray(out).mean(dim=(2, 3), keepdim=True)                       # (B, 1, 1, 1)
    out = (out - mean) * c + mean                                          # contrast
    gray = _gray(out)                                                      # (B, 1, S, S)
    out = (out - gray) * s + gray                                          # saturation
    return out.clamp(0.0, 1.0)


def block_dropout_mask(shape, p: float, block: int, gen: torch.Generator, device) -> torch.Tensor:
    """Keep-mask of spatial BEV block dropout: each block x block tile dropped with probability p.

    Args:
        shape: (B, X, Y) of the BEV grid.
    Returns:
        (B, 1, 1, X, Y) float keep-mask, shared by every history frame and channel of a
        sample (a dropped tile is a region the sensor missed over the whole history).
    """
    B, X, Y = shape
    bx, by = -(-X // block), -(-Y // block)                                # ceil
    keep = (torch.rand((B, bx, by), generator=gen, device=gen.device) >= p).float()
    keep = keep.repeat_interleave(block, 1).repeat_interleave(block, 2)[:, :X, :Y]  # (B, X, Y)
    return keep.to(device)[:, None, None]


def coherent_noise(shape, std: float, gen: torch.Generator, device) -> torch.Tensor:
    """Temporally coherent Gaussian BEV noise: one field per sample, the same for all history frames.

    Args:
        shape: (B, C, X, Y).
    Returns:
        (B, 1, C, X, Y) float noise, broadcast over the history axis.
    """
    noise = torch.randn(shape, generator=gen, device=gen.device) * std
    return noise.to(device)[:, None]


def _augment_bev(bev: torch.Tensor, cfg: AugmentConfig, gen: torch.Generator) -> torch.Tensor:
    """Block dropout then coherent noise on a (B, H, C, X, Y) BEV history."""
    B, _, C, X, Y = bev.shape
    out = bev
    if cfg.bev_block_dropout > 0:
        out = out * block_dropout_mask((B, X, Y), cfg.bev_block_dropout, cfg.block_size, gen, bev.device)
    if cfg.bev_noise > 0:
        out = out + coherent_noise((B, C, X, Y), cfg.bev_noise, gen, bev.device)
    return out


def _zero_infra(batch: dict, keep: torch.Tensor) -> None:
    """Zero the infrastructure inputs of samples where ``keep`` (B,) is False (on a copy dict)."""
    for key in ("img_inf", "bev_inf", "pair_geometry"):
        x = batch[key]
        batch[key] = x * keep.view(-1, *([1] * (x.dim() - 1))).to(x.dtype)


def augment_batch(batch: dict, cfg: AugmentConfig | None, generator: torch.Generator) -> dict:
    """Apply the Sec. 4.1.2 augmentations to a collated batch and return a new batch dict.

    Order: infrastructure dropout (per sample, probability ``cfg.infra_dropout``: infra_valid
    False, img_inf, bev_inf and pair_geometry zeroed, so kappa = 0), photometric jitter of
    both images, BEV block dropout and coherent noise on both BEV histories. Samples
    without infrastructure keep all-zero infra inputs (noise is not added to an absent
    message).

    Args:
        batch: collated batch (docs/DESIGN.md section 4) with B first.
        cfg: augmentation settings (None: the Sec. 4.1.2 defaults).
        generator: source of randomness; the same generator state gives the same output.
    Returns:
        a new dict; the input batch and its tensors are left unchanged.
    """
    cfg = cfg or AugmentConfig()
    if not isinstance(generator, torch.Generator):
        raise ValueError("augment_batch: generator must be a torch.Generator")
    gen = generator
    for key in ("img_ego", "img_inf", "bev_ego", "bev_inf", "pair_geometry", "infra_valid"):
        if key not in batch:
            raise ValueError(f"augment_batch: batch has no key {key!r}")
    out = dict(batch)
    B = batch["bev_ego"].shape[0]
    drop = torch.rand((B,), generator=gen, device=gen.device) < cfg.infra_dropout
    keep = batch["infra_valid"].bool() & ~drop.to(batch["infra_valid"].device)  # (B,)
    out["infra_valid"] = keep
    out["img_ego"] = photometric_jitter(batch["img_ego"], cfg.photometric, gen)
    out["img_inf"] = photometric_jitter(batch["img_inf"], cfg.photometric, gen)
    out["bev_ego"] = _augment_bev(batch["bev_ego"], cfg, gen)
    out["bev_inf"] = _augment_bev(batch["bev_inf"], cfg, gen)
    _zero_infra(out, keep)
    return out
