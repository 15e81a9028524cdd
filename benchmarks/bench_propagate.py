"""Benchmark: label propagation of a 10,000-frame run with 1,000 camera images (target < 30 s).

Writes (once, cached in ``benchmarks/out/``) a quadruped run of 10,000 frames at 10 Hz trotting
over a flat world of terrain stripes, with a 640 x 480 RGB-D camera image every 10th frame, then
times :func:`terrainstudio.labels.propagate.propagate` (footholds, projection into every image,
occlusion test against the depth images, ellipse masks written as PNGs, world label map) with
the transitions at the true class changes, and prints the time, the pixel accuracy, and the ratio
to a naive baseline: the per-foothold, per-image Python loop projection (doc 001 eq. 1 with a
4x4 inverse per image), timed on a subset of images and scaled to all of them.

Run: ``python benchmarks/bench_propagate.py [--frames 10000] [--images 1000] [--size 640x480]``
"""

from __future__ import annotations

import argparse
import shutil
import sys
import time
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

from terrainstudio.core.rotations import rpy_to_matrix  # noqa: E402
from terrainstudio.labels.propagate import (  # noqa: E402
    PropagationConfig,
    camera_from_world,
    circle_points,
    footholds_for_session,
    propagate,
    transitions_at_truth,
)
from terrainstudio.labels.transitions import frame_classes  # noqa: E402

STRIPE_LEN = 25.0  # m per terrain stripe
CLASS_IDS = np.array([4, 6, 9, 8, 5])  # asphalt, grass, sand, dirt, gravel (material ids)


def class_at(x):
    return CLASS_IDS[(np.floor(np.asarray(x) / STRIPE_LEN).astype(np.int64)) % len(CLASS_IDS)]


def camera_T():
    c, s = np.cos(0.4), np.sin(0.4)
    T = np.eye(4)
    T[:3, :3] = np.array([[c, 0, s], [0, 1, 0], [-s, 0, c]]) @ np.array([[0.0, 0, 1], [-1, 0, 0], [0, -1, 0]])
    T[:3, 3] = [0.3, 0.0, 0.5]
    return T


def make_run(out: Path, name: str, n_frames: int, n_images: int, w: int, h: int) -> Path:
    from terrainstudio.sessions.simulate.materials import MATERIAL_NAMES
    from terrainstudio.sessions.writer import SessionWriter

    path = out / name
    if (path / "manifest.json").is_file():
        return path
    print(f"writing the benchmark run {path} (once) ...", flush=True)
    N, dt, v = n_frames, 0.1, 0.6
    t = np.arange(N) * dt
    x = v * t
    y = 0.5 * np.sin(0.05 * t)
    yaw = np.arctan(0.5 * 0.05 * np.cos(0.05 * t) / v)
    pose = np.column_stack([x, y, np.full(N, 0.5), np.zeros(N), np.zeros(N), yaw])
    phase = (t % 1.0) >= 0.5
    contact = np.column_stack([~phase, phase, phase, ~phase])
    offs = np.array([[0.3, 0.2], [0.3, -0.2], [-0.3, 0.2], [-0.3, -0.2]])
    feet = np.zeros((N, 4, 3))
    idx = np.arange(N)
    for f in range(4):
        start = np.maximum.accumulate(np.where(contact[:, f] & ~np.r_[False, contact[:-1, f]], idx, 0))
        R = rpy_to_matrix(0, 0, yaw)
        nominal = pose[:, :2] + np.einsum("nij,j->ni", R[:, :2, :2], offs[f])
        feet[:, f, :2] = np.where(contact[:, f, None], nominal[start], nominal)
        feet[:, f, 2] = np.where(contact[:, f], 0.0, 0.08)
    fpx = 500.0 * w / 640
    K = np.array([[fpx, 0, (w - 1) / 2], [0, fpx, (h - 1) / 2], [0, 0, 1]])
    T_bc = camera_T()
    img_frames = np.linspace(0, N - 1, n_images).round().astype(int)
    jj, ii = np.meshgrid(np.arange(w, dtype=np.float32), np.arange(h, dtype=np.float32))
    rays0 = np.stack([jj, ii, np.ones_like(jj)], -1) @ np.linalg.inv(K).T.astype(np.float32)
    palette = {4: (70, 70, 75), 6: (70, 140, 55), 9: (215, 190, 130), 8: (110, 80, 55), 5: (150, 120, 100)}
    lut = np.zeros((16, 3), np.uint8)
    for k, c in palette.items():
        lut[k] = c
    with SessionWriter(out, name, robot="quadruped", description="label propagation benchmark run") as wr:
        wr.set_frames((t * 1e9).astype(np.int64), pose, foot_contact=contact, foot_names=["LF", "RF", "LH", "RH"],
                      foot_positions=feet)
        wr.set_frame_truth_class(class_at(x), MATERIAL_NAMES)
        wr.add_camera("front", K, w, h, T_bc)
        for k in img_frames:
            T_wb = np.eye(4)
            T_wb[:3, :3] = rpy_to_matrix(*pose[k, 3:])
            T_wb[:3, 3] = pose[k, :3]
            T_wc = (T_wb @ T_bc).astype(np.float32)
            d = rays0 @ T_wc[:3, :3].T
            o = T_wc[:3, 3]
            with np.errstate(divide="ignore", invalid="ignore"):
                tt = -o[2] / d[..., 2]
            hit = (d[..., 2] < 0) & (tt > 0) & (tt < 40)
            cls = np.where(hit, class_at(np.where(hit, o[0] + tt * d[..., 0], 0)), 0).astype(np.uint8)
            rgb = lut[cls]
            rgb[cls == 0] = (150, 190, 230)
            wr.add_image("front", int(k), rgb, depth=np.where(hit, tt, np.nan).astype(np.float32), truth_class=cls)
    return path


