"""Teaching ablations (paper Sec. 4.4, Table 4), retrained on the synthetic benchmark.

Each Table 4 row is a model trained from scratch with one switch of :class:`ModelConfig`
turned off, under exactly the same data, seeds, step budget and optimizer as the full model;
each is then scored on the validation split by the metric code of :mod:`v2xwam_lite.evaluate`.
Several seeds per variant give a spread, so that a difference smaller than the spread is not
read as an effect.

The budget (:data:`DEFAULT_STEPS` steps of batch 8 per run, :data:`DEFAULT_SEEDS`, seven variants)
is the sizing study's budget for the lite width: 20 minutes of optimizer steps on 2 CPU cores
(benchmarks/results/sizing/), the largest it measured, about 28 minutes of wall time per
run. The whole suite is 21 such runs, about ten hours, so it spans several sittings. It is far
shorter than the paper's 40 epochs; the table is a teaching measurement on our benchmark, not a
reproduction of Table 4. The runs are resumable: a
finished run (its ``metrics.json`` exists) is not repeated, and an interrupted one resumes from its
``last.pt``, so an interrupted suite continues where it stopped.

A run is reused only when it was made with the recipe requested (:func:`run_recipe`: variant,
seed, steps, batch, learning rate, data folder, scoring split, a digest of the model config and
of the training recipe, and the library version), recorded in its ``metrics.json`` and, while it
trains, in ``recipe.json``. A run of another recipe, and a run written before recipes were
recorded (its files hold none to check), stops the suite before anything trains, with a
:class:`RecipeMismatchError` naming the fields that differ; ``retrain=True`` (``ablate
--retrain``) replaces such runs instead, and another output folder keeps them.

    python -m v2xwam_lite ablate --data /path/to/spd --out runs/ablate
"""
from __future__ import annotations

import hashlib
import json
import math
import shutil
from pathlib import Path

import numpy as np
import torch
from torch.utils.data import DataLoader, Subset

from .. import __version__
from ..checkpoint import export_weights
from ..config import OCC_THRESHOLD, AugmentConfig, LossWeights, ModelConfig, TrainConfig
from ..data import collate
from ..evaluate import evaluate_model, model_from_checkpoint, split_loader
from ..metrics import SampleTallies, paired_bootstrap
from ..report import markdown_table, write_json, write_report_files
from ..train import train
from .faults import Fault, FaultyDataset

FULL = "V2X-WAM (full)"
# Table 4 row -> the switches that remove what the paper's ablation removes (config.py)
ABLATIONS: dict[str, dict] = {
    "Ego Only": {"use_infra": False},
    "w/o Action Conditioning": {"action_conditioning": False},
    "w/o Flow Transport": {"flow_transport": False},
    "w/o Reliability": {"reliability": False},
    "w/o Temporal Modeling": {"temporal": False},
    "w/o World-Action Coupling": {"coupling": False},
    FULL: {},
}
# The paper's Table 4 (real V2X-Seq-SPD, averages over 1-3 s): L2 (m), collision (%), IoU (%), EPE (m)
PAPER_TABLE4: dict[str, tuple[float, float, float, float]] = {
    "Ego Only": (1.11, 0.05, 19.80, 1.15),
    "w/o Action Conditioning": (1.15, 0.02, 23.02, 1.09),
    "w/o Flow Transport": (1.02, 0.24, 22.40, 1.10),
    "w/o Reliability": (1.22, 0.10, 22.15, 1.15),
    "w/o Temporal Modeling": (1.10, 0.08, 20.58, 1.46),
    "w/o World-Action Coupling": (1.08, 0.02, 22.82, 1.14),
    FULL: (0.97, 0.01, 23.07, 1.08),
}
METRICS = ("l2_avg", "collision_avg", "iou_avg", "epe_avg")
PER_HORIZON = tuple(f"{m}_{s}s" for m in ("l2", "collision", "iou", "epe") for s in (1, 2, 3))
# the lite width's 20-minute sizing budget: 0.82 s per step on 2 cores (benchmarks/results/sizing)
DEFAULT_STEPS = 1464
DEFAULT_SEEDS = (0, 1, 2)
# the default checkpoint's learning rate (README): 10x the paper's 2e-4, for CPU-sized budgets
DEFAULT_LR = 2e-3
BOOTSTRAP_RESAMPLES = 1000   # paired bootstrap over the val samples (intervals)
BOOTSTRAP_SEED = 0


def slug(variant: str) -> str:
    """File-name form of a Table 4 row: "w/o Flow Transport" -> "wo_flow_transport"."""
    s = variant.lower().replace("w/o", "wo").replace("(", "").replace(")", "").replace("-", "_")
    return "_".join(s.split())


