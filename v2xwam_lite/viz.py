"""Figures of BEV maps, point clouds, trajectories, occupancy, flow, messages and reliability.

Every function draws into a matplotlib Axes (or an array of Axes) it is given and returns
the Figure, so a notebook cell reads ``fig, ax = plt.subplots(); viz.bev_image(ax, ...)``.

BEV panels are drawn forward-up, as a driver sees the road: the ego x axis (forward) points
up the page and the y axis (left) points to the left. Data coordinates of a BEV Axes are
therefore ``(y, x)`` in metres with the horizontal axis inverted (``xlim = (y_max, y_min)``);
:func:`bev_axes` sets this up and :func:`bev_image` is the one place that draws a
``(nx, ny)`` array (row i along x, column j along y, DESIGN.md section 3) onto it, with the
metric extent taken from :class:`~v2xwam_lite.geometry.BEVGrid`.
"""
from __future__ import annotations

import numpy as np
import torch
from matplotlib.animation import PillowWriter
from matplotlib.figure import Figure
from matplotlib.patches import Polygon

from .data.pair import temporal_confidence
from .geometry import EGO_LENGTH, EGO_WIDTH, BEVGrid, box_corners_2d
from .model.world import adaptive_deadzone, flow_shrinkage

COLORS = {"gt": "tab:green", "prelim": "tab:orange", "refined": "tab:red", "cv": "0.35",
          "modes": "tab:blue", "ego": "tab:blue", "infra": "tab:red"}
BEV_CHANNEL_NAMES = ("occupancy", "max height", "density")


# --------------------------------------------------------------------------- basics
def as_numpy(x) -> np.ndarray:
    """A tensor (any device, with or without grad) or array-like as a float64 numpy array."""
    if isinstance(x, torch.Tensor):
        return x.detach().float().cpu().numpy().astype(np.float64)
    return np.asarray(x, dtype=np.float64)


def _figure(ax):
    """The Figure of an Axes or of the first Axes of an array of Axes."""
    first = np.asarray(ax, dtype=object).flat[0]
    return first.figure


def _grid(grid) -> BEVGrid:
    return grid if isinstance(grid, BEVGrid) else BEVGrid(grid)


def bev_extent(grid) -> tuple[float, float, float, float]:
    """imshow ``extent`` (left, right, bottom, top) of a BEV array in data coordinates (y, x), metres."""
    g = _grid(grid)
    return (g.y_min, g.y_max, g.x_min, g.x_max)


def bev_axes(ax, grid, title: str | None = None, labels: bool = True):
    """Make ``ax`` a forward-up BEV Axes: x (forward) up, y (left) to the left, equal metres.

    Returns:
        the Figure.
    """
    g = _grid(grid)
    ax.set_xlim(g.y_max, g.y_min)  # +y (left) on the left
    ax.set_ylim(g.x_min, g.x_max)  # +x (forward) up
    ax.set_aspect("equal")
    if labels:
        ax.set_xlabel("y (m, left)")
        ax.set_ylabel("x (m, forward)")
    if title:
        ax.set_title(title, fontsize=9)
    return ax.figure


def bev_image(ax, values, grid, *, cmap: str = "viridis", vmin=None, vmax=None, alpha=None,
              title: str | None = None, colorbar: bool = False, label: str | None = None,
              labels: bool = True):
    """Draw any BEV map indexed ``[i, j]`` (i along x, j along y) forward-up with its metric extent.

    The map may be coarser than the grid (a 64 x 64 feature map over the same area): its
    cells are stretched over the grid's metric extent.

    Args:
        ax: matplotlib Axes.
        values: (nx', ny') array or tensor covering the grid's area.
        grid: BEVGrid or GridConfig giving the metric extent.
        alpha: scalar or (nx', ny') array of opacities.
        colorbar: add a colour bar labelled ``label``.
    Returns:
        the Figure.
    """
    a = as_numpy(values)
    if a.ndim != 2:
        raise ValueError(f"bev_image: values must be a 2-D (nx, ny) map, got shape {a.shape}")
    alpha = as_numpy(alpha) if alpha is not None and not np.isscalar(alpha) else alpha
    im = ax.imshow(a, origin="lower", extent=bev_extent(grid), cmap=cmap, vmin=vmin, vmax=vmax,
                   alpha=alpha, interpolation="nearest")
    bev_axes(ax, grid, title, labels)
    if colorbar:
        ax.figure.colorbar(im, ax=ax, fraction=0.046, pad=0.04, label=label)
    return ax.figure


def ego_marker(ax, color: str = "k"):
    """Outline of the ego footprint (4.084 x 1.85 m) at the origin, heading +x."""
    boxes_bev(ax, np.array([[0.0, 0.0, EGO_LENGTH, EGO_WIDTH, 0.0]]), color=color, lw=1.2)
    return ax.figure


def boxes_bev(ax, boxes, color: str = "k", lw: float = 0.8, fill: bool = False, label: str | None = None,
              ls: str = "-"):
    """Oriented boxes (N, 5) x, y, length, width, yaw (ego frame, metres) as outlines (line style ``ls``)."""
    b = as_numpy(boxes).reshape(-1, 5)
    corners = box_corners_2d(b[:, 0], b[:, 1], b[:, 2], b[:, 3], b[:, 4])  # (N, 4, 2)
    for k, c in enumerate(corners):
        ax.add_patch(Polygon(c[:, ::-1], closed=True, fill=fill, edgecolor=color, facecolor=color,
                             lw=lw, ls=ls, alpha=0.9, label=label if k == 0 else None))
    return ax.figure


def pose_arrow(ax, x: float, y: float, yaw: float, length: float = 8.0, color: str = "tab:red",
               label: str | None = None):
    """A sensor pose in the ego frame: a star at (x, y) and an arrow along its heading ``yaw`` (rad)."""
    ax.plot([y], [x], "*", color=color, ms=12, label=label)
    ax.annotate("", xy=(y + length * np.sin(yaw), x + length * np.cos(yaw)), xytext=(y, x),
                arrowprops={"arrowstyle": "->", "color": color, "lw": 1.5})
    return ax.figure


