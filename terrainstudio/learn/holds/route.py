"""Doc 004 sec. IV: coarse route planning on one RGB-D image from the predicted holds.

1. **Holds in 3D.** Every prediction above the threshold (foot positions of foot predictions,
   hand positions of hand predictions) is back-projected with the depth image and the camera
   intrinsics into a gravity-aligned frame (x forward, y left, z up; the camera pitched up by its
   tilt θ). Foot and hand predictions are clustered separately by k-means (k = 30, or fewer when
   there are fewer predictions): the cluster centres are the holds ``H``.
2. **Terrain plane** by MSAC (200 samples of 3 points, truncated quadratic cost at 5 cm) over the
   back-projected pixels; its normal ``n`` and the in-plane "up" direction (world z projected on
   the plane; the camera's forward projected when the plane is level) define the nominal body pose.
3. **Stances.** A body position ``v`` is a vertex of the 60 x 80 grid (the 640 x 480 image
   downsampled by 8: each vertex the back-projection of its 8 x 8 block's median depth). A stance
   ``σ = (h_l, h_r, f_l, f_r)``: the front limbs take any hold (hand or foot), the rear limbs
   footholds only. A limb reaches a hold within ``reach = 0.7 m`` of its shoulder; no two holds of
   a stance closer than ``spacing = 0.3 m``.
4. **Flex(v, σ)** = the fraction of a grid of body poses (heights 0.2 .. 0.6 m above the plane along
   ``n`` x yaw -30 .. 30 deg about ``n``: 5 x 7 = 35 poses) in which all four holds are reachable.
   Per vertex, each limb keeps its ``K = 6`` holds reachable in the most poses; reachability is a
   35-bit mask per (vertex, limb, hold) and Flex of every candidate stance is a popcount of the AND
   of four masks, vectorised over vertices and stances. ``σ*(v)`` maximises Flex.
5. **Dijkstra** on the grid, 8-neighbour edges ``Cost[u, v] = |u - v| (1 - Flex(σ*(v)))`` (plus 1e-6),
   vertices with ``Flex = 0`` (no stance) or without depth impassable; start: the passable vertex
   nearest the bottom centre; goal: any vertex above the goal line (default the top quarter).
6. **Footsteps**: along the path a limb moves only when its next hold is more than 0.3 m away.
"""

from __future__ import annotations

import time

import numpy as np

__all__ = ["plan_route", "RouteConfig", "msac_plane", "backproject"]

from dataclasses import asdict, dataclass


@dataclass(frozen=True)
class RouteConfig:
    k: int = 30
    reach: float = 0.7
    spacing: float = 0.3
    grid: tuple[int, int] = (60, 80)
    body_length: float = 0.6
    body_width: float = 0.4
    heights: tuple[float, ...] = (0.2, 0.3, 0.4, 0.5, 0.6)
    yaws_deg: tuple[float, ...] = (-30.0, -20.0, -10.0, 0.0, 10.0, 20.0, 30.0)
    candidates: int = 6
    goal_fraction: float = 0.25
    step_threshold: float = 0.3
    seed: int = 0


def backproject(xy: np.ndarray, depth_m: np.ndarray, K: np.ndarray, tilt: float) -> np.ndarray:
    """Continuous pixel positions ``xy: (N, 2)`` (pixel (r, c) covers [c, c+1) x [r, r+1)) with
    depths ``(N,)`` -> ``(N, 3)`` points in the gravity-aligned frame (x forward, y left, z up)."""
    u = xy[:, 0] - 0.5
    v = xy[:, 1] - 0.5
    z = depth_m
    x = (u - K[0, 2]) / K[0, 0] * z
    y = (v - K[1, 2]) / K[1, 1] * z
    c, s = np.cos(tilt), np.sin(tilt)
    return np.stack([z * c + y * s, -x, z * s - y * c], 1)


