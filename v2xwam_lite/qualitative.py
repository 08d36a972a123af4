"""What the demo's figures show: one sample chosen by a fixed rule, its zoom window, its captions, and the
world under an edited plan.

The first figure answers "what does the roadside message change?": the trained default (with the
message) and its ego-only twin (``use_infra=False``) on the same sample, predicted occupancy against
the truth at the report horizons (1, 2 and 3 s), the actors that only the roadside LiDAR sees now
marked (batch key ``occ_roadside_only`` of :func:`~v2xwam_lite.data.targets.visibility_targets`).
The second shows the world-action coupling: the default's predicted occupancy under its preliminary
plan P^(0) and under an edited plan (:func:`~v2xwam_lite.model.planner.edit_plan`), and the change.
:func:`message_view` and :func:`coupling_view` compute what they show; :mod:`v2xwam_lite.viz.demo`
draws it.

The rules, fixed here so that every run shows the same thing:

* the sample (:func:`pick_message_sample`): the one with the most roadside-only cells within
  ``CRITICAL_RADIUS`` (10 m) of its true path at the report horizons, the first on a tie; where
  no sample has any, the one with the most occupied cells there;
* the window (:func:`zoom_window`): the box around the ego, the true path and the plans up to the
  last report horizon and the occupied cells near the true path, grown by ``ZOOM_MARGIN`` on every
  side, then to at least ``ZOOM_MIN`` and to its aspect, and kept inside the grid;
* clearance (:func:`clearance`): the smallest gap between the ego footprint along a plan
  (:func:`~v2xwam_lite.geometry.ego_boxes`, as the collision metric places it) and any vehicle
  box of the same step (batch key ``agents``), up to the last report horizon; 0 where they overlap.
"""
from __future__ import annotations

import math

import numpy as np
import torch

from .config import OCC_THRESHOLD, ModelConfig
from .data import collate
from .data.visibility import CRITICAL_RADIUS, path_distance
from .geometry import BEVGrid, box_corners_2d, box_overlap_depth, ego_boxes, trajectory_headings
from .metrics import SubsetIoUAccumulator, footprint_collisions, horizon_label, l2_error, occupied_iou
from .model.planner import edit_plan
from .model.wam import world_under_plan
from .runtime import move_batch

ZOOM_MARGIN = 6.0            # metres added on every side of what the window must show
ZOOM_MIN = (40.0, 30.0)      # metres along x (forward) and y (left): the smallest window and its aspect
EDIT_SPEED = 0.5             # speed factor of the edited plan in the coupling figure
EDIT_LATERAL = 0.0           # metres (+ left) of the edited plan's offset at the last step
MODEL_NAMES = {"v2x": "V2X-WAM default (with the roadside message)",
               "ego_only": "V2X-WAM ego-only twin (use_infra=False)"}


# --------------------------------------------------------------------------- the sample
def true_path(sample: dict) -> np.ndarray:
    """(P, 2) the ego's true path: the origin, then the valid future waypoints (metres)."""
    traj = sample["traj"].detach().cpu().double().numpy()
    valid = sample["traj_valid"].detach().cpu().numpy().astype(bool)
    return np.concatenate([np.zeros((1, 2)), traj[valid]])


def near_path(grid: BEVGrid, path, radius: float = CRITICAL_RADIUS) -> np.ndarray:
    """(X, Y) bool: the cells whose centre lies within ``radius`` metres of the polyline ``path`` (P, 2)."""
    cx, cy = grid.cell_centers_np()
    return path_distance(np.stack([cx, cy], -1), path) <= radius


def _cells(sample: dict, key: str, steps) -> np.ndarray:
    """(len(steps), X, Y) bool cells of a (T, X, Y) sample key at the 1-based steps."""
    if key not in sample:
        raise ValueError(f"the sample lacks the batch key {key!r} (it has {sorted(sample)})")
    return sample[key][[s - 1 for s in steps]].detach().cpu().numpy() > 0.5