def variant_config(variant: str, base: ModelConfig | None = None) -> ModelConfig:
    """The ModelConfig of a Table 4 row (``base`` with its switches off; default lite)."""
    if variant not in ABLATIONS:
        raise ValueError(f"unknown ablation {variant!r}; known: {', '.join(ABLATIONS)}")
    return (base or ModelConfig.lite()).replace(**ABLATIONS[variant])


def train_config(steps: int = DEFAULT_STEPS, seed: int = 0, lr: float = DEFAULT_LR,
                 num_workers: int = 0) -> TrainConfig:
    """The shared recipe: Sec. 4.1.2's optimizer and schedule over ``steps`` steps, no early stop.

    It is :meth:`TrainConfig.lite` (with the EMA warm-up of short runs) at learning rate ``lr``.
    ``num_workers`` DataLoader processes only read samples: the batches, their order and their
    augmentation (drawn in the trainer) are the same for any number.
    """
    if steps < 1:
        raise ValueError(f"ablation steps must be >= 1, got {steps}")
    return TrainConfig.lite().replace(lr=lr, max_steps=steps, epochs=10 ** 6, patience=10 ** 6, seed=seed,
                                      num_workers=num_workers)


RECIPE_FILE = "recipe.json"  # in a run folder, written before it trains
RECIPE_FIELDS = ("variant", "seed", "steps", "batch_size", "lr", "data", "val_split", "model_config",
                 "training", "version")
GO_ON = ("to go on, write to another output folder (--out) or train anew with the requested recipe "
         "(--retrain, retrain=True; it replaces the run)")


class RecipeMismatchError(ValueError):
    """A run folder holds a run of another recipe than the one requested, one that records none, or one
    whose record cannot be read."""


def _digest(obj) -> str:
    """12 hex digits of the SHA-256 of ``obj`` as sorted JSON."""
    return hashlib.sha256(json.dumps(obj, sort_keys=True).encode()).hexdigest()[:12]


def run_recipe(variant: str, seed: int, data_root, *, base: ModelConfig | None = None,
               steps: int = DEFAULT_STEPS, lr: float = DEFAULT_LR, val_split: str = "val") -> dict:
    """What one run is made of: a finished or interrupted run is reused only when its recipe is this.

    Returns:
        {"variant", "seed", "steps", "batch_size", "lr", "data": the data folder's name, "val_split",
        "model_config": digest of the variant's ModelConfig, "training": digest of the rest of the
        training recipe (the other TrainConfig fields but its loader processes, AugmentConfig,
        LossWeights), "version": the library version}.
    """
    recipe = train_config(steps, seed, lr)
    listed = ("lr", "max_steps", "seed", "batch_size", "num_workers")  # fields of their own, or no effect
    training = {"train": {k: v for k, v in recipe.to_dict().items() if k not in listed},
                "augment": AugmentConfig().to_dict(), "loss": LossWeights().to_dict()}
    return {"variant": variant, "seed": seed, "steps": steps, "batch_size": recipe.batch_size, "lr": lr,
            "data": Path(data_root).resolve().name, "val_split": val_split,
            "model_config": _digest(variant_config(variant, base).to_dict()), "training": _digest(training),
            "version": __version__}


_MISSING = object()  # a field a recorded recipe lacks


def recipe_differences(recorded: dict, requested: dict) -> list[str]:
    """``"steps 1464 (requested 5)"`` for every field of :data:`RECIPE_FIELDS` that differs."""
    def show(v):
        return "not recorded" if v is _MISSING else repr(v) if isinstance(v, str) else f"{v}"

    return [f"{k} {show(recorded.get(k, _MISSING))} (requested {show(requested[k])})"
            for k in RECIPE_FIELDS if recorded.get(k, _MISSING) != requested[k]]


def run_problem(run, recipe: dict) -> str | None:
    """Why the run folder ``run`` may not be reused for ``recipe``; None when it may (or holds no run).

    A finished run is read from its ``metrics.json``, an interrupted one (``last.pt``) from its
    ``recipe.json``; a folder without either holds nothing to reuse.
    """
    run = Path(run)
    done, last, noted = run / "metrics.json", run / "last.pt", run / RECIPE_FILE
    try:
        if done.is_file():
            where, recorded = done, _read_json(done).get("recipe")
        elif last.is_file():
            where, recorded = (noted, _read_json(noted)) if noted.is_file() else (last, None)
        else:
            return None
    except RecipeMismatchError as e:
        return str(e)
    if not isinstance(recorded, dict):
        return (f"{where} records no recipe (written before recipes were recorded), so its variant, seed, "
                "steps, batch, lr, data, split and model version cannot be checked")
    diff = recipe_differences(recorded, recipe)
    return f"{where} was made with {', '.join(diff)}" if diff else None


