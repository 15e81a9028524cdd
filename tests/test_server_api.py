"""HTTP API of the server (FastAPI TestClient): sessions, frames, images, cells, jobs, errors, auth."""

from __future__ import annotations

import io
import json
import shutil

import numpy as np
import pytest
from fastapi.testclient import TestClient

from terrainstudio.sessions import SessionReader
from terrainstudio.testing.synthetic import make_synthetic_session


@pytest.fixture(scope="module")
def data_dir(tmp_path_factory):
    d = tmp_path_factory.mktemp("data")
    make_synthetic_session(d, "run_a", n_frames=24, n_keyframes=3, grid_shape=(64, 64), n_images=3,
                           image_size=(64, 48), lidar_points=64)
    (d / "site").mkdir()
    make_synthetic_session(d / "site", "run_b", n_frames=12, n_keyframes=2, grid_shape=(48, 48), n_images=2,
                           image_size=(32, 24), lidar_points=32, with_camera=True)
    # an invalid session: a manifest without the format marker
    (d / "broken").mkdir()
    (d / "broken" / "manifest.json").write_text("{}")
    # a session that validates at listing time would still fail at load: copy one, then break an array
    shutil.copytree(d / "run_a", d / "damaged")
    m = json.loads((d / "damaged" / "manifest.json").read_text())
    m["name"] = "damaged"
    (d / "damaged" / "manifest.json").write_text(json.dumps(m))
    for f in (d / "damaged" / "frames").glob("pose*.npy"):
        f.write_bytes(b"not an npy file")
    return d


@pytest.fixture(scope="module")
def client(data_dir):
    from terrainstudio.server import create_app

    app = create_app(data_dir, start_viser=False)
    with TestClient(app) as c:
        yield c


def test_health_lists_routers(client):
    h = client.get("/api/health").json()
    assert {"sessions", "jobs", "viewer"} <= set(h["routers"])
    assert h["token_required"] is False and h["viser_port"] is None


def test_session_list_valid_and_invalid(client):
    r = client.get("/api/sessions")
    assert r.status_code == 200
    body = r.json()
    ids = {s["id"] for s in body["sessions"]}
    assert {"run_a", "site/run_b"} <= ids
    row = next(s for s in body["sessions"] if s["id"] == "run_a")
    assert row["n_frames"] == 24 and row["n_keyframes"] == 3 and row["robot"] == "tracked_flippers"
    assert row["sensors"]["cameras"] and row["sensors"]["lidar_scans"] == 24
    bad = {b["id"]: b for b in body["invalid"]}
    assert "broken" in bad and bad["broken"]["problems"], body["invalid"]
    assert "damaged" in bad and bad["damaged"]["problems"]


def test_session_detail_and_nested_id(client, data_dir):
    d = client.get("/api/sessions/run_a").json()
    r = SessionReader(data_dir / "run_a")
    assert d["timestamps_ns"] == r.timestamps.tolist()
    assert d["keyframe_indices"] == np.asarray(r.keyframe_indices).tolist()
    nested = client.get("/api/sessions/site~run_b")
    assert nested.status_code == 200 and nested.json()["id"] == "site/run_b"


@pytest.mark.parametrize("bad", ["..~..~etc", ".hidden", "run_a~..~..", "a b", "%2e%2e"])
def test_session_id_escape_is_rejected(client, bad):
    r = client.get(f"/api/sessions/{bad}")
    assert r.status_code in (400, 404), r.text
    assert "detail" in r.json()


def test_unknown_session_is_404_json(client):
    r = client.get("/api/sessions/nope/signals")
    assert r.status_code == 404 and "nope" in r.json()["detail"]


def test_damaged_session_is_422_and_server_lives(client):
    r = client.get("/api/sessions/damaged")
    assert r.status_code == 422, r.text
    assert "damaged" in r.json()["detail"]
    assert client.get("/api/health").status_code == 200
    assert client.get("/api/sessions/run_a").status_code == 200