def bev_overlay(ax, ego, infra, grid, title: str | None = None):
    """Two binary BEV maps (X, Y) as one colour image: ego blue, roadside red, both magenta."""
    e, i = (np.clip(as_numpy(m), 0, 1) for m in (ego, infra))
    rgb = np.stack([1 - e * (1 - i) * 0.85, 1 - np.maximum(e, i) * 0.85,
                    1 - i * (1 - e) * 0.85], -1)  # (X, Y, 3)
    ax.imshow(np.clip(rgb, 0, 1), origin="lower", extent=bev_extent(grid), interpolation="nearest")
    bev_axes(ax, grid, title)
    return ax.figure


# --------------------------------------------------------------------------- inputs
def camera_image(ax, image, title: str | None = None):
    """An image given as (3, H, W) in [0, 1] (a sample's ``img_ego``) or (H, W, 3) uint8."""
    a = as_numpy(image)
    if a.ndim == 3 and a.shape[0] == 3 and a.shape[-1] != 3:
        a = a.transpose(1, 2, 0)
    if a.max() > 1.0:
        a = a / 255.0
    ax.imshow(np.clip(a, 0.0, 1.0))
    ax.set_axis_off()
    if title:
        ax.set_title(title, fontsize=9)
    return ax.figure


def _subsample(points: np.ndarray, max_points: int, seed: int) -> np.ndarray:
    if len(points) <= max_points:
        return points
    keep = np.random.default_rng(seed).choice(len(points), max_points, replace=False)
    return points[np.sort(keep)]


def points_bev(ax, ego_points, infra_points=None, grid=None, *, size: float = 0.4,
               max_points: int = 20000, seed: int = 0, title: str | None = None):
    """Scatter of ego and infrastructure LiDAR points in the ego frame, coloured by agent.

    Args:
        ego_points, infra_points: (N, >=2) x, y (metres, ego frame); extra columns ignored.
        grid: BEV grid for the axis limits (default the paper grid).
        max_points: each cloud is subsampled (seeded) to at most this many points.
    Returns:
        the Figure.
    """
    g = _grid(grid) if grid is not None else BEVGrid()
    clouds = [("ego vehicle", ego_points, COLORS["ego"]), ("roadside unit", infra_points, COLORS["infra"])]
    for k, (name, pts, color) in enumerate(clouds):
        if pts is None:
            continue
        p = _subsample(as_numpy(pts), max_points, seed + k)
        ax.scatter(p[:, 1], p[:, 0], s=size, c=color, linewidths=0, label=name, alpha=0.6)
    bev_axes(ax, g, title)
    ego_marker(ax)
    ax.legend(loc="lower right", fontsize=7, markerscale=12)
    return ax.figure


def bev_channels(axes, bev, grid):
    """The three LiDAR BEV channels (3, X, Y) of one frame side by side (three Axes)."""
    b = as_numpy(bev)
    for ax, channel, name in zip(np.asarray(axes).flat, b, BEV_CHANNEL_NAMES):
        bev_image(ax, channel, grid, cmap="magma", vmin=0, vmax=1, title=name, labels=False)
    return _figure(axes)


def bev_history(axes, bev, grid, channel: int = 0):
    """BEV history (H, 3, X, Y) in row 0 and its consecutive differences in row 1 (eq:bev_difference).

    Args:
        axes: (2, H) array of Axes; the first difference panel (no predecessor) is switched off.
        bev: (H, 3, X, Y) history, oldest first.
        channel: which BEV channel to show.
    """
    b = as_numpy(bev)[:, channel]  # (H, X, Y)
    axes = np.asarray(axes).reshape(2, -1)
    name = lambda k: f"B[t-{k}]" if k else "B[t]"  # noqa: E731  k frames before now
    for j in range(b.shape[0]):
        ago = b.shape[0] - 1 - j
        bev_image(axes[0, j], b[j], grid, cmap="magma", vmin=0, vmax=1, title=name(ago), labels=False)
        if j == 0:
            axes[1, j].set_axis_off()
            continue
        bev_image(axes[1, j], b[j] - b[j - 1], grid, cmap="RdBu_r", vmin=-1, vmax=1,
                  title=f"dB = {name(ago)} - {name(ago + 1)}", labels=False)
    return _figure(axes)


# --------------------------------------------------------------------------- plans
def _line(ax, traj, style: str, color: str, label: str | None, **kw):
    p = as_numpy(traj).reshape(-1, 2)
    p = np.vstack([np.zeros((1, 2)), p])  # start at the ego origin
    ax.plot(p[:, 1], p[:, 0], style, color=color, label=label, ms=3, **kw)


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


# --------------------------------------------------------------------------- world
def occupancy_legend(ax, threshold: float = 0.30, gt: bool = True, loc: str = "lower right"):
    """The standard occupancy legend: predicted probability (shade), its threshold contour, truth."""
    from matplotlib.lines import Line2D
    from matplotlib.patches import Patch

    handles = [Patch(facecolor="tab:red", alpha=0.6, label="predicted O (shade = probability)"),
               Line2D([], [], color="k", lw=0.8, label=f"O = {threshold:.2f} contour")]
    if gt:
        handles.append(Line2D([], [], color="tab:blue", lw=1.0, label="ground truth"))
    ax.legend(handles=handles, loc=loc, fontsize=7, framealpha=0.85)
    return ax.figure


def occupancy_panel(ax, occ, grid, gt=None, threshold: float = 0.30, title: str | None = None,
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
               title: str | None = None, scale: float = 1.0):
    """Flow (2, X, Y) in metres (dx, dy) as arrows, forward-up, on every ``stride``-th cell.

    Args:
        flow: (2, X, Y) metric flow, metres per step.
        mask: optional (X, Y) bool: cells to draw; otherwise cells with norm > ``min_norm``.
        background: optional (X, Y) map drawn underneath (e.g. occupancy).
        scale: arrow length in metres per metre of flow (1: arrows show the true displacement).
    """
    g = _grid(grid)
    f = as_numpy(flow)
    if background is not None:
        bev_image(ax, background, g, cmap="Greys", vmin=0, vmax=1)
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


