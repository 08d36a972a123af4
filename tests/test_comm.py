"""Message, INT8 quantization, straight-through estimator and bytes (Sec. 3.2.2); the b-bit quantizer."""
import math

import pytest
import torch
from hypothesis import given, settings
from hypothesis import strategies as st

from v2xwam_lite import ModelConfig
from v2xwam_lite.model.comm import (
    SCALE_FLOOR,
    V2XChannel,
    config_message_nbytes,
    dense_message_nbytes,
    dequantize_int8,
    dequantize_symmetric,
    message_nbytes,
    packed_message_nbytes,
    quantize_int8,
    quantize_symmetric,
    rate_distortion,
    rate_distortion_table,
    straight_through,
)

TINY = ModelConfig.tiny()


@settings(max_examples=25, deadline=None)
@given(seed=st.integers(0, 10_000), log_scale=st.floats(-6.0, 4.0))
def test_quantization_error_is_at_most_half_a_step(seed, log_scale):
    gen = torch.Generator().manual_seed(seed)
    x = (torch.randn(2, 5, 7, 6, generator=gen)
         * torch.logspace(log_scale - 2, log_scale, 5)[None, :, None, None])
    q, s = quantize_int8(x)
    assert q.dtype == torch.int8 and s.dtype == torch.float32 and s.shape == (2, 5)
    assert int(q.min()) >= -127 and int(q.max()) <= 127
    err = (dequantize_int8(q, s) - x).abs()
    assert torch.all(err <= s[..., None, None] / 2 * (1 + 1e-5))


def test_scale_is_channel_max_over_q_max():
    x = torch.zeros(1, 2, 3, 3)
    x[0, 0, 1, 2], x[0, 1, 0, 0], x[0, 1, 2, 2] = -2.54, 1.27, 0.5
    q, s = quantize_int8(x)
    assert torch.allclose(s, torch.tensor([[2.54 / 127, 1.27 / 127]]))
    assert int(q[0, 0, 1, 2]) == -127 and int(q[0, 1, 0, 0]) == 127
    assert int(q[0, 1, 2, 2]) == round(0.5 / (1.27 / 127))  # 50


def test_all_zero_channel_gives_zero_code():
    x = torch.zeros(1, 2, 4, 4)
    x[0, 1] = 1.0
    q, s = quantize_int8(x)
    assert torch.all(q[0, 0] == 0) and s[0, 0].item() == pytest.approx(SCALE_FLOOR)
    assert torch.all(dequantize_int8(q, s)[0, 0] == 0)


def test_dequantize_rejects_mismatched_scales():
    with pytest.raises(ValueError, match="scales"):
        dequantize_int8(torch.zeros(1, 3, 2, 2, dtype=torch.int8), torch.ones(1, 2))


def test_straight_through_forward_is_quantized_gradient_is_identity():
    c = torch.randn(2, 3, 4, 4, requires_grad=True)
    q, s = quantize_int8(c)
    c_bar = dequantize_int8(q, s)
    c_q = straight_through(c, c_bar)
    assert torch.allclose(c_q, c_bar, atol=1e-6)
    upstream = torch.randn_like(c)
    c_q.backward(upstream)
    assert torch.equal(c.grad, upstream)


def test_message_bytes_match_the_paper():
    assert message_nbytes(12, 64, 64) == 49_200
    assert message_nbytes(12, 64, 64) * 2 == 98_400  # B/s at 2 Hz
    assert dense_message_nbytes(12, 64, 64) == 4 * 12 * 64 * 64
    paper = ModelConfig.paper()
    assert config_message_nbytes(paper) == 49_200
    assert config_message_nbytes(paper.replace(dense_fusion=True)) == 196_608
    assert config_message_nbytes(paper.replace(use_infra=False)) == 0


