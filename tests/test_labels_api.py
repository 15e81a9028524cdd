"""Labels HTTP API on the real app (create_app without viser): edits, conflicts (409), undo /
redo, vocabulary, export / import round trip, propagation job and masks, errors."""

from __future__ import annotations

import io
import time

import numpy as np
import pytest
from fastapi.testclient import TestClient

from terrainstudio.testing.striped import make_striped_session


@pytest.fixture(scope="module")
def data_dir(tmp_path_factory):
    d = tmp_path_factory.mktemp("data")
    make_striped_session(d, "stripes", n_frames=200, image_every=20)
    return d


@pytest.fixture()
def client(data_dir, tmp_path):
    from terrainstudio.server.app import create_app

    app = create_app(data_dir, db_path=tmp_path / "labels.sqlite", start_viser=False)
    with TestClient(app) as c:
        yield c


def _edit(c, **kw):
    return c.post("/api/sessions/stripes/labels/edits", json=kw)


def test_edit_cycle_and_conflict(client):
    r = client.get("/api/sessions/stripes/labels")
    assert r.status_code == 200
    lab = r.json()
    assert lab["version"] == 0 and lab["transitions"] == [] and lab["n_frames"] == 200
    assert [c["name"] for c in lab["classes"]] == ["asphalt", "path", "grass", "dirt", "sand"]
    r = _edit(client, op="insert", base_version=0, frame=10, class_id=1, client_id="tab1")
    assert r.status_code == 200, r.text
    lab = r.json()
    assert lab["version"] == 1 and lab["transitions"][0]["frame"] == 10 and lab["transitions"][0]["t_ns"] == 1_000_001_000
    r = _edit(client, op="insert", base_version=1, frame=50, class_id=3)
    # a second tab still at version 1 -> 409 with the current labels
    r2 = _edit(client, op="insert", base_version=1, frame=70, class_id=2, client_id="tab2")
    assert r2.status_code == 409
    body = r2.json()
    assert body["conflict"] and body["current_version"] == 2 and "reload" in body["detail"]
    assert [t["frame"] for t in body["labels"]["transitions"]] == [10, 50]
    r = _edit(client, op="move", base_version=2, frame=50, to_frame=51)
    assert r.json()["transitions"][1]["frame"] == 51
    r = _edit(client, op="set_class", base_version=3, frame=51, class_id=5)
    assert r.json()["transitions"][1]["class_id"] == 5
    r = client.post("/api/sessions/stripes/labels/undo", json={"base_version": 4})
    assert r.json()["transitions"][1]["class_id"] == 3 and r.json()["can_redo"]
    r = client.post("/api/sessions/stripes/labels/redo", json={"base_version": 5})
    assert r.json()["transitions"][1]["class_id"] == 5
    r = _edit(client, op="delete", base_version=6, frame=10)
    assert [t["frame"] for t in r.json()["transitions"]] == [51]
    h = client.get("/api/sessions/stripes/labels/history").json()
    assert [e["op"] for e in h][:3] == ["delete", "redo", "undo"] and h[-1]["client_id"] == "tab1"


def test_bad_requests(client):
    assert _edit(client, op="insert", base_version=0, frame=999, class_id=1).status_code == 400
    assert _edit(client, op="insert", base_version=0, frame=1, class_id=99).status_code == 400
    assert "class_id" in _edit(client, op="insert", base_version=0, frame=1, class_id=99).json()["detail"]
    assert _edit(client, op="insert", base_version=0, frame=1).status_code == 400
    assert _edit(client, op="explode", base_version=0, frame=1).status_code == 422
    assert _edit(client, op="delete", base_version=0, frame=3).status_code == 400
    r = client.post("/api/sessions/stripes/labels/edits", content=b"{not json", headers={"content-type": "application/json"})
    assert r.status_code == 422
    assert client.get("/api/sessions/nope/labels").status_code == 404
    assert client.get("/api/sessions/..~etc/labels").status_code == 400
    assert client.post("/api/sessions/stripes/labels/undo", json={"base_version": 0}).status_code == 400


def test_vocabulary_api(client):
    r = client.post("/api/labels/classes", json={"name": "snow", "color": "#ffffff"})
    assert r.status_code == 200 and r.json()["id"] == 6
    got = client.get("/api/labels/classes")
    cl, v = got.json(), int(got.headers["X-Classes-Version"])
    assert r.headers["X-Classes-Version"] == str(v)
    cl[0]["name"] = "tarmac"
    r = client.put("/api/labels/classes", json={"classes": cl, "base_version": v})
    assert r.status_code == 200 and r.json()[0]["name"] == "tarmac" and r.headers["X-Classes-Version"] == str(v + 1)
    r = client.put("/api/labels/classes", json={"classes": [{"id": 1, "name": "a", "color": "red"}], "base_version": v + 1})
    assert r.status_code == 400 and "color" in r.json()["detail"]
    # a stale tab (made on version v) cannot delete the class another tab added since: 409, nothing lost
    assert client.put("/api/labels/classes", json={"classes": cl}).status_code == 422  # no base_version
    added = client.post("/api/labels/classes", json={"name": "ice", "color": "#ccddff"}).json()
    r = client.put("/api/labels/classes", json={"classes": cl, "base_version": v + 1})
    assert r.status_code == 409 and r.json()["current_version"] == v + 2
    assert added["id"] in [c["id"] for c in client.get("/api/labels/classes").json()]
    assert client.get("/api/sessions/stripes/labels").json()["classes_version"] == v + 2