# --------------------------------------------------------------------------- communication and fusion
def message_channels(axes, message, grid, channels=None, cmap: str = "RdBu_r", symmetric: bool = True):
    """Channels of a message (C, H_m, W_m) as forward-up BEV panels over the grid's area.

    Args:
        axes: array of Axes; one channel per Axes (extra Axes are switched off).
        message: (C, H_m, W_m) array or tensor (float, or int8 codes).
        channels: which channels to show (default the first ``len(axes)``).
        symmetric: colour limits +-max|channel| so that zero is white.
    """
    m = as_numpy(message)
    flat = list(np.asarray(axes).flat)
    chans = list(channels) if channels is not None else list(range(min(len(flat), m.shape[0])))
    for ax in flat[len(chans):]:
        ax.set_axis_off()
    for ax, c in zip(flat, chans):
        lim = max(np.abs(m[c]).max(), 1e-12) if symmetric else None
        bev_image(ax, m[c], grid, cmap=cmap, vmin=-lim if symmetric else None, vmax=lim, title=f"channel {c}",
                  labels=False)
        ax.set_xticks([])
        ax.set_yticks([])
    return _figure(axes)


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


def rate_distortion_plot(ax, points, current=None, dense_bytes: float | None = None):
    """Reconstruction error against bytes per second, one line per bit width.

    Args:
        points: iterable of dicts with keys bits, channels, bytes_per_s, rel_error (as made by
            :func:`v2xwam_lite.widgets.rate_distortion_table`).
        current: optional dict of the same form, highlighted.
        dense_bytes: bytes per second of the dense float32 message, drawn as a vertical line.
    """
    rows = list(points)
    for bits in sorted({r["bits"] for r in rows}):
        sel = sorted((r for r in rows if r["bits"] == bits), key=lambda r: r["bytes_per_s"])
        ax.plot([r["bytes_per_s"] for r in sel], [r["rel_error"] for r in sel], "o-", ms=3,
                label=f"{bits} bit")
    if current is not None:
        ax.plot([current["bytes_per_s"]], [current["rel_error"]], "k*", ms=12, label="selected")
    if dense_bytes is not None:
        ax.axvline(dense_bytes, color="0.4", ls="--", lw=1)
        ax.annotate("dense float32", (dense_bytes, 0.5), fontsize=7, rotation=90, ha="right",
                    xycoords=("data", "axes fraction"))
    ax.set_xscale("log")
    ax.set_xlabel("bytes per second")
    ax.set_ylabel("relative reconstruction error")
    ax.legend(fontsize=7, ncol=2)
    return ax.figure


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


# --------------------------------------------------------------------------- space-time corridor (Sec. 4.5.2)
def corridor_outline(ax, corridor, color: str = "tab:orange", label: str | None = "corridor"):
    """A :class:`~v2xwam_lite.corridor.Corridor` on a forward-up BEV Axes: outline and lane direction."""
    p = np.vstack([corridor.polygon(), corridor.polygon()[:1]])            # (5, 2) x, y
    ax.plot(p[:, 1], p[:, 0], "-", color=color, lw=1.2, label=label)
    tip = corridor.origin + 8.0 * corridor.tangent
    ax.annotate("", xy=(tip[1], tip[0]), xytext=(corridor.origin[1], corridor.origin[0]),
                arrowprops={"arrowstyle": "->", "color": color, "lw": 1.5})
    return ax.figure


def outline_segments(mask, x_edges, y_edges) -> list:
    """Boundary segments of the True cells of a (rows, cols) mask drawn on edges (cols + 1,), (rows + 1,)."""
    g = np.pad(np.asarray(mask, dtype=bool), 1)                            # False border
    core, segs = g[1:-1, 1:-1], []
    for di, dj in ((1, 0), (-1, 0), (0, -1), (0, 1)):                      # above, below, left, right
        free = ~g[1 + di:g.shape[0] - 1 + di, 1 + dj:g.shape[1] - 1 + dj]
        for i, j in zip(*np.nonzero(core & free)):
            if di:
                y = y_edges[i + (di > 0)]
                segs.append([(x_edges[j], y), (x_edges[j + 1], y)])
            else:
                x = x_edges[j + (dj > 0)]
                segs.append([(x, y_edges[i]), (x, y_edges[i + 1])])
    return segs


def spacetime_panel(ax, view, values=None, title: str | None = None, vmax: float = 1.0, cmap: str = "Blues",
                    colorbar: bool = True):
    """A space-time image (steps, bins): signed distance along the corridor vs horizon (Fig. 5).

    Colour is the maximum predicted occupancy per bin; true occupied bins are outlined in red;
    bins outside the grid are grey.

    Args:
        view: a :class:`~v2xwam_lite.corridor.SpaceTimeSlice` (edges, times, ground truth).
        values: (S, n_bins) image to colour (default ``view.pred``).
    """
    from matplotlib import colormaps
    from matplotlib.collections import LineCollection

    v = as_numpy(view.pred if values is None else values)
    edges, dt = view.corridor.bin_edges(view.bin_m), view.step_dt
    t_edges = np.append(view.times - dt / 2, view.times[-1] + dt / 2)
    shown = np.ma.masked_where(np.broadcast_to(view.cells[None] == 0, v.shape), v)
    im = ax.pcolormesh(edges, t_edges, shown, cmap=colormaps[cmap].with_extremes(bad="0.8"), vmin=0.0,
                       vmax=vmax, shading="flat")
    if view.gt is not None and view.gt.any():
        ax.add_collection(LineCollection(outline_segments(view.gt, edges, t_edges), colors="tab:red",
                                         linewidths=1.2))
    ax.set_xlabel("signed distance along the lane s (m)")
    ax.set_ylabel("horizon (s)")
    ax.set_yticks(view.times)
    if title:
        ax.set_title(title, fontsize=9)
    if colorbar:
        ax.figure.colorbar(im, ax=ax, fraction=0.046, pad=0.04, label="max occupancy in bin")
    return ax.figure


