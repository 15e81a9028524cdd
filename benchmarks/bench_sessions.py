"""Session reader benchmarks: open time and resident memory of a 20,000-frame run, random frame access.

    python benchmarks/bench_sessions.py [--frames 20000] [--dir /tmp/ts_bench] [--keep]

Targets (issue 3): open < 1 s and < 200 MB resident; frame k's data < 20 ms (images decoded on
demand). Each figure is printed with its ratio to a baseline measured in the same run:

* open: the lazy ``SessionReader`` (validating) against an eager reader that ``np.load``s every
  array of the session into memory (what opening costs without memory mapping);
* per-frame values: ``SessionReader.frame(k)`` against indexing the same arrays already in RAM;
* a frame's full data (frame values + sparse input + ground truth heightmaps + lidar scan + the
  latest RGB and depth image decoded) against the eager reader doing the same from RAM + decode.

Every measurement of memory runs in a fresh Python process so the figures are not polluted.
"""

from __future__ import annotations

import argparse
import json
import shutil
import subprocess
import sys
import time
from pathlib import Path

REPO = Path(__file__).resolve().parents[1]

CHILD = r"""
import json, sys, time, os
import numpy as np, psutil
proc = psutil.Process()
rss0 = proc.memory_info().rss
t0 = time.perf_counter()
mode, path = sys.argv[1], sys.argv[2]
out = {}
if mode == "lazy":
    from terrainstudio.sessions import SessionReader
    out["import_s"] = time.perf_counter() - t0
    out["rss_import_mb"] = proc.memory_info().rss / 2**20
    t = time.perf_counter()
    s = SessionReader(path)  # validate=True: the same checks as `terrainstudio validate`
    out["open_s"] = time.perf_counter() - t
    out["rss_open_mb"] = proc.memory_info().rss / 2**20
    t = time.perf_counter()
    s2 = SessionReader(path, validate=False)
    out["open_novalidate_s"] = time.perf_counter() - t
    N = s.n_frames
    rng = np.random.default_rng(0)
    ks = rng.integers(0, N, 2000)
    s.frame(0)
    t = time.perf_counter()
    for k in ks:
        s.frame(int(k))
    out["frame_ms"] = (time.perf_counter() - t) / len(ks) * 1e3
    import terrainstudio.core.heightmap  # torch import, measured apart
    out["rss_before_full_mb"] = proc.memory_info().rss / 2**20
    cam = s.cameras[0] if s.cameras else None
    s.image(cam, 0); s.depth(cam, 0); s.input_heightmap(0)  # warm-up: first-use imports (cv2)
    times = []
    for k in ks[:300]:
        t = time.perf_counter()
        f = s.frame(int(k))
        if f.keyframe >= 0:
            s.input_heightmap(f.keyframe); s.ground_truth_heightmap(f.keyframe)
        s.lidar_scan(int(k))
        if cam and f.images[cam] is not None:
            s.image(cam, f.images[cam]); s.depth(cam, f.images[cam])
        times.append(time.perf_counter() - t)
    times = np.array(times) * 1e3
    out["full_ms_mean"] = float(times.mean()); out["full_ms_median"] = float(np.median(times)); out["full_ms_p99"] = float(np.percentile(times, 99)); out["full_ms_max"] = float(times.max())
    out["rss_after_full_mb"] = proc.memory_info().rss / 2**20
elif mode == "eager":
    import cv2
    from terrainstudio.core.heightmap import Heightmap
    out["import_s"] = time.perf_counter() - t0
    out["rss_import_mb"] = proc.memory_info().rss / 2**20
    t = time.perf_counter()
    m = json.load(open(os.path.join(path, "manifest.json")))
    arrays = {rel: np.load(os.path.join(path, rel)) for rel in m["files"]}
    out["open_s"] = time.perf_counter() - t
    out["rss_open_mb"] = proc.memory_info().rss / 2**20
    N = m["counts"]["frames"]
    keys = [r for r in arrays if r.startswith("frames/")]
    rng = np.random.default_rng(0)
    ks = rng.integers(0, N, 2000)
    t = time.perf_counter()
    for k in ks:
        {r: np.array(arrays[r][k]) for r in keys}
    out["frame_ms"] = (time.perf_counter() - t) / len(ks) * 1e3
    kf = arrays["keyframes/frame_index.npy"]; off = arrays["lidar/offsets.npy"]; lf = arrays["lidar/frame_index.npy"]
    cams = list(m["sensors"]["cameras"]); cam = cams[0] if cams else None
    cf = arrays[f"cameras/{cam}/frame_index.npy"] if cam else None
    g = m["keyframes"]
    cv2.imread(os.path.join(path, f"cameras/{cam}/rgb/000000.png"))
    times = []
    for k in ks[:300]:
        t = time.perf_counter()
        {r: np.array(arrays[r][k]) for r in keys}
        i = int(np.searchsorted(kf, k, side="right")) - 1
        if i >= 0:
            Heightmap({"elevation": arrays["keyframes/sparse.npy"][i].copy()}, g["resolution"], g["center"], g["frame"])
            Heightmap({"elevation": arrays["keyframes/ground_truth.npy"][i].copy()}, g["resolution"], g["center"], g["frame"])
        s_ = int(np.searchsorted(lf, k))
        if s_ < len(lf) and lf[s_] == k:
            arrays["lidar/points.npy"][off[s_]:off[s_ + 1]].copy()
        if cam is not None:
            j = int(np.searchsorted(cf, k, side="right")) - 1
            if j >= 0:
                cv2.imread(os.path.join(path, f"cameras/{cam}/rgb/{j:06d}.png"), cv2.IMREAD_COLOR)
                cv2.imread(os.path.join(path, f"cameras/{cam}/depth/{j:06d}.png"), cv2.IMREAD_UNCHANGED)
        times.append(time.perf_counter() - t)
    times = np.array(times) * 1e3
    out["full_ms_mean"] = float(times.mean()); out["full_ms_median"] = float(np.median(times)); out["full_ms_p99"] = float(np.percentile(times, 99))
print(json.dumps(out))
"""


