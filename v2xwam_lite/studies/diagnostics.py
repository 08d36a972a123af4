"""Diagnostics of a trained model, each beside the training-free baseline that applies.

What :func:`v2xwam_lite.evaluate.evaluate_model` reports with ``diagnostics=True``, to find out what
limits a model. Planning numbers stand beside the constant-velocity planner (eq:cv_prior, rho = 1),
occupancy numbers beside the present actors extrapolated by velocity (:mod:`v2xwam_lite.baselines`):

1. L2 and collision rate per route command (``contract.COMMANDS``), with sample counts;
2. perception versus prediction: the IoU of the present occupancy output ``occ_present`` against
   its target, beside the IoU at 1, 2 and 3 s;
3. IoU on the actors the ego LiDAR sees now and on those only the roadside LiDAR sees now
   (:class:`~v2xwam_lite.metrics.SubsetIoUAccumulator` on the batch masks ``occ_ego_seen`` and
   ``occ_roadside_only``);
4. L2 and collision rate on the roadside-critical samples (batch flag ``roadside_critical``: an
   actor the ego cannot see now comes within 10 m of its true path);
5. mode usage: the share of samples on which each of the K modes is selected (``mode_index``);
6. the refined plan P-hat (``traj``) against the preliminary P^(0) (``traj_prelim``);
7. action sensitivity of the world model: the mean |change| of the predicted occupancy on the
   cells within 10 m of the preliminary plan when the world model and what follows it are re-run
   with that plan's speed scaled (:func:`~v2xwam_lite.model.planner.edit_plan` x0.5 and x1.5).

8. on request (``evaluate --by-actor``), present-frame perception per actor: the recall of each
   labelled actor's cells against the LiDAR returns inside its box and against its distance
   (:func:`perception_by_actor`, a second pass over the split that reads the raw clouds).

:class:`DiagnosticsAccumulator` gathers items 1-7 batch by batch (float64 sums, independent of batch
size), ``compute()`` gives a JSON-safe dict (NaN where nothing was counted) and
:func:`diagnostics_tables` the report tables.
"""
from __future__ import annotations

import operator

import numpy as np
import torch

from .. import baselines
from ..config import OCC_THRESHOLD, ModelConfig
from ..contract import COMMANDS
from ..data.raster import box_id_raster
from ..data.samples import EGO_LENGTH, EGO_WIDTH
from ..data.visibility import CRITICAL_RADIUS, ground_height, path_distance, returns_in_boxes
from ..geometry import BEVGrid
from ..metrics import (
    CollisionAccumulator,
    L2Accumulator,
    OccupiedIoUAccumulator,
    SubsetIoUAccumulator,
    horizon_label,
)
from ..model.planner import edit_plan
from ..model.wam import world_under_plan
from ..runtime import move_batch

SPEED_SCALES = (0.5, 1.5)      # plan speed factors of the action-sensitivity check
SENSITIVITY_RADIUS = 10.0      # metres around the preliminary plan where the occupancy change is measured
SUBSETS = {"ego_seen": "occ_ego_seen", "roadside_only": "occ_roadside_only"}
PLANNERS = {"model": "V2X-WAM (ours)", "refined": "V2X-WAM refined P-hat (traj)",
            "preliminary": "V2X-WAM preliminary P^(0) (traj_prelim)",
            "cv": "Constant velocity (eq:cv_prior, rho = 1)"}
WORLDS = {"model": "V2X-WAM (ours)",
          "extrapolate": "Present actors extrapolated by velocity (from the labelled present boxes)"}


class PlanningSplit:
    """L2 (m) and collision rate (%) of several planners on a selection of samples, with its count."""

    def __init__(self, methods, steps, dt: float):
        self.l2 = {m: L2Accumulator(steps, dt) for m in methods}
        self.col = {m: CollisionAccumulator(steps, dt) for m in methods}
        self.samples = 0

    def update(self, trajs: dict, batch: dict, select: torch.Tensor) -> None:
        """Add the selected samples. trajs: {method: (B, T, 2) metres}; select: (B,) bool."""
        if not bool(select.any()):
            return
        gt, valid = batch["traj"][select], batch["traj_valid"][select]
        agents, agents_valid = batch["agents"][select], batch["agents_valid"][select]
        for m, traj in trajs.items():
            self.l2[m].update(traj[select], gt, valid)
            self.col[m].update(traj[select], gt, agents, agents_valid, valid)
        self.samples += int(select.sum())

    def compute(self) -> dict:
        """{"samples": n, method: {l2_1s .. l2_avg, collision_1s .. collision_avg}}."""
        out = {"samples": self.samples}
        for m in self.l2:
            parts = (("l2", self.l2[m].compute()), ("collision", self.col[m].compute()))
            out[m] = {f"{p}_{k}": v for p, res in parts for k, v in res.items() if k != "per_step"}
        return out


