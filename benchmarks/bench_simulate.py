"""Benchmark: a 2-minute simulated run at 10 Hz (target: under 60 s here).

Prints the wall and CPU time of ``simulate`` per stage for a 120 s ``indoor_obstacles`` run at
10 Hz (1200 frames, lidar 541 beams x 40 lines/s, 1 Hz camera, keyframes every 1 s, features on),
its ratio to the 60 s target, and three stages against naive / previous implementations measured in
the same run (each timed on a sample and scaled to the whole run):

* true poses: batched solve vs one ``solve_pose`` call per frame;
* keyframes: world DEMs built once / grown in time order and cropped (now) vs the previous
  implementation, which rebuilt both robot-centric DEMs from every return of the run per keyframe;
* camera: batched ray casts (one ``cast_rays`` call per chunk of images, float32) vs the previous
  per-image renderer (one cast per image, float64 arrays).

    python benchmarks/bench_simulate.py [--world NAME] [--duration 120] [--rate 10]
"""

from __future__ import annotations

import argparse
import tempfile
import time

import numpy as np


# ----------------------------------------------------------------------------- previous keyframe stage
def _prev_to_robot_centric(points_world: np.ndarray, pose: np.ndarray) -> np.ndarray:
    dt = points_world.dtype
    c, s = dt.type(np.cos(pose[5])), dt.type(np.sin(pose[5]))
    dx = points_world[:, 0] - dt.type(pose[0])
    dy = points_world[:, 1] - dt.type(pose[1])
    out = np.empty_like(points_world[:, :3])
    np.multiply(dx, c, out=out[:, 0])
    out[:, 0] += s * dy
    np.multiply(dy, c, out=out[:, 1])
    out[:, 1] -= s * dx
    np.subtract(points_world[:, 2], dt.type(pose[2]), out=out[:, 2])
    return out


def previous_keyframe_maps(points_world, point_frame, pose, k, shape, res, statistic, values):
    """The previous keyframe maps (commit 79378f1): both DEMs rebuilt from all returns, per keyframe."""
    from terrainstudio.core.dem import bin_points, build_dem

    half = np.float32(0.5 * float(np.hypot(*shape)) * res + res)
    near = (np.abs(points_world[:, 0] - np.float32(pose[k, 0])) < half) & (np.abs(points_world[:, 1] - np.float32(pose[k, 1])) < half)
    if near.mean() < 0.8:
        idx = np.flatnonzero(near)
        points_world, point_frame, values = points_world[idx], point_frame[idx], values[idx]
    n_past = int(np.searchsorted(point_frame, k, side="right"))
    p_rc = _prev_to_robot_centric(points_world, pose[k])
    gt = build_dem(p_rc, res, shape, (0.0, 0.0), "base_link", statistic=statistic)
    sp = build_dem(p_rc[:n_past], res, shape, (0.0, 0.0), "base_link", statistic=statistic)
    H, W = shape
    flat = bin_points(p_rc[:n_past], res, shape)
    cnt = sp.layers["count"].reshape(-1).astype(np.float64)
    feats = np.empty((values.shape[1], H, W), np.float32)
    with np.errstate(invalid="ignore", divide="ignore"):
        for c in range(values.shape[1]):
            s = np.bincount(flat, weights=values[:n_past, c], minlength=H * W + 1)[: H * W]
            feats[c] = np.where(cnt > 0, s / cnt, np.nan).reshape(H, W)
    return sp, gt, feats


