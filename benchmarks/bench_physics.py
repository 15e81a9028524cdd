"""Physics benchmarks: KKT-loss forward + backward per pose, pose solver poses/s.

Each figure is printed with its ratio to a baseline measured in the same run:

* KKT-loss (doc 000 eq. 3-4) at batch 256, forward + backward (inner solve included), for
  ``kkt_reference`` (63 points) and ``tracked_flippers``, on 256 x 256 robot-centric maps and on
  64 x 64 crops, through the compiled CPU kernels (the default), with a dense heights gradient and
  with ``sparse_grad=True``; baselines: a per-sample ``scipy.optimize.nnls`` loop on the same
  stacked systems (inner problem only) and the torch implementation (``backend="torch"``). Doc 000
  reports 35 ms per pose; target <= 0.02 ms per pose. Also printed: the forward alone and the cost
  of the output buffer alone with the scattered entries written: a fresh lazily zeroed ``(B, H, W)``
  array, and a recycled one (``physics/_buffers.py``, what the backward uses).
* Pose solver (doc 000 eq. 1, 5) for a ~200-point robot (tracked_flippers at spacing 0.095,
  210 points), one 256 x 256 map shared by all poses, on (a) a representative terrain: a
  256 x 256 window of the simulator's ``outdoor_flexible`` world (the terrain the simulator rests
  the robot on for every frame of a run), poses along its drive path, and (b) a rough random map
  (sigma 5 cm, correlation 3 cells) at random x, y, yaw, through the compiled kernels (the
  default); baselines: the torch implementation of the same algorithm and the paper's steepest
  descent with a quadratic exterior penalty, batched in torch, 300 iterations; accuracy against a
  float64 torch solve with a 10x tighter tolerance. Target >= 10,000 poses/s.

The compiled kernels' figures are for one thread unless said (``threads=1``; a second figure
with 2 threads); ``--threads`` sets torch's.

Usage: ``python benchmarks/bench_physics.py [--threads N] [--quick]``. The machine is shared:
the load average and CPU time are printed with the figures.
"""

from __future__ import annotations

import argparse
import os
import time

import numpy as np
import torch
from scipy.ndimage import gaussian_filter
from scipy.optimize import nnls

from terrainstudio.physics import _buffers, kkt_loss, solve_pose
from terrainstudio.core import world_to_uv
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


