"""Cost of transport (doc 003): feature extraction, online learner updates, an aerial CoT map.

Prints, each with a baseline measured in the same run (the baselines are timed on a sample and
scaled to the full size; the ratio is baseline / ours):

* features (23 columns) for **1 M points** of a coloured 100 x 100 m cloud (0.1 m spacing, ~29
  neighbours within 0.3 m), target < 5 s; baseline: an open3d ``KDTreeFlann`` radius query and
  numpy statistics per point (the per-point Python loop), on 2,000 points;
* one **online update** (``learn_one``) of every learner on the 7-dimensional RGB-M + Shape
  feature, target < 1 ms a sample; baselines: the classic IGMN (explicit covariance, inverse and
  determinant per update) for the IGMN, river's own ``learn_one`` with dict inputs for the
  Hoeffding tree (the same code: the ratio is the wrapper's overhead), and a refit from scratch
  per sample for the batch learners (SVR, tree: ours refit every 1,000 samples on a 1,500-sample
  reservoir, amortised);
* a **200 x 200 m aerial CoT map** (0.5 m cells: 160,000 cells, from a 1 M-point scan at 0.2 m),
  target < 10 s; baseline: one feature query and one prediction per cell in a Python loop, on
  2,000 cells.

    python benchmarks/bench_cot.py [--points 1000000] [--model models/cot]
"""

from __future__ import annotations

import argparse
import time
from pathlib import Path

import numpy as np

REPO = Path(__file__).resolve().parents[1]


def _cloud(n: int, side: float, seed: int = 0):
    rng = np.random.default_rng(seed)
    xy = rng.uniform(0, side, (n, 2))
    z = 0.3 * np.sin(xy[:, 0] / 7) * np.cos(xy[:, 1] / 5) + rng.normal(0, 0.01, n)
    patch = (np.floor(xy[:, 0] / 20) + np.floor(xy[:, 1] / 20)) % 3
    base = np.array([[0.3, 0.3, 0.3], [0.3, 0.55, 0.2], [0.8, 0.7, 0.5]])[patch.astype(int)]
    return np.column_stack([xy, z]), np.clip(base + rng.normal(0, 0.05, (n, 3)), 0, 1)


def _per_point_baseline(P, C, idx):
    """open3d KD-tree radius query + numpy statistics, one point at a time (the naive way)."""
    import open3d as o3d

    from terrainstudio.learn.cot.features import rgb_to_lab

    pc = o3d.geometry.PointCloud(o3d.utility.Vector3dVector(P))
    tree = o3d.geometry.KDTreeFlann(pc)
    lab = rgb_to_lab(C)
    t0 = time.perf_counter()
    for i in idx:
        _, nb, _ = tree.search_radius_vector_3d(P[i], 0.3)
        nb = np.asarray(nb)
        d = np.linalg.norm(P[nb] - P[i], axis=1)
        c = nb[d <= 0.2]
        _ = C[c].mean(0), lab[c].mean(0)
        h = P[nb, 2]
        _ = h.mean(), h.std(), np.ptp(h)
        np.linalg.eigvalsh(np.cov(P[nb].T, bias=True))
        _, kn, _ = tree.search_hybrid_vector_3d(P[i], 0.3, 5)
        np.linalg.svd(P[np.asarray(kn)] - P[np.asarray(kn)].mean(0))
    return time.perf_counter() - t0


def bench_features(n: int) -> None:
    from terrainstudio.learn.cot.features import compute_features

    side = np.sqrt(n / 100.0)  # 0.1 m spacing
    P, C = _cloud(n, side)
    compute_features(P[:2000], C[:2000])  # compile / load the kernel
    t0, c0 = time.perf_counter(), time.process_time()
    F, cnt = compute_features(P, C)
    t, cpu = time.perf_counter() - t0, time.process_time() - c0
    idx = np.random.default_rng(1).choice(n, 2000, replace=False)
    tb = _per_point_baseline(P, C, idx) * n / len(idx)
    print(f"features: {n:,} points ({side:.0f} x {side:.0f} m, {cnt.mean():.1f} neighbours within 0.3 m): {t:.2f} s wall, {cpu:.2f} s CPU "
          f"(target < 5 s: {'met' if t < 5 else 'NOT met'}); per-point open3d loop {tb:.1f} s (scaled from 2,000): x{tb / t:.0f}")


def _classic_igmn_update(mu, C, sp, v, z, beta_thr, v_min, sp_min):
    d2 = np.array([(z - m) @ np.linalg.inv(c) @ (z - m) for m, c in zip(mu, C)])
    lp = np.array([-0.5 * (d + np.linalg.slogdet(c)[1]) for d, c in zip(d2, C)]) + np.log(sp / sp.sum())
    p = np.exp(lp - lp.max())
    p /= p.sum()
    for j in range(len(mu)):
        v[j] += 1
        sp[j] += p[j]
        w = p[j] / sp[j]
        dmu = w * (z - mu[j])
        mu[j] = mu[j] + dmu
        e = z - mu[j]
        C[j] = (1 - w) * C[j] + w * np.outer(e, e) - np.outer(dmu, dmu)


