"""Physics benchmarks: KKT-loss forward + backward per pose, pose solver poses/s.

Each figure is printed with its ratio to a baseline measured in the same run:

* KKT-loss (doc 000 eq. 3-4) at batch 256, forward + backward (inner solve included), for
  ``kkt_reference`` (63 points) and ``tracked_flippers``, on 256 x 256 robot-centric maps and on
  64 x 64 crops; baseline: a per-sample ``scipy.optimize.nnls`` loop on the same stacked systems
  (inner problem only). Doc 000 reports 35 ms per pose; target <= 0.02 ms per pose.
* Pose solver (doc 000 eq. 1, 5) on a 256 x 256 rough map, one map shared by all poses, for a
  ~200-point robot; baseline: the paper's steepest descent with a quadratic exterior penalty,
  batched in torch, run to the same accuracy budget. Target >= 10,000 poses/s.

Usage: ``python benchmarks/bench_physics.py [--threads N] [--quick]``. The machine is shared:
the load average is printed with the figures.
"""

from __future__ import annotations

import argparse
import os
import time

import numpy as np
import torch
from scipy.ndimage import gaussian_filter
from scipy.optimize import nnls

from terrainstudio.physics import kkt_loss, solve_pose
from terrainstudio.physics.kkt import kkt_system
from terrainstudio.robots import load_robot


def _best(fn, repeats: int) -> float:
    best = float("inf")
    for _ in range(repeats):
        t0 = time.perf_counter()
        fn()
        best = min(best, time.perf_counter() - t0)
    return best


def _rough(shape, sigma, cells, seed):
    rng = np.random.default_rng(seed)
    z = gaussian_filter(rng.normal(0, 1, shape), cells)
    return (z / z.std() * sigma).astype(np.float32)


def bench_kkt(robot_name: str, B: int, H: int, repeats: int, scipy_samples: int) -> dict:
    robot = load_robot(robot_name)
    rng = np.random.default_rng(0)
    base = _rough((H, H), 0.05, 3, 1)
    heights = torch.as_tensor(np.stack([base + rng.normal(0, 0.01, base.shape).astype(np.float32) for _ in range(B)]))
    poses = torch.zeros(B, 6)
    poses[:, 2] = torch.as_tensor(rng.uniform(0.05, 0.15, B), dtype=torch.float32)
    poses[:, 3] = torch.as_tensor(rng.uniform(-0.15, 0.15, B), dtype=torch.float32)
    poses[:, 4] = torch.as_tensor(rng.uniform(-0.15, 0.15, B), dtype=torch.float32)
    h = heights.clone().requires_grad_(True)

    def run():
        h.grad = None
        kkt_loss(h, poses, robot).loss.sum().backward()

    run()
    t = _best(run, repeats) / B
    # baseline: per-sample scipy NNLS on the same stacked systems (inner problem only)
    res = kkt_loss(heights.double(), poses.double(), robot)
    d = res.d.nan_to_num(0.0).numpy()
    _, _, _, A, b = kkt_system(torch.as_tensor(robot.points)[None], torch.as_tensor(robot.masses), poses.double())
    A, b = A.numpy(), b.numpy()
    n = min(scipy_samples, B)
    systems = [(np.vstack([A[k], np.diag(d[k])]), np.concatenate([b[k], np.zeros(robot.n_points)])) for k in range(n)]
    t0 = time.perf_counter()
    for M, rhs in systems:
        nnls(M, rhs, maxiter=20 * robot.n_points)
    t_scipy = (time.perf_counter() - t0) / n
    return {"robot": robot_name, "N": robot.n_points, "map": H, "ms_per_pose": t * 1e3, "scipy_ms_per_pose": t_scipy * 1e3}


def _steepest_descent_penalty(heights, x, y, yaw, robot, iters: int, rho: float = 1e4):
    """Doc 000's solver: steepest descent on the quadratic exterior penalty, batched (baseline)."""
    from terrainstudio.physics._grid import PreparedGrid

    B = len(x)
    grid = PreparedGrid(torch.as_tensor(heights)[None], 0.1, torch.zeros(1, 2))
    P = torch.as_tensor(robot.points, dtype=torch.float32)
    w = torch.as_tensor(robot.masses / robot.masses.sum(), dtype=torch.float32)
    u0 = torch.as_tensor((x / 0.1 + (heights.shape[0] - 1) / 2), dtype=torch.float32)[:, None]
    v0 = torch.as_tensor((y / 0.1 + (heights.shape[1] - 1) / 2), dtype=torch.float32)[:, None]
    cy = torch.as_tensor(np.cos(yaw) / 0.1, dtype=torch.float32)[:, None]
    sy = torch.as_tensor(np.sin(yaw) / 0.1, dtype=torch.float32)[:, None]
    off = torch.zeros((B, 1), dtype=torch.long)
    q = torch.zeros(B, 3)
    lr = 1.0 / (rho * P.shape[0])  # stable step: 1 / (largest curvature of the penalty)
    h0 = grid.sample_uv(u0 + cy * P[:, 0] - sy * P[:, 1], v0 + sy * P[:, 0] + cy * P[:, 1], off, True)
    q[:, 0] = (h0 - P[:, 2]).amax(1)
    for _ in range(iters):
        roll, pitch = q[:, 1:2], q[:, 2:3]
        cr, sr, cp, sp = roll.cos(), roll.sin(), pitch.cos(), pitch.sin()
        u_ = sr * P[:, 1] + cr * P[:, 2]
        v_ = cr * P[:, 1] - sr * P[:, 2]
        xp = cp * P[:, 0] + sp * u_
        zp = cp * u_ - sp * P[:, 0]
        h = grid.sample_uv(u0 + cy * xp - sy * v_, v0 + sy * xp + cy * v_, off, True)
        c = (h - q[:, 0:1] - zp).clamp_min(0.0)
        r = w - rho * c
        g = torch.stack([r.sum(1), (r * cp * v_).sum(1), (-r * xp).sum(1)], 1)
        q = q - g * lr
    return q


