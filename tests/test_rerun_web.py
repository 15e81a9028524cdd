"""The web app's rerun action: write a recording in the background, download it, serve it in a
local rerun web viewer bound to 127.0.0.1."""

from __future__ import annotations

import time
import urllib.request

import numpy as np
import pytest

pytest.importorskip("rerun")
from fastapi.testclient import TestClient  # noqa: E402
from rerun.chunk import RrdReader  # noqa: E402

from terrainstudio.testing.rerun_testdata import write_rerun_test_session  # noqa: E402


@pytest.fixture(scope="module")
def client(tmp_path_factory):
    from terrainstudio.server.app import create_app

    d = tmp_path_factory.mktemp("rerun_web")
    write_rerun_test_session(d, "run_a", n_frames=50, keyframe_every=10, image_every=5)
    app = create_app(d, start_viser=False)
    with TestClient(app) as c:
        c.data_dir = d
        yield c
        c.delete("/api/rerun/viewer")


def _wait(client, sid, timeout=60.0):
    t0 = time.monotonic()
    while time.monotonic() - t0 < timeout:
        st = client.get(f"/api/sessions/{sid}/rerun").json()
        if st["recording"] is None or st["recording"]["status"] in ("done", "failed", "cancelled"):
            return st
        time.sleep(0.1)
    raise AssertionError("recording did not finish")


def test_write_download_and_read_back(client):
    r = client.post("/api/sessions/run_a/rerun", json={"frames": "10:40"})
    assert r.status_code == 202, r.text
    assert r.json()["status"] in ("queued", "running") and r.json()["kind"] == "rerun"
    st = _wait(client, "run_a")
    assert st["recording"]["status"] == "done", st["recording"]["error"]
    assert st["recording"]["progress"] == 1.0
    assert st["recordings"][-1]["name"] == "run_a_10-40.rrd"
    f = client.get("/api/sessions/run_a/rerun/file")
    assert f.status_code == 200 and len(f.content) == st["recordings"][-1]["bytes"]
    path = client.data_dir / "dl.rrd"
    path.write_bytes(f.content)
    from terrainstudio.sessions.reader import SessionReader

    reader = SessionReader(client.data_dir / "run_a")
    frames = []
    for chunk in RrdReader(path).stream():
        if chunk.entity_path == "/world/robot" and not chunk.is_static:
            for row in chunk.to_record_batch().to_pylist():
                frames.append(row["frame"])
                np.testing.assert_allclose(row["Transform3D:translation"][0], np.asarray(reader.poses)[row["frame"], :3], atol=1e-5)
    assert sorted(frames) == list(range(10, 40))


def test_bad_requests(client):
    assert client.post("/api/sessions/run_a/rerun", json={"frames": "40:10"}).status_code == 422
    assert client.post("/api/sessions/run_a/rerun", json={"cameras": ["nope"]}).status_code == 422
    assert client.post("/api/sessions/run_a/rerun", json={"bogus": 1}).status_code == 422
    assert client.post("/api/sessions/..~etc/rerun", json={}).status_code == 400
    assert client.post("/api/sessions/nope/rerun", json={}).status_code == 404
    assert client.get("/api/sessions/run_a/rerun/file", params={"name": "../../labels.sqlite"}).status_code == 404


def test_viewer_binds_loopback_and_stops(client):
    import psutil

    _wait(client, "run_a")
    if not client.get("/api/sessions/run_a/rerun").json()["recordings"]:
        client.post("/api/sessions/run_a/rerun", json={"frames": "0:20"})
        _wait(client, "run_a")
    r = client.post("/api/sessions/run_a/rerun/viewer", json={})
    assert r.status_code == 200, r.text
    info = r.json()
    assert info["running"] and info["bind"] == "127.0.0.1"
    assert info["url"].startswith(f"http://127.0.0.1:{info['web_port']}/?url=rerun%2Bhttp%3A%2F%2F127.0.0.1%3A{info['grpc_port']}")
    listening = [c for c in psutil.Process(info["pid"]).net_connections(kind="tcp") if c.status == psutil.CONN_LISTEN]
    assert {c.laddr.port for c in listening} >= {info["web_port"], info["grpc_port"]}
    assert all(c.laddr.ip == "127.0.0.1" for c in listening)
    with urllib.request.urlopen(f"http://127.0.0.1:{info['web_port']}/", timeout=10) as resp:
        assert resp.status == 200
    assert client.get("/api/rerun/viewer").json()["running"]
    assert client.delete("/api/rerun/viewer").json() == {"stopped": True}
    assert not psutil.pid_exists(info["pid"]) or psutil.Process(info["pid"]).status() == psutil.STATUS_ZOMBIE
    assert client.get("/api/rerun/viewer").json() == {"running": False}
    assert client.delete("/api/rerun/viewer").json() == {"stopped": False}
