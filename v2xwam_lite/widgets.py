"""ipywidgets builders for the notebooks, and the teaching computations they vary.

A builder returns a widget (a ``VBox`` of controls, a one-line readout and the figure). Its
callback redraws with a :mod:`v2xwam_lite.viz` function into a fresh Figure (no pyplot state,
so nothing leaks into later cells) and writes the readout. The builder runs the callback
once, so building the widget exercises it; tests set a control's value and check that the
readout and the figure changed. Every returned box carries ``.figure``, ``.readout`` (an
``HTML`` widget) and ``.refresh()``.

Teaching computations: :func:`quantize_symmetric` is the general symmetric b-bit version of the
paper's channel-wise quantizer (eq:quantization); at 8 bits it is exactly
:func:`v2xwam_lite.model.comm.quantize_int8`.
"""
from __future__ import annotations

import math
from typing import Callable

import numpy as np
import torch
from matplotlib.figure import Figure

from . import viz
from .model.comm import SCALE_FLOOR, dense_message_nbytes

SLIDER_STYLE = {"description_width": "initial"}


# --------------------------------------------------------------------------- teaching computations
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
    q_max = 2 ** (int(bits) - 1) - 1
    x = x.detach().float()
    amax = x.abs().flatten(2).amax(dim=2) if x.dim() > 2 else x.abs()  # (B, C)
    scales = (amax / q_max).clamp_min(SCALE_FLOOR)  # s_c (B, C)
    s = scales.reshape(scales.shape + (1,) * (x.dim() - 2))  # (B, C, 1, ...)
    q = torch.round(x / s).clamp(-q_max, q_max).to(torch.int32)  # (B, C, ...)
    return q, scales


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


def rate_distortion_table(message: torch.Tensor, bits=(2, 3, 4, 6, 8), channels=None, hz: float = 2.0) -> list[dict]:
    """:func:`rate_distortion` for every (bits, channels) pair; channels default 1..C."""
    c_all = (message if message.dim() == 3 else message[0]).shape[0]
    chans = channels if channels is not None else range(1, c_all + 1)
    return [rate_distortion(message, b, c, hz) for b in bits for c in chans]


# --------------------------------------------------------------------------- widget plumbing
def _live(controls: dict, draw: Callable[..., tuple[Figure, str]], button: bool = False):
    """Controls + readout + figure; ``draw(**values) -> (Figure, readout text)`` on every change.

    Args:
        controls: name -> ipywidgets value widget; names are the keyword arguments of ``draw``.
        button: redraw only when an "Update" button is pressed (for slow callbacks).
    Returns:
        VBox with attributes figure, readout and refresh.
    """
    import ipywidgets as W
    from IPython.display import display

    out, readout = W.Output(), W.HTML()
    box = W.VBox()

    def refresh(*_):
        fig, text = draw(**{k: c.value for k, c in controls.items()})
        box.figure, readout.value = fig, text
        out.clear_output(wait=True)
        with out:
            display(fig)

    trigger = []
    if button:
        go = W.Button(description="Update")
        go.on_click(refresh)
        trigger = [go]
    else:
        for c in controls.values():
            c.observe(refresh, names="value")
    box.children = [W.HBox(list(controls.values()) + trigger), readout, out]
    box.readout, box.refresh, box.controls = readout, refresh, controls
    refresh()
    return box


def _int_slider(description: str, value: int, lo: int, hi: int):
    import ipywidgets as W

    return W.IntSlider(value=value, min=lo, max=hi, step=1, description=description,
                       continuous_update=False, style=SLIDER_STYLE)


def _float_slider(description: str, value: float, lo: float, hi: float, step: float):
    import ipywidgets as W

    return W.FloatSlider(value=value, min=lo, max=hi, step=step, description=description,
                         continuous_update=False, readout_format=".2f", style=SLIDER_STYLE)


