"""Figures of the space-time corridor of Fig. 5 (Sec. 4.5.2): the infrastructure's share of the future.

A :class:`~v2xwam_lite.corridor.Corridor` on the BEV, the space-time image of predicted
occupancy along it (signed distance against horizon) with the true bins outlined, and the
three-panel row that sets the roadside message muted beside the full cooperative message.
"""
from __future__ import annotations

import numpy as np
from matplotlib.figure import Figure

from .base import _figure, _grid, as_numpy, bev_axes, boxes_bev, ego_marker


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