def roadside_presence(sample: dict, grid: BEVGrid, steps, radius: float = CRITICAL_RADIUS) -> tuple[int, int]:
    """(roadside-only cells, occupied cells) within ``radius`` of the true path, summed over ``steps``.

    Roadside-only cells are those of ``occ_roadside_only`` (0 when the sample has no visibility
    targets); occupied cells those of ``occ``.
    """
    near = near_path(grid, true_path(sample), radius)
    occupied = int((_cells(sample, "occ", steps) & near).sum())
    if "occ_roadside_only" not in sample:
        return 0, occupied
    return int((_cells(sample, "occ_roadside_only", steps) & near).sum()), occupied


def pick_message_sample(dataset, grid: BEVGrid, steps, dt: float = 0.5, radius: float = CRITICAL_RADIUS,
                        limit: int = 200) -> dict:
    """The sample of the message figure: the most roadside-only cells near its true path.

    Args:
        dataset: a sequence of samples of the batch contract (one split). grid: the BEV grid.
        steps: the 1-based report horizons; dt: seconds per step. radius: metres around the true path.
        limit: only the first ``limit`` samples are searched.
    Returns:
        {"index", "roadside_cells", "occupied_cells", "rule"}: the first sample with the most
        roadside-only cells within ``radius`` of its true path at ``steps``; where none has any,
        the first with the most occupied cells there. ``rule`` says which, in words.
    """
    n = min(len(dataset), int(limit))
    if n < 1:
        raise ValueError(f"pick_message_sample: the dataset {dataset!r} has no sample")
    counts = [roadside_presence(dataset[i], grid, steps, radius) for i in range(n)]
    road = [c[0] for c in counts]
    if max(road) > 0:
        i = int(np.argmax(road))
        rule = (f"the sample with the most cells of roadside-only actors within {radius:g} m of its true "
                f"path at {_horizons(steps, dt)} ({road[i]} cells; sample {i} of the first {n})")
    else:
        i = int(np.argmax([c[1] for c in counts]))
        rule = (f"no sample has a roadside-only actor within {radius:g} m of its true path: the one with the "
                f"most occupied cells there ({counts[i][1]} cells; sample {i} of the first {n})")
    return {"index": i, "roadside_cells": road[i], "occupied_cells": counts[i][1], "rule": rule}


def _horizons(steps, dt: float = 0.5) -> str:
    """The horizons as a caption writes them: ``1/2/3 s``."""
    return "/".join(f"{s * dt:g}" for s in steps) + " s"


# --------------------------------------------------------------------------- the window
def zoom_window(points, margin: float = ZOOM_MARGIN, min_size=ZOOM_MIN, grid: BEVGrid | None = None) -> tuple:
    """The (x_min, x_max, y_min, y_max) window, metres, that shows ``points`` (P, 2) with a margin.

    The bounding box of the points grows by ``margin`` on every side, then about its centre to at
    least ``min_size`` (x extent, y extent) and until its x / y extent ratio is that of
    ``min_size``. With a ``grid``, a window that fits in it is shifted inside it, and one that
    does not is cut to it.
    """
    p = np.asarray(points, dtype=np.float64).reshape(-1, 2)
    if not len(p) or not np.isfinite(p).all():
        raise ValueError(f"zoom_window: points must be a non-empty finite (P, 2) array, got {p.tolist()!r}")
    (x0, y0), (x1, y1) = p.min(0) - margin, p.max(0) + margin
    sx, sy = max(x1 - x0, min_size[0]), max(y1 - y0, min_size[1])
    aspect = min_size[0] / min_size[1]
    sx, sy = max(sx, aspect * sy), max(sy, sx / aspect)
    cx, cy = (x0 + x1) / 2, (y0 + y1) / 2
    lo, hi = [cx - sx / 2, cy - sy / 2], [cx + sx / 2, cy + sy / 2]
    if grid is not None:
        for k, (g0, g1) in enumerate(((grid.x_min, grid.x_max), (grid.y_min, grid.y_max))):
            shift = max(g0 - lo[k], 0.0) - max(hi[k] - g1, 0.0)
            lo[k], hi[k] = max(lo[k] + shift, g0), min(hi[k] + shift, g1)
    return (float(lo[0]), float(hi[0]), float(lo[1]), float(hi[1]))