# --------------------------------------------------------------- world model, transport, refinement, training
def zoom_bev(ax, x: float, y: float, radius: float):
    """Forward-up limits of a BEV Axes on the square of half-size ``radius`` metres around (x, y).

    (x, y) is in the ego frame.
    """
    ax.set_xlim(y + radius, y - radius)  # +y (left) on the left
    ax.set_ylim(x - radius, x + radius)
    return ax.figure


def occupied_cells(occ, gt=None, threshold: float = 0.30) -> np.ndarray:
    """(X, Y) bool: cells predicted occupied (``occ`` above ``threshold``) or truly occupied (``gt``)."""
    cells = as_numpy(occ) > threshold
    return cells if gt is None else cells | (as_numpy(gt) > 0.5)


def zoom_to_cells(ax, mask, grid, margin: float = 6.0, min_radius: float = 12.0, include_ego: bool = True):
    """Zoom a BEV Axes onto the cells of ``mask`` (X, Y), so small actors fill the panel.

    The view is the square around the cells' bounding box (and the ego at the origin, with
    ``include_ego``) grown by ``margin`` metres, at least ``min_radius`` metres in half-size; with no
    cell set the Axes is left as it is. Returns the Figure.
    """
    g = _grid(grid)
    m = as_numpy(mask) > 0.5
    if not m.any():
        return ax.figure
    cx, cy = g.cell_centers_np()
    xs, ys = list(cx[m]), list(cy[m])
    if include_ego:
        xs, ys = xs + [0.0], ys + [0.0]
    x0, x1, y0, y1 = min(xs), max(xs), min(ys), max(ys)
    radius = max((x1 - x0) / 2, (y1 - y0) / 2) + margin
    return zoom_bev(ax, (x0 + x1) / 2, (y0 + y1) / 2, max(radius, min_radius))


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


LOSS_GROUPS = {"plan": ("plan_best", "plan_top", "plan_mode", "plan_act", "reg_tail", "reg_prog",
                        "reg_smooth", "reg_div"),
               "safe": ("safe_col", "safe_road"), "occ": ("occ_final", "occ_direct", "occ_present"),
               "flow": ("flow_reg", "flow_motion", "flow_bg")}
LOSS_COLORS = {"plan": "tab:red", "safe": "tab:orange", "occ": "tab:blue", "flow": "tab:purple"}


def loss_contributions(parts: dict, world: float = 1.0, flow: float = 2.0) -> dict:
    """Each ``total_loss`` leaf part's contribution to the total: occupancy parts times lambda_world,
    flow parts times lambda_world lambda_flow (eq:world_loss, eq:total_loss); the values sum to the total."""
    factor = {"plan": 1.0, "safe": 1.0, "occ": world, "flow": world * flow}
    return {k: factor[g] * float(parts[k]) for g, keys in LOSS_GROUPS.items() for k in keys}


def loss_parts(ax, parts: dict, world: float = 1.0, flow: float = 2.0, log: bool = True):
    """Horizontal bars of every leaf loss part's contribution to the total, coloured by group.

    Args:
        parts: the parts dict of :func:`v2xwam_lite.losses.total_loss` (tensors or floats).
        world, flow: lambda_world and lambda_flow (LossWeights.world, LossWeights.flow).
        log: logarithmic axis (the parts span several orders of magnitude).
    """
    contrib = loss_contributions(parts, world, flow)
    names = list(contrib)[::-1]  # first part on top
    group = {k: g for g, keys in LOSS_GROUPS.items() for k in keys}
    values = [max(contrib[k], 1e-6) for k in names] if log else [contrib[k] for k in names]
    ax.barh(np.arange(len(names)), values, color=[LOSS_COLORS[group[k]] for k in names])
    ax.set_yticks(np.arange(len(names)))
    ax.set_yticklabels(names, fontsize=7)
    if log:
        ax.set_xscale("log")
    ax.set_xlabel("contribution to the total loss")
    return ax.figure


def training_curves(ax, rows, keys=("loss",), log: bool = False):
    """Logged training values against the optimizer step, one line per key.

    Args:
        rows: dicts with a ``step`` key (``Trainer.train_log.rows()``, the run's ``train_log.jsonl``).
        keys: logged names to draw (e.g. "loss", "plan", "world").
    """
    steps = [r["step"] for r in rows]
    for k in keys:
        ax.plot(steps, [r[k] for r in rows], "o-", ms=2.5, lw=1, label=k)
    ax.set_xlabel("optimizer step")
    ax.set_ylabel("loss")
    if log:
        ax.set_yscale("log")
    ax.legend(fontsize=7)
    return ax.figure


# --------------------------------------------------------------------------- evaluation figures
COMMAND_NAMES = {0: "straight", 1: "left turn", 2: "right turn", 3: "stop"}


def plot_plan_and_occupancy(ax, sample: dict, outputs: dict, grid, step: int = 6, dt: float = 0.5):
    """BEV of one sample: drivable area, predicted and true occupancy at ``step``, planned vs true path.

    Forward (+x) points up and +y (left) to the left, as a driver sees it.

    Args:
        ax: a matplotlib Axes.
        sample: one sample of the batch contract (no batch dim): drivable (1, X, Y), occ (T, X, Y),
            traj (T, 2), traj_valid (T,), command ().
        outputs: the model outputs of that sample (no batch dim): occ (T, X, Y), traj (T, 2).
        grid: the BEVGrid.
        step: 1-based horizon step to show (default 6: 3 s at dt = 0.5 s). dt: seconds per step.
    """
    ext = (grid.y_min, grid.y_max, grid.x_min, grid.x_max)
    show = dict(origin="lower", extent=ext, aspect="equal", interpolation="nearest")
    ax.imshow(sample["drivable"][0].cpu().numpy(), cmap="Greys", vmin=0, vmax=3, **show)
    occ = outputs["occ"][step - 1].detach().float().cpu().numpy()  # (X, Y) probabilities
    ax.imshow(occ, cmap="Reds", alpha=0.8 * occ.clip(0, 1), vmin=0, vmax=1, **show)  # faint where unlikely
    gt_occ = sample["occ"][step - 1].cpu().numpy()
    if gt_occ.max() > 0.5:  # true occupancy as an outline
        cx, cy = grid.cell_centers_np()
        ax.contour(cy, cx, gt_occ, levels=[0.5], colors="tab:blue", linewidths=0.8)
    valid = sample["traj_valid"].bool().cpu().numpy()
    gt, plan = sample["traj"].cpu().numpy()[valid], outputs["traj"].detach().float().cpu().numpy()
    ax.plot(gt[:, 1], gt[:, 0], "o-", color="tab:green", ms=3, label="ground truth")
    ax.plot(plan[:, 1], plan[:, 0], "o-", color="tab:red", ms=3, label="planned")
    ax.plot([0], [0], "ks", ms=5)
    ax.set_xlim(grid.y_max, grid.y_min)  # +y (left) on the left
    ax.set_ylim(grid.x_min, grid.x_max)
    ax.set_xlabel("y (m, left)")
    ax.set_ylabel("x (m, forward)")
    command = COMMAND_NAMES.get(int(sample["command"]), "?")
    ax.set_title(f"{command}: occupancy at {step * dt:g} s", fontsize=9)
    ax.legend(loc="lower right", fontsize=7)
    return ax.figure