def test_frame_info_and_out_of_range(client, data_dir):
    r = SessionReader(data_dir / "run_a")
    f = client.get("/api/sessions/run_a/frames/10").json()
    assert f["frame"] == 10 and f["t_ns"] == int(r.timestamps[10])
    np.testing.assert_allclose(f["pose"], r.poses[10])
    assert f["keyframe"] == int(r.keyframe_for_frame(10))
    for bad in (24, 1000, -1):
        resp = client.get(f"/api/sessions/run_a/frames/{bad}")
        assert resp.status_code == 404 and "frame" in resp.json()["detail"]
    assert client.get("/api/sessions/run_a/frames/abc").status_code == 422


def test_signals(client, data_dir):
    r = SessionReader(data_dir / "run_a")
    s = client.get("/api/sessions/run_a/signals").json()
    assert len(s["t_s"]) == 24
    np.testing.assert_allclose(s["roll"], r.poses[:, 3])
    np.testing.assert_allclose(s["speed"], np.hypot(r.velocity[:, 0], r.velocity[:, 1]))
    np.testing.assert_allclose(s["power"], r.power)


def test_camera_images(client, data_dir):
    from PIL import Image

    r = SessionReader(data_dir / "run_a")
    cam = r.cameras[0]
    k = int(r.camera_frames(cam)[1])
    resp = client.get(f"/api/sessions/run_a/cameras/{cam}/frames/{k}")
    assert resp.status_code == 200 and resp.headers["content-type"] == "image/png"
    img = np.asarray(Image.open(io.BytesIO(resp.content)))
    np.testing.assert_array_equal(img, r.image(cam, 1))
    dep = client.get(f"/api/sessions/run_a/cameras/{cam}/frames/{k}?kind=depth")
    assert dep.status_code == 200
    assert np.asarray(Image.open(io.BytesIO(dep.content))).shape == img.shape
    assert client.get(f"/api/sessions/run_a/cameras/{cam}/frames/{k}?kind=xray").status_code == 422
    assert client.get(f"/api/sessions/run_a/cameras/nocam/frames/{k}").status_code == 404


def test_cell_report_matches_the_maps(client, data_dir):
    r = SessionReader(data_dir / "run_a")
    k = 9
    kf = int(r.keyframe_for_frame(k))
    pose_kf = r.poses[int(r.keyframe_indices[kf])]
    gt = r.ground_truth_heightmap(kf)
    i, j = 40, 21
    local = gt.cell_to_world(np.array([i]), np.array([j]))[0]
    c, s = np.cos(pose_kf[5]), np.sin(pose_kf[5])
    world = np.array([c * local[0] - s * local[1], s * local[0] + c * local[1]]) + pose_kf[:2]
    rep = client.get(f"/api/sessions/run_a/cell?frame={k}&x={world[0]}&y={world[1]}").json()
    g = rep["maps"]["ground_truth"]
    assert (g["i"], g["j"]) == (i, j)
    want = float(gt.elevation[i, j])
    if np.isfinite(want):
        assert g["layers"]["elevation"] == pytest.approx(want + pose_kf[2], abs=1e-5)
    else:
        assert g["layers"]["elevation"] is None
    assert set(rep["maps"]) >= {"input", "ground_truth"}
    assert client.get("/api/sessions/run_a/cell?frame=3&x=abc&y=0").status_code == 422


def test_jobs_errors(client):
    assert client.post("/api/jobs", content=b"{not json", headers={"content-type": "application/json"}).status_code == 422
    assert client.post("/api/jobs", json={"session_id": "run_a"}).status_code == 422
    r = client.post("/api/jobs", json={"session_id": "run_a", "method": "nosuch"})
    assert r.status_code == 422 and "nosuch" in r.json()["detail"]
    r = client.post("/api/jobs", json={"session_id": "run_a", "method": "li", "frames": [99]})
    assert r.status_code == 404
    r = client.post("/api/jobs", json={"session_id": "run_a", "method": "li", "params": {"bogus": 1}})
    assert r.status_code == 422 and "bogus" in r.json()["detail"]
    assert client.post("/api/jobs", json={"session_id": "..~x", "method": "li"}).status_code == 400
    assert client.get("/api/jobs/j999999").status_code == 404
    assert client.delete("/api/jobs/j999999").status_code == 404