def present_box_occupancy(batch: dict, cfg: ModelConfig) -> torch.Tensor:
    """The occupancy the velocity extrapolation starts from: present vehicle boxes, ego footprint cleared.

    Rasterized like the targets (cell centre inside the box) from ``agents_present``.

    Returns:
        (B, X, Y) float in {0, 1}.
    """
    grid = BEVGrid(cfg.grid)
    agents = batch["agents_present"].detach().cpu().double().numpy()          # (B, M, 7)
    valid = batch["agents_present_valid"].detach().cpu().numpy().astype(bool)  # (B, M)
    foot = box_id_raster(np.array([[0.0, 0.0, EGO_LENGTH, EGO_WIDTH, 0.0]]), grid) >= 0
    occ = np.stack([(box_id_raster(agents[b][valid[b], :5], grid) >= 0) & ~foot for b in range(len(agents))])
    return torch.from_numpy(occ.astype(np.float32)).to(batch["agents_present"].device)


def plan_region(traj: torch.Tensor, cfg: ModelConfig, radius: float = SENSITIVITY_RADIUS) -> torch.Tensor:
    """Cells whose centre lies within ``radius`` metres of the plan (origin, then the T waypoints).

    Args:
        traj: (B, T, 2) waypoints, metres.
    Returns:
        (B, X, Y) bool.
    """
    cx, cy = BEVGrid(cfg.grid).cell_centers_np()                             # (X, Y) each
    centres = np.stack([cx, cy], -1)                                          # (X, Y, 2)
    plans = traj.detach().cpu().double().numpy()
    near = [path_distance(centres, np.concatenate([np.zeros((1, 2)), p])) <= radius for p in plans]
    return torch.from_numpy(np.stack(near)).to(traj.device)


class ActionSensitivity:
    """Mean |O(scaled plan) - O(plan)| and mean O on the cells near the plan, per step, over a split."""

    def __init__(self, cfg: ModelConfig, scales=SPEED_SCALES, radius: float = SENSITIVITY_RADIUS):
        self.cfg, self.scales, self.radius = cfg, tuple(scales), radius
        self.change = {s: np.zeros(cfg.horizon) for s in self.scales}
        self.occ = np.zeros(cfg.horizon)
        self.cells = 0.0

    @torch.no_grad()
    def update(self, model, batch: dict, outputs: dict) -> None:
        """Re-run f_world with the scaled preliminary plan; ``outputs`` is ``model(batch)``."""
        scene = model.scene(batch)
        plan, base = outputs["traj_prelim"], outputs["occ"]                   # (B, T, 2), (B, T, X, Y)
        region = plan_region(plan, self.cfg, self.radius)[:, None].to(base.dtype)   # (B, 1, X, Y)
        for s in self.scales:
            occ = world_under_plan(model, scene, edit_plan(plan, s))["occ"]
            self.change[s] += ((occ - base).abs() * region).sum((0, 2, 3)).double().cpu().numpy()
        self.occ += (base * region).sum((0, 2, 3)).double().cpu().numpy()
        self.cells += float(region.sum())

    def compute(self, steps, dt: float) -> dict:
        """{"radius_m", "cells", "x<s>": {1s .. avg}, "occupancy": {1s .. avg}}: means per cell, percent."""
        def table(sums):
            vals = [100.0 * sums[s - 1] / self.cells if self.cells else float("nan") for s in steps]
            return {**{horizon_label(s, dt): v for s, v in zip(steps, vals)}, "avg": float(np.mean(vals))}

        out = {"radius_m": self.radius, "cells": self.cells}
        out.update({f"x{s:g}": table(self.change[s]) for s in self.scales})
        out["occupancy"] = table(self.occ)
        return out


