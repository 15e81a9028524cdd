"""HTTP hardening (issue 14): Host allow-list, Origin / Referer on state-changing requests and
WebSockets, content types per route, body size limit, the `serve --allow-host` option."""

from __future__ import annotations

import pytest
from fastapi.testclient import TestClient
from starlette.websockets import WebSocketDisconnect

from terrainstudio.server import create_app
from terrainstudio.server.security import SecurityConfig, host_allowed, origin_allowed


@pytest.fixture(scope="module")
def client(small_session, copy_session):
    data = copy_session(small_session).parent
    app = create_app(data, start_viser=False, security=SecurityConfig.for_bind("127.0.0.1", allow_hosts=["studio.lan"],
                                                                                   max_body_bytes=64 * 1024))
    with TestClient(app, base_url="http://127.0.0.1:8000") as c:
        yield c


def test_host_allow_list():
    cfg = SecurityConfig.for_bind("127.0.0.1", allow_hosts=["studio.lan,other.lan"])
    for ok in ("127.0.0.1:8000", "localhost", "LOCALHOST:1", "[::1]:8000", "studio.lan:8000", "other.lan"):
        assert host_allowed(ok, cfg), ok
    for bad in ("evil.example", "evil.example:8000", "127.0.0.1.evil.example", "", None, "a@127.0.0.1", "::1", "[::1"):
        assert not host_allowed(bad, cfg), bad
    assert host_allowed("anything", SecurityConfig.for_bind("127.0.0.1", allow_hosts=["*"]))
    assert "192.0.2.7" in SecurityConfig.for_bind("192.0.2.7").allowed_hosts


def test_origin_rules():
    cfg = SecurityConfig.for_bind("127.0.0.1")
    assert origin_allowed("http://127.0.0.1:8000", "127.0.0.1:8000", cfg)
    assert origin_allowed("http://localhost:8000", "127.0.0.1:8000", cfg)  # the same app under another loopback name
    assert origin_allowed("http://127.0.0.1:8000/session/x?y=1", "127.0.0.1:8000", cfg)  # a Referer
    for bad in ("http://evil.example", "http://127.0.0.1:9000", "null", "file://", "http://evil.example:8000",
                "ftp://127.0.0.1:8000", "http://u@127.0.0.1:8000", ""):
        assert not origin_allowed(bad, "127.0.0.1:8000", cfg), bad


def test_http_checks(client):
    assert client.get("/api/health").status_code == 200
    r = client.get("/api/health", headers={"host": "evil.example:8000"})
    assert r.status_code == 400 and "host" in r.json()["detail"]
    assert client.get("/api/health", headers={"host": "studio.lan:8000"}).status_code == 200
    body = {"name": "mud", "color": "#112233"}
    # cross-site: refused before anything happens, whatever the route
    for origin in ("http://evil.example", "http://127.0.0.1:9999", "null"):
        r = client.post("/api/labels/classes", json=body, headers={"origin": origin})
        assert r.status_code == 403 and "origin" in r.json()["detail"], origin
    r = client.post("/api/labels/classes", json=body, headers={"referer": "http://evil.example/page"})
    assert r.status_code == 403 and "referer" in r.json()["detail"]
    r = client.request("DELETE", "/api/jobs/x", headers={"origin": "http://evil.example"})
    assert r.status_code == 403
    assert client.get("/api/labels/classes", headers={"origin": "http://evil.example"}).status_code == 200  # reads pass
    names = [c["name"] for c in client.get("/api/labels/classes").json()]
    assert "mud" not in names
    # the app's own origin, or no browser headers at all: accepted
    assert client.post("/api/labels/classes", json=body, headers={"origin": "http://127.0.0.1:8000"}).status_code == 200


def test_content_types(client):
    sid = client.get("/api/sessions").json()["sessions"][0]["id"]
    v = client.get(f"/api/sessions/{sid}/labels").json()["version"]
    # the CSRF of the issue: a text/plain CSV import
    r = client.post(f"/api/sessions/{sid}/labels/import", params={"base_version": v}, content=b"session,t_start\n",
                    headers={"content-type": "text/plain"})
    assert r.status_code == 415 and "text/csv" in r.json()["detail"]
    for ct in ("text/plain", "application/x-www-form-urlencoded", "multipart/form-data; boundary=x", None):
        h = {"content-type": ct} if ct else {}
        r = client.post("/api/jobs", content=b'{"session_id": "x", "method": "li"}', headers=h)
        assert r.status_code == 415, ct
    r = client.post("/api/jobs", content=b'{"session_id": "x", "method": "li"}', headers={"content-type": "application/json; charset=utf-8"})
    assert r.status_code != 415
    r = client.request("DELETE", "/api/jobs/nope", content=b"x", headers={"content-type": "text/plain"})
    assert r.status_code == 415 and "no request body" in r.json()["detail"]
    assert client.request("DELETE", "/api/jobs/nope").status_code == 404


