"""Samples per second of SPDDataset: uncached, cached (first and second epoch), 2 DataLoader workers.

Without ``--root`` it writes a scene in the SPD layout to a temporary folder with
SPDWriter: one sequence of 2 Hz keyframes, a vehicle LiDAR of 60k points and a roadside
LiDAR of 100k points per frame, 1920 x 1080 JPEG images, a few labelled actors. With
``--root`` it reads that folder instead (any SPD folder, synthetic or real).

The cached second epoch must be at least 5x faster than building samples from the files.

    python benchmarks/loader_speed.py [--root PATH --split all] [--frames 30] [--pcd binary_compressed]
"""
from __future__ import annotations

import argparse
import math
import tempfile
import time
from pathlib import Path

import numpy as np
import torch
from torch.utils.data import DataLoader

from v2xwam_lite.data import Box3D, Lane, MapData, SPDWriter
from v2xwam_lite.data.samples import SPDDataset, collate
from v2xwam_lite.geometry import Transform3D


def _cloud(rng, n: int, to_world: Transform3D) -> np.ndarray:
    """n points: ground around the sensor plus a few box-shaped clusters, in the sensor frame."""
    r, a = rng.uniform(2, 90, n), rng.uniform(-math.pi, math.pi, n)
    z = np.where(rng.random(n) < 0.8, -1.8, rng.uniform(-1.8, 1.5, n)) + rng.normal(0, 0.03, n)
    return np.column_stack([r * np.cos(a), r * np.sin(a), z, rng.uniform(0, 255, n)]).astype(np.float32)


def _image(rng) -> np.ndarray:
    small = rng.integers(0, 255, (27, 48, 3), dtype=np.uint8)
    return np.kron(small, np.ones((40, 40, 1), dtype=np.uint8))          # (1080, 1920, 3) blocky image


def write_scene(root: Path, frames: int, pcd: str, seed: int = 0) -> None:
    """One 2 Hz sequence: ego straight at 8 m/s, three cars, a roadside unit, a straight lane."""
    rng = np.random.default_rng(seed)
    w = SPDWriter(root)
    K, cam = np.array([[1000.0, 0, 960], [0, 1000.0, 540], [0, 0, 1]]), Transform3D.identity()
    infra = Transform3D.from_pose2d(60.0, 8.0, math.pi, z=6.0)
    for k in range(frames):
        t = 1_600_000_000.0 + 0.5 * k
        ego = Transform3D.from_pose2d(4.0 * k, 0.0, 0.0, z=1.8)
        vf, inf = f"{k:06d}", f"{1000 + k:06d}"
        w.add_vehicle_frame(vf, "0000", points=_cloud(rng, 60_000, ego), image=_image(rng), K=K,
                            lidar_to_camera=cam, lidar_to_novatel=Transform3D.identity(),
                            novatel_to_world=ego, labels=[], image_timestamp_us=round(t * 1e6),
                            pointcloud_timestamp_us=round(t * 1e6), intersection="bench", pcd_data=pcd)
        w.add_infra_frame(inf, "0000", points=_cloud(rng, 100_000, infra), image=_image(rng), K=K,
                          virtuallidar_to_camera=cam, virtuallidar_to_world=infra, labels=[],
                          image_timestamp_us=round((t + 0.04) * 1e6),
                          pointcloud_timestamp_us=round((t + 0.04) * 1e6), intersection="bench", pcd_data=pcd)
        w.add_pair(vf, inf, "0000")
        car_x = [20.0 + 10.0 * n + 3.0 * 0.5 * k for n in range(3)]          # world x, cars at 3 m/s
        cars = [Box3D("Car", f"{n + 1:06d}", car_x[n] - ego.t[0], 3.5 * (n - 1), -1.0, 4.5, 1.9, 1.6, 0.0)
                for n in range(3)]
        w.add_cooperative_labels(vf, cars)
    xs = np.linspace(-100, 4.0 * frames + 150, 20)
    w.add_map("bench", MapData(lanes=[Lane("1", np.column_stack([xs, 0 * xs]),
                                           np.column_stack([xs, 0 * xs + 4]),
                                            np.column_stack([xs, 0 * xs - 4]))]))
    w.finalize()


def epoch(ds, workers: int = 0) -> float:
    """Samples per second of one pass (batch size 1 through collate when workers > 0)."""
    t0 = time.perf_counter()
    if workers == 0:
        for k in range(len(ds)):
            ds[k]
    else:
        for _ in DataLoader(ds, batch_size=1, num_workers=workers, collate_fn=collate):
            pass
    return len(ds) / (time.perf_counter() - t0)


def main(argv=None) -> float:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--root", type=Path, default=None)
    ap.add_argument("--split", default="all")
    ap.add_argument("--frames", type=int, default=30)
    ap.add_argument("--pcd", default="binary_compressed", choices=("ascii", "binary", "binary_compressed"))
    args = ap.parse_args(argv)
    torch.set_num_threads(1)
    with tempfile.TemporaryDirectory() as tmp:
        root = args.root
        if root is None:
            root = Path(tmp) / "spd"
            t0 = time.perf_counter()
            write_scene(root, args.frames, args.pcd)
            print(f"wrote {args.frames} keyframes ({args.pcd} PCD) in {time.perf_counter() - t0:.1f} s")
        ds = SPDDataset(root, split=args.split, verbose=True)
        cached = SPDDataset(root, split=args.split, cache_dir=Path(tmp) / "cache", verbose=False)
        rates = {"uncached": epoch(ds), "cached, epoch 1 (build + write)": epoch(cached),
                 "cached, epoch 2 (read)": epoch(cached), "uncached, 2 workers": epoch(ds, 2),
                 "cached, 2 workers": epoch(cached, 2)}
    for name, r in rates.items():
        print(f"{name:34s}: {r:8.2f} samples/s")
    ratio = rates["cached, epoch 2 (read)"] / rates["uncached"]
    print(f"cached epoch 2 vs uncached        : {ratio:.1f}x on {len(ds)} samples")
    return ratio


if __name__ == "__main__":
    main()
