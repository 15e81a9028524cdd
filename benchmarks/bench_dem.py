"""DEM build and gap-filling timings, each with its ratio to a baseline measured in the same run.

Target (issue 2, item 3): 1 M points into a 256 x 256 map of 0.1 m in under 50 ms.

Baselines (each ratio between timings on the same points, float32 with float32, float64 with float64):
* ``scipy.stats.binned_statistic_2d`` for the same four statistics (max, mean, std, count);
* sorting + ``np.maximum.reduceat`` (the classic vectorised group-by) for the max alone.

Run: ``python benchmarks/bench_dem.py [--points 1000000] [--repeat 7]``
"""

from __future__ import annotations

import argparse
import time

import numpy as np
from scipy.stats import binned_statistic_2d

from terrainstudio.core import Heightmap
from terrainstudio.core.dem import build_dem
from terrainstudio.core.gapfill import fill_linear, fill_plane


def best_ms(fn, repeat: int) -> float:
    fn()
    ts = []
    for _ in range(repeat):
        t0 = time.perf_counter()
        fn()
        ts.append(time.perf_counter() - t0)
    return 1e3 * min(ts)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--points", type=int, default=1_000_000)
    ap.add_argument("--repeat", type=int, default=7)
    args = ap.parse_args()
    rng = np.random.default_rng(0)
    shape, res = (256, 256), 0.1
    n = args.points
    # a robot-centric scan: points spread over the map and a bit beyond, heights of rough ground
    # with some ceiling points
    pts64 = np.column_stack([rng.uniform(-13.5, 13.5, (n, 2)), rng.normal(0.0, 0.5, n)])
    pts64[: n // 50, 2] += 4.0
    pts32 = pts64.astype(np.float32)

    t_dem32 = best_ms(lambda: build_dem(pts32, res, shape, ceiling=2.0), args.repeat)
    t_dem64 = best_ms(lambda: build_dem(pts64, res, shape, ceiling=2.0), args.repeat)

    hm0 = Heightmap.zeros(shape, res)
    x0, x1, y0, y1 = hm0.extent
    bins = [np.linspace(x0, x1, shape[0] + 1), np.linspace(y0, y1, shape[1] + 1)]

    def scipy_dem(pts):
        keep = pts[:, 2] <= 2.0
        p = pts[keep]
        for stat in ("max", "mean", "std", "count"):
            binned_statistic_2d(p[:, 0], p[:, 1], p[:, 2], statistic=stat, bins=bins)

    # each ratio compares timings on the same points (same dtype)
    t_scipy32 = best_ms(lambda: scipy_dem(pts32), max(1, args.repeat // 3))
    t_scipy = best_ms(lambda: scipy_dem(pts64), max(1, args.repeat // 3))

    def sort_max():
        i, j, inside = hm0.world_to_cell(pts64[:, :2])
        flat = (i * shape[1] + j)[inside]
        z = pts64[inside, 2]
        order = np.argsort(flat, kind="stable")
        f, zs = flat[order], z[order]
        starts = np.flatnonzero(np.r_[True, f[1:] != f[:-1]])
        out = np.full(shape[0] * shape[1], np.nan)
        out[f[starts]] = np.maximum.reduceat(zs, starts)
        return out

    t_sort = best_ms(sort_max, args.repeat)

    print(f"build_dem {n:,} points -> {shape[0]}x{shape[1]} (float32 points, 5 layers + ceiling): {t_dem32:.1f} ms"
          f"  (target < 50 ms: {'met' if t_dem32 < 50 else 'MISSED'})")
    print(f"build_dem {n:,} points (float64 points): {t_dem64:.1f} ms")
    print(f"baseline scipy binned_statistic_2d (max, mean, std, count) on the float32 points: {t_scipy32:.1f} ms"
          f"  -> build_dem (float32) is {t_scipy32 / t_dem32:.1f}x faster")
    print(f"baseline scipy binned_statistic_2d on the float64 points: {t_scipy:.1f} ms"
          f"  -> build_dem (float64) is {t_scipy / t_dem64:.1f}x faster")
    print(f"baseline argsort + np.maximum.reduceat (max only): {t_sort:.1f} ms"
          f"  -> build_dem (all layers) is {t_sort / t_dem64:.1f}x faster")

    # gap filling on a 256 x 256 sparse map: 30 % of cells unknown at random plus a few large holes
    X, Y = hm0.cell_centers()
    h = (0.2 * np.sin(X / 2.0) + 0.05 * Y).astype(np.float32)
    h[rng.random(shape) < 0.3] = np.nan
    h[100:140, 30:90] = np.nan
    t_lin = best_ms(lambda: fill_linear(h, max_hole_cells=50), max(1, args.repeat // 3))
    t_plane = best_ms(lambda: fill_plane(h, radius_cells=2, max_hole_cells=50), max(1, args.repeat // 3))

    def griddata_baseline():
        from scipy.interpolate import griddata

        known = np.isfinite(h)
        ki, kj = np.nonzero(known)
        ti, tj = np.nonzero(~known)
        griddata(np.c_[ki, kj].astype(float), h[known], np.c_[ti, tj].astype(float), method="linear")

    t_grid = best_ms(griddata_baseline, 1)
    print(f"fill_linear 256x256, 30 % unknown, max_hole_cells=50: {t_lin:.0f} ms;"
          f" baseline scipy griddata(linear) on all known cells: {t_grid:.0f} ms -> {t_grid / t_lin:.1f}x")
    print(f"fill_plane 256x256, radius 2, max_hole_cells=50: {t_plane:.0f} ms"
          f" ({t_grid / t_plane:.1f}x faster than the griddata baseline)")


if __name__ == "__main__":
    main()
