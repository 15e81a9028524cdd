"""Benchmark: log a 10,000-frame run with 1,000 keyframe maps to rerun (target: < 15 s, < 300 MB).

The run (written once with the real SessionWriter, cached under ``$TMPDIR``): 10,000 frames at
10 Hz, a keyframe every 10 frames (1,000 keyframes of 256 x 256 cells: sparse input, ground truth,
truth support, truth class), one 320 x 240 camera every 10 frames (1,000 JPEG images + 16-bit
depth + truth masks), flipper angles, power, velocity, cached predictions for every other frame
and keyframe (so ``--with-derived`` adds predicted support, its error and the pose errors).

Baseline (same run, first 1,000 frames, 100 keyframes): a naive logger that calls ``rr.log`` once
per frame and entity and logs each map as a raw float32 ``DepthImage`` and each camera frame as a
raw ``Image`` / ``DepthImage``. Its time and size per frame are compared with ours on the same
frames.

    python benchmarks/bench_rerun.py [--frames 10000] [--keep]
"""

from __future__ import annotations

import argparse
import os
import shutil
import tempfile
import time
from pathlib import Path
from types import SimpleNamespace

import numpy as np


def build_session(root: Path, n_frames: int) -> Path:
    from terrainstudio.sessions.reader import SessionReader
    from terrainstudio.testing.rerun_testdata import write_rerun_test_session

    name = f"bench_{n_frames}"
    path = root / name
    if path.is_dir() and (path / "manifest.json").is_file():
        try:
            r = SessionReader(path, validate=False)
            if r.n_frames == n_frames and (path / "derived" / "infer").is_dir():
                return path
        except Exception:
            pass
        shutil.rmtree(path)
    t0 = time.perf_counter()
    write_rerun_test_session(root, name, n_frames=n_frames, keyframe_every=10, image_every=10, map_shape=(256, 256),
                             image_size=(320, 240), rgb_format="jpg")
    from terrainstudio.infer.cache import ResultCache

    reader = SessionReader(path)
    cache = ResultCache(reader)
    idx = np.arange(0, n_frames, 2)
    P = np.asarray(reader.poses)
    cache.store_poses(SimpleNamespace(name="bench-pose", version="1"), {}, idx,
                      {"roll": P[idx, 3] + 0.01, "pitch": P[idx, 4], "z": np.zeros(len(idx)), "z_world": P[idx, 2] + 0.02,
                       "max_violation": np.zeros(len(idx))})
    K = len(reader.keyframe_indices)
    kf = np.arange(0, K, 2)
    from terrainstudio.sessions import format as F

    gt = np.load(path / F.KEYFRAME_ARRAYS["ground_truth"].path, mmap_mode="r")
    maps = (gt[kf] + 0.05).astype(np.float32)
    cache.store_maps(SimpleNamespace(name="bench-map", version="1"), {}, kf, maps)
    print(f"wrote the benchmark session {path} ({n_frames} frames, {K} keyframes) in {time.perf_counter() - t0:.1f} s")
    return path