class DiagnosticsAccumulator:
    """Every diagnostic of the module docstring over a split; ``update(model, batch, outputs)`` per batch.

    ``outputs`` maps method names to outputs as the evaluation loop scores them: "model" (required,
    ``model(batch)``), and "cv" and "extrapolate" when the baselines were run (computed here if not).
    The visibility IoUs and the roadside-critical split need the batch keys ``occ_ego_seen``,
    ``occ_roadside_only`` and ``roadside_critical`` (NaN and 0 samples without them).
    """

    def __init__(self, cfg: ModelConfig, threshold: float = OCC_THRESHOLD):
        self.cfg, self.threshold = cfg, threshold
        steps, dt = cfg.report_steps, cfg.step_dt
        self.steps, self.dt = tuple(steps), dt
        self.commands = {c: PlanningSplit(("model", "cv"), steps, dt) for c in COMMANDS}
        self.critical = PlanningSplit(("model", "cv"), steps, dt)
        self.refinement = PlanningSplit(("refined", "preliminary", "cv"), steps, dt)
        self.present = {m: OccupiedIoUAccumulator((1,), dt, threshold) for m in WORLDS}
        self.future = {m: OccupiedIoUAccumulator(steps, dt, threshold) for m in WORLDS}
        self.subsets = {(k, m): SubsetIoUAccumulator(steps, dt, threshold) for k in SUBSETS for m in WORLDS}
        self.modes = np.zeros(cfg.modes)
        self.sensitivity = ActionSensitivity(cfg)

    @torch.no_grad()
    def update(self, model, batch: dict, outputs: dict) -> None:
        """Add one batch: its model outputs (and baseline outputs, when scored) and the batch dict."""
        out = outputs["model"]
        cv = (outputs["cv"]["traj"] if "cv" in outputs
              else baselines.constant_velocity_plan(batch, self.cfg)["traj"])
        extrap = outputs.get("extrapolate") or baselines.extrapolate_present_occupancy(batch, self.cfg)
        b = batch["traj"].shape[0]
        everyone = torch.ones(b, dtype=torch.bool, device=batch["traj"].device)
        for i, c in enumerate(COMMANDS):
            self.commands[c].update({"model": out["traj"], "cv": cv}, batch, batch["command"] == i)
        if "roadside_critical" in batch:
            self.critical.update({"model": out["traj"], "cv": cv}, batch, batch["roadside_critical"].bool())
        self.refinement.update({"refined": out["traj"], "preliminary": out["traj_prelim"], "cv": cv}, batch,
                               everyone)
        present = {"model": out["occ_present"], "extrapolate": present_box_occupancy(batch, self.cfg)}
        self._update_world(batch, {"model": out["occ"], "extrapolate": extrap["occ"]}, present)
        self.modes += np.bincount(out["mode_index"].reshape(-1).cpu().numpy(), minlength=self.cfg.modes)
        self.sensitivity.update(model, batch, out)

    def _update_world(self, batch: dict, future: dict, present: dict) -> None:
        """IoUs of the present occupancy, the future occupancy and its visibility subsets."""
        gt_now = batch["occ_present"][:, None]                                # (B, 1, X, Y)
        now_valid = torch.ones(gt_now.shape[:2], dtype=torch.bool, device=gt_now.device)
        for m in WORLDS:
            self.present[m].update(present[m][:, None], gt_now, now_valid)
            self.future[m].update(future[m], batch["occ"], batch["world_valid"])
            for k, key in SUBSETS.items():
                if key in batch:
                    self.subsets[k, m].update(future[m], batch["occ"], batch[key], batch["world_valid"])

    def compute(self) -> dict:
        """The diagnostics as a JSON-safe dict (floats, ints, lists; NaN where nothing was counted)."""
        horizons = [horizon_label(s, self.dt) for s in self.steps] + ["avg"]
        world = {m: {"present": self.present[m].compute()["avg"], **self.future[m].compute()} for m in WORLDS}
        subsets = {k: {m: self.subsets[k, m].compute() for m in WORLDS} for k in SUBSETS}
        n = float(self.modes.sum())
        share = (100.0 * self.modes / n).tolist() if n else [float("nan")] * len(self.modes)
        return {"horizons": horizons,
                "by_command": {c: acc.compute() for c, acc in self.commands.items()},
                "roadside_critical": {**self.critical.compute(), "radius_m": CRITICAL_RADIUS},
                "refinement": self.refinement.compute(),
                "present_iou": world, "visibility_iou": subsets,
                "mode_usage": {"samples": int(n), "share": share},
                "action_sensitivity": self.sensitivity.compute(self.steps, self.dt)}


