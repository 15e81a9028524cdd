"""The cost grid and planner of doc 001 sec. III-E.

A 2-D world grid of 10 cm cells; every cell keeps a Gaussian estimate (mean, variance) of the
ground reaction score. Each image's predicted score and its predicted variance are projected onto
the ground through the depth image (depths beyond 7 m dropped: "clipped at 7 m due to decreasing
depth accuracy") and the robot's pose, and every projected pixel is a Kalman measurement update of
the cell it falls in (measurement = predicted score, measurement variance = predicted sigma^2).
The updates of one image are fused in information form, which is exactly the sequence of scalar
Kalman updates in any order; between images a process noise of ``q`` per second (doc 001: 0.001 /
Hz) is added to the variance of every observed cell. The grid spans the trajectory plus the depth
range (the doc's grid grows as measurements arrive; one that covers them all from the start holds
the same cells).

The planning cost is the negative score rescaled to be positive, ``cost = floor + (hi - mean)``
(``hi`` the 99th percentile of the observed means); unobserved cells get a medium cost (the 75th
percentile of the observed costs: between the common and the most costly terrain, as doc 001
places it between grass and sand). :func:`dijkstra_path` finds the cheapest 8-connected path
(edge cost = length x mean cost of its two cells).
"""

from __future__ import annotations

from dataclasses import asdict, dataclass
from pathlib import Path

import numpy as np

__all__ = ["CostGridConfig", "CostGrid", "build_cost_grid", "kalman_fuse", "planning_cost", "dijkstra_path",
           "project_pixels_to_world"]


@dataclass
class CostGridConfig:
    """Settings of the cost grid (doc 001 sec. III-E)."""

    resolution: float = 0.1
    max_depth: float = 7.0
    min_depth: float = 0.3
    process_noise: float = 0.001  # variance added per second to observed cells
    prior_var: float = 1e6  # variance of an unobserved cell (effectively no information)
    margin: float = 8.0  # grid = trajectory +- margin (m)
    pixel_step: int = 2  # use every n-th pixel row / column
    floor: float = 0.1
    unobserved_quantile: float = 0.75
    batch: int = 16


@dataclass
class CostGrid:
    """``mean, var (H, W)`` score estimate per cell (NaN / prior where never observed), the
    number of measurements ``count``, the grid's ``origin`` (x, y of cell (0, 0)'s centre) and
    ``resolution``; axis 0 = x, axis 1 = y (docs/CONVENTIONS.md). ``height`` is the mean height of
    the projected points per cell (for drawing the grid and the path in 3D)."""

    mean: np.ndarray
    var: np.ndarray
    count: np.ndarray
    height: np.ndarray
    origin: np.ndarray
    resolution: float
    config: dict

    def cell_of(self, xy: np.ndarray) -> np.ndarray:
        return np.floor((np.asarray(xy, float) - self.origin) / self.resolution + 0.5).astype(np.int64)

    def center_of(self, ij: np.ndarray) -> np.ndarray:
        return self.origin + np.asarray(ij, float) * self.resolution

    def save(self, path) -> Path:
        path = Path(path)
        path.parent.mkdir(parents=True, exist_ok=True)
        np.savez_compressed(path, mean=self.mean, var=self.var, count=self.count, height=self.height, origin=self.origin,
                            resolution=self.resolution, config=np.array(str(self.config)))
        return path

    @classmethod
    def load(cls, path) -> "CostGrid":
        z = np.load(path)
        return cls(z["mean"], z["var"], z["count"], z["height"], z["origin"], float(z["resolution"]), {})


def kalman_fuse(mean: np.ndarray, var: np.ndarray, cells: np.ndarray, z: np.ndarray, r: np.ndarray):
    """Kalman measurement updates of scalar cell states, all measurements of a batch at once.

    For cell ``c`` with prior ``(m, P)`` and measurements ``z_i`` of variance ``r_i``:
    ``P' = 1 / (1 / P + sum 1 / r_i)``, ``m' = P' (m / P + sum z_i / r_i)`` -- the result of the
    scalar updates ``K = P / (P + r)``, ``m += K (z - m)``, ``P -= K P`` applied one by one.

    Args:
        mean, var: ``(n,)`` flat cell states, updated in place; cells: ``(k,)`` flat indices;
        z, r: ``(k,)`` measurements and their variances.
    """
    n = mean.size
    w = 1.0 / np.asarray(r, float)
    info = np.bincount(cells, weights=w, minlength=n)
    wz = np.bincount(cells, weights=w * np.asarray(z, float), minlength=n)
    hit = info > 0
    P = var[hit]
    newP = 1.0 / (1.0 / P + info[hit])
    mean[hit] = newP * (mean[hit] / P + wz[hit])
    var[hit] = newP
    return mean, var


