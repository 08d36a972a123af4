"""The base of every BEV figure: forward-up axes, BEV arrays, boxes, the ego footprint, zooms, colours.

Every function of :mod:`v2xwam_lite.viz` draws into a matplotlib Axes (or an array of Axes) it is
given and returns the Figure, so a notebook cell reads
``fig, ax = plt.subplots(); viz.bev_image(ax, ...)``.

BEV panels are drawn forward-up, as a driver sees the road: the ego x axis (forward) points
up the page and the y axis (left) points to the left. Data coordinates of a BEV Axes are
therefore ``(y, x)`` in metres with the horizontal axis inverted (``xlim = (y_max, y_min)``);
:func:`bev_axes` sets this up and :func:`bev_image` is the one place that draws a
``(nx, ny)`` array (row i along x, column j along y, docs/DESIGN.md section 3) onto it, with the
metric extent taken from :class:`~v2xwam_lite.geometry.BEVGrid`.
"""
from __future__ import annotations

import numpy as np
import torch
from matplotlib.patches import Polygon

from ..config import OCC_THRESHOLD
from ..geometry import EGO_LENGTH, EGO_WIDTH, BEVGrid, box_corners_2d

COLORS = {"gt": "tab:green", "prelim": "tab:orange", "refined": "tab:red", "cv": "0.35",
          "modes": "tab:blue", "ego": "tab:blue", "infra": "tab:red"}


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


def _line(ax, traj, style: str, color: str, label: str | None, **kw):
    p = as_numpy(traj).reshape(-1, 2)
    p = np.vstack([np.zeros((1, 2)), p])  # start at the ego origin
    ax.plot(p[:, 1], p[:, 0], style, color=color, label=label, ms=3, **kw)


def zoom_bev(ax, x: float, y: float, radius: float):
    """Forward-up limits of a BEV Axes on the square of half-size ``radius`` metres around (x, y).

    (x, y) is in the ego frame.
    """
    ax.set_xlim(y + radius, y - radius)  # +y (left) on the left
    ax.set_ylim(x - radius, x + radius)
    return ax.figure


def occupied_cells(occ, gt=None, threshold: float = OCC_THRESHOLD) -> np.ndarray:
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