def test_li_job_and_results_table(client, data_dir):
    from terrainstudio.core.gapfill import fill_linear

    r = client.post("/api/jobs", json={"session_id": "run_a", "method": "li", "frames": "all"})
    assert r.status_code == 202
    jid = r.json()["id"]
    st = client.app.state.ts
    job = st.jobs.wait(jid, 120)
    assert job.status == "done", job.error
    assert client.get(f"/api/jobs/{jid}").json()["progress"] == 1.0
    res = client.get("/api/sessions/run_a/results").json()
    # independent reference: fill_linear + RMS over cells of the reference below 0.3 m (the synthetic
    # run has vegetation above its support on most cells: a flexible run, scored against the support)
    rd = SessionReader(data_dir / "run_a")
    assert res["table"]["heightmap_reference"] == "truth_support"
    errs = []
    for kf in range(len(rd.keyframe_indices)):
        pred = fill_linear(rd.input_heightmap(kf).elevation)
        gt = rd.truth_support_heightmap(kf).elevation
        m = np.isfinite(pred) & np.isfinite(gt) & (gt < 0.3)
        errs.append((pred - gt)[m])
    want = float(np.sqrt(np.mean(np.concatenate(errs) ** 2)))
    assert res["table"]["blocks"]["all"]["heightmap"]["li"] == pytest.approx(want, rel=1e-5)
    assert res["cached"]["maps"]["li"] == 3
    # a second job finds everything cached
    j2 = st.jobs.wait(client.post("/api/jobs", json={"session_id": "run_a", "method": "li"}).json()["id"], 30)
    assert j2.status == "done" and j2.info["cached"] == 3 and j2.total == 0
    assert client.get(f"/api/jobs/{j2.id}").json()["cached"] == 3


def test_cancel_a_job(client):
    import threading

    from terrainstudio.workspace.jobs import JobKind

    st = client.app.state.ts
    # hold the inference lane ("compute") with a job that waits for the test, so that the two pose
    # jobs are surely queued behind it (a quick pose job could otherwise finish before the cancel)
    gate = threading.Event()
    st.jobs.register_kind(JobKind("hold_compute_lane", lambda ctx, params: gate.wait(60), lane="compute"))
    blocker = st.jobs.submit("hold_compute_lane")
    first = client.post("/api/jobs", json={"session_id": "site~run_b", "method": "pose", "frames": "keyframes",
                                           "params": {"map": "ground_truth"}}).json()
    second = client.post("/api/jobs", json={"session_id": "site~run_b", "method": "pose", "frames": "all",
                                            "params": {"map": "input"}}).json()
    c = client.delete(f"/api/jobs/{second['id']}").json()
    assert c["status"] == "cancelled"  # queued: cancelled before it starts
    gate.set()
    assert st.jobs.wait(blocker.id, 60).status == "done"
    assert st.jobs.wait(second["id"], 300).status == "cancelled"
    assert st.jobs.wait(first["id"], 300).status == "done"
    listed = client.get("/api/jobs?session_id=site~run_b").json()["jobs"]
    assert {j["id"] for j in listed} >= {first["id"], second["id"]}


def test_viewer_routes_without_viser_are_503(client):
    assert client.put("/api/tabs/abcd1234", json={"session_id": "run_a", "frame": 1}).status_code == 503


def test_token_required(data_dir):
    from terrainstudio.server import create_app

    app = create_app(data_dir, token="s3cret-token", start_viser=False)
    with TestClient(app) as c:
        r = c.get("/api/sessions")
        assert r.status_code == 401 and "token" in r.json()["detail"]
        assert c.get("/api/sessions", headers={"Authorization": "Bearer wrong"}).status_code == 401
        assert c.get("/api/sessions", headers={"Authorization": "Bearer s3cret-token"}).status_code == 200
        r = c.get("/?token=s3cret-token")
        assert r.status_code == 200 and "ts_token=s3cret-token" in r.headers.get("set-cookie", "")
        # the cookie now authenticates the next request of this browser
        assert c.get("/api/health").status_code == 200
    with TestClient(app) as c2:
        from starlette.websockets import WebSocketDisconnect

        with pytest.raises(WebSocketDisconnect) as e:
            with c2.websocket_connect("/api/tabs/abcd1234/events"):
                pass
        assert e.value.code == 1008


