"""Which actors each LiDAR sees now, and what that means for the targets.

An actor is *seen* by a sensor when at least ``MIN_POINTS`` of the sensor's current returns lie
inside its box footprint and more than ``GROUND_MARGIN`` metres above the ground; the ground
height is the 5th percentile of the ego cloud's z (most returns hit the road). Both clouds are
in the current ego frame: the caller hands them over (the dataset places them there with
:meth:`~v2xwam_lite.data.samples.SPDDataset.clouds_in_ego`). The targets use this to split the
future-occupancy target into the cells of ego-visible and of roadside-only actors, and to flag
samples where an actor the ego cannot see comes near its path (:func:`hidden_actor_near_path`).
"""
from __future__ import annotations

from importlib import import_module

import numpy as np

from ..geometry import points_in_boxes_2d

MIN_POINTS = 3            # returns in a box that make its actor seen; one or two are often ground clutter
GROUND_MARGIN = 0.3       # metres above the ground a return must lie to count (road returns excluded)
CRITICAL_RADIUS = 10.0    # metres: a hidden actor this close to the ego's future path makes it critical


def above_ground(points, ground: float, margin: float = GROUND_MARGIN):
    """Points (N, >=3) more than ``margin`` metres above the ground height ``ground`` (ego-frame z)."""
    return points[points[:, 2] > ground + margin]


def ground_height(ego_points) -> float:
    """Ground height in the ego frame: the 5th percentile of the ego cloud's z (most returns hit the road)."""
    return float(np.percentile(ego_points[:, 2], 5))


def seen_by(points, boxes, ground: float, min_points: int = MIN_POINTS,
            margin: float = GROUND_MARGIN) -> np.ndarray:
    """Per box: does the cloud have at least ``min_points`` returns above the ground inside it?

    Args:
        points: (P, >=3) cloud in the ego frame, metres, or None (no cloud: nothing is seen).
        boxes: (N, 5) x, y, length, width, yaw in the ego frame. ground: ground height, metres.
    Returns:
        (N,) bool.
    """
    return returns_in_boxes(points, boxes, ground, margin) >= min_points


def returns_in_boxes(points, boxes, ground: float, margin: float = GROUND_MARGIN) -> np.ndarray:
    """Per box: how many returns of the cloud lie above the ground inside its footprint?

    Args:
        points: (P, >=3) cloud in the ego frame, metres, or None (no cloud: no returns).
        boxes: (N, 5) x, y, length, width, yaw in the ego frame. ground: ground height, metres.
    Returns:
        (N,) int64.
    """
    boxes = np.asarray(boxes, dtype=np.float64).reshape(-1, 5)
    if points is None or len(boxes) == 0:
        return np.zeros(len(boxes), dtype=np.int64)
    p = above_ground(np.asarray(points), ground, margin)
    inside = points_in_boxes_2d(p[:, 0].astype(np.float64), p[:, 1].astype(np.float64), *boxes.T)  # (P, N)
    return inside.sum(0).astype(np.int64)


def path_distance(xy, path) -> np.ndarray:
    """Distance (metres) from each point to the polyline through ``path``'s vertices, in order.

    Args:
        xy: (..., 2) points. path: (P, 2) vertices, P >= 1 (one vertex: the distance to it).
    Returns:
        (...,) float64.
    """
    xy, path = np.asarray(xy, dtype=np.float64), np.asarray(path, dtype=np.float64).reshape(-1, 2)
    a, b = (path[:-1], path[1:]) if len(path) > 1 else (path, path)          # (S, 2) segment ends
    ab = b - a
    length2 = (ab * ab).sum(-1)                                                 # (S,)
    rel = xy[..., None, :] - a                                                  # (..., S, 2)
    t = np.clip((rel * ab).sum(-1) / np.where(length2 > 0, length2, 1.0), 0.0, 1.0)  # (..., S)
    closest = a + t[..., None] * ab                                             # (..., S, 2)
    return np.sqrt(((xy[..., None, :] - closest) ** 2).sum(-1)).min(-1)


def hidden_actor_near_path(centres, valid, hidden, path, radius: float = CRITICAL_RADIUS) -> bool:
    """Does an actor hidden from the ego now come within ``radius`` of the ego's path?

    Args:
        centres: (S, N, 2) box centres of N tracked actors at S steps (present first), ego frame.
        valid: (S, N) bool: the actor is labelled at that step. hidden: (N,) bool: no ego view now.
        path: (P, 2) the ego's path (present position, then the future waypoints), metres.
    Returns:
        True when some hidden actor's centre lies within ``radius`` metres of the path at some step.
    """
    centres = np.asarray(centres, dtype=np.float64).reshape(-1, len(hidden), 2)
    near = path_distance(centres, path) <= radius                                # (S, N)
    return bool((near & np.asarray(valid, bool) & np.asarray(hidden, bool)[None]).any())


def actor_cells(ids, tracks: list, members: set) -> np.ndarray:
    """Cells of a box-id raster that belong to the actors whose track id is in ``members``.

    Args:
        ids: (X, Y) int box index per cell, -1 where none (:func:`~v2xwam_lite.data.raster.box_id_raster`).
        tracks: the track id of each box.
    Returns:
        (X, Y) bool.
    """
    inside = np.array([t in members for t in tracks] + [False])                # index -1 -> False
    return inside[np.asarray(ids)]


def __getattr__(name):
    """``clouds_in_ego(dataset, spec)`` reads a dataset, so it lives with it; still importable here."""
    if name == "clouds_in_ego":
        return import_module(".samples", __package__).clouds_in_ego
    raise AttributeError(f"module {__name__!r} has no attribute {name!r}")
