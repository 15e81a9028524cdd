"""The per-tab viser scene without a browser: placement, robot collision flags against a brute-force
check, picking against an analytic ray, bilinear sampling against the core sampler, tab state rules."""

from __future__ import annotations

import numpy as np
import pytest
import torch

from terrainstudio.core import Heightmap, sample_bilinear
from terrainstudio.sessions import SessionReader
from terrainstudio.viz.scene_data import (
    FrameMaps,
    PlacedMap,
    clearance_flags,
    grid_faces,
    heightmap_mesh,
    intersect_ray_mesh,
    relative_pose,
    robot_points_world,
    sample_bilinear_points,
)


@pytest.fixture(scope="module")
def session(small_session):
    return small_session


def test_bilinear_points_matches_core_sampler():
    rng = np.random.default_rng(1)
    h = rng.normal(size=(12, 9)).astype(np.float32)
    h[rng.random(h.shape) < 0.25] = np.nan
    uv = rng.uniform(-1.0, 12.0, size=(500, 2))
    ref = sample_bilinear(torch.from_numpy(h.astype(np.float64))[None], torch.from_numpy(uv)[None])[0].numpy()
    np.testing.assert_allclose(sample_bilinear_points(h, uv), ref, equal_nan=True, atol=1e-9)


def test_mesh_leaves_holes_out():
    hm = Heightmap.zeros((4, 5), 0.5)
    hm.layers["elevation"][1, 1] = np.nan
    v, f, known = heightmap_mesh(hm)
    assert len(grid_faces(4, 5)) == 2 * 3 * 4
    assert not known[1 * 5 + 1]
    assert not np.any(f == 1 * 5 + 1) and len(f) == 24 - 6  # the six triangles around the hole go
    np.testing.assert_allclose(v[:, :2].reshape(4, 5, 2)[..., 0], hm.cell_centers()[0])


def test_relative_pose_round_trip():
    ref = np.array([3.0, -2.0, 1.0, 0.1, 0.2, 0.7])
    p = np.array([[4.0, -1.0, 1.5, 0.0, 0.0, 0.9]])
    rel = relative_pose(p, ref)[0]
    c, s = np.cos(0.7), np.sin(0.7)
    back = np.array([c * rel[0] - s * rel[1], s * rel[0] + c * rel[1]]) + ref[:2]
    np.testing.assert_allclose(back, p[0, :2])
    assert rel[2] == pytest.approx(0.5) and rel[5] == pytest.approx(0.2)


def test_clearance_flags_brute_force():
    # a tilted plane z = 0.1 x + 1 placed at (2, 1, 0.5) with yaw 0.3
    hm = Heightmap.from_function(lambda X, Y: 0.1 * X + 1.0, (40, 40), 0.1, frame="base_link")
    pm = PlacedMap("ground_truth", "gt", hm, np.array([2.0, 1.0, 0.5]), 0.3)
    rng = np.random.default_rng(0)
    pts = np.column_stack([rng.uniform(0.5, 3.5, 200), rng.uniform(-0.5, 2.5, 200), rng.uniform(1.2, 1.9, 200)])
    fl = clearance_flags(pts, pm, tol=0.05)
    c, s = np.cos(0.3), np.sin(0.3)
    lx = c * (pts[:, 0] - 2.0) + s * (pts[:, 1] - 1.0)  # world -> map x
    h = 0.1 * lx + 1.0 + 0.5
    clear = pts[:, 2] - h
    np.testing.assert_allclose(fl["clearance"], clear, atol=1e-5)  # float32 map
    np.testing.assert_array_equal(fl["collision"], clear < -0.05)
    np.testing.assert_array_equal(fl["contact"], np.abs(clear) <= 0.05)


def test_ray_hits_flat_mesh_analytically():
    hm = Heightmap.zeros((20, 20), 0.1)
    v, f, _ = heightmap_mesh(hm)
    o, d = np.array([0.2, -0.3, 2.0]), np.array([0.1, 0.05, -1.0])
    t = intersect_ray_mesh(v, f, o, d)
    assert t == pytest.approx(2.0, abs=1e-5)  # z hits 0 after t = 2 (direction not normalised)
    assert intersect_ray_mesh(v, f, o, np.array([0.0, 0.0, 1.0])) is None


def test_tab_scene_shows_the_frame(session, viser_server):
    from terrainstudio.viz.scene import TabScene, ViewState

    r = SessionReader(session)
    robot = r.robot()
    ts = TabScene(viser_server.scene)
    st = ViewState(session_id="run", frame=13, show_solver=False)
    s = ts.apply(st, r, robot)
    kf = int(r.keyframe_for_frame(13))
    pose_kf = r.poses[int(r.keyframe_indices[kf])]
    assert s["frame"] == 13 and s["keyframe"] == kf
    np.testing.assert_allclose(s["maps"]["ground_truth"]["position"], pose_kf[:3])
    np.testing.assert_allclose(s["robot"]["position"], r.poses[13][:3])
    # the collision count equals a direct check of the robot's points against the map
    fm = FrameMaps.load(r, 13)
    world = robot_points_world(robot.points_at(r.joints[13]), r.poses[13])
    fl = clearance_flags(world, fm.maps["ground_truth"], st.contact_tol)
    assert s["robot"]["n_collision"] == int(fl["collision"].sum())
    assert s["robot"]["n_contact"] == int(fl["contact"].sum())
    # hiding a layer hides its node; a pick straight down reports that cell
    st.layers["input"].visible = False
    s = ts.apply(st, r, robot)
    assert s["maps"]["input"]["visible"] is False and s["maps"]["ground_truth"]["visible"] is True
    x, y = r.poses[13][:2]
    rep = ts.pick([x, y, 30.0], [0.0, 0.0, -1.0])
    assert rep is not None and rep["hit"]["map"] == "ground_truth"
    want = fm.maps["ground_truth"].sample_world(np.array([[x, y]]))[0]
    assert rep["hit"]["point"][2] == pytest.approx(want, abs=0.02)
    assert rep["maps"]["ground_truth"]["inside"]


def test_tab_state_validation(session):
    from terrainstudio.workspace import SessionCatalogue
    from terrainstudio.server.viewer import ViewerManager

    vm = ViewerManager(SessionCatalogue(session.parent))
    try:
        with pytest.raises(ValueError, match="tab id"):
            vm.set_state("x/../y", {"session_id": "run"})
        with pytest.raises(IndexError, match="frame"):
            vm.set_state("tab-0001", {"session_id": "run", "frame": 99})
        with pytest.raises(ValueError, match="unknown"):
            vm.set_state("tab-0001", {"session_id": "run", "zoom": 3})
        with pytest.raises(ValueError, match="opacity"):
            vm.set_state("tab-0001", {"session_id": "run", "layers": {"input": {"opacity": 2}}})
        a = vm.set_state("tab-0001", {"session_id": "run", "frame": 4})
        b = vm.set_state("tab-0002", {"session_id": "run", "frame": 9})
        assert (a.state.frame, b.state.frame) == (4, 9)
        assert vm.tab("tab-0001").state.frame == 4
    finally:
        vm.stop()