def bench_learners(n: int = 3000) -> None:
    from terrainstudio.learn.cot.learners import LEARNERS, make_learner

    rng = np.random.default_rng(2)
    X = rng.normal(size=(n, 7))
    y = 1.0 + 0.3 * np.tanh(X[:, 0]) + 0.1 * (X[:, 3] > 0) + rng.normal(0, 0.03, n)
    print(f"online update, 7-D feature (RGB-M + Shape), {n} samples each (target < 1 ms / sample):")
    for kind in LEARNERS:
        extra = {"y_lo": 0.5, "y_hi": 1.5} if kind == "hoeffding" else {}
        lr = make_learner(kind, X.mean(0), X.std(0), y.mean(), y.std(), **extra)
        t0, c0 = time.perf_counter(), time.process_time()
        for i in range(n):
            lr.learn_one(X[i], y[i])
        t, cpu = (time.perf_counter() - t0) / n, (time.process_time() - c0) / n
        if kind == "igmn":
            g = lr.igmn
            mu = list(g.mu)
            C = list(g.covariances)
            sp, v = g.sp.copy(), g.v.copy()
            Z = np.column_stack([(X - lr.x_mean) / lr.x_std, (y - lr.y_mean) / lr.y_std])
            t1 = time.perf_counter()
            for z in Z[:300]:
                _classic_igmn_update(mu, C, sp, v, z, g.threshold, g.v_min, g.sp_min)
            tb, base = (time.perf_counter() - t1) / 300, f"classic IGMN ({g.n_components} components)"
        elif kind == "hoeffding":
            from river.tree import HoeffdingTreeClassifier

            ht = HoeffdingTreeClassifier(grace_period=50, delta=0.01, tau=0.1, leaf_prediction="mc", memory_estimate_period=999_999)
            lab = np.clip(((y - 0.5) / 0.1).astype(int), 0, 9)
            t1 = time.perf_counter()
            for i in range(n):
                ht.learn_one(dict(enumerate(X[i])), int(lab[i]))
            tb, base = (time.perf_counter() - t1) / n, "river learn_one alone"
        else:
            fresh = make_learner(kind, X.mean(0), X.std(0), y.mean(), y.std(), refit_every=1)
            fresh.learn_many(X[:1400], y[:1400])
            t1 = time.perf_counter()
            for i in range(1400, 1410):
                fresh.learn_one(X[i], y[i])
            tb, base = (time.perf_counter() - t1) / 10, "refit per sample"
        print(f"  {kind:<9}: {1e3 * t:.3f} ms / sample wall, {1e3 * cpu:.3f} ms CPU ({'met' if t < 1e-3 else 'NOT met'}); {base} {1e3 * tb:.3f} ms: x{tb / t:.1f}")


def _model(path: Path | None):
    from terrainstudio.learn.cot.model import load_cot_model

    if path is not None and (path / "card.json").is_file():
        return load_cot_model(path), None
    from terrainstudio.learn.cot.learners import make_learner
    from terrainstudio.learn.cot.model import CotModel

    rng = np.random.default_rng(3)
    X = rng.normal(size=(1500, 7))
    y = 1.0 + 0.3 * np.tanh(X[:, 0])
    lr = make_learner("igmn", X.mean(0), X.std(0), y.mean(), y.std())
    lr.learn_many(X, y)
    return CotModel({("igmn", "RGB-M", "Shape"): lr}), ("igmn", "RGB-M", "Shape")


def bench_map(model_path: Path | None) -> None:
    from terrainstudio.learn.cot.aerial import cot_map
    from terrainstudio.learn.cot.dataset import MAP_PLANE
    from terrainstudio.learn.cot.features import compute_features

    model, key = _model(model_path)
    key = key or model.best()
    P, C = _cloud(1_000_000, 200.0, seed=4)
    cot_map(P[:5000], C[:5000], model, key, 0.5)
    t0, c0 = time.perf_counter(), time.process_time()
    cm = cot_map(P, C, model, key, 0.5)
    t, cpu = time.perf_counter() - t0, time.process_time() - c0
    # baseline: one cell at a time (its points, a feature query at the nearest point, a prediction)
    res = 0.5
    cells = np.random.default_rng(5).choice(cm.cot.size, 2000, replace=False)
    ij = np.column_stack(np.unravel_index(cells, cm.cot.shape))
    t1 = time.perf_counter()
    for i, j in ij:
        c = np.array([cm.origin[0] + (i + 0.5) * res, cm.origin[1] + (j + 0.5) * res])
        inside = np.flatnonzero((np.abs(P[:, 0] - c[0]) <= res / 2) & (np.abs(P[:, 1] - c[1]) <= res / 2))
        if len(inside) == 0:
            continue
        q = inside[np.argmin(((P[inside, :2] - c) ** 2).sum(1))]
        box = np.flatnonzero((np.abs(P[:, 0] - c[0]) <= 1.0) & (np.abs(P[:, 1] - c[1]) <= 1.0))
        F, _ = compute_features(P[box], C[box], queries=P[q:q + 1], plane=MAP_PLANE)
        model.predict(key, F)
    tb = (time.perf_counter() - t1) * cm.cot.size / len(cells)
    print(f"aerial CoT map: 200 x 200 m, {cm.cot.size:,} cells of 0.5 m from 1,000,000 points, learner {'/'.join(key)}: {t:.2f} s wall, {cpu:.2f} s CPU "
          f"(target < 10 s: {'met' if t < 10 else 'NOT met'}); per-cell loop {tb:.0f} s (scaled from 2,000 cells): x{tb / t:.0f}")


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--points", type=int, default=1_000_000)
    ap.add_argument("--model", type=Path, default=REPO / "models" / "cot")
    ap.add_argument("--skip", default="", help="comma list of features, learners, map")
    a = ap.parse_args()
    skip = set(a.skip.split(","))
    import os

    import numba

    print(f"load average {os.getloadavg()[0]:.1f} on {os.cpu_count()} CPUs; numba threads {numba.get_num_threads()}")
    if "features" not in skip:
        bench_features(a.points)
    if "learners" not in skip:
        bench_learners()
    if "map" not in skip:
        bench_map(a.model)


if __name__ == "__main__":
    main()