# ----------------------------------------------------------------------------- previous camera stage
def previous_render_camera(scene, cfg, T_world_camera, rng, light_dir=(0.4, 0.3, 0.85)):
    """The previous renderer (commit 79378f1): one ray cast per image, float64 arrays."""
    from terrainstudio.sessions.simulate.sensors import _DEPTH_DROP, camera_intrinsics, surface_color

    K = camera_intrinsics(cfg)
    h, w = cfg.height, cfg.width
    uu, vv = np.meshgrid(np.arange(w, dtype=np.float64), np.arange(h, dtype=np.float64))
    d_cam = np.stack([(uu - K[0, 2]) / K[0, 0], (vv - K[1, 2]) / K[1, 1], np.ones_like(uu)], -1).reshape(-1, 3)
    R, o = T_world_camera[:3, :3], T_world_camera[:3, 3]
    d_w = d_cam @ R.T
    hit = scene.cast(np.broadcast_to(o, d_w.shape), d_w)
    z = hit["t"]
    mat = hit["material"].astype(np.int64)
    rng_m = z * np.linalg.norm(d_cam, axis=1)
    valid = np.isfinite(z) & (rng_m >= cfg.min_range) & (rng_m <= cfg.max_range)
    n = len(z)
    zf = np.where(np.isfinite(z), z, 0.0)
    depth = zf + rng.normal(0.0, 1.0, n) * (0.0012 + 0.0019 * np.clip(zf - 0.4, 0, None) ** 2)
    valid &= rng.random(n) >= _DEPTH_DROP[mat]
    depth = np.where(valid, depth, np.nan).astype(np.float32)
    seen = np.isfinite(z)
    p = o + d_w * np.where(seen, z, 0.0)[:, None]
    albedo = surface_color(p, mat, hit["color"])
    normal = hit["normal"].astype(np.float64)
    L = np.asarray(light_dir, float) / np.linalg.norm(light_dir)
    shade = 0.35 + 0.65 * np.clip(np.abs(normal @ L), 0, 1)
    rgb = np.where(seen[:, None], albedo * shade[:, None], np.array([0.62, 0.75, 0.9]))
    rgb = rgb + rng.normal(0, 0.01, rgb.shape)
    rgb8 = (np.clip(rgb, 0, 1) * 255 + 0.5).astype(np.uint8).reshape(h, w, 3)
    return {"rgb": rgb8, "depth": depth.reshape(h, w), "material": np.where(seen, mat, 0).astype(np.uint8).reshape(h, w),
            "hold": hit["hold"].reshape(h, w)}