def window_points(sample: dict, plans, grid: BEVGrid, steps, radius: float = CRITICAL_RADIUS) -> np.ndarray:
    """(P, 2) what the window must show: the origin, the true path and the ``plans`` (each (T, 2)) up
    to the last of ``steps``, and the centres of the occupied cells within ``radius`` of the true path."""
    last = max(steps)
    path = true_path(sample)
    keep = [path[:last + 1]] + [np.asarray(torch.as_tensor(p).detach().cpu().double())[:last] for p in plans]
    cx, cy = grid.cell_centers_np()
    cells = _cells(sample, "occ", steps).any(0) & near_path(grid, path, radius)
    keep.append(np.stack([cx[cells], cy[cells]], -1))
    return np.concatenate(keep)


# --------------------------------------------------------------------------- the captions
def box_gap(a, b) -> float:
    """Gap in metres between two oriented boxes (x, y, length, width, yaw); 0 when they overlap.

    Two disjoint convex polygons are nearest at a corner of one and an edge of the other, so the
    gap is the smallest corner-to-outline distance either way.
    """
    a, b = (np.asarray(v, dtype=np.float64).reshape(1, 5) for v in (a, b))
    if float(box_overlap_depth(torch.from_numpy(a[0]), torch.from_numpy(b[0]))) > 0:
        return 0.0
    ca, cb = (box_corners_2d(*v.T)[0] for v in (a, b))                         # (4, 2) each
    ra, rb = (np.concatenate([c, c[:1]]) for c in (ca, cb))                   # closed outlines
    return float(min(path_distance(ca, rb).min(), path_distance(cb, ra).min()))


def clearance(traj, agents, agents_valid, last_step: int) -> float:
    """Smallest gap (m) between the ego footprint along ``traj`` and any valid actor box of the same
    step, steps 1..``last_step``; inf without any actor.

    Args:
        traj: (T, 2) waypoints, metres. agents: (T, N, 5) boxes. agents_valid: (T, N) bool.
    """
    ego = ego_boxes(torch.as_tensor(traj).detach().cpu().double())[:last_step].numpy()     # (S, 5)
    boxes = torch.as_tensor(agents).detach().cpu().double().numpy()
    valid = torch.as_tensor(agents_valid).detach().cpu().numpy().astype(bool)
    gaps = [box_gap(ego[t], boxes[t, n]) for t in range(len(ego)) for n in np.flatnonzero(valid[t])]
    return min(gaps) if gaps else math.inf


def along_track(traj, gt, step: int) -> float:
    """How far (m) the waypoint of ``traj`` at the 1-based ``step`` lies ahead (+) of the true one,
    along the true heading there (:func:`~v2xwam_lite.geometry.trajectory_headings`)."""
    gt = torch.as_tensor(gt).detach().cpu().double()
    yaw = float(trajectory_headings(gt)[step - 1])
    d = torch.as_tensor(traj).detach().cpu().double()[step - 1] - gt[step - 1]
    return float(d[0] * math.cos(yaw) + d[1] * math.sin(yaw))


