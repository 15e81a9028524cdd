"""Benchmark of doc 001's image model and cost grid (issue 16), each with a ratio to a baseline
measured in the same run.

1. **Network throughput** at 320 x 240 (batch 1, CPU, ``--threads``, channels-last as in
   :func:`~terrainstudio.learn.terrain.evaluate.predict_images`): the shipped model's
   architecture (``models/terrain_erfnet`` if present, else the default widths) against the
   original ERFNet widths (16 / 64 / 128 channels, 5 + 8 blocks, with the same skip blocks and
   heads) as the baseline; target 10 images/s (doc 001: 6 Hz on a Jetson TX2).
2. **Cost grid of a 10,000-frame run after inference**: a synthetic quadruped run of 10,000 frames
   with an RGB-D image every 20th frame (500 images), predictions given (the "after inference"
   of the issue), :func:`~terrainstudio.learn.terrain.costmap.build_cost_grid` timed whole
   (depth decoding, projection through depth and pose, per-cell Kalman updates); target < 30 s.
   Baseline: the textbook per-measurement scalar Kalman update loop, timed on a sample of images
   and scaled to all of them.

Run: ``python benchmarks/bench_terrain.py [--threads 1] [--frames 10000] [--images 500]``
"""

from __future__ import annotations

import argparse
import sys
import time
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))


