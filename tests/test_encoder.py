"""Temporal multimodal agent encoding (Sec. 3.2.1) on inputs with closed-form answers."""
import math

import pytest
import torch

from v2xwam_lite import ModelConfig
from v2xwam_lite.model.encoder import (
    AgentEncoder,
    ImageEncoder,
    PatchConv,
    SemanticGate,
    TemporalBEVEncoder,
    bev_differences,
    displacements,
    encoder_in_channels,
    local_correlation,
    temporal_bev_input,
)
from v2xwam_lite.model.kernels import space_to_depth

TINY = ModelConfig.tiny()


def _linear_history(b=2, h=4, x=8, y=8):
    """B_j = j * 1 for j = 0..H-1, so every difference is exactly 1."""
    j = torch.arange(h, dtype=torch.float32)
    return j[None, :, None, None, None].expand(b, h, 3, x, y).clone()  # (B, H, 3, X, Y)


def test_bev_difference_of_linear_history_is_one():
    bev = _linear_history()
    diff = bev_differences(bev)
    assert diff.shape == (2, 3, 3, 8, 8)
    assert torch.equal(diff, torch.ones_like(diff))


def test_temporal_input_concatenates_frames_then_differences():
    bev = _linear_history()
    x = temporal_bev_input(bev)
    assert x.shape == (2, 3 * 4 + 3 * 3, 8, 8)
    assert x.shape[1] == encoder_in_channels(TINY)
    assert torch.equal(x[:, 0:3], torch.zeros(2, 3, 8, 8))       # oldest frame B_{t-3} = 0
    assert torch.equal(x[:, 9:12], torch.full((2, 3, 8, 8), 3.0))  # current frame B_t = 3
    assert torch.equal(x[:, 12:], torch.ones(2, 9, 8, 8))         # the three differences


def test_without_temporal_only_the_current_frame_enters():
    bev = _linear_history()
    x = temporal_bev_input(bev, temporal=False)
    assert torch.equal(x, bev[:, -1])
    assert encoder_in_channels(TINY.replace(temporal=False)) == 3


@pytest.mark.parametrize("shift", [(0, 0), (1, 0), (0, -1), (1, -1), (-1, 1)])
def test_correlation_peaks_at_the_known_displacement(shift):
    gen = torch.Generator().manual_seed(0)
    u_plus = torch.randn(2, 16, 12, 12, generator=gen)
    di, dj = shift
    # U^-(y) = U^+(y - d)  =>  U^-(x + d) = U^+(x): the correlation is 1 at delta = d
    u_minus = torch.roll(u_plus, shifts=(di, dj), dims=(-2, -1))
    k = local_correlation(u_plus, u_minus, radius=1)
    assert k.shape == (2, 9, 12, 12)
    inner = k[..., 2:-2, 2:-2]  # away from the roll wrap-around and the zero padding
    expected = displacements(1).index(shift)
    assert torch.all(inner.argmax(dim=1) == expected)
    assert torch.allclose(inner[:, expected], torch.ones_like(inner[:, expected]), atol=1e-5)


def test_correlation_is_cosine_and_zero_outside_the_map():
    u = torch.randn(1, 4, 5, 5, generator=torch.Generator().manual_seed(1))
    k = local_correlation(3.0 * u, u, radius=1)  # scale does not matter after L2 normalization
    assert torch.allclose(k[:, displacements(1).index((0, 0))], torch.ones(1, 5, 5), atol=1e-5)
    assert k.abs().max() <= 1.0 + 1e-5
    up_left = displacements(1).index((-1, -1))
    assert torch.all(k[0, up_left, 0, :] == 0) and torch.all(k[0, up_left, :, 0] == 0)


def test_correlation_gradient_matches_finite_differences():
    gen = torch.Generator().manual_seed(2)
    a = torch.randn(1, 3, 5, 4, dtype=torch.float64, generator=gen, requires_grad=True)
    b = torch.randn(1, 3, 5, 4, dtype=torch.float64, generator=gen, requires_grad=True)
    assert torch.autograd.gradcheck(lambda p, q: local_correlation(p, q, 1), (a, b))


