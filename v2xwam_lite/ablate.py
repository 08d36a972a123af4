"""Teaching ablations (paper Sec. 4.4, Table 4), retrained on the synthetic benchmark.

Each Table 4 row is a model trained from scratch with one switch of :class:`ModelConfig`
turned off, under exactly the same data, seeds, step budget and optimizer as the full model;
each is then scored on the validation split by the metric code of :mod:`v2xwam_lite.evaluate`.
Several seeds per variant give a spread, so that a difference smaller than the spread is not
read as an effect.

The budget (:data:`DEFAULT_STEPS` steps of batch 8 per run, two seeds, seven variants) is
chosen so that the whole suite fits a CPU (its run time is in benchmarks/README.md).
It is far shorter than the paper's 40 epochs; the table is a teaching measurement on our
benchmark, not a reproduction of Table 4. The runs are resumable: a finished run (its
``metrics.json`` exists) is not repeated, so an interrupted suite continues where it stopped.

    python -m v2xwam_lite ablate --data /path/to/spd --out runs/ablate --seeds 0 1
"""
from __future__ import annotations

import json
import math
from pathlib import Path

from .checkpoint import export_weights
from .config import AugmentConfig, ModelConfig, TrainConfig
from .evaluate import evaluate_model, model_from_checkpoint, split_loader
from .train import train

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
DEFAULT_STEPS = 500
# the default checkpoint's learning rate (README): 10x the paper's 2e-4, for CPU-sized budgets
DEFAULT_LR = 2e-3


def slug(variant: str) -> str:
    """File-name form of a Table 4 row: "w/o Flow Transport" -> "wo_flow_transport"."""
    s = variant.lower().replace("w/o", "wo").replace("(", "").replace(")", "").replace("-", "_")
    return "_".join(s.split())


def variant_config(variant: str, base: ModelConfig | None = None) -> ModelConfig:
    """The ModelConfig of a Table 4 row (``base`` with its switches off; default lite)."""
    if variant not in ABLATIONS:
        raise ValueError(f"unknown ablation {variant!r}; known: {', '.join(ABLATIONS)}")
    return (base or ModelConfig.lite()).replace(**ABLATIONS[variant])


def train_config(steps: int = DEFAULT_STEPS, seed: int = 0, lr: float = DEFAULT_LR) -> TrainConfig:
    """The shared recipe: Sec. 4.1.2's optimizer and schedule over ``steps`` steps, no early stop.

    It is :meth:`TrainConfig.lite` (with the EMA warm-up of short runs) at learning rate ``lr``.
    """
    if steps < 1:
        raise ValueError(f"ablation steps must be >= 1, got {steps}")
    return TrainConfig.lite().replace(lr=lr, max_steps=steps, epochs=10 ** 6, patience=10 ** 6, seed=seed)


def run_variant(variant: str, seed: int, data_root, out_dir, *, base: ModelConfig | None = None,
                steps: int = DEFAULT_STEPS, lr: float = DEFAULT_LR, val_split: str = "val", cache_dir=None,
                device=None, progress: bool | None = False, split_file=None) -> dict:
    """Train one variant for one seed and score its final EMA weights on ``val_split``.

    ``split_file``: the cooperative split JSON, when not inside ``data_root``.

    Writes ``out_dir/<slug>_s<seed>/`` (the Trainer's run folder, ``metrics.json``) and a
    float16 inference checkpoint ``out_dir/checkpoints/<slug>_s<seed>.pt``. A run whose
    ``metrics.json`` exists is read back instead of retrained.

    Returns:
        {"variant", "seed", "metrics": flat metric dict (evaluate.evaluate_model's "model"),
         "checkpoint": the file name in out_dir/checkpoints}.
    """
    run = Path(out_dir) / f"{slug(variant)}_s{seed}"
    done = run / "metrics.json"
    if done.is_file():
        return json.loads(done.read_text())
    cfg = variant_config(variant, base)
    resume = run / "last.pt" if (run / "last.pt").is_file() else None
    summary = train(data_root, run, cfg, train_config(steps, seed, lr), AugmentConfig(), device=device,
                    resume=resume, checkpoint_every=50, progress=progress, val_split=None,
                    cache_dir=cache_dir, split_file=split_file)
    summary.pop("trainer")
    ckpt = export_weights(run / "last.pt", Path(out_dir) / "checkpoints" / f"{slug(variant)}_s{seed}.pt")
    model, cfg = model_from_checkpoint(ckpt, device=device)
    loader = split_loader(data_root, cfg, val_split, cache_dir=cache_dir, split_file=split_file)
    metrics = evaluate_model(model, loader, cfg, baselines=False)["metrics"]["model"]
    result = {"variant": variant, "seed": seed, "steps": summary["step"], "metrics": metrics,
              "checkpoint": ckpt.name}  # in out_dir/checkpoints
    tmp = done.with_name("metrics.json.tmp")
    tmp.write_text(json.dumps(result, indent=1))
    tmp.replace(done)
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
    head = ("| Method | Avg. L2 (m) | Avg. Collision (%) | Avg. Occupied IoU (%) "
            "| Avg. Flow EPE (m) | seeds |"
            "\n|---|---:|---:|---:|---:|---|")
    lines = [f"**{title}**", "", head, "| *Measured here, on the synthetic benchmark* | | | | | |"]
    for variant, row in table.items():
        cells = [f"{row[m][0]:.2f} ± {row[m][1]:.2f}" for m in METRICS]
        lines.append(f"| {variant} | " + " | ".join(cells) + f" | {', '.join(map(str, row['seeds']))} |")
    lines.append("| *Reported by the paper's authors on real V2X-Seq-SPD (Table 4); not measured here* "
                 "| | | | | |")
    for variant, vals in PAPER_TABLE4.items():
        lines.append(f"| {variant} (paper) | " + " | ".join(f"{v:.2f}" for v in vals) + " | |")
    return "\n".join(lines) + "\n"


