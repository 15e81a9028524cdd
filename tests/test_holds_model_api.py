"""Hold prediction in the app (issue 15): the HTTP API of server/routes/holds_predict.py on the small
wall session with a tiny (untrained, seeded) CNN checkpoint in the data folder's models/."""

from __future__ import annotations

import base64
import shutil

import numpy as np
import pytest
import torch
from fastapi.testclient import TestClient

from terrainstudio.labels.holds import pack_bits, rasterise_stroke
from terrainstudio.server import create_app
from terrainstudio.testing.wall import make_wall_session

BASE = "/api/sessions/wall/holds/arm"


def write_tiny_model(folder, name="tiny", seed=0):
    """An untrained doc 004 CNN (seeded weights) as a hold checkpoint: real weights, real card."""
    from terrainstudio.learn.checkpoint import ModelCard, save_checkpoint
    from terrainstudio.learn.holds.networks import CNN_ARCH, HoldNet

    torch.manual_seed(seed)
    net = HoldNet()
    card = ModelCard(name=name, task="holds", method="cnn", robot="rgbd_camera",
                     architecture={"name": CNN_ARCH, "kwargs": {"channels": ["intensity", "depth"], "side": True, "kernel": 3},
                                   "module": "terrainstudio.learn.holds.networks"},
                     input_channels=["intensity", "depth", "tilt"], data=[], config={}, git_commit=None, metrics={},
                     train_time_s=0.0, n_parameters=0, weights_sha256="", created="")
    return save_checkpoint(folder / "models" / name, net, card)


@pytest.fixture()
def data(tmp_path):
    make_wall_session(tmp_path)
    write_tiny_model(tmp_path)
    return tmp_path


@pytest.fixture()
def client(data):
    return TestClient(create_app(data, start_viser=False))


def _mask(client, m=0):
    r = client.get(f"{BASE}/{m}/mask")
    return np.frombuffer(r.content, np.uint8).reshape(480, 640).copy(), int(r.headers["X-Hold-Version"])


def test_predict_accept_undo(client):
    models = client.get("/api/holds/models").json()["models"]
    tiny = next(m for m in models if m["name"] == "tiny")
    assert tiny["origin"] == "data" and len(tiny["version"]) == 12
    # paint one foot stroke on hold 1 (x 120, y 100), so some patches are labelled
    bbox, bits = rasterise_stroke([[120, 100]], 18, (480, 640))
    r = client.post(f"{BASE}/0/strokes", json={"tool": "brush", "class_id": 1, "radius": 18, "points": [[120, 100]],
                                               "bbox": list(bbox), "pixels": base64.b64encode(pack_bits(bits)).decode()})
    assert r.status_code == 200
    painted, v0 = _mask(client)
    p = client.post(f"{BASE}/0/predict", json={"model": "tiny"}).json()
    assert p["model"] == "tiny" and p["painted"] and p["mask_version"] == v0
    assert 200 <= p["n"] <= 266 and len(p["p_foot"]) == len(p["foot_xy"]) == len(p["label_foot"]) == p["n"]
    assert any(p["label_foot"]) and not any(p["label_hand"])
    assert all(0 <= v <= 1 for v in p["p_foot"] + p["p_hand"])
    # accept everything above a threshold below the smallest probability: one edit, painted labels kept
    thr = max(0.01, min(p["p_foot"] + p["p_hand"]) * 0.99)
    a = client.post(f"{BASE}/0/accept", json={"model": "tiny", "threshold": thr, "base_version": v0})
    assert a.status_code == 200, a.text
    a = a.json()
    assert a["version"] == v0 + 1 and a["accepted_foot"] == p["n"] and a["changed_pixels"] > 0
    after, v1 = _mask(client)
    assert v1 == v0 + 1 and np.array_equal(after[painted > 0], painted[painted > 0])  # painter's labels win
    assert (after > 0).sum() > (painted > 0).sum()
    log = client.get(f"{BASE}/0/strokes").json()
    last = (log["strokes"] if isinstance(log, dict) else log)[-1]
    assert last["tool"] == "import" and last["client_id"] == f"model:tiny@{tiny['version']}"
    # a stale base version is refused
    assert client.post(f"{BASE}/0/accept", json={"model": "tiny", "threshold": 0.5, "base_version": v0}).status_code == 409
    # undo takes the whole accept back in one step
    u = client.post(f"{BASE}/0/undo", json={"base_version": v1})
    assert u.status_code == 200
    back, _ = _mask(client)
    assert np.array_equal(back, painted)
    st = client.get(f"{BASE}/status").json()
    assert st["status"][0] == "painted" and st["status"][1] == "untouched"


