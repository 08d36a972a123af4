"""Sizing at fixed compute: widths of the lite family trained for the same wall-clock budget.

Each width multiplies the narrow parts of ``ModelConfig.lite()`` (``d_model``, ``world_channels``,
``bev_channels``, ``hr_channels``, ``core_channels``, ``decoder_channels``) by a factor; the batch
contract, the paper grid, the message and every other field stay as they are. For every width the
script first times the trainer's own step on cached batches of the training split (median of
``--calib-steps`` after 3 warm-up steps), then gives each run ``minutes * 60 / step time`` optimizer
steps, so that the cosine schedule ends where the budget does and every width gets the same
training time whatever else the machine does later. Validation (the trainer's, at epoch ends and at
the last step, EMA weights) is not counted in the budget.

    python benchmarks/sizing.py --data SIM --cache-dir CACHE --out RUNS [--widths 1 2 4] \\
        [--seeds 0 1] [--minutes 20] [--lr 2e-3] [--json sizing.json] [--plot sizing.png]

A run whose ``result.json`` exists is not trained again, and one interrupted run resumes from its
``last.pt`` (written every 100 steps), so the study can be spread over several sessions. It prints
a Markdown table: per width, the parameters, the step time, the steps of the budget, and the last
validation's joint criterion, L2 and IoU (mean +- half the range over seeds). The plot
(``viz.sizing_figure``) draws the criterion against training hours, one line per run.
"""
from __future__ import annotations

import argparse
import json
import statistics
import time
from dataclasses import asdict
from pathlib import Path

import torch

from v2xwam_lite import ModelConfig, TrainConfig
from v2xwam_lite.model.wam import V2XWAM
from v2xwam_lite.train import Trainer, build_datasets, train

NARROW = ("d_model", "world_channels", "bev_channels", "hr_channels", "core_channels", "decoder_channels")


def lite_width(factor: int) -> ModelConfig:
    """``ModelConfig.lite()`` with its narrow widths multiplied by ``factor``."""
    base = ModelConfig.lite()
    return base.replace(**{k: int(getattr(base, k) * factor) for k in NARROW})


def step_seconds(cfg: ModelConfig, train_set, train_cfg: TrainConfig, steps: int, tmp: Path) -> float:
    """Median seconds of the trainer's optimizer step on real batches (3 warm-up steps first)."""
    trainer = Trainer(cfg, train_cfg, train_set, None, tmp, progress=False)
    times, batches = [], iter(trainer.loader)
    for k in range(3 + steps):
        batch = next(batches)
        t = time.perf_counter()
        trainer.train_step(batch)
        if k >= 3:
            times.append(time.perf_counter() - t)
    trainer.close()
    return statistics.median(times)


def run_one(args, factor: int, seed: int, steps: int, step_s: float, out: Path) -> dict:
    """Train one (width, seed) for ``steps`` steps (resuming its last.pt) and write its result.json."""
    done = out / "result.json"
    if done.is_file():
        return json.loads(done.read_text())
    cfg = lite_width(factor)
    train_cfg = TrainConfig.lite().replace(lr=args.lr, seed=seed, max_steps=steps, epochs=10_000,
                                           patience=10_000, num_workers=args.num_workers)
    resume = out / "last.pt" if (out / "last.pt").is_file() else None
    t = time.perf_counter()
    summary = train(args.data, out, cfg, train_cfg, cache_dir=args.cache_dir, resume=resume,
                    checkpoint_every=100, progress=False)
    wall = time.perf_counter() - t
    val = summary["trainer"].val_log.rows()
    result = {"width": factor, "seed": seed, "params": sum(p.numel() for p in V2XWAM(cfg).parameters()),
              "step_s": step_s, "steps": summary["step"], "budget_min": args.minutes,
              "wall_s": wall, "resumed": resume is not None, "lr": args.lr,
              "val": [{k: r[k] for k in ("step", "criterion", "l2_avg", "iou_avg", "collision_avg")}
                      for r in val],
              "model_cfg": asdict(cfg)}
    tmp = done.with_suffix(".tmp")
    tmp.write_text(json.dumps(result, indent=1))
    tmp.replace(done)
    return result