def project_pixels_to_world(depth: np.ndarray, K: np.ndarray, T_world_camera: np.ndarray, step: int = 1,
                            min_depth: float = 0.3, max_depth: float = 7.0):
    """World points of the pixels of a depth image (every ``step``-th row / column).

    Returns ``(points (n, 3), rows (n,), cols (n,))`` of the pixels with ``min_depth <= d <= max_depth``.
    """
    h, w = depth.shape
    v, u = np.mgrid[0:h:step, 0:w:step]
    d = depth[v, u]
    ok = np.isfinite(d) & (d >= min_depth) & (d <= max_depth)
    u, v, d = u[ok].astype(float), v[ok].astype(float), d[ok].astype(float)
    x = (u - K[0, 2]) / K[0, 0] * d
    y = (v - K[1, 2]) / K[1, 1] * d
    pc = np.stack([x, y, d], 1)
    pw = pc @ T_world_camera[:3, :3].T + T_world_camera[:3, 3]
    return pw, v.astype(np.int64), u.astype(np.int64)


def build_cost_grid(reader, predict, cfg: CostGridConfig | None = None, camera: str | None = None,
                    image_size: tuple[int, int] | None = None, predictions=None, progress=None) -> CostGrid:
    """The cost grid of a session.

    Args:
        predict: ``predict(rgb (B, h, w, 3) uint8) -> {"score", "sigma": (B, h, w)}`` (the model
            at ``image_size``); or ``predictions``: ``{"score", "sigma": (M, h, w)}`` precomputed
            for every image (the benchmark's "after inference").
        image_size: ``(width, height)`` the model runs at (depth and intrinsics are scaled to it).
    """
    import cv2

    from terrainstudio.labels.propagate import _camera_T, pose_matrices

    cfg = cfg or CostGridConfig()
    cam = camera or reader.cameras[0]
    info = reader.camera(cam)
    frames = np.asarray(reader.camera_frames(cam), np.int64)
    poses = np.asarray(reader.poses, float)
    t = np.asarray(reader.timestamps, np.int64)
    lo = poses[:, :2].min(0) - cfg.margin
    hi = poses[:, :2].max(0) + cfg.margin
    res = cfg.resolution
    shape = tuple(int(v) for v in np.ceil((hi - lo) / res) + 1)
    origin = lo
    n = shape[0] * shape[1]
    mean = np.zeros(n)
    var = np.full(n, cfg.prior_var)
    count = np.zeros(n, np.int64)
    hsum = np.zeros(n)
    W, H = (info.width, info.height) if image_size is None else image_size
    sx, sy = W / info.width, H / info.height
    K = np.asarray(info.K, float).copy()
    K[0] *= sx
    K[1] *= sy
    K[0, 2] = (info.K[0, 2] + 0.5) * sx - 0.5
    K[1, 2] = (info.K[1, 2] + 0.5) * sy - 0.5
    T_bc = _camera_T(reader, cam, info)
    T_wb = pose_matrices(poses[frames]) if frames.size else np.zeros((0, 4, 4))
    last_t = None
    M = frames.size
    for s in range(0, M, cfg.batch):
        ms = np.arange(s, min(s + cfg.batch, M))
        if predictions is not None:
            sc, sg = predictions["score"][ms], predictions["sigma"][ms]
        else:
            rgb = np.stack([reader.image(cam, m) for m in ms.tolist()])
            if (rgb.shape[2], rgb.shape[1]) != (W, H):
                rgb = np.stack([cv2.resize(x, (W, H), interpolation=cv2.INTER_AREA) for x in rgb])
            p = predict(rgb)
            sc, sg = p["score"], p["sigma"]
        for bi, m in enumerate(ms.tolist()):
            dep = reader.depth(cam, m)
            if dep is None:
                continue
            if dep.shape != (H, W):
                dep = cv2.resize(dep, (W, H), interpolation=cv2.INTER_NEAREST)
            tc = int(t[frames[m]])
            if last_t is not None:
                obs = count > 0
                var[obs] += cfg.process_noise * max(tc - last_t, 0) * 1e-9
            last_t = tc
            T_wc = T_wb[m] @ (T_bc[m] if np.ndim(T_bc) == 3 else T_bc)
            pw, rows, cols = project_pixels_to_world(dep, K, T_wc, cfg.pixel_step, cfg.min_depth, cfg.max_depth)
            ij = np.floor((pw[:, :2] - origin) / res + 0.5).astype(np.int64)
            ok = (ij[:, 0] >= 0) & (ij[:, 0] < shape[0]) & (ij[:, 1] >= 0) & (ij[:, 1] < shape[1])
            z = sc[bi][rows, cols]
            r = np.maximum(sg[bi][rows, cols].astype(float) ** 2, 1e-4)
            ok &= np.isfinite(z) & np.isfinite(r)
            cells = ij[ok, 0] * shape[1] + ij[ok, 1]
            kalman_fuse(mean, var, cells, z[ok], r[ok])
            count += np.bincount(cells, minlength=n)
            hsum += np.bincount(cells, weights=pw[ok, 2], minlength=n)
        if progress:
            progress(int(ms[-1]) + 1, M)
    obs = count > 0
    mean_g = np.where(obs, mean, np.nan).reshape(shape)
    var_g = np.where(obs, var, cfg.prior_var).reshape(shape)
    height = np.where(obs, hsum / np.maximum(count, 1), np.nan).reshape(shape)
    return CostGrid(mean_g, var_g, count.reshape(shape), height, origin, res, asdict(cfg))


