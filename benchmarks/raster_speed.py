"""Points per second of ``points_to_bev`` against a plain ``numpy.histogramdd`` formulation.

The plain formulation bins the points twice with ``histogramdd``: once in (x, y) for the
counts (occupancy and density), once in (x, y, z) with z bins for the maximum height,
taken as the top edge of the highest non-empty z bin of each column. Both run on the
same 100k points; the script checks that the two agree (occupancy and density exactly,
height within one z bin) and prints the speed ratio.

    python benchmarks/raster_speed.py [--points 100000] [--repeat 20]
"""
from __future__ import annotations

import argparse
import math
import time

import numpy as np

from v2xwam_lite.config import GridConfig
from v2xwam_lite.data.raster import points_to_bev
from v2xwam_lite.geometry import BEVGrid


def histogramdd_bev(points: np.ndarray, grid: BEVGrid, z_bins: int = 256) -> np.ndarray:
    """The plain formulation: (3, nx, ny) BEV from two ``histogramdd`` calls."""
    g = grid
    xy_range = ((g.x_min, g.x_max), (g.y_min, g.y_max))
    zmask = (points[:, 2] >= g.z_min) & (points[:, 2] <= g.z_max)
    p = points[zmask]
    count, _ = np.histogramdd(p[:, :2], bins=(g.nx, g.ny), range=xy_range)
    col, _ = np.histogramdd(p[:, :3], bins=(g.nx, g.ny, z_bins), range=xy_range + ((g.z_min, g.z_max),))
    top = z_bins - np.argmax(col[:, :, ::-1] > 0, axis=2)                  # highest non-empty bin + 1
    height = np.where(count > 0, top / z_bins, 0.0)
    density = np.minimum(np.log1p(count) / math.log1p(g.cfg.density_ref), 1.0)
    return np.stack([count > 0, height, density]).astype(np.float32)


def random_points(n: int, seed: int = 0) -> np.ndarray:
    """Points spread a little beyond the paper grid (some fall outside every range)."""
    rng = np.random.default_rng(seed)
    return np.column_stack([rng.uniform(-60, 110, n), rng.uniform(-60, 60, n),
                            rng.normal(-1.0, 1.5, n), rng.uniform(0, 255, n)]).astype(np.float32)


def best_time(fn, repeat: int) -> float:
    """Best wall time of ``repeat`` calls (seconds); the best is the least disturbed by load."""
    fn()
    times = []
    for _ in range(repeat):
        t0 = time.perf_counter()
        fn()
        times.append(time.perf_counter() - t0)
    return min(times)


def main(argv=None) -> float:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--points", type=int, default=100_000)
    ap.add_argument("--repeat", type=int, default=20)
    args = ap.parse_args(argv)
    grid = BEVGrid(GridConfig())
    pts = random_points(args.points)
    fast, plain = points_to_bev(pts, grid), histogramdd_bev(pts, grid)
    assert np.array_equal(fast[0], plain[0]) and np.allclose(fast[2], plain[2], atol=1e-6)
    assert np.all(np.abs(fast[1] - plain[1]) <= 1.0 / 256 + 1e-6)
    t_fast = best_time(lambda: points_to_bev(pts, grid), args.repeat)
    t_plain = best_time(lambda: histogramdd_bev(pts, grid), args.repeat)
    print(f"points_to_bev   : {args.points / t_fast / 1e6:8.2f} M points/s ({t_fast * 1e3:.2f} ms)")
    print(f"histogramdd     : {args.points / t_plain / 1e6:8.2f} M points/s ({t_plain * 1e3:.2f} ms)")
    print(f"speed-up        : {t_plain / t_fast:.1f}x on {args.points} points")
    return t_plain / t_fast


if __name__ == "__main__":
    main()