def msac_plane(P: np.ndarray, threshold: float = 0.05, iterations: int = 200, seed: int = 0) -> tuple[np.ndarray, float]:
    """MSAC plane ``n . p = d`` (|n| = 1) of points ``(N, 3)``; refined by least squares on the inliers."""
    rng = np.random.default_rng(seed)
    if len(P) < 3:
        raise ValueError(f"points: expected at least 3 to fit a plane, found {len(P)}")
    idx = rng.integers(0, len(P), (iterations, 3))
    a, b, c = P[idx[:, 0]], P[idx[:, 1]], P[idx[:, 2]]
    n = np.cross(b - a, c - a)
    norm = np.linalg.norm(n, axis=1)
    ok = norm > 1e-9
    n, a = n[ok] / norm[ok, None], a[ok]
    d = (n * a).sum(1)
    best, best_cost = 0, np.inf
    for i in range(len(n)):  # 200 candidate planes, each cost vectorised over the points
        r = P @ n[i] - d[i]
        cost = np.minimum(r * r, threshold * threshold).sum()
        if cost < best_cost:
            best, best_cost = i, cost
    inl = np.abs(P @ n[best] - d[best]) < threshold
    Q = P[inl]
    mu = Q.mean(0)
    w, V = np.linalg.eigh(np.cov((Q - mu).T))
    nn = V[:, 0]
    if nn @ n[best] < 0:
        nn = -nn
    return nn, float(nn @ mu)


def _kmeans(X: np.ndarray, k: int, seed: int) -> tuple[np.ndarray, np.ndarray]:
    from scipy.cluster.vq import kmeans2

    if len(X) == 0:
        return np.zeros((0, X.shape[1])), np.zeros(0, int)
    k = min(k, len(X))
    cent, lab = kmeans2(X, k, minit="++", seed=seed)
    used = np.unique(lab)
    return cent[used], np.searchsorted(used, lab)


