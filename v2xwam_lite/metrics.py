"""Evaluation metrics of Sec. 4.1.3: L2 error, collision rate, occupied IoU, flow EPE, transmission cost.

The last section reproduces the UniV2X evaluation code (``univ2x_*`` functions and
:class:`UniV2XMetricAccumulator`, which lists how it differs from the project's own protocol),
for a second measured row group of the report tables (its occupied IoU's ``avg`` pools the horizons).

Every metric is a small accumulator (``update`` per batch, ``compute`` at the end of the split)
holding float64 sums and counts, so the result does not depend on batch size or sample order;
each pure function (``l2_error``, ...) is one accumulator fed one batch. Horizons are 1-based
steps (2, 4, 6 at 0.5 s = 1, 2, 3 s); results are keyed ``"1s"``, ``"2s"``, ``"3s"``, ``"avg"``
(the arithmetic mean of the horizons) and ``"per_step"`` where it applies. A value without any
valid sample is ``nan``.
"""
from __future__ import annotations

import math

import cv2
import numpy as np
import torch

from .config import GridConfig
from .geometry import (
    EGO_CENTER_AHEAD,
    EGO_LENGTH,
    EGO_WIDTH,
    BEVGrid,
    box_corners_2d,
    box_overlap_depth,
    ego_boxes,
    points_in_boxes_2d,
    wrap_angle,
)

DEFAULT_STEPS = (2, 4, 6)
# The UniV2X / UniAD planning evaluation raster: 0.5 m cells over [-50, 50] m on both axes.
UNIV2X_RES = 0.5
UNIV2X_RANGE = 50.0
UNIV2X_CELLS = round(2 * UNIV2X_RANGE / UNIV2X_RES)                          # 200 along each axis
UNIV2X_GRID = GridConfig(x_min=-UNIV2X_RANGE, x_max=UNIV2X_RANGE, y_min=-UNIV2X_RANGE, y_max=UNIV2X_RANGE,
                         nx=UNIV2X_CELLS, ny=UNIV2X_CELLS)
# Their occupancy IoU is also reported on the central 30 x 30 m square (cells 70:130 of 200).
UNIV2X_NEAR = 30.0


def horizon_label(step: int, dt: float = 0.5) -> str:
    """Name of a 1-based step as a time, e.g. step 4 at 0.5 s -> ``"2s"``."""
    return f"{step * dt:g}s"


def _check_steps(steps, horizon: int) -> tuple:
    steps = tuple(int(s) for s in steps)
    if not steps or min(steps) < 1 or max(steps) > horizon:
        raise ValueError(f"steps={steps} must be 1-based steps within 1..{horizon}")
    return steps


def _ratio(num, den, scale: float = 1.0):
    """Elementwise ``scale * num / den`` with nan where ``den`` is 0 (numpy float64)."""
    num, den = np.asarray(num, dtype=np.float64), np.asarray(den, dtype=np.float64)
    with np.errstate(invalid="ignore", divide="ignore"):
        return np.where(den > 0, scale * num / np.where(den > 0, den, 1.0), np.nan)


def _table(values: dict, steps, dt: float) -> dict:
    """Horizon dict ``{"1s": .., "2s": .., "avg": ..}`` from {step: value}."""
    out = {horizon_label(s, dt): float(values[s]) for s in steps}
    out["avg"] = float(np.mean([values[s] for s in steps]))
    return out


def _f64(x: torch.Tensor) -> np.ndarray:
    return x.detach().to("cpu", torch.float64).numpy()


def _shape(x, shape: tuple, name: str) -> torch.Tensor:
    """Tensor of ``x`` checked against ``shape`` (None = any size)."""
    x = torch.as_tensor(x)
    if x.dim() != len(shape) or any(s is not None and s != g for s, g in zip(shape, x.shape)):
        raise ValueError(f"{name} has shape {tuple(x.shape)}, expected {shape}")
    return x


# --------------------------------------------------------------------------- L2
class L2Accumulator:
    """L2 error of the ego waypoints, accumulated over a split.

    At horizon h the value averages the waypoint errors of steps 1..h (Sec. 4.1.3: "from the
    current time up to that horizon"), pooled over every valid (sample, step) pair of the split.
    """

    def __init__(self, steps=DEFAULT_STEPS, dt: float = 0.5):
        self.steps, self.dt = tuple(steps), dt
        self.err_sum = self.count = None                                       # (T,) float64

    def update(self, pred, gt, valid=None) -> "L2Accumulator":
        """Add a batch. pred, gt: (B, T, 2) metres; valid: (B, T) bool (None: all valid)."""
        gt = _shape(gt, (None, None, 2), "gt")
        pred = _shape(pred, tuple(gt.shape), "pred")
        if valid is None:
            valid = torch.ones(gt.shape[:2], dtype=torch.bool)
        valid = _shape(valid, tuple(gt.shape[:2]), "valid")
        _check_steps(self.steps, gt.shape[1])
        v = valid.bool().to(gt.device)
        err = torch.linalg.vector_norm(pred.to(gt.dtype) - gt, dim=-1) * v    # (B, T)
        e, c = _f64(err).sum(0), _f64(v).sum(0)
        self.err_sum = e if self.err_sum is None else self.err_sum + e
        self.count = c if self.count is None else self.count + c
        return self

    def compute(self) -> dict:
        """dict 1s/2s/3s/avg (metres, cumulative mean) and per_step (list, metres)."""
        if self.err_sum is None:
            return {**{horizon_label(s, self.dt): math.nan for s in self.steps}, "avg": math.nan,
                    "per_step": []}
        cum = _ratio(np.cumsum(self.err_sum), np.cumsum(self.count))            # (T,)
        out = _table({s: cum[s - 1] for s in self.steps}, self.steps, self.dt)
        out["per_step"] = _ratio(self.err_sum, self.count).tolist()
        return out


def l2_error(pred, gt, valid=None, steps=DEFAULT_STEPS, dt: float = 0.5) -> dict:
    """L2 error at each horizon, averaged over steps 1..h, plus per-step values and their average.

    Args:
        pred, gt: (B, T, 2) waypoints, metres. valid: (B, T) bool or None.
    Returns:
        dict ``"1s"``, ``"2s"``, ``"3s"``, ``"avg"`` (metres) and ``"per_step"`` (T floats).
    """
    return L2Accumulator(steps, dt).update(pred, gt, valid).compute()


