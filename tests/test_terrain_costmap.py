"""Issue 16 point 5: the sec. III-E cost grid (per-cell Kalman update, depth projection) and
Dijkstra planning, each against an independent reference (a scalar Kalman loop, an analytic
ground plane, networkx)."""

from __future__ import annotations

import numpy as np
import pytest

from terrainstudio.learn.terrain.costmap import (
    CostGrid,
    dijkstra_path,
    kalman_fuse,
    planning_cost,
    project_pixels_to_world,
)


def test_batched_kalman_equals_sequential_scalar_updates():
    rng = np.random.default_rng(0)
    n = 30
    mean = rng.normal(size=n)
    var = rng.uniform(0.1, 2.0, n)
    cells = rng.integers(0, n, 400)
    z = rng.normal(size=400)
    r = rng.uniform(0.05, 1.0, 400)
    m_ref, v_ref = mean.copy(), var.copy()
    for c, zi, ri in zip(cells, z, r):  # the textbook scalar Kalman update, one measurement at a time
        K = v_ref[c] / (v_ref[c] + ri)
        m_ref[c] += K * (zi - m_ref[c])
        v_ref[c] -= K * v_ref[c]
    kalman_fuse(mean, var, cells, z, r)
    np.testing.assert_allclose(mean, m_ref, rtol=1e-10, atol=1e-12)
    np.testing.assert_allclose(var, v_ref, rtol=1e-10)


def test_depth_projection_lands_on_the_ground_plane():
    h, w = 60, 80
    K = np.array([[70.0, 0, 39.5], [0, 70.0, 29.5], [0, 0, 1]])
    tilt = np.radians(25)
    # camera 0.8 m above the ground at (1, 2), looking along +x, pitched down
    R_opt = np.array([[0.0, 0.0, 1.0], [-1.0, 0.0, 0.0], [0.0, -1.0, 0.0]])
    c, s = np.cos(tilt), np.sin(tilt)
    Ry = np.array([[c, 0, s], [0, 1, 0], [-s, 0, c]])
    T = np.eye(4)
    T[:3, :3] = Ry @ R_opt
    T[:3, 3] = [1.0, 2.0, 0.8]
    v, u = np.mgrid[0:h, 0:w]
    rays = np.stack([(u - K[0, 2]) / K[0, 0], (v - K[1, 2]) / K[1, 1], np.ones_like(u, float)], -1)
    down = -(rays @ T[:3, :3].T)[..., 2]  # world -z component of each ray (per unit z-depth)
    depth = np.where(down > 1e-6, 0.8 / np.where(down > 1e-6, down, 1), np.nan)
    pw, rows, cols = project_pixels_to_world(depth, K, T, step=1, min_depth=0.3, max_depth=7.0)
    assert len(pw) > 1000
    np.testing.assert_allclose(pw[:, 2], 0.0, atol=1e-9)
    assert np.all(depth[rows, cols] <= 7.0) and np.all(pw[:, 0] > 1.0)


def _grid(cost):
    H, W = cost.shape
    g = CostGrid(np.zeros((H, W)), np.ones((H, W)), np.ones((H, W), np.int64), np.zeros((H, W)), np.array([-1.0, -2.0]), 0.1, {})
    return g


def test_dijkstra_matches_networkx():
    nx = pytest.importorskip("networkx")
    rng = np.random.default_rng(3)
    H, W = 25, 30
    cost = rng.uniform(0.1, 3.0, (H, W))
    g = _grid(cost)
    start, goal = g.center_of(np.array([2, 3])), g.center_of(np.array([21, 27]))
    res = dijkstra_path(g, start, goal, cost=cost)
    G = nx.Graph()
    for i in range(H):
        for j in range(W):
            for di, dj in ((0, 1), (1, 0), (1, 1), (1, -1)):
                a, b = i + di, j + dj
                if 0 <= a < H and 0 <= b < W:
                    G.add_edge((i, j), (a, b), weight=0.1 * np.hypot(di, dj) * 0.5 * (cost[i, j] + cost[a, b]))
    ref = nx.dijkstra_path_length(G, (2, 3), (21, 27))
    np.testing.assert_allclose(res["cost"], ref, rtol=1e-9)
    assert res["cells"][0] == [2, 3] and res["cells"][-1] == [21, 27]