def plan_route(pred: dict, depth: np.ndarray, K: np.ndarray, tilt: float, threshold: float = 0.5,
               config: RouteConfig = RouteConfig()) -> dict:
    """The sec. IV route on one image. ``pred``: :func:`~.predict.predict_image`'s output; depth:
    (H, W) m; K: (3, 3) intrinsics; tilt: rad. Returns JSON: ``holds`` (3D, image px, kind), the grid
    path in image px, the stances along it, the footsteps, timings and ``found``."""
    t0 = time.perf_counter()
    cfg = config
    depth = np.asarray(depth, dtype=np.float64)
    H, W = depth.shape
    known = np.isfinite(depth) & (depth > 0)

    def depth_at(xy):
        c = np.clip(np.floor(xy[:, 0]).astype(int), 0, W - 1)
        r = np.clip(np.floor(xy[:, 1]).astype(int), 0, H - 1)
        return depth[r, c], known[r, c]

    # 1. holds
    holds_xyz, holds_px, kinds = [], [], []
    for k, key in ((0, "foot_xy"), (1, "hand_xy")):
        sel = np.nonzero((pred["prob"][:, k] >= threshold) & pred["depth_valid"])[0]
        xy = np.asarray(pred[key], float)[sel]
        d, ok = depth_at(xy) if len(xy) else (np.zeros(0), np.zeros(0, bool))
        xy, d = xy[ok], d[ok]
        P = backproject(xy, d, K, tilt)
        cent, lab = _kmeans(P, cfg.k, cfg.seed + k)
        px = np.array([xy[lab == i].mean(0) for i in range(len(cent))]).reshape(-1, 2)
        holds_xyz.append(cent)
        holds_px.append(px)
        kinds += ["foot" if k == 0 else "hand"] * len(cent)
    Hx = np.concatenate(holds_xyz).reshape(-1, 3)
    Hpx = np.concatenate(holds_px).reshape(-1, 2)
    kinds = np.array(kinds)
    is_foot = kinds == "foot"
    # 3. grid vertices: median depth of each block
    gr, gc = cfg.grid
    by, bx = H // gr, W // gc
    blocks = np.where(known, depth, np.nan)[:gr * by, :gc * bx].reshape(gr, by, gc, bx)
    with np.errstate(all="ignore"):
        import warnings

        with warnings.catch_warnings():
            warnings.simplefilter("ignore", RuntimeWarning)
            dv = np.nanmedian(blocks, axis=(1, 3))
    rr, cc = np.mgrid[0:gr, 0:gc]
    vxy = np.stack([(cc + 0.5) * bx, (rr + 0.5) * by], -1).reshape(-1, 2)
    vvalid = np.isfinite(dv).reshape(-1)
    V = np.full((gr * gc, 3), np.nan)
    V[vvalid] = backproject(vxy[vvalid], dv.reshape(-1)[vvalid], K, tilt)
    out = {"found": False, "n_holds": int(len(Hx)), "grid": [gr, gc], "config": asdict(cfg), "threshold": threshold,
           "holds": [{"xyz": np.round(Hx[i], 3).tolist(), "px": np.round(Hpx[i], 1).tolist(), "kind": str(kinds[i])}
                     for i in range(len(Hx))], "path": [], "stances": [], "steps": [], "flex_max": 0.0}
    if vvalid.sum() < 3 or is_foot.sum() < 2 or len(Hx) < 4:
        out["reason"] = "fewer than 4 holds (2 footholds) or no depth: no stance exists"
        out["time_s"] = time.perf_counter() - t0
        return out
    # 2. plane and nominal pose
    n, _d = msac_plane(V[vvalid], seed=cfg.seed)
    if n[2] < 0 and abs(n[2]) > 0.5:
        n = -n
    if n @ np.array([-1.0, 0, 0]) < 0 and abs(n[2]) <= 0.5:  # a wall: the normal faces the camera
        n = -n
    up = np.array([0.0, 0.0, 1.0]) - n[2] * n
    if np.linalg.norm(up) < 0.3:  # level ground: forward = the camera's forward in the plane
        up = np.array([1.0, 0.0, 0.0]) - n[0] * n
    up /= np.linalg.norm(up)
    # 4. reachability bitmasks: (V, limb, hold) over G = heights x yaws poses
    yaws = np.radians(cfg.yaws_deg)
    G = len(cfg.heights) * len(yaws)
    left0 = np.cross(n, up)
    offs = []  # (G, 4 limbs, 3) shoulder offsets from the vertex
    for h in cfg.heights:
        for y in yaws:
            f = np.cos(y) * up + np.sin(y) * left0
            lft = np.cross(n, f)
            L, Wd = cfg.body_length / 2, cfg.body_width / 2
            offs.append([h * n + L * f + Wd * lft, h * n + L * f - Wd * lft, h * n - L * f + Wd * lft, h * n - L * f - Wd * lft])
    offs = np.asarray(offs)  # (G, 4, 3)
    vi = np.nonzero(vvalid)[0]
    weights = (np.uint64(1) << np.arange(G, dtype=np.uint64))
    bits = np.zeros((len(vi), 4, len(Hx)), np.uint64)
    h2 = (Hx * Hx).sum(1)
    for a in range(0, len(vi), 256):  # vertex chunks: (256, G, 4, nH) reach tests at a time
        S = V[vi[a:a + 256]][:, None, None, :] + offs[None]  # (n, G, 4, 3) shoulders
        d2 = (S * S).sum(-1)[..., None] + h2 - 2.0 * S @ Hx.T
        reach = d2 <= cfg.reach ** 2
        reach[:, :, 2:, ~is_foot] = False  # rear limbs: footholds only
        bits[a:a + 256] = (reach.astype(np.uint64) * weights[None, :, None, None]).sum(1, dtype=np.uint64)
    cnt = np.bitwise_count(bits)
    Kc = min(cfg.candidates, len(Hx))
    cand = np.argsort(-cnt.astype(np.int64), axis=2, kind="stable")[:, :, :Kc]  # (Nv, 4, Kc)
    cb = np.take_along_axis(bits, cand, axis=2)  # (Nv, 4, Kc)
    a0, a1, a2, a3 = (cb[:, i] for i in range(4))
    comb = (a0[:, :, None, None, None] & a1[:, None, :, None, None] & a2[:, None, None, :, None] & a3[:, None, None, None, :])
    Dh = np.linalg.norm(Hx[:, None] - Hx[None], axis=-1)
    ok = np.ones(comb.shape, bool)
    pairs = [(0, 1), (0, 2), (0, 3), (1, 2), (1, 3), (2, 3)]
    for i, j in pairs:  # spacing: every pair of the stance >= 0.3 m apart (distinct holds)
        dij = Dh[cand[:, i][:, :, None], cand[:, j][:, None, :]] >= cfg.spacing  # (Nv, Kc, Kc)
        shape = [len(vi), 1, 1, 1, 1]
        shape[1 + i], shape[1 + j] = Kc, Kc
        ok &= dij.reshape(shape)
    flex_all = np.where(ok, np.bitwise_count(comb), 0).reshape(len(vi), -1)
    best = flex_all.argmax(1)
    flex = flex_all[np.arange(len(vi)), best] / G
    sig = np.stack(np.unravel_index(best, (Kc,) * 4), 1)  # (Nv, 4) candidate index per limb
    stance = np.stack([cand[np.arange(len(vi)), limb, sig[:, limb]] for limb in range(4)], 1)  # hold ids
    F = np.zeros(gr * gc)
    F[vi] = flex
    ST = np.full((gr * gc, 4), -1)
    ST[vi] = stance
    # 5. Dijkstra
    from scipy.sparse import coo_matrix
    from scipy.sparse.csgraph import dijkstra

    passable = F > 0
    ids = np.arange(gr * gc).reshape(gr, gc)
    rows, cols, w = [], [], []
    for dr in (-1, 0, 1):
        for dc in (-1, 0, 1):
            if dr == 0 and dc == 0:
                continue
            a = ids[max(0, -dr):gr - max(0, dr), max(0, -dc):gc - max(0, dc)].ravel()
            b = ids[max(0, dr):gr - max(0, -dr) or None, max(0, dc):gc - max(0, -dc) or None].ravel()
            keep = passable[a] & passable[b]
            a, b = a[keep], b[keep]
            rows.append(a)
            cols.append(b)
            w.append(np.linalg.norm(V[a] - V[b], axis=1) * (1 - F[b]) + 1e-6)
    A = coo_matrix((np.concatenate(w), (np.concatenate(rows), np.concatenate(cols))), shape=(gr * gc, gr * gc)).tocsr()
    out["flex_max"] = float(F.max())
    out["passable"] = int(passable.sum())
    if not passable.any():
        out["reason"] = "no vertex has a stance (Flex = 0 everywhere)"
        out["time_s"] = time.perf_counter() - t0
        return out
    pr, pc = np.nonzero(passable.reshape(gr, gc))
    s = int(ids[pr, pc][np.argmin((pr - (gr - 1)) ** 2 + (pc - gc / 2) ** 2)])
    dist_s, pred_s = dijkstra(A, indices=s, return_predecessors=True)
    goal_rows = int(round(cfg.goal_fraction * gr))
    goal = ids[:goal_rows].ravel()
    goal = goal[np.isfinite(dist_s[goal])]
    if len(goal) == 0:
        out["reason"] = "no passable path reaches the goal line"
        out["start"] = vxy[s].tolist()
        out["time_s"] = time.perf_counter() - t0
        return out
    g = int(goal[np.argmin(dist_s[goal])])
    path = [g]
    while path[-1] != s:
        path.append(int(pred_s[path[-1]]))
    path = path[::-1]
    # 6. footsteps: a limb moves only when its next hold is > step_threshold away
    cur = list(ST[path[0]])
    steps = [{"vertex": 0, "limb": limb, "hold": int(cur[limb])} for limb in range(4)]
    stances = [list(map(int, cur))]
    for k, v in enumerate(path[1:], 1):
        nxt = ST[v]
        for limb in range(4):
            if np.linalg.norm(Hx[nxt[limb]] - Hx[cur[limb]]) > cfg.step_threshold:
                cur[limb] = int(nxt[limb])
                steps.append({"vertex": k, "limb": limb, "hold": int(cur[limb])})
        stances.append(list(map(int, cur)))
    out.update({"found": True, "start": vxy[s].tolist(), "goal": vxy[g].tolist(),
                "path": [vxy[v].tolist() for v in path], "path_xyz": [np.round(V[v], 3).tolist() for v in path],
                "flex": [round(float(F[v]), 4) for v in path], "stances": stances, "steps": steps,
                "cost": float(dist_s[g]), "plane_normal": np.round(n, 4).tolist()})
    out["time_s"] = time.perf_counter() - t0
    return out