# --------------------------------------------------------------------------- collision
def footprint_collisions(traj, agents, agents_valid) -> torch.Tensor:
    """Exact oriented-box collision of the ego footprint with any valid agent at each step.

    Args:
        traj: (B, T, 2) metres. agents: (B, T, N, 5) x, y, length, width, yaw. agents_valid: (B, T, N).
    Returns:
        (B, T) bool: the separating-axis test finds no separating axis (touching is not a collision).
    """
    if agents.shape[2] == 0:
        return torch.zeros(traj.shape[:2], dtype=torch.bool, device=traj.device)
    ego = ego_boxes(traj.to(agents.dtype))                                     # (B, T, 5)
    depth = box_overlap_depth(ego[:, :, None], agents)                         # (B, T, N)
    return ((depth > 0) & agents_valid.bool()).any(-1)


def _univ2x_offsets(device) -> tuple[torch.Tensor, torch.Tensor]:
    """Cell indices covered by the unrotated footprint at the origin (cell centres inside)."""
    n = UNIV2X_CELLS
    centres = -UNIV2X_RANGE + (torch.arange(n, dtype=torch.float64, device=device) + 0.5) * UNIV2X_RES
    x_lo, x_hi = EGO_CENTER_AHEAD - EGO_LENGTH / 2, EGO_CENTER_AHEAD + EGO_LENGTH / 2
    ki = torch.nonzero((centres >= x_lo) & (centres <= x_hi)).flatten()
    kj = torch.nonzero(centres.abs() <= EGO_WIDTH / 2).flatten()
    gi, gj = torch.meshgrid(ki, kj, indexing="ij")
    return gi.flatten().double(), gj.flatten().double()                        # (F,), (F,)


def _univ2x_footprint_cells(traj) -> tuple[torch.Tensor, torch.Tensor]:
    """(B, T, F) x and y cell indices (float64) of the UniV2X footprint at each waypoint.

    The cells of the footprint at the origin are shifted by waypoint / 0.5 m, truncated to
    integer cells and clipped to the 200 x 200 lattice over [-50, 50] m.
    """
    oi, oj = _univ2x_offsets(traj.device)
    t = traj.double()
    ii = torch.floor(oi + t[..., 0, None] / UNIV2X_RES).clamp(0, UNIV2X_CELLS - 1)   # (B, T, F)
    jj = torch.floor(oj + t[..., 1, None] / UNIV2X_RES).clamp(0, UNIV2X_CELLS - 1)
    return ii, jj


def univ2x_footprint_collisions(traj, agents, agents_valid) -> torch.Tensor:
    """Collision check of the UniV2X (UniAD) planning evaluation, per step.

    The footprint is NOT rotated: the cells whose centres lie in the axis-aligned 4.084 x 1.85 m
    box (0.5 m ahead along +x) at the origin are shifted by waypoint / 0.5 m, truncated to
    integer cells and clipped to the 200 x 200 grid over [-50, 50] m; the step collides when any
    of those cells is occupied. Occupied cells are those whose centre lies inside a valid agent box
    (their own ground-truth raster, one row and column larger, is :func:`univ2x_box_raster`,
    tested against by :func:`univ2x_raster_collisions`).

    Args:
        traj: (B, T, 2) metres. agents: (B, T, N, 5). agents_valid: (B, T, N).
    Returns:
        (B, T) bool.
    """
    if agents.shape[2] == 0:
        return torch.zeros(traj.shape[:2], dtype=torch.bool, device=traj.device)
    ii, jj = _univ2x_footprint_cells(traj)
    cx, cy = -UNIV2X_RANGE + (ii + 0.5) * UNIV2X_RES, -UNIV2X_RANGE + (jj + 0.5) * UNIV2X_RES
    a = agents.double()
    inside = points_in_boxes_2d(cx, cy, a[..., 0], a[..., 1], a[..., 2], a[..., 3], a[..., 4])  # (B, T, F, N)
    return (inside & agents_valid.bool()[:, :, None, :]).any(-1).any(-1)


class CollisionAccumulator:
    """Collision rate (percent) accumulated over a split; see :func:`collision_rate`."""

    def __init__(self, steps=DEFAULT_STEPS, dt: float = 0.5, protocol: str = "ours"):
        if protocol not in ("ours", "univ2x"):
            raise ValueError(f"collision protocol {protocol!r}; choose 'ours' or 'univ2x'")
        self.steps, self.dt, self.protocol = tuple(steps), dt, protocol
        self.sums = None   # dict of (T,) float64: step_hits, step_den, cum_hits, cum_den

    def update(self, pred, gt, agents, agents_valid, valid=None) -> "CollisionAccumulator":
        """Add a batch. pred, gt: (B, T, 2); agents: (B, T, N, 5); agents_valid: (B, T, N); valid: (B, T)."""
        gt = _shape(gt, (None, None, 2), "gt")
        B, T = gt.shape[:2]
        pred = _shape(pred, (B, T, 2), "pred")
        agents = _shape(agents, (B, T, None, 5), "agents").to(gt.device)
        agents_valid = _shape(agents_valid, tuple(agents.shape[:3]), "agents_valid").to(gt.device)
        valid = torch.ones(B, T, dtype=torch.bool) if valid is None else _shape(valid, (B, T), "valid")
        _check_steps(self.steps, T)
        check = footprint_collisions if self.protocol == "ours" else univ2x_footprint_collisions
        counted = valid.bool().to(gt.device) & ~check(gt, agents, agents_valid)   # (B, T) not excluded
        hit = check(pred, agents, agents_valid) & counted                          # (B, T)
        if self.protocol == "ours":
            new = {"step_hits": hit.sum(0), "step_den": counted.sum(0),
                   "cum_hits": (hit.cumsum(1) > 0).sum(0), "cum_den": (counted.cumsum(1) > 0).sum(0)}
        else:
            new = {"step_hits": hit.sum(0), "step_den": torch.full((T,), B)}
        new = {k: _f64(x) for k, x in new.items()}
        self.sums = new if self.sums is None else {k: self.sums[k] + new[k] for k in new}
        return self

    def compute(self) -> dict:
        """dict 1s/2s/3s/avg and per_step, percent."""
        if self.sums is None:
            return {**{horizon_label(s, self.dt): math.nan for s in self.steps}, "avg": math.nan,
                    "per_step": []}
        per_step = _ratio(self.sums["step_hits"], self.sums["step_den"], 100.0)
        if self.protocol == "ours":
            cum = _ratio(self.sums["cum_hits"], self.sums["cum_den"], 100.0)
            out = _table({s: cum[s - 1] for s in self.steps}, self.steps, self.dt)
        else:
            out = _table({s: per_step[s - 1] for s in self.steps}, self.steps, self.dt)
        out["per_step"] = per_step.tolist()
        return out