def _read_json(path: Path) -> dict:
    """A run's JSON record; one that is not a JSON object raises RecipeMismatchError naming it."""
    try:
        out = json.loads(path.read_text())
    except json.JSONDecodeError as e:
        raise RecipeMismatchError(f"{path}: not readable as JSON ({e})") from None
    if not isinstance(out, dict):
        raise RecipeMismatchError(f"{path}: expected a JSON object, found {type(out).__name__}")
    return out


def _clear_run(out_dir, variant: str, seed: int) -> None:
    """Remove a run's folder, exported checkpoint and tallies (and the sample flags, rebuilt with them)."""
    out, name = Path(out_dir), f"{slug(variant)}_s{seed}"
    shutil.rmtree(out / name, ignore_errors=True)
    for stale in [out / "checkpoints" / f"{name}.pt", out / "tallies" / "flags.npz",
                  *(out / "tallies").glob(f"{name}_*.npz")]:
        stale.unlink(missing_ok=True)


def run_variant(variant: str, seed: int, data_root, out_dir, *, base: ModelConfig | None = None,
                steps: int = DEFAULT_STEPS, lr: float = DEFAULT_LR, val_split: str = "val", cache_dir=None,
                device=None, progress: bool | None = False, split_file=None, num_workers: int = 0,
                retrain: bool = False) -> dict:
    """Train one variant for one seed and score its final EMA weights on ``val_split``.

    ``split_file``: the cooperative split JSON, when not inside ``data_root``.

    Writes ``out_dir/<slug>_s<seed>/`` (the Trainer's run folder, ``recipe.json``, ``metrics.json``)
    and a float16 inference checkpoint ``out_dir/checkpoints/<slug>_s<seed>.pt``. A run whose
    ``metrics.json`` exists is read back instead of retrained, and an interrupted one resumes, when
    its recorded recipe is :func:`run_recipe`'s; otherwise :class:`RecipeMismatchError` names the
    fields that differ, or with ``retrain`` the run, its checkpoint and its tallies are removed and
    it trains anew.

    Returns:
        {"variant", "seed", "steps", "metrics": flat metric dict (evaluate.evaluate_model's "model"),
         "checkpoint": the file name in out_dir/checkpoints, "recipe": run_recipe's}.
    """
    run = Path(out_dir) / f"{slug(variant)}_s{seed}"
    done = run / "metrics.json"
    wanted = run_recipe(variant, seed, data_root, base=base, steps=steps, lr=lr, val_split=val_split)
    problem = run_problem(run, wanted)
    if problem and not retrain:
        raise RecipeMismatchError(f"{problem}; {GO_ON}")
    if problem:
        _clear_run(out_dir, variant, seed)
    elif done.is_file():
        return _read_json(done)
    cfg = variant_config(variant, base)
    resume = run / "last.pt" if (run / "last.pt").is_file() else None
    run.mkdir(parents=True, exist_ok=True)
    write_json(run / RECIPE_FILE, wanted)
    recipe = train_config(steps, seed, lr, num_workers)
    summary = train(data_root, run, cfg, recipe, AugmentConfig(), device=device,
                    resume=resume, checkpoint_every=50, progress=progress, val_split=None,
                    cache_dir=cache_dir, split_file=split_file)
    summary.pop("trainer")
    ckpt = export_weights(run / "last.pt", Path(out_dir) / "checkpoints" / f"{slug(variant)}_s{seed}.pt")
    model, cfg = model_from_checkpoint(ckpt, device=device)
    loader = split_loader(data_root, cfg, val_split, cache_dir=cache_dir, split_file=split_file)
    metrics = evaluate_model(model, loader, cfg, baselines=False)["metrics"]["model"]
    result = {"variant": variant, "seed": seed, "steps": summary["step"], "metrics": metrics,
              "checkpoint": ckpt.name, "recipe": wanted}  # the checkpoint in out_dir/checkpoints
    write_json(done, result, indent=1, strict=False)
    return result


def mean_spread(values: list[float]) -> tuple[float, float]:
    """Mean and half the range (max - min) / 2 of a list; the spread is 0 for one value."""
    if not values:
        return math.nan, math.nan
    return sum(values) / len(values), (max(values) - min(values)) / 2


def summarize(runs: list[dict]) -> dict:
    """Table 4 from the runs: per variant, mean and spread over seeds of every metric.

    Returns:
        {variant: {metric: (mean, spread)}} for the average and per-horizon metrics, in
        :data:`ABLATIONS` order, plus "seeds": the seeds per variant.
    """
    table = {}
    for variant in ABLATIONS:
        rows = [r for r in runs if r["variant"] == variant]
        if rows:
            table[variant] = {m: mean_spread([r["metrics"][m] for r in rows]) for m in METRICS + PER_HORIZON}
            table[variant]["seeds"] = sorted(r["seed"] for r in rows)
    return table


