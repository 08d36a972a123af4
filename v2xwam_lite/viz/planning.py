"""Figures of the planner: candidates and mode scores (Sec. 3.3) and the world-aware refinement (Sec. 3.5.1).

Ego trajectories forward-up (ground truth, K candidates, the constant-velocity prior, the
preliminary and refined plans), the mode probabilities (eq:mode_selection), per-horizon
profiles, and the refinement's correction against its bound.
"""
from __future__ import annotations

import numpy as np
from matplotlib.figure import Figure

from .base import COLORS, _line, as_numpy, bev_axes, ego_marker, zoom_bev
from .world import occupancy_panel


def trajectories(ax, *, gt=None, prelim=None, refined=None, modes=None, cv_prior=None, selected=None,
                 grid=None, title: str | None = None, legend: bool = True):
    """Ego trajectories (T, 2) in the ego frame, forward-up: GT, candidates, CV prior, plans.

    Args:
        gt, prelim, refined, cv_prior: (T, 2) waypoints in metres (optional).
        modes: (K, T, 2) candidates; ``selected`` (int) is drawn thicker.
        grid: BEV grid for the limits; None zooms to the trajectories.
    Returns:
        the Figure.
    """
    if modes is not None:
        for k, m in enumerate(as_numpy(modes)):
            sel = selected is not None and k == int(selected)
            _line(ax, m, "-", COLORS["modes"], "candidates" if k == 0 else None, lw=2.2 if sel else 0.9,
                  alpha=1.0 if sel else 0.5)
    for traj, style, key, label in ((cv_prior, "--", "cv", "constant-velocity prior"),
                                    (gt, "o-", "gt", "ground truth"),
                                    (prelim, "s-", "prelim", "preliminary P(0)"),
                                    (refined, "^-", "refined", "refined plan")):
        if traj is not None:
            _line(ax, traj, style, COLORS[key], label, lw=1.2)
    if grid is not None:
        bev_axes(ax, grid, title)
    else:
        _zoom(ax, title)
    ego_marker(ax)
    if legend:
        ax.legend(loc="best", fontsize=7)
    return ax.figure


def _zoom(ax, title):
    """Forward-up limits around what is drawn, with equal metres and at least 20 m of width."""
    ax.relim()
    ax.autoscale_view()
    (y0, y1), (x0, x1) = ax.get_xlim(), ax.get_ylim()
    half = max(abs(y1 - y0), 20.0) / 2
    mid = (y0 + y1) / 2
    ax.set_xlim(mid + half, mid - half)
    ax.set_ylim(min(x0, -5.0), max(x1, 5.0))
    ax.set_aspect("equal", adjustable="box")
    ax.set_xlabel("y (m, left)")
    ax.set_ylabel("x (m, forward)")
    if title:
        ax.set_title(title, fontsize=9)


def mode_scores(ax, logits, rho=None, selected=None):
    """Mode probabilities softmax(l_k) as bars (eq:mode_selection), with rho_k written on each bar."""
    l = as_numpy(logits).reshape(-1)
    p = np.exp(l - l.max())
    p /= p.sum()
    colors = [COLORS["refined"] if selected is not None and k == int(selected) else COLORS["modes"]
              for k in range(len(p))]
    ax.bar(np.arange(len(p)), p, color=colors)
    if rho is not None:
        for k, r in enumerate(as_numpy(rho).reshape(-1)):
            ax.text(k, p[k], f"rho={r:.2f}", ha="center", va="bottom", fontsize=7)
    ax.set_xticks(np.arange(len(p)))
    ax.set_xlabel("mode k")
    ax.set_ylabel("softmax(l_k)")
    ax.set_ylim(0, min(1.0, p.max() * 1.25 + 0.05))
    return ax.figure


def horizon_profile(ax, values, dt: float = 0.5, labels=None, ylabel: str = "metres"):
    """Per-horizon curves (T,) or (N, T) against time tau dt (s), e.g. residual bounds s h^gamma."""
    v = as_numpy(values)
    v = v[None] if v.ndim == 1 else v
    t = dt * np.arange(1, v.shape[-1] + 1)
    for k, row in enumerate(v):
        ax.plot(t, row, "o-", ms=3, label=None if labels is None else labels[k])
    ax.set_xlabel("horizon (s)")
    ax.set_ylabel(ylabel)
    if labels is not None:
        ax.legend(fontsize=7)
    return ax.figure