def collision_rate(pred, gt, agents, agents_valid, steps=DEFAULT_STEPS, protocol: str = "ours",
                   valid=None, dt: float = 0.5) -> dict:
    """Collision rate of the planned trajectory, percent (Sec. 4.1.3).

    ``protocol="ours"``: the ego footprint (4.084 x 1.85 m, centred 0.5 m ahead of the waypoint,
    oriented along the trajectory heading) is tested against every future vehicle-class actor
    box of the same step with an exact separating-axis test. A step at which the ground-truth
    trajectory also collides (or whose ground truth is invalid) is excluded, from the count and
    from the denominator. A sample collides by horizon h when any non-excluded step 1..h
    collides; the rate at h is the fraction of the samples with a non-excluded step in 1..h that
    collide by h. ``per_step`` gives the plain per-step rate over the non-excluded samples.

    ``protocol="univ2x"`` reproduces the UniV2X (UniAD) evaluation code, which differs in four
    ways: the footprint is not rotated with the heading (axis-aligned, 0.5 m ahead along +x);
    it is checked on a 0.5 m raster over [-50, 50] m (cells shifted by truncated waypoint/0.5,
    clipped to the border) rather than exactly; rates are per step at steps 2/4/6, not
    cumulative; and excluded steps stay in the denominator (every sample counts at every step).

    Args:
        pred, gt: (B, T, 2) metres. agents: (B, T, N, 5) x, y, length, width, yaw (vehicle class).
        agents_valid: (B, T, N) bool. valid: (B, T) bool ground-truth validity or None.
    Returns:
        dict ``"1s"``, ``"2s"``, ``"3s"``, ``"avg"`` and ``"per_step"``, percent.
    """
    return CollisionAccumulator(steps, dt, protocol).update(pred, gt, agents, agents_valid, valid).compute()


# --------------------------------------------------------------------------- world
class OccupiedIoUAccumulator:
    """Occupied IoU per horizon (percent): intersections and unions summed over the whole split."""

    def __init__(self, steps=DEFAULT_STEPS, dt: float = 0.5, threshold: float = 0.30):
        self.steps, self.dt, self.threshold = tuple(steps), dt, threshold
        self.inter = {s: 0.0 for s in self.steps}
        self.union = {s: 0.0 for s in self.steps}

    def update(self, pred_prob, gt, world_valid) -> "OccupiedIoUAccumulator":
        """Add a batch. pred_prob, gt: (B, T, X, Y); world_valid: (B, T) bool."""
        gt = _shape(gt, (None, None, None, None), "gt")
        pred_prob = _shape(pred_prob, tuple(gt.shape), "pred_prob").to(gt.device)
        world_valid = _shape(world_valid, tuple(gt.shape[:2]), "world_valid").bool().to(gt.device)
        _check_steps(self.steps, gt.shape[1])
        for s in self.steps:
            sel = world_valid[:, s - 1]                                        # (B,)
            p, g = pred_prob[sel, s - 1] >= self.threshold, gt[sel, s - 1] > 0.5
            self.inter[s] += float((p & g).sum())
            self.union[s] += float((p | g).sum())
        return self

    def compute(self) -> dict:
        """dict 1s/2s/3s/avg, percent (nan at a horizon without any occupied cell)."""
        return _table({s: _ratio(self.inter[s], self.union[s], 100.0) for s in self.steps}, self.steps,
                      self.dt)


def occupied_iou(pred_prob, gt, world_valid, threshold: float = 0.30, steps=DEFAULT_STEPS,
                 dt: float = 0.5) -> dict:
    """Occupied IoU between predicted (prob >= threshold) and ground-truth (> 0.5) cells, percent.

    Per horizon step, only samples whose horizon is world-valid; intersections and unions are
    summed over all samples before dividing (not averaged per sample).

    Args:
        pred_prob: (B, T, X, Y) probabilities. gt: (B, T, X, Y). world_valid: (B, T) bool.
    Returns:
        dict ``"1s"``, ``"2s"``, ``"3s"``, ``"avg"``.
    """
    return OccupiedIoUAccumulator(steps, dt, threshold).update(pred_prob, gt, world_valid).compute()


class SubsetIoUAccumulator:
    """Occupied IoU (percent) on the cells of a subset of the actors, per horizon, over a split.

    With P the predicted cells (prob >= threshold), G the ground-truth cells (> 0.5) and S the
    subset's ground truth (the given subset mask within G), intersection and union are restricted
    to S | (P & ~(G & ~S)): the subset's cells, and the predicted cells that are no other actor's
    ground truth. So ``IoU_S = |P & S| / (|S| + |P & ~G|)``: a prediction on another actor's cells
    counts neither way, a prediction on free cells counts against every subset, and with S = G it
    is :class:`OccupiedIoUAccumulator`'s IoU. Sums run over the world-valid samples of each horizon.
    """

    def __init__(self, steps=DEFAULT_STEPS, dt: float = 0.5, threshold: float = 0.30):
        self.steps, self.dt, self.threshold = tuple(steps), dt, threshold
        self.inter = {s: 0.0 for s in self.steps}
        self.union = {s: 0.0 for s in self.steps}

    def update(self, pred_prob, gt, subset, world_valid) -> "SubsetIoUAccumulator":
        """Add a batch. pred_prob, gt: (B, T, X, Y); subset: (B, T, X, Y) bool; world_valid: (B, T) bool."""
        gt = _shape(gt, (None, None, None, None), "gt")
        pred_prob = _shape(pred_prob, tuple(gt.shape), "pred_prob").to(gt.device)
        subset = _shape(subset, tuple(gt.shape), "subset").bool().to(gt.device)
        world_valid = _shape(world_valid, tuple(gt.shape[:2]), "world_valid").bool().to(gt.device)
        _check_steps(self.steps, gt.shape[1])
        for s in self.steps:
            sel = world_valid[:, s - 1]                                        # (B,)
            p, g = pred_prob[sel, s - 1] >= self.threshold, gt[sel, s - 1] > 0.5
            own = subset[sel, s - 1] & g                                       # S
            self.inter[s] += float((p & own).sum())
            self.union[s] += float(own.sum() + (p & ~g).sum())
        return self

    def compute(self) -> dict:
        """dict 1s/2s/3s/avg, percent (nan at a horizon whose restricted union is empty)."""
        return _table({s: _ratio(self.inter[s], self.union[s], 100.0) for s in self.steps}, self.steps,
                      self.dt)


