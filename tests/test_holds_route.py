"""Doc 004 sec. IV route planner (learn/holds/route.py) on synthetic walls with known geometry."""

from __future__ import annotations

import numpy as np
import pytest

from terrainstudio.learn.holds.route import RouteConfig, backproject, msac_plane, plan_route

H, W = 480, 640
K = np.array([[525.0, 0, 319.5], [0, 525.0, 239.5], [0, 0, 1.0]])


def test_backproject_against_the_pinhole_model():
    # a pixel centre (c + 0.5, r + 0.5) at depth z: optical-frame x = (c - cx) z / fx, y = (r - cy) z / fy
    xy = np.array([[319.5 + 0.5, 239.5 + 0.5], [100.5, 50.5]])
    z = np.array([2.0, 3.0])
    P0 = backproject(xy, z, K, 0.0)
    assert np.allclose(P0[0], [2.0, 0.0, 0.0])
    x, y = (100 - 319.5) / 525 * 3.0, (50 - 239.5) / 525 * 3.0
    assert np.allclose(P0[1], [3.0, -x, -y])  # forward, left, up
    t = 0.4  # tilted up: forward / up rotate by the tilt about the left axis
    P = backproject(xy, z, K, t)
    R = np.array([[np.cos(t), 0, -np.sin(t)], [0, 1, 0], [np.sin(t), 0, np.cos(t)]])
    assert np.allclose(P, P0 @ R.T)


def test_msac_plane_recovers_a_plane_with_outliers():
    rng = np.random.default_rng(0)
    n = np.array([0.3, -0.2, 0.93])
    n /= np.linalg.norm(n)
    u = np.cross(n, [1, 0, 0])
    u /= np.linalg.norm(u)
    v = np.cross(n, u)
    P = 1.5 * n + rng.uniform(-2, 2, (400, 1)) * u + rng.uniform(-2, 2, (400, 1)) * v + rng.normal(0, 0.005, (400, 1)) * n
    P = np.concatenate([P, rng.uniform(-3, 3, (100, 3))])  # 20 % outliers
    nn, d = msac_plane(P)
    assert abs(abs(nn @ n) - 1) < 1e-3 and abs(abs(d) - 1.5) < 0.01


def _wall_scene(holds_px):
    """A vertical wall 2 m in front of a level camera: depth z = 2 m everywhere; predictions of foot
    and hand holds at ``holds_px`` (the same positions for both classes)."""
    depth = np.full((H, W), 2.0)
    n = len(holds_px)
    xy = np.asarray(holds_px, float).reshape(-1, 2)
    return {"prob": np.ones((n, 2)), "depth_valid": np.ones(n, bool), "foot_xy": xy, "hand_xy": xy,
            "size": np.full(n, 40)}, depth


def test_route_on_a_hold_wall_and_none_on_an_empty_wall():
    gx, gy = np.meshgrid(np.arange(40, 640, 60), np.arange(30, 480, 60))  # a hold every ~0.23 m
    pred, depth = _wall_scene(np.stack([gx.ravel(), gy.ravel()], 1) + 0.5)
    res = plan_route(pred, depth, K, 0.0)
    assert res["found"] and 0 < res["n_holds"] <= 60
    assert res["path"][0][1] > 400 and res["path"][-1][1] < 0.25 * H  # bottom -> above the goal line
    assert all(f > 0 for f in res["flex"])
    Hx = np.array([h["xyz"] for h in res["holds"]])
    for st in res["stances"]:  # every stance obeys the spacing rule; rear limbs stand on footholds
        pts = Hx[st]
        d = np.linalg.norm(pts[:, None] - pts[None], axis=-1)[np.triu_indices(4, 1)]
        assert (d >= 0.3 - 1e-9).all()
        assert all(res["holds"][h]["kind"] == "foot" for h in st[2:])
    n = np.array(res["plane_normal"])
    assert abs(abs(n[0]) - 1) < 1e-3  # the wall's plane faces the camera
    # an empty wall (doc 004 Fig. 7f): no holds, no route
    empty, depth = _wall_scene(np.zeros((0, 2)))
    r2 = plan_route(empty, depth, K, 0.0)
    assert not r2["found"] and "stance" in r2["reason"]
    # holds only in the lower half: the route cannot reach the goal line
    low = np.stack([gx.ravel(), gy.ravel()], 1)
    low = low[low[:, 1] > 300] + 0.5
    pred3, depth = _wall_scene(low)
    r3 = plan_route(pred3, depth, K, 0.0)
    assert not r3["found"]


def test_flex_is_the_fraction_of_reachable_poses():
    """Four holds exactly at the nominal shoulders of a body 0.2 m off the wall: reachable from most
    (height, yaw) poses; the same four holds 1.2 m apart: from none."""
    cfg = RouteConfig()
    pred, depth = _wall_scene(np.array([[320.5, 200.5], [420.5, 200.5], [320.5, 300.5], [420.5, 300.5]]))
    res = plan_route(pred, depth, K, 0.0, config=cfg)
    assert res["flex_max"] > 0.5
    far = np.array([[20.5, 20.5], [620.5, 20.5], [20.5, 460.5], [620.5, 460.5]])
    pred2, _ = _wall_scene(far)
    r2 = plan_route(pred2, depth, K, 0.0, config=cfg)
    assert r2["flex_max"] == 0.0 and not r2["found"]


def test_level_frame_back_to_the_optical_frame():
    from terrainstudio.workspace.holds_model import _level_to_optical

    rng = np.random.default_rng(1)
    xy = rng.uniform([0, 0], [W, H], (20, 2))
    z = rng.uniform(0.5, 5.0, 20)
    for tilt in (-0.7, 0.0, 0.45):
        O = _level_to_optical(backproject(xy, z, K, tilt), tilt)
        np.testing.assert_allclose(O[:, 2], z, atol=1e-12)
        np.testing.assert_allclose(O[:, 0], (xy[:, 0] - 0.5 - K[0, 2]) / K[0, 0] * z, atol=1e-12)
        np.testing.assert_allclose(O[:, 1], (xy[:, 1] - 0.5 - K[1, 2]) / K[1, 1] * z, atol=1e-12)
