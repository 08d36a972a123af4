"""Bootstrap intervals and ties for the targets table: every target recomputed on resamples of the samples.

:func:`~v2xwam_lite.studies.diagnostics.target_checks` measures the trained default's targets on one split
from split-level metrics, each a ratio of sums over the samples. :class:`TargetSamples` keeps what
each sample adds to those sums (:class:`~v2xwam_lite.metrics.SampleTallies` of the model's plan and
world, its preliminary plan P^(0) and the baselines) and the per-sample facts the targets select
on (route command, the roadside-critical flag, the selected mode). :func:`target_intervals` then
draws resamples of the samples with replacement (:func:`v2xwam_lite.metrics.stats.bootstrap`; the
default and its ego-only twin, scored on the same samples, share every draw), rebuilds on each
resample what ``target_checks`` reads (:func:`resampled_results`) and calls it, so each target's
measured value and its reference get a percentile interval computed exactly as the target is.

A target met only because both sides are 0 (no collision for the model nor for its reference) is
a tie (:func:`is_tie`): there was nothing to improve on. :func:`interval_targets_table` is the
report table: the interval of each row, the ties marked, the sample count in the title.
"""
from __future__ import annotations

import math

import numpy as np
import torch

from . import baselines
from .config import OCC_THRESHOLD, ModelConfig
from .contract import COMMANDS
from .data.visibility import CRITICAL_RADIUS
from .metrics import SampleTallies, bootstrap
from .metrics.base import _ratio
from .studies.diagnostics import target_checks

METHODS = ("model", "preliminary", "cv", "hold", "extrapolate")   # the tallies a TargetSamples keeps
RESAMPLES = 1000
LEVEL = 0.95


class TargetSamples:
    """Per-sample shares of the sums behind every target, over one split, batch by batch.

    ``update(batch, outputs)`` takes ``outputs`` as the evaluation loop scores them: "model"
    (required, ``model(batch)``), and "cv", "hold" and "extrapolate" when the baselines were run
    (computed here when absent). Samples keep the order they arrive in.
    """

    def __init__(self, cfg: ModelConfig, threshold: float = OCC_THRESHOLD):
        self.cfg, self.threshold = cfg, threshold
        steps, dt = tuple(cfg.report_steps), cfg.step_dt
        self.tallies = {m: SampleTallies(steps, dt, threshold) for m in METHODS}
        self.command: list[int] = []
        self.critical: list[bool] = []
        self.mode: list[int] = []

    def __len__(self) -> int:
        return len(self.command)

    @torch.no_grad()
    def update(self, batch: dict, outputs: dict) -> None:
        """Add one batch: its scored outputs ({"model": ..., optional baselines}) and the batch dict."""
        if "model" not in outputs:
            raise ValueError(f"TargetSamples.update: outputs needs the key 'model', got {sorted(outputs)}")
        out = outputs["model"]
        cv = (outputs["cv"]["traj"] if "cv" in outputs
              else baselines.constant_velocity_plan(batch, self.cfg)["traj"])
        hold = outputs.get("hold") or baselines.hold_present_occupancy(batch, self.cfg)
        extrap = outputs.get("extrapolate") or baselines.extrapolate_present_occupancy(batch, self.cfg)
        worlds = {"model": out, "preliminary": {**out, "traj": out["traj_prelim"]}, "cv": {**out, "traj": cv},
                  "hold": {**hold, "traj": cv}, "extrapolate": {**extrap, "traj": cv}}
        for m in METHODS:
            self.tallies[m].update(worlds[m], batch)
        b = int(batch["traj"].shape[0])
        self.command += [int(c) for c in batch["command"].reshape(b).tolist()]
        crit = batch.get("roadside_critical")
        self.critical += [False] * b if crit is None else [bool(c) for c in crit.reshape(b).tolist()]
        self.mode += [int(k) for k in out["mode_index"].reshape(b).tolist()]

    @property
    def ids(self) -> list:
        """The samples' ids (from the batch ``meta``), in order."""
        return self.tallies["model"].ids


# --------------------------------------------------------------------------- resampled split metrics
def _weights(idx: np.ndarray, n: int) -> np.ndarray:
    """(R, n) how often each sample is drawn in each row of an (R, n) index matrix."""
    idx = np.atleast_2d(np.asarray(idx))
    w = np.zeros((len(idx), n))
    np.add.at(w, (np.repeat(np.arange(len(idx)), idx.shape[1]), idx.reshape(-1)), 1.0)
    return w