class FlowEPEAccumulator:
    """Dynamic flow end-point error per horizon (metres): error sums and cell counts over the split."""

    def __init__(self, steps=DEFAULT_STEPS, dt: float = 0.5):
        self.steps, self.dt = tuple(steps), dt
        self.err = {s: 0.0 for s in self.steps}
        self.count = {s: 0.0 for s in self.steps}

    def update(self, pred_flow, gt_flow, flow_valid, world_valid) -> "FlowEPEAccumulator":
        """Add a batch.

        pred_flow, gt_flow: (B, T, 2, X, Y) metres; flow_valid: (B, T, X, Y); world_valid: (B, T).
        """
        gt_flow = _shape(gt_flow, (None, None, 2, None, None), "gt_flow")
        B, T, _, X, Y = gt_flow.shape
        pred_flow = _shape(pred_flow, tuple(gt_flow.shape), "pred_flow").to(gt_flow.device)
        flow_valid = _shape(flow_valid, (B, T, X, Y), "flow_valid").bool().to(gt_flow.device)
        world_valid = _shape(world_valid, (B, T), "world_valid").bool().to(gt_flow.device)
        _check_steps(self.steps, T)
        for s in self.steps:
            m = flow_valid[:, s - 1] & world_valid[:, s - 1, None, None]      # (B, X, Y)
            d = pred_flow[:, s - 1].to(gt_flow.dtype) - gt_flow[:, s - 1]     # (B, 2, X, Y)
            e = torch.sqrt((d * d).sum(1))                                     # (B, X, Y)
            self.err[s] += float(e[m].double().sum())
            self.count[s] += float(m.sum())
        return self

    def compute(self) -> dict:
        """dict 1s/2s/3s/avg, metres."""
        return _table({s: _ratio(self.err[s], self.count[s]) for s in self.steps}, self.steps, self.dt)


def flow_epe(pred_flow, gt_flow, flow_valid, world_valid, steps=DEFAULT_STEPS, dt: float = 0.5) -> dict:
    """Dynamic flow EPE: mean ||V - V*|| (metres) over valid dynamic-actor cells at each horizon.

    Args:
        pred_flow, gt_flow: (B, T, 2, X, Y) metres. flow_valid: (B, T, X, Y) bool (dynamic-actor
            cells). world_valid: (B, T) bool.
    Returns:
        dict ``"1s"``, ``"2s"``, ``"3s"``, ``"avg"``.
    """
    return FlowEPEAccumulator(steps, dt).update(pred_flow, gt_flow, flow_valid, world_valid).compute()


def transmission_cost(message_bytes: float, hz: float = 2.0) -> float:
    """Transmission cost in B/s: bytes per message (payload + scales) times the message rate."""
    return float(message_bytes) * float(hz)


# --------------------------------------------------------------------------- the table
class MetricAccumulator:
    """All Sec. 4.1.3 metrics over a split, from model outputs and batches.

    ``update(outputs, batch)`` reads outputs traj, occ, flow, message_bytes and batch traj,
    traj_valid, agents, agents_valid, occ, world_valid, flow, flow_valid. ``compute()`` returns
    the flat table: l2_1s .. l2_avg, collision_1s .. collision_avg, iou_1s .. iou_avg,
    epe_1s .. epe_avg, bytes_per_s (mean bytes per sample times ``hz``).
    """

    def __init__(self, steps=DEFAULT_STEPS, dt: float = 0.5, threshold: float = 0.30, hz: float = 2.0,
                 protocol: str = "ours"):
        self.steps, self.dt, self.threshold, self.hz, self.protocol = (tuple(steps), dt, threshold, hz,
                                                                       protocol)
        self.reset()

    def reset(self) -> None:
        self.l2 = L2Accumulator(self.steps, self.dt)
        self.col = CollisionAccumulator(self.steps, self.dt, self.protocol)
        self.iou = OccupiedIoUAccumulator(self.steps, self.dt, self.threshold)
        self.epe = FlowEPEAccumulator(self.steps, self.dt)
        self.bytes, self.samples = 0.0, 0

    def update(self, outputs: dict, batch: dict) -> None:
        """Add one batch of model outputs and its batch dict."""
        for name, d, keys in (("outputs", outputs, ("traj", "occ", "flow")),
                              ("batch", batch, ("traj", "traj_valid", "agents", "agents_valid", "occ",
                                                "world_valid", "flow", "flow_valid"))):
            missing = [k for k in keys if k not in d]
            if missing:
                raise ValueError(f"MetricAccumulator.update: {name} lacks key(s) {missing}")
        with torch.no_grad():
            self.l2.update(outputs["traj"], batch["traj"], batch["traj_valid"])
            self.col.update(outputs["traj"], batch["traj"], batch["agents"], batch["agents_valid"],
                            batch["traj_valid"])
            self.iou.update(outputs["occ"], batch["occ"], batch["world_valid"])
            self.epe.update(outputs["flow"], batch["flow"], batch["flow_valid"], batch["world_valid"])
        B = int(batch["traj"].shape[0])
        self.bytes += float(outputs.get("message_bytes", 0) or 0) * B
        self.samples += B

    def compute(self) -> dict:
        """The flat metric table (floats)."""
        table = {}
        for prefix, acc in (("l2", self.l2), ("collision", self.col), ("iou", self.iou), ("epe", self.epe)):
            res = acc.compute()
            table.update({f"{prefix}_{k}": v for k, v in res.items() if k != "per_step"})
        mean_bytes = self.bytes / self.samples if self.samples else math.nan
        table["bytes_per_s"] = transmission_cost(mean_bytes, self.hz)
        return table


# --------------------------------------------------------------------------- resampling over samples
TALLY_KEYS = {"outputs": ("traj", "occ", "flow"),
              "batch": ("traj", "traj_valid", "agents", "agents_valid", "occ", "world_valid", "flow",
                        "flow_valid")}


