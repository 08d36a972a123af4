"""The demo's figures: what the roadside message changes, and what an edited plan changes in the world.

Both draw the dicts of :mod:`v2xwam_lite.qualitative` on one sample, zoomed on the window it
computes, one column per report horizon (1, 2 and 3 s):

* :func:`message_figure`: the default (with the message) and its ego-only twin, predicted occupancy
  on a colour scale against the true occupancy (blue outline), the actors only the roadside LiDAR
  sees now outlined in magenta, the true path and the plan up to each horizon; then the default
  minus the twin on a diverging scale; each row captioned with the numbers of
  :func:`~v2xwam_lite.qualitative.sample_scores`;
* :func:`coupling_figure`: the default's world under its preliminary plan P^(0), under the edited
  plan, and the change, its largest size in the caption.
"""
from __future__ import annotations

import numpy as np
from matplotlib.figure import Figure
from matplotlib.lines import Line2D

from ..config import OCC_THRESHOLD
from ..contract import COMMANDS
from .base import as_numpy, bev_extent, ego_marker

OCC_CMAP = "YlOrRd"          # predicted occupancy probability, 0 (pale yellow) to 1 (dark red)
OCC_FLOOR = 0.02             # probabilities below this are left transparent (the map shows through)
DIFF_CMAP = "RdBu_r"         # a difference: red where it adds occupancy, blue where it removes it
DIFF_FLOOR = 0.01            # the smallest half-range of a difference's colour scale
GT_COLOR, ROADSIDE_COLOR, TRUTH_COLOR, PLAN_COLOR, EDIT_COLOR = ("tab:blue", "magenta", "tab:green", "k",
                                                                  "tab:purple")


def scale_note(lim: float, what: str) -> str:
    """What the ends of a difference's colour scale (+-``lim``, :func:`difference_limit`) are, in words."""
    if lim > DIFF_FLOOR:
        return f"the colour scale ends at \u00b1{lim:.3f}, the largest |{what}| in the window"
    return (f"the colour scale ends at \u00b1{lim:.3f}, its smallest range: every |{what}| in the window is "
            "below it")


def _window_mask(grid, window) -> np.ndarray:
    """(X, Y) bool: the cells whose centre lies inside the window (x0, x1, y0, y1)."""
    cx, cy = grid.cell_centers_np()
    return (cx >= window[0]) & (cx <= window[1]) & (cy >= window[2]) & (cy <= window[3])


def _zoom(ax, window) -> None:
    """Forward-up limits on the window (x0, x1, y0, y1): +y (left) on the left."""
    ax.set_xlim(window[3], window[2])
    ax.set_ylim(window[0], window[1])
    ax.set_aspect("equal")


def _outline(ax, grid, mask, color: str, lw: float, ls: str = "solid") -> None:
    m = as_numpy(mask)
    if m.max() > 0.5:
        cx, cy = grid.cell_centers_np()
        ax.contour(cy, cx, m, levels=[0.5], colors=color, linewidths=lw, linestyles=ls)


def _path(ax, traj, step: int, color: str, marker: str, label: str | None = None) -> None:
    """A path from the origin up to the 1-based ``step``, its waypoint there marked large."""
    p = np.vstack([np.zeros((1, 2)), as_numpy(traj).reshape(-1, 2)[:step]])
    ax.plot(p[:, 1], p[:, 0], "-", color=color, lw=1.4, label=label)
    ax.plot(p[1:, 1], p[1:, 0], ".", color=color, ms=4)
    ax.plot(p[-1, 1], p[-1, 0], marker, color=color, ms=9, mec="w", mew=0.8)


def _overlays(ax, grid, window, gt, gt_lw: float, roadside, paths, step: int, title: str | None) -> None:
    """What every zoomed panel draws over its image: truth, roadside-only actors, paths, ego, zoom, title."""
    if gt is not None:
        _outline(ax, grid, gt, GT_COLOR, gt_lw)
    if roadside is not None:
        _outline(ax, grid, roadside, ROADSIDE_COLOR, 2.0, "dashed")
    for traj, color, marker in paths:
        _path(ax, traj, step, color, marker)
    ego_marker(ax)
    _zoom(ax, window)
    if title:
        ax.set_title(title, fontsize=9)