def test_body_limit(client):
    big = b'{"name": "' + b"a" * (65 * 1024) + b'", "color": "#000000"}'
    r = client.post("/api/labels/classes", content=big, headers={"content-type": "application/json"})
    assert r.status_code == 413

    def chunks():
        for _ in range(100):
            yield b"a" * 1024

    r = client.post("/api/labels/classes", content=chunks(), headers={"content-type": "application/json"})
    assert r.status_code == 413
    r = client.post("/api/labels/classes", content=iter([b'{"name": "chunked", ', b'"color": "#010203"}']),
                    headers={"content-type": "application/json"})
    assert r.status_code == 200 and r.json()["name"] == "chunked"
    assert client.get("/api/health").status_code == 200


def test_websocket_origin(client):
    with pytest.raises(WebSocketDisconnect) as exc:
        with client.websocket_connect("/api/tabs/abc/events", headers={"origin": "http://evil.example"}) as ws:
            ws.receive_text()
    assert exc.value.code == 1008
    with pytest.raises(WebSocketDisconnect) as exc:
        with client.websocket_connect("/viser/abc", headers={"origin": "http://localhost:1234"}) as ws:
            ws.receive_text()
    assert exc.value.code == 1008
    with pytest.raises(WebSocketDisconnect) as exc:
        with client.websocket_connect("/api/tabs/abc/events", headers={"host": "evil.example"}) as ws:
            ws.receive_text()
    assert exc.value.code == 1008
    # the app's own origin is let through (no viser here: the stream answers an error and closes)
    own = {"host": "127.0.0.1:8000", "origin": "http://127.0.0.1:8000"}  # (the test client's WebSocket says testserver)
    with client.websocket_connect("/api/tabs/abc/events", headers=own) as ws:
        assert ws.receive_json()["type"] == "error"


def test_serve_allow_host_option():
    from typer.testing import CliRunner

    from terrainstudio.cli import app

    out = CliRunner().invoke(app, ["serve", "--help"], env={"COLUMNS": "200"}).output
    assert "--allow-host" in out and "--max-body-mb" in out


def test_tabs_per_client_bounded_and_reaped(small_session):
    """3,000 tab ids from one client leave at most max_tabs_per_client tabs (and worker threads);
    idle tabs expire; a client whose tabs all have a connected view gets 429."""
    import threading
    import time

    from terrainstudio.server.viewer import ViewerManager
    from terrainstudio.workspace import SessionCatalogue
    from terrainstudio.workspace.errors import TooMany

    viz = ViewerManager(SessionCatalogue(small_session.parent), viser_port=0)
    try:
        viz.max_tabs_per_client = 8
        before = threading.active_count()
        for i in range(3000):
            viz.set_state(f"tab{i:05d}", {"session_id": "run", "frame": 1}, owner="10.0.0.1")
        viz.set_state("other0001", {"session_id": "run"}, owner="10.0.0.2")
        mine = [t for t in viz.tabs() if t.owner == "10.0.0.1"]
        assert len(mine) == 8 and {t.id for t in mine} == {f"tab{i:05d}" for i in range(2992, 3000)}
        time.sleep(0.5)  # closed tabs' workers end
        assert threading.active_count() <= before + 9 + 2
        viz.tab_idle_s = 0.0
        viz.set_state("other0002", {"session_id": "run"}, owner="10.0.0.2")  # creating a tab reaps the expired ones
        assert [t.id for t in viz.tabs()] == ["other0002"]
        viz.tab_idle_s = 600.0
        for t in [viz.tab(f"conn{i:04d}", owner="10.0.0.3") for i in range(8)]:
            t.client = object()  # a connected 3D view is never closed for room
        with pytest.raises(TooMany):
            viz.tab("conn9999", owner="10.0.0.3")
    finally:
        for t in viz.tabs():
            t.client = None
        viz.stop()


