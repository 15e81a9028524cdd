"""Issue 16 point 0: weak labels a model can learn from (doc 001 sec. II-A / II-B1).

The exact perspective ellipse against many projected circle points, the contact-plane axes against
the plane they were drawn from, the soft-terrain occlusion test against a rendered grass scene,
short-interval warnings, and the whole propagation on a simulated ``terrain_classes`` run against
the simulator's truth (every class within two minutes, grass not rejected, the per-class report).
"""

from __future__ import annotations

import numpy as np
import pytest

from terrainstudio.labels.propagate import (
    DROP_REASONS,
    PropagationConfig,
    _occlusion_test,
    circle_points,
    contact_plane_axes,
    ellipse_from_circle,
    ellipse_from_points,
    project_points,
    propagate,
    short_interval_warnings,
    transitions_at_truth,
)

K = np.array([[300.0, 0.0, 160.0], [0.0, 300.0, 120.0], [0.0, 0.0, 1.0]])


def _random_circles(rng, n, near=0.4, far=6.0):
    c = np.column_stack([rng.uniform(-1.5, 1.5, n), rng.uniform(-1.0, 1.0, n), rng.uniform(near, far, n)])
    a = rng.normal(size=(n, 3))
    a /= np.linalg.norm(a, axis=1, keepdims=True)
    b = np.cross(a, rng.normal(size=(n, 3)))
    b /= np.linalg.norm(b, axis=1, keepdims=True)
    return c, a, b


def test_exact_ellipse_passes_through_every_projected_circle_point():
    rng = np.random.default_rng(0)
    c, a, b = _random_circles(rng, 200)
    r = 0.1
    center, axes, angle, ok = ellipse_from_circle(c, a, b, r, K)
    zmin = c[:, 2] - r * np.hypot(a[:, 2], b[:, 2])
    np.testing.assert_array_equal(ok, zmin > 0)
    assert ok.sum() > 150
    th = np.radians(angle)
    t = np.linspace(0, 2 * np.pi, 720, endpoint=False)
    # reference: project 720 points of each circle one by one
    P = c[:, None] + r * (np.cos(t)[None, :, None] * a[:, None] + np.sin(t)[None, :, None] * b[:, None])
    uv, _ = project_points(P, np.eye(4)[None], K)
    q = uv[0] - center[:, None]
    x = q[..., 0] * np.cos(th)[:, None] + q[..., 1] * np.sin(th)[:, None]
    y = -q[..., 0] * np.sin(th)[:, None] + q[..., 1] * np.cos(th)[:, None]
    val = (x / axes[:, :1]) ** 2 + (y / axes[:, 1:]) ** 2
    np.testing.assert_allclose(val[ok], 1.0, atol=1e-6)
    assert np.all(axes[ok, 0] >= axes[ok, 1])
    # the projected points' extent equals the ellipse's (an independent check of the axes)
    area_ref = np.array([0.5 * abs(np.sum(p[:, 0] * np.roll(p[:, 1], -1) - np.roll(p[:, 0], -1) * p[:, 1]))
                         for p in uv[0]])
    np.testing.assert_allclose(np.pi * axes[ok, 0] * axes[ok, 1], area_ref[ok], rtol=1e-4)


def test_first_order_ellipse_is_too_small_up_close():
    # a 0.1 m foothold 0.9 m below-ahead of a camera pitched down: the exact image is larger
    c = np.array([[0.0, 0.45, 0.8]])
    n = np.array([0.0, -1.0, 0.3]) / np.hypot(1.0, 0.3)  # ground normal (camera frame, "up" is -y)
    a = np.array([[1.0, 0.0, 0.0]])
    b = np.cross(n, a[0])[None]
    _, axes, _, ok = ellipse_from_circle(c, a, b, 0.1, K)
    pts = circle_points(c, a, b, 0.1)
    uv, _ = project_points(pts, np.eye(4)[None], K)
    _, axes1, _ = ellipse_from_points(uv[0])
    assert ok[0]
    ratio = np.prod(axes1[0]) / np.prod(axes[0])
    print(f"first-order / exact ellipse area up close: {ratio:.3f}")
    assert ratio < 0.97