def table_markdown(table: dict, title: str) -> str:
    """Table 4 shape (mean ± spread over seeds) beside the paper's quoted numbers."""
    head = ("Method", "Avg. L2 (m)", "Avg. Collision (%)", "Avg. Occupied IoU (%)", "Avg. Flow EPE (m)",
            "seeds")
    rows = ["*Measured here, on the synthetic benchmark*"]
    for variant, row in table.items():
        cells = [f"{row[m][0]:.2f} ± {row[m][1]:.2f}" for m in METRICS]
        rows.append([variant, *cells, ", ".join(map(str, row["seeds"]))])
    rows.append("*Reported by the paper's authors on real V2X-Seq-SPD (Table 4); not measured here*")
    for variant, vals in PAPER_TABLE4.items():
        rows.append([f"{variant} (paper)", *(f"{v:.2f}" for v in vals), None])
    return f"**{title}**\n\n" + markdown_table(head, rows, "lrrrrl") + "\n"


def run_ablations(data_root, out_dir, *, seeds=DEFAULT_SEEDS, variants=None, base: ModelConfig | None = None,
                  steps: int = DEFAULT_STEPS, lr: float = DEFAULT_LR, val_split: str = "val", cache_dir=None,
                  device=None, progress: bool | None = False, log=print, split_file=None,
                  resamples: int = BOOTSTRAP_RESAMPLES, num_workers: int = 0, retrain: bool = False) -> dict:
    """Retrain and score every variant for every seed; write ``ablation.json`` and ``ablation.md``.

    ``split_file``: the cooperative split JSON, when not inside ``data_root``. ``resamples``: of
    the paired bootstrap. ``num_workers``: DataLoader processes of each run (:func:`train_config`).
    Before anything trains, every run already in ``out_dir`` is checked against the requested
    recipe (:func:`run_problem`): one that may not be reused raises :class:`RecipeMismatchError`
    naming them all, unless ``retrain`` (then they train anew; see :func:`run_variant`).

    With the full model among the variants, every run is also scored per sample
    (:func:`score_suite`), and the result gains "intervals" (:func:`intervals`), "directions"
    (:func:`directions` with them) and "targeted" (:func:`targeted_directions`).

    Returns:
        {"runs": [run_variant results], "table": summarize(runs), "budget": {...}, "files": [...]}.
    """
    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    variants = list(variants or ABLATIONS)
    problems = [p for seed in seeds for variant in variants
                if (p := run_problem(out / f"{slug(variant)}_s{seed}",
                                     run_recipe(variant, seed, data_root, base=base, steps=steps, lr=lr,
                                                val_split=val_split)))]
    if problems and not retrain:
        more = f" (and {len(problems) - 1} more runs of {out})" if len(problems) > 1 else ""
        raise RecipeMismatchError(f"{problems[0]}{more}; {GO_ON}")
    runs = []
    for seed in seeds:
        for variant in variants:
            log(f"ablation {variant!r}, seed {seed}: {steps} steps")
            runs.append(run_variant(variant, seed, data_root, out, base=base, steps=steps, lr=lr,
                                    val_split=val_split, cache_dir=cache_dir, device=device,
                                    progress=progress, split_file=split_file, num_workers=num_workers,
                                    retrain=retrain))
    table = summarize(runs)
    budget = {"steps": steps, "batch_size": TrainConfig().batch_size, "lr": lr, "seeds": list(seeds),
              "data": Path(data_root).name, "val_split": val_split}
    title = (f"Table 4 shape -- ablations retrained on the synthetic benchmark ({budget['data']}, "
             f"split {val_split!r}; {steps} steps x batch {budget['batch_size']} each, seeds "
             f"{', '.join(map(str, seeds))}; mean ± half-range over seeds)")
    result = {"runs": runs, "table": table, "budget": budget}
    text = table_markdown(table, title)
    if FULL in table:
        scored = score_suite(out, data_root, seeds, val_split, cache_dir, split_file, variants=variants,
                             log=log)
        ivals = intervals(scored, seeds, resamples)
        result.update(intervals=ivals, directions=directions(table, ivals),
                      targeted=targeted_directions(ivals))
        result["counts"] = direction_counts(result["directions"], result["targeted"])
        text += "\n" + changes_markdown(result["directions"], result["targeted"], resamples)
    files = write_report_files(out, "ablation", result, text, indent=1)
    result["files"] = [str(files["json"]), str(files["markdown"])]
    return result


# lower is better for every metric except occupied IoU
HIGHER_IS_BETTER = {"l2_avg": False, "collision_avg": False, "iou_avg": True, "epe_avg": False}