def _timed(fn):
    t, c = time.perf_counter(), time.process_time()
    fn()
    return time.perf_counter() - t, time.process_time() - c


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--world", default="indoor_obstacles")
    ap.add_argument("--duration", type=float, default=120.0)
    ap.add_argument("--rate", type=float, default=10.0)
    ap.add_argument("--baseline-frames", type=int, default=40)
    ap.add_argument("--baseline-keyframes", type=int, default=10)
    ap.add_argument("--baseline-images", type=int, default=12)
    args = ap.parse_args()

    from terrainstudio.core import rpy_to_matrix
    from terrainstudio.physics.warmup import warmup
    from terrainstudio.sessions import SessionReader

    # one-time cost of a process (numba import, cached kernels loaded), kept out of the stage timings
    print(f"physics kernels loaded in {warmup():.1f} s (once per process)")
    from terrainstudio.sessions.simulate.raycast import WorldScene
    from terrainstudio.sessions.simulate.run import SimConfig, simulate, true_poses
    from terrainstudio.sessions.simulate.sensors import CameraConfig

    with tempfile.TemporaryDirectory() as tmp:
        cfg = SimConfig(args.world, seed=0, duration_s=args.duration, rate_hz=args.rate)
        t0, c0 = time.perf_counter(), time.process_time()
        res = simulate(cfg, tmp)
        total, cpu = time.perf_counter() - t0, time.process_time() - c0
        size = sum(f.stat().st_size for f in res.path.rglob("*") if f.is_file())
        r = SessionReader(res.path)
        scans = [r.lidar_scan(int(k)) for k in r.lidar_frames]
        scan_frames = np.asarray(r.lidar_frames)
        n_images = sum(len(r.camera_frames(c)) for c in r.cameras)
        N = len(res.true_pose)
        print(f"simulate {args.world}: {args.duration:.0f} s at {args.rate:g} Hz = {N} frames, {len(res.keyframes)} keyframes, "
              f"{len(res.lidar_world)} lidar returns, {n_images} images, {size / 1e6:.1f} MB")
        for k, v in res.timings.items():
            print(f"  {k:10s} {v:7.2f} s wall  {res.cpu_timings.get(k, float('nan')):7.2f} s CPU")
        print(f"total {total:.1f} s wall, {cpu:.1f} s CPU (all threads)  (target 60 s: ratio {total / 60.0:.2f}; {'PASS' if total < 60 else 'FAIL'})")
        print("  (on a shared machine the wall time includes waiting for the CPU)")

    world, robot = res.world, res.robot
    p, rec, J = res.true_pose, res.recorded_pose, res.joints

    # naive baseline 1: one solver call per frame, on a sample of frames
    idx = np.linspace(0, N - 1, min(args.baseline_frames, N)).astype(int)
    w_, _ = _timed(lambda: [true_poses(world, robot, p[k:k + 1, 0], p[k:k + 1, 1], p[k:k + 1, 5], None if J is None else J[k:k + 1]) for k in idx])
    naive = w_ / len(idx) * N
    batched = res.timings["poses"]
    print(f"true poses: batched {batched:.2f} s vs per-frame loop {naive:.2f} s (estimated from {len(idx)} frames): "
          f"speed-up x{naive / max(batched, 1e-9):.1f}")

    # baseline 2: the previous keyframe stage (both DEMs rebuilt from every return, per keyframe)
    pf = np.concatenate([np.full(len(s), k) for k, s in zip(scan_frames, scans)])
    allpts = np.concatenate(scans)
    Rr = rpy_to_matrix(rec[:, 3], rec[:, 4], rec[:, 5])
    reg = (np.einsum("nij,nj->ni", Rr[pf], allpts[:, :3].astype(np.float64)) + rec[pf, :3]).astype(np.float32)
    values = np.concatenate([allpts[:, 3:4], res.lidar_world[:, 4:7]], -1).astype(np.float32)
    if world.ceiling_m is not None:
        below = reg[:, 2] <= rec[pf, 2].astype(np.float32) + np.float32(world.ceiling_m)
        reg, pf, values = reg[below], pf[below], values[below]
    kfs = res.keyframes[np.linspace(0, len(res.keyframes) - 1, min(args.baseline_keyframes, len(res.keyframes))).astype(int)]
    w_, c_ = _timed(lambda: [previous_keyframe_maps(reg, pf, rec, int(k), cfg.map_shape, cfg.map_resolution, cfg.statistic, values) for k in kfs])
    prev_w, prev_c = w_ / len(kfs) * len(res.keyframes), c_ / len(kfs) * len(res.keyframes)
    now_w, now_c = res.timings["keyframes"], res.cpu_timings["keyframes"]
    print(f"keyframes: {now_w:.2f} s wall / {now_c:.2f} s CPU vs previous (per-keyframe rebuild) {prev_w:.2f} s wall / {prev_c:.2f} s CPU "
          f"(estimated from {len(kfs)} keyframes): speed-up x{prev_w / max(now_w, 1e-9):.1f} wall, x{prev_c / max(now_c, 1e-9):.1f} CPU")

    # baseline 3: the previous camera stage (one ray cast per image, float64)
    if world.camera and n_images:
        scene = WorldScene(world)
        cam = CameraConfig(**world.camera)
        T0 = cam.T_base_camera()
        ks = np.linspace(0, N - 1, min(args.baseline_images, n_images)).astype(int)
        rng = np.random.default_rng(0)

        def prev_images():
            for k in ks:
                T_wb = np.eye(4)
                T_wb[:3, :3] = rpy_to_matrix(*p[k, 3:6])
                T_wb[:3, 3] = p[k, :3]
                previous_render_camera(scene, cam, T_wb @ T0, rng)

        w_, c_ = _timed(prev_images)
        prev_w, prev_c = w_ / len(ks) * n_images, c_ / len(ks) * n_images
        now_w, now_c = res.timings["camera"], res.cpu_timings["camera"]
        print(f"camera: {now_w:.2f} s wall / {now_c:.2f} s CPU vs previous (per-image casts) {prev_w:.2f} s wall / {prev_c:.2f} s CPU "
              f"(estimated from {len(ks)} images): speed-up x{prev_w / max(now_w, 1e-9):.1f} wall, x{prev_c / max(now_c, 1e-9):.1f} CPU")


if __name__ == "__main__":
    main()