# --------------------------------------------------------------------------- tables
def _planning_values(m: dict, horizons) -> list:
    return [m[f"l2_{h}"] for h in horizons] + [m[f"collision_{h}"] for h in horizons]


def _samples(n: int) -> str:
    return f"{n} sample" + ("" if n == 1 else "s")


def _title_horizons(horizons) -> list:
    return [h if h != "avg" else "Avg" for h in horizons]


def planning_diagnostics_table(diag: dict) -> dict:
    """L2 and collision: refined vs preliminary plan, per route command, on roadside-critical samples."""
    hs = diag["horizons"]
    heads = _title_horizons(hs)
    cols = ["Method"] + [f"L2 {h} (m)" for h in heads] + [f"Col. {h} (%)" for h in heads]
    ref = diag["refinement"]
    groups = [{"name": f"All samples ({_samples(ref['samples'])}): refined against preliminary plan",
               "rows": [{"method": PLANNERS[m], "values": _planning_values(ref[m], hs)}
                        for m in ("refined", "preliminary", "cv")]}]
    for c, split in diag["by_command"].items():
        groups.append({"name": f"Route command {c!r} ({_samples(split['samples'])})",
                       "rows": [{"method": PLANNERS[m], "values": _planning_values(split[m], hs)}
                                for m in ("model", "cv")]})
    crit = diag["roadside_critical"]
    groups.append({"name": f"Roadside-critical ({_samples(crit['samples'])}: an actor the ego cannot see now "
                           f"comes within {crit['radius_m']:g} m of its true path)",
                   "rows": [{"method": PLANNERS[m], "values": _planning_values(crit[m], hs)}
                            for m in ("model", "cv")]})
    return {"title": "Diagnostics -- planning per route command, on roadside-critical samples, refined vs "
                     "preliminary", "columns": cols, "groups": groups}


def world_diagnostics_table(diag: dict) -> dict:
    """Present-frame (perception) IoU beside the future IoUs; IoU on ego-visible and roadside-only actors."""
    hs = diag["horizons"]
    cols = ["Method", "IoU present (%)"] + [f"IoU {h} (%)" for h in _title_horizons(hs)]
    world, subsets = diag["present_iou"], diag["visibility_iou"]
    groups = [{"name": "All actors: present occupancy output (seeing) and future occupancy (predicting)",
               "rows": [{"method": WORLDS[m], "values": [world[m]["present"]] + [world[m][h] for h in hs]}
                        for m in WORLDS]}]
    names = {"ego_seen": "Actors the ego LiDAR sees now",
             "roadside_only": "Actors only the roadside LiDAR sees now"}
    for k, name in names.items():
        groups.append({"name": f"{name} (their cells; other actors' cells left out)",
                       "rows": [{"method": WORLDS[m], "values": [None] + [subsets[k][m][h] for h in hs]}
                                for m in WORLDS]})
    return {"title": "Diagnostics -- occupied IoU: perception vs prediction, by who sees the actor now",
            "columns": cols, "groups": groups}


def mode_table(diag: dict) -> dict:
    """Share of the samples on which each of the K modes is selected."""
    usage = diag["mode_usage"]
    cols = ["Method"] + [f"Mode {k + 1} (%)" for k in range(len(usage["share"]))]
    return {"title": "Diagnostics -- mode usage (mode_index)", "columns": cols,
            "groups": [{"name": _samples(usage["samples"]), "rows": [{"method": PLANNERS["model"],
                                                                         "values": usage["share"]}]}]}