class SampleTallies:
    """Each sample's share of every :class:`MetricAccumulator` sum, so the metrics of any subset
    or resample of the samples can be recomputed exactly.

    Every Sec. 4.1.3 metric is a ratio of sums over samples (L2 errors over valid steps,
    colliding over counted samples, intersections over unions, flow errors over cells). A
    sample's share is what :class:`MetricAccumulator` adds when given that sample alone;
    :meth:`table` adds the shares of the chosen samples and divides as the accumulator does, so
    ``table()`` over all samples is ``MetricAccumulator.compute()`` on the same batches (without
    ``bytes_per_s``). :func:`paired_bootstrap` resamples two models' tallies of the same samples.

    ``cells``: a batch key of a (B, T, X, Y) bool mask of some actors' cells (``occ_roadside_only``,
    ``occ_ego_seen``, ``occ_moving`` of ``ablate.moving_cells``); the IoU shares are then those of
    :class:`SubsetIoUAccumulator` on that subset, the other metrics are unchanged.
    """

    def __init__(self, steps=DEFAULT_STEPS, dt: float = 0.5, threshold: float = 0.30,
                 cells: str | None = None):
        self.steps, self.dt, self.threshold, self.cells = tuple(steps), dt, threshold, cells
        self.parts: dict[str, list] = {}
        self.ids: list[tuple] = []
        self._stacked: dict | None = None

    def __len__(self) -> int:
        return len(self.ids)

    def update(self, outputs: dict, batch: dict) -> None:
        """Add one batch (the keys :class:`MetricAccumulator` reads), sample by sample."""
        B = int(batch["traj"].shape[0])
        meta = batch.get("meta") or {}
        for i in range(B):
            acc = MetricAccumulator(self.steps, self.dt, self.threshold)
            acc.update({k: outputs[k][i:i + 1] for k in TALLY_KEYS["outputs"]},
                       {k: batch[k][i:i + 1] for k in TALLY_KEYS["batch"]})
            iou = acc.iou
            if self.cells is not None:
                iou = SubsetIoUAccumulator(self.steps, self.dt, self.threshold).update(
                    outputs["occ"][i:i + 1], batch["occ"][i:i + 1], batch[self.cells][i:i + 1],
                    batch["world_valid"][i:i + 1])
            part = {"l2_err": acc.l2.err_sum, "l2_count": acc.l2.count,
                    **{f"col_{k}": v for k, v in acc.col.sums.items()},
                    "iou_inter": [iou.inter[s] for s in self.steps],
                    "iou_union": [iou.union[s] for s in self.steps],
                    "epe_err": [acc.epe.err[s] for s in self.steps],
                    "epe_count": [acc.epe.count[s] for s in self.steps]}
            for k, v in part.items():
                self.parts.setdefault(k, []).append(np.asarray(v, dtype=np.float64))
            self._stacked = None
            self.ids.append(tuple(str(meta[k][i]) for k in sorted(meta)
                                  if isinstance(meta[k], (list, tuple))))

    def save(self, path) -> None:
        """Write the shares, sample ids and settings to an ``.npz`` file (atomically)."""
        from pathlib import Path

        path = Path(path)
        arrays = {f"part_{k}": np.stack(v) for k, v in self.parts.items()}
        tmp = path.with_name(path.name + ".tmp.npz")
        np.savez(tmp, ids=np.asarray(self.ids, dtype=str), steps=np.asarray(self.steps),
                 settings=np.asarray([self.dt, self.threshold]), cells=np.asarray(self.cells or ""), **arrays)
        tmp.replace(path)

    @classmethod
    def load(cls, path) -> "SampleTallies":
        """The tallies :meth:`save` wrote; an unreadable file raises ValueError naming it."""
        try:
            with np.load(path) as f:
                dt, threshold = (float(v) for v in f["settings"])
                out = cls(tuple(int(v) for v in f["steps"]), dt, threshold, str(f["cells"]) or None)
                out.ids = [tuple(row) for row in f["ids"].tolist()]
                out.parts = {k[5:]: list(f[k]) for k in f.files if k.startswith("part_")}
        except (OSError, KeyError, ValueError) as e:
            raise ValueError(f"{path}: not a SampleTallies file ({e})") from None
        return out

    def _sums(self, idx) -> dict:
        if self._stacked is None:
            self._stacked = {k: np.stack(v) for k, v in self.parts.items()}
        return {k: v[idx].sum(0) for k, v in self._stacked.items()}

    def table(self, idx=None) -> dict:
        """The flat metric table (l2_*, collision_*, iou_*, epe_*) of the samples ``idx``.

        ``idx``: sample indices, repeats allowed (a bootstrap resample), or a boolean mask;
        None: all samples.
        """
        if not self.ids:
            raise ValueError("SampleTallies.table: no sample was added")
        idx = np.arange(len(self)) if idx is None else np.asarray(idx)
        s = self._sums(idx)
        acc = MetricAccumulator(self.steps, self.dt, self.threshold)
        acc.l2.err_sum, acc.l2.count = s["l2_err"], s["l2_count"]
        acc.col.sums = {k[4:]: v for k, v in s.items() if k.startswith("col_")}
        for j, step in enumerate(self.steps):
            acc.iou.inter[step], acc.iou.union[step] = s["iou_inter"][j], s["iou_union"][j]
            acc.epe.err[step], acc.epe.count[step] = s["epe_err"][j], s["epe_count"][j]
        out = acc.compute()
        out.pop("bytes_per_s")
        return out


def paired_bootstrap(base, other, metric: str, resamples: int = 1000, seed: int = 0, level: float = 0.95,
                     idx=None) -> dict:
    """Change of ``metric`` from ``base`` to ``other`` on the same samples, with a bootstrap interval.

    ``base`` and ``other`` are :class:`SampleTallies` of the same samples in the same order (same
    ids), or equally long lists of them (one pair per seed: the change is then the mean over the
    pairs). Each resample draws samples with replacement (from ``idx``, a subset given as indices
    or a boolean mask, when given), the same draw for every model, and recomputes each model's
    metric as the split metric is computed (ratios of sums), so the interval is that of the
    (seed-mean) difference of paired split-level metrics.

    ``metric``: one metric name, or several (one resampling for all; a dict per name is returned).

    Returns:
        {"change": other - base on the samples themselves, "lo", "hi": the percentile interval at
        ``level``, "resamples", "samples"}; nan where the metric is undefined on the samples.
    """
    bases = base if isinstance(base, (list, tuple)) else [base]
    others = other if isinstance(other, (list, tuple)) else [other]
    if len(bases) != len(others) or not bases:
        raise ValueError(f"paired_bootstrap: {len(bases)} base and {len(others)} other tallies; pair them")
    if any(t.ids != bases[0].ids for t in bases + others):
        raise ValueError("paired_bootstrap: the tallies do not hold the same samples in the same order")
    pool = np.arange(len(bases[0])) if idx is None else np.asarray(idx)
    if pool.dtype == bool:
        pool = np.flatnonzero(pool)
    names = (metric,) if isinstance(metric, str) else tuple(metric)

    def change(pick) -> np.ndarray:
        tables = [(b.table(pick), o.table(pick)) for b, o in zip(bases, others)]
        return np.asarray([np.mean([to[m] - tb[m] for tb, to in tables]) for m in names])

    rng = np.random.default_rng(seed)
    draws = np.stack([change(pool[rng.integers(0, len(pool), len(pool))]) for _ in range(resamples)])
    full = change(pool)
    a = (1.0 - level) / 2.0
    out = {}
    for j, m in enumerate(names):
        d = draws[:, j][np.isfinite(draws[:, j])]
        lo, hi = np.quantile(d, [a, 1.0 - a]) if len(d) else (math.nan, math.nan)
        out[m] = {"change": float(full[j]), "lo": float(lo), "hi": float(hi), "resamples": int(resamples),
                  "samples": int(len(pool))}
    return out[metric] if isinstance(metric, str) else out