def paper_direction(variant: str, metric: str) -> str:
    """"worse", "better" or "equal": the paper's Table 4 change of ``metric``'s average (a horizon
    metric such as ``iou_2s`` takes the direction of ``iou_avg``) from the full model to ``variant``."""
    avg = metric.split("_")[0] + "_avg"
    k = METRICS.index(avg)
    sign = -1.0 if HIGHER_IS_BETTER[avg] else 1.0  # sign * change > 0 means worse
    p = sign * (PAPER_TABLE4[variant][k] - PAPER_TABLE4[FULL][k])
    return "worse" if p > 0 else "better" if p < 0 else "equal"


def verdict(variant: str, metric: str, change: float, margin: float, interval=None) -> dict:
    """One direction: the paper's, ours, and whether it holds.

    Ours is "worse" or "better" when the change exceeds the seed margin (the two rows' half-ranges
    summed) and, given an ``interval`` (lo, hi) of the change, when that interval excludes zero as
    well; otherwise "within spread" or "within interval". ``decided_by`` names what decided:
    "both" (spread and interval exclude zero), or the criterion that did not.
    """
    sign = -1.0 if HIGHER_IS_BETTER[metric.split("_")[0] + "_avg"] else 1.0
    # a change equal to the spread (up to rounding: means and half-ranges of the same numbers) is
    # not larger than it
    beyond = abs(change) > margin and not math.isclose(abs(change), margin, rel_tol=1e-9, abs_tol=1e-12)
    excludes = None if interval is None else bool(interval[0] > 0 or interval[1] < 0)
    if not beyond:
        ours = "within spread"
        decided = "seed spread" if excludes is not False else "seed spread and interval"
    elif excludes is False:
        ours, decided = "within interval", "interval"
    else:
        ours, decided = ("worse" if sign * change > 0 else "better"), "both" if excludes else "seed spread"
    paper = paper_direction(variant, metric)
    return {"paper": paper, "ours": ours, "change": change, "margin": margin,
            "interval": None if interval is None else [float(interval[0]), float(interval[1])],
            "decided_by": decided, "holds": ours == paper}


def directions(table: dict, ivals: dict | None = None) -> dict:
    """Which of the paper's Table 4 directions hold on our table, beyond the seed spread.

    For each variant and metric, the paper's direction is the sign of its change from the full
    model in :data:`PAPER_TABLE4` (worse, better or equal). Ours is the change of the seed means;
    it counts only when larger than the sum of the two rows' spreads (half-ranges over seeds) and,
    with ``ivals`` (:func:`intervals`), when its paired bootstrap interval on the whole split
    excludes zero too (see :func:`verdict`).

    Args:
        table: :func:`summarize`'s table (must hold :data:`FULL`).
        ivals: optional :func:`intervals` result.
    Returns:
        {variant: {metric: {"paper": "worse"|"better"|"equal", "ours": "worse"|"better"|"within
        spread"|"within interval", "change": signed change of the mean (variant - full), "margin":
        the spread sum, "interval": [lo, hi] or None, "decided_by", "holds": bool}}} for every
        variant other than the full model.
    """
    full = table[FULL]
    out = {}
    for variant, row in table.items():
        if variant == FULL:
            continue
        out[variant] = {}
        for metric in METRICS:
            iv = (ivals or {}).get(variant, {}).get("all", {}).get(metric)
            out[variant][metric] = verdict(variant, metric, row[metric][0] - full[metric][0],
                                           row[metric][1] + full[metric][1],
                                           None if iv is None else (iv["lo"], iv["hi"]))
    return out


def targeted_directions(ivals: dict) -> dict:
    """:func:`verdict` of each variant's :data:`TARGETED` subsets and metrics (:func:`intervals`).

    Returns:
        {variant: {subset: {metric: verdict}}}; the paper's direction is that of the metric's average.
    """
    out = {}
    for variant, subsets in TARGETED.items():
        for subset, metrics in subsets:
            res = ivals.get(variant, {}).get(subset)
            if res is None:
                continue
            out.setdefault(variant, {})[subset] = {
                m: verdict(variant, m, res[m]["change"], res[m]["margin"], (res[m]["lo"], res[m]["hi"]))
                for m in metrics}
    return out


