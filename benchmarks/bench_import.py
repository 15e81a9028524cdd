"""Bag import throughput (messages/s, points/s) on a generated recording of realistic size.

The recording (written with the rosbags writer, ROS1 or MCAP): odometry 20 Hz, IMU 100 Hz, joint
states 20 Hz, a lidar at 10 Hz with ``--points`` points per scan, two cameras at 5 Hz, /tf_static.

Baselines measured in the same run:
* reading + deserialising every message with rosbags alone (what any importer must pay);
* a per-point ``struct.unpack`` PointCloud2 decoder (the naive way) against ours, on one scan;
* the keyframe heightmaps of the previous implementation (every keyframe re-transforms and bins
  all points of the run twice: O(keyframes x points)) against the world-DEM path now used
  (O(points) binning + O(keyframes x cells) crops), on the imported scans.

The import's stage times (pass 1, pass 2 = clouds + images + writing, keyframe maps, validation and
rename) come from its progress callback.

Run: ``python benchmarks/bench_import.py [--seconds 30] [--points 16000] [--format ros1|mcap]``
"""

from __future__ import annotations

import argparse
import struct
import tempfile
import time
from pathlib import Path

import numpy as np

from terrainstudio.core.dem import build_dem
from terrainstudio.sessions.importers.bag import BagImportConfig, import_bag, open_bag
from terrainstudio.sessions.importers.geometry import transform_from_pose
from terrainstudio.sessions.importers.maps import MapConfig, ScanAccumulator, keyframe_maps
from terrainstudio.sessions.importers.rosmsg import pointcloud2_to_xyzi
from terrainstudio.testing.synthetic_bag import write_synthetic_bag


def naive_decode(msg) -> np.ndarray:
    data = bytes(msg.data)
    offs = {f.name: f.offset for f in msg.fields}
    out = []
    for i in range(msg.width * msg.height):
        base = i * msg.point_step
        x, y, z = (struct.unpack_from("<f", data, base + offs[n])[0] for n in ("x", "y", "z"))
        it = struct.unpack_from("<f", data, base + offs["intensity"])[0]
        out.append((x, y, z, it))
    return np.asarray(out, np.float32)