# --------------------------------------------------------------------------- builders
def quantization_figure(message: torch.Tensor, grid, bits: int, channels: int, channel: int = 0,
                        hz: float = 2.0) -> tuple[Figure, dict]:
    """Figure for :func:`quantization_explorer`: one channel before/after b-bit quantization and
    the rate-distortion curves with the chosen (bits, channels) point. Returns (Figure, point)."""
    m = message if message.dim() == 3 else message[0]  # (C, H, W)
    c_all, h, w = m.shape
    recon = dequantize_symmetric(*quantize_symmetric(m[None], bits))[0]  # (C, H, W)
    fig = Figure(figsize=(11.0, 3.2))
    ax = fig.subplots(1, 4, gridspec_kw={"width_ratios": [1, 1, 1, 1.6]})
    k = min(channel, c_all - 1)
    lim = float(m[k].abs().max().clamp_min(1e-12))
    viz.bev_image(ax[0], m[k], grid, cmap="RdBu_r", vmin=-lim, vmax=lim, title=f"C^i channel {k}", labels=False)
    viz.bev_image(ax[1], recon[k], grid, cmap="RdBu_r", vmin=-lim, vmax=lim, title=f"{bits}-bit C_bar",
                  labels=False)
    viz.bev_image(ax[2], recon[k] - m[k], grid, cmap="RdBu_r", vmin=-lim / 8, vmax=lim / 8,
                  title="error (x8 colour scale)", labels=False)
    point = rate_distortion(m, bits, channels, hz)
    viz.rate_distortion_plot(ax[3], rate_distortion_table(m, hz=hz), point,
                             dense_bytes=dense_message_nbytes(c_all, h, w) * hz)
    fig.tight_layout()
    return fig, point


def quantization_explorer(message: torch.Tensor, grid, hz: float = 2.0):
    """Widget: bit width b and message channels C_m against reconstruction error and bandwidth.

    Args:
        message: (C, H, W) or (1, C, H, W) float message C^i of one sample.
        grid: BEV grid the message covers. hz: messages per second.
    Returns:
        ipywidgets VBox (attributes figure, readout, refresh, controls).
    """
    c_all = (message if message.dim() == 3 else message[0]).shape[0]
    controls = {"bits": _int_slider("bits b", 8, 2, 8), "channels": _int_slider("channels sent", c_all, 1, c_all),
                "channel": _int_slider("channel shown", 0, 0, c_all - 1)}

    def draw(bits, channels, channel):
        fig, p = quantization_figure(message, grid, bits, channels, channel, hz)
        text = (f"{p['bits']} bit, {p['channels']} channels: {p['bytes']:,} B per message, "
                f"{p['bytes_per_s']:,.0f} B/s, relative error {100 * p['rel_error']:.2f} %")
        return fig, text

    return _live(controls, draw)


def reliability_figure(r_spa, grid, dt: float, tau_c: float, infra_xy=None) -> tuple[Figure, float]:
    """Figure for :func:`reliability_explorer`: kappa(dt) and R = kappa R_spa. Returns (Figure, kappa)."""
    from .model.fusion import temporal_confidence

    kappa = temporal_confidence(float(dt), float(tau_c))
    fig = Figure(figsize=(10.0, 3.6))
    ax = fig.subplots(1, 3, gridspec_kw={"width_ratios": [1.3, 1, 1]})
    viz.kappa_curve(ax[0], tau_c, dt_mark=dt)
    viz.reliability_map(ax[1], r_spa, grid, infra_xy, title="R_spa (learned)", colorbar=False)
    viz.reliability_map(ax[2], kappa * viz.as_numpy(r_spa), grid, infra_xy, title="R = kappa R_spa")
    fig.tight_layout()
    return fig, kappa