def naive_projection(reader, feet_pts, cfg, images):
    """Per image, per foothold, per point: 4x4 inverse, K, division, rules (the baseline)."""
    cam = reader.camera("front")
    frames = reader.camera_frames("front")
    K = np.asarray(cam.K)
    T_bc = np.asarray(cam.T_base_camera)
    n_vis = 0
    for m in images:
        x, y, z, r, p, yw = reader.poses[frames[m]]
        T_wb = np.eye(4)
        T_wb[:3, :3] = rpy_to_matrix(r, p, yw)
        T_wb[:3, 3] = [x, y, z]
        T_cw = np.linalg.inv(T_wb @ T_bc)
        for i in range(len(feet_pts)):
            ok = True
            for s in range(3):
                pc = T_cw @ np.append(feet_pts[i, s], 1.0)
                if pc[2] <= cfg.min_depth:
                    ok = False
                    break
                q = K @ pc[:3]
                u, v = q[0] / q[2], q[1] / q[2]
                if s == 0 and not (pc[2] <= cfg.max_depth and -0.5 <= u < cam.width - 0.5 and -0.5 <= v < cam.height - 0.5):
                    ok = False
                    break
            n_vis += ok
    return n_vis


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--frames", type=int, default=10_000)
    ap.add_argument("--images", type=int, default=1_000)
    ap.add_argument("--size", default="640x480")
    ap.add_argument("--baseline-images", type=int, default=10)
    ap.add_argument("--fresh", action="store_true", help="rewrite the cached run")
    a = ap.parse_args()
    w, h = (int(v) for v in a.size.split("x"))
    out = ROOT / "benchmarks" / "out"
    name = f"bench_propagate_{a.frames}_{a.images}_{w}x{h}"
    if a.fresh and (out / name).exists():
        shutil.rmtree(out / name)
    path = make_run(out, name, a.frames, a.images, w, h)

    from terrainstudio.sessions import SessionReader

    reader = SessionReader(path)
    tr = transitions_at_truth(reader)
    cfg = PropagationConfig()
    res_dir = out / f"{name}_labels"
    t0, c0 = time.perf_counter(), time.process_time()
    res = propagate(reader, tr, cfg, out_dir=res_dir, progress=True, compare_truth=False)
    t_prop, c_prop = time.perf_counter() - t0, time.process_time() - c0
    acc_res = propagate(reader, tr, PropagationConfig(write_masks=False), progress=False, compare_truth=True)

    feet = footholds_for_session(reader, frame_classes(tr, reader.n_frames), cfg)
    pts = circle_points(feet.center, feet.axis_x, feet.axis_y, cfg.radius)
    sub = np.linspace(0, len(reader.camera_frames("front")) - 1, a.baseline_images).round().astype(int)
    t0 = time.perf_counter()
    naive_projection(reader, pts, cfg, sub)
    t_naive = (time.perf_counter() - t0) * len(reader.camera_frames("front")) / len(sub)
    # vectorised projection alone (same work as the baseline)
    from terrainstudio.labels.propagate import project_points, visible

    frames = reader.camera_frames("front")
    cam = reader.camera("front")
    t0 = time.perf_counter()
    for s in range(0, len(frames), 32):
        T_cw = camera_from_world(np.asarray(reader.poses)[frames[s:s + 32]], cam.T_base_camera)
        uv, z = project_points(pts, T_cw, cam.K)
        visible(uv, z, cam.width, cam.height, cfg)
    t_vec = time.perf_counter() - t0

    n_img = len(res.images)
    print(f"run: {reader.n_frames} frames, {n_img} images {w}x{h}, {len(res.footholds)} footholds, {len(tr)} transitions")
    print(f"propagate (footholds + projection + depth occlusion + ellipse masks + PNG writes + map): {t_prop:.2f} s "
          f"wall (target < 30 s: {'OK' if t_prop < 30 else 'MISSED'}), {c_prop:.2f} s CPU (all threads; the wall "
          f"figure includes waiting for a shared CPU); {1000 * t_prop / max(n_img, 1):.1f} ms per image")
    print(f"pixel accuracy vs truth at true transitions: {acc_res.pixel_accuracy():.4f}; "
          f"labelled pixels per image: {100 * res.labelled_fraction() / (w * h):.2f} %")
    print(f"naive per-point loop projection (scaled from {len(sub)} images): {t_naive:.1f} s; "
          f"vectorised projection alone: {t_vec:.3f} s -> {t_naive / t_vec:.0f}x faster; "
          f"whole propagate vs naive projection alone: {t_naive / t_prop:.1f}x")


if __name__ == "__main__":
    main()
