"""Figures of the reliability-aware fusion (Sec. 3.2.2) and of the cooperative faults it guards against.

The temporal confidence kappa(dt) (eq:temporal_confidence), the learned spatial reliability
R_spa and R = kappa R_spa, one sample under a roadside fault, and the fault curves: L2 and
occupied IoU against message delay and calibration error (:mod:`v2xwam_lite.studies.faults`).
"""
from __future__ import annotations

import numpy as np
from matplotlib.figure import Figure

from ..data.pair import temporal_confidence
from .base import COLORS, _figure, _line, bev_image, ego_marker, occupied_cells, zoom_to_cells
from .world import occupancy_legend, occupancy_panel

FAULT_PANELS = (("delay (s)", ("delay", "delay_hidden")), ("calibration error (m)", ("calib_m",)),
                ("calibration error (deg)", ("calib_deg",)))
FAULT_METRICS = (("l2_avg", "L2 avg (m)"), ("iou_avg", "occupied IoU avg (%)"))
FAULT_LABELS = {"delay": r"delay ($\kappa_t$ falls)", "delay_hidden": r"delay, hidden ($\kappa_t$ clean)"}


def reliability_map(ax, reliability, grid, infra_xy=None, title: str | None = "spatial reliability",
                    colorbar: bool = True, vmax: float = 1.0):
    """A reliability map (h, w) in [0, 1] forward-up, with the roadside unit's position marked.

    Args:
        reliability: (h, w) map (R_spa or R = kappa R_spa).
        infra_xy: optional (x, y) of the roadside LiDAR in the ego frame, metres.
    """
    bev_image(ax, reliability, grid, cmap="viridis", vmin=0.0, vmax=vmax, title=title, colorbar=colorbar,
              label="R")
    if infra_xy is not None:
        ax.plot([float(infra_xy[1])], [float(infra_xy[0])], "r*", ms=10, label="roadside unit")
        ax.legend(loc="lower right", fontsize=7)
    ego_marker(ax, color="w")
    return ax.figure


def kappa_curve(ax, tau_c: float, dt_max: float = 1.5, dt_mark: float | None = None):
    """Temporal confidence kappa = exp(-|dt| / tau_c) against the time offset (eq:temporal_confidence)."""
    dt = np.linspace(-dt_max, dt_max, 301)
    ax.plot(dt, temporal_confidence(dt, tau_c), color="tab:blue", label=f"tau_c = {tau_c:.2f} s")
    if dt_mark is not None:
        k = temporal_confidence(float(dt_mark), tau_c)
        ax.plot([dt_mark], [k], "ro")
        ax.annotate(f"kappa = {k:.2f}", (dt_mark, k), textcoords="offset points", xytext=(6, 6), fontsize=8)
    ax.set_xlabel("timestamp offset dt (s)")
    ax.set_ylabel("kappa")
    ax.set_ylim(0, 1.05)
    ax.legend(loc="lower center", fontsize=7)
    return ax.figure


def reliability_kappa_figure(r_spa, reliability, grid, tau_c: float, dt: float, infra_xy=None) -> Figure:
    """kappa(dt) with the offset marked, the learned R_spa and R = kappa R_spa (eq:temporal_confidence).

    Args:
        r_spa, reliability: (h, w) spatial reliability and R. tau_c, dt: seconds.
        infra_xy: optional roadside LiDAR position (x, y) in the ego frame.
    """
    fig = Figure(figsize=(10.0, 3.6))
    ax = fig.subplots(1, 3, gridspec_kw={"width_ratios": [1.3, 1, 1]})
    kappa_curve(ax[0], tau_c, dt_mark=dt)
    reliability_map(ax[1], r_spa, grid, infra_xy, title="$\\mathbf{R}_{spa}$ (learned)", colorbar=False)
    reliability_map(ax[2], reliability, grid, infra_xy, title="$\\mathbf{R} = \\kappa\\,\\mathbf{R}_{spa}$")
    fig.tight_layout()
    return fig


def fault_sample_figure(reliability, occ, grid, gt=None, plan=None, gt_traj=None, infra_xy=None,
                        title: str = "", step: int = 3, dt: float = 0.5) -> Figure:
    """One sample under a roadside fault: R = kappa R_spa, and the predicted world and plan it leads to.

    Args:
        reliability: (h, w) R = kappa R_spa of the faulted input. occ: (X, Y) predicted occupancy at
            ``step``; gt: (X, Y) its truth. plan, gt_traj: (T, 2) refined plan and logged future.
        infra_xy: the roadside LiDAR (x, y) the ego believes, ego frame. title: the fault's name.
    """
    fig = Figure(figsize=(11.0, 4.6))
    ax = fig.subplots(1, 2)
    reliability_map(ax[0], reliability, grid, infra_xy,
                    title=f"$\\mathbf{{R}} = \\kappa\\,\\mathbf{{R}}_{{spa}}$ ({title})")
    occupancy_panel(ax[1], occ, grid, gt=gt, title=f"predicted occupancy at {step * dt:g} s", legend=False,
                    colorbar=True)
    if gt_traj is not None:
        _line(ax[1], gt_traj, "o-", COLORS["gt"], "logged future", lw=1.0)
    if plan is not None:
        _line(ax[1], plan, "^-", COLORS["refined"], "refined plan", lw=1.2)
    zoom_to_cells(ax[1], occupied_cells(occ, gt), grid)
    occupancy_legend(ax[1], gt=gt is not None, loc="lower left")
    ax[1].add_artist(ax[1].get_legend())              # keep it beside the plans' legend
    ax[1].legend(loc="upper right", fontsize=7)
    fig.tight_layout()
    return fig


def fault_curves(axes, curves: dict):
    """L2 (avg, m) and occupied IoU (avg, %) against message delay and calibration error.

    Panels (columns): delay (flagged: kappa_t falls; hidden: it does not), translation error
    (m) and rotation error (deg); rows: L2, IoU. The ego-only level is a dashed horizontal
    line in every panel. The value axes start at zero, so a small change looks small.

    Args:
        axes: (2, 3) array of Axes.
        curves: :func:`v2xwam_lite.studies.faults.fault_curves` of a fault evaluation: ``series[key][kind]``
            = (magnitudes, values) and ``ego[key]`` for key l2_avg, iou_avg.
    """
    for row, (key, label) in enumerate(FAULT_METRICS):
        for col, (xlabel, kinds) in enumerate(FAULT_PANELS):
            ax = axes[row, col]
            for kind, style in zip(kinds, ("o-", "s--")):
                x, y = curves["series"][key][kind]
                ax.plot(x, y, style, label=FAULT_LABELS.get(kind, "V2X-WAM"))
            ax.axhline(curves["ego"][key], color="0.4", ls=":", label="ego-only (message dropped)")
            # from zero: a change of a few thousandths must not fill the panel
            ax.set_ylim(0.0, 1.15 * max(ax.get_ylim()[1], 1e-9))
            ax.set_xlabel(xlabel)
            ax.set_ylabel(label)
            ax.grid(alpha=0.3)
            ax.legend(fontsize=7)
    return _figure(axes)


def fault_curves_figure(curves: dict):
    """A new Figure (no pyplot state) holding :func:`fault_curves`, titled with the sample count."""
    fig = Figure(figsize=(12, 6.4))
    fault_curves(fig.subplots(2, 3, squeeze=False), curves)
    fig.suptitle(f"Cooperative faults ({curves['samples']} samples)", fontsize=10)
    fig.tight_layout()
    return fig
