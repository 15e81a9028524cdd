"""Foothold projection (doc 001 eq. 1) against an independent brute-force per-point loop; ellipse
geometry; footprint rasterisation and stance segmentation against loops."""

from __future__ import annotations

import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from terrainstudio.core.heightmap import Heightmap
from terrainstudio.labels.propagate import (
    PropagationConfig,
    _project_pairs,
    camera_from_world,
    circle_points,
    draw_ellipses,
    ellipse_from_points,
    project_points,
    rasterise_footprints,
    stance_footholds,
    visible,
)

K = np.array([[320.0, 0.0, 160.0], [0.0, 300.0, 120.0], [0.0, 0.0, 1.0]])
W, H = 320, 240


def _T_base_camera(pitch_down=0.4):
    # optical frame (x right, y down, z forward) looking forward along base x, tilted down
    R_opt = np.array([[0.0, 0.0, 1.0], [-1.0, 0.0, 0.0], [0.0, -1.0, 0.0]])  # columns: cam axes in base
    R = Rotation.from_euler("y", pitch_down).as_matrix() @ R_opt
    T = np.eye(4)
    T[:3, :3] = R
    T[:3, 3] = [0.3, 0.0, 0.5]
    return T


def _brute_force(points, poses, T_bc, K, w, h, depth, cfg):
    """Per image, per point: explicit 4x4 inverse with scipy rotations, pinhole division, rules."""
    B, P = len(poses), len(points)
    uv = np.zeros((B, P, 3, 2))
    z = np.zeros((B, P, 3))
    vis = np.zeros((B, P), bool)
    for b in range(B):
        x, y, zz, r, p, yaw = poses[b]
        T_wb = np.eye(4)
        T_wb[:3, :3] = Rotation.from_euler("ZYX", [yaw, p, r]).as_matrix()
        T_wb[:3, 3] = [x, y, zz]
        T_cw = np.linalg.inv(T_wb @ T_bc)
        for i in range(P):
            for s in range(3):
                pc = T_cw @ np.append(points[i, s], 1.0)
                z[b, i, s] = pc[2]
                q = K @ pc[:3]
                uv[b, i, s] = q[:2] / q[2]
            ok = all(z[b, i, s] > cfg.min_depth for s in range(3)) and z[b, i, 0] <= cfg.max_depth
            u0, v0 = uv[b, i, 0]
            ok = ok and -0.5 <= u0 < w - 0.5 and -0.5 <= v0 < h - 0.5
            if ok and depth is not None:
                d = depth[b, int(np.floor(v0 + 0.5)), int(np.floor(u0 + 0.5))]
                if np.isfinite(d) and d > 0:
                    ok = z[b, i, 0] <= d + cfg.occlusion_tol + cfg.occlusion_rel * d
                else:
                    ok = cfg.unknown_depth_visible
            vis[b, i] = ok
    return uv, z, vis


