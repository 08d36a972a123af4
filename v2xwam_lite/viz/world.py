"""Figures of the action-conditioned world model (Sec. 3.4): occupancy, flow and their transport.

Occupancy probabilities with the truth outlined, flow arrows, the direct, transported and mixed
occupancy (eq:occupancy_fusion), the FiLM action-time modulation (eq:action_time_modulation),
the flow head's saturation and dead-zone shrinkage (eq:raw_flow, eq:flow_shrinkage), a field
before and after warping, and the world under an edited plan.
"""
from __future__ import annotations

import numpy as np
import torch
from matplotlib.figure import Figure

from ..config import OCC_THRESHOLD
from ..model.world import adaptive_deadzone, flow_shrinkage
from .base import (
    COLORS,
    _figure,
    _grid,
    _line,
    as_numpy,
    bev_axes,
    bev_image,
    ego_marker,
    occupied_cells,
    zoom_bev,
    zoom_to_cells,
)


def occupancy_legend(ax, threshold: float = OCC_THRESHOLD, gt: bool = True, loc: str = "lower right"):
    """The standard occupancy legend: predicted probability (shade), its threshold contour, truth."""
    from matplotlib.lines import Line2D
    from matplotlib.patches import Patch

    handles = [Patch(facecolor="tab:red", alpha=0.6, label="predicted O (shade = probability)"),
               Line2D([], [], color="k", lw=0.8, label=f"O = {threshold:.2f} contour")]
    if gt:
        handles.append(Line2D([], [], color="tab:blue", lw=1.0, label="ground truth"))
    ax.legend(handles=handles, loc=loc, fontsize=7, framealpha=0.85)
    return ax.figure


def occupancy_panel(ax, occ, grid, gt=None, threshold: float = OCC_THRESHOLD, title: str | None = None,
                    background=None, legend: bool = True, colorbar: bool = False):
    """Occupancy probabilities (X, Y) forward-up, with the true occupancy as a blue outline.

    Args:
        occ: (X, Y) probabilities in [0, 1].
        gt: (X, Y) binary target (optional), outlined at 0.5.
        threshold: the occupancy threshold, outlined in black on ``occ``.
        background: optional (X, Y) map drawn underneath in grey (e.g. the drivable area).
        legend: the standard :func:`occupancy_legend`. colorbar: a probability colour bar.
    """
    g = _grid(grid)
    if background is not None:
        bev_image(ax, background, g, cmap="Greys", vmin=0, vmax=3)
    o = as_numpy(occ)
    bev_image(ax, o, g, cmap="Reds", vmin=0, vmax=1, alpha=np.clip(o * 1.5, 0, 1), title=title,
              colorbar=colorbar, label="occupancy probability O")
    cx, cy = g.cell_centers_np()
    if o.max() > threshold:
        ax.contour(cy, cx, o, levels=[threshold], colors="k", linewidths=0.6)
    if gt is not None and as_numpy(gt).max() > 0.5:
        ax.contour(cy, cx, as_numpy(gt), levels=[0.5], colors="tab:blue", linewidths=0.8)
    ego_marker(ax)
    if legend:
        occupancy_legend(ax, threshold, gt=gt is not None)
    return ax.figure