def _drawn(weights: np.ndarray, mask: np.ndarray) -> np.ndarray:
    """(R,) how many of each row's draws fall on the samples of ``mask`` (n,)."""
    return (weights * mask).sum(1).round().astype(int)


def split_tables(tallies: SampleTallies, weights: np.ndarray) -> dict:
    """{"l2_avg", "collision_avg", "iou_avg"}: (R,) arrays, the split metrics of ``weights`` (R, n) draws.

    Each metric is computed from the weighted sums as :class:`~v2xwam_lite.metrics.MetricAccumulator`
    computes it from its sums (the mean over the report horizons of L2 averaged up to each, of the
    cumulative collision rate, of the occupied IoU), so one row of ones gives the split's own table.
    """
    parts = {k: np.stack(v) for k, v in tallies.parts.items()}
    s = {k: np.einsum("rn,n...->r...", weights, v) for k, v in parts.items()}
    steps = np.asarray(tallies.steps) - 1
    l2 = _ratio(np.cumsum(s["l2_err"], -1), np.cumsum(s["l2_count"], -1))[:, steps]
    col = _ratio(s["col_cum_hits"], s["col_cum_den"], 100.0)[:, steps]
    iou = _ratio(s["iou_inter"], s["iou_union"], 100.0)
    return {"l2_avg": l2.mean(-1), "collision_avg": col.mean(-1), "iou_avg": iou.mean(-1)}


def resampled_results(samples: TargetSamples, weights: np.ndarray) -> list[dict]:
    """For each row of ``weights`` (R, n), an evaluation result holding what ``target_checks`` reads.

    Returns:
        R dicts shaped like :func:`~v2xwam_lite.evaluate.evaluate_model`'s result: "metrics" (model,
        cv, hold, extrapolate: l2_avg, collision_avg, iou_avg) and "diagnostics" (by_command,
        roadside_critical, refinement, mode_usage), each computed on the resampled samples.
    """
    n = len(samples)
    w = np.atleast_2d(weights)
    if w.shape[1] != n:
        raise ValueError(f"resampled_results: weights has {w.shape[1]} columns for {n} samples")
    command, critical = np.asarray(samples.command), np.asarray(samples.critical, dtype=bool)
    t = samples.tallies

    def tables(m, mask=None):
        return split_tables(t[m], w if mask is None else w * mask)

    full = {m: tables(m) for m in METHODS}
    by_command = {c: (_drawn(w, command == i), tables("model", command == i), tables("cv", command == i))
                  for i, c in enumerate(COMMANDS)}
    crit = (_drawn(w, critical), tables("model", critical), tables("cv", critical))
    modes = np.stack([w[:, np.asarray(samples.mode) == k].sum(1) for k in range(samples.cfg.modes)], 1)
    drawn = w.sum(1)

    def pick(table, r):
        return {k: float(v[r]) for k, v in table.items()}

    out = []
    for r in range(len(w)):
        share = (100.0 * modes[r] / drawn[r]).tolist() if drawn[r] else [math.nan] * samples.cfg.modes
        out.append({"metrics": {m: pick(full[m], r) for m in ("model", "cv", "hold", "extrapolate")},
                    "diagnostics": {
                        "by_command": {c: {"samples": int(k[r]), "model": pick(a, r), "cv": pick(b, r)}
                                       for c, (k, a, b) in by_command.items()},
                        "roadside_critical": {"samples": int(crit[0][r]), "model": pick(crit[1], r),
                                              "cv": pick(crit[2], r), "radius_m": CRITICAL_RADIUS},
                        "refinement": {"refined": pick(full["model"], r), "cv": pick(full["cv"], r),
                                       "preliminary": pick(full["preliminary"], r)},
                        "mode_usage": {"samples": int(drawn[r]), "share": share}}})
    return out


# --------------------------------------------------------------------------- intervals and ties
def is_tie(check: dict) -> bool:
    """A target met only because both its sides are 0 (e.g. no collision for the model nor its reference)."""
    return bool(check["met"]) and check["measured"] == 0 and check["reference"] == 0


def _values(checks: list[dict]) -> np.ndarray:
    return np.asarray([[float(c["measured"]) for c in checks] + [float(c["reference"]) for c in checks]])


