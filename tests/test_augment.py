"""Sec. 4.1.2 augmentations: deterministic, non-mutating, infra dropout zeroes infra inputs."""
from __future__ import annotations

import torch

from v2xwam_lite.config import AugmentConfig
from v2xwam_lite.data.augment import augment_batch, block_dropout_mask, photometric_jitter

B, H, S, X = 6, 3, 16, 32


def _batch() -> dict:
    g = torch.Generator().manual_seed(1)
    return {
        "img_ego": torch.rand(B, 3, S, S, generator=g),
        "img_inf": torch.rand(B, 3, S, S, generator=g),
        "bev_ego": torch.rand(B, H, 3, X, X, generator=g),
        "bev_inf": torch.rand(B, H, 3, X, X, generator=g),
        "pair_geometry": torch.tensor([[1.0, 2.0, 0.0, 1.0, 0.05, 0.9]]).repeat(B, 1),
        "infra_valid": torch.ones(B, dtype=torch.bool),
        "traj": torch.zeros(B, 10, 2),
    }


def _gen(seed=0):
    return torch.Generator().manual_seed(seed)


def test_deterministic_for_a_generator_state():
    batch = _batch()
    a, b = augment_batch(batch, AugmentConfig(), _gen(7)), augment_batch(batch, AugmentConfig(), _gen(7))
    for k in a:
        assert torch.equal(a[k], b[k]), k
    c = augment_batch(batch, AugmentConfig(), _gen(8))
    assert not torch.equal(a["bev_ego"], c["bev_ego"])


def test_input_not_modified():
    batch = _batch()
    copy = {k: v.clone() for k, v in batch.items()}
    out = augment_batch(batch, AugmentConfig(infra_dropout=1.0), _gen())
    for k in batch:
        assert torch.equal(batch[k], copy[k]), k
    assert out["traj"] is batch["traj"]                                    # untouched keys are shared


def test_infra_dropout_zeroes_infra_inputs_only():
    cfg = AugmentConfig(photometric=0.0, bev_block_dropout=0.0, bev_noise=0.0, infra_dropout=1.0)
    batch = _batch()
    out = augment_batch(batch, cfg, _gen())
    assert not out["infra_valid"].any()
    for k in ("img_inf", "bev_inf", "pair_geometry"):
        assert torch.count_nonzero(out[k]) == 0, k
    assert torch.equal(out["img_ego"], batch["img_ego"]) and torch.equal(out["bev_ego"], batch["bev_ego"])


def test_no_dropout_keeps_valid_and_absent_infra_stays_zero():
    cfg = AugmentConfig(infra_dropout=0.0)
    batch = _batch()
    batch["infra_valid"][0] = False
    for k in ("img_inf", "bev_inf", "pair_geometry"):
        batch[k][0] = 0
    out = augment_batch(batch, cfg, _gen())
    assert out["infra_valid"].tolist() == [False] + [True] * (B - 1)
    assert torch.count_nonzero(out["bev_inf"][0]) == 0 and torch.count_nonzero(out["img_inf"][0]) == 0
    assert torch.equal(out["pair_geometry"][1:], batch["pair_geometry"][1:])


def test_noise_is_the_same_for_every_history_frame():
    cfg = AugmentConfig(photometric=0.0, bev_block_dropout=0.0, bev_noise=0.01, infra_dropout=0.0)
    batch = _batch()
    batch["bev_ego"] = torch.zeros(B, H, 3, X, X)
    out = augment_batch(batch, cfg, _gen())["bev_ego"]
    assert torch.equal(out[:, 0], out[:, 1]) and torch.equal(out[:, 0], out[:, 2])
    assert abs(out.std().item() - 0.01) < 0.001                            # 18k samples of N(0, 0.01)
    assert not torch.equal(out[0], out[1])                                 # a field per sample


def test_block_dropout_drops_whole_blocks_at_the_rate():
    keep = block_dropout_mask((200, 32, 32), 0.25, 8, _gen(), "cpu")[:, 0, 0]  # (200, 32, 32)
    blocks = keep.view(200, 4, 8, 4, 8)
    assert torch.all(blocks.amin(dim=(2, 4)) == blocks.amax(dim=(2, 4)))  # constant inside a block
    assert abs((1 - blocks[:, :, 0, :, 0].mean()).item() - 0.25) < 0.03   # 3200 blocks


def test_photometric_keeps_range_and_zero_strength_is_identity():
    img = torch.rand(4, 3, 8, 8, generator=_gen(2))
    out = photometric_jitter(img, 0.12, _gen())
    assert out.min() >= 0 and out.max() <= 1 and not torch.equal(out, img)
    # brightness alone is bounded by the strength: |out - img| <= 0.12 * img on a gray image
    gray = torch.full((2, 3, 4, 4), 0.5)
    g = photometric_jitter(gray, 0.12, _gen())
    assert torch.all((g - 0.5).abs() <= 0.12 * 0.5 + 1e-6)
    assert photometric_jitter(img, 0.0, _gen()) is img