def test_planner_detours_around_a_costly_patch_and_unobserved_is_medium():
    H, W = 40, 40
    mean = np.full((H, W), 1.0)  # high score = cheap
    mean[10:30, 5:35] = -2.0  # a low-score (costly, sand-like) patch in the middle
    mean[:3, :] = np.nan  # unobserved strip
    g = CostGrid(mean, np.ones((H, W)), (np.isfinite(mean)).astype(np.int64), np.zeros((H, W)), np.zeros(2), 0.1, {})
    c = planning_cost(g)
    obs = np.isfinite(mean)
    assert c[obs].min() > 0
    assert c[~obs].min() == c[~obs].max()
    assert c[obs].min() <= c[0, 0] <= c[obs].max()
    res = dijkstra_path(g, np.array([2.0, 0.3]), np.array([2.0, 3.6]))
    cells = np.array(res["cells"])
    in_patch = (cells[:, 0] >= 10) & (cells[:, 0] < 30) & (cells[:, 1] >= 5) & (cells[:, 1] < 35)
    assert not in_patch.any()  # goes around the patch ...
    assert res["length_m"] > 3.3  # ... which is longer than the straight line


def test_off_grid_points_are_refused():
    g = _grid(np.ones((5, 5)))
    with pytest.raises(ValueError, match="start"):
        dijkstra_path(g, np.array([10.0, 10.0]), np.array([-0.8, -1.8]))


def test_cost_grid_of_a_simulated_run_from_oracle_predictions(tmp_path):
    """Predictions = each pixel's true material stiffness: the grid's cells hold the stiffness of
    the ground under them (the projection through depth and pose puts them in the right cells)."""
    from terrainstudio.learn.terrain.costmap import build_cost_grid
    from terrainstudio.sessions import SessionReader
    from terrainstudio.sessions.simulate.materials import MATERIALS
    from terrainstudio.sessions.simulate.run import SimConfig, simulate

    p = simulate(SimConfig(world="terrain_classes", seed=7, duration_s=30.0, features=False, keyframe_interval_s=30.0,
                           camera_rate_hz=1.0, image_width=160, image_height=120), tmp_path).path
    r = SessionReader(p)
    stiff = np.array([m.stiffness for m in MATERIALS])
    M = len(r.camera_frames("front"))
    truth = np.stack([r.truth_image_class("front", m) for m in range(M)]).astype(np.int64)
    pred = {"score": stiff[truth].astype(np.float32), "sigma": np.full(truth.shape, 0.1, np.float32)}
    g = build_cost_grid(r, None, predictions=pred)
    obs = np.isfinite(g.mean)
    assert obs.sum() > 500
    ij = np.argwhere(obs)
    xy = g.center_of(ij)
    wt = r.world_truth()["support"]
    mat = np.asarray(wt.sample(xy, "label", "nearest")).astype(np.int64)
    err = np.abs(g.mean[obs] - stiff[mat])
    print(f"cells {obs.sum()}, |mean - true stiffness| < 0.05 in {np.mean(err < 0.05):.3f}")
    assert np.mean(err < 0.05) > 0.9
    assert np.all(g.var[obs] < 0.1**2 + 1e-9 + 0.001 * 30)  # measured: below one measurement's variance + process noise


def test_rerun_layer_writes_the_grid_and_the_path(tmp_path):
    rr = pytest.importorskip("rerun")
    from terrainstudio.viz.terrain import cost_grid_points, log_terrain_rerun, path_segments

    H, W = 30, 20
    mean = np.linspace(-1, 1, H * W).reshape(H, W)
    mean[:2] = np.nan
    g = CostGrid(mean, np.ones((H, W)), np.isfinite(mean).astype(np.int64), np.zeros((H, W)), np.zeros(2), 0.1, {})
    cost = planning_cost(g)
    pts, col = cost_grid_points(g, cost)
    assert len(pts) == np.isfinite(mean).sum() and col.dtype == np.uint8
    # cheapest cells green, costliest red
    i_cheap, i_cost = np.argmin(cost[np.isfinite(mean)]), np.argmax(cost[np.isfinite(mean)])
    assert col[i_cheap, 1] > col[i_cheap, 0] and col[i_cost, 0] > col[i_cost, 1]
    path = dijkstra_path(g, np.array([0.5, 0.2]), np.array([2.5, 1.5]))["path"]
    assert path_segments(path).shape == (len(path) - 1, 2, 3)
    out = tmp_path / "terrain.rrd"
    rec = rr.RecordingStream("terrain_test")
    rec.save(str(out))
    log_terrain_rerun(rec, g, cost, path)
    rec.flush()
    del rec
    assert out.stat().st_size > 1000