def planning_cost(grid: CostGrid, floor: float = 0.1, unobserved_quantile: float = 0.75) -> np.ndarray:
    """``(H, W)`` positive cost: ``floor + (hi - mean)`` on observed cells, a medium cost elsewhere."""
    obs = np.isfinite(grid.mean)
    if not obs.any():
        return np.ones(grid.mean.shape)
    hi = np.percentile(grid.mean[obs], 99)
    c = floor + np.clip(hi - grid.mean, 0, None)
    medium = float(np.quantile(c[obs], unobserved_quantile))
    return np.where(obs, c, medium)


def dijkstra_path(grid: CostGrid, start_xy: np.ndarray, goal_xy: np.ndarray, cost: np.ndarray | None = None) -> dict:
    """Cheapest 8-connected path between two world points (scipy's Dijkstra on the grid graph).

    Returns ``{"path": [[x, y, z], ...] (cell centres, z the cell's height or the nearest known),
    "cells": [[i, j], ...], "cost", "length_m"}``; ValueError when a point is off the grid.
    """
    from scipy.sparse import coo_matrix
    from scipy.sparse.csgraph import dijkstra

    c = planning_cost(grid) if cost is None else np.asarray(cost, float)
    H, W = c.shape
    s, g = grid.cell_of(start_xy), grid.cell_of(goal_xy)
    for name, p in (("start", s), ("goal", g)):
        if not (0 <= p[0] < H and 0 <= p[1] < W):
            raise ValueError(f"{name}: expected a point on the cost grid (x in [{grid.origin[0]:.1f}, "
                             f"{grid.origin[0] + (H - 1) * grid.resolution:.1f}], y in [{grid.origin[1]:.1f}, "
                             f"{grid.origin[1] + (W - 1) * grid.resolution:.1f}]), found {p * grid.resolution + grid.origin}")
    idx = np.arange(H * W).reshape(H, W)
    rows, cols, wts = [], [], []
    for di, dj in ((0, 1), (1, 0), (1, 1), (1, -1)):
        # a: cells with a neighbour at (+di, +dj); b: those neighbours
        a = idx[max(0, -di):H - max(0, di), max(0, -dj):W - max(0, dj)]
        b = idx[max(0, di):H + min(0, di), max(0, dj):W + min(0, dj)]
        L = grid.resolution * np.hypot(di, dj)
        w = L * 0.5 * (c.ravel()[a.ravel()] + c.ravel()[b.ravel()])
        rows += [a.ravel(), b.ravel()]
        cols += [b.ravel(), a.ravel()]
        wts += [w, w]
    G = coo_matrix((np.concatenate(wts), (np.concatenate(rows), np.concatenate(cols))), shape=(H * W, H * W)).tocsr()
    si, gi = int(idx[s[0], s[1]]), int(idx[g[0], g[1]])
    dist, pred = dijkstra(G, indices=si, return_predecessors=True)
    if not np.isfinite(dist[gi]):
        raise ValueError("goal: not reachable from start on the cost grid")
    path = [gi]
    while path[-1] != si:
        path.append(int(pred[path[-1]]))
    path = np.array(path[::-1])
    ij = np.stack([path // W, path % W], 1)
    xy = grid.center_of(ij)
    z = grid.height[ij[:, 0], ij[:, 1]]
    known = np.isfinite(grid.height)
    if np.isnan(z).any() and known.any():
        ki = np.argwhere(known)
        from scipy.spatial import cKDTree

        _, nn = cKDTree(ki).query(ij[np.isnan(z)])
        z[np.isnan(z)] = grid.height[ki[nn, 0], ki[nn, 1]]
    z = np.nan_to_num(z, nan=0.0)
    length = float(np.sum(np.linalg.norm(np.diff(xy, axis=0), axis=1)))
    return {"path": np.column_stack([xy, z]).round(4).tolist(), "cells": ij.tolist(), "cost": float(dist[gi]),
            "length_m": length}
