"""Hold painting HTTP API (terrainstudio/server/routes/holds.py) on a small climbing-wall session,
including the crash test: SIGKILL of the server after an acknowledged stroke."""

from __future__ import annotations

import base64
import io
import json
import zipfile

import numpy as np
import pytest
from fastapi.testclient import TestClient

from terrainstudio.labels.holds import class_png_bytes, iou_per_class, pack_bits, rasterise_stroke
from terrainstudio.server import create_app
from terrainstudio.testing.wall import HOLDS, make_wall_session, wall_truth
from _support import free_port, kill_hard, start_server

BASE = "/api/sessions/wall/holds"


@pytest.fixture()
def wall(tmp_path):
    make_wall_session(tmp_path)
    return tmp_path


@pytest.fixture()
def client(wall):
    return TestClient(create_app(wall, start_viser=False))


def _stroke(points, r, cls=1, tool="brush", sid=None, shape=(480, 640)):
    bbox, bits = rasterise_stroke(points, r, shape)
    return {"tool": tool, "class_id": cls, "radius": r, "points": points, "bbox": list(bbox),
            "pixels": base64.b64encode(pack_bits(bits)).decode(), "client_id": "t", "client_stroke_id": sid}


def _mask(client, m=0):
    r = client.get(f"{BASE}/arm/{m}/mask")
    assert r.status_code == 200
    return np.frombuffer(r.content, np.uint8).reshape(int(r.headers["X-Height"]), int(r.headers["X-Width"])), int(r.headers["X-Hold-Version"])


def test_overview_state_and_images(client):
    ov = client.get(BASE).json()
    assert ov["cameras"][0]["name"] == "arm" and ov["cameras"][0]["frames"] == [0, 4]
    assert ov["cameras"][0]["has_truth"] and ov["painted"] == []
    st = client.get(f"{BASE}/arm/1/state").json()
    assert st["version"] == 0 and st["width"] == 640 and st["tilt"] == pytest.approx(0.5)
    assert st["tilt_deg"] == pytest.approx(np.degrees(0.5)) and st["frame"] == 4 and not st["can_undo"]
    for view in ("intensity", "depth", "rgb"):
        r = client.get(f"{BASE}/arm/0/image", params={"view": view})
        assert r.status_code == 200 and r.headers["content-type"] == "image/png"
    assert client.get(f"{BASE}/arm/2/state").status_code == 404
    assert client.get(f"{BASE}/nope/0/state").status_code == 404
    assert client.get("/api/sessions/..~x/holds").status_code in (400, 404)


def test_strokes_undo_redo_and_conflict(client):
    r = client.post(f"{BASE}/arm/0/strokes", json=_stroke([[100, 100], [160, 120]], 6, 1, sid="s1")).json()
    assert r["version"] == 1 and r["prev_version"] == 0 and not r["duplicate"]
    assert client.post(f"{BASE}/arm/0/strokes", json=_stroke([[100, 100], [160, 120]], 6, 1, sid="s1")).json()["duplicate"]
    client.post(f"{BASE}/arm/0/strokes", json=_stroke([[300, 300]], 10, 2, sid="s2"))
    client.post(f"{BASE}/arm/0/strokes", json=_stroke([[300, 300]], 4, 0, tool="eraser", sid="s3"))
    mask, v = _mask(client)
    assert v == 3 and (mask == 1).sum() > 0 and mask[300, 300] == 0 and mask[300, 308] == 2
    # stale undo -> 409 naming the current version; current -> ok
    r = client.post(f"{BASE}/arm/0/undo", json={"base_version": 2})
    assert r.status_code == 409 and r.json()["current_version"] == 3
    r = client.post(f"{BASE}/arm/0/undo", json={"base_version": 3})
    assert r.status_code == 200 and r.json()["can_redo"]
    assert _mask(client)[0][300, 300] == 2
    r = client.post(f"{BASE}/arm/0/redo", json={"base_version": 4}).json()
    assert _mask(client)[0][300, 300] == 0 and r["version"] == 5
    strokes = client.get(f"{BASE}/arm/0/strokes").json()["strokes"]
    assert [s["tool"] for s in strokes] == ["brush", "brush", "eraser"] and all(s["active"] for s in strokes)


def test_bad_strokes_are_400_or_422(client):
    s = _stroke([[10, 10]], 3)
    s["pixels"] = "!!!"
    assert client.post(f"{BASE}/arm/0/strokes", json=s).status_code == 400
    s = _stroke([[10, 10]], 3)
    s["bbox"] = [638, 0, 5, 5]
    r = client.post(f"{BASE}/arm/0/strokes", json=s)
    assert r.status_code == 400 and "bbox" in r.json()["detail"]
    s = _stroke([[10, 10]], 3)
    s["class_id"] = 9
    assert client.post(f"{BASE}/arm/0/strokes", json=s).status_code == 422


def test_compare_with_truth_gives_iou_per_class(client):
    truth = wall_truth()
    # paint the first hold (foot) exactly and half of the second (hand) as foot
    x, y, r, c = HOLDS[0]
    client.post(f"{BASE}/arm/0/strokes", json=_stroke([[x, y]], r, c))
    cmp = client.get(f"{BASE}/arm/0/compare").json()
    mask, _ = _mask(client)
    assert cmp["iou"] == iou_per_class(mask, truth)
    assert cmp["iou"]["foot"] == pytest.approx(18**2 / (18**2 + 25**2), abs=0.02)  # one of the two foot holds
    assert cmp["iou"]["hand"] == 0.0 and cmp["pixels"]["foot"]["truth"] == int((truth == 1).sum())
    t = client.get(f"{BASE}/arm/0/truth")
    assert np.array_equal(np.frombuffer(t.content, np.uint8).reshape(480, 640), truth)


