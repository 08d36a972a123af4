"""Reliability-aware fusion (Sec. 3.2.2) on inputs with closed-form answers."""
import math

import numpy as np
import pytest
import torch

from v2xwam_lite import GridConfig, ModelConfig
from v2xwam_lite.data.pair import pair_geometry, temporal_confidence
from v2xwam_lite.model.fusion import (
    HighResFeature,
    MapEncoder,
    SceneFusion,
    SpatialReliability,
    WorldFeature,
    effective_message,
    normalize_pair_geometry,
    pair_kappa,
)

TINY = ModelConfig.tiny()
CB = TINY.bev_channels


def test_kappa_formula():
    tau = 0.5
    assert temporal_confidence(0.0, tau) == 1.0
    assert temporal_confidence(0.5, tau) == pytest.approx(math.exp(-1.0))
    assert temporal_confidence(-1.0, tau) == pytest.approx(math.exp(-2.0))  # |dt|: symmetric
    dt = torch.tensor([0.0, 0.1, -0.25])
    assert torch.allclose(temporal_confidence(dt, tau), torch.exp(-dt.abs() / tau))
    assert np.allclose(temporal_confidence(np.array([0.2]), tau), np.exp(-0.4))
    with pytest.raises(ValueError, match="tau_c"):
        temporal_confidence(0.1, 0.0)


def test_pair_geometry_components():
    g = pair_geometry(torch.tensor(10.0), torch.tensor(-5.0), torch.tensor(math.pi / 2), torch.tensor(0.5),
                      0.5)
    expected = torch.tensor([10.0, -5.0, 1.0, 0.0, 0.5, math.exp(-1.0)])
    assert torch.allclose(g, expected, atol=1e-6)
    assert pair_kappa(g[None]).item() == pytest.approx(math.exp(-1.0))


def test_pair_geometry_normalization():
    g = torch.tensor([[75.0, -50.0, 0.6, 0.8, 0.25, 0.6]])
    n = normalize_pair_geometry(g, GridConfig(), tau_c=0.5)
    assert torch.allclose(n, torch.tensor([[0.5, -0.5, 0.6, 0.8, 0.5, 0.6]]))


def test_effective_message_is_kappa_times_spatial_reliability():
    c_dec = torch.ones(2, 3, 4, 4)
    r_spa = torch.full((2, 1, 4, 4), 0.5)
    kappa = torch.tensor([0.8, 0.4])
    valid = torch.tensor([True, True])
    c_eff, r = effective_message(c_dec, r_spa, kappa, valid)
    assert torch.allclose(r[:, 0, 0, 0], torch.tensor([0.4, 0.2]))
    assert torch.allclose(c_eff, r.expand_as(c_eff))


def test_reliability_off_gives_one():
    c_dec = torch.randn(2, 3, 4, 4)
    c_eff, r = effective_message(c_dec, torch.rand(2, 1, 4, 4), torch.tensor([0.1, 0.2]),
                                 torch.tensor([True, True]), reliability=False)
    assert torch.equal(r, torch.ones_like(r)) and torch.equal(c_eff, c_dec)


def test_absent_message_contributes_nothing():
    c_dec = torch.randn(2, 3, 4, 4)
    c_eff, r = effective_message(c_dec, torch.rand(2, 1, 4, 4), torch.ones(2), torch.tensor([True, False]))
    assert torch.all(c_eff[1] == 0) and torch.all(r[1] == 0)
    assert torch.any(c_eff[0] != 0)


def test_spatial_reliability_is_a_probability_map():
    rel = SpatialReliability(CB)
    r = rel(torch.randn(2, CB, 16, 16), 10 * torch.randn(2, CB, 16, 16))
    assert r.shape == (2, 1, 16, 16)
    assert torch.all((r > 0) & (r < 1))


def test_map_encoder_downsamples_to_the_feature_resolution():
    f_map = MapEncoder(TINY)(torch.rand(2, 1, 32, 32))
    assert f_map.shape == (2, CB, 16, 16)


class _Slot(torch.nn.Module):
    """Stand-in for f_fus that returns one Cb-channel slot of its concatenated input."""

    def __init__(self, index):
        super().__init__()
        self.index = index

    def forward(self, x):
        return x[:, self.index * CB:(self.index + 1) * CB]


def test_scene_fusion_is_e_plus_f_fus_of_the_concatenation():
    e, c, m = (torch.randn(2, CB, 16, 16) for _ in range(3))
    fus = SceneFusion(CB)
    assert fus(e, m, c).shape == (2, CB, 16, 16)
    fus.f_fus = _Slot(1)  # [E; C~; F^map]: slot 1 is C~
    assert torch.allclose(fus(e, m, c), e + c)
    fus.f_fus = _Slot(2)  # slot 2 is F^map
    assert torch.allclose(fus(e, m, c), e + m)
    ego_only = SceneFusion(CB, use_infra=False)  # [E; F^map]
    ego_only.f_fus = _Slot(1)
    assert torch.allclose(ego_only(e, m), e + m)


def test_world_feature_gate():
    wf = WorldFeature(TINY)
    g, f_c, c = (torch.randn(2, CB, 16, 16) for _ in range(3))
    assert wf.alpha.item() == pytest.approx(0.5)
    with torch.no_grad():
        wf.eta_w.fill_(-1e4)  # alpha_w = 0: only f_geo([G^e; C~])
    geo = wf(g, f_c, c)
    with torch.no_grad():
        wf.eta_w.fill_(math.log(1 / 3))  # alpha_w = 1/4
    assert torch.allclose(wf(g, f_c, c) - geo, 0.25 * f_c, atol=1e-5)


def test_high_res_feature_at_full_grid_and_zero_message():
    hf = HighResFeature(TINY)
    hr, f_w = torch.randn(2, TINY.hr_channels, 32, 32), torch.randn(2, TINY.world_channels, 16, 16)
    c = torch.randn(2, CB, 16, 16)
    out = hf(hr, f_w, c)
    assert out.shape == (2, TINY.hr_channels, 32, 32)
    assert not torch.allclose(out, hf(hr, f_w, torch.zeros_like(c)))
    assert torch.allclose(hf(hr, f_w, torch.zeros_like(c)), hf(hr, f_w, None))  # zero message = none
