"""Issue 16 point 4: train a terrain model from the app (HTTP) on a session's current transitions;
the new model (its card records the label-store version) is listed and predicts the overlay."""

from __future__ import annotations

import time

import numpy as np
import pytest
from fastapi.testclient import TestClient

pytestmark = pytest.mark.slow


@pytest.fixture(scope="module")
def client(tmp_path_factory):
    from terrainstudio.labels.propagate import transitions_at_truth
    from terrainstudio.learn.terrain.dataset import TRUTH_TO_CLASS
    from terrainstudio.server import create_app
    from terrainstudio.sessions import SessionReader
    from terrainstudio.sessions.simulate.run import SimConfig, simulate
    from terrainstudio.workspace import Workspace

    d = tmp_path_factory.mktemp("terrain_app") / "data"
    simulate(SimConfig(world="terrain_classes", seed=11, duration_s=30.0, features=False, keyframe_interval_s=15.0,
                       camera_rate_hz=1.0, image_width=96, image_height=72, name="run"), d)
    ws = Workspace(d)
    # the user's labels: transitions at the true changes, in the vocabulary's classes
    r = SessionReader(d / "run")
    vocab = ws.label_store.class_by_name()
    v = ws.label_store.state("run").version
    for t in transitions_at_truth(r):
        st = ws.label_store.insert_transition("run", t.frame, t.t_ns, vocab[TRUTH_TO_CLASS[r.truth_class_names[t.class_id]]], v)
        v = st.version
    app = create_app(ws)
    with TestClient(app) as c:
        yield c, ws, v
    ws.close()


def _job(c, job_id, timeout=600):
    t0 = time.time()
    while time.time() - t0 < timeout:
        j = c.get(f"/api/jobs/{job_id}").json()
        if j["status"] in ("done", "failed", "cancelled"):
            return j
        time.sleep(0.5)
    raise AssertionError("job did not finish")


def test_train_from_the_app_and_use_the_model(client):
    c, ws, version = client
    before = {m["id"] for m in c.get("/api/terrain/models").json()["models"]}
    r = c.post("/api/terrain/train", json={"sessions": ["run"], "name": "mine", "max_steps": 3})
    assert r.status_code == 202, r.text
    j = _job(c, r.json()["job_id"])
    assert j["status"] == "done", j.get("error")
    models = c.get("/api/terrain/models").json()["models"]
    mine = next(m for m in models if m["name"] == "mine")
    assert mine["id"] not in before
    assert mine["origin"] == "data" and mine["label_version"] == {"run": version}
    assert (ws.data_dir / "run" / "derived" / "labels" / "footholds").is_dir()  # propagated with index masks
    png = c.get("/api/sessions/run/terrain/overlay/front/3.png", params={"model": mine["id"], "kind": "class"})
    assert png.status_code == 200 and png.headers["x-terrain-model"] == mine["id"]
    st = c.get("/api/sessions/run/terrain").json()
    assert st["has_images"] and st["has_forces"] and not st["messages"]


def test_training_needs_transitions_and_images(client):
    c, ws, _ = client
    r = c.post("/api/terrain/train", json={"sessions": ["nope"]})
    assert r.status_code == 404
    r = c.get("/api/sessions/run/terrain/overlay/front/999.png")
    assert r.status_code in (404, 422)
