"""Sessions without cameras, truth, lidar or keyframes (what the importers write for a DEM raster,
or for a bag without point clouds) through every session route: no 500s, clear 4xx for what
cannot be computed, and a 3D scene that shows what there is (robot, trajectory)."""

from __future__ import annotations

import time

import numpy as np
import pytest
from fastapi.testclient import TestClient
from PIL import Image

from terrainstudio.infer.metrics import table_i
from terrainstudio.sessions import SessionReader, SessionWriter
from terrainstudio.sessions.importers import import_dem


def _bare_session(out, name="bare", n=40):
    """Frames only (pose, odometry, IMU): like a bag import without point clouds or images."""
    with SessionWriter(out, name, "tracked_flippers") as w:
        t = np.arange(n, dtype=np.int64) * 100_000_000
        pose = np.zeros((n, 6))
        pose[:, 0] = np.linspace(0.0, 4.0, n)
        pose[:, 5] = 0.1
        w.set_frames(t, pose, odom=pose + 0.01, imu=np.zeros((n, 6)))
    return out / name


@pytest.fixture(scope="module")
def data_dir(tmp_path_factory):
    d = tmp_path_factory.mktemp("imported")
    _bare_session(d)
    png = d.parent / "steps_50cm.png"  # an 8-bit elevation export: '_<N>cm' gives the height range
    img = np.zeros((40, 30), np.uint8)
    img[:, 10:] = 128
    img[:, 20:] = 255
    img[0:3, 0:3] = 0  # unknown corner
    Image.fromarray(img).save(png)
    import_dem(png, d, resolution=0.05)
    return d


@pytest.fixture(scope="module")
def client(data_dir):
    from terrainstudio.server import create_app

    app = create_app(data_dir, start_viser=False)
    with TestClient(app, raise_server_exceptions=False) as c:
        yield c


def test_table_i_of_a_session_without_keyframes(data_dir):
    """Was IndexError ('index -1 is out of bounds for axis 0 with size 0')."""
    r = SessionReader(data_dir / "bare")
    assert len(r.keyframe_indices) == 0
    t = table_i(r, {}, {})
    assert t["n_keyframes"] == 0 and t["columns"] == []
    # a pose result cannot exist without maps, but a fabricated one is ignored, not an error
    pr = {"roll": np.zeros(r.n_frames), "pitch": np.zeros(r.n_frames), "z": np.zeros(r.n_frames),
          "done": np.ones(r.n_frames, bool)}
    t = table_i(r, {}, {"li": pr})
    assert t["blocks"]["all"]["roll"]["li"] is None and t["counts"]["all"]["li"]["frames"] == 0


@pytest.mark.parametrize("sid", ["bare", "steps_50cm"])
def test_every_session_route_answers(client, sid):
    s = client.get(f"/api/sessions/{sid}")
    assert s.status_code == 200, s.text
    info = s.json()
    assert info["cameras"] == [] and info["sensors"]["lidar_scans"] == 0
    n = info["n_frames"]
    sig = client.get(f"/api/sessions/{sid}/signals")
    assert sig.status_code == 200 and len(sig.json()["t_s"]) == n and sig.json()["power"] is None
    fr = client.get(f"/api/sessions/{sid}/frames/{n - 1}")
    assert fr.status_code == 200, fr.text
    assert fr.json()["cameras"] == {}
    assert client.get(f"/api/sessions/{sid}/frames/{n}").status_code == 404
    res = client.get(f"/api/sessions/{sid}/results")
    assert res.status_code == 200, res.text
    cell = client.get(f"/api/sessions/{sid}/cell", params={"frame": 0, "x": 0.3, "y": 0.2})
    assert cell.status_code == 200, cell.text
    assert client.get(f"/api/sessions/{sid}/cameras/front/frames/0").status_code == 404
    lab = client.get(f"/api/sessions/{sid}/labels")
    assert lab.status_code == 200 and lab.json()["n_frames"] == n
    assert client.get(f"/api/sessions/{sid}/labels/map").status_code == 404  # none propagated yet
    page = client.get(f"/session/{sid}")
    assert page.status_code == 200 and "app.js" in page.text


def test_session_without_keyframes_has_no_maps(client):
    fr = client.get("/api/sessions/bare/frames/3").json()
    assert fr["keyframe"] is None and fr["keyframe_frame"] is None
    cell = client.get("/api/sessions/bare/cell", params={"frame": 3, "x": 1.0, "y": 0.0}).json()
    assert cell["maps"] == {} and cell["keyframe"] is None
    t = client.get("/api/sessions/bare/results").json()["table"]
    assert t["n_keyframes"] == 0 and t["columns"] == []


