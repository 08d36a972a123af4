"""The targets of a sample: trajectory, occupancy, flow, actors and the visibility markers.

Every function here works on labels already in the current ego frame (x forward, y left,
metres); the dataset (:class:`~v2xwam_lite.data.samples.SPDDataset`) reads the files and hands
them over. Decisions the paper leaves open:

* World targets use the cooperative labels of every dynamic class except TrafficCone.
  The ego's own box (a cooperative label seen from the roadside) is recognised by its
  centre lying inside the ego footprint (4.084 x 1.85 m centred on the ego LiDAR at that
  step) and dropped; the footprint cells are zeroed in occupancy and removed from the
  flow mask. Track ids match actors between steps; the first of duplicated ids is kept.
* The visibility markers split the future occupancy by who sees each actor now
  (:mod:`~v2xwam_lite.data.visibility`) and flag samples where an actor the ego does not see
  comes near its true path (``roadside_critical``).
"""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import torch

from ..geometry import BEVGrid, Transform3D, points_in_boxes_2d, wrap_angle
from .raster import box_id_raster, flow_targets, rasterize_boxes
from .spd_read import Box3D
from .visibility import actor_cells, ground_height, hidden_actor_near_path, seen_by

VEHICLE_CLASSES = ("Car", "Truck", "Van", "Bus")
DYNAMIC_CLASSES = VEHICLE_CLASSES + ("Pedestrian", "Cyclist", "Tricyclist", "Motorcyclist", "Barrowlist")
# the obstacles of the UniV2X evaluation: their converter maps the four cyclist classes to "bicycle"
UNIV2X_CLASSES = VEHICLE_CLASSES + ("Cyclist", "Tricyclist", "Motorcyclist", "Barrowlist")
EGO_LENGTH, EGO_WIDTH = 4.084, 1.85     # ego footprint, metres (docs/V2X_SEQ_SPD_FORMAT.md section 4.2)
_NO_TRACK = ("", "-1")


@dataclass
class StepLabels:
    """Cooperative labels of one step in the current ego frame (None members: file missing)."""

    boxes: np.ndarray      # (N, 5) dynamic-class boxes, ego dropped
    tracks: list           # N track ids
    types: list            # N class names
    ego: np.ndarray        # (1, 5) ego footprint box


@dataclass
class PresentStep:
    """The present step of a sample as the visibility targets see it.

    Attributes:
        labels: the cooperative labels now (:class:`StepLabels`; None: no label file).
        ego_points: (N, 4) the current ego cloud in the ego frame (None when ``labels`` is None).
        rsu_points: (M, 4) the current roadside cloud in the ego frame, through the calibration
            chain and the pair's system_error_offset (None: no partner, or ``labels`` is None).
    """

    labels: StepLabels | None
    ego_points: np.ndarray | None = None
    rsu_points: np.ndarray | None = None


def boxes_to_ego(boxes: list[Box3D], to_ego: Transform3D) -> np.ndarray:
    """Label boxes of one LiDAR frame -> (N, 5) x, y, length, width, yaw in the ego frame."""
    if not boxes:
        return np.zeros((0, 5))
    centres = to_ego.apply(np.array([[b.x, b.y, b.z] for b in boxes]))    # (N, 3)
    dims = np.array([[b.l, b.w, b.yaw] for b in boxes])                    # (N, 3)
    yaw = wrap_angle(dims[:, 2] + to_ego.yaw)
    return np.column_stack([centres[:, :2], dims[:, :2], yaw])


def ego_box(to_ego: Transform3D) -> np.ndarray:
    """(1, 5) ego footprint box at a step whose LiDAR pose in the ego frame is ``to_ego``."""
    return np.array([[to_ego.t[0], to_ego.t[1], EGO_LENGTH, EGO_WIDTH, to_ego.yaw]])


def labels_in_ego(raw: list[Box3D], to_ego: Transform3D) -> StepLabels:
    """The dynamic-class boxes of one step's cooperative labels in the current ego frame, ego dropped.

    Args:
        raw: the step's cooperative label boxes (its vehicle-LiDAR frame). to_ego: that frame ->
            the current ego frame.
    """
    raw = [b for b in raw if b.type in DYNAMIC_CLASSES]
    boxes, ego = boxes_to_ego(raw, to_ego), ego_box(to_ego)
    is_ego = points_in_boxes_2d(boxes[:, 0], boxes[:, 1], *ego.T)[:, 0] if len(raw) else np.zeros(0, bool)
    keep = np.flatnonzero(~is_ego)
    return StepLabels(boxes[keep], [str(raw[k].track_id) for k in keep], [raw[k].type for k in keep], ego)