def test_proposal_overlay_labels(client):
    x, y, r, c = HOLDS[1]  # a hand hold at (300, 160)
    client.post(f"{BASE}/arm/0/strokes", json=_stroke([[x, y]], r, c))
    p = client.get(f"{BASE}/arm/0/proposal").json()
    assert p["rows"] == 14 and p["cols"] == 19 and len(p["centers"]) == 266
    assert any(p["hand"]) and not any(p["foot"])
    k = p["centers"].index([288, 160])
    assert p["hand"][k] and 0 < p["targets"][k][2] < 1
    pt = client.get(f"{BASE}/arm/0/proposal", params={"source": "truth"}).json()
    assert any(pt["foot"]) and any(pt["hand"])


def test_export_coco_round_trip_and_zip_and_import(client):
    from pycocotools import mask as mask_utils

    client.post(f"{BASE}/arm/0/strokes", json=_stroke([[100, 100], [200, 140]], 8, 1))
    client.post(f"{BASE}/arm/0/strokes", json=_stroke([[400, 300], [420, 330]], 5, 3))
    client.post(f"{BASE}/arm/1/strokes", json=_stroke([[50, 400]], 12, 2))
    coco = client.get(f"{BASE}/export/coco").json()
    assert len(coco["images"]) == 2 and {i["tilt"] for i in coco["images"]} == {0.2, 0.5}
    for im in coco["images"]:
        painted, _ = _mask(client, im["image_index"])
        decoded = np.zeros_like(painted)
        for a in coco["annotations"]:
            if a["image_id"] == im["id"]:
                rle = {"size": a["segmentation"]["size"], "counts": a["segmentation"]["counts"].encode()}
                decoded[mask_utils.decode(rle).astype(bool)] = a["category_id"]
        assert np.array_equal(decoded, painted)
    z = zipfile.ZipFile(io.BytesIO(client.get(f"{BASE}/export/masks.zip").content))
    assert {"arm/000000.png", "arm/000001.png", "arm/000000_color.png", "holds_coco.json"} <= set(z.namelist())
    # import the truth as a colour PNG into image 1: one undoable edit
    st = client.get(f"{BASE}/arm/1/state").json()
    png_type = {"content-type": "image/png"}
    r = client.put(f"{BASE}/arm/1/mask", params={"base_version": st["version"]}, content=class_png_bytes(wall_truth(), color=True),
                   headers=png_type)
    assert r.status_code == 200
    assert np.array_equal(_mask(client, 1)[0], wall_truth())
    assert client.get(f"{BASE}/arm/1/compare").json()["iou"]["foot"] == 1.0
    r = client.put(f"{BASE}/arm/1/mask", params={"base_version": 0}, content=class_png_bytes(wall_truth()), headers=png_type)
    assert r.status_code == 409
    r = client.put(f"{BASE}/arm/1/mask", params={"base_version": 2}, content=b"not a png", headers=png_type)
    assert r.status_code == 400 and "expected a PNG" in r.json()["detail"]
    png = client.get(f"{BASE}/arm/1/mask", params={"format": "png"})
    assert png.headers["content-type"] == "image/png"


def test_sigkill_after_acknowledged_stroke_keeps_it(wall):
    """Crash test: a stroke the server acknowledged survives SIGKILL of the server process."""
    import httpx

    port = free_port()
    proc = start_server(wall, port)
    url = f"http://127.0.0.1:{port}{BASE}/arm/0"
    try:
        r = httpx.post(url + "/strokes", json=_stroke([[320, 240], [360, 250]], 7, 3, sid="crash-1"), timeout=30)
        assert r.status_code == 200 and r.json()["version"] == 1
        expected = np.frombuffer(httpx.get(url + "/mask", timeout=30).content, np.uint8).copy()
    finally:
        kill_hard(proc)  # right after the acknowledgement: no shutdown, no checkpoint
    proc = start_server(wall, port)
    try:
        r = httpx.get(url + "/mask", timeout=30)
        assert r.headers["X-Hold-Version"] == "1"
        assert np.array_equal(np.frombuffer(r.content, np.uint8), expected) and (expected == 3).sum() > 100
        assert httpx.get(url + "/state", timeout=30).json()["can_undo"]
    finally:
        kill_hard(proc)


def test_token_required_for_hold_routes(wall):
    c = TestClient(create_app(wall, token="s3cret", start_viser=False))
    assert c.get(f"{BASE}/arm/0/mask").status_code == 401
    assert c.post(f"{BASE}/arm/0/strokes", json=_stroke([[10, 10]], 3)).status_code == 401
    ok = c.get(f"{BASE}/arm/0/mask", headers={"Authorization": "Bearer s3cret"})
    assert ok.status_code == 200 and len(ok.content) == 640 * 480
    assert c.get(f"{BASE}/arm/0/image", params={"token": "s3cret"}).status_code == 200  # <img src> form