@pytest.mark.parametrize("method,params", [("li", {}), ("pose", {"map": "ground_truth"}), ("pose", {"map": "li"})])
def test_jobs_on_a_session_without_keyframes_are_refused(client, method, params):
    r = client.post("/api/jobs", json={"session_id": "bare", "method": method, "frames": "all", "params": params})
    assert r.status_code == 422, r.text
    assert "keyframe" in r.json()["detail"]


def test_dem_session_cell_li_and_pose(client, data_dir):
    r = SessionReader(data_dir / "steps_50cm")
    hm = r.ground_truth_heightmap(0)
    # the cell report at a known cell of the raster (world = robot-centric at the identity pose)
    i, j = 20, 25
    x, y = hm.cell_to_world(np.array([i]), np.array([j]))[0]
    cell = client.get("/api/sessions/steps_50cm/cell", params={"frame": 0, "x": x, "y": y}).json()
    g = cell["maps"]["ground_truth"]
    assert (g["i"], g["j"]) == (i, j)
    assert g["layers"]["elevation"] == pytest.approx(float(hm.elevation[i, j]), abs=1e-6)
    job = client.post("/api/jobs", json={"session_id": "steps_50cm", "method": "pose", "frames": 0, "params": {"map": "li"}})
    assert job.status_code == 202, job.text
    jid = job.json()["id"]
    t0 = time.time()
    while client.get(f"/api/jobs/{jid}").json()["status"] in ("queued", "running"):
        assert time.time() - t0 < 120
        time.sleep(0.2)
    assert client.get(f"/api/jobs/{jid}").json()["status"] == "done"
    t = client.get("/api/sessions/steps_50cm/results").json()["table"]
    assert "li" in t["columns"] and t["blocks"]["all"]["roll"]["li"] is not None


def test_scene_of_a_session_without_keyframes(data_dir):
    """The tab scene shows the robot and the trajectory, no maps, and answers a pick with None."""
    import viser

    from terrainstudio.viz.scene import TabScene, ViewState

    srv = viser.ViserServer(host="127.0.0.1", port=0, verbose=False)
    try:
        r = SessionReader(data_dir / "bare")
        ts = TabScene(srv.scene)
        st = ViewState(session_id="bare", frame=7)
        s = ts.apply(st, r, r.robot(), solve_now=True)
        assert s["keyframe"] is None and s["maps"] == {} and s["solver"] is None
        np.testing.assert_allclose(s["robot"]["position"], r.poses[7][:3])
        assert s["robot"]["map"] is None and s["robot"]["n_collision"] == 0
        assert s["labels"] == {"available": False}
        assert ts.prefetch(st, r) == 0
        assert ts.pick([1.0, 0.0, 10.0], [0.0, 0.0, -1.0]) is None
    finally:
        srv.stop()


@pytest.fixture(scope="module")
def real_dir(realdata, tmp_path_factory):
    """The real imports: the realStairs elevation export and the Husky bag (no point clouds in it:
    a session without keyframes, cameras or lidar)."""
    from terrainstudio.sessions.importers import BagImportConfig, import_bag

    d = tmp_path_factory.mktemp("real_imports")
    import_dem(realdata / "elevation_png" / "realStairs_125cm.png", d, resolution=0.05)
    import_bag(realdata / "ros1_bag_husky" / "test1.bag", d, BagImportConfig(imu_mount_rpy=(1.5708, 0.0, -1.5708)))
    return d


def test_real_imports_open_without_errors(real_dir):
    from terrainstudio.server import create_app

    app = create_app(real_dir, start_viser=False)
    with TestClient(app, raise_server_exceptions=False) as c:
        body = c.get("/api/sessions").json()
        assert body["invalid"] == [], body["invalid"]
        ids = sorted(s["id"] for s in body["sessions"])
        assert len(ids) == 2
        for sid in ids:
            info = c.get(f"/api/sessions/{sid}").json()
            n = info["n_frames"]
            for path in ("", "/signals", "/frames/0", f"/frames/{n - 1}", "/results", "/labels",
                         "/cell?frame=0&x=0.1&y=0.1"):
                r = c.get(f"/api/sessions/{sid}{path}")
                assert r.status_code == 200, (sid, path, r.text[:300])
