"""Scenes per minute of the simulator, and what one scene costs on disk.

Synthesizes a few scenes with the default sensor settings (or those given) into a
temporary folder and prints: wall time, scenes per minute, mean points per vehicle and
infrastructure cloud, megabytes per scene, the split of the written bytes by folder, and
the command and junction mix. Timings on a shared machine are noisy; run it alone.

    python benchmarks/synth_speed.py [--scenes 3] [--duration 20] [--seed 0] [--all-frames]
                                     [--option ego_az_step_deg=1.8 ...]
"""
from __future__ import annotations

import argparse
import tempfile
import time
from pathlib import Path

from v2xwam_lite.data.synth import synthesize
from v2xwam_lite.data.synth.options import parse_options


def _bytes_by_folder(root: Path) -> dict[str, int]:
    out: dict[str, int] = {}
    for p in root.rglob("*"):
        if p.is_file():
            rel = p.relative_to(root).parts
            key = "/".join(rel[:2]) if len(rel) > 2 else rel[0]
            out[key] = out.get(key, 0) + p.stat().st_size
    return dict(sorted(out.items(), key=lambda kv: -kv[1]))


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--scenes", type=int, default=3)
    ap.add_argument("--duration", type=float, default=20.0, help="seconds per scene (default 20)")
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--all-frames", action="store_true",
                    help="write every 10 Hz frame, not only 2 Hz keyframes")
    ap.add_argument("--option", action="append", default=[], help="a SynthOptions field as name=value")
    args = ap.parse_args()
    options = parse_options(args.option)
    with tempfile.TemporaryDirectory() as tmp:
        root = Path(tmp) / "spd"
        t0, c0 = time.perf_counter(), time.process_time()
        summary = synthesize(root, scenes=args.scenes, seed=args.seed, duration_s=args.duration,
                             keyframes_only=not args.all_frames, progress=False, **options)
        wall, cpu = time.perf_counter() - t0, time.process_time() - c0
        by_folder = _bytes_by_folder(root)
    n = summary["scenes"]
    print(f"{n} scenes x {args.duration:g} s ({'10 Hz' if args.all_frames else '2 Hz keyframes'}), "
          f"{summary['pairs']} frame pairs, options {options or 'default'}")
    print(f"wall time {wall:.1f} s -> {60.0 * n / wall:.1f} scenes per minute ({wall / summary['pairs']:.2f} "
          f"s per pair); CPU time {cpu:.1f} s -> {60.0 * n / cpu:.1f} scenes per CPU minute")
    pts = summary["mean_points"]
    print(f"points per cloud: vehicle {pts['vehicle']:.0f}, infrastructure {pts['infrastructure']:.0f}")
    print(f"disk: {summary['bytes'] / 1e6 / n:.2f} MB per scene "
          f"({summary['bytes'] / 1e3 / summary['pairs']:.0f} kB per pair)")
    for key, size in by_folder.items():
        print(f"  {key:40s} {size / 1e6:8.2f} MB")
    print(f"commands {summary['commands']}  junctions {summary['junctions']}  "
          f"ego crossed the junction in {summary['ego_crossed_junction']} scenes")


if __name__ == "__main__":
    main()