def target_intervals(v2x: dict, v2x_samples: TargetSamples, ego_only: dict | None = None,
                     ego_samples: TargetSamples | None = None, resamples: int = RESAMPLES, seed: int = 0,
                     level: float = LEVEL, rtol: float = 1e-6) -> dict:
    """:func:`~v2xwam_lite.studies.diagnostics.target_checks` with a bootstrap interval for every target.

    Args:
        v2x, ego_only: what ``target_checks`` takes (the evaluation results of the default and of
            its ego-only twin, or None). v2x_samples, ego_samples: their :class:`TargetSamples` on
            the same samples in the same order (``ego_samples`` with ``ego_only``).
        resamples, seed, level: the bootstrap (:func:`~v2xwam_lite.metrics.stats.bootstrap`).
        rtol: how closely the per-sample values must give the split's own numbers.
    Returns:
        {"checks": [check], "samples", "resamples", "level", "seed"}: each check is the one of
        ``target_checks`` plus "interval" ([lo, hi] of the measured value), "reference_interval"
        ([lo, hi], or None where the reference is the same on every resample) and "tie"
        (:func:`is_tie`).
    Raises:
        ValueError: the per-sample values do not give the split's numbers, or the two models'
        samples differ.
    """
    if (ego_only is None) != (ego_samples is None):
        raise ValueError("target_intervals: pass ego_only and ego_samples together (or neither)")
    if ego_samples is not None and ego_samples.ids != v2x_samples.ids:
        raise ValueError("target_intervals: the default and its ego-only twin were not scored on the same "
                         f"samples in the same order ({len(v2x_samples)} and {len(ego_samples)} samples)")
    n = len(v2x_samples)
    if n < 1:
        raise ValueError("target_intervals: v2x_samples holds no sample")
    checks = target_checks(v2x, ego_only)
    k = len(checks)

    def statistic(idx):
        w = _weights(idx, n)
        ego = [None] * len(w) if ego_samples is None else resampled_results(ego_samples, w)
        return np.concatenate([_values(target_checks(a, b)) for a, b in zip(resampled_results(v2x_samples, w),
                                                                            ego)])

    value, lo, hi = bootstrap(statistic, n, resamples, seed, level, vectorized=True)
    for c, v in zip(checks, value[:k]):
        same = (math.isnan(v) and math.isnan(c["measured"])) or math.isclose(v, c["measured"], rel_tol=rtol,
                                                                             abs_tol=rtol)
        if not same:
            raise ValueError(f"target_intervals: the per-sample values give {v!r} for {c['target']!r}, the "
                             f"split {c['measured']!r}: were both gathered on the same samples?")
    out = []
    for j, c in enumerate(checks):
        ref = [float(lo[k + j]), float(hi[k + j])]
        fixed = ref[0] == ref[1] == float(c["reference"])
        out.append({**c, "interval": [float(lo[j]), float(hi[j])],
                    "reference_interval": None if fixed else ref, "tie": is_tie(c)})
    return {"checks": out, "samples": n, "resamples": int(resamples), "level": float(level),
            "seed": int(seed)}


def _interval(iv, whole: bool = False) -> str | None:
    """``[lo, hi]`` with 2 decimals (none for a count), ``--`` without a finite draw, None without one."""
    if iv is None:
        return None
    if not all(math.isfinite(v) for v in iv):
        return "--"
    return f"[{iv[0]:.0f}, {iv[1]:.0f}]" if whole else f"[{iv[0]:.2f}, {iv[1]:.2f}]"


def interval_targets_table(result: dict, where: str) -> dict:
    """The targets of :func:`target_intervals` as a report table: each row with its interval, ties marked.

    ``where``: what the data is (e.g. "synthetic benchmark (data_samples, split 'val')"), for the title,
    which also gives the sample count.
    """
    checks, n = result["checks"], result["samples"]
    pct = f"{100 * result['level']:g} %"
    rows = [{"method": c["target"],
             "values": [c["measured"], _interval(c["interval"], isinstance(c["measured"], int)), c["rule"],
                        c["reference"], _interval(c["reference_interval"]),
                        "tie (both 0)" if c["tie"] else "yes" if c["met"] else "no"]} for c in checks]
    met, ties = sum(c["met"] for c in checks), sum(c["tie"] for c in checks)
    name = (f"{met} of {len(checks)} met, {ties} of them {'a tie' if ties == 1 else 'ties'} (both sides 0); "
            f"intervals over {result['resamples']} resamples of the {n} samples, the same draws for both "
            "models; -- where a reference is the same on every resample")
    return {"title": f"Targets of the trained default on the {where}: {n} samples, each with its {pct} "
                     "bootstrap interval over the samples; synthetic-benchmark numbers, not the paper's",
            "columns": ["Target", "measured", f"{pct} interval", "rule", "reference",
                        f"reference {pct} interval", "met"],
            "groups": [{"name": name, "rows": rows}]}

