"""The project's own evaluation protocol (Sec. 4.1.3): L2 error, collision rate, occupied IoU, flow EPE.

Every metric is a small accumulator (``update`` per batch, ``compute`` at the end of the split)
holding float64 sums and counts, so the result does not depend on batch size or sample order;
each pure function (``l2_error``, ...) is one accumulator fed one batch. :class:`MetricAccumulator`
gathers them into the flat table of the report, and :class:`SampleTallies` keeps each sample's
share of its sums, so the table of any subset or bootstrap resample of the samples is exact
(resampled by :func:`v2xwam_lite.metrics.stats.paired_bootstrap`). Horizons and keys: see
:mod:`v2xwam_lite.metrics.base`.
"""
from __future__ import annotations

import math
from pathlib import Path

import numpy as np
import torch

from ..config import OCC_THRESHOLD
from ..geometry import box_overlap_depth, ego_boxes
from .base import DEFAULT_STEPS, _check_steps, _f64, _ratio, _shape, _table, horizon_label, transmission_cost
from .univ2x import univ2x_footprint_collisions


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

    def __init__(self, steps=DEFAULT_STEPS, dt: float = 0.5, threshold: float = OCC_THRESHOLD):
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


def occupied_iou(pred_prob, gt, world_valid, threshold: float = OCC_THRESHOLD, steps=DEFAULT_STEPS,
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

    def __init__(self, steps=DEFAULT_STEPS, dt: float = 0.5, threshold: float = OCC_THRESHOLD):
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


# --------------------------------------------------------------------------- the table
class MetricAccumulator:
    """All Sec. 4.1.3 metrics over a split, from model outputs and batches.

    ``update(outputs, batch)`` reads outputs traj, occ, flow, message_bytes and batch traj,
    traj_valid, agents, agents_valid, occ, world_valid, flow, flow_valid. ``compute()`` returns
    the flat table: l2_1s .. l2_avg, collision_1s .. collision_avg, iou_1s .. iou_avg,
    epe_1s .. epe_avg, bytes_per_s (mean bytes per sample times ``hz``).
    """

    def __init__(self, steps=DEFAULT_STEPS, dt: float = 0.5, threshold: float = OCC_THRESHOLD,
                 hz: float = 2.0, protocol: str = "ours"):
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

    def __init__(self, steps=DEFAULT_STEPS, dt: float = 0.5, threshold: float = OCC_THRESHOLD,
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