def run_child(mode: str, path: Path) -> dict:
    r = subprocess.run([sys.executable, "-c", CHILD, mode, str(path)], capture_output=True, text=True, cwd=REPO, timeout=1200)
    if r.returncode != 0:
        raise RuntimeError(r.stderr)
    return json.loads(r.stdout.strip().splitlines()[-1])


def du_mb(path: Path) -> float:
    return sum(p.stat().st_size for p in path.rglob("*") if p.is_file()) / 2**20


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--frames", type=int, default=20000)
    ap.add_argument("--keyframes", type=int, default=100)
    ap.add_argument("--images", type=int, default=200)
    ap.add_argument("--dir", type=Path, default=Path("/tmp/ts_bench"))
    ap.add_argument("--keep", action="store_true", help="keep the generated session (reused by the next run)")
    args = ap.parse_args()

    sys.path.insert(0, str(REPO))
    from terrainstudio.testing.synthetic import make_synthetic_session

    name = f"bench_{args.frames}f_{args.keyframes}k_{args.images}i"
    path = args.dir / name
    if not (path / "manifest.json").is_file():
        t = time.perf_counter()
        make_synthetic_session(args.dir, name, n_frames=args.frames, n_keyframes=args.keyframes, n_images=args.images, lidar_points=128, overwrite=True)
        print(f"generated {path} in {time.perf_counter() - t:.1f} s")
    print(f"session: {args.frames} frames, {args.keyframes} keyframes of 256 x 256, {args.frames} lidar scans x 128 points, {args.images} RGB-D images 160 x 120, {du_mb(path):.0f} MB on disk")

    lazy = run_child("lazy", path)
    eager = run_child("eager", path)
    open_mb = lazy["rss_open_mb"] - lazy["rss_import_mb"]
    eager_mb = eager["rss_open_mb"] - eager["rss_import_mb"]
    print()
    print(f"import terrainstudio.sessions: {lazy['import_s'] * 1e3:.0f} ms, process RSS {lazy['rss_import_mb']:.0f} MB")
    print(f"open (SessionReader, validate=True): {lazy['open_s'] * 1e3:.1f} ms   [target < 1000 ms]   eager np.load baseline {eager['open_s'] * 1e3:.1f} ms   ratio (validating lazy open / eager load without any check) = {lazy['open_s'] / eager['open_s']:.2f}")
    print(f"open (validate=False): {lazy['open_novalidate_s'] * 1e3:.2f} ms   ratio to the eager baseline = {lazy['open_novalidate_s'] / eager['open_s']:.4f}")
    print(f"resident memory after open: process {lazy['rss_open_mb']:.0f} MB total (Python + numpy + the reader), +{open_mb:.1f} MB for the open   [target < 200 MB]   eager baseline +{eager_mb:.0f} MB   ratio = {open_mb / max(eager_mb, 1e-9):.3f}")
    print(f"random frame(k), 2000 draws: {lazy['frame_ms']:.3f} ms per frame   in-RAM dict baseline {eager['frame_ms']:.3f} ms   ratio = {lazy['frame_ms'] / eager['frame_ms']:.2f}")
    print(
        f"frame k's full data (values + 2 heightmaps + lidar scan + RGB and depth decoded), 300 random k: median {lazy['full_ms_median']:.2f} ms, mean {lazy['full_ms_mean']:.2f} ms, "
        f"p99 {lazy['full_ms_p99']:.2f} ms, max {lazy['full_ms_max']:.2f} ms   [target < 20 ms]   eager in-RAM baseline median {eager['full_ms_median']:.2f} ms, mean {eager['full_ms_mean']:.2f} ms   ratio of means = {lazy['full_ms_mean'] / eager['full_ms_mean']:.2f}"
    )
    print(f"resident memory after the 300 full frames (includes torch, imported by Heightmap: {lazy['rss_before_full_mb']:.0f} MB before): {lazy['rss_after_full_mb']:.0f} MB")
    import os

    print(f"machine: {os.cpu_count()} CPUs, load average {os.getloadavg()[0]:.1f} (timings on a loaded machine scatter: compare medians)")
    ok = lazy["open_s"] < 1.0 and lazy["rss_open_mb"] < 200 and lazy["full_ms_mean"] < 20
    print("targets met" if ok else "TARGETS MISSED")
    if not args.keep:
        shutil.rmtree(path, ignore_errors=True)


if __name__ == "__main__":
    main()
