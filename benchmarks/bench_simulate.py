"""Benchmark: a 2-minute simulated run at 10 Hz (target: under 60 s here).

Prints the wall time of ``simulate`` per stage for a 120 s ``indoor_obstacles`` run at 10 Hz
(1200 frames, lidar 541 beams x 40 lines/s, 1 Hz camera, keyframes every 1 s), its ratio to the
60 s target, and the ratio of the batched true-pose stage to a naive baseline measured in the same
run: one ``solve_pose`` call per frame (timed on a sample of frames and scaled to all frames).

    python benchmarks/bench_simulate.py [--world NAME] [--duration 120] [--rate 10]
"""

from __future__ import annotations

import argparse
import tempfile
import time

import numpy as np


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--world", default="indoor_obstacles")
    ap.add_argument("--duration", type=float, default=120.0)
    ap.add_argument("--rate", type=float, default=10.0)
    ap.add_argument("--baseline-frames", type=int, default=40)
    args = ap.parse_args()

    from terrainstudio.physics import solve_pose
    from terrainstudio.sessions.simulate.run import SimConfig, simulate, true_poses

    with tempfile.TemporaryDirectory() as tmp:
        t0, c0 = time.perf_counter(), time.process_time()
        res = simulate(SimConfig(args.world, seed=0, duration_s=args.duration, rate_hz=args.rate), tmp)
        total, cpu = time.perf_counter() - t0, time.process_time() - c0
        size = sum(f.stat().st_size for f in res.path.rglob("*") if f.is_file())
    N = len(res.true_pose)
    print(f"simulate {args.world}: {args.duration:.0f} s at {args.rate:g} Hz = {N} frames, {len(res.keyframes)} keyframes, "
          f"{len(res.lidar_world)} lidar returns, {size / 1e6:.1f} MB")
    for k, v in res.timings.items():
        print(f"  {k:10s} {v:7.2f} s wall  {res.cpu_timings.get(k, float('nan')):7.2f} s CPU")
    print(f"total {total:.1f} s wall, {cpu:.1f} s CPU (all threads)  (target 60 s: ratio {total / 60.0:.2f}; {'PASS' if total < 60 else 'FAIL'})")
    print("  (on a shared machine the wall time includes waiting for the CPU; CPU time / cores is the unloaded estimate)")

    # naive baseline: one solver call per frame, on a sample of frames
    world, robot = res.world, res.robot
    idx = np.linspace(0, N - 1, min(args.baseline_frames, N)).astype(int)
    p = res.true_pose
    J = res.joints
    t1 = time.perf_counter()
    for k in idx:  # the naive loop this benchmark compares against
        true_poses(world, robot, p[k:k + 1, 0], p[k:k + 1, 1], p[k:k + 1, 5], None if J is None else J[k:k + 1])
    naive = (time.perf_counter() - t1) / len(idx) * N
    batched = res.timings["poses"]
    print(f"true poses: batched {batched:.2f} s vs per-frame loop {naive:.2f} s (estimated from {len(idx)} frames): "
          f"speed-up x{naive / max(batched, 1e-9):.1f}")
    del solve_pose


if __name__ == "__main__":
    main()