# --------------------------------------------------------------------------- the UniV2X protocol
def interpolate_track_gaps(boxes, valid) -> tuple[torch.Tensor, torch.Tensor]:
    """Boxes of the steps a track misses between two of its annotated steps, interpolated linearly.

    UniV2X's data converter fills such gaps before anything is evaluated: the centre moves
    linearly in time between the two annotated steps around the gap, the yaw turns the shorter
    way, length and width are those of the earlier step. Steps before a track's first or after its
    last annotated step stay empty. The steps of a sample are equally spaced (0.5 s), so the
    interpolation weight is the step fraction.

    Args:
        boxes: (..., S, N, 5) x, y, length, width, yaw of N track slots at S steps.
        valid: (..., S, N) bool, the annotated entries.
    Returns:
        (boxes, valid) of the same shapes; filled entries are valid.
    """
    boxes = torch.as_tensor(boxes)
    valid = _shape(valid, tuple(boxes.shape[:-1]), "valid").bool().to(boxes.device)
    S = boxes.shape[-3]
    s = torch.arange(S, device=boxes.device)[:, None].expand(valid.shape)      # (..., S, N) step index
    prev = torch.where(valid, s, -1).cummax(dim=-2).values                     # last annotated step <= s
    nxt = torch.where(valid, s, S).flip(-2).cummin(dim=-2).values.flip(-2)     # first annotated step >= s
    gap = ~valid & (prev >= 0) & (nxt < S)
    p0 = boxes.gather(-3, prev.clamp(min=0)[..., None].expand(boxes.shape))   # (..., S, N, 5)
    p1 = boxes.gather(-3, nxt.clamp(max=S - 1)[..., None].expand(boxes.shape))
    r = ((s - prev) / (nxt - prev).clamp(min=1)).to(boxes.dtype)[..., None]    # (..., S, N, 1) in (0, 1)
    filled = torch.cat([p0[..., :2] + r * (p1[..., :2] - p0[..., :2]), p0[..., 2:4],
                        wrap_angle(p0[..., 4:] + r * wrap_angle(p1[..., 4:] - p0[..., 4:]))], -1)
    return torch.where(gap[..., None], filled, boxes), valid | gap


def univ2x_box_raster(boxes, valid, grid: GridConfig = UNIV2X_GRID) -> torch.Tensor:
    """Occupancy raster of the UniV2X ground truth: box polygons on their lattice, corners snapped to it.

    Each valid box's four corners are rounded to the nearest lattice point, (c - min) / cell as
    their label generator does, and the polygon through them is filled with ``cv2.fillPoly``,
    which includes the boundary: a box aligned with the lattice covers one row and one column
    past its +x and +y edges more than the cells whose centres lie inside it.

    Args:
        boxes: (..., N, 5) x, y, length, width, yaw, metres. valid: (..., N) bool.
        grid: the lattice (default: 0.5 m cells over [-50, 50] m on both axes).
    Returns:
        (..., nx, ny) bool, index i along x and j along y.
    """
    g = BEVGrid(grid)
    boxes = torch.as_tensor(boxes)
    valid = _shape(valid, tuple(boxes.shape[:-1]), "valid")
    lead, n = boxes.shape[:-2], boxes.shape[-2]
    m = math.prod(lead)
    b = _f64(boxes).reshape(m, n, 5)                                           # (M, N, 5)
    corners = box_corners_2d(b[..., 0], b[..., 1], b[..., 2], b[..., 3], b[..., 4])   # (M, N, 4, 2)
    ci, cj = g.metric_to_cell(corners[..., 0], corners[..., 1])
    pts = np.stack([np.round(cj), np.round(ci)], -1).astype(np.int32)         # cv2 points are (column, row)
    out = np.zeros((m, g.nx, g.ny), np.uint8)
    for a, k in zip(*np.nonzero(valid.detach().cpu().bool().reshape(m, n).numpy())):
        cv2.fillPoly(out[a], [pts[a, k]], 1)
    return torch.from_numpy(out.astype(bool)).reshape(*lead, g.nx, g.ny).to(boxes.device)


def univ2x_raster_collisions(traj, raster) -> torch.Tensor:
    """Box collision of the UniV2X evaluation: any cell of the unrotated footprint occupied, per step.

    Args:
        traj: (B, S, 2) waypoints, metres. raster: (B, S, 200, 200) bool occupancy on their lattice
            at the same steps (:func:`univ2x_box_raster`).
    Returns:
        (B, S) bool.
    """
    traj = _shape(traj, (None, None, 2), "traj")
    raster = _shape(raster, (*traj.shape[:2], UNIV2X_CELLS, UNIV2X_CELLS), "raster").bool().to(traj.device)
    ii, jj = _univ2x_footprint_cells(traj)                                     # (B, S, F)
    b = torch.arange(traj.shape[0], device=traj.device)[:, None, None]
    s = torch.arange(traj.shape[1], device=traj.device)[None, :, None]
    return raster[b, s, ii.long(), jj.long()].any(-1)


def univ2x_ground_truth(agents, agents_valid, steps=DEFAULT_STEPS) -> torch.Tensor:
    """UniV2X obstacle raster at the 1-based ``steps``: track gaps filled, then boxes rasterized.

    Args:
        agents: (B, T + 1, N, 5) boxes at steps 0 (present) .. T (batch key ``agents_univ2x``).
        agents_valid: (B, T + 1, N) bool.
    Returns:
        (B, len(steps), 200, 200) bool.
    """
    agents = _shape(agents, (None, None, None, 5), "agents_univ2x")
    _check_steps(steps, agents.shape[1] - 1)
    boxes, valid = interpolate_track_gaps(agents, agents_valid)
    idx = [int(s) for s in steps]                                              # step s sits at index s
    return univ2x_box_raster(boxes[:, idx], valid[:, idx])


