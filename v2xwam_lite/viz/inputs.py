"""Figures of the inputs (Sec. 3.2.1) and of the roadside message (Sec. 3.2.2).

Camera images, LiDAR points and poses in the ego frame, the BEV channels and their temporal
differences, a slice of the motion correlation volume, the running example (the actor only the
roadside unit sees), and the message: its channels, their quantization error and the
rate-distortion curves.
"""
from __future__ import annotations

import numpy as np
from matplotlib.figure import Figure

from ..config import OCC_THRESHOLD
from ..geometry import BEVGrid
from .base import (
    COLORS,
    _figure,
    _grid,
    _line,
    as_numpy,
    bev_axes,
    bev_extent,
    bev_image,
    boxes_bev,
    ego_marker,
    zoom_bev,
)
from .world import occupancy_panel

# --------------------------------------------------------------------------- inputs (Sec. 3.2.1)
BEV_CHANNEL_NAMES = ("occupancy", "max height", "density")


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


def bev_channels(axes, bev, grid, colorbar: bool = True):
    """The three LiDAR BEV channels (3, X, Y) of one frame side by side (three Axes, metric axes), each
    with a colour bar in the channel's own unit."""
    b = as_numpy(bev)
    units = ("occupied (1) / empty (0)", "max height (z + 4 m) / 8 m", "density log(1+n) / log(1+n_ref)")
    for ax, channel, name, unit in zip(np.asarray(axes).flat, b, BEV_CHANNEL_NAMES, units):
        bev_image(ax, channel, grid, cmap="magma", vmin=0, vmax=1, title=name, colorbar=colorbar, label=unit)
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
        last = j == b.shape[0] - 1  # one colour bar per row, on its last panel
        bev_image(axes[0, j], b[j], grid, cmap="magma", vmin=0, vmax=1, title=name(ago),
                  colorbar=last, label=f"{BEV_CHANNEL_NAMES[channel]} (0 to 1)")
        if j == 0:
            axes[1, j].set_axis_off()
            continue
        bev_image(axes[1, j], b[j] - b[j - 1], grid, cmap="RdBu_r", vmin=-1, vmax=1,
                  title=f"dB = {name(ago)} - {name(ago + 1)}", colorbar=last, label="new (+1) / vacated (-1)")
    return _figure(axes)


def correlation_slice_figure(values, grid, di: int, dj: int) -> Figure:
    """One displacement slice K(x, delta) (h, w) of a correlation volume, delta = (di, dj) cells."""
    fig = Figure(figsize=(4.2, 4.2))
    ax = fig.subplots()
    bev_image(ax, values, grid, cmap="RdBu_r", vmin=-1, vmax=1, colorbar=True, label="cosine",
              title=f"K(x, delta = ({di}, {dj}) cells)")
    fig.tight_layout()
    return fig


def running_example_panel(ax, example: dict, grid, *, occ=None, gt=None, plan=None, gt_traj=None,
                          step: int | None = None, title: str | None = None, threshold: float = OCC_THRESHOLD,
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


# ---------------------------------------------------------------------- the roadside message (Sec. 3.2.2)
def message_channels(axes, message, grid, channels=None, cmap: str = "RdBu_r", symmetric: bool = True,
                     colorbar: bool = True, label: str = "feature value"):
    """Channels of a message (C, H_m, W_m) as forward-up BEV panels over the grid's area, in metres.

    Args:
        axes: array of Axes; one channel per Axes (extra Axes are switched off).
        message: (C, H_m, W_m) array or tensor (float, or int8 codes).
        channels: which channels to show (default the first ``len(axes)``).
        symmetric: colour limits +-max|channel| so that zero is white.
        colorbar: one colour bar per panel, labelled ``label``.
    """
    m = as_numpy(message)
    flat = list(np.asarray(axes).flat)
    chans = list(channels) if channels is not None else list(range(min(len(flat), m.shape[0])))
    for ax in flat[len(chans):]:
        ax.set_axis_off()
    for ax, c in zip(flat, chans):
        lim = max(np.abs(m[c]).max(), 1e-12) if symmetric else None
        bev_image(ax, m[c], grid, cmap=cmap, vmin=-lim if symmetric else None, vmax=lim, title=f"channel {c}",
                  colorbar=colorbar, label=label)
    return _figure(axes)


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


def quantization_error_figure(channel, recon, grid, k: int, bits: int, table, point,
                              dense_bytes=None) -> Figure:
    """One message channel, its b-bit reconstruction and the error, beside the rate-distortion curves.

    Args:
        channel, recon: (H, W) channel k of C^i and of its reconstruction C_bar. grid: the message's grid.
        k: the channel's index. bits: b. table, point, dense_bytes: as :func:`rate_distortion_plot`.
    """
    c, r = as_numpy(channel), as_numpy(recon)
    fig = Figure(figsize=(15.0, 3.9))
    ax = fig.subplots(1, 4, gridspec_kw={"width_ratios": [1, 1, 1, 1.6]})
    lim = max(float(np.abs(c).max()), 1e-12)
    scale = dict(cmap="RdBu_r", vmin=-lim, vmax=lim)
    bev_image(ax[0], c, grid, title=f"$\\mathbf{{C}}^i$ channel {k}", **scale)
    bev_image(ax[1], r, grid, title=f"{bits}-bit $\\bar{{\\mathbf{{C}}}}$", colorbar=True, label="value",
              **scale)
    bev_image(ax[2], r - c, grid, cmap="RdBu_r", vmin=-lim / 8, vmax=lim / 8, title="error (x8 colour scale)",
              colorbar=True, label="C_bar - C")
    rate_distortion_plot(ax[3], table, point, dense_bytes=dense_bytes)
    fig.tight_layout()
    return fig