@pytest.fixture()
def scene():
    rng = np.random.default_rng(1)
    P, B = 60, 7
    centers = np.column_stack([rng.uniform(-2, 8, P), rng.uniform(-4, 4, P), rng.uniform(-0.2, 0.2, P)])
    yaw = rng.uniform(-np.pi, np.pi, P)
    ax = np.column_stack([np.cos(yaw), np.sin(yaw), np.zeros(P)])
    ay = np.column_stack([-np.sin(yaw), np.cos(yaw), np.zeros(P)])
    pts = circle_points(centers, ax, ay, 0.15)
    poses = np.column_stack([rng.uniform(-1, 1, B), rng.uniform(-1, 1, B), rng.uniform(-0.1, 0.1, B),
                             rng.uniform(-0.1, 0.1, B), rng.uniform(-0.1, 0.1, B), rng.uniform(-0.6, 0.6, B)])
    depth = rng.uniform(0.5, 12.0, (B, H, W)).astype(np.float32)
    depth[:, :, : W // 4] = np.nan  # unknown depth on the left quarter
    return pts, poses, depth


def test_projection_matches_brute_force(scene):
    pts, poses, depth = scene
    cfg = PropagationConfig(max_depth=9.0)
    T_bc = _T_base_camera()
    T_cw = camera_from_world(poses, T_bc)
    uv, z = project_points(pts, T_cw, K)
    ref_uv, ref_z, ref_vis = _brute_force(pts, poses, T_bc, K, W, H, depth, cfg)
    front = ref_z > 1e-6
    np.testing.assert_allclose(z, ref_z, atol=1e-9)
    np.testing.assert_allclose(uv[front], ref_uv[front], rtol=1e-9, atol=1e-7)
    vis = visible(uv, z, W, H, cfg, depth)
    assert ref_vis.sum() > 10 and (~ref_vis).sum() > 10  # both outcomes are exercised
    np.testing.assert_array_equal(vis, ref_vis)
    # the pairwise path used by propagate() gives the same numbers
    b, p = np.nonzero(np.ones(z.shape[:2], bool))
    uv2, z2 = _project_pairs(pts, T_cw, K, b, p)
    np.testing.assert_allclose(uv2.reshape(uv.shape)[front], uv[front], atol=1e-9)
    np.testing.assert_allclose(z2.reshape(z.shape), z, atol=1e-9)


def test_visibility_rules_individually():
    cfg = PropagationConfig(max_depth=5.0, occlusion_tol=0.1, occlusion_rel=0.0, unknown_depth_visible=True)
    # one image, identity camera at the origin looking along world +z
    T_cw = np.eye(4)[None]
    pts = np.array([
        [[0, 0, 2.0], [0.1, 0, 2.0], [0, 0.1, 2.0]],  # visible
        [[0, 0, -2.0], [0.1, 0, -2.0], [0, 0.1, -2.0]],  # behind
        [[0, 0, 6.0], [0.1, 0, 6.0], [0, 0.1, 6.0]],  # beyond max_depth
        [[5, 0, 2.0], [5.1, 0, 2.0], [5, 0.1, 2.0]],  # outside the image
        [[0.2, 0, 3.0], [0.3, 0, 3.0], [0.2, 0.1, 3.0]],  # occluded by depth 2.0 at its pixel
    ])
    uv, z = project_points(pts, T_cw, K)
    depth = np.full((1, H, W), np.nan, np.float32)
    u4, v4 = np.floor(uv[0, 4, 0] + 0.5).astype(int)
    depth[0, v4, u4] = 2.0
    assert visible(uv, z, W, H, cfg, depth)[0].tolist() == [True, False, False, False, False]
    # by default a foothold whose pixel has no depth is not counted as visible
    strict = PropagationConfig(max_depth=5.0, occlusion_tol=0.1, occlusion_rel=0.0)
    assert visible(uv, z, W, H, strict, depth)[0].tolist() == [False, False, False, False, False]
    assert visible(uv, z, W, H, PropagationConfig(max_depth=5.0, use_depth=False), depth)[0].tolist() == [
        True, False, False, False, True]


def test_ellipse_from_conjugate_diameters():
    rng = np.random.default_rng(3)
    c = rng.uniform(0, 100, (50, 2))
    a = rng.normal(0, 10, (50, 2))
    b = rng.normal(0, 10, (50, 2))
    uv = np.stack([c, c + a, c + b], 1)
    center, axes, angle = ellipse_from_points(uv)
    np.testing.assert_allclose(center, c)
    assert np.all(axes[:, 0] >= axes[:, 1])
    th = np.radians(angle)
    for t in np.linspace(0, 2 * np.pi, 17):
        q = c + a * np.cos(t) + b * np.sin(t) - center  # points of the parametrised ellipse
        x = q[:, 0] * np.cos(th) + q[:, 1] * np.sin(th)
        y = -q[:, 0] * np.sin(th) + q[:, 1] * np.cos(th)
        np.testing.assert_allclose((x / axes[:, 0]) ** 2 + (y / axes[:, 1]) ** 2, 1.0, rtol=1e-8)
    # a circle seen head-on stays a circle of the right radius
    uv = np.array([[[10.0, 10.0], [15.0, 10.0], [10.0, 15.0]]])
    _, axes, _ = ellipse_from_points(uv)
    np.testing.assert_allclose(axes, [[5.0, 5.0]])


def test_draw_ellipses_matches_pixel_test_and_depth_order():
    mask = np.zeros((100, 120), np.uint8)
    center = np.array([[40.0, 50.0], [60.0, 50.0]])
    axes = np.array([[20.0, 10.0], [20.0, 10.0]])
    angle = np.array([30.0, 30.0])
    draw_ellipses(mask, center, axes, angle, np.array([2, 5]), depth=np.array([1.0, 3.0]))
    # the nearer one (class 2, depth 1) is drawn last and covers the overlap
    assert mask[50, 50] == 2
    yy, xx = np.mgrid[0:100, 0:120]
    th = np.radians(30.0)
    q = np.stack([xx - 40.0, yy - 50.0], -1)
    x = q[..., 0] * np.cos(th) + q[..., 1] * np.sin(th)
    y = -q[..., 0] * np.sin(th) + q[..., 1] * np.cos(th)
    inside = (x / 20) ** 2 + (y / 10) ** 2 <= 1
    drawn = mask == 2
    iou = (inside & drawn).sum() / (inside | drawn).sum()
    assert iou > 0.93


def test_rasterise_footprints_against_loop():
    hm = Heightmap.unknown((40, 30), 0.1, (1.0, -0.5))
    hm.layers["label"] = np.zeros(hm.shape, np.uint8)
    rng = np.random.default_rng(2)
    xy = np.column_stack([rng.uniform(-1.2, 3.2, 25), rng.uniform(-2.2, 1.2, 25)])
    cls = rng.integers(1, 6, 25).astype(np.uint8)
    rasterise_footprints(hm, xy, cls, radius=0.17)
    ref = np.zeros(hm.shape, np.uint8)
    X, Y = hm.cell_centers()
    for p in range(25):
        for i in range(hm.shape[0]):
            for j in range(hm.shape[1]):
                x0, x1, y0, y1 = X[i, j] - 0.05, X[i, j] + 0.05, Y[i, j] - 0.05, Y[i, j] + 0.05
                contains = x0 <= xy[p, 0] < x1 and y0 <= xy[p, 1] < y1
                if np.hypot(X[i, j] - xy[p, 0], Y[i, j] - xy[p, 1]) <= 0.17 or contains:
                    ref[i, j] = cls[p]
    # ties on a cell boundary can differ by float rounding: allow a handful of cells
    assert (hm.layers["label"] != ref).sum() <= 2
    assert (ref > 0).sum() > 50


def test_stance_footholds_against_loop():
    rng = np.random.default_rng(5)
    N, F = 120, 4
    contact = rng.random((N, F)) < 0.6
    pos = rng.normal(size=(N, F, 3))
    poses = np.zeros((N, 6))
    poses[:, 5] = np.linspace(0, 1, N)
    fc = np.zeros(N, np.uint8)
    fc[20:] = 3
    fc[70:] = 4
    fh = stance_footholds(contact, pos, poses, fc)
    ref = []
    for f in range(F):
        k = 0
        while k < N:
            if contact[k, f]:
                e = k
                while e < N and contact[e, f]:
                    e += 1
                mid = (k + e - 1) // 2
                if fc[mid] > 0:
                    ref.append((f, mid, fc[mid]))
                k = e
            else:
                k += 1
    got = sorted(zip(fh.source.tolist(), fh.frame.tolist(), fh.class_id.tolist()))
    assert got == sorted(ref)
    i = 0
    np.testing.assert_allclose(fh.center[i], pos[fh.frame[i], fh.source[i]])
    np.testing.assert_allclose(fh.axis_x[i], [np.cos(poses[fh.frame[i], 5]), np.sin(poses[fh.frame[i], 5]), 0], atol=1e-12)