def test_semantic_gate_limits():
    g_inf, i_sem = torch.randn(2, 4, 3, 3), torch.randn(2, 4, 3, 3)
    gate = SemanticGate()
    assert gate.alpha.item() == pytest.approx(0.5)
    with torch.no_grad():
        gate.eta_sem.fill_(-1e4)  # eta -> -inf: alpha = 0
    assert torch.equal(gate(g_inf, i_sem), g_inf)
    with torch.no_grad():
        gate.eta_sem.fill_(1e4)   # eta -> +inf: alpha = 1
    assert torch.equal(gate(g_inf, i_sem), i_sem)
    with torch.no_grad():
        gate.eta_sem.fill_(math.log(3.0))  # alpha = 3/4
    assert torch.allclose(gate(g_inf, i_sem), 0.25 * g_inf + 0.75 * i_sem, atol=1e-6)


def test_temporal_encoder_shapes_at_feature_resolution():
    enc = TemporalBEVEncoder(TINY)
    bev = torch.rand(3, 4, 3, 32, 32)
    g, hr = enc(bev, hr_count=2)
    assert g.shape == (3, TINY.bev_channels, 16, 16)
    assert hr.shape == (2, TINY.hr_channels, 32, 32)
    assert enc(bev)[1] is None


def test_without_temporal_the_history_has_no_effect():
    cfg = TINY.replace(temporal=False)
    enc = TemporalBEVEncoder(cfg)
    assert not hasattr(enc, "frame") and not hasattr(enc, "motion")
    bev = torch.rand(2, 4, 3, 32, 32)
    other = bev.clone()
    other[:, :-1] = torch.rand(2, 3, 3, 32, 32)  # change every past frame, keep B_t
    g1, hr1 = enc(bev, hr_count=2)
    g2, hr2 = enc(other, hr_count=2)
    assert torch.equal(g1, g2) and torch.equal(hr1, hr2)


def test_motion_branch_sees_the_previous_frame():
    enc = TemporalBEVEncoder(TINY)
    bev = torch.rand(2, 4, 3, 32, 32)
    other = bev.clone()
    other[:, -2] = torch.rand(2, 3, 32, 32)
    assert not torch.allclose(enc(bev)[0], enc(other)[0])


def test_image_encoder_projects_to_the_feature_resolution():
    enc = ImageEncoder(TINY)
    out = enc(torch.rand(2, 3, TINY.img_size, TINY.img_size))
    assert out.shape == (2, TINY.bev_channels, 16, 16)


def test_both_agents_share_the_same_encoders():
    torch.manual_seed(0)
    enc = AgentEncoder(TINY).eval()
    bev_e, bev_i = torch.rand(2, 4, 3, 32, 32), torch.rand(2, 4, 3, 32, 32)
    img_e, img_i = torch.rand(2, 3, 32, 32), torch.rand(2, 3, 32, 32)
    out = enc(bev_e, img_e, bev_i, img_i)
    g_i_alone, _ = enc.bev(bev_i)  # the one BEV encoder, run on the infrastructure input only
    assert torch.allclose(out["G_i"], g_i_alone, atol=1e-5)
    assert out["E"].shape == out["I"].shape == (2, TINY.bev_channels, 16, 16)
    assert out["hr_e"].shape == (2, TINY.hr_channels, 32, 32)
    ego_only = AgentEncoder(TINY.replace(use_infra=False))
    assert set(ego_only(bev_e, img_e)) == {"G_e", "E", "hr_e"}


def test_space_to_depth_matches_pixel_unshuffle_and_patch_conv_is_a_strided_conv():
    x = torch.randn(2, 3, 8, 12)
    assert torch.equal(space_to_depth(x, 2), torch.nn.functional.pixel_unshuffle(x, 2))
    patch = PatchConv(3, 5, 2)
    conv = torch.nn.Conv2d(3, 5, 2, stride=2)
    with torch.no_grad():  # the 1 x 1 weight over (c, di, dj) channels is the 2 x 2 kernel
        conv.weight.copy_(patch.proj.weight.view(5, 3, 2, 2))
        conv.bias.copy_(patch.proj.bias)
    assert torch.allclose(patch(x), conv(x), atol=1e-5)