def first_of_tracks(tracks: list) -> dict:
    """Track id -> index of its first box (untracked boxes left out)."""
    first = {}
    for k, t in enumerate(tracks):
        if t not in _NO_TRACK:
            first.setdefault(t, k)
    return first


# --------------------------------------------------------------------------- world targets
def occupancy(lab: StepLabels | None, grid: BEVGrid) -> tuple[np.ndarray, np.ndarray]:
    """(occupancy (X, Y) float32, ego footprint (X, Y) bool) of one step (zeros without labels)."""
    if lab is None:
        return np.zeros(grid.shape, np.float32), np.zeros(grid.shape, bool)
    foot = box_id_raster(lab.ego, grid) >= 0
    occ = rasterize_boxes(lab.boxes, grid)
    occ[foot] = 0.0
    return occ, foot


def flow(prev: StepLabels | None, now: StepLabels | None, foot: np.ndarray, grid: BEVGrid):
    """Flow target (2, X, Y) and mask (X, Y) between two steps matched by track id."""
    X, Y = grid.shape
    if prev is None or now is None:
        return np.zeros((2, X, Y), np.float32), np.zeros((X, Y), bool)
    index = first_of_tracks(prev.tracks)
    matched = [index.get(t, -1) if t not in _NO_TRACK else -1 for t in now.tracks]
    out, valid = flow_targets(prev.boxes, now.boxes, matched, grid)
    valid &= ~foot
    out[:, ~valid] = 0.0
    return out, valid


# --------------------------------------------------------------------------- actors
def agent_targets(labels: list, classes: tuple = VEHICLE_CLASSES) -> dict:
    """Boxes of ``classes`` at each of S steps (S, N, 5), one slot per track, and their mask (S, N)."""
    slots: dict[str, int] = {}
    rows = []
    for tau, lab in enumerate(labels):
        for k in range(len(lab.tracks) if lab is not None else 0):
            if lab.types[k] in classes:
                key = lab.tracks[k] if lab.tracks[k] not in _NO_TRACK else f"untracked/{tau}/{k}"
                rows.append((tau, slots.setdefault(key, len(slots)), lab.boxes[k]))
    agents = torch.zeros(len(labels), len(slots), 5)
    valid = torch.zeros(len(labels), len(slots), dtype=torch.bool)
    for tau, n, box in rows:
        if not valid[tau, n]:                                          # first of duplicates
            agents[tau, n], valid[tau, n] = torch.from_numpy(box).float(), True
    return {"agents": agents, "agents_valid": valid}


def present_agents(now: StepLabels | None, before: StepLabels | None, dt: float) -> dict:
    """Present vehicle-class actors (M, 7) x, y, l, w, yaw, vx, vy; velocity from the step ``dt`` s before."""
    if now is None:
        return {"agents_present": torch.zeros(0, 7),
                "agents_present_valid": torch.zeros(0, dtype=torch.bool)}
    where = first_of_tracks(before.tracks if before is not None else [])
    rows = []
    for k in range(len(now.tracks)):
        if now.types[k] in VEHICLE_CLASSES:
            p0 = before.boxes[where[now.tracks[k]], :2] if now.tracks[k] in where else None
            vel = (now.boxes[k, :2] - p0) / dt if p0 is not None and dt > 0 else np.zeros(2)
            rows.append(np.concatenate([now.boxes[k], vel]))
    arr = np.array(rows, dtype=np.float32).reshape(-1, 7)
    return {"agents_present": torch.from_numpy(arr),
            "agents_present_valid": torch.ones(len(arr), dtype=torch.bool)}