def flow_panel(ax, flow, grid, mask=None, stride: int = 4, min_norm: float = 0.05, background=None,
               title: str | None = None, scale: float = 1.0, background_label: str | None = None):
    """Flow (2, X, Y) in metres (dx, dy) as arrows, forward-up, on every ``stride``-th cell.

    Args:
        flow: (2, X, Y) metric flow, metres per step.
        mask: optional (X, Y) bool: cells to draw; otherwise cells with norm > ``min_norm``.
        background: optional (X, Y) map drawn underneath (e.g. occupancy).
        scale: arrow length in metres per metre of flow (1: arrows show the true displacement).
        background_label: when given, the background gets a colour bar with this label.
    """
    g = _grid(grid)
    f = as_numpy(flow)
    if background is not None:
        bev_image(ax, background, g, cmap="Greys", vmin=0, vmax=1, colorbar=background_label is not None,
                  label=background_label)
    show = as_numpy(mask) > 0.5 if mask is not None else np.hypot(f[0], f[1]) > min_norm
    sub = np.zeros_like(show)
    sub[stride // 2::stride, stride // 2::stride] = True
    cx, cy = g.cell_centers_np()
    keep = show & sub
    bev_axes(ax, g, title)
    if keep.any():
        q = ax.quiver(cy[keep], cx[keep], f[1][keep], f[0][keep], color="tab:purple", angles="xy",
                      scale_units="xy", scale=1.0 / scale, width=0.004)
        key = max(float(np.hypot(f[0], f[1])[keep].max()), 1e-3)
        ax.quiverkey(q, 0.80, 1.02, key, f"{key:.2g} m flow", labelpos="E", coordinates="axes",
                     fontproperties={"size": 7})
    ego_marker(ax)
    return ax.figure


def occupancy_paths(axes, direct, transport, mixed, grid, steps, gt=None, dt: float = 0.5, background=None):
    """Direct, transported and mixed occupancy (rows) at 1-based horizon ``steps`` (columns).

    Args:
        axes: (3, len(steps)) Axes.
        direct, transport, mixed: (T, X, Y) probabilities (eq:direct_occupancy, eq:flow_transport,
            eq:occupancy_fusion). gt: optional (T, X, Y) target, outlined in blue.
        background: optional (X, Y) map drawn underneath (e.g. the drivable area).
    """
    axes = np.asarray(axes, dtype=object).reshape(3, -1)
    rows = (("direct", direct), ("transported", transport), ("mixed", mixed))
    g = None if gt is None else as_numpy(gt)
    for r, (name, occ) in enumerate(rows):
        o = as_numpy(occ)
        for c, s in enumerate(steps):
            occupancy_panel(axes[r, c], o[s - 1], grid, gt=None if g is None else g[s - 1],
                            background=background, title=f"{name}, {s * dt:g} s", legend=False)
    occupancy_legend(axes[0, 0], gt=g is not None, loc="upper left")  # one legend for the whole grid
    return _figure(axes)


def mixing_weights(ax, mu, dt: float = 0.5):
    """Per-horizon shares mu_tau (direct) and 1 - mu_tau (transported), stacked (eq:occupancy_fusion)."""
    m = as_numpy(mu).reshape(-1)
    t = dt * np.arange(1, len(m) + 1)
    ax.bar(t, m, width=0.8 * dt, color="tab:orange", label="mu (direct)")
    ax.bar(t, 1.0 - m, bottom=m, width=0.8 * dt, color="tab:purple", label="1 - mu (transported)")
    ax.set_ylim(0, 1)
    ax.set_xlabel("horizon (s)")
    ax.set_ylabel("share of O")
    ax.legend(fontsize=7, loc="lower right")
    return ax.figure


def future_step_figure(occ, flow, grid, step: int, gt=None, background=None, dt: float = 0.5,
                       threshold: float = OCC_THRESHOLD, plan=None) -> Figure:
    """The predicted world at one future step: occupancy (with the truth) and flow, zoomed on the actors.

    Args:
        occ: (X, Y) probabilities at that step. flow: (2, X, Y) metres moved in the step.
        step: 1-based future step (time ``step * dt``). gt: (X, Y) true occupancy (optional).
        background: (X, Y) map underneath (e.g. the drivable area). plan: (T, 2) refined plan,
            drawn up to the step.
    """
    o = as_numpy(occ)
    fig = Figure(figsize=(11.0, 4.8))
    ax = fig.subplots(1, 2)
    t = step * dt
    occupancy_panel(ax[0], o, grid, gt=gt, threshold=threshold, background=background,
                    title=f"occupancy $\\hat{{O}}_\\tau$ at {t:g} s", colorbar=True)
    flow_panel(ax[1], flow, grid, mask=o > threshold, stride=1, background=o,
               title=f"flow $\\hat{{V}}_\\tau$ at {t:g} s (m per {dt:g} s)\n",
               background_label="occupancy probability O (grey)")
    actors = occupied_cells(o, gt, threshold)
    for a in ax:
        if plan is not None:
            _line(a, as_numpy(plan)[:step], "o-", COLORS["refined"], "refined plan", lw=1.2)
        zoom_to_cells(a, actors, grid)
    fig.tight_layout()
    return fig


def film_parameters(axes, scale, shift, dt: float = 0.5, lambda_gamma: float | None = None):
    """FiLM scale and shift of every horizon and channel as two heatmaps (eq:action_time_modulation).

    Args:
        axes: two Axes.
        scale: (T, C) scale 1 + lambda_gamma alpha_a tanh(gamma_tau) of one sample.
        shift: (T, C) shift alpha_a beta_tau.
        lambda_gamma: when given, the scale colours span the bound 1 +- lambda_gamma.
    Returns:
        the Figure.
    """
    s, b = as_numpy(scale), as_numpy(shift)
    ax0, ax1 = list(np.asarray(axes, dtype=object).flat)[:2]
    T, C = s.shape
    extent = (-0.5, C - 0.5, 0.5 * dt, (T + 0.5) * dt)  # rows at tau dt, seconds
    half = lambda_gamma if lambda_gamma is not None else max(float(np.abs(s - 1).max()), 1e-6)
    lim = max(float(np.abs(b).max()), 1e-6)
    panels = ((ax0, s, 1 - half, 1 + half, "scale 1 + lambda_gamma alpha_a tanh(gamma)"),
              (ax1, b, -lim, lim, "shift alpha_a beta"))
    for ax, values, lo, hi, title in panels:
        im = ax.imshow(values, origin="lower", aspect="auto", cmap="RdBu_r", vmin=lo, vmax=hi, extent=extent,
                       interpolation="nearest")
        ax.set_xlabel("channel")
        ax.set_ylabel("horizon (s)")
        ax.set_title(title, fontsize=9)
        ax.figure.colorbar(im, ax=ax, fraction=0.046, pad=0.04)
    return ax0.figure


def flow_operators(axes, v_max: float, d0: float, d_max: float, confidences=(0.0, 0.5, 1.0)):
    """The flow head's length maps: saturation (eq:raw_flow) and dead-zone shrinkage (eq:flow_shrinkage).

    Left: a component of V^r = v_max tanh(x / v_max) against the head output x. Right: the shrunk length
    ||V^s|| against ||V^r|| for each motion confidence m, with d = d0 + d_max (1 - m)
    (eq:adaptive_deadzone); both curves come from the library's own functions.

    Args:
        axes: two Axes. v_max, d0, d_max: metres per step. confidences: values of m to draw.
    """
    ax0, ax1 = list(np.asarray(axes, dtype=object).flat)[:2]
    x = torch.linspace(0.0, 3.0 * v_max, 301, dtype=torch.float64)
    ax0.plot(x, v_max * torch.tanh(x / v_max), color="tab:purple", label="v_max tanh(x / v_max)")
    ax0.plot(x, x, "k:", lw=1, label="identity")
    ax0.axhline(v_max, color="0.5", ls="--", lw=1, label=f"v_max = {v_max:g} m")
    ax0.set_ylim(0, 1.3 * v_max)
    ax0.set_xlabel("head output f_v, one component (m)")
    ax0.set_ylabel("V^r component (m per step)")
    ax0.legend(fontsize=7)
    r = torch.linspace(0.0, 2.0 * (d0 + d_max), 201, dtype=torch.float64)  # raw lengths, metres
    raw = torch.stack([r, torch.zeros_like(r)])[:, None, :]  # (2, 1, N): vectors along x
    for m in confidences:
        dead = adaptive_deadzone(torch.full((1, len(r)), float(m), dtype=torch.float64), d0, d_max)  # (1, N)
        ax1.plot(r, flow_shrinkage(raw, dead)[0, 0], label=f"m = {m:.1f}: d = {float(dead[0, 0]):.2f} m")
    ax1.plot(r, r, "k:", lw=1, label="no shrinkage")
    ax1.set_xlabel("||V^r|| (m per step)")
    ax1.set_ylabel("||V^s|| (m per step)")
    ax1.legend(fontsize=7)
    return ax0.figure


def action_edit_figure(occ_plan, occ_edit, diff, plan, edited, grid, gt=None, background=None,
                       title_plan: str | None = None, title_edit: str | None = None) -> Figure:
    """Occupancy under the planner's plan and under an edited plan, and their difference ``diff`` (X, Y).

    Args:
        occ_plan, occ_edit: (X, Y) probabilities. plan, edited: (T, 2) waypoints, metres.
        gt, background: optional (X, Y) true occupancy (outlined) and drivable area.
    """
    fig = Figure(figsize=(12.0, 4.6))
    ax = fig.subplots(1, 3)
    occupancy_panel(ax[0], occ_plan, grid, gt=gt, background=background, title=title_plan)
    occupancy_panel(ax[1], occ_edit, grid, gt=gt, background=background, title=title_edit)
    lim = max(float(np.abs(diff).max()), 1e-3)
    bev_image(ax[2], diff, grid, cmap="RdBu_r", vmin=-lim, vmax=lim, title="edited - planner's",
              colorbar=True, label="dO")
    for a in ax:
        _line(a, plan, "s-", COLORS["prelim"], "planner's P(0)", lw=1.2)
    for a in ax[1:]:
        _line(a, edited, "^-", COLORS["refined"], "edited plan", lw=1.2)
    ax[2].legend(loc="lower right", fontsize=7)
    fig.tight_layout()
    return fig


def deadzone_maps_figure(motion_conf, deadzone, raw_norm, shrunk_norm, grid, d_top: float) -> Figure:
    """Motion confidence, dead-zone (colours 0..``d_top`` m), raw and shrunk flow lengths, (X, Y) each."""
    vmax = max(float(as_numpy(raw_norm).max()), 1e-3)
    fig = Figure(figsize=(16.0, 4.0))
    ax = fig.subplots(1, 4)
    bev_image(ax[0], motion_conf, grid, cmap="viridis", vmin=0, vmax=1, title="motion confidence m",
              colorbar=True)
    bev_image(ax[1], deadzone, grid, cmap="viridis", vmin=0, vmax=d_top, title="dead-zone d (m)",
              colorbar=True)
    speed = dict(cmap="magma", vmin=0, vmax=vmax)
    bev_image(ax[2], raw_norm, grid, title="$\\|\\mathbf{V}^r\\|$ (m)", **speed)
    bev_image(ax[3], shrunk_norm, grid, title="$\\|\\mathbf{V}^s\\|$ (m)", colorbar=True, **speed)
    fig.tight_layout()
    return fig


def warp_compare_figure(field, warped, flow, mask, grid, title: str, center=(0.0, 0.0),
                        radius: float = 15.0) -> Figure:
    """A field (X, Y) before and after warping, the flow (2, X, Y) where ``mask``, zoomed on ``center``."""
    fig = Figure(figsize=(8.4, 4.2))
    ax = fig.subplots(1, 2)
    bev_image(ax[0], field, grid, cmap="Reds", vmin=0, vmax=1, title="$\\mathbf{O}_{prev}$")
    bev_image(ax[1], warped, grid, cmap="Reds", vmin=0, vmax=1, title=title)
    flow_panel(ax[1], flow, grid, mask=mask, stride=2)
    for a in ax:
        zoom_bev(a, center[0], center[1], radius)
    fig.tight_layout()
    return fig
