"""Figures of the closed-loop replay (:mod:`v2xwam_lite.closedloop`): frames and an animated GIF.

Each frame shows, in the ego frame, the drivable area, the predicted occupancy of the next
3 s, the actors coloured by who sees them, the path driven so far and the plan followed.
"""
from __future__ import annotations

import numpy as np
from matplotlib.animation import PillowWriter
from matplotlib.cm import ScalarMappable
from matplotlib.colors import Normalize
from matplotlib.figure import Figure

from .base import COLORS, _grid, _line, as_numpy, bev_axes, bev_image, boxes_bev, ego_marker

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
    bev_axes(ax, g, labels=True)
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
    event = f"\n{frame['event']}" if frame.get("event") else ""
    ax.set_title(f"{frame['name']}, t = {frame['t']:.1f} s{event}", fontsize=9)
    ax.legend(loc="lower left", fontsize=6)
    return ax.figure


def _replay_axes(n: int) -> tuple[Figure, np.ndarray]:
    """A figure of ``n`` side-by-side replay panels and its (n,) axes."""
    fig = Figure(figsize=(4.6 * n, 5.0))
    return fig, np.atleast_1d(fig.subplots(1, n))


def replay_frames_at(panels: list[list[dict]], i: int) -> list[dict]:
    """Each episode's replay frame at keyframe ``i`` (its last once it has ended), each drawn complete.

    An episode that ends in a collision between two keyframes records a last frame without the
    model's input (no drivable area, no occupancy, no plan); it is replaced by the episode's last
    keyframe before it, whose title then names the collision and its time.

    Args:
        panels: per episode, its replay frames in time order.
    Returns:
        one frame per episode.
    """
    out = []
    for frames in panels:
        j = min(i, len(frames) - 1)
        frame = frames[j]
        if frame.get("drivable") is None and frame.get("event"):
            before = next((f for f in reversed(frames[:j]) if f.get("drivable") is not None), None)
            if before is not None:
                frame = {**before, "event": f"{frame['event']} at t = {frame['t']:.1f} s"}
        out.append(frame)
    return out


def closed_loop_frame_figure(frames: list[dict], grid) -> Figure:
    """Side-by-side replay frames (e.g. the same scene with and without the roadside message), with the
    colour bar of the predicted occupancy."""
    fig = Figure(figsize=(4.6 * len(frames) + 0.9, 5.0), layout="constrained")
    axes = np.atleast_1d(fig.subplots(1, len(frames)))
    for ax, frame in zip(axes, frames):
        closed_loop_frame(ax, frame, grid)
    bar = ScalarMappable(Normalize(0.0, 1.0), cmap="Purples")
    fig.colorbar(bar, ax=list(axes), fraction=0.025, pad=0.02,
                 label="predicted occupancy (max over the next 3 s)")
    return fig


def save_replay_gif(panels: list[list[dict]], grid, path, fps: float = 2.0, dpi: int = 80):
    """Write an animated GIF of closed-loop replays, one panel per episode (matplotlib's PillowWriter).

    Args:
        panels: per panel, its replay frames in time order; a shorter episode (one that ended in a
            collision) holds its last frame (drawn complete, :func:`replay_frames_at`).
        fps: frames per second (2: real time at the 2 Hz keyframes).
    Returns:
        the path written.
    """
    fig, axes = _replay_axes(len(panels))
    writer = PillowWriter(fps=fps)
    with writer.saving(fig, str(path), dpi):
        for i in range(max(len(frames) for frames in panels)):
            for ax, frame in zip(axes, replay_frames_at(panels, i)):
                ax.clear()
                closed_loop_frame(ax, frame, grid)
            fig.tight_layout()
            writer.grab_frame()
    return path
