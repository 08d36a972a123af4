"""Teaching quantizer (reduces to quantize_int8 at 8 bits), byte counts, and widgets run headless."""
import math

import matplotlib

matplotlib.use("Agg")

import numpy as np  # noqa: E402
import pytest  # noqa: E402
import torch  # noqa: E402
from hypothesis import given, settings  # noqa: E402
from hypothesis import strategies as st  # noqa: E402
from matplotlib.figure import Figure  # noqa: E402

from v2xwam_lite import widgets  # noqa: E402
from v2xwam_lite.config import GridConfig  # noqa: E402
from v2xwam_lite.geometry import BEVGrid  # noqa: E402
from v2xwam_lite.model.comm import dequantize_int8, message_nbytes, quantize_int8  # noqa: E402

GRID = BEVGrid(GridConfig(nx=16, ny=16))


@settings(max_examples=25, deadline=None)
@given(seed=st.integers(0, 10_000), log_scale=st.floats(-4.0, 3.0))
def test_eight_bit_quantizer_is_quantize_int8(seed, log_scale):
    gen = torch.Generator().manual_seed(seed)
    x = torch.randn(2, 4, 5, 3, generator=gen) * 10 ** log_scale
    x[0, 1] = 0.0  # an all-zero channel takes the scale floor in both
    q, s = widgets.quantize_symmetric(x, bits=8)
    q8, s8 = quantize_int8(x)
    assert torch.equal(q, q8.to(torch.int32)) and torch.equal(s, s8)
    assert torch.equal(widgets.dequantize_symmetric(q, s), dequantize_int8(q8, s8))


@pytest.mark.parametrize("bits", [2, 3, 4, 6, 8, 12])
def test_b_bit_codes_and_error_bound(bits):
    x = torch.randn(1, 3, 6, 6, generator=torch.Generator().manual_seed(bits))
    q, s = widgets.quantize_symmetric(x, bits)
    q_max = 2 ** (bits - 1) - 1
    assert int(q.abs().max()) == q_max  # the channel maximum maps to +-q_max
    assert torch.allclose(s, x.abs().flatten(2).amax(2) / q_max)
    err = (widgets.dequantize_symmetric(q, s) - x).abs()
    assert torch.all(err <= s[..., None, None] / 2 * (1 + 1e-5))


def test_quantizer_rejects_bad_bit_widths_and_shapes():
    with pytest.raises(ValueError, match="bits"):
        widgets.quantize_symmetric(torch.zeros(1, 2, 3), bits=1)
    with pytest.raises(ValueError, match="B, C"):
        widgets.quantize_symmetric(torch.zeros(3), bits=8)


def test_packed_bytes():
    assert widgets.packed_message_nbytes(12, 64, 64, 8) == message_nbytes(12, 64, 64) == 49_200
    assert widgets.packed_message_nbytes(12, 64, 64, 4) == 12 * 64 * 64 // 2 + 48
    assert widgets.packed_message_nbytes(1, 1, 3, 3) == math.ceil(9 / 8) + 4


def test_rate_distortion_of_dropped_channels_and_fine_bits():
    m = torch.zeros(2, 4, 4)
    m[0], m[1] = 1.0, -1.0  # two channels of equal energy
    half = widgets.rate_distortion(m, bits=8, channels=1)
    assert half["rel_error"] == pytest.approx(math.sqrt(0.5)) and half["bytes"] == 16 + 4
    full = widgets.rate_distortion(torch.randn(3, 8, 8), bits=16, channels=None, hz=2.0)
    assert full["rel_error"] < 1e-4 and full["bytes_per_s"] == 2.0 * full["bytes"]
    errs = [widgets.rate_distortion(torch.randn(1, 3, 8, 8, generator=torch.Generator().manual_seed(0)), b)["rel_error"]
            for b in (2, 4, 8)]
    assert errs[0] > errs[1] > errs[2]
    with pytest.raises(ValueError, match="channels"):
        widgets.rate_distortion(m, bits=8, channels=3)
    assert len(widgets.rate_distortion_table(m, bits=(4, 8))) == 4


def test_quantization_explorer_redraws_when_the_bit_width_changes():
    msg = torch.randn(3, 8, 8, generator=torch.Generator().manual_seed(0))
    w = widgets.quantization_explorer(msg, GRID)
    first_text, first_fig = w.readout.value, w.figure
    assert isinstance(first_fig, Figure) and "8 bit, 3 channels: 204 B per message" in first_text
    w.controls["bits"].value = 4
    assert w.readout.value != first_text and "4 bit" in w.readout.value and w.figure is not first_fig
    w.controls["channels"].value = 1
    assert f"{widgets.packed_message_nbytes(1, 8, 8, 4):,} B per message" in w.readout.value


def test_reliability_explorer_reports_kappa():
    w = widgets.reliability_explorer(np.full((4, 4), 0.5), GRID, dt=0.0, tau_c=0.5, infra_xy=(10.0, 5.0))
    assert "kappa = 1.000" in w.readout.value
    w.controls["dt"].value = 0.5
    assert f"kappa = {math.exp(-1.0):.3f}" in w.readout.value
    assert f"mean R = {0.5 * math.exp(-1.0):.3f}" in w.readout.value
    w.controls["tau_c"].value = 1.0
    assert f"kappa = {math.exp(-0.5):.3f}" in w.readout.value


def test_correlation_explorer_selects_the_displacement():
    r = 1
    corr = torch.stack([torch.full((4, 4), float(k) / 10) for k in range(9)])  # slice k holds k / 10
    w = widgets.correlation_explorer(corr, r, GRID)
    assert "mean K = 0.400" in w.readout.value  # delta (0, 0) is the centre, k = 4
    w.controls["di"].value = 1
    w.controls["dj"].value = -1
    assert "mean K = 0.600" in w.readout.value  # (di, dj) = (1, -1) is k = 6


def test_mode_explorer_splits_candidate_into_prior_and_residual():
    T = 4
    cv = torch.stack([torch.arange(1, T + 1.0), torch.zeros(T)], -1)  # (T, 2)
    modes = torch.stack([1.2 * cv, cv + torch.tensor([0.0, 3.0])])  # (2, T, 2)
    w = widgets.mode_explorer(modes, cv, torch.tensor([1.2, 1.0]), selected=0)
    assert "final residual 0.00 m" in w.readout.value
    w.controls["k"].value = 1
    assert "rho = 1.000, final residual 3.00 m" in w.readout.value


def test_button_mode_redraws_only_on_click():
    import ipywidgets as W

    calls = []

    def draw(a):
        calls.append(a)
        return Figure(), f"a = {a}"

    slider = W.IntSlider(value=1, min=0, max=5)
    box = widgets._live({"a": slider}, draw, button=True)
    assert box.readout.value == "a = 1" and calls == [1]  # built once, headless
    slider.value = 3
    assert box.readout.value == "a = 1"  # no redraw on value change
    box.children[0].children[-1].click()
    assert box.readout.value == "a = 3" and calls == [1, 3]
