"""Physics benchmarks: KKT-loss forward + backward per pose, pose solver poses/s.

Each figure is printed with its ratio to a baseline measured in the same run:

* KKT-loss (doc 000 eq. 3-4) at batch 256, forward + backward (inner solve included), for
  ``kkt_reference`` (63 points) and ``tracked_flippers``, on 256 x 256 robot-centric maps and on
  64 x 64 crops, through the compiled CPU kernels (the default), with a dense heights gradient and
  with ``sparse_grad=True``; baselines: a per-sample ``scipy.optimize.nnls`` loop on the same
  stacked systems (inner problem only) and the torch reference (``backend="torch"``: plain
  autograd, device-agnostic). Doc 000
  reports 35 ms per pose; target <= 0.02 ms per pose. Also printed: the forward alone and the cost
  of the output buffer alone with the scattered entries written: a fresh lazily zeroed ``(B, H, W)``
  array, and a recycled one (``physics/_buffers.py``, what the backward uses).
* Pose solver (doc 000 eq. 1, 5) for a ~200-point robot (tracked_flippers at spacing 0.095,
  210 points), one 256 x 256 map shared by all poses, on (a) a representative terrain: a
  256 x 256 window of the simulator's ``outdoor_flexible`` world (the terrain the simulator rests
  the robot on for every frame of a run), poses along its drive path, and (b) a rough random map
  (sigma 5 cm, correlation 3 cells) at random x, y, yaw, through the compiled kernels (the
  default); baselines: the torch implementation of the same algorithm and the paper's steepest
  descent with a quadratic exterior penalty, batched in torch, 300 iterations at a step tuned on
  the reference poses (factors 1-10,000 of the safe step 1 / (rho N)), with its convergence (and
  at 3,000 iterations); also
  ``polish=True``. Accuracy against an independent reference: scipy's SLSQP on the exact eq. 5
  objective with bilinear heights (``terrainstudio.testing.physics_reference``), started at each
  method's result on the first 200 poses (how far it moves them, how much lower it finds the
  centre of mass). Target >= 10,000 poses/s.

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


def _steepest_descent_penalty(heights, x, y, yaw, robot, iters: int, rho: float = 1e4, res: float = 0.1, center=(0.0, 0.0), step: float = 1.0):
    """Doc 000's solver: steepest descent on the quadratic exterior penalty, batched (baseline).

    Fixed step ``step / (rho N)`` (``step = 1``: 1 / the largest curvature the penalty can have, the
    safe step; larger steps are tuned in :func:`bench_pose`). Returns ``q (B, 3)`` and the last
    step's largest change ``(B,)`` (the convergence test: < 1e-5 rad / m) and violation ``(B,)``.
    """
    from terrainstudio.physics._grid import PreparedGrid

    B = len(x)
    grid = PreparedGrid(torch.as_tensor(heights)[None], res, torch.as_tensor(np.asarray(center, np.float64))[None])
    P = torch.as_tensor(robot.points, dtype=torch.float32)
    w = torch.as_tensor(robot.masses / robot.masses.sum(), dtype=torch.float32)
    uv0 = world_to_uv(torch.as_tensor(np.stack([x, y], -1), dtype=torch.float64), res, heights.shape, tuple(center)).float()
    u0, v0 = uv0[:, 0:1], uv0[:, 1:2]
    cy = torch.as_tensor(np.cos(yaw) / res, dtype=torch.float32)[:, None]
    sy = torch.as_tensor(np.sin(yaw) / res, dtype=torch.float32)[:, None]
    off = torch.zeros((B, 1), dtype=torch.long)
    q = torch.zeros(B, 3)
    lr = step / (rho * P.shape[0])
    h0 = grid.sample_uv(u0 + cy * P[:, 0] - sy * P[:, 1], v0 + sy * P[:, 0] + cy * P[:, 1], off, True)
    q[:, 0] = (h0 - P[:, 2]).amax(1)
    dq = torch.zeros(B)
    viol = torch.zeros(B)
    for _ in range(iters):
        roll, pitch = q[:, 1:2], q[:, 2:3]
        cr, sr, cp, sp = roll.cos(), roll.sin(), pitch.cos(), pitch.sin()
        u_ = sr * P[:, 1] + cr * P[:, 2]
        v_ = cr * P[:, 1] - sr * P[:, 2]
        xp = cp * P[:, 0] + sp * u_
        zp = cp * u_ - sp * P[:, 0]
        h = grid.sample_uv(u0 + cy * xp - sy * v_, v0 + sy * xp + cy * v_, off, True)
        c = h - q[:, 0:1] - zp
        viol = c.amax(1)
        r = w - rho * c.clamp_min(0.0)
        g = torch.stack([r.sum(1), (r * cp * v_).sum(1), (-r * xp).sum(1)], 1)
        dq = (g * lr).abs().amax(1)
        q = q - g * lr
    return q, dq, viol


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


def _slsqp_check(heights, res, center, robot, x, y, yaw, q, n: int) -> dict:
    """SLSQP on the exact eq. 5 objective with bilinear heights (``testing.physics_reference``),
    started at each of the first ``n`` poses ``q (B, 3) = (z, roll, pitch)``: how far it moves them
    (degrees, max of roll and pitch) and how much lower it brings the centre of mass (m)."""
    from terrainstudio.testing.physics_reference import posed_points, slsqp_rest

    w = robot.masses / robot.masses.sum()
    moved, lowered = [], []
    for k in range(n):
        qk = np.asarray(q[k], float)
        qr, e, _ = slsqp_rest(heights, res, center, robot.points, robot.masses, x[k], y[k], yaw[k], qk)
        moved.append(np.degrees(max(abs(qr[1] - qk[1]), abs(qr[2] - qk[2]))))
        lowered.append(float(w @ posed_points(robot.points, x[k], y[k], yaw[k], qk)[:, 2]) - e)
    moved, lowered = np.array(moved), np.array(lowered)
    return {"median": float(np.median(moved)), "p95": float(np.percentile(moved, 95)), "max": float(moved.max()),
            "over_half_deg": float((moved > 0.5).mean()), "com_mm_max": 1e3 * float(lowered.max())}


def bench_pose(B: int, repeats: int, spacing: float, terrain: str, n_ref: int) -> dict:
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
    n = min(n_ref, B)
    t_pol = _best(lambda: out.__setitem__("pol", solve_pose(heights[None], x[:n], y[:n], yaw[:n], robot, polish=True, threads=1, **kw)), 1)
    pol = out["pol"]
    # doc 000's steepest descent: its step tuned on the first n poses (the factor whose result SLSQP
    # has to move least), then timed on all B at that step
    iters = 300
    tune = {}
    def sd_error(f, it):
        q, dq, viol = _steepest_descent_penalty(heights, x[:n], y[:n], yaw[:n], robot, it, res=res, center=center, step=f)
        moved = np.degrees(np.abs(q[:, 1:].numpy() - np.stack([pol.roll, pol.pitch], -1)).max(1))
        conv = float(((dq < 1e-5) & (viol <= 1e-3)).float().mean())
        return (float(np.median(moved)) if bool(torch.isfinite(q).all()) else float("inf")), conv

    for f in (1.0, 10.0, 100.0, 1000.0, 3000.0, 10000.0):
        tune[f] = sd_error(f, iters)[0]
    f_best = min(tune, key=tune.get)
    long_err, long_conv = sd_error(f_best, 10 * iters)  # ten times the iterations, reference poses only
    t_sd = _best(lambda: out.__setitem__("sd", _steepest_descent_penalty(heights, x, y, yaw, robot, iters, res=res, center=center, step=f_best)), 1)
    q_sd, dq_sd, viol_sd = out["sd"]
    sd_conv = float(((dq_sd < 1e-5) & (viol_sd <= 1e-3)).float().mean())
    # accuracy against an independent reference: SLSQP on the exact eq. 5, started at each result
    ref_ours = _slsqp_check(heights, res, center, robot, x, y, yaw, np.stack([sol.z, sol.roll, sol.pitch], -1), n)
    ref_pol = _slsqp_check(heights, res, center, robot, x, y, yaw, np.stack([pol.z, pol.roll, pol.pitch], -1), n)
    ref_sd = _slsqp_check(heights, res, center, robot, x, y, yaw, q_sd.double().numpy(), n)
    return {
        "N": robot.n_points,
        "B": B,
        "poses_per_s": B / t,
        "cpu_poses_per_s": B / cpu,
        "torch_poses_per_s": B / t_torch,
        "threads": threads,
        "mt_poses_per_s": B / t_mt,
        "converged": float(sol.converged.mean()),
        "tipped": int(sol.tipped.sum()),
        "iterations": sol.iterations,
        "n_ref": n,
        "polish_poses_per_s": n / t_pol,
        "polish_converged": float(pol.converged.mean()),
        "sd_poses_per_s": B / t_sd,
        "sd_iters": iters,
        "sd_step": f_best,
        "sd_tuning": tune,
        "sd_converged": sd_conv,
        "sd_long_err": long_err,
        "sd_long_converged": long_conv,
        "ref_ours": ref_ours,
        "ref_polish": ref_pol,
        "ref_sd": ref_sd,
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
    print("  accuracy: SLSQP (scipy) on the exact eq. 5 objective with bilinear heights, started at each method's result,")
    print("  on the first poses: how far it moves them (|d roll|, |d pitch|) and how much lower it finds the centre of mass")
    for terrain, label in (("outdoor", "outdoor_flexible world window (0.05 m), poses along the drive path"), ("rough", "rough random map (0.1 m, sigma 5 cm)")):
        r = bench_pose(1024 if args.quick else 4096, 1 if args.quick else 3, 0.095, terrain, 64 if args.quick else 200)

        def acc(a):
            return (f"median {a['median']:.4f} deg, p95 {a['p95']:.3f}, max {a['max']:.2f}, {100 * a['over_half_deg']:.1f}% moved > 0.5 deg, "
                    f"centre of mass up to {a['com_mm_max']:.2f} mm lower")

        print(f"  {label}")
        print(
            f"    N={r['N']} B={r['B']}: {r['poses_per_s']:.0f} poses/s (CPU-time figure {r['cpu_poses_per_s']:.0f}; target >= 10000: "
            f"{'met' if r['poses_per_s'] >= 10000 else 'missed'}), converged {r['converged']:.3f}, tipped {r['tipped']}, slowest pose "
            f"{r['iterations']} iterations; {r['threads']} threads: {r['mt_poses_per_s']:.0f} poses/s"
        )
        print(f"    SLSQP from ours ({r['n_ref']} poses): {acc(r['ref_ours'])}")
        print(f"    polish=True: {r['polish_poses_per_s']:.0f} poses/s, converged {r['polish_converged']:.3f}; SLSQP from it: {acc(r['ref_polish'])}")
        tune = ", ".join(f"{f:g}: {m:.2f}" for f, m in r["sd_tuning"].items())
        print(
            f"    baselines: torch backend (same algorithm) {r['torch_poses_per_s']:.0f} poses/s -> {r['poses_per_s'] / r['torch_poses_per_s']:.1f}x; "
            f"steepest descent + exterior penalty (doc 000), {r['sd_iters']} iterations at the tuned step {r['sd_step']:g} / (rho N) "
            f"(median deg from the polished pose per step factor: {tune}): {r['sd_poses_per_s']:.0f} poses/s -> "
            f"{r['poses_per_s'] / r['sd_poses_per_s']:.0f}x; converged (last change < 1e-5, violation <= 1 mm) {r['sd_converged']:.3f}; "
            f"SLSQP from it: {acc(r['ref_sd'])}; with {10 * r['sd_iters']} iterations (reference poses): median {r['sd_long_err']:.2f} deg "
            f"from the polished pose, converged {r['sd_long_converged']:.3f}"
        )


if __name__ == "__main__":
    main()
