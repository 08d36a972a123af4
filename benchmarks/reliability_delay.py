"""Where does w/o Reliability gain under a message delay? Stale content against the fall of kappa_t.

Not a timing. The ablation suite finds that under a 0.5 s delay the variant without reliability
predicts better flow than the full model. A delay does two things to the full model: the roadside
content is stale, and kappa_t = exp(-|dt| / tau_c) (eq:temporal_confidence) falls with the larger
time gap, which turns the message down. The fault suite separates the two: ``delay`` does both,
``delay_hidden`` delivers the same stale content with clean timestamps, so kappa_t keeps its clean
value (v2xwam_lite.faults). This scores the full model and w/o Reliability of every seed of a suite
on the first samples of a split, clean and under both faults, on the same samples.

    python benchmarks/reliability_delay.py --suite runs/ablate --data sim272 --cache-dir cache272 \
        [--delay 0.5] [--samples 288] [--out benchmarks/results/reliability_delay]
"""
import argparse
import json
from pathlib import Path

import torch
from torch.utils.data import DataLoader, Subset

from v2xwam_lite.ablate import DEFAULT_SEEDS, FULL, METRICS, slug
from v2xwam_lite.data import collate
from v2xwam_lite.evaluate import evaluate_model, model_from_checkpoint, split_loader
from v2xwam_lite.faults import Fault, FaultyDataset
from v2xwam_lite.model.fusion import pair_kappa

VARIANTS = (FULL, "w/o Reliability")
CONDITIONS = ("none", "delay", "delay_hidden")


def mean_kappa(batches) -> float:
    """Mean kappa_t the full model reads from the batches (over the samples whose message arrived)."""
    return float(torch.cat([pair_kappa(b["pair_geometry"])[b["infra_valid"]] for b in batches]).mean())


def score(suite: Path, data, cache_dir, seeds, delay: float, samples: int, split: str = "val") -> dict:
    models = {}
    for v in VARIANTS:
        for s in seeds:
            path = suite / "checkpoints" / f"{slug(v)}_s{s}.pt"
            if not path.is_file():
                raise FileNotFoundError(f"suite checkpoint {path} of {v!r} seed {s} does not exist")
            models[v, s] = model_from_checkpoint(path)
    cfg = next(iter(models.values()))[1]
    clean = split_loader(data, cfg, split, cache_dir=cache_dir).dataset
    rows, kappa = [], {}
    for kind in CONDITIONS:
        ds = clean if kind == "none" else FaultyDataset.from_dataset(clean, Fault(kind, delay))
        batches = list(DataLoader(Subset(ds, range(min(samples, len(ds)))), batch_size=8, collate_fn=collate))
        kappa[kind] = mean_kappa(batches)
        for (v, s), (model, c) in models.items():
            m = evaluate_model(model, batches, c, baselines=False)["metrics"]["model"]
            rows.append({"condition": kind, "variant": v, "seed": s, **{k: m[k] for k in METRICS}})
            print(f"{kind:13s} {v:16s} seed {s}: " + "  ".join(f"{k} {m[k]:.4f}" for k in METRICS),
                  flush=True)
    return {"delay_s": delay, "samples": min(samples, len(clean)), "split": split, "data": Path(data).name,
            "seeds": list(seeds), "kappa_full": kappa, "rows": rows}


def seed_means(result: dict) -> dict:
    """{variant: {condition: {metric: mean over seeds}}}."""
    out = {}
    for v in VARIANTS:
        out[v] = {}
        for kind in CONDITIONS:
            rows = [r for r in result["rows"] if r["variant"] == v and r["condition"] == kind]
            out[v][kind] = {k: sum(r[k] for r in rows) / len(rows) for k in METRICS}
    return out


def report(result: dict) -> str:
    means, d = seed_means(result), result["delay_s"]
    lines = [f"{result['samples']} samples of {result['data']} {result['split']!r}, seeds "
             f"{', '.join(map(str, result['seeds']))} (mean); delay {d:g} s; full model's mean kappa: "
             + ", ".join(f"{k} {x:.3f}" for k, x in result["kappa_full"].items())]
    for metric, label in (("epe_avg", "flow EPE (m)"), ("iou_avg", "occupied IoU (%)")):
        lines.append(f"{label:18s}{'clean':>8s}{'hidden':>8s}{'delay':>8s}{'stale content':>15s}"
                     f"{'kappa falls':>13s}")
        for v in VARIANTS:
            e = {k: means[v][k][metric] for k in CONDITIONS}
            lines.append(f"{v:18s}{e['none']:8.3f}{e['delay_hidden']:8.3f}{e['delay']:8.3f}"
                         f"{e['delay_hidden'] - e['none']:+15.3f}{e['delay'] - e['delay_hidden']:+13.3f}")
    return "\n".join(lines)


def main():
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--suite", required=True, help="the ablate --out folder (its checkpoints/ are read)")
    ap.add_argument("--data", required=True, help="the SPD-layout folder the suite was scored on")
    ap.add_argument("--cache-dir", default=None)
    ap.add_argument("--seeds", type=int, nargs="+", default=list(DEFAULT_SEEDS))
    ap.add_argument("--delay", type=float, default=0.5, help="seconds (default 0.5: the suite's fault)")
    ap.add_argument("--samples", type=int, default=288, help="first samples of the split (the suite's 288)")
    ap.add_argument("--out", default=None, help="folder for reliability_delay.json (default: print only)")
    args = ap.parse_args()
    result = score(Path(args.suite), args.data, args.cache_dir, args.seeds, args.delay, args.samples)
    print(report(result))
    if args.out:
        out = Path(args.out)
        out.mkdir(parents=True, exist_ok=True)
        (out / "reliability_delay.json").write_text(json.dumps(result, indent=1) + "\n")
        print(f"wrote {out / 'reliability_delay.json'}")


if __name__ == "__main__":
    main()