def sensitivity_table(diag: dict) -> dict:
    """Mean |occupancy change| near the plan when the plan's speed is scaled, and the mean occupancy there."""
    hs, sens = diag["horizons"], diag["action_sensitivity"]
    cols = ["Method"] + [f"{h} (%)" for h in _title_horizons(hs)]
    rows = [{"method": f"mean abs. change of O, plan speed {k}", "values": [sens[k][h] for h in hs]}
            for k in sens if k.startswith("x")]
    rows.append({"method": "mean O (the unscaled plan)", "values": [sens["occupancy"][h] for h in hs]})
    name = (f"Cells within {sens['radius_m']:g} m of the preliminary plan; the velocity extrapolation "
            "does not read the plan, so its change is 0")
    return {"title": "Diagnostics -- action sensitivity of the world model", "columns": cols,
            "groups": [{"name": name, "rows": rows}]}


def diagnostics_tables(diag: dict) -> list:
    """The report tables of :meth:`DiagnosticsAccumulator.compute`'s dict, in report order."""
    tables = [planning_diagnostics_table(diag), world_diagnostics_table(diag), mode_table(diag),
              sensitivity_table(diag)]
    if "perception_by_actor" in diag:
        tables += perception_tables(diag["perception_by_actor"])
    return tables


# --------------------------------------------------------------------------- perception per actor
RETURN_BINS = (0, 1, 3, 10, 30, 100)        # left edges of the LiDAR-return bins; the last is open
DISTANCE_BINS = (0, 10, 20, 30, 50, 80)     # left edges of the distance bins, metres; the last is open


def _bin_labels(edges, unit: str = "") -> list:
    """``"0"``, ``"1-2"``, ``"3-9"``, ... ``"100+"`` for integer edges; ``"0-10 m"``, ... for distances."""
    out = []
    for lo, hi in zip(edges, list(edges[1:]) + [None]):
        if hi is None:
            out.append(f"{lo}+{unit}")
        elif not unit and hi == lo + 1:
            out.append(f"{lo}")
        else:
            out.append(f"{lo}-{hi - 1 if not unit else hi}{unit}")
    return out


@torch.no_grad()
def perception_by_actor(model, loader, threshold: float = OCC_THRESHOLD, device=None,
                        max_batches=None) -> dict:
    """Present-frame perception of each labelled actor against its LiDAR returns and its distance.

    For every actor of the present step (the boxes of the ``occ_present`` target, ego footprint
    cleared), its *recall* is the share of its cells where the model's ``occ_present`` is at least
    ``threshold``. Its returns are the points of the current ego and roadside clouds (ego frame, the
    roadside cloud through the calibration chain) inside its footprint and above the ground
    (:func:`~v2xwam_lite.data.visibility.returns_in_boxes`), its distance that of its centre from
    the ego. The IoU per distance ring counts each cell by the distance of its centre.

    Args:
        model: a V2XWAM in eval mode. loader: an unshuffled DataLoader over an
            :class:`~v2xwam_lite.data.SPDDataset` (batch row ``i`` overall is sample ``i``, whose labels
            and clouds now come from ``loader.dataset.present_step(i)``).
    Returns:
        {"threshold", "actors", "by_returns": {"total" | "ego" | "roadside": {bin: {"actors",
        "recall"}}}, "by_distance": {bin: {"actors", "recall", "iou", "cells"}}}: recall and IoU in
        percent (NaN where a bin is empty).
    """
    dataset = loader.dataset
    if not isinstance(loader.sampler, torch.utils.data.SequentialSampler) \
            or not hasattr(dataset, "present_step"):
        raise ValueError("perception_by_actor needs an unshuffled loader over an SPDDataset")
    grid = BEVGrid(model.cfg.grid)
    cx, cy = grid.cell_centers_np()
    cell_dist = np.hypot(cx, cy)
    rows, rings = [], np.zeros((len(DISTANCE_BINS), 3))                   # tp, fp, fn per ring
    ring_of_cell = np.digitize(cell_dist, DISTANCE_BINS) - 1
    index = 0
    dev = device or next(model.parameters()).device
    for b, batch in enumerate(loader):
        if max_batches is not None and b >= max_batches:
            break
        pred = (model(move_batch(batch, dev))["occ_present"] >= threshold).cpu().numpy()   # (B, X, Y)
        gt = batch["occ_present"].numpy() > 0.5
        for k in range(len(pred)):
            present = dataset.present_step(index)            # labels and clouds of sample ``index`` now
            index += 1
            for stat, mask in ((0, pred[k] & gt[k]), (1, pred[k] & ~gt[k]), (2, ~pred[k] & gt[k])):
                rings[:, stat] += np.bincount(ring_of_cell[mask], minlength=len(DISTANCE_BINS))
            now = present.labels
            if now is None or not len(now.boxes):
                continue
            ids = box_id_raster(now.boxes, grid)
            ids[box_id_raster(now.ego, grid) >= 0] = -1
            clouds = (present.ego_points, present.rsu_points)
            ground = ground_height(clouds[0])
            n_ego, n_rsu = (returns_in_boxes(p, now.boxes, ground) for p in clouds)
            for a in range(len(now.boxes)):
                cells = ids == a
                if cells.any():
                    rows.append((n_ego[a], n_rsu[a], float(np.hypot(*now.boxes[a, :2])),
                                 float(pred[k][cells].mean())))
    arr = np.array(rows, dtype=np.float64).reshape(-1, 4)

    def binned(values, edges, recall):
        which = np.digitize(values, edges) - 1
        return [(int((which == i).sum()), 100.0 * float(recall[which == i].mean()) if (which == i).any()
                 else float("nan")) for i in range(len(edges))]

    by_returns = {}
    for name, values in (("total", arr[:, 0] + arr[:, 1]), ("ego", arr[:, 0]), ("roadside", arr[:, 1])):
        by_returns[name] = {label: {"actors": n, "recall": r} for label, (n, r)
                            in zip(_bin_labels(RETURN_BINS), binned(values, RETURN_BINS, arr[:, 3]))}
    by_distance = {}
    for i, (label, (n, r)) in enumerate(zip(_bin_labels(DISTANCE_BINS, " m"),
                                            binned(arr[:, 2], DISTANCE_BINS, arr[:, 3]))):
        tp, fp, fn = rings[i]
        iou = 100.0 * tp / (tp + fp + fn) if tp + fp + fn else float("nan")
        by_distance[label] = {"actors": n, "recall": r, "iou": float(iou), "cells": int(tp + fn)}
    return {"threshold": threshold, "actors": len(arr), "by_returns": by_returns, "by_distance": by_distance}