def sample_scores(sample: dict, outputs: dict, steps, dt: float = 0.5,
                  threshold: float = OCC_THRESHOLD) -> dict:
    """One model's numbers on one sample, with the library's metrics.

    Returns:
        {"iou": {"1s", ...}, "iou_roadside_only": {...} or None (no visibility targets), "l2": the
        protocol's L2 at the last horizon (the mean over the steps up to it), "l2_end": the error of
        the last horizon's waypoint, "ahead": its along-track offset (m, + ahead of the truth),
        "clearance": :func:`clearance` up to the last horizon, "collides": the footprint overlaps an
        actor at a step up to it}; IoUs in %, lengths in metres.
    """
    last = max(steps)
    occ, gt, wv = outputs["occ"][None].float(), sample["occ"][None].float(), sample["world_valid"][None]
    iou = occupied_iou(occ, gt, wv, threshold, steps, dt)
    ro = None
    if "occ_roadside_only" in sample:
        ro = SubsetIoUAccumulator(steps, dt, threshold).update(occ, gt, sample["occ_roadside_only"][None],
                                                                wv).compute()
    plan, truth = outputs["traj"].float(), sample["traj"].float()
    l2 = l2_error(plan[None], truth[None], sample["traj_valid"][None], steps, dt)
    hits = footprint_collisions(plan[None, :last], sample["agents"][None, :last].float(),
                                sample["agents_valid"][None, :last])
    return {"iou": iou, "iou_roadside_only": ro, "l2": l2[horizon_label(last, dt)],
            "l2_end": l2["per_step"][last - 1], "ahead": along_track(plan, truth, last),
            "clearance": clearance(plan, sample["agents"], sample["agents_valid"], last),
            "collides": bool(hits.any())}


def _percent(table: dict, steps, dt: float) -> str:
    return " / ".join("--" if not math.isfinite(table[horizon_label(s, dt)]) else
                      f"{table[horizon_label(s, dt)]:.0f}" for s in steps)


def score_caption(name: str, scores: dict, steps, dt: float = 0.5) -> str:
    """Two lines: the model's occupied IoU per horizon (all actors, roadside-only actors), then its plan."""
    end = f"{max(steps) * dt:g} s"
    line = f"{name}: occupied IoU at {_horizons(steps, dt)}: {_percent(scores['iou'], steps, dt)} %"
    if scores["iou_roadside_only"] is not None:
        line += f"; on the roadside-only actors {_percent(scores['iou_roadside_only'], steps, dt)} %"
    ahead, gap = scores["ahead"], scores["clearance"]
    near = ("the plan collides with a vehicle" if scores["collides"] else "no vehicle in the scene"
            if not math.isfinite(gap) else f"clearance to the nearest vehicle {gap:.1f} m")
    side = "ahead of" if ahead >= 0 else "behind"
    return (f"{line}\nL2 up to {end} {scores['l2']:.2f} m; at {end} the plan is {scores['l2_end']:.1f} m "
            f"off, {abs(ahead):.1f} m {side} the truth along the path; up to {end}, {near}")


# --------------------------------------------------------------------------- the two figures' data
def _device(model) -> torch.device:
    p = next(model.parameters(), None)
    return p.device if p is not None else torch.device("cpu")


@torch.no_grad()
def sample_outputs(model, sample: dict) -> dict:
    """The model's outputs on one sample, batch dimension dropped, on the CPU."""
    out = model.eval()(move_batch(collate([sample]), _device(model)))
    return {k: v[0].detach().cpu() for k, v in out.items() if isinstance(v, torch.Tensor) and v.dim() > 1}