def test_app_state_is_typed_and_every_body_has_a_schema(client):
    """create_app builds the typed state in full; the OpenAPI document names the body schema of every
    route that takes a JSON body (no free-form ``body: dict``)."""
    from terrainstudio.server.state import ServerState
    from terrainstudio.workspace import Workspace

    st = client.app.state.ts
    assert isinstance(st, ServerState) and isinstance(st.workspace, Workspace)
    assert st.jobs is st.workspace.jobs and set(st.jobs.kinds()) >= {"infer", "propagate", "rerun", "import"}
    h = client.get("/api/health").json()
    assert {"sessions", "jobs", "labels", "holds", "rerun", "viewer"} <= set(h["routers"])  # areas add theirs
    spec = client.get("/openapi.json").json()
    for path, ops in spec["paths"].items():
        for verb, op in ops.items():
            body = op.get("requestBody", {}).get("content", {}).get("application/json")
            if body is None:
                continue
            schema = body["schema"]
            ref = schema.get("$ref") or next((s.get("$ref") for s in schema.get("anyOf", []) if "$ref" in s), None)
            assert ref, f"{verb.upper()} {path}: the JSON body has no named schema ({schema})"
            props = spec["components"]["schemas"][ref.rsplit("/", 1)[1]]
            assert props.get("type") == "object" and props.get("properties"), f"{verb.upper()} {path}: {props}"


def test_typed_errors_map_to_statuses_by_one_table():
    from terrainstudio.labels.store import ConflictError, LabelError
    from terrainstudio.server.errors import status_for
    from terrainstudio.workspace import (Conflict, InvalidRequest, InvalidSessionId, JobNotFound, SessionLoadFailed,
                                         SessionNotFound, Unavailable)

    assert status_for(InvalidSessionId("x")) == 400
    assert status_for(SessionNotFound("x")) == 404 and status_for(JobNotFound("x")) == 404
    assert status_for(SessionLoadFailed("s", "bad")) == 422 and status_for(InvalidRequest("x")) == 422
    assert status_for(ConflictError("s", "transitions", 1, 2)) == 409 and status_for(Conflict("x")) == 409
    assert status_for(LabelError("x")) == 400 and status_for(Unavailable("x")) == 503
    assert status_for(RuntimeError("x")) is None


def test_pages_served(client):
    assert "sessions" in client.get("/").text
    page = client.get("/session/run_a").text
    for hook in ('id="labels-panel"', 'id="paint-panel"', 'id="timeline-bands"', 'id="actions"', 'src="/web/app.js"'):
        assert hook in page
    app_js = client.get("/web/app.js").text  # it loads the panels on the session page
    assert all(f'"./{m}.js"' in app_js for m in ("labels", "paint", "rerun"))
    assert client.get("/session/..~x").status_code == 400
    assert client.get("/web/app.js").status_code == 200


def test_pages_name_an_icon_that_is_served(client):
    """Every HTML page links its icon and the browser's own /favicon.ico probe is answered: no
    console 404 on the first page a browser opens."""
    import re

    for page in ("/", "/docs", "/session/demo"):
        html = client.get(page).text
        m = re.search(r'<link rel="icon" href="([^"]+)" type="image/svg\+xml">', html)
        assert m, page
        r = client.get(m.group(1))
        assert r.status_code == 200 and r.headers["content-type"].startswith("image/svg+xml") and b"<svg" in r.content
    r = client.get("/favicon.ico")
    assert r.status_code == 200 and r.headers["content-type"].startswith("image/svg+xml") and b"<svg" in r.content