def previous_keyframe_maps(acc: ScanAccumulator, t_ns, poses, keyframes, cfg: MapConfig):
    """The keyframe maps as built before (commit 989d5c4): per keyframe, a box test over all points,
    the selection moved into the robot-centric frame and binned twice (sparse prefix, all)."""
    pts = acc.points
    radius = 0.5 * np.hypot(cfg.shape[0], cfg.shape[1]) * cfg.resolution + cfg.resolution
    for k in np.asarray(keyframes, np.int64):
        pose_rel = np.asarray(poses[k], np.float64).copy()
        pose_rel[:3] -= acc.origin
        dx = pts[:, 0] - np.float32(pose_rel[0])
        dy = pts[:, 1] - np.float32(pose_rel[1])
        r = np.float32(radius)
        idx = np.flatnonzero((np.abs(dx) <= r) & (np.abs(dy) <= r))
        dx, dy = dx[idx], dy[idx]
        c, s = np.float32(np.cos(pose_rel[5])), np.float32(np.sin(pose_rel[5]))
        local = np.empty((len(idx), 3), np.float32)
        local[:, 0] = c * dx + s * dy
        local[:, 1] = c * dy - s * dx
        local[:, 2] = pts[idx, 2] - np.float32(pose_rel[2])
        n_sparse = acc.count_until(int(t_ns[k]))
        kw = dict(resolution=cfg.resolution, shape=cfg.shape, frame="base_link", ceiling=cfg.ceiling, statistic=cfg.statistic)
        gt = build_dem(local, **kw)
        sparse = build_dem(local[: int(np.searchsorted(idx, n_sparse))], **kw)
        yield int(k), sparse, gt


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--seconds", type=float, default=30.0)
    ap.add_argument("--points", type=int, default=16000)
    ap.add_argument("--format", default="ros1", choices=["ros1", "mcap"])
    args = ap.parse_args()
    with tempfile.TemporaryDirectory() as d:
        d = Path(d)
        path = d / ("run.bag" if args.format == "ros1" else "run")
        t0 = time.perf_counter()
        write_synthetic_bag(path, args.format, duration_s=args.seconds, odom_hz=20, imu_hz=100, cloud_hz=10, image_hz=5, cloud_points=args.points, image_size=(240, 320))
        t_gen = time.perf_counter() - t0
        size = sum(f.stat().st_size for f in ([path] if path.is_file() else path.iterdir()))

        # baseline: read + deserialise everything with rosbags
        reader = open_bag(path)
        t0 = time.perf_counter()
        n_msgs = 0
        cloud_msg = None
        for conn, _, raw in reader.messages():
            msg = reader.deserialize(raw, conn.msgtype)
            n_msgs += 1
            if cloud_msg is None and conn.msgtype.endswith("PointCloud2"):
                cloud_msg = msg
        t_read = time.perf_counter() - t0
        reader.close()

        stages: dict[str, float] = {}

        def progress(stage, done, total):
            stages.setdefault(stage, time.perf_counter())

        t0 = time.perf_counter()
        out = import_bag(path, d / "out", BagImportConfig(name="bench"), progress=progress)
        t_end = time.perf_counter()
        t_imp = t_end - t0
        from terrainstudio.sessions import SessionReader

        r = SessionReader(out)
        n_points = int(r.manifest["counts"]["lidar_points"])
        n_kf = len(r.keyframe_indices)
        # a stage runs from its first progress call to the next stage's first call; the last one
        # also holds the manifest, validation and rename
        marks = [("open", t0)] + sorted(stages.items(), key=lambda kv: kv[1])
        spans = [(nm, (marks[i + 1][1] if i + 1 < len(marks) else t_end) - ts) for i, (nm, ts) in enumerate(marks)]

        # keyframe maps alone: previous implementation vs now, on the imported scans
        cfg = MapConfig().check()
        T = transform_from_pose(r.poses)
        acc = ScanAccumulator(r.poses[0, :3])
        for k in r.lidar_frames:
            p = r.lidar_scan(int(k))[:, :3].astype(np.float64) @ T[k, :3, :3].T + T[k, :3, 3]
            acc.add(int(r.timestamps[k]), p, robot_z=float(r.poses[k, 2]))
        kfs = r.keyframe_indices
        t0 = time.perf_counter()
        n_new = sum(1 for _ in keyframe_maps(acc, r.timestamps, r.poses, kfs, cfg))
        t_kf_new = time.perf_counter() - t0
        t0 = time.perf_counter()
        n_old = sum(1 for _ in previous_keyframe_maps(acc, r.timestamps, r.poses, kfs, cfg))
        t_kf_old = time.perf_counter() - t0
        assert n_new == n_old == n_kf

        t0 = time.perf_counter()
        for _ in range(5):
            ours = pointcloud2_to_xyzi(cloud_msg, "bench")
        t_ours = (time.perf_counter() - t0) / 5
        t0 = time.perf_counter()
        ref = naive_decode(cloud_msg)
        t_naive = time.perf_counter() - t0
        assert np.allclose(ours, ref, equal_nan=True)

    print(f"recording: {args.format}, {args.seconds:.0f} s, {n_msgs} messages, {size / 1e6:.0f} MB, {n_points:,} lidar points (generated in {t_gen:.1f} s)")
    print(f"import_bag: {t_imp:.2f} s -> {n_msgs / t_imp:,.0f} messages/s, {n_points / t_imp:,.0f} points/s ({n_kf} keyframes of 256x256 sparse + ground truth, PNG images written)")
    print("  stages: " + ", ".join(f"{nm} {sec:.2f} s" for nm, sec in spans))
    print(f"baseline rosbags read + deserialise only: {t_read:.2f} s ({n_msgs / t_read:,.0f} messages/s) -> import costs {t_imp / t_read:.1f}x the bare read")
    print(f"keyframe maps ({n_kf} keyframes, {n_points:,} points): world DEM + crops {t_kf_new:.2f} s, previous per-keyframe binning {t_kf_old:.2f} s -> {t_kf_old / t_kf_new:.1f}x faster")
    print(f"PointCloud2 decode of {args.points} points: ours {t_ours * 1e3:.2f} ms, naive struct loop {t_naive * 1e3:.0f} ms -> {t_naive / t_ours:.0f}x faster")


if __name__ == "__main__":
    main()