def occupancy_zoom_panel(ax, occ, grid, window, *, gt=None, roadside=None, background=None, paths=(),
                         step: int = 6, threshold: float = OCC_THRESHOLD, title: str | None = None):
    """Predicted occupancy (X, Y) on :data:`OCC_CMAP` (0..1), zoomed on ``window``; returns the image.

    Args:
        gt: (X, Y) true occupancy, outlined in blue. roadside: (X, Y) bool cells of the roadside-only
            actors, outlined in magenta. background: (X, Y) drivable area, in grey underneath.
        paths: [(traj (T, 2), colour, marker)] drawn up to ``step``. threshold: outlined in black.
    """
    ext = bev_extent(grid)
    show = dict(origin="lower", extent=ext, interpolation="nearest")
    if background is not None:
        ax.imshow(as_numpy(background), cmap="Greys", vmin=0, vmax=4, **show)
    o = as_numpy(occ)
    im = ax.imshow(np.ma.masked_less(o, OCC_FLOOR), cmap=OCC_CMAP, vmin=0, vmax=1, **show)
    if o.max() > threshold:
        _outline(ax, grid, o >= threshold, "k", 0.6)
    _overlays(ax, grid, window, gt, 1.3, roadside, paths, step, title)
    return im


def difference_zoom_panel(ax, diff, grid, window, lim: float, *, gt=None, roadside=None, paths=(),
                          step: int = 6, title: str | None = None):
    """A difference (X, Y) on :data:`DIFF_CMAP` over [-lim, lim], zoomed on ``window``; returns the image."""
    im = ax.imshow(as_numpy(diff), origin="lower", extent=bev_extent(grid), interpolation="nearest",
                   cmap=DIFF_CMAP, vmin=-lim, vmax=lim)
    _overlays(ax, grid, window, gt, 1.0, roadside, paths, step, title)
    return im


def difference_limit(diff, grid, window, steps) -> float:
    """Half-range of a difference's colour scale: its largest |value| in the window at ``steps``
    (at least :data:`DIFF_FLOOR`, so float noise is not stretched over the whole scale)."""
    d, inside = as_numpy(diff), _window_mask(grid, window)
    return max(max(float(np.abs(d[s - 1][inside]).max(initial=0.0)) for s in steps), DIFF_FLOOR)


# layout, inches: fixed so that drawing needs no layout engine (it would cost seconds)
PANEL_WIDTH = 3.1
LEFT, GAP, CBAR_GAP, CBAR_WIDTH, RIGHT = 0.75, 0.5, 0.2, 0.16, 1.0
TITLE, CAPTION, BELOW, LEGEND = 0.8, 0.75, 0.55, 0.45


def panel_grid(rows: int, cols: int, window) -> tuple:
    """A Figure of ``rows`` x ``cols`` BEV panels shaped like ``window``, a colour bar per row.

    Returns:
        (fig, axes: rows lists of cols Axes, colour-bar Axes per row, the figure-fraction height of
        each row's caption top).
    """
    ph = PANEL_WIDTH * (window[1] - window[0]) / (window[3] - window[2])
    width = LEFT + cols * PANEL_WIDTH + (cols - 1) * GAP + CBAR_GAP + CBAR_WIDTH + RIGHT
    row = CAPTION + ph + BELOW
    height = TITLE + rows * row + LEGEND
    fig = Figure(figsize=(width, height))  # no pyplot state: nothing is shown or kept open
    axes, bars, tops = [], [], []
    for r in range(rows):
        top = height - TITLE - r * row
        bottom = top - CAPTION - ph
        axes.append([fig.add_axes(((LEFT + c * (PANEL_WIDTH + GAP)) / width, bottom / height,
                                   PANEL_WIDTH / width, ph / height)) for c in range(cols)])
        x = LEFT + cols * PANEL_WIDTH + (cols - 1) * GAP + CBAR_GAP
        bars.append(fig.add_axes((x / width, (bottom + 0.1 * ph) / height, CBAR_WIDTH / width,
                                  0.8 * ph / height)))
        tops.append((top - 0.06) / height)
    return fig, axes, bars, tops