def command_plan_figure(out: dict, gt=None, title: str = "") -> Figure:
    """One sample's K candidates, plans and mode scores (Eq. 17-20, 37), from a one-sample forward pass.

    Args:
        out: the model's outputs for a batch of one (modes, mode_logits, mode_index, rho, cv_prior,
            traj_prelim, traj). gt: (T, 2) the logged future. title: the condition, e.g. the command.
    """
    fig = Figure(figsize=(9.5, 4.4))
    ax = fig.subplots(1, 2, gridspec_kw={"width_ratios": [1.3, 1]})
    k = int(out["mode_index"][0])
    trajectories(ax[0], gt=gt, prelim=out["traj_prelim"][0], refined=out["traj"][0], modes=out["modes"][0],
                 cv_prior=out["cv_prior"][0], selected=k, title=title)
    mode_scores(ax[1], out["mode_logits"][0], out["rho"][0], selected=k)
    ax[1].set_title(f"mode scores: k* = {k}", fontsize=9)
    fig.tight_layout()
    return fig


def mode_split_figure(modes, cv_prior, scaled_prior, rho_k: float, k: int,
                      selected: int | None = None) -> Figure:
    """All candidates, the prior part rho_k p^cv of candidate k and candidate k (eq:trajectory_candidate).

    Args:
        modes: (K, T, 2) candidates. cv_prior: (T, 2) p^cv. scaled_prior: (T, 2) rho_k p^cv.
        rho_k: its factor.
    """
    fig = Figure(figsize=(4.6, 4.6))
    ax = fig.subplots()
    trajectories(ax, modes=modes, selected=selected, cv_prior=cv_prior, legend=False)
    _line(ax, scaled_prior, ":", "k", f"rho_k p_cv (rho = {rho_k:.2f})", lw=1.5)
    _line(ax, as_numpy(modes)[k], "o-", COLORS["refined"], f"candidate {k}", lw=1.8)
    ax.legend(fontsize=7, loc="best")
    fig.tight_layout()
    return fig


def refinement_panel(ax, prelim, refined, grid, *, occ=None, gt=None, alt=None,
                     alt_label: str = "alternative", margin: float = 6.0, title: str | None = None):
    """Preliminary and refined plans over a predicted occupancy, zoomed to the plans.

    Args:
        prelim, refined: (T, 2) metres. gt, alt: optional (T, 2) (truth; another refined plan, dashed).
        occ: optional (X, Y) probabilities drawn underneath.
        margin: metres of room around the drawn waypoints.
    """
    if occ is not None:
        occupancy_panel(ax, occ, grid)
    trajectories(ax, gt=gt, prelim=prelim, refined=refined, grid=grid, title=title, legend=False)
    if alt is not None:
        _line(ax, alt, "v--", "tab:purple", alt_label, lw=1.2)
    pts = np.vstack([np.zeros((1, 2))] + [as_numpy(p).reshape(-1, 2) for p in (prelim, refined, gt, alt)
                                          if p is not None])
    lo, hi = pts.min(0) - margin, pts.max(0) + margin
    zoom_bev(ax, (lo[0] + hi[0]) / 2, (lo[1] + hi[1]) / 2, max(hi - lo) / 2)
    ax.legend(loc="best", fontsize=7)
    return ax.figure


def correction_profile(ax, delta, bound=None, dt: float = 0.5):
    """Refinement correction Delta p_tau (T, 2) per axis against the horizon, with +-bound (T, 2) dashed."""
    d = as_numpy(delta).reshape(-1, 2)
    t = dt * np.arange(1, len(d) + 1)
    for k, (name, color) in enumerate((("dx (forward)", "tab:red"), ("dy (left)", "tab:blue"))):
        ax.plot(t, d[:, k], "o-", ms=3, color=color, label=name)
        if bound is not None:
            b = as_numpy(bound).reshape(-1, 2)[:, k]
            ax.plot(t, b, "--", color=color, lw=0.8, label=f"+-s_ref h^gamma_r ({name[:2]})")
            ax.plot(t, -b, "--", color=color, lw=0.8)
    ax.axhline(0.0, color="k", lw=0.5)
    ax.set_xlabel("horizon (s)")
    ax.set_ylabel("correction (m)")
    ax.legend(fontsize=7)
    return ax.figure


def refinement_correction_figure(prelim, refined, occ, delta, bound, grid, title: str,
                                 dt: float = 0.5) -> Figure:
    """:func:`refinement_panel` of a plan over occupancy ``occ`` (X, Y), beside :func:`correction_profile`.

    Args:
        prelim, refined, delta: (T, 2) metres. bound: (T, 2) the correction bound, metres.
    """
    fig = Figure(figsize=(10.0, 4.6))
    ax = fig.subplots(1, 2)
    refinement_panel(ax[0], prelim, refined, grid, occ=occ, title=title)
    correction_profile(ax[1], delta, bound, dt)
    fig.tight_layout()
    return fig