def run_ablations(data_root, out_dir, *, seeds=(0, 1), variants=None, base: ModelConfig | None = None,
                  steps: int = DEFAULT_STEPS, lr: float = DEFAULT_LR, val_split: str = "val", cache_dir=None,
                  device=None, progress: bool | None = False, log=print, split_file=None) -> dict:
    """Retrain and score every variant for every seed; write ``ablation.json`` and ``ablation.md``.

    ``split_file``: the cooperative split JSON, when not inside ``data_root``.

    Returns:
        {"runs": [run_variant results], "table": summarize(runs), "budget": {...}, "files": [...]}.
    """
    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    variants = list(variants or ABLATIONS)
    runs = []
    for seed in seeds:
        for variant in variants:
            log(f"ablation {variant!r}, seed {seed}: {steps} steps")
            runs.append(run_variant(variant, seed, data_root, out, base=base, steps=steps, lr=lr,
                                    val_split=val_split, cache_dir=cache_dir, device=device,
                                    progress=progress, split_file=split_file))
    table = summarize(runs)
    budget = {"steps": steps, "batch_size": TrainConfig().batch_size, "lr": lr, "seeds": list(seeds),
              "data": Path(data_root).name, "val_split": val_split}
    title = (f"Table 4 shape -- ablations retrained on the synthetic benchmark ({budget['data']}, "
             f"split {val_split!r}; {steps} steps x batch {budget['batch_size']} each, seeds "
             f"{', '.join(map(str, seeds))}; mean ± half-range over seeds)")
    result = {"runs": runs, "table": table, "budget": budget}
    (out / "ablation.json").write_text(json.dumps(result, indent=1))
    (out / "ablation.md").write_text(table_markdown(table, title))
    result["files"] = [str(out / "ablation.json"), str(out / "ablation.md")]
    return result


# lower is better for every metric except occupied IoU
HIGHER_IS_BETTER = {"l2_avg": False, "collision_avg": False, "iou_avg": True, "epe_avg": False}


def directions(table: dict) -> dict:
    """Which of the paper's Table 4 directions hold on our table, beyond the seed spread.

    For each variant and metric, the paper's direction is the sign of its change from the full
    model in :data:`PAPER_TABLE4` (worse, better or equal). Ours is the change of the seed means;
    it counts only when larger than the sum of the two rows' spreads (half-ranges over seeds).

    Args:
        table: :func:`summarize`'s table (must hold :data:`FULL`).
    Returns:
        {variant: {metric: {"paper": "worse"|"better"|"equal", "ours": "worse"|"better"|"within spread",
        "change": signed change of the mean (variant - full), "margin": the spread sum,
        "holds": bool}}} for every variant other than the full model.
    """
    full = table[FULL]
    out = {}
    for variant, row in table.items():
        if variant == FULL:
            continue
        out[variant] = {}
        for k, metric in enumerate(METRICS):
            sign = -1.0 if HIGHER_IS_BETTER[metric] else 1.0  # sign * change > 0 means worse
            p = sign * (PAPER_TABLE4[variant][k] - PAPER_TABLE4[FULL][k])
            paper = "worse" if p > 0 else "better" if p < 0 else "equal"
            change = row[metric][0] - full[metric][0]
            margin = row[metric][1] + full[metric][1]
            # a change equal to the spread (up to rounding: means and half-ranges of the same
            # numbers) is not larger than it
            within = abs(change) <= margin or math.isclose(abs(change), margin, rel_tol=1e-9, abs_tol=1e-12)
            ours = "within spread" if within else ("worse" if sign * change > 0 else "better")
            out[variant][metric] = {"paper": paper, "ours": ours, "change": change, "margin": margin,
                                    "holds": ours == paper}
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