def evaluate_checkpoints(folder, data_root, split: str = "val", seed: int = 0, device=None,
                         split_file=None) -> dict:
    """Re-score the exported ablation checkpoints ``<slug>_s<seed>.pt`` of ``folder`` on a split.

    ``split_file``: the cooperative split JSON, when not inside ``data_root``.

    Returns:
        {variant: flat metric dict (evaluate.evaluate_model's "model")} in :data:`ABLATIONS` order;
        a missing checkpoint raises FileNotFoundError naming it.
    """
    out, batches = {}, None
    for variant in ABLATIONS:
        path = Path(folder) / f"{slug(variant)}_s{seed}.pt"
        if not path.is_file():
            raise FileNotFoundError(f"ablation checkpoint {path} of {variant!r} does not exist "
                                    f"(run `python -m v2xwam_lite ablate`)")
        model, cfg = model_from_checkpoint(path, device=device)
        # the same samples for every variant
        batches = batches or list(split_loader(data_root, cfg, split, split_file=split_file))
        out[variant] = evaluate_model(model, batches, cfg, baselines=False)["metrics"]["model"]
    return out


# --------------------------------------------------------------------------- significance and subsets
# Where each removed part should matter, fixed before any run: a subset of the samples, of the
# actors' cells, or the split under a cooperative fault; with the metrics read there.
INTERACTION_RADIUS = 5.0   # metres: another actor's centre this close to the true ego position ...
INTERACTION_STEPS = 6      # ... at the same step, within the first 3 s
# a moving actor's cell: matched (flow_valid) and displaced by more than what the motion target of
# Eq. 50 (eq:motion_target) calls static, delta_m metres per step
MOVING_MIN_STEP = LossWeights().motion_delta
CELL_SUBSETS = {"roadside_only": "occ_roadside_only", "moving": "occ_moving"}  # subset: its batch key
SAMPLE_SUBSETS = ("roadside_critical", "interaction")
RELIABILITY_FAULTS = {"delay_0.5s": ("delay", 0.5), "calib_1m": ("calib_m", 1.0)}
TARGETED: dict[str, tuple] = {
    "Ego Only": (("roadside_critical", METRICS), ("roadside_only", ("iou_avg",))),
    "w/o Temporal Modeling": (("moving", ("iou_avg",)),),
    "w/o Flow Transport": (("all", ("iou_2s", "iou_3s", "epe_2s", "epe_3s")),),
    "w/o Action Conditioning": (("interaction", METRICS),),
    "w/o World-Action Coupling": (("interaction", METRICS),),
    "w/o Reliability": tuple((f"fault {name}", METRICS) for name in RELIABILITY_FAULTS),
}
SUBSET_NOTES = {
    "all": "the whole split",
    "roadside_critical": "samples where an actor the ego cannot see now comes within 10 m of its true path",
    "roadside_only": "IoU on the cells of actors only the roadside LiDAR sees now",
    "moving": f"IoU on the cells of moving actors (true flow above {MOVING_MIN_STEP:g} m per step)",
    "interaction": f"samples where another actor comes within {INTERACTION_RADIUS:g} m of the true ego "
                   f"position within {INTERACTION_STEPS * 0.5:g} s",
    **{f"fault {n}": f"the first samples of the split (score_suite's fault_samples) under the {k} {m:g} fault"
       for n, (k, m) in RELIABILITY_FAULTS.items()},
}


def direction_counts(verdicts: dict, targeted: dict) -> dict:
    """How many of the paper's (variant, metric) directions hold, on the whole split and targeted.

    A direction is a Table 4 variant and one of :data:`METRICS`; a targeted row counts for the
    direction of its metric's average (``iou_2s`` for ``iou_avg``), and the direction holds there when
    any of the variant's targeted rows of that metric holds.

    Args:
        verdicts: :func:`directions` (with intervals). targeted: :func:`targeted_directions`.
    Returns:
        {"whole", "targeted", "either": directions that hold (counts), "targeted_tested": directions
        with at least one targeted row, "total": all directions, "held": {"whole", "targeted"}: the
        holding [variant, metric] pairs}.
    """
    whole = {(v, m) for v, per in verdicts.items() for m, d in per.items() if d["holds"]}
    tested, held = set(), set()
    for v, subsets in targeted.items():
        for per in subsets.values():
            for metric, d in per.items():
                key = (v, metric.split("_")[0] + "_avg")
                tested.add(key)
                if d["holds"]:
                    held.add(key)
    return {"whole": len(whole), "targeted": len(held), "either": len(whole | held),
            "targeted_tested": len(tested), "total": sum(len(per) for per in verdicts.values()),
            "held": {"whole": sorted(map(list, whole)), "targeted": sorted(map(list, held))}}


def interaction_samples(batch: dict, radius: float = INTERACTION_RADIUS, steps: int = INTERACTION_STEPS):
    """(B,) bool: another actor's box centre lies within ``radius`` of the true ego waypoint at the
    same step, at some valid step among the first ``steps`` (the ground truth, not a model's plan,
    so the subset is the same for every variant)."""
    traj, tv = batch["traj"][:, :steps], batch["traj_valid"][:, :steps].bool()          # (B, S, 2), (B, S)
    agents, av = batch["agents"][:, :steps], batch["agents_valid"][:, :steps].bool()    # (B, S, N, 5)
    d = torch.linalg.vector_norm(agents[..., :2] - traj[:, :, None, :], dim=-1)         # (B, S, N)
    return ((d < radius) & av & tv[..., None]).flatten(1).any(1)


