"""Viewer benchmark: frame change -> the tab's viser scene updated (server side), 256 x 256 maps.

Prints, for a synthetic session with doc 000's 256 x 256 x 0.1 m keyframe maps:

* per-frame update time (median / p95) of :meth:`TabScene.apply` for frame steps inside a keyframe,
  for keyframe changes with a cold mesh cache, and for keyframe changes after the idle prefetch;
* the baseline measured in the same run: a naive update that rebuilds and re-sends every map mesh
  on every frame (no cache, no node reuse), and the ratio;
* 10 Hz playback: a producer requests frame k at t = k / 10 s, a latest-wins worker applies what is
  newest (as the server's tab worker does, idle prefetch included); the worst lag (frames) and the
  number of frames skipped.

The session's terrain labels are propagated first (two transitions), so every update also carries
the label overlay (labelled cells draped on the keyframe's terrain, footholds); ``--no-labels``
measures without it, and the label overlay's own rebuild time on keyframe changes is printed.

Run: ``python benchmarks/bench_viewer.py [--frames 120] [--no-labels]``. The solver robot is off
here (it is idle work off the frame path; its cost is the physics solver's).
"""

from __future__ import annotations

import argparse
import tempfile
import threading
import time

import numpy as np


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--frames", type=int, default=120)
    ap.add_argument("--keyframe-every", type=int, default=10)
    ap.add_argument("--no-labels", action="store_true", help="no propagated labels (no label overlay)")
    args = ap.parse_args()

    import viser

    from terrainstudio.workspace import SessionCatalogue
    from terrainstudio.testing.synthetic import make_synthetic_session
    from terrainstudio.viz.scene import MeshCache, TabScene, ViewState

    tmp = tempfile.mkdtemp()
    n_kf = max(1, args.frames // args.keyframe_every)
    make_synthetic_session(tmp, "bench", n_frames=args.frames, n_keyframes=n_kf, grid_shape=(256, 256),
                           n_images=6, image_size=(320, 240), lidar_points=2000)
    sc = SessionCatalogue(tmp)
    reader = sc.get("bench")
    robot = reader.robot()
    srv = viser.ViserServer(host="127.0.0.1", port=0, verbose=False)
    kfi = np.asarray(reader.keyframe_indices)
    vocab = [{"id": 3, "color": "#2ca02c"}, {"id": 5, "color": "#e6c229"}]
    n_label_cells = 0
    if not args.no_labels:
        from terrainstudio.labels.propagate import propagate
        from terrainstudio.labels.store import Transition

        ts = np.asarray(reader.timestamps)
        half = args.frames // 2
        res = propagate(reader, [Transition(0, int(ts[0]), 3), Transition(half, int(ts[half]), 5)],
                        out_dir=reader.path / "derived" / "labels", progress=False)
        n_label_cells = int((res.label_map.layers["label"] > 0).sum())
        n_feet = len(res.footholds)

    _apply = TabScene.apply

    def apply_with_labels(self, *a, **kw):
        kw.setdefault("label_classes", vocab)
        return _apply(self, *a, **kw)

    TabScene.apply = apply_with_labels  # every update below carries the label overlay (when propagated)

    def state(k):
        st = ViewState(session_id="bench", frame=int(k), show_solver=False)
        st.style("input")
        st.style("ground_truth")
        return st

    # warm-up (imports, first GLB export)
    scene = TabScene(srv.scene, MeshCache())
    scene.apply(state(0), reader, robot, predictions=True)

    inner, kf_cold, kf_warm = [], [], []
    scene = TabScene(srv.scene, MeshCache())
    scene.apply(state(0), reader, robot, predictions=True)
    for k in range(1, args.frames):
        st = state(k)
        t0 = time.perf_counter()
        scene.apply(st, reader, robot, predictions=True)
        dt = (time.perf_counter() - t0) * 1e3
        (kf_cold if k in kfi else inner).append(dt)
    # keyframe changes after the idle prefetch of the next keyframe's meshes
    scene = TabScene(srv.scene, MeshCache())
    scene.apply(state(0), reader, robot, predictions=True)
    for k in kfi[1:]:
        scene.apply(state(k - 1), reader, robot, predictions=True)
        scene.prefetch(state(k - 1), reader, predictions=True)
        t0 = time.perf_counter()
        scene.apply(state(k), reader, robot, predictions=True)
        kf_warm.append((time.perf_counter() - t0) * 1e3)

    # baseline: rebuild + re-send every visible map mesh every frame
    from terrainstudio.viz.scene import build_map_glb, map_colors
    from terrainstudio.viz.scene_data import FrameMaps

    naive = []
    for k in range(0, min(args.frames, 30)):
        t0 = time.perf_counter()
        fm = FrameMaps.load(reader, k, predictions=True)
        vr = TabScene._color_range(fm)
        for name in ("input", "ground_truth"):
            pm = fm.maps[name]
            glb, _ = build_map_glb(pm, map_colors(pm, "height", vr, fm.maps["ground_truth"]), 1.0)
            srv.scene.add_glb(f"/naive/{name}", glb_data=glb, position=tuple(pm.position))
        scene.apply(state(k), reader, robot, predictions=True)  # the rest of the scene as usual
        naive.append((time.perf_counter() - t0) * 1e3)
    srv.scene.remove_by_name("/naive") if hasattr(srv.scene, "remove_by_name") else None

    # 10 Hz playback with a latest-wins worker (idle prefetch between frames)
    scene = TabScene(srv.scene, MeshCache())
    scene.apply(state(0), reader, robot, predictions=True)
    latest = {"k": 0}
    applied = []
    cond = threading.Condition()
    done = threading.Event()

    from concurrent.futures import ThreadPoolExecutor

    idle = ThreadPoolExecutor(max_workers=1)  # as the server: prefetch off the frame path

    def worker():
        last = 0
        while not done.is_set():
            with cond:
                while latest["k"] == last and not done.is_set():
                    cond.wait(0.05)
                k = latest["k"]
            if k != last:
                scene.apply(state(k), reader, robot, predictions=True)
                applied.append((time.perf_counter(), k))
                last = k
                idle.submit(scene.prefetch, state(k), reader, True)

    th = threading.Thread(target=worker, daemon=True)
    th.start()
    t_start = time.perf_counter()
    requested = []
    for k in range(1, args.frames):
        target = t_start + k / 10.0
        time.sleep(max(0.0, target - time.perf_counter()))
        with cond:
            latest["k"] = k
            cond.notify_all()
        requested.append((time.perf_counter(), k))
    time.sleep(0.5)
    done.set()
    th.join(5)
    shown = {k for _, k in applied}
    skipped = sum(1 for _, k in requested if k not in shown)
    # lag: at each request time, how many frames behind the newest applied frame is
    ap_t = np.array([t for t, _ in applied])
    ap_k = np.array([k for _, k in applied])
    lags = []
    for t, k in requested:
        i = np.searchsorted(ap_t, t + 0.1, side="right") - 1  # what is on screen 100 ms after the request
        lags.append(max(0, k - (ap_k[i] if i >= 0 else 0)))

    def q(a, p):
        return float(np.percentile(a, p)) if len(a) else float("nan")

    print(f"256x256 maps, {args.frames} frames, {n_kf} keyframes, robot {robot.name} ({len(robot.points)} points)")
    print(f"frame step inside a keyframe:      median {q(inner, 50):7.1f} ms  p95 {q(inner, 95):7.1f} ms  (n={len(inner)})")
    print(f"keyframe change, cold mesh cache:  median {q(kf_cold, 50):7.1f} ms  p95 {q(kf_cold, 95):7.1f} ms  (n={len(kf_cold)})")
    print(f"keyframe change, after prefetch:   median {q(kf_warm, 50):7.1f} ms  p95 {q(kf_warm, 95):7.1f} ms  (n={len(kf_warm)})")
    print(f"baseline (rebuild all meshes):     median {q(naive, 50):7.1f} ms  p95 {q(naive, 95):7.1f} ms")
    print(f"ratio baseline / ours (frame step, median): {q(naive, 50) / max(q(inner, 50), 1e-9):.1f}x")
    if n_label_cells:
        scene = TabScene(srv.scene, MeshCache())
        lab = []
        for k in kfi:
            st = state(k)
            fm = FrameMaps.load(reader, int(k), predictions=True)
            t0 = time.perf_counter()
            scene._apply_labels(st, reader, fm, vocab)  # keyframe change: the cells are draped anew
            lab.append((time.perf_counter() - t0) * 1e3)
        print(f"label overlay ({n_label_cells} labelled cells, {n_feet} footholds): rebuilt per keyframe "
              f"median {q(lab[1:], 50):.1f} ms p95 {q(lab[1:], 95):.1f} ms (included in the keyframe-change figures)")
    else:
        print("label overlay: off (--no-labels)")
    _bench_large_label_map(q)
    print(f"10 Hz playback: {len(requested)} frames requested, {skipped} skipped, worst lag {max(lags)} frame(s) "
          f"100 ms after the request, mean lag {np.mean(lags):.2f}; target < 100 ms per update: "
          f"{'met' if q(inner, 95) < 100 and q(kf_warm, 95) < 100 else 'NOT met'}")
    srv.stop()


def _bench_large_label_map(q) -> None:
    """A long labelled run: a 100 m x 100 m label grid (0.1 m) with ~43k labelled cells along a path,
    shown on one 256 x 256 keyframe map. Ours: the cells on the shown map, unique corners sampled
    once, one mesh per class. Baseline: every labelled cell, four samples per cell, one GLB with
    per-vertex colours (what a per-vertex-colour mesh via trimesh would send)."""
    import io

    import trimesh

    from terrainstudio.core import Heightmap
    from terrainstudio.viz.scene_data import PlacedMap
    from terrainstudio.viz.scene_labels import LabelOverlay, class_color_lut, label_cells_mesh

    rng = np.random.default_rng(0)
    lab = np.zeros((1000, 1000), np.uint8)
    lab[:, 480:520] = 3
    lab[::7, 470:530] = 5
    ov = LabelOverlay(lab, 0.1, (0.0, 0.0), rng.uniform(-50, 50, (5000, 3)), np.full(5000, 3, np.uint8), "bench")
    hm = Heightmap.from_function(lambda X, Y: 0.1 * np.sin(X) * np.cos(Y), (256, 256), 0.1, frame="base_link")
    pm = PlacedMap("ground_truth", "gt", hm, np.array([3.0, 1.0, 0.2]), 0.3)
    lut = class_color_lut([{"id": 3, "color": "#2ca02c"}, {"id": 5, "color": "#e6c229"}])
    ours, base = [], []
    for _ in range(5):
        t0 = time.perf_counter()
        v, f, cls, cells, _ = label_cells_mesh(ov, [pm])
        ours.append((time.perf_counter() - t0) * 1e3)
        n_ours = len(cells)
        t0 = time.perf_counter()
        allc = ov.labelled_cells()
        off = np.array([[0, 0], [1, 0], [1, 1], [0, 1]])
        corners = (ov.origin + (allc[:, None, :] + off[None]) * ov.resolution).reshape(-1, 2)
        z = pm.sample_world(corners)
        verts = np.column_stack([corners, np.nan_to_num(z)]).astype(np.float32)
        b4 = (np.arange(len(allc)) * 4)[:, None]
        faces = np.concatenate([b4 + [0, 1, 2], b4 + [0, 2, 3]])
        rgba = np.column_stack([np.repeat(lut[ov.label[allc[:, 0], allc[:, 1]]], 4, 0), np.full(len(verts), 190)]).astype(np.uint8)
        mesh = trimesh.Trimesh(verts, faces, vertex_colors=rgba, process=False, validate=False)
        buf = io.BytesIO()
        mesh.export(buf, file_type="glb")
        base.append((time.perf_counter() - t0) * 1e3)
    print(f"large label map ({int((lab > 0).sum())} labelled cells, {n_ours} on the shown 256x256 map): "
          f"overlay rebuild median {q(ours, 50):.1f} ms; baseline (all cells, per-vertex-colour GLB "
          f"{len(buf.getvalue()) / 1e6:.1f} MB) median {q(base, 50):.1f} ms; ratio {q(base, 50) / max(q(ours, 50), 1e-9):.0f}x")


if __name__ == "__main__":
    main()