def reliability_explorer(r_spa, grid, dt: float = 0.1, tau_c: float = 0.5, infra_xy=None):
    """Widget: timestamp offset dt and time constant tau_c against kappa and R = kappa R_spa.

    Args:
        r_spa: (h, w) learned spatial reliability of one sample.
        grid: BEV grid. dt, tau_c: initial values (seconds).
        infra_xy: optional roadside LiDAR position (x, y) in the ego frame.
    """
    controls = {"dt": _float_slider("offset dt (s)", dt, -1.5, 1.5, 0.05),
                "tau_c": _float_slider("tau_c (s)", tau_c, 0.05, 2.0, 0.05)}
    mean_r = float(viz.as_numpy(r_spa).mean())

    def draw(dt, tau_c):
        fig, kappa = reliability_figure(r_spa, grid, dt, tau_c, infra_xy)
        return fig, f"kappa = {kappa:.3f}; mean R = {kappa * mean_r:.3f} (mean R_spa {mean_r:.3f})"

    return _live(controls, draw)


def correlation_figure(corr, radius: int, grid, di: int, dj: int) -> Figure:
    """One displacement slice K(x, delta) of a local correlation volume ((2r+1)^2, h, w)."""
    c = viz.as_numpy(corr)
    k = (di + radius) * (2 * radius + 1) + (dj + radius)  # index in displacements(radius)
    fig = Figure(figsize=(4.2, 4.2))
    ax = fig.subplots()
    viz.bev_image(ax, c[k], grid, cmap="RdBu_r", vmin=-1, vmax=1, colorbar=True, label="cosine",
                  title=f"K(x, delta = ({di}, {dj}) cells)")
    fig.tight_layout()
    return fig


def correlation_explorer(corr, radius: int, grid):
    """Widget: browse the displacements delta of a correlation volume (eq:local_correlation).

    Args:
        corr: ((2r+1)^2, h, w) correlation of one sample, ordered as ``encoder.displacements``.
        radius: r.
    """
    controls = {"di": _int_slider("delta along x (cells)", 0, -radius, radius),
                "dj": _int_slider("delta along y (cells)", 0, -radius, radius)}
    c = viz.as_numpy(corr)

    def draw(di, dj):
        k = (di + radius) * (2 * radius + 1) + (dj + radius)
        return correlation_figure(corr, radius, grid, di, dj), f"mean K = {c[k].mean():.3f}"

    return _live(controls, draw)


def mode_figure(modes, cv_prior, rho, k: int, selected: int | None = None) -> Figure:
    """Candidate k split into its two parts: rho_k p^cv and the residual (eq:trajectory_candidate)."""
    m, cv = viz.as_numpy(modes), viz.as_numpy(cv_prior)
    r = float(viz.as_numpy(rho).reshape(-1)[k])
    fig = Figure(figsize=(4.6, 4.6))
    ax = fig.subplots()
    viz.trajectories(ax, modes=m, selected=selected, cv_prior=cv, legend=False)
    viz._line(ax, r * cv, ":", "k", f"rho_k p_cv (rho = {r:.2f})", lw=1.5)
    viz._line(ax, m[k], "o-", viz.COLORS["refined"], f"candidate {k}", lw=1.8)
    ax.legend(fontsize=7, loc="best")
    fig.tight_layout()
    return fig


def mode_explorer(modes, cv_prior, rho, selected: int | None = None):
    """Widget: pick a candidate k and see rho_k p^cv and the residual it adds.

    Args:
        modes: (K, T, 2) candidates of one sample; cv_prior: (T, 2); rho: (K,).
    """
    K = viz.as_numpy(modes).shape[0]
    controls = {"k": _int_slider("mode k", 0 if selected is None else int(selected), 0, K - 1)}
    m, cv, r = viz.as_numpy(modes), viz.as_numpy(cv_prior), viz.as_numpy(rho).reshape(-1)

    def draw(k):
        resid = np.linalg.norm(m[k, -1] - r[k] * cv[-1])
        text = f"mode {k}: rho = {r[k]:.3f}, final residual {resid:.2f} m"
        return mode_figure(modes, cv_prior, rho, k, selected), text

    return _live(controls, draw)