def _finish_row(fig, axes, bar, top: float, im, label: str, caption: str) -> None:
    fig.colorbar(im, cax=bar, label=label)
    fig.text(0.5, top, caption, ha="center", va="top", fontsize=9)
    axes[0].set_ylabel("x (m, forward)")
    for ax in axes:
        ax.set_xlabel("y (m, left)", fontsize=8)
        ax.tick_params(labelsize=8)


def _title_and_legend(fig, title: str, handles) -> None:
    fig.text(0.5, 1 - 0.1 / fig.get_figheight(), title, ha="center", va="top", fontsize=10)
    fig.legend(handles=handles, loc="lower center", ncol=len(handles), fontsize=8, frameon=False)


def _base_handles(threshold: float) -> list:
    return [Line2D([], [], color=GT_COLOR, lw=1.3, label="true occupancy"),
            Line2D([], [], color="k", lw=0.6, label=f"predicted O >= {threshold:.2f}"),
            Line2D([], [], color=ROADSIDE_COLOR, lw=2.0, ls="--",
                   label="actor only the roadside unit sees now"),
            Line2D([], [], color=TRUTH_COLOR, marker="o", lw=1.4, label="true path (big dot: at that time)")]


def sample_label(sample: dict) -> str:
    """Sequence, frame and route command of a sample, for a title."""
    meta = sample.get("meta") or {}
    command = COMMANDS[int(sample["command"])] if 0 <= int(sample["command"]) < len(COMMANDS) else "?"
    where = ", ".join(f"{k.replace('_', ' ')} {meta[k]}" for k in ("sequence", "vehicle_frame") if k in meta)
    return f"{where}, route command {command!r}" if where else f"route command {command!r}"


def _times(steps, dt: float) -> str:
    return "/".join(f"{s * dt:g}" for s in steps) + " s"


def message_figure(view: dict) -> Figure:
    """The message figure of :func:`v2xwam_lite.qualitative.message_view`'s dict.

    One row per model (predicted occupancy at each report horizon, with a colour bar), then, with
    both models, their difference (default minus twin); each row is headed by its caption.
    """
    grid, window, steps, dt = view["grid"], view["window"], view["steps"], view["dt"]
    sample, thr = view["sample"], view["threshold"]
    keys = list(view["outputs"])
    fig, axes, bars, tops = panel_grid(len(keys) + (len(keys) > 1), len(steps), window)
    gt = {s: sample["occ"][s - 1] for s in steps}
    road = ({s: sample["occ_roadside_only"][s - 1] for s in steps} if "occ_roadside_only" in sample
            else dict.fromkeys(steps))
    for r, key in enumerate(keys):
        out = view["outputs"][key]
        for ax, s in zip(axes[r], steps):
            im = occupancy_zoom_panel(ax, out["occ"][s - 1], grid, window, gt=gt[s], roadside=road[s],
                                      background=sample["drivable"][0], step=s, threshold=thr,
                                      title=f"{s * dt:g} s", paths=[(sample["traj"], TRUTH_COLOR, "o"),
                                                                    (out["traj"], PLAN_COLOR, "*")])
        _finish_row(fig, axes[r], bars[r], tops[r], im, "predicted occupancy O", view["captions"][key])
    if len(keys) > 1:
        diff = view["outputs"][keys[0]]["occ"] - view["outputs"][keys[1]]["occ"]
        lim = difference_limit(diff, grid, window, steps)
        for ax, s in zip(axes[-1], steps):
            im = difference_zoom_panel(ax, diff[s - 1], grid, window, lim, gt=gt[s], roadside=road[s], step=s,
                                       title=f"{s * dt:g} s")
        names = view["names"]
        _finish_row(fig, axes[-1], bars[-1], tops[-1], im, "difference of O",
                    f"{names[keys[0]]} minus {names[keys[1]]}: red where the message adds occupancy, blue "
                    f"where it removes it;\n{scale_note(lim, 'difference')}")
    _title_and_legend(fig, f"What does the roadside message change? {sample_label(sample)}\nchosen as "
                           f"{view['rule']}",
                      _base_handles(thr) + [Line2D([], [], color=PLAN_COLOR, marker="*", lw=1.4,
                                                   label="the model's plan")])
    return fig