def naive_log(reader, out: Path, a: int, b: int) -> float:
    """Row-by-row logging with raw images: the baseline."""
    import rerun as rr

    from terrainstudio.core.rotations import rpy_to_quat_xyzw

    t0 = time.perf_counter()
    rec = rr.RecordingStream("terrainstudio-naive", recording_id="naive")
    rec.save(str(out))
    poses = np.asarray(reader.poses)
    t_ns = np.asarray(reader.timestamps)
    power = np.asarray(reader.power)
    kff = np.asarray(reader.keyframe_indices)
    kf_at = {int(f): i for i, f in enumerate(kff)}
    cf = np.asarray(reader.camera_frames("front"))
    m_at = {int(f): i for i, f in enumerate(cf)}
    for k in range(a, b):
        rec.set_time("frame", sequence=k)
        rec.set_time("time", timestamp=np.datetime64(int(t_ns[k]), "ns"))
        p = poses[k]
        rec.log("world/robot", rr.Transform3D(translation=p[:3], quaternion=rpy_to_quat_xyzw(*p[3:])))
        for j, nm in enumerate(("x", "y", "z", "roll", "pitch", "yaw")):
            rec.log(f"plots/{nm}", rr.Scalars(p[j]))
        rec.log("plots/power", rr.Scalars(power[k]))
        if k in kf_at:
            kf = kf_at[k]
            rec.log("maps/sparse", rr.DepthImage(reader.input_heightmap(kf).elevation))
            rec.log("maps/ground_truth", rr.DepthImage(reader.ground_truth_heightmap(kf).elevation))
            rec.log("maps/truth_support", rr.DepthImage(reader.truth_support_heightmap(kf).elevation))
        if k in m_at:
            m = m_at[k]
            rec.log("camera/rgb", rr.Image(reader.image("front", m)))
            rec.log("camera/depth", rr.DepthImage(reader.depth("front", m), meter=1.0))
    rec.flush()
    rec.disconnect()
    return time.perf_counter() - t0


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--frames", type=int, default=10_000)
    ap.add_argument("--keep", action="store_true", help="keep the written .rrd files")
    ap.add_argument("--cache", type=Path, default=Path(tempfile.gettempdir()) / "terrainstudio_bench_rerun")
    args = ap.parse_args()

    from terrainstudio.sessions.reader import SessionReader
    from terrainstudio.viz.rerun_log import RerunLogConfig, log_session

    args.cache.mkdir(parents=True, exist_ok=True)
    path = build_session(args.cache, args.frames)
    reader = SessionReader(path)
    out_dir = Path(tempfile.mkdtemp(prefix="bench_rerun_"))
    try:
        # warm the page cache (the run's files are read once before timing, as a viewer would have them)
        for f in path.rglob("*.npy"):
            with open(f, "rb") as fh:
                while fh.read(1 << 24):
                    pass

        res = {}
        for label, derived in (("recording", False), ("recording --with-derived", True)):
            s = log_session(reader, out_dir / f"{label.replace(' ', '_')}.rrd", RerunLogConfig(with_derived=derived))
            res[label] = s
            print(f"{label:26s}: {s.n_frames} frames, {s.n_keyframes} keyframes ({s.n_map_images} map pictures, {s.n_meshes} meshes), "
                  f"{sum(s.images.values())} images + {sum(s.depth_images.values())} depth: {s.seconds:6.2f} s wall, "
                  f"{s.cpu_seconds:6.2f} s CPU (all threads), {s.bytes / 1e6:6.1f} MB ({s.n_frames / s.seconds:,.0f} frames/s)  "
                  f"target < 15 s, < 300 MB: {'PASS' if s.seconds < 15 and s.bytes < 300e6 else 'FAIL'}")
            print(f"{'':26s}  stages (wall s): {s.stage_seconds}")

        load = os.getloadavg()[0] if hasattr(os, "getloadavg") else float("nan")
        print(f"machine: {os.cpu_count()} CPUs, load average {load:.1f} (wall times stretch when other processes share the CPUs)")

        # baseline vs ours on the same first 1,000 frames
        n = min(1000, args.frames)
        c0 = time.process_time()
        t_naive = naive_log(reader, out_dir / "naive.rrd", 0, n)
        c_naive = time.process_time() - c0
        size_naive = (out_dir / "naive.rrd").stat().st_size
        ours = log_session(reader, out_dir / "ours_1k.rrd", RerunLogConfig(frames=(0, n), map_layers=("sparse", "ground_truth", "truth_support")))
        print(f"baseline (rr.log per row, raw images), frames 0:{n}: {t_naive:6.2f} s wall, {c_naive:6.2f} s CPU, {size_naive / 1e6:6.1f} MB")
        print(f"ours (send_columns, JPEG/PNG),         frames 0:{n}: {ours.seconds:6.2f} s wall, {ours.cpu_seconds:6.2f} s CPU, {ours.bytes / 1e6:6.1f} MB")
        print(f"ratio baseline / ours: wall x{t_naive / ours.seconds:.1f}, CPU x{c_naive / ours.cpu_seconds:.1f}, size x{size_naive / ours.bytes:.1f}")
    finally:
        if args.keep:
            print(f"recordings kept in {out_dir}")
        else:
            shutil.rmtree(out_dir, ignore_errors=True)


if __name__ == "__main__":
    main()