def test_stroke_work_bounded(tmp_path):
    """The probe: 20,000 points of radius 1000 took 100 s; now refused at once with a 400-class
    LabelError, while a stroke of the same points with a small brush is rasterised."""
    import time

    import numpy as np

    from terrainstudio.labels.holds import rasterise_stroke, stroke_work
    from terrainstudio.labels.holds_store import MAX_STROKE_WORK, HoldStore, LabelError
    from terrainstudio.labels.store import LabelStore

    hs = HoldStore(LabelStore(tmp_path / "labels.sqlite"))
    pts = (np.cumsum(np.random.default_rng(0).normal(size=(20000, 2)), 0) * 0.02 + [320, 240]).tolist()
    t0 = time.perf_counter()
    with pytest.raises(LabelError, match="pixel tests"):
        hs.add_stroke("s", "cam", 0, (480, 640), "brush", 1, 1000, pts)
    assert time.perf_counter() - t0 < 2.0
    assert stroke_work(pts, 1000, (480, 640)) > MAX_STROKE_WORK
    r = hs.add_stroke("s", "cam", 0, (480, 640), "brush", 1, 2, pts)
    assert r.version == 1
    # per-segment boxes give the pixels of the whole-box rule (a brute force of d^2 <= r^2)
    few = np.array([[5.2, 7.9], [30.1, 12.4], [31.0, 40.5], [2.0, 44.0]])
    bbox, bits = rasterise_stroke(few, 4.5, (48, 64))
    yy, xx = np.mgrid[0:48, 0:64] + 0.5
    ref = np.zeros((48, 64), bool)
    for a, b in zip(few[:-1], few[1:]):
        d = b - a
        t = np.clip(((xx - a[0]) * d[0] + (yy - a[1]) * d[1]) / (d @ d), 0, 1)
        ref |= (xx - a[0] - t * d[0]) ** 2 + (yy - a[1] - t * d[1]) ** 2 <= 4.5 ** 2
    full = np.zeros((48, 64), bool)
    x0, y0, w, h = bbox
    full[y0:y0 + h, x0:x0 + w] = bits
    assert np.array_equal(full, ref)


def test_pending_jobs_bounded():
    import threading

    from terrainstudio.workspace.errors import TooMany
    from terrainstudio.workspace.jobs import JobKind, JobService

    gate = threading.Event()
    js = JobService(max_pending=5)
    js.register_kind(JobKind("wait", lambda ctx, p: gate.wait(10)))
    jobs = [js.submit("wait") for _ in range(5)]
    with pytest.raises(TooMany, match="at most 5 queued or running"):
        js.submit("wait")
    gate.set()
    for j in jobs:
        assert j.finished_event.wait(10)
    assert js.submit("wait").id  # room again once they finished


def test_direct_viser_connection_with_origin_is_never_linked(tmp_path):
    """viser's own port checks no Origin: a page that speaks viser's protocol to it directly (its
    WebSocket carries the page's Origin) is never linked to a tab; the app's proxy (no Origin) is."""
    import asyncio

    import msgspec
    import viser
    import websockets
    from viser._messages import ViewerCameraMessage

    from terrainstudio.server.viewer import ViewerManager
    from terrainstudio.workspace import SessionCatalogue

    viz = ViewerManager(SessionCatalogue(tmp_path), viser_port=0)
    cam = msgspec.msgpack.encode(ViewerCameraMessage((1, 0, 0, 0), (0, 0, 5), 1.0, 0.01, 100.0, 480, 640, (0, 0, 0),
                                                     (0, 0, 1)).as_serializable_dict())

    async def connect(origin, tab):
        async with websockets.connect(f"ws://127.0.0.1:{viz.port}/tab/{tab}", subprotocols=[f"viser-v{viser.__version__}"],
                                      origin=origin, max_size=None) as ws:
            await ws.send(cam)  # viser counts a client as connected after its first camera message
            await asyncio.sleep(1.0)

    try:
        asyncio.run(connect(None, "tabproxy01"))
        asyncio.run(connect("http://evil.example", "tabevil001"))
        asyncio.run(connect("http://127.0.0.1:1", "tabevil002"))
        assert [t.id for t in viz.tabs()] == ["tabproxy01"]
    finally:
        viz.stop()