def bench_network(threads: int, n: int = 20) -> dict:
    import torch

    from terrainstudio.learn.terrain.networks import TerrainERFNet

    torch.set_num_threads(threads)
    shipped = ROOT / "models" / "terrain_erfnet"
    if (shipped / "card.json").exists():
        from terrainstudio.learn.terrain.evaluate import load_terrain_model

        ours, card = load_terrain_model(shipped)
        name = f"shipped {card.name} {card.architecture['kwargs']}"
    else:
        ours, name = TerrainERFNet(), "default TerrainERFNet"
    base = TerrainERFNet(widths=(16, 64, 128), n_mid=5, dilations=(2, 4, 8, 16, 2, 4, 8, 16)).eval()
    ours, base = (n.eval().to(memory_format=torch.channels_last) for n in (ours, base))  # the layout predict uses
    x = torch.rand(1, 3, 240, 320).contiguous(memory_format=torch.channels_last)

    def rate(net, k):
        with torch.inference_mode():
            net(x)
            t0, c0 = time.perf_counter(), time.process_time()
            for _ in range(k):
                net(x)
        return k / (time.perf_counter() - t0), k / max(time.process_time() - c0, 1e-9)

    (r_ours, c_ours), (r_base, c_base) = rate(ours, n), rate(base, max(3, n // 4))
    return {"model": name, "images_per_s": r_ours, "images_per_cpu_s": c_ours, "baseline_erfnet_images_per_s": r_base,
            "baseline_images_per_cpu_s": c_base, "ratio": r_ours / r_base, "target_10hz_ratio": r_ours / 10.0}


def naive_kalman(reader, preds, images, cfg, grid_shape, origin, K, T_wb, T_bc):
    """The per-measurement scalar Kalman loop (the baseline) on a few images; returns seconds."""
    from terrainstudio.learn.terrain.costmap import project_pixels_to_world

    mean = np.zeros(grid_shape)
    var = np.full(grid_shape, cfg.prior_var)
    cam = reader.cameras[0]
    t0 = time.perf_counter()
    for m in images:
        dep = reader.depth(cam, m)
        T = T_wb[m] @ (T_bc[m] if np.ndim(T_bc) == 3 else T_bc)
        pw, rows, cols = project_pixels_to_world(dep, K, T, cfg.pixel_step, cfg.min_depth, cfg.max_depth)
        for (x, y, _), r, c in zip(pw, rows, cols):
            i = int(np.floor((x - origin[0]) / cfg.resolution + 0.5))
            j = int(np.floor((y - origin[1]) / cfg.resolution + 0.5))
            if 0 <= i < grid_shape[0] and 0 <= j < grid_shape[1]:
                z, R = preds["score"][m, r, c], max(float(preds["sigma"][m, r, c]) ** 2, 1e-4)
                Kg = var[i, j] / (var[i, j] + R)
                mean[i, j] += Kg * (z - mean[i, j])
                var[i, j] -= Kg * var[i, j]
    return time.perf_counter() - t0


def bench_costgrid(frames: int, images: int, out: Path) -> dict:
    from terrainstudio.labels.propagate import _camera_T, pose_matrices
    from terrainstudio.learn.terrain.costmap import CostGridConfig, build_cost_grid
    from terrainstudio.sessions import SessionReader
    from terrainstudio.testing.synthetic import make_synthetic_session

    name = f"terrain_bench_{frames}_{images}"
    p = out / name
    if not (p / "manifest.json").exists():
        make_synthetic_session(out, name, n_frames=frames, n_keyframes=2, robot="quadruped", grid_shape=(32, 32),
                               n_images=images, image_size=(160, 120), with_lidar=False, rate_hz=20.0, speed=0.3,
                               overwrite=True)
    r = SessionReader(p)
    cam = r.cameras[0]
    info = r.camera(cam)
    M = len(r.camera_frames(cam))
    rng = np.random.default_rng(0)
    preds = {"score": rng.normal(0, 1, (M, info.height, info.width)).astype(np.float32),
             "sigma": rng.uniform(0.3, 1.0, (M, info.height, info.width)).astype(np.float32)}
    cfg = CostGridConfig()
    t0, c0 = time.perf_counter(), time.process_time()
    grid = build_cost_grid(r, None, cfg, predictions=preds)
    t_ours, c_ours = time.perf_counter() - t0, time.process_time() - c0
    # baseline on a sample, scaled
    frames_idx = np.asarray(r.camera_frames(cam))
    T_wb = pose_matrices(np.asarray(r.poses)[frames_idx])
    sample = np.linspace(0, M - 1, min(5, M)).astype(int)
    t_naive = naive_kalman(r, preds, sample, cfg, grid.mean.shape, grid.origin, np.asarray(info.K, float), T_wb,
                           _camera_T(r, cam, info)) * M / len(sample)
    return {"frames": int(r.n_frames), "images": M, "seconds": t_ours, "cpu_seconds": c_ours, "target_30s_ratio": t_ours / 30.0,
            "naive_kalman_loop_s (scaled)": t_naive, "speedup": t_naive / t_ours,
            "observed_cells": int(np.isfinite(grid.mean).sum()), "grid": list(grid.mean.shape)}


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--threads", type=int, default=1)
    ap.add_argument("--frames", type=int, default=10000)
    ap.add_argument("--images", type=int, default=500)
    ap.add_argument("--skip-network", action="store_true", help="only the cost grid")
    a = ap.parse_args()
    out = ROOT / "benchmarks" / "out"
    out.mkdir(parents=True, exist_ok=True)
    import os

    print(f"load average {os.getloadavg()[0]:.1f} on {os.cpu_count()} cores (wall rates fall with it; the CPU-time "
          "rates are per second of this process's CPU)")
    net = None if a.skip_network else bench_network(a.threads)
    if net:
        print(f"network at 320 x 240, {a.threads} thread(s): {net['images_per_s']:.1f} images/s wall, "
              f"{net['images_per_cpu_s']:.1f} per CPU second ({net['model']}); original ERFNet widths "
              f"{net['baseline_erfnet_images_per_s']:.1f} / {net['baseline_images_per_cpu_s']:.1f}: x{net['ratio']:.2f} wall; "
              f"10 Hz target ratio {net['target_10hz_ratio']:.2f} (per CPU second {net['images_per_cpu_s'] / 10:.2f})")
    cg = bench_costgrid(a.frames, a.images, out)
    print(f"cost grid of a {cg['frames']}-frame run ({cg['images']} images, after inference): {cg['seconds']:.1f} s wall, "
          f"{cg['cpu_seconds']:.1f} s CPU "
          f"(target 30 s: ratio {cg['target_30s_ratio']:.2f}); per-measurement Kalman loop {cg['naive_kalman_loop_s (scaled)']:.1f} s "
          f"(scaled): x{cg['speedup']:.1f}; {cg['observed_cells']} observed cells of {cg['grid']}")


if __name__ == "__main__":
    main()
