"""Bag import throughput (messages/s, points/s) on a generated recording of realistic size.

The recording (written with the rosbags writer, ROS1 or MCAP): odometry 20 Hz, IMU 100 Hz, joint
states 20 Hz, a lidar at 10 Hz with ``--points`` points per scan, two cameras at 5 Hz, /tf_static.

Baselines measured in the same run:
* reading + deserialising every message with rosbags alone (what any importer must pay);
* a per-point ``struct.unpack`` PointCloud2 decoder (the naive way) against ours, on one scan.

Run: ``python benchmarks/bench_import.py [--seconds 30] [--points 16000] [--format ros1|mcap]``
"""

from __future__ import annotations

import argparse
import struct
import tempfile
import time
from pathlib import Path

import numpy as np

from terrainstudio.sessions.importers.bag import BagImportConfig, import_bag, open_bag
from terrainstudio.sessions.importers.rosmsg import pointcloud2_to_xyzi
from terrainstudio.sessions.importers.synthetic_bag import write_synthetic_bag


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

        t0 = time.perf_counter()
        out = import_bag(path, d / "out", BagImportConfig(name="bench"))
        t_imp = time.perf_counter() - t0
        from terrainstudio.sessions import SessionReader

        r = SessionReader(out)
        n_points = int(r.manifest["counts"]["lidar_points"])
        n_kf = len(r.keyframe_indices)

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
    print(f"baseline rosbags read + deserialise only: {t_read:.2f} s ({n_msgs / t_read:,.0f} messages/s) -> import costs {t_imp / t_read:.1f}x the bare read")
    print(f"PointCloud2 decode of {args.points} points: ours {t_ours * 1e3:.2f} ms, naive struct loop {t_naive * 1e3:.0f} ms -> {t_naive / t_ours:.0f}x faster")


if __name__ == "__main__":
    main()