def perception_tables(result: dict) -> list:
    """The :func:`perception_by_actor` result as two report tables: by LiDAR returns, by distance."""
    thr, by = result["threshold"], result["by_returns"]
    cols = ["Returns in the box"] + [f"{w} ({name})" for name in ("ego + roadside", "ego", "roadside")
                                     for w in ("actors", "recall %")]
    rows = [{"method": label, "values": [v for name in ("total", "ego", "roadside")
                                         for v in (by[name][label]["actors"], by[name][label]["recall"])]}
            for label in by["total"]]
    returns = {"title": f"Diagnostics -- present-frame recall per actor (occ_present >= {thr:.2f}) by the "
                        "LiDAR returns in its box", "columns": cols,
               "groups": [{"name": f"{result['actors']} actors", "rows": rows}]}
    cols = ["Distance from the ego", "actors", "recall % per actor", "ground-truth cells",
            "IoU % of the ring"]
    rows = [{"method": label, "values": [v["actors"], v["recall"], v["cells"], v["iou"]]}
            for label, v in result["by_distance"].items()]
    distance = {"title": f"Diagnostics -- present-frame perception by distance (occ_present >= {thr:.2f})",
                "columns": cols,
                "groups": [{"name": "actors by their centre, cells by theirs", "rows": rows}]}
    return [returns, distance]


# --------------------------------------------------------------------------- targets
L2_RATIO_TARGET = 0.6       # model avg L2 at most this share of the constant-velocity planner's
IOU_GAIN_TARGET = 5.0       # points of occupied IoU the roadside message adds (default vs. ego-only twin)
L2_SLACK_TARGET = 0.02      # metres of avg L2 the message may cost at most
MODE_SHARE_TARGET = 5.0     # a mode counts as used when selected on at least this share of samples (%)
MODES_USED_TARGET = 3
EXTRAP_MOONSHOT = 0.8       # the moonshot: occupied IoU at least this share of velocity extrapolation's


RULES = {"<=": operator.le, ">=": operator.ge, "<": operator.lt}