def coupling_figure(view: dict, coupling: dict) -> Figure:
    """The world-action figure: the default's occupancy under P^(0), under the edited plan, the change.

    ``view``: :func:`v2xwam_lite.qualitative.message_view`'s dict (the sample and the window);
    ``coupling``: :func:`v2xwam_lite.qualitative.coupling_view`'s dict for the default.
    """
    grid, window, steps, dt = view["grid"], view["window"], view["steps"], view["dt"]
    sample, thr = view["sample"], view["threshold"]
    fig, axes, bars, tops = panel_grid(3, len(steps), window)
    plan, edited = (coupling["plan"], PLAN_COLOR, "s"), (coupling["edited"], EDIT_COLOR, "^")
    edit = f"speed x{coupling['speed_scale']:g}" + (f", lateral {coupling['lateral_offset']:+g} m"
                                                     if coupling["lateral_offset"] else "")
    for r, (key, paths, head) in enumerate((("occ_plan", [plan], "under its plan P(0)"),
                                            ("occ_edit", [edited], f"under P(0) edited ({edit})"))):
        for ax, s in zip(axes[r], steps):
            im = occupancy_zoom_panel(ax, coupling[key][s - 1], grid, window, gt=sample["occ"][s - 1],
                                      background=sample["drivable"][0], step=s, threshold=thr, paths=paths,
                                      title=f"{s * dt:g} s")
        _finish_row(fig, axes[r], bars[r], tops[r], im, "predicted occupancy O",
                    f"The default's predicted occupancy {head}")
    lim = difference_limit(coupling["diff"], grid, window, steps)
    for ax, s in zip(axes[2], steps):
        im = difference_zoom_panel(ax, coupling["diff"][s - 1], grid, window, lim, gt=sample["occ"][s - 1],
                                   paths=[plan, edited], step=s, title=f"{s * dt:g} s")
    sizes = " / ".join(f"{v:.3f}" for v in coupling["max_change"].values())
    _finish_row(fig, axes[2], bars[2], tops[2], im, "change of O",
                f"Edited minus planner's: max |change| of O at {_times(steps, dt)} {sizes} (probability, "
                f"whole grid);\n{scale_note(lim, 'change')}")
    _title_and_legend(fig, "World-action coupling: does the predicted world follow the plan? "
                           f"{sample_label(sample)}",
                      [Line2D([], [], color=GT_COLOR, lw=1.3, label="true occupancy"),
                       Line2D([], [], color="k", lw=0.6, label=f"predicted O >= {thr:.2f}"),
                       Line2D([], [], color=PLAN_COLOR, marker="s", lw=1.4, label="planner's plan P(0)"),
                       Line2D([], [], color=EDIT_COLOR, marker="^", lw=1.4, label=f"edited plan ({edit})")])
    return fig


def save_demo_figures(view: dict, coupling: dict | None, message_path, coupling_path=None, dpi: int = 100):
    """Write :func:`message_figure` to ``message_path`` and, with ``coupling``, :func:`coupling_figure` to
    ``coupling_path``; returns the paths written."""
    message_figure(view).savefig(message_path, dpi=dpi)
    written = [message_path]
    if coupling is not None and coupling_path is not None:
        coupling_figure(view, coupling).savefig(coupling_path, dpi=dpi)
        written.append(coupling_path)
    return written