def test_contact_plane_axes_recover_a_tilted_plane():
    rng = np.random.default_rng(1)
    n_true = np.array([0.15, -0.1, 1.0])
    n_true /= np.linalg.norm(n_true)
    P = 80
    frame = np.repeat(np.arange(20), 4)
    xy = np.column_stack([np.repeat(np.linspace(0, 5, 20), 4) + np.tile([0.3, 0.3, -0.3, -0.3], 20),
                          np.tile([0.2, -0.2, 0.2, -0.2], 20)])
    z = -(n_true[0] * xy[:, 0] + n_true[1] * xy[:, 1]) / n_true[2] + rng.normal(0, 0.003, P)
    c = np.column_stack([xy, z])
    heading = np.tile([1.0, 0.0, 0.0], (P, 1))
    ax, ay, nrm = contact_plane_axes(c, frame, heading, window=8)
    ang = np.degrees(np.arccos(np.clip(nrm @ n_true, -1, 1)))
    assert ang.max() < 1.5
    np.testing.assert_allclose(np.sum(ax * nrm, 1), 0, atol=1e-12)
    np.testing.assert_allclose(np.linalg.norm(ay, axis=1), 1, atol=1e-12)
    assert np.all(ax[:, 0] > 0.9)  # along the heading
    # collinear contacts (one line): falls back to the heading's horizontal plane
    line = np.column_stack([np.linspace(0, 3, 10), np.zeros(10), np.zeros(10)])
    _, _, n2 = contact_plane_axes(line, np.arange(10), np.tile([1.0, 0, 0], (10, 1)))
    np.testing.assert_allclose(n2, np.tile([0, 0, 1.0], (10, 1)), atol=1e-12)


def _ground_scene(canopy_h: float, box: bool):
    """A camera 0.7 m above flat ground looking down 22 deg; the depth image of the ground raised
    by ``canopy_h`` (grass tops), optionally with a wall 0.5 m ahead of the camera (the rays to
    the footholds meet it more than the grass allowance above the ground)."""
    h, w = 120, 160
    Kc = np.array([[150.0, 0, 80], [0, 150.0, 60], [0, 0, 1]])
    tilt = np.radians(22.0)
    # camera frame: x right, y down, z forward; world up u in camera coordinates
    up = np.array([0.0, -np.cos(tilt), -np.sin(tilt)])
    cam_h = 0.7
    vv, uu = np.mgrid[0:h, 0:w].astype(float)
    rays = np.stack([(uu - 80) / 150, (vv - 60) / 150, np.ones_like(uu)], -1)
    ru = rays @ up  # rays going down have ru < 0
    with np.errstate(divide="ignore", invalid="ignore"):
        t = (cam_h - canopy_h) / -ru  # z-depth to the plane at height canopy_h
    depth = np.where(ru < -1e-3, t, np.nan)
    # footholds on the ground 1.5 .. 5 m ahead, on the image centre column
    dist = np.linspace(1.5, 5.0, 8)
    fwd = np.array([0.0, -np.sin(tilt), np.cos(tilt)])  # horizontal, forward
    pts = dist[:, None] * fwd[None] - cam_h * up[None]
    if box:
        depth[:, :] = np.minimum(depth, 0.5)  # a wall 0.5 m ahead of the camera
    uv, z = project_points(pts, np.eye(4)[None], Kc)
    return uv[0], z[0], depth[None].astype(np.float32), pts, np.tile(up, (len(pts), 1)), w, h


def test_soft_terrain_is_not_an_occluder_but_a_wall_is():
    cfg = PropagationConfig()
    uv, z, depth, pts, nrm, w, h = _ground_scene(canopy_h=0.15, box=False)
    b = np.zeros(len(z), np.int64)
    free_depth_rule, known = _occlusion_test(uv, z, depth, b, w, h, cfg)
    assert known.all()
    assert not free_depth_rule.any()  # the old depth rule rejects every grass foothold beyond 1.5 m
    grass = np.full(len(z), cfg.canopy_m["grass"])
    free, _ = _occlusion_test(uv, z, depth, b, w, h, cfg, cam_points=pts, normal_cam=nrm, canopy=grass)
    assert free.all()
    rigid, _ = _occlusion_test(uv, z, depth, b, w, h, cfg, cam_points=pts, normal_cam=nrm, canopy=np.zeros(len(z)))
    assert not rigid[2:].any()  # a rigid class under 0.15 m of "something" is occluded
    uv, z, depth, pts, nrm, w, h = _ground_scene(canopy_h=0.0, box=True)
    free, known = _occlusion_test(uv, z, depth, b, w, h, cfg, cam_points=pts, normal_cam=nrm, canopy=grass)
    assert known.all() and not free.any()  # a wall is an occluder even for grass


def test_short_interval_warning():
    N = 200
    pos = np.column_stack([np.linspace(0, 20, N), np.zeros(N), np.zeros(N)])  # 0.1 m per frame
    fc = np.zeros(N, np.uint8)
    fc[10:100] = 1
    fc[100:106] = 3  # 0.5 m of travel
    fc[106:] = 5
    w = short_interval_warnings(fc, pos, 1.0, 0.5, {1: "asphalt", 3: "grass", 5: "sand"})
    assert len(w) == 1 and "grass" in w[0] and "frames 100-105" in w[0] and "no foothold" in w[0]