def test_channel_transmits_int8_and_decodes_the_dequantized_value():
    torch.manual_seed(0)
    link = V2XChannel(TINY)
    feat = torch.randn(2, TINY.bev_channels, 16, 16)
    out = link(feat)
    assert out["q"].dtype == torch.int8 and out["q"].shape == (2, 4, 16, 16)
    assert out["scales"].dtype == torch.float32 and out["scales"].shape == (2, 4)
    assert torch.allclose(out["C_q"], dequantize_int8(out["q"], out["scales"]), atol=1e-6)
    assert out["C_d"].shape == (2, TINY.bev_channels, 16, 16)
    assert out["nbytes"] == 4 * 16 * 16 + 4 * 4
    out["C_d"].sum().backward()  # the STE lets the gradient reach the message encoder
    assert all(p.grad is not None and p.grad.abs().sum() > 0 for p in link.encoder.parameters())


def test_dense_fusion_sends_float32_without_scales():
    link = V2XChannel(TINY.replace(dense_fusion=True))
    out = link(torch.randn(1, TINY.bev_channels, 16, 16))
    assert out["q"] is None and out["scales"] is None
    assert torch.equal(out["C_q"], out["C_i"])
    assert out["nbytes"] == 4 * 4 * 16 * 16


# --------------------------------------------------------------------------- b-bit teaching quantizer
@settings(max_examples=25, deadline=None)
@given(seed=st.integers(0, 10_000), log_scale=st.floats(-4.0, 3.0))
def test_eight_bit_quantizer_is_quantize_int8(seed, log_scale):
    gen = torch.Generator().manual_seed(seed)
    x = torch.randn(2, 4, 5, 3, generator=gen) * 10 ** log_scale
    x[0, 1] = 0.0  # an all-zero channel takes the scale floor in both
    q, s = quantize_symmetric(x, bits=8)
    q8, s8 = quantize_int8(x)
    assert torch.equal(q, q8.to(torch.int32)) and torch.equal(s, s8)
    assert torch.equal(dequantize_symmetric(q, s), dequantize_int8(q8, s8))


@pytest.mark.parametrize("bits", [2, 3, 4, 6, 8, 12])
def test_b_bit_codes_and_error_bound(bits):
    x = torch.randn(1, 3, 6, 6, generator=torch.Generator().manual_seed(bits))
    q, s = quantize_symmetric(x, bits)
    q_max = 2 ** (bits - 1) - 1
    assert int(q.abs().max()) == q_max  # the channel maximum maps to +-q_max
    assert torch.allclose(s, x.abs().flatten(2).amax(2) / q_max)
    err = (dequantize_symmetric(q, s) - x).abs()
    assert torch.all(err <= s[..., None, None] / 2 * (1 + 1e-5))


def test_quantizer_rejects_bad_bit_widths_and_shapes():
    with pytest.raises(ValueError, match="bits"):
        quantize_symmetric(torch.zeros(1, 2, 3), bits=1)
    with pytest.raises(ValueError, match="B, C"):
        quantize_symmetric(torch.zeros(3), bits=8)


def test_packed_bytes():
    assert packed_message_nbytes(12, 64, 64, 8) == message_nbytes(12, 64, 64) == 49_200
    assert packed_message_nbytes(12, 64, 64, 4) == 12 * 64 * 64 // 2 + 48
    assert packed_message_nbytes(1, 1, 3, 3) == math.ceil(9 / 8) + 4


def test_rate_distortion_of_dropped_channels_and_fine_bits():
    m = torch.zeros(2, 4, 4)
    m[0], m[1] = 1.0, -1.0  # two channels of equal energy
    half = rate_distortion(m, bits=8, channels=1)
    assert half["rel_error"] == pytest.approx(math.sqrt(0.5)) and half["bytes"] == 16 + 4
    full = rate_distortion(torch.randn(3, 8, 8), bits=16, channels=None, hz=2.0)
    assert full["rel_error"] < 1e-4 and full["bytes_per_s"] == 2.0 * full["bytes"]
    msg = torch.randn(1, 3, 8, 8, generator=torch.Generator().manual_seed(0))
    errs = [rate_distortion(msg, b)["rel_error"] for b in (2, 4, 8)]
    assert errs[0] > errs[1] > errs[2]
    with pytest.raises(ValueError, match="channels"):
        rate_distortion(m, bits=8, channels=3)
    assert len(rate_distortion_table(m, bits=(4, 8))) == 4