def bench_kkt(robot_name: str, B: int, H: int, repeats: int, scipy_samples: int, torch_baseline: bool = True) -> dict:
    robot = load_robot(robot_name)
    rng = np.random.default_rng(0)
    base = _rough((H, H), 0.05, 3, 1)
    heights = torch.as_tensor(np.stack([base + rng.normal(0, 0.01, base.shape).astype(np.float32) for _ in range(B)]))
    poses = torch.zeros(B, 6)
    poses[:, 2] = torch.as_tensor(rng.uniform(0.05, 0.15, B), dtype=torch.float32)
    poses[:, 3] = torch.as_tensor(rng.uniform(-0.15, 0.15, B), dtype=torch.float32)
    poses[:, 4] = torch.as_tensor(rng.uniform(-0.15, 0.15, B), dtype=torch.float32)
    h = heights.clone().requires_grad_(True)

    def run(backend="auto", sparse=False, threads=1):
        h.grad = None
        kkt_loss(h, poses, robot, backend=backend, sparse_grad=sparse, threads=threads).loss.sum().backward()

    def forward():
        with torch.no_grad():
            kkt_loss(h, poses, robot)

    run()
    run(sparse=True)
    forward()
    t = _best(run, repeats) / B
    t_sparse = _best(lambda: run(sparse=True), repeats) / B
    threads = min(2, os.cpu_count() or 1)
    run(threads=threads)
    t_mt = _best(lambda: run(threads=threads), repeats) / B
    t_mt_sparse = _best(lambda: run(sparse=True, threads=threads), repeats) / B
    t_fwd = _best(forward, repeats) / B
    t_torch = _best(lambda: run("torch"), max(2, repeats // 2)) / B if torch_baseline else float("nan")
    # the output buffer alone: a fresh lazily zeroed (B, H, W) array with the 4N-per-sample entries written
    xw, yw, _, _, _ = kkt_system(torch.as_tensor(robot.points)[None], torch.as_tensor(robot.masses), poses.double())
    ij = world_to_uv(torch.stack([xw, yw], -1), 0.1, (H, H)).floor().long().clamp(0, H - 2)  # first corners (B, N, 2)
    base = ij[..., 0] * H + ij[..., 1]
    idx = (base[:, None, :] + torch.tensor([0, H, 1, H + 1])[None, :, None]).reshape(B, -1)  # the four corners
    vals = torch.ones(idx.shape, dtype=torch.float32)
    t_buf = _best(lambda: torch.from_numpy(np.zeros((B, H * H), np.float32)).scatter_add_(1, idx, vals), repeats) / B
    # ... and a recycled one (what the backward uses: physics/_buffers.py, madvise-zeroed mappings)
    t_rbuf = _best(lambda: torch.from_numpy(_buffers.zeros((B, H * H), np.float32)).scatter_add_(1, idx, vals), repeats) / B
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
    return {
        "robot": robot_name,
        "N": robot.n_points,
        "map": H,
        "ms_per_pose": t * 1e3,
        "fwd_ms_per_pose": t_fwd * 1e3,
        "sparse_ms_per_pose": t_sparse * 1e3,
        "threads": threads,
        "mt_ms_per_pose": t_mt * 1e3,
        "mt_sparse_ms_per_pose": t_mt_sparse * 1e3,
        "torch_ms_per_pose": t_torch * 1e3,
        "buffer_ms_per_pose": t_buf * 1e3,
        "recycled_buffer_ms_per_pose": t_rbuf * 1e3,
        "scipy_ms_per_pose": t_scipy * 1e3,
    }


def _steepest_descent_penalty(heights, x, y, yaw, robot, iters: int, rho: float = 1e4, res: float = 0.1, center=(0.0, 0.0)):
    """Doc 000's solver: steepest descent on the quadratic exterior penalty, batched (baseline)."""
    from terrainstudio.physics._grid import PreparedGrid

    B = len(x)
    grid = PreparedGrid(torch.as_tensor(heights)[None], res, torch.as_tensor(np.asarray(center, np.float64))[None])
    P = torch.as_tensor(robot.points, dtype=torch.float32)
    w = torch.as_tensor(robot.masses / robot.masses.sum(), dtype=torch.float32)
    u0 = torch.as_tensor(((x - center[0]) / res + (heights.shape[0] - 1) / 2), dtype=torch.float32)[:, None]
    v0 = torch.as_tensor(((y - center[1]) / res + (heights.shape[1] - 1) / 2), dtype=torch.float32)[:, None]
    cy = torch.as_tensor(np.cos(yaw) / res, dtype=torch.float32)[:, None]
    sy = torch.as_tensor(np.sin(yaw) / res, dtype=torch.float32)[:, None]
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


def _outdoor_window(B: int, seed: int = 0):
    """256 x 256 window (0.05 m) of the simulator's outdoor_flexible world; poses along its drive path."""
    from terrainstudio.sessions.simulate.driver import _resample_loop, smooth_loop
    from terrainstudio.sessions.simulate.worlds import make_world

    w = make_world("outdoor_flexible", seed)
    g = w.grid
    _, xy, _ = _resample_loop(smooth_loop(w.path), 0.05)  # one frame every 5 cm, as the simulator drives
    head = np.arctan2(*(np.roll(xy, -1, 0) - xy)[:, ::-1].T)
    n = 256
    res = g.resolution
    half = 0.5 * n * res - 1.2  # keep the robot inside the window
    c0 = xy[len(xy) // 8]  # window centre on the path
    i, j, _ = g.world_to_cell(c0[None])
    i0, j0 = int(i[0]) - n // 2, int(j[0]) - n // 2
    win = np.ascontiguousarray(w.support[i0 : i0 + n, j0 : j0 + n], np.float32)
    center = np.asarray(g.cell_to_world(i0 + (n - 1) / 2, j0 + (n - 1) / 2), float).ravel()
    inside = np.all(np.abs(xy - center) < half, axis=1)
    pxy, pyaw = xy[inside], head[inside]
    rng = np.random.default_rng(seed)
    k = rng.integers(0, len(pxy), B)  # frames of several runs through the window: lateral offsets, heading noise
    lat = rng.uniform(-0.5, 0.5, B)
    x = pxy[k, 0] - np.sin(pyaw[k]) * lat
    y = pxy[k, 1] + np.cos(pyaw[k]) * lat
    yaw = pyaw[k] + rng.normal(0, 0.1, B)
    return win, res, center, x, y, yaw


def bench_pose(B: int, repeats: int, spacing: float, terrain: str) -> dict:
    robot = load_robot("tracked_flippers", spacing=spacing)
    if terrain == "outdoor":
        heights, res, center, x, y, yaw = _outdoor_window(B)
    else:
        heights = _rough((256, 256), 0.05, 3, 2)
        res, center = 0.1, np.zeros(2)
        rng = np.random.default_rng(5)
        x, y, yaw = rng.uniform(-10, 10, B), rng.uniform(-10, 10, B), rng.uniform(-np.pi, np.pi, B)
    out = {}
    kw = dict(resolution=res, center=tuple(center))

    def ours(threads=1):
        out["sol"] = solve_pose(heights[None], x, y, yaw, robot, threads=threads, **kw)

    ours()
    c0 = time.process_time()
    t = _best(ours, repeats)
    cpu = (time.process_time() - c0) / repeats
    sol = out["sol"]
    threads = min(2, os.cpu_count() or 1)
    t_mt = _best(lambda: ours(threads), repeats)
    t_torch = _best(lambda: solve_pose(heights[None], x, y, yaw, robot, backend="torch", **kw), 1)
    ref = solve_pose(heights[None], x, y, yaw, robot, tol=1e-4, max_iters=300, dtype=torch.float64, backend="torch", **kw)
    good = ref.converged & sol.converged
    err_ours = np.degrees(np.maximum(np.abs(sol.roll - ref.roll), np.abs(sol.pitch - ref.pitch)))[good]
    iters = 300
    t_sd = _best(lambda: out.__setitem__("sd", _steepest_descent_penalty(heights, x, y, yaw, robot, iters, res=res, center=center)), 1)
    q = out["sd"].numpy()
    err_sd = np.degrees(np.maximum(np.abs(q[:, 1] - ref.roll), np.abs(q[:, 2] - ref.pitch)))[good]
    return {
        "N": robot.n_points,
        "B": B,
        "poses_per_s": B / t,
        "cpu_poses_per_s": B / cpu,
        "torch_poses_per_s": B / t_torch,
        "threads": threads,
        "mt_poses_per_s": B / t_mt,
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
    print("\nKKT-loss forward + backward at batch 256 (inner NNLS included), float32 heights, one map per sample")
    for name in ("kkt_reference", "tracked_flippers"):
        for H in (64, 256):
            r = bench_kkt(name, 256, H, rep, 64 if args.quick else 256)
            t, ts = r["ms_per_pose"], r["sparse_ms_per_pose"]
            print(
                f"  {name:17s} N={r['N']:3d} map {H:3d}x{H:<3d}: {t:.4f} ms/pose dense gradient (target <= 0.02: {'met' if t <= 0.02 else 'missed'}), "
                f"{ts:.4f} sparse_grad=True ({'met' if ts <= 0.02 else 'missed'}) | forward alone {r['fwd_ms_per_pose']:.4f} | "
                f"{r['threads']} threads: {r['mt_ms_per_pose']:.4f} dense, {r['mt_sparse_ms_per_pose']:.4f} sparse | doc 000: 35 ms"
            )
            print(
                f"  {'':17s}       baselines: scipy-NNLS loop (inner only) {r['scipy_ms_per_pose']:.3f} ms/pose -> {r['scipy_ms_per_pose'] / t:.0f}x; "
                f"torch backend {r['torch_ms_per_pose']:.4f} -> {r['torch_ms_per_pose'] / t:.1f}x | the dense output buffer alone "
                f"(zeroed ({256},{H},{H}) + scatter): fresh {r['buffer_ms_per_pose']:.4f} ms/pose, recycled (ours) "
                f"{r['recycled_buffer_ms_per_pose']:.4f}"
            )
    print("\nPose solver, tracked_flippers, one 256x256 map shared by all poses (compiled kernels, one thread unless said)")
    for terrain, label in (("outdoor", "outdoor_flexible world window (0.05 m), poses along the drive path"), ("rough", "rough random map (0.1 m, sigma 5 cm)")):
        r = bench_pose(1024 if args.quick else 4096, 1 if args.quick else 3, 0.095, terrain)
        print(f"  {label}")
        print(
            f"    N={r['N']} B={r['B']}: {r['poses_per_s']:.0f} poses/s (CPU-time figure {r['cpu_poses_per_s']:.0f}; target >= 10000: "
            f"{'met' if r['poses_per_s'] >= 10000 else 'missed'}), converged {r['converged']:.3f}, slowest pose {r['iterations']} iterations, "
            f"|error| vs float64 reference: median {r['err_deg_median']:.4f} deg, p95 {r['err_deg_p95']:.4f} deg; "
            f"{r['threads']} threads: {r['mt_poses_per_s']:.0f} poses/s"
        )
        print(
            f"    baselines: torch backend (same algorithm) {r['torch_poses_per_s']:.0f} poses/s -> {r['poses_per_s'] / r['torch_poses_per_s']:.1f}x; "
            f"steepest descent + exterior penalty (doc 000), {r['sd_iters']} iterations: {r['sd_poses_per_s']:.0f} poses/s "
            f"(|error| median {r['sd_err_deg_median']:.3f} deg, p95 {r['sd_err_deg_p95']:.3f} deg) -> {r['poses_per_s'] / r['sd_poses_per_s']:.0f}x"
        )


if __name__ == "__main__":
    main()