def moving_cells(batch: dict, min_step: float = MOVING_MIN_STEP) -> torch.Tensor:
    """(B, T, X, Y) bool: the cells of matched actors whose true flow into the step exceeds
    ``min_step`` metres (``flow_valid`` alone also holds the actors that stand still)."""
    return batch["flow_valid"].bool() & (torch.linalg.vector_norm(batch["flow"], dim=2) > min_step)


def _tally_models(models: dict, loader, cfg) -> dict:
    """{key: {"all" | cell subset: SampleTallies}} of every model over ``loader``, plus the flags."""
    def fresh(cells=None):
        return SampleTallies(cfg.report_steps, cfg.step_dt, OCC_THRESHOLD, cells)

    out = {k: {"all": fresh(), **{n: fresh(c) for n, c in CELL_SUBSETS.items()}} for k in models}
    flags = {n: [] for n in SAMPLE_SUBSETS}
    with torch.no_grad():
        for batch in loader:
            batch = {**batch, "occ_moving": moving_cells(batch)}
            flags["roadside_critical"].append(batch["roadside_critical"].bool())
            flags["interaction"].append(interaction_samples(batch))
            for k, model in models.items():
                o = model(batch)
                for t in out[k].values():
                    t.update(o, batch)
    return {"tallies": out, "flags": {n: torch.cat(v).numpy() for n, v in flags.items()}}


def score_suite(out_dir, data_root, seeds, split: str = "val", cache_dir=None, split_file=None,
                fault_samples: int | None = 288, variants=None, log=print) -> dict:
    """Per-sample tallies of every exported run on the split, its subsets and the reliability faults.

    Every checkpoint ``out_dir/checkpoints/<slug>_s<seed>.pt`` is run on the same batches (each
    sample built once); the tallies are written to ``out_dir/tallies/`` and read back on a later
    call. The fault subsets score the full model and w/o Reliability only (when it is among
    ``variants``), on the first
    ``fault_samples`` samples of the split (their inputs are rebuilt under each fault; None: all).
    ``variants``: the Table 4 rows to score (default all; :data:`FULL` is always among them).

    Returns:
        {"tallies": {(variant, seed): {subset: SampleTallies}}, "flags": {sample subset: (n,) bool}}.
    """
    out = Path(out_dir)
    folder = out / "tallies"
    folder.mkdir(parents=True, exist_ok=True)
    rows = [v for v in ABLATIONS if v in set(variants or ABLATIONS) | {FULL}]
    keys = [(v, s) for s in seeds for v in rows]
    flags_file = folder / "flags.npz"
    wanted = ["all", *CELL_SUBSETS] + [f"fault {n}" for n in RELIABILITY_FAULTS]

    def path(key, subset):
        return folder / f"{slug(key[0])}_s{key[1]}_{subset.replace(' ', '_')}.npz"

    faulted = (FULL, "w/o Reliability") if "w/o Reliability" in rows else ()

    def stored(file, subset):  # a tally file of the subset's current cell mask (an older one is rescored)
        if not file.is_file():
            return False
        with np.load(file) as f:
            return str(f["cells"]) == CELL_SUBSETS.get(subset, "")

    def needs(key, subset):
        return (not subset.startswith("fault") or key[0] in faulted) and not stored(path(key, subset), subset)

    models, cfg = {}, None
    for key in keys:
        if any(needs(key, s) for s in wanted) or not flags_file.is_file():
            ckpt = out / "checkpoints" / f"{slug(key[0])}_s{key[1]}.pt"
            if not ckpt.is_file():
                raise FileNotFoundError(f"ablation checkpoint {ckpt} does not exist (run the suite first)")
            models[key], cfg = model_from_checkpoint(ckpt)
    if models:
        loader = split_loader(data_root, cfg, split, cache_dir=cache_dir, split_file=split_file)
        todo = {k: m for k, m in models.items() if any(needs(k, s) for s in ["all", *CELL_SUBSETS])}
        if todo or not flags_file.is_file():
            log(f"scoring {len(todo)} checkpoints on split {split!r} and its subsets")
            res = _tally_models(todo, loader, cfg)
            for key, subsets in res["tallies"].items():
                for name, t in subsets.items():
                    t.save(path(key, name))
            np.savez(flags_file, **res["flags"])
        for name, (kind, magnitude) in RELIABILITY_FAULTS.items():
            subset = f"fault {name}"
            todo = {k: m for k, m in models.items() if needs(k, subset)}
            if not todo:
                continue
            log(f"scoring {len(todo)} checkpoints under the {kind} {magnitude:g} fault")
            faulty = FaultyDataset.from_dataset(loader.dataset, Fault(kind, magnitude))
            n = len(faulty) if fault_samples is None else min(fault_samples, len(faulty))
            sub = DataLoader(Subset(faulty, range(n)), batch_size=8, collate_fn=collate)
            res = _tally_models(todo, sub, cfg)
            for key in todo:
                res["tallies"][key]["all"].save(path(key, subset))
    with np.load(flags_file) as f:
        flags = {n: f[n] for n in SAMPLE_SUBSETS}
    tallies = {key: {s: SampleTallies.load(path(key, s)) for s in wanted if path(key, s).is_file()}
               for key in keys}
    return {"tallies": tallies, "flags": flags}