def to_univ2x_lattice(x, grid: GridConfig) -> torch.Tensor:
    """A (..., X, Y) map on ``grid`` read at the UniV2X lattice cell centres (nearest cell, 0 outside).

    Returns:
        (..., 200, 200), the dtype of ``x``.
    """
    src, dst = BEVGrid(grid), BEVGrid(UNIV2X_GRID)
    x = _shape(x, (None,) * (x.dim() - 2) + (src.nx, src.ny), "map")
    cx, cy = dst.cell_centers(device=x.device, dtype=torch.float64)            # (200, 200)
    i, j, inside = src.cell_index(cx, cy)
    out = x[..., i.clamp(0, src.nx - 1), j.clamp(0, src.ny - 1)]
    return torch.where(inside, out, torch.zeros((), dtype=x.dtype, device=x.device))


class UniV2XL2Accumulator:
    """L2 error (m) of the waypoint AT each horizon, as UniV2X's planning metric computes it, over a split.

    An invalid waypoint adds zero error and its sample still counts in the mean (their mask
    multiplies the squared error and the sum is divided by the number of samples).
    """

    def __init__(self, steps=DEFAULT_STEPS, dt: float = 0.5):
        self.steps, self.dt = tuple(steps), dt
        self.err = np.zeros(len(self.steps))
        self.samples = 0

    def update(self, pred, gt, valid=None) -> "UniV2XL2Accumulator":
        """Add a batch. pred, gt: (B, T, 2) metres; valid: (B, T) bool (None: all valid)."""
        gt = _shape(gt, (None, None, 2), "gt")
        B, T = gt.shape[:2]
        pred = _shape(pred, (B, T, 2), "pred").to(gt.dtype)
        valid = torch.ones(B, T, dtype=torch.bool) if valid is None else _shape(valid, (B, T), "valid")
        _check_steps(self.steps, T)
        idx = [s - 1 for s in self.steps]
        err = torch.linalg.vector_norm(pred[:, idx] - gt[:, idx], dim=-1) * valid.bool().to(gt.device)[:, idx]
        self.err += _f64(err).sum(0)                                           # (S,)
        self.samples += B
        return self

    def compute(self) -> dict:
        """dict 1s/2s/3s/avg, metres (avg: mean of the horizons)."""
        return _table(dict(zip(self.steps, _ratio(self.err, self.samples))), self.steps, self.dt)


def univ2x_l2_error(pred, gt, valid=None, steps=DEFAULT_STEPS, dt: float = 0.5) -> dict:
    """L2 error of the waypoint AT each horizon (UniV2X), not averaged over steps 1..h.

    Args:
        pred, gt: (B, T, 2) metres. valid: (B, T) bool or None; an invalid waypoint adds zero
            error and its sample still counts, as in their code.
    Returns:
        dict ``"1s"``, ``"2s"``, ``"3s"``, ``"avg"`` (metres; avg: mean of the horizons).
    """
    return UniV2XL2Accumulator(steps, dt).update(pred, gt, valid).compute()


class UniV2XCollisionAccumulator:
    """Collision rate (%) of UniV2X's planning metric on their raster, per horizon, over a split.

    A sample collides at a horizon when a cell of the unrotated footprint at its waypoint is
    occupied and the footprint at the true waypoint is not (steps the true path collides at are
    not counted); every sample counts in the denominator.
    """

    def __init__(self, steps=DEFAULT_STEPS, dt: float = 0.5):
        self.steps, self.dt = tuple(steps), dt
        self.hits = np.zeros(len(self.steps))
        self.samples = 0

    def update(self, pred, gt, raster) -> "UniV2XCollisionAccumulator":
        """Add a batch. pred, gt: (B, T, 2) metres; raster: (B, len(steps), 200, 200) obstacles."""
        gt = _shape(gt, (None, None, 2), "gt")
        B, T = gt.shape[:2]
        pred = _shape(pred, (B, T, 2), "pred")
        _check_steps(self.steps, T)
        idx = [s - 1 for s in self.steps]
        hit = univ2x_raster_collisions(pred[:, idx], raster) & ~univ2x_raster_collisions(gt[:, idx], raster)
        self.hits += _f64(hit).sum(0)                                          # (S,)
        self.samples += B
        return self

    def compute(self) -> dict:
        """dict 1s/2s/3s/avg, percent (avg: mean of the horizons)."""
        return _table(dict(zip(self.steps, _ratio(self.hits, self.samples, 100.0))), self.steps, self.dt)


def univ2x_collision_rate(pred, gt, agents, agents_valid, steps=DEFAULT_STEPS, dt: float = 0.5) -> dict:
    """Collision rate (%) of the UniV2X evaluation: their footprint on their raster of the obstacles.

    Args:
        pred, gt: (B, T, 2) metres. agents: (B, T + 1, N, 5) obstacle boxes at steps 0 (present)
            .. T, track gaps not yet filled (batch key ``agents_univ2x``). agents_valid: (B, T + 1, N).
    Returns:
        dict ``"1s"``, ``"2s"``, ``"3s"``, ``"avg"``, percent.
    """
    raster = univ2x_ground_truth(agents, agents_valid, steps)
    return UniV2XCollisionAccumulator(steps, dt).update(pred, gt, raster).compute()


