"""Does a split exhibit what the benchmark is for? Cooperative vs. ego-only coverage of future occupancy.

For every sample, each future-occupied cell (steps 1..T, ego footprint excluded) belongs to an
actor. The cell counts as *visible to an agent* when that actor is seen by the agent's LiDAR NOW
(the current frame): its cooperative label carries the agent's track id (``veh_track_id`` /
``inf_track_id`` not "-1"), which the simulator writes when the agent's sweep has returns on the
actor. A model can only anticipate what some sensor sees now, so the gap between "ego" and
"either" is what cooperation can add.

    python benchmarks/coverage.py [--data DIR] [--split val]
"""
import argparse
from collections import Counter

from v2xwam_lite.data import SPDDataset
from v2xwam_lite.data.raster import rasterize_boxes
from v2xwam_lite.notebooks import data_root


def seen_now(ds: SPDDataset, spec) -> dict:
    """Cooperative track id -> (seen by ego, seen by infrastructure) at the current frame."""
    out = {}
    for box in ds.layout.labels("cooperative", spec.frame):
        ego = str(box.extra.get("veh_track_id", "-1")) != "-1"
        inf = str(box.extra.get("inf_track_id", "-1")) != "-1"
        out[str(box.track_id)] = (ego, inf)
    return out


def coverage(ds: SPDDataset) -> Counter:
    """Counts of future-occupied cells by who sees their actor now."""
    counts = Counter()
    for spec in ds.specs:
        seen = seen_now(ds, spec)
        for frame in spec.future:
            lab = ds.step_labels(spec, frame)
            if lab is None:
                continue
            foot = rasterize_boxes(lab.ego, ds.grid) > 0
            for k, track in enumerate(lab.tracks):
                cells = (rasterize_boxes(lab.boxes[k:k + 1], ds.grid) > 0) & ~foot
                n = int(cells.sum())
                ego, inf = seen.get(track, (False, False))
                counts["all"] += n
                counts["ego"] += n * ego
                counts["infrastructure"] += n * inf
                counts["either"] += n * (ego or inf)
    return counts


def main():
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--data", default=str(data_root()),
                    help="SPD-layout folder (default: the shipped subset)")
    ap.add_argument("--split", default="val")
    args = ap.parse_args()
    ds = SPDDataset(args.data, split=args.split, verbose=False)
    c = coverage(ds)
    print(f"{args.split}: {len(ds)} samples, {c['all']} future-occupied cells (steps 1-{ds.horizon})")
    for who in ("ego", "infrastructure", "either"):
        print(f"  visible now to {who:<15} {100.0 * c[who] / max(c['all'], 1):5.1f} %")


if __name__ == "__main__":
    main()