def test_export_import_round_trip_api(client):
    v = 0
    for f, k in [(0, 1), (40, 3), (90, 5), (150, 4)]:
        v = _edit(client, op="insert", base_version=v, frame=f, class_id=k).json()["version"]
    before = client.get("/api/sessions/stripes/labels").json()["transitions"]
    csv_text = client.get("/api/sessions/stripes/labels/export.csv").text
    assert csv_text.splitlines()[0] == "session,t_start,t_end,class,class_id,frame_start,frame_end"
    assert len(csv_text.splitlines()) == 5
    js = client.get("/api/sessions/stripes/labels/export.json").json()
    assert [t["frame"] for t in js["transitions"]] == [0, 40, 90, 150]
    npy = np.load(io.BytesIO(client.get("/api/sessions/stripes/labels/frame_class.npy").content))
    assert npy.shape == (200,) and npy[39] == 1 and npy[40] == 3 and npy[199] == 4
    v = _edit(client, op="delete", base_version=v, frame=40).json()["version"]
    r = client.post(f"/api/sessions/stripes/labels/import?base_version={v}", content=csv_text,
                    headers={"content-type": "text/csv"})
    assert r.status_code == 200, r.text
    assert r.json()["transitions"] == before
    bad = client.post(f"/api/sessions/stripes/labels/import?base_version={v + 1}", content="a,b\n1,2\n",
                      headers={"content-type": "text/csv"})
    assert bad.status_code == 400 and "t_start" in bad.json()["detail"]


def test_propagation_job_and_masks(client):
    v = 0
    for f, k in [(0, 1), (100, 3)]:
        v = _edit(client, op="insert", base_version=v, frame=f, class_id=k).json()["version"]
    assert client.get("/api/sessions/stripes/labels/masks/front/0").status_code == 404  # not propagated yet
    r = client.post("/api/sessions/stripes/labels/propagate", json={"radius": 0.1})
    assert r.status_code == 200
    for _ in range(200):
        st = client.get("/api/sessions/stripes/labels/propagate").json()
        if st["status"] not in ("queued", "running"):
            break
        time.sleep(0.05)
    assert st["status"] == "done" and st["kind"] == "propagate", st
    assert st["result"]["n_images"] == 10 and st["result"]["labelled_pixels"] > 0
    raw = client.get("/api/sessions/stripes/labels/masks/front/3?style=raw")
    assert raw.status_code == 200 and raw.headers["content-type"] == "image/png"
    import cv2

    mask = cv2.imdecode(np.frombuffer(raw.content, np.uint8), cv2.IMREAD_UNCHANGED)
    assert mask.shape == (120, 160) and set(np.unique(mask)) <= {0, 1, 3}
    ov = cv2.imdecode(np.frombuffer(client.get("/api/sessions/stripes/labels/masks/front/3").content, np.uint8),
                      cv2.IMREAD_UNCHANGED)
    assert ov.shape == (120, 160, 4) and np.all((ov[..., 3] > 0) == (mask > 0))
    assert client.get("/api/sessions/stripes/labels/masks/front/99").status_code == 404
    assert client.get("/api/sessions/stripes/labels/masks/back/0").status_code == 404
    lm = client.get("/api/sessions/stripes/labels/map").json()
    assert np.asarray(lm["label"]).max() == 3
    r = client.post("/api/sessions/stripes/labels/export", json={"formats": ["csv", "npy"]})
    assert r.status_code == 200 and "csv" in r.json()["written"]
    # png (the propagation: work that grows with the run) is a job, not a long request
    r = client.post("/api/sessions/stripes/labels/export", json={"formats": ["png"]})
    assert r.status_code == 202 and r.json()["kind"] == "export", r.text
    job = client.app.state.ts.jobs.wait(r.json()["id"], 120)
    assert job.status == "done", job.error
    got = client.get(f"/api/jobs/{job.id}").json()["result"]["written"]
    assert got["png"] and all(p.startswith("derived/labels/") and (client.app.state.ts.workspace.data_dir / "stripes" / p).exists() for p in got["png"])