def bench_pose(B: int, repeats: int, spacing: float) -> dict:
    robot = load_robot("tracked_flippers", spacing=spacing)
    heights = _rough((256, 256), 0.05, 3, 2)
    rng = np.random.default_rng(5)
    x, y, yaw = rng.uniform(-10, 10, B), rng.uniform(-10, 10, B), rng.uniform(-np.pi, np.pi, B)
    out = {}

    def ours():
        out["sol"] = solve_pose(heights[None], x, y, yaw, robot)

    ours()
    t = _best(ours, repeats)
    sol = out["sol"]
    ref = solve_pose(heights[None], x, y, yaw, robot, tol=1e-4, max_iters=300, dtype=torch.float64)
    good = ref.converged
    err_ours = np.degrees(np.maximum(np.abs(sol.roll - ref.roll), np.abs(sol.pitch - ref.pitch)))[good]
    iters = 300
    t_sd = _best(lambda: out.__setitem__("sd", _steepest_descent_penalty(heights, x, y, yaw, robot, iters)), 1)
    q = out["sd"].numpy()
    err_sd = np.degrees(np.maximum(np.abs(q[:, 1] - ref.roll), np.abs(q[:, 2] - ref.pitch)))[good]
    return {
        "N": robot.n_points,
        "B": B,
        "poses_per_s": B / t,
        "converged": float(sol.converged.mean()),
        "iterations": sol.iterations,
        "err_deg_median": float(np.median(err_ours)),
        "err_deg_p95": float(np.percentile(err_ours, 95)),
        "sd_poses_per_s": B / t_sd,
        "sd_iters": iters,
        "sd_err_deg_median": float(np.median(err_sd)),
        "sd_err_deg_p95": float(np.percentile(err_sd, 95)),
    }


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--threads", type=int, default=1, help="torch intra-op threads (default 1: the CPU is shared)")
    ap.add_argument("--quick", action="store_true", help="smaller runs")
    args = ap.parse_args()
    torch.set_num_threads(args.threads)
    print(f"torch {torch.__version__}, threads {torch.get_num_threads()}, load average {os.getloadavg()[0]:.1f} on {os.cpu_count()} CPUs")
    rep = 2 if args.quick else 5
    print("\nKKT-loss forward + backward at batch 256 (inner NNLS included), float32 heights")
    for name in ("kkt_reference", "tracked_flippers"):
        for H in (64, 256):
            r = bench_kkt(name, 256, H, rep, 64 if args.quick else 256)
            print(
                f"  {name:17s} N={r['N']:3d} map {H}x{H}: {r['ms_per_pose']:.4f} ms/pose "
                f"(target <= 0.02; doc 000: 35 ms) | scipy-NNLS loop (inner only): {r['scipy_ms_per_pose']:.3f} ms/pose "
                f"-> {r['scipy_ms_per_pose'] / r['ms_per_pose']:.0f}x faster"
            )
    print("\nPose solver, one 256x256 rough map (sigma 5 cm), tracked_flippers")
    for spacing in (0.095,):  # ~200 points
        r = bench_pose(1024 if args.quick else 4096, 1 if args.quick else 3, spacing)
        print(
            f"  N={r['N']} B={r['B']}: {r['poses_per_s']:.0f} poses/s (target >= 10000), converged {r['converged']:.3f}, "
            f"{r['iterations']} iterations, |error| vs float64 reference: median {r['err_deg_median']:.4f} deg, p95 {r['err_deg_p95']:.4f} deg"
        )
        print(
            f"  baseline steepest descent + exterior penalty (doc 000), {r['sd_iters']} iterations: {r['sd_poses_per_s']:.0f} poses/s, "
            f"|error| median {r['sd_err_deg_median']:.3f} deg, p95 {r['sd_err_deg_p95']:.3f} deg "
            f"-> ours {r['poses_per_s'] / r['sd_poses_per_s']:.1f}x the poses/s"
        )


if __name__ == "__main__":
    main()