def message_view(models: dict, dataset, cfg: ModelConfig, threshold: float = OCC_THRESHOLD,
                 limit: int = 200) -> dict:
    """What the message figure shows: the models on the sample of :func:`pick_message_sample`.

    Args:
        models: {"v2x": the default, "ego_only": its ego-only twin} (the twin may be left out), each
            a V2XWAM in its evaluation weights. dataset: the split. cfg: the default's config.
    Returns:
        {"index", "rule", "sample", "outputs": {key: outputs}, "scores": {key: :func:`sample_scores`},
        "captions": {key: :func:`score_caption`}, "names", "window", "steps", "dt", "threshold",
        "grid"}; ``window`` as :func:`zoom_window` returns it.
    """
    if models.get("v2x") is None or set(models) - set(MODEL_NAMES):
        raise ValueError(f"message_view: models takes the keys {sorted(MODEL_NAMES)} ('v2x', the default, is "
                         f"needed), got {sorted(models)}")
    grid, steps, dt = BEVGrid(cfg.grid), tuple(cfg.report_steps), cfg.step_dt
    pick = pick_message_sample(dataset, grid, steps, dt, limit=limit)
    sample = dataset[pick["index"]]
    outputs = {k: sample_outputs(models[k], sample) for k in MODEL_NAMES if models.get(k) is not None}
    scores = {k: sample_scores(sample, o, steps, dt, threshold) for k, o in outputs.items()}
    captions = {k: score_caption(MODEL_NAMES[k], s, steps, dt) for k, s in scores.items()}
    window = zoom_window(window_points(sample, [o["traj"] for o in outputs.values()], grid, steps), grid=grid)
    return {"index": pick["index"], "rule": pick["rule"], "sample": sample, "outputs": outputs,
            "scores": scores, "captions": captions, "names": {k: MODEL_NAMES[k] for k in outputs},
            "window": window, "steps": steps, "dt": dt, "threshold": threshold, "grid": grid}


@torch.no_grad()
def coupling_view(model, sample: dict, cfg: ModelConfig, speed_scale: float = EDIT_SPEED,
                  lateral_offset: float = EDIT_LATERAL, window: tuple | None = None, plan=None) -> dict:
    """The default's world under its preliminary plan P^(0) and under the edited plan, and the change.

    Both worlds come from the same scene encoding (``model.scene``) through
    :func:`~v2xwam_lite.model.wam.world_under_plan`, so the difference is the edit's alone.
    ``plan``: the model's P^(0) (T, 2) on the sample (``traj_prelim`` of :func:`sample_outputs`),
    computed when not given; ``window``: the panels' window, inside which the change is also measured.

    Returns:
        {"plan", "edited": (T, 2) metres; "occ_plan", "occ_edit", "diff": (T, X, Y); "max_change":
        {"1s", ...} largest |diff| over the grid at each report horizon; "max_change_window": the
        same inside ``window`` (None without one); "speed_scale", "lateral_offset", "caption"}.
    """
    model.eval()
    batch = move_batch(collate([sample]), _device(model))
    scene = model.scene(batch)
    plan = model(batch)["traj_prelim"] if plan is None else torch.as_tensor(plan)[None].to(batch["traj"])
    edited = edit_plan(plan, speed_scale, lateral_offset)
    occ_plan = world_under_plan(model, scene, plan)["occ"][0].cpu()
    occ_edit = world_under_plan(model, scene, edited)["occ"][0].cpu()
    diff = (occ_edit - occ_plan).float()
    steps, dt, grid = tuple(cfg.report_steps), cfg.step_dt, BEVGrid(cfg.grid)
    big = {horizon_label(s, dt): float(diff[s - 1].abs().max()) for s in steps}
    inside = None
    if window is not None:
        cx, cy = grid.cell_centers_np()
        m = torch.from_numpy((cx >= window[0]) & (cx <= window[1]) & (cy >= window[2]) & (cy <= window[3]))
        inside = {horizon_label(s, dt): float(diff[s - 1].abs()[m].max()) if m.any() else 0.0 for s in steps}
    edit = f"speed x{speed_scale:g}" + (f", lateral {lateral_offset:+g} m" if lateral_offset else "")
    values = " / ".join(f"{v:.3f}" for v in big.values())
    caption = (f"the default's predicted occupancy O under its plan P(0) and under P(0) edited ({edit}); "
               f"max |change| of O at {_horizons(steps, dt)}: {values} (probability, whole grid)")
    return {"plan": plan[0].cpu(), "edited": edited[0].cpu(), "occ_plan": occ_plan, "occ_edit": occ_edit,
            "diff": diff, "max_change": big, "max_change_window": inside, "speed_scale": speed_scale,
            "lateral_offset": lateral_offset, "caption": caption}