def test_predict_run_job_and_status(client):
    r = client.post(f"{BASE}/predict-run", json={"model": "tiny"})
    assert r.status_code == 200
    import time

    for _ in range(600):
        j = client.get(f"/api/jobs/{r.json()['job_id']}").json()
        if j["status"] in ("done", "failed"):
            break
        time.sleep(0.1)
    assert j["status"] == "done", j
    assert j["result"]["images"] == 2
    st = client.get(f"{BASE}/status").json()
    assert st["status"] == ["predicted", "predicted"] and st["models"]["0"] == ["tiny"]


def test_clear_errors(data, client, repo_root, tmp_path):
    assert client.post(f"{BASE}/0/predict", json={"model": "nope"}).status_code == 404
    assert client.post(f"{BASE}/9/predict", json={"model": "tiny"}).status_code == 404
    # a corrupted checkpoint
    w = data / "models" / "tiny" / "model.safetensors"
    w.write_bytes(w.read_bytes()[:-8] + b"garbage!")
    r = client.post(f"{BASE}/0/predict", json={"model": "tiny"})
    assert r.status_code == 422 and "corrupted" in r.json()["detail"]
    # a session without depth, and an image too small for the 14 x 19 grid of 32 px
    from terrainstudio.sessions import SessionWriter

    root = tmp_path / "other"
    root.mkdir()
    write_tiny_model(root)
    with SessionWriter(root, "nodepth", robot="quadruped", overwrite=True) as wr:
        wr.set_frames(np.arange(2, dtype=np.int64) * 100_000_000, np.zeros((2, 6)))
        wr.add_camera("arm", np.array([[525.0, 0, 319.5], [0, 525.0, 239.5], [0, 0, 1]]), 640, 480, np.eye(4))
        wr.add_image("arm", 0, np.zeros((480, 640, 3), np.uint8), tilt=0.0)
    shutil.copytree(repo_root / "sample_data" / "indoor_obstacles", root / "small", ignore=shutil.ignore_patterns("derived"))
    c2 = TestClient(create_app(root, start_viser=False))
    r = c2.post("/api/sessions/nodepth/holds/arm/0/predict", json={"model": "tiny"})
    assert r.status_code == 422 and "depth" in r.json()["detail"]
    r = c2.post("/api/sessions/small/holds/front/0/predict", json={"model": "tiny"})
    assert r.status_code == 422 and "expected at least 577 x 417 px" in r.json()["detail"]


def test_train_from_painted_images_as_a_job(client, data):
    import time

    assert client.post("/api/holds/train", json={"sessions": ["wall"], "name": "mine"}).status_code == 422  # nothing painted
    for m in (0, 1):
        bbox, bits = rasterise_stroke([[120, 100], [300, 160]], 20, (480, 640))
        client.post(f"{BASE}/{m}/strokes", json={"tool": "brush", "class_id": 3, "radius": 20, "points": [[120, 100], [300, 160]],
                                                 "bbox": list(bbox), "pixels": base64.b64encode(pack_bits(bits)).decode()})
    r = client.post("/api/holds/train", json={"sessions": ["wall"], "name": "mine", "max_steps": 2})
    assert r.status_code == 200, r.text
    for _ in range(1200):
        j = client.get(f"/api/jobs/{r.json()['job_id']}").json()
        if j["status"] in ("done", "failed", "cancelled"):
            break
        time.sleep(0.1)
    assert j["status"] == "done", j
    names = [m["name"] for m in client.get("/api/holds/models").json()["models"]]
    assert "mine" in names
    import json

    card = json.loads((data / "models" / "mine" / "card.json").read_text())
    assert card["extra"]["options"]["source"] == "painted"
    assert card["extra"]["label_store_versions"]["wall"] == {"arm/0": 1, "arm/1": 1}
    scale = card["architecture"]["kwargs"]["input_scale"]  # standardised inputs (--standardize)
    assert len(scale) == 2 and all(k > 0 for k in scale) and scale[1] > scale[0]  # depth's std is the smaller
    p = client.post(f"{BASE}/0/predict", json={"model": "mine"})
    assert p.status_code == 200 and p.json()["model"] == "mine"