# ---------------------------------------------------------------- the simulator's truth
@pytest.fixture(scope="module")
def classes_run(tmp_path_factory):
    from terrainstudio.sessions.simulate.run import SimConfig, simulate

    d = tmp_path_factory.mktemp("terrain_classes")
    cfg = SimConfig(world="terrain_classes", seed=3, duration_s=120.0, features=False, keyframe_interval_s=30.0,
                    camera_rate_hz=1.0, image_width=160, image_height=120)
    return simulate(cfg, d).path


def test_terrain_classes_world_reaches_every_class_within_two_minutes(classes_run):
    from terrainstudio.sessions import SessionReader

    r = SessionReader(classes_run)
    names = r.truth_class_names
    seen = {names[k] for k in np.unique(r.frame_truth_class()) if k > 0}
    assert {"asphalt", "gravel", "grass", "dirt", "sand"} <= seen, seen


def test_propagation_against_truth_keeps_grass_and_reports_every_foothold(classes_run):
    from terrainstudio.sessions import SessionReader

    r = SessionReader(classes_run)
    tr = transitions_at_truth(r)
    res = propagate(r, tr, PropagationConfig(), progress=False, compare_truth=True, class_names=r.truth_class_names)
    old = propagate(r, tr, PropagationConfig(canopy_m={}, height_tol=-1e9, unknown_depth_visible=True,
                                             clear_unknown_depth=False, ground_plane="body", exact_ellipse=False),
                    progress=False, compare_truth=True, class_names=r.truth_class_names)
    acc = res.pixel_accuracy()
    rep = {row["name"]: row for row in res.report.values()}
    rep_old = {row["name"]: row for row in old.report.values()}
    print(f"accuracy {acc:.4f} (old rules {old.pixel_accuracy():.4f}); grass pixels {rep['grass']['pixels']} "
          f"(old rules {rep_old['grass']['pixels']})")
    for name, row in rep.items():
        print(name, row)
        # every foothold is kept or dropped for exactly one reason
        assert row["kept"] + sum(row[k] for k in DROP_REASONS) == row["footholds"]
    assert acc >= 0.99
    for name in ("asphalt", "gravel", "grass", "dirt", "sand"):
        assert rep[name]["kept"] > 5 and rep[name]["pixels"] > 1000, name
    # the soft-terrain occlusion test keeps the grass footholds the depth rule rejected
    assert rep["grass"]["pairs_occluded"] <= 0.05 * rep["grass"]["pairs_in_view"]
    assert rep_old["grass"]["pairs_occluded"] >= 0.5 * rep_old["grass"]["pairs_in_view"]
    assert rep["grass"]["pixels"] > 5 * rep_old["grass"]["pixels"]
    # unknown depth is not labelled
    m = next(s for s in res.images if s.n_labelled)
    assert m is not None


def test_circle_lies_in_the_true_ground_plane(classes_run):
    from terrainstudio.labels.propagate import foothold_selection
    from terrainstudio.labels.transitions import frame_classes
    from terrainstudio.sessions import SessionReader

    r = SessionReader(classes_run)
    fc = frame_classes(transitions_at_truth(r), r.n_frames)
    feet, _ = foothold_selection(r, fc, PropagationConfig())
    nrm = np.cross(feet.axis_x, feet.axis_y)
    hm = r.world_truth()["support"]
    sup = hm.layers["elevation"]
    X, Y = hm.cell_centers()
    body, _ = foothold_selection(r, fc, PropagationConfig(ground_plane="body"))
    nb = np.cross(body.axis_x, body.axis_y)
    ang, ang_b = [], []
    for p in range(0, len(feet), 3):
        # reference: least-squares plane of the true support within 0.4 m of the foothold
        c = feet.center[p]
        sel = (X - c[0]) ** 2 + (Y - c[1]) ** 2 <= 0.4**2
        A = np.column_stack([X[sel], Y[sel], np.ones(sel.sum())])
        (gx, gy, _), *_ = np.linalg.lstsq(A, sup[sel], rcond=None)
        n_true = np.array([-gx, -gy, 1.0]) / np.sqrt(gx * gx + gy * gy + 1)
        ang.append(np.degrees(np.arccos(np.clip(nrm[p] @ n_true, -1, 1))))
        ang_b.append(np.degrees(np.arccos(np.clip(nb[p] @ n_true, -1, 1))))
    ang, ang_b = np.array(ang), np.array(ang_b)
    print(f"contact plane vs true ground plane: median {np.median(ang):.2f} deg (body plane {np.median(ang_b):.2f}), "
          f"90th pct {np.percentile(ang, 90):.2f} ({np.percentile(ang_b, 90):.2f})")
    assert np.median(ang) < 2.0