def qualitative_figure(rows, grid, step: int = 6, dt: float = 0.5) -> Figure:
    """Rows of :func:`plot_plan_and_occupancy` panels, one row per model, like the paper's Fig. 4.

    Args:
        rows: [(label, panels)]: ``panels`` as :func:`v2xwam_lite.evaluate.qualitative_panels`
            returns them, ``label`` (e.g. the model's name) heads each panel of its row ("" for none).
        grid: the BEVGrid. step, dt: as in :func:`plot_plan_and_occupancy`.
    """
    ncols = max(len(p) for _, p in rows)
    fig = Figure(figsize=(4.2 * ncols, 5.0 * len(rows)))  # no pyplot state: nothing is shown or kept open
    axes = fig.subplots(len(rows), ncols, squeeze=False)
    for ax_row, (label, panels) in zip(axes, rows):
        for ax, (sample, outputs, note) in zip(ax_row, panels):
            plot_plan_and_occupancy(ax, sample, outputs, grid, step=step, dt=dt)
            ax.set_title((f"{label}\n" if label else "") + ax.get_title() + note, fontsize=9)
        for ax in ax_row[len(panels):]:
            ax.set_visible(False)
    fig.tight_layout()
    return fig


def save_qualitative_figure(panels, grid, path, step: int = 6, dt: float = 0.5, rows=None):
    """:func:`qualitative_figure` of one row of panels (or of ``rows``), written as a PNG.

    Args:
        panels: [(sample, outputs, note)] of :func:`v2xwam_lite.evaluate.qualitative_panels`; the
            note is appended to the panel's title.
        grid: the BEVGrid. step, dt: as in :func:`plot_plan_and_occupancy`.
        path: PNG file to write.
        rows: instead of ``panels``, [(label, panels)] drawn one row each.
    Returns:
        ``path``, or None (nothing written) when there is no panel.
    """
    rows = rows if rows is not None else [("", panels)]
    rows = [(label, p) for label, p in rows if p]
    if not rows:
        return None
    qualitative_figure(rows, grid, step=step, dt=dt).savefig(path, dpi=110)
    return path


FAULT_PANELS = (("delay (s)", ("delay", "delay_hidden")), ("calibration error (m)", ("calib_m",)),
                ("calibration error (deg)", ("calib_deg",)))
FAULT_METRICS = (("l2_avg", "L2 avg (m)"), ("iou_avg", "occupied IoU avg (%)"))
FAULT_LABELS = {"delay": r"delay ($\kappa_t$ falls)", "delay_hidden": r"delay, hidden ($\kappa_t$ clean)"}