# --------------------------------------------------------------------------- visibility markers
def visibility_targets(present: PresentStep, labels: list, traj: np.ndarray, grid: BEVGrid) -> dict:
    """Future occupancy split by who sees each actor now, and the roadside-critical flag.

    An actor is seen by a LiDAR when its current cloud has returns in the actor's box
    (:func:`~v2xwam_lite.data.visibility.seen_by`). Tracked actors of the present step are
    matched to the future steps by track id (first of duplicates).

    Args:
        present: the present step (labels and both clouds). labels: the S = T + 1 steps' labels,
            present first. traj: (T, 2) the true future ego path. grid: the BEV grid.
    Returns:
        occ_ego_seen (T, X, Y) bool: the ``occ`` cells (same box rasters, ego footprint
        excluded) of actors the ego sees now; occ_roadside_only (T, X, Y) bool: those of actors
        only the roadside unit sees now; roadside_critical () bool: an actor the ego does not
        see now comes within ``CRITICAL_RADIUS`` of the true ego path (present, then ``traj``).
    """
    T, (X, Y), now = len(labels) - 1, grid.shape, present.labels
    out = {"occ_ego_seen": torch.zeros(T, X, Y, dtype=torch.bool),
           "occ_roadside_only": torch.zeros(T, X, Y, dtype=torch.bool),
           "roadside_critical": torch.tensor(False)}
    if now is None:
        return out
    ground = ground_height(present.ego_points)
    ego_seen, rsu_seen = (seen_by(p, now.boxes, ground) for p in (present.ego_points, present.rsu_points))
    first = first_of_tracks(now.tracks)
    seen = {t for t, k in first.items() if ego_seen[k]}
    rsu_only = {t for t, k in first.items() if rsu_seen[k] and not ego_seen[k]}
    for tau, lab in enumerate(labels[1:]):
        if lab is not None:
            ids = box_id_raster(lab.boxes, grid)
            ids[box_id_raster(lab.ego, grid) >= 0] = -1                    # ego footprint excluded
            out["occ_ego_seen"][tau] = torch.from_numpy(actor_cells(ids, lab.tracks, seen))
            out["occ_roadside_only"][tau] = torch.from_numpy(actor_cells(ids, lab.tracks, rsu_only))
    tracks = list(first)
    centres, valid = np.zeros((len(labels), len(tracks), 2)), np.zeros((len(labels), len(tracks)), bool)
    for s, lab in enumerate(labels):
        where = {} if lab is None else {t: k for k, t in reversed(list(enumerate(lab.tracks)))}
        for n, t in enumerate(tracks):
            if t in where:                                                 # first of duplicates
                centres[s, n], valid[s, n] = lab.boxes[where[t], :2], True
    hidden = np.array([t not in seen for t in tracks], dtype=bool)
    path = np.concatenate([np.zeros((1, 2)), traj])                        # (T + 1, 2)
    out["roadside_critical"] = torch.tensor(hidden_actor_near_path(centres, valid, hidden, path))
    return out


# --------------------------------------------------------------------------- all of them
def sample_targets(labels: list, traj: np.ndarray, before: StepLabels | None, dt_before: float,
                   present: PresentStep, grid: BEVGrid) -> dict:
    """traj, occupancy, flow, actor and visibility targets of one sample (ego frame, metres).

    Args:
        labels: the labels (:class:`StepLabels` or None) of the S = T + 1 steps t, t + dt, ...
        traj: (T, 2) the ego positions at the T future steps. before: the labels at t - dt;
        dt_before: its time before t, seconds (the present actors' velocity). present: the present
        step with its clouds (:class:`PresentStep`). grid: the BEV grid.
    Returns:
        traj (T, 2), traj_valid (T,) bool, occ_present (X, Y), occ (T, X, Y), world_valid
        (T,) bool, flow (T, 2, X, Y), flow_valid (T, X, Y) bool, agents (T, N, 5),
        agents_valid (T, N) bool, agents_present (M, 7), agents_present_valid (M,) bool,
        agents_univ2x (T + 1, N', 5) and agents_univ2x_valid (T + 1, N') bool: the boxes of
        UNIV2X_CLASSES at steps 0 (present) .. T, one slot per track, gaps not filled;
        occ_ego_seen, occ_roadside_only (T, X, Y) bool and roadside_critical () bool
        (:func:`visibility_targets`).
    """
    occs, feet = zip(*(occupancy(lab, grid) for lab in labels))
    flows = [flow(labels[k - 1], labels[k], feet[k], grid) for k in range(1, len(labels))]
    out = {"traj": torch.tensor(traj, dtype=torch.float32),
           "traj_valid": torch.ones(len(labels) - 1, dtype=torch.bool),
           "occ_present": torch.from_numpy(occs[0]),
           "occ": torch.from_numpy(np.stack(occs[1:])),
           "world_valid": torch.tensor([lab is not None for lab in labels[1:]]),
           "flow": torch.from_numpy(np.stack([f for f, _ in flows])),
           "flow_valid": torch.from_numpy(np.stack([v for _, v in flows]))}
    out.update(agent_targets(labels[1:]))
    out.update(present_agents(labels[0], before, dt_before))
    univ2x = agent_targets(labels, UNIV2X_CLASSES)
    out.update(agents_univ2x=univ2x["agents"], agents_univ2x_valid=univ2x["agents_valid"])
    out.update(visibility_targets(present, labels, traj, grid))
    return out