def _check(name: str, measured, reference: float, rule: str, met: bool | None = None) -> dict:
    """One target: ``measured <rule> reference`` (nan never meets it), unless ``met`` is given."""
    measured = measured if isinstance(measured, int) else float(measured)
    met = RULES[rule](measured, reference) if met is None else met
    return {"target": name, "measured": measured, "reference": float(reference), "rule": rule,
            "met": bool(met)}


def target_checks(v2x: dict, ego_only: dict | None = None) -> list[dict]:
    """The trained default's targets, each measured against its reference on one split.

    Args:
        v2x: :func:`~v2xwam_lite.evaluate.evaluate_model` result of the default (with diagnostics).
        ego_only: the same for its ego-only twin (``use_infra=False``) on the same split; without
            it the message targets are left out.
    Returns:
        [{"target", "measured", "reference", "rule", "met"}]. L2 in m, collision and IoU in %.
        A comparison on an empty subset (e.g. no right-turn sample) is nan and not met. A
        "better collision rate" on roadside-critical samples counts as met when both are 0:
        there is nothing to improve on.
    """
    m, d = v2x["metrics"], v2x["diagnostics"]
    model, cv = m["model"], m["cv"]
    checks = [_check("avg L2 / constant velocity", model["l2_avg"] / cv["l2_avg"], L2_RATIO_TARGET, "<=")]
    for c in ("left", "right"):
        split = d["by_command"][c]
        ratio = split["model"]["l2_avg"] / split["cv"]["l2_avg"] if split["samples"] else float("nan")
        checks.append(_check(f"avg L2 / constant velocity, command {c!r} ({split['samples']} samples)",
                             ratio, L2_RATIO_TARGET, "<="))
    checks += [_check("collision rate (%) vs constant velocity", model["collision_avg"],
                      cv["collision_avg"], "<="),
               _check("occupied IoU (%) vs present occupancy held", model["iou_avg"], m["hold"]["iou_avg"],
                      ">="),
               _check(f"moonshot: occupied IoU (%) vs {EXTRAP_MOONSHOT:g} x velocity extrapolation",
                      model["iou_avg"], EXTRAP_MOONSHOT * m["extrapolate"]["iou_avg"], ">=")]
    if ego_only is not None:
        ego = ego_only["metrics"]["model"]
        crit, crit_ego = d["roadside_critical"], ego_only["diagnostics"]["roadside_critical"]
        col, col_ego = crit["model"]["collision_avg"], crit_ego["model"]["collision_avg"]
        where = f"vs ego-only ({crit['samples']} samples)"
        checks += [_check("IoU gain of the message (points, default - ego-only)",
                          model["iou_avg"] - ego["iou_avg"], IOU_GAIN_TARGET, ">="),
                   _check("avg L2 cost of the message (m, default - ego-only)",
                          model["l2_avg"] - ego["l2_avg"], L2_SLACK_TARGET, "<="),
                   _check(f"roadside-critical avg L2 (m) {where}", crit["model"]["l2_avg"],
                          crit_ego["model"]["l2_avg"], "<"),
                   _check(f"roadside-critical collision rate (%) {where}", col, col_ego, "<",
                          met=col < col_ego or col == col_ego == 0.0)]
    ref = d["refinement"]
    used = sum(s >= MODE_SHARE_TARGET for s in d["mode_usage"]["share"])
    checks += [_check("refined avg L2 (m) vs preliminary", ref["refined"]["l2_avg"],
                      ref["preliminary"]["l2_avg"], "<="),
               _check(f"modes selected on >= {MODE_SHARE_TARGET:g} % of samples", used, MODES_USED_TARGET,
                      ">=")]
    return checks


def targets_table(checks: list[dict], title: str) -> dict:
    """:func:`target_checks` as a report table (measured, the rule, its reference, met)."""
    rows = [{"method": c["target"], "values": [c["measured"], c["rule"], c["reference"],
                                               "yes" if c["met"] else "no"]} for c in checks]
    met = sum(c["met"] for c in checks)
    return {"title": title, "columns": ["Target", "measured", "rule", "reference", "met"],
            "groups": [{"name": f"{met} of {len(checks)} met", "rows": rows}]}