class UniV2XOccupancyAccumulator:
    """Occupied IoU (%) of the UniV2X evaluation code on their raster, over a split.

    Intersections and unions are summed over every kept sample; ``avg`` pools them over the
    horizons too (their IoU is one number over all evaluated frames), and ``near_avg`` is the
    same on the central 30 x 30 m. A sample with an unannotated step up to the last horizon is
    left out entirely.
    """

    def __init__(self, steps=DEFAULT_STEPS, dt: float = 0.5, threshold: float = 0.30,
                 grid: GridConfig | None = None):
        self.steps, self.dt, self.threshold = tuple(steps), dt, threshold
        self.grid = grid or GridConfig()
        self.inter = np.zeros(len(self.steps))
        self.union = np.zeros(len(self.steps))
        self.near = np.zeros(2)                                                # intersection, union

    def update(self, pred_prob, raster, world_valid) -> "UniV2XOccupancyAccumulator":
        """Add a batch.

        pred_prob: (B, T, X, Y) on ``grid``; raster: (B, len(steps), 200, 200); world_valid: (B, T).
        """
        g = BEVGrid(self.grid)
        pred_prob = _shape(pred_prob, (None, None, g.nx, g.ny), "pred_prob")
        B, T = pred_prob.shape[:2]
        raster = _shape(raster, (B, len(self.steps), UNIV2X_CELLS, UNIV2X_CELLS), "raster")
        world_valid = _shape(world_valid, (B, T), "world_valid").bool().to(pred_prob.device)
        _check_steps(self.steps, T)
        keep = world_valid[:, :max(self.steps)].all(1)                         # (B,)
        p = to_univ2x_lattice(pred_prob[keep][:, [s - 1 for s in self.steps]], self.grid) >= self.threshold
        o = raster.bool().to(pred_prob.device)[keep]                           # (B', S, 200, 200)
        self.inter += _f64((p & o).sum((0, 2, 3)))
        self.union += _f64((p | o).sum((0, 2, 3)))
        a = (UNIV2X_CELLS - round(UNIV2X_NEAR / UNIV2X_RES)) // 2                 # first near cell (70)
        near = (..., slice(a, UNIV2X_CELLS - a), slice(a, UNIV2X_CELLS - a))
        pn, on = p[near], o[near]
        self.near += [float((pn & on).sum()), float((pn | on).sum())]
        return self

    def compute(self) -> dict:
        """dict 1s/2s/3s, avg (pooled over the horizons) and near_avg, percent."""
        out = {horizon_label(s, self.dt): float(v)
               for s, v in zip(self.steps, _ratio(self.inter, self.union, 100.0))}
        out["avg"] = float(_ratio(self.inter.sum(), self.union.sum(), 100.0))
        out["near_avg"] = float(_ratio(self.near[0], self.near[1], 100.0))
        return out


class UniV2XMetricAccumulator:
    """Tables 2 and 3 under the UniV2X evaluation code, beside :class:`MetricAccumulator`'s protocol.

    It follows UniV2X's planning metric, occupancy label generator and data converter. Where
    it differs from the project's own protocol (:class:`MetricAccumulator`):

    1. L2 at 1, 2 and 3 s is the error of the waypoint at that step, not the mean error over
       steps 1..h; an invalid waypoint adds zero error and its sample still counts in the mean.
    2. Collisions use the unrotated ego footprint on the 0.5 m lattice over [-50, 50] m
       (:func:`univ2x_raster_collisions`), not an exact test of the footprint oriented along the
       trajectory; the rate is per step, not "any collision so far"; a step at which the true
       path also collides is not counted but stays in the denominator, and the validity of the
       true waypoint is not used.
    3. The obstacles are a raster whose boxes are filled with ``cv2.fillPoly`` on corners
       snapped to the lattice (:func:`univ2x_box_raster`: one more row and column on the +x
       and +y sides), not the boxes themselves.
    4. Cyclists are obstacles: the boxes are those of the vehicle classes and of Cyclist,
       Tricyclist, Motorcyclist and Barrowlist (their converter maps all four to "bicycle"),
       batch key ``agents_univ2x``; ours are the vehicle classes only. Pedestrians are
       obstacles in neither.
    5. Track gaps are interpolated (:func:`interpolate_track_gaps`) over the present and future
       steps before rasterizing.
    6. Occupied IoU is measured against that same raster (vehicles and cyclists, no
       pedestrians), with the prediction read at the centres of their 0.5 m cells, so the
       50..100 m ahead of our grid is not scored; ``iou_avg`` pools intersections and unions
       over the horizons instead of averaging three IoUs; a sample with an unannotated step up
       to the last horizon is left out entirely; ``iou_near_avg`` is the same on the central
       30 x 30 m. Flow EPE is not part of their evaluation and is not computed.

    Kept from the project: the horizons (steps 2, 4, 6) and the occupancy decision threshold
    0.30 (Sec. 4.1.2); UniV2X's 0.1 thresholds the scores of their own instance head.

    ``update(outputs, batch)`` reads outputs traj, occ, message_bytes and batch traj,
    traj_valid, agents_univ2x, agents_univ2x_valid, world_valid. ``compute()`` returns the flat
    table l2_1s .. l2_avg, collision_1s .. collision_avg, iou_1s .. iou_avg, iou_near_avg,
    bytes_per_s.
    """

    def __init__(self, steps=DEFAULT_STEPS, dt: float = 0.5, threshold: float = 0.30, hz: float = 2.0,
                 grid: GridConfig | None = None):
        self.steps, self.dt, self.threshold, self.hz, self.grid = tuple(steps), dt, threshold, hz, grid
        self.reset()

    def reset(self) -> None:
        self.l2 = UniV2XL2Accumulator(self.steps, self.dt)
        self.col = UniV2XCollisionAccumulator(self.steps, self.dt)
        self.iou = UniV2XOccupancyAccumulator(self.steps, self.dt, self.threshold, self.grid)
        self.bytes, self.samples = 0.0, 0

    def update(self, outputs: dict, batch: dict) -> None:
        """Add one batch of model outputs and its batch dict."""
        for name, d, keys in (("outputs", outputs, ("traj", "occ")),
                              ("batch", batch, ("traj", "traj_valid", "agents_univ2x", "agents_univ2x_valid",
                                                "world_valid"))):
            missing = [k for k in keys if k not in d]
            if missing:
                raise ValueError(f"UniV2XMetricAccumulator.update: {name} lacks key(s) {missing}")
        with torch.no_grad():
            raster = univ2x_ground_truth(batch["agents_univ2x"], batch["agents_univ2x_valid"], self.steps)
            self.l2.update(outputs["traj"], batch["traj"], batch["traj_valid"])
            self.col.update(outputs["traj"], batch["traj"], raster)
            self.iou.update(outputs["occ"], raster, batch["world_valid"])
        B = int(batch["traj"].shape[0])
        self.bytes += float(outputs.get("message_bytes", 0) or 0) * B
        self.samples += B

    def compute(self) -> dict:
        """The flat metric table (floats)."""
        parts = (("l2", self.l2), ("collision", self.col), ("iou", self.iou))
        table = {f"{prefix}_{k}": v for prefix, acc in parts for k, v in acc.compute().items()}
        mean_bytes = self.bytes / self.samples if self.samples else math.nan
        table["bytes_per_s"] = transmission_cost(mean_bytes, self.hz)
        return table