def intervals(scored: dict, seeds, resamples: int = BOOTSTRAP_RESAMPLES, seed: int = BOOTSTRAP_SEED) -> dict:
    """Paired bootstrap intervals (95 %) of every variant's change from the full model.

    The change of a metric is averaged over the seed pairs (variant seed s - full seed s); each of
    ``resamples`` draws resamples the split's samples (or a subset's), the same draw for every
    model. Subsets: "all" (every metric and horizon) and each variant's :data:`TARGETED` ones.

    Returns:
        {variant: {subset: {metric: {"change", "lo", "hi", "resamples", "samples", "margin"}}}}; the
        margin is the seed spread of the two rows on the same samples (as in :func:`directions`).
    """
    tallies, flags = scored["tallies"], scored["flags"]
    out = {}
    for variant in ABLATIONS:
        if variant == FULL or any((variant, s) not in tallies for s in seeds):
            continue
        plan = {"all": METRICS + PER_HORIZON}  # a targeted row on "all" joins the whole split's metrics
        for subset, metrics in TARGETED.get(variant, ()):
            plan[subset] = tuple(dict.fromkeys(plan.get(subset, ()) + tuple(metrics)))
        out[variant] = {}
        for subset, metrics in plan.items():
            source = subset if subset in CELL_SUBSETS or subset.startswith("fault") else "all"
            base = [tallies[(FULL, s)].get(source) for s in seeds]
            other = [tallies[(variant, s)].get(source) for s in seeds]
            if any(t is None for t in base + other):
                continue
            idx = flags[subset] if subset in SAMPLE_SUBSETS else None
            if idx is not None and not idx.any():
                continue
            res = paired_bootstrap(base, other, tuple(metrics), resamples, seed, idx=idx)
            pool = np.arange(len(base[0])) if idx is None else np.flatnonzero(idx)
            for m in metrics:  # the seed margin: half-ranges of the two rows' per-seed values, summed
                res[m]["margin"] = sum(mean_spread([t.table(pool)[m] for t in ts])[1] for ts in (base, other))
            out[variant][subset] = res
    return out


def changes_markdown(verdicts: dict, targeted: dict, resamples: int = BOOTSTRAP_RESAMPLES) -> str:
    """Each variant's change from the full model, with its interval, seed margin and verdict."""
    head = ("Variant", "subset", "metric", "change", "95 % interval", "seed margin", "paper", "ours",
            "decided by")
    rows = []

    def row(variant, subset, metric, v):
        iv = v["interval"]
        interval = "--" if iv is None else f"[{iv[0]:.2f}, {iv[1]:.2f}]"
        rows.append([variant, subset, metric, f"{v['change']:+.2f}", interval, f"{v['margin']:.2f}",
                     v["paper"], v["ours"], v["decided_by"]])

    for variant, per_metric in verdicts.items():
        for metric, v in per_metric.items():
            row(variant, "all", metric, v)
        for subset, per in targeted.get(variant, {}).items():
            for metric, v in per.items():
                row(variant, subset, metric, v)
    n = direction_counts(verdicts, targeted)
    lines = ["**Change from the full model: seed-mean change, 95 % paired bootstrap interval over the "
             f"samples ({resamples} resamples, seed {BOOTSTRAP_SEED}), seed margin (half-ranges "
             "summed); a direction holds when both exclude zero and it agrees with the paper**", "",
             markdown_table(head, rows, "lllrlrlll")]
    lines += ["", f"Of the paper's {n['total']} directions (variant, metric), {n['whole']} hold on the whole "
              f"split and {n['targeted']} on the variant's targeted subsets ({n['targeted_tested']} are "
              f"tested there); {n['either']} hold on one or the other. Subsets: "
              + "; ".join(f"{k}: {SUBSET_NOTES[k]}" for k in SUBSET_NOTES) + "."]
    return "\n".join(lines) + "\n"