def fault_curves(axes, curves: dict):
    """L2 (avg, m) and occupied IoU (avg, %) against message delay and calibration error.

    Panels (columns): delay (flagged: kappa_t falls; hidden: it does not), translation error
    (m) and rotation error (deg); rows: L2, IoU. The ego-only level is a dashed horizontal
    line in every panel. The value axes start at zero, so a small change looks small.

    Args:
        axes: (2, 3) array of Axes.
        curves: :func:`v2xwam_lite.faults.fault_curves` of a fault evaluation: ``series[key][kind]``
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


def sizing_figure(runs: list[dict]):
    """A new Figure of a sizing study at fixed compute (``benchmarks/sizing.py`` results).

    Left: the joint validation criterion against training hours (step x calibrated step time),
    one line per run, colour by width, line style by seed. Middle and right: L2 and IoU at the
    last validation against the width, one dot per seed.
    """
    fig = Figure(figsize=(13, 3.8))
    axes = fig.subplots(1, 3)
    widths = sorted({r["width"] for r in runs})
    colors = {w: f"C{i}" for i, w in enumerate(widths)}
    seeds = sorted({r["seed"] for r in runs})
    for r in runs:
        hours = [v["step"] * r["step_s"] / 3600 for v in r["val"]]
        style = ("-", "--", ":")[seeds.index(r["seed"]) % 3]
        axes[0].plot(hours, [v["criterion"] for v in r["val"]], "o", ls=style,
                     color=colors[r["width"]], ms=3, label=f"x{r['width']} seed {r['seed']}")
        for ax, key in ((axes[1], "l2_avg"), (axes[2], "iou_avg")):
            ax.plot(widths.index(r["width"]), r["val"][-1][key], "o", color=colors[r["width"]])
    axes[0].set_xlabel("training time (h, fixed budget)")
    axes[0].set_ylabel("joint criterion (lower is better)")
    axes[0].legend(fontsize=7)
    for ax, name in ((axes[1], "val L2 avg (m)"), (axes[2], "val IoU avg (%)")):
        ax.set_xticks(range(len(widths)))
        ax.set_xticklabels([f"x{w}" for w in widths])
        ax.set_xlabel("width of the narrow parts")
        ax.set_ylabel(name)
    fig.suptitle("Sizing at fixed compute (synthetic benchmark, not the paper's data)", fontsize=10)
    fig.tight_layout()
    return fig


# --------------------------------------------------------------------------- widget figures
# Each builds a fresh Figure (no pyplot state, so nothing leaks into later notebook cells) from
# values :mod:`v2xwam_lite.widgets` computes, and returns it.
def quantization_error_figure(channel, recon, grid, k: int, bits: int, table, point,
                              dense_bytes=None) -> Figure:
    """One message channel, its b-bit reconstruction and the error, beside the rate-distortion curves.

    Args:
        channel, recon: (H, W) channel k of C^i and of its reconstruction C_bar. grid: the message's grid.
        k: the channel's index. bits: b. table, point, dense_bytes: as :func:`rate_distortion_plot`.
    """
    c, r = as_numpy(channel), as_numpy(recon)
    fig = Figure(figsize=(11.0, 3.2))
    ax = fig.subplots(1, 4, gridspec_kw={"width_ratios": [1, 1, 1, 1.6]})
    lim = max(float(np.abs(c).max()), 1e-12)
    scale = dict(cmap="RdBu_r", vmin=-lim, vmax=lim, labels=False)
    bev_image(ax[0], c, grid, title=f"$\\mathbf{{C}}^i$ channel {k}", **scale)
    bev_image(ax[1], r, grid, title=f"{bits}-bit $\\bar{{\\mathbf{{C}}}}$", **scale)
    bev_image(ax[2], r - c, grid, cmap="RdBu_r", vmin=-lim / 8, vmax=lim / 8, title="error (x8 colour scale)",
              labels=False)
    rate_distortion_plot(ax[3], table, point, dense_bytes=dense_bytes)
    fig.tight_layout()
    return fig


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
    fig = Figure(figsize=(10.0, 4.6))
    ax = fig.subplots(1, 2)
    reliability_map(ax[0], reliability, grid, infra_xy,
                    title=f"$\\mathbf{{R}} = \\kappa\\,\\mathbf{{R}}_{{spa}}$ ({title})")
    occupancy_panel(ax[1], occ, grid, gt=gt, title=f"predicted occupancy at {step * dt:g} s", legend=False)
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


def running_example_panel(ax, example: dict, grid, *, occ=None, gt=None, plan=None, gt_traj=None,
                          step: int | None = None, title: str | None = None, threshold: float = 0.30,
                          dt: float = 0.5):
    """The running example in the ego frame: the roadside-only actor's boxes over the horizon, the ego's
    true path and plan, and optionally the predicted occupancy (X, Y) with its truth, zoomed on both.

    Args:
        example: ``notebooks.running_example``'s dict. occ, gt: (X, Y) at ``step``. plan, gt_traj: (T, 2).
        step: the future step drawn solid (default the closest approach); the others fade.
        dt: seconds per step.
    """
    g = _grid(grid)
    step = example["step"] if step is None else step
    if occ is not None:
        occupancy_panel(ax, occ, g, gt=gt, threshold=threshold, legend=False)
    else:
        bev_axes(ax, g)
    boxes = example["boxes"]
    for s, box in enumerate(boxes):
        if np.isnan(box[0]):
            continue
        if s == step:
            boxes_bev(ax, box[None], color="magenta", lw=1.8, label=f"roadside-only {example['type']}, "
                                                                  f"{s * dt:g} s")
        else:
            boxes_bev(ax, box[None], color="magenta", lw=0.6, ls=":" if s else "-",
                      label="its box now and at other steps" if s == 0 else None)
    if gt_traj is not None:
        _line(ax, gt_traj, "o-", COLORS["gt"], "ego, logged future", lw=1.0)
    if plan is not None:
        _line(ax, plan, "^-", COLORS["refined"], "refined plan", lw=1.2)
    ego_marker(ax)
    pts = np.vstack([boxes[~np.isnan(boxes[:, 0]), :2], np.zeros((1, 2))]
                    + ([as_numpy(gt_traj).reshape(-1, 2)] if gt_traj is not None else []))
    lo, hi = pts.min(0), pts.max(0)
    zoom_bev(ax, (lo[0] + hi[0]) / 2, (lo[1] + hi[1]) / 2, max(hi - lo) / 2 + 6.0)
    ax.legend(loc="lower left", fontsize=6, framealpha=0.85)
    if title:
        ax.set_title(title, fontsize=9)
    return ax.figure


def correlation_slice_figure(values, grid, di: int, dj: int) -> Figure:
    """One displacement slice K(x, delta) (h, w) of a correlation volume, delta = (di, dj) cells."""
    fig = Figure(figsize=(4.2, 4.2))
    ax = fig.subplots()
    bev_image(ax, values, grid, cmap="RdBu_r", vmin=-1, vmax=1, colorbar=True, label="cosine",
              title=f"K(x, delta = ({di}, {dj}) cells)")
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


def future_step_figure(occ, flow, grid, step: int, gt=None, background=None, dt: float = 0.5,
                       threshold: float = 0.30, plan=None) -> Figure:
    """The predicted world at one future step: occupancy (with the truth) and flow, zoomed on the actors.

    Args:
        occ: (X, Y) probabilities at that step. flow: (2, X, Y) metres moved in the step.
        step: 1-based future step (time ``step * dt``). gt: (X, Y) true occupancy (optional).
        background: (X, Y) map underneath (e.g. the drivable area). plan: (T, 2) refined plan,
            drawn up to the step.
    """
    o = as_numpy(occ)
    fig = Figure(figsize=(10.0, 4.8))
    ax = fig.subplots(1, 2)
    t = step * dt
    occupancy_panel(ax[0], o, grid, gt=gt, threshold=threshold, background=background,
                    title=f"occupancy $\\hat{{O}}_\\tau$ at {t:g} s", colorbar=True)
    flow_panel(ax[1], flow, grid, mask=o > threshold, stride=1, background=o,
               title=f"flow $\\hat{{V}}_\\tau$ at {t:g} s (m per {dt:g} s)")
    actors = occupied_cells(o, gt, threshold)
    for a in ax:
        if plan is not None:
            _line(a, as_numpy(plan)[:step], "o-", COLORS["refined"], "refined plan", lw=1.2)
        zoom_to_cells(a, actors, grid)
    fig.tight_layout()
    return fig


def corridor_bev(ax, lanes: dict, grid, corridor, gt, step: int, step_dt: float = 0.5, rsu_boxes=None):
    """Lanes (grey, the corridor's lane darker), the corridor, true occupancy at ``step``, RSU-only actors.

    Args:
        lanes: lane id -> (N, 2) centreline. gt: (T, X, Y) true occupancy. step: 1-based.
        rsu_boxes: (N, 5) actors only the roadside unit labels, drawn red.
    """
    g = _grid(grid)
    for name, line in lanes.items():
        strong = name == corridor.lane_id
        ax.plot(line[:, 1], line[:, 0], "-", color="0.3" if strong else "0.75", lw=1.4 if strong else 0.7)
    o = as_numpy(gt)[step - 1]
    if o.max() > 0.5:
        cx, cy = g.cell_centers_np()
        ax.contour(cy, cx, o, levels=[0.5], colors="tab:blue", linewidths=0.8)
    if rsu_boxes is not None and len(rsu_boxes):
        boxes_bev(ax, rsu_boxes, color="tab:red", lw=1.0, label="seen by the RSU only (now)")
    corridor_outline(ax, corridor)
    lane = corridor.lane_id or corridor.lane
    bev_axes(ax, g, f"lane {lane}; true occupancy at {step * step_dt:g} s (blue)")
    ego_marker(ax)
    ax.legend(loc="lower right", fontsize=6)
    return ax.figure


def corridor_row(axes, lanes: dict, grid, corridor, gt, step: int, view_muted, view_full, rsu_boxes=None,
                 step_dt: float = 0.5):
    """Three Axes: :func:`corridor_bev`, then the space-time slices with the message muted and full."""
    corridor_bev(axes[0], lanes, grid, corridor, gt, step, step_dt, rsu_boxes)
    spacetime_panel(axes[1], view_muted, title="roadside message muted in the world branch", colorbar=False)
    spacetime_panel(axes[2], view_full, title="full cooperative message")
    return _figure(axes)


def corridor_row_figure(lanes: dict, grid, corridor, gt, step: int, view_muted, view_full, rsu_boxes=None,
                        step_dt: float = 0.5) -> Figure:
    """:func:`corridor_row` in a new 1 x 3 Figure."""
    fig = Figure(figsize=(14.0, 4.2))
    axes = fig.subplots(1, 3, gridspec_kw={"width_ratios": [1.0, 1.25, 1.45]})
    corridor_row(axes, lanes, grid, corridor, gt, step, view_muted, view_full, rsu_boxes, step_dt)
    fig.tight_layout()
    return fig


def ablation_compare_figure(ref: dict, var: dict, reference: str, variant: str, diff, sample: dict, grid,
                            step: int, step_dt: float = 0.5) -> Figure:
    """Occupancy at ``step`` of a reference and a variant, their difference ``diff`` (X, Y), and the plans.

    Args:
        ref, var: single-sample outputs (occ (T, X, Y), traj, traj_prelim (T, 2)). sample: the dataset item.
    """
    fig = Figure(figsize=(14.0, 4.0))
    ax = fig.subplots(1, 4)
    for a, name, out in ((ax[0], reference, ref), (ax[1], variant, var)):
        occupancy_panel(a, out["occ"][step - 1], grid, gt=sample["occ"][step - 1],
                        background=sample["drivable"][0], title=f"{name}: occupancy at {step * step_dt:g} s")
    lim = max(float(np.abs(diff).max()), 1e-6)
    bev_image(ax[2], diff, grid, cmap="RdBu_r", vmin=-lim, vmax=lim, colorbar=True,
              title=f"{variant} minus {reference}")
    trajectories(ax[3], gt=sample["traj"], prelim=ref["traj_prelim"], refined=ref["traj"], legend=False,
                 title=f"plans: {reference} (red), {variant} (purple)")
    _line(ax[3], var["traj"], "v-", "tab:purple", f"{variant} refined", lw=1.2)
    ax[3].legend(fontsize=7, loc="best")
    fig.tight_layout()
    return fig


def ablation_changes_figure(verdicts: dict, paper_changes: dict, labels: dict, higher_is_better: dict,
                            title: str = "") -> Figure:
    """Each variant's change from the full model with its 95 % interval and seed margin, beside the paper's.

    One panel per metric, one row per variant, oriented so that right is worse than the full model
    (a higher-is-better metric is negated). Ours: a dot at the seed-mean change (filled where the
    paper's direction holds), a thick bar over the paired bootstrap interval, a pale band over
    ± the seed margin around zero. The paper's change: a grey diamond.

    Args:
        verdicts: ``ablate.directions`` ({variant: {metric: {"change", "interval", "margin", "holds"}}}).
        paper_changes: {variant: {metric: the paper's change, variant - full}}.
        labels: {metric: axis label}, in panel order. higher_is_better: {metric: bool}.
    """
    variants = list(verdicts)
    fig = Figure(figsize=(3.6 * len(labels) + 1.8, 0.5 * len(variants) + 1.6))
    axes = np.atleast_1d(fig.subplots(1, len(labels), sharey=True))
    y = np.arange(len(variants))
    for ax, (metric, label) in zip(axes, labels.items()):
        sign = -1.0 if higher_is_better[metric] else 1.0
        for i, v in enumerate(variants):
            d = verdicts[v][metric]
            ax.fill_betweenx([i - 0.3, i + 0.3], -d["margin"], d["margin"], color="0.88", lw=0)
            if d["interval"] is not None:
                lo, hi = sorted(sign * np.asarray(d["interval"], dtype=float))
                ax.plot([lo, hi], [i, i], color="tab:blue", lw=3, solid_capstyle="butt")
            face = "tab:blue" if d["holds"] else "white"
            ax.plot(sign * d["change"], i, "o", color="tab:blue", mfc=face, ms=6)
            ax.plot(sign * paper_changes[v][metric], i + 0.3, "D", color="0.45", ms=4)
        ax.axvline(0.0, color="k", lw=0.8)
        ax.set_xlabel(f"{label}: worse than full →")
        ax.grid(True, axis="x", alpha=0.3)
    axes[0].set_yticks(y, variants)
    axes[0].invert_yaxis()
    axes[0].plot([], [], "o", color="tab:blue", label="ours: direction holds")
    axes[0].plot([], [], "o", color="tab:blue", mfc="white", label="ours: does not hold")
    axes[0].plot([], [], color="tab:blue", lw=3, label="95 % paired bootstrap interval")
    axes[0].fill_between([], [], [], color="0.88", label="± seed margin")
    axes[0].plot([], [], "D", color="0.45", ms=4, label="paper (real data)")
    fig.legend(*axes[0].get_legend_handles_labels(), loc="lower center", ncol=5, fontsize=7, frameon=False)
    if title:
        fig.suptitle(title, fontsize=10)
    fig.tight_layout(rect=(0, 0.07, 1, 1))
    return fig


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
    fig = Figure(figsize=(13.0, 3.6))
    ax = fig.subplots(1, 4)
    bev_image(ax[0], motion_conf, grid, cmap="viridis", vmin=0, vmax=1, title="motion confidence m",
              labels=False)
    bev_image(ax[1], deadzone, grid, cmap="viridis", vmin=0, vmax=d_top, title="dead-zone d (m)",
              colorbar=True, labels=False)
    speed = dict(cmap="magma", vmin=0, vmax=vmax, labels=False)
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


def loss_share_figure(sums: dict, shares: dict, total: float, title: str) -> Figure:
    """Each loss group's share of the total and its contribution, as two bar charts.

    Args:
        sums, shares: group (plan, safe, occ, flow) -> contribution and fraction of ``total``.
    """
    fig = Figure(figsize=(8.0, 3.2))
    ax = fig.subplots(1, 2)
    colors = [LOSS_COLORS[g] for g in sums]
    ax[0].bar(list(sums), [shares[g] for g in sums], color=colors)
    ax[0].set_ylabel("share of the total")
    ax[0].set_ylim(0, 1)
    ax[0].set_title(title, fontsize=9)
    ax[1].bar(list(sums), list(sums.values()), color=colors)
    ax[1].set_ylabel("contribution to the total")
    ax[1].set_title(f"total {total:.3f}", fontsize=9)
    fig.tight_layout()
    return fig


# --------------------------------------------------------------------------- closed-loop replay
REPLAY_COLORS = {"ego": "tab:blue", "roadside": "tab:red", "none": "0.55"}
REPLAY_LABELS = {"none": "not seen", "ego": "seen by the ego LiDAR", "roadside": "seen only by the roadside"}


def closed_loop_frame(ax, frame: dict, grid, view=(-20.0, 60.0, -40.0, 40.0)):
    """One frame of a closed-loop replay in the ego frame, forward up.

    Draws the input's drivable area (grey), the predicted occupancy of the next 3 s (purple, its
    probability as opacity), the actors coloured by who sees them (filled red: only the roadside
    unit), the path driven so far and the plan the ego follows.

    Args:
        frame: a ``closedloop.replay_frame`` dict (t, plan, occ, drivable, boxes, seen, path, name,
            optional event).
        grid: the BEV grid of ``occ`` and ``drivable``.
        view: (x_min, x_max, y_min, y_max) metres shown.
    Returns:
        the Figure.
    """
    g = _grid(grid)
    if frame.get("drivable") is not None:
        bev_image(ax, frame["drivable"], g, cmap="Greys", vmin=0.0, vmax=4.0, labels=False)
    if frame.get("occ") is not None:
        occ = as_numpy(frame["occ"])
        bev_image(ax, occ, g, cmap="Purples", vmin=0.0, vmax=1.0, alpha=np.clip(occ, 0.0, 0.85), labels=False)
    bev_axes(ax, g, labels=False)
    boxes, seen = as_numpy(frame["boxes"]).reshape(-1, 5), np.asarray(frame["seen"])
    for kind in ("none", "ego", "roadside"):
        if (seen == kind).any():
            boxes_bev(ax, boxes[seen == kind], color=REPLAY_COLORS[kind], lw=1.0, fill=kind == "roadside",
                      label=REPLAY_LABELS[kind])
    path = as_numpy(frame["path"]).reshape(-1, 2)
    ax.plot(path[:, 1], path[:, 0], "-", color="0.25", lw=1.0, label="driven")
    if frame.get("plan") is not None:
        _line(ax, frame["plan"], "^-", COLORS["refined"], "plan", lw=1.2)
    ego_marker(ax)
    ax.set_xlim(view[3], view[2])
    ax.set_ylim(view[0], view[1])
    event = f" - {frame['event']}" if frame.get("event") else ""
    ax.set_title(f"{frame['name']}, t = {frame['t']:.1f} s{event}", fontsize=9)
    ax.legend(loc="lower left", fontsize=6)
    return ax.figure


def _replay_axes(n: int) -> tuple[Figure, np.ndarray]:
    """A figure of ``n`` side-by-side replay panels and its (n,) axes."""
    fig = Figure(figsize=(4.6 * n, 5.0))
    return fig, np.atleast_1d(fig.subplots(1, n))


def closed_loop_frame_figure(frames: list[dict], grid) -> Figure:
    """Side-by-side replay frames (e.g. the same scene with and without the roadside message)."""
    fig, axes = _replay_axes(len(frames))
    for ax, frame in zip(axes, frames):
        closed_loop_frame(ax, frame, grid)
    fig.tight_layout()
    return fig


def save_replay_gif(panels: list[list[dict]], grid, path, fps: float = 2.0, dpi: int = 80):
    """Write an animated GIF of closed-loop replays, one panel per episode (matplotlib's PillowWriter).

    Args:
        panels: per panel, its replay frames in time order; a shorter episode (one that ended in a
            collision) holds its last frame.
        fps: frames per second (2: real time at the 2 Hz keyframes).
    Returns:
        the path written.
    """
    fig, axes = _replay_axes(len(panels))
    writer = PillowWriter(fps=fps)
    with writer.saving(fig, str(path), dpi):
        for i in range(max(len(frames) for frames in panels)):
            for ax, frames in zip(axes, panels):
                ax.clear()
                closed_loop_frame(ax, frames[min(i, len(frames) - 1)], grid)
            fig.tight_layout()
            writer.grab_frame()
    return path