def _spread(values) -> str:
    mid, half = (max(values) + min(values)) / 2, (max(values) - min(values)) / 2
    return f"{mid:.3f} +- {half:.3f}" if len(values) > 1 else f"{values[0]:.3f}"


def table(results: list[dict]) -> str:
    """Markdown: one row per width, last-validation metrics as mean +- half-range over seeds."""
    lines = ["| width | parameters | step (s) | steps | seeds | criterion (lower is better) | L2 avg (m) "
             "| IoU avg (%) |", "|---|---:|---:|---:|---:|---:|---:|---:|"]
    for w in sorted({r["width"] for r in results}):
        rs = [r for r in results if r["width"] == w]
        last = [r["val"][-1] for r in rs]
        lines.append(f"| x{w} | {rs[0]['params']:,} | {rs[0]['step_s']:.2f} | {rs[0]['steps']:,} | "
                     f"{len(rs)} | {_spread([v['criterion'] for v in last])} | "
                     f"{_spread([v['l2_avg'] for v in last])} | {_spread([v['iou_avg'] for v in last])} |")
    return "\n".join(lines)


def main(argv=None) -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--data", required=True, help="SPD-layout folder with 'train' and 'val' splits")
    ap.add_argument("--cache-dir", default=None)
    ap.add_argument("--out", required=True, help="folder of the runs (one sub-folder per width and seed)")
    ap.add_argument("--widths", type=int, nargs="+", default=[1, 2, 4])
    ap.add_argument("--seeds", type=int, nargs="+", default=[0, 1])
    ap.add_argument("--minutes", type=float, default=20.0, help="training budget per run (default 20)")
    ap.add_argument("--lr", type=float, default=2e-3)
    ap.add_argument("--calib-steps", type=int, default=12)
    ap.add_argument("--num-workers", type=int, default=1,
                    help="DataLoader workers (default 1: reading cached samples overlaps the step)")
    ap.add_argument("--only", default=None, help="run only this width:seed (e.g. 2:0), then report")
    ap.add_argument("--json", default=None)
    ap.add_argument("--plot", default=None)
    args = ap.parse_args(argv)
    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    calib_file = out / "calibration.json"
    calib = json.loads(calib_file.read_text()) if calib_file.is_file() else {}
    train_set, _ = build_datasets(args.data, ModelConfig.lite(), val_split="", cache_dir=args.cache_dir)
    for w in args.widths:
        if str(w) not in calib:                       # the budget's step count is fixed once, when quiet
            s = step_seconds(lite_width(w), train_set, TrainConfig.lite().replace(lr=args.lr),
                             args.calib_steps, out / f"calib_x{w}")
            calib[str(w)] = {"step_s": s, "steps": int(args.minutes * 60 / s),
                             "threads": torch.get_num_threads()}
            calib_file.write_text(json.dumps(calib, indent=1))
            print(f"width x{w}: {s:.3f} s per step -> {calib[str(w)]['steps']} steps in {args.minutes:g} min",
                  flush=True)
    plan = [(w, s) for s in args.seeds for w in args.widths]
    if args.only:
        w, s = (int(v) for v in args.only.split(":"))
        plan = [(w, s)]
    for w, s in plan:
        c = calib[str(w)]
        r = run_one(args, w, s, c["steps"], c["step_s"], out / f"x{w}_s{s}")
        print(f"x{w} seed {s}: criterion {r['val'][-1]['criterion']:.3f}, L2 {r['val'][-1]['l2_avg']:.3f} m, "
              f"IoU {r['val'][-1]['iou_avg']:.2f} % after {r['steps']} steps", flush=True)
    results = [json.loads(p.read_text()) for p in sorted(out.glob("x*_s*/result.json"))]
    print(table(results))
    if args.json:
        Path(args.json).write_text(json.dumps({"calibration": calib, "runs": results}, indent=1))
    if args.plot:
        from v2xwam_lite.viz import sizing_figure
        sizing_figure(results).savefig(args.plot, dpi=110, bbox_inches="tight")


if __name__ == "__main__":
    main()
