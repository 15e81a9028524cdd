"""Cross-site requests from a real browser (issue 14): a page on another origin (another local port)
tries every state-changing route listed in /openapi.json (a new route is covered automatically) by
fetch (no-cors text/plain, and cors for PUT / DELETE) and by form posts, and opens both WebSockets;
nothing gets through and nothing changes. A DNS-rebinding name for the server is refused by its
Host check. The app's own page still works."""

from __future__ import annotations

import re

import httpx
import pytest
from fastapi import FastAPI
from fastapi.responses import HTMLResponse

from _support import CHROMIUM_ARGS, serve

pytestmark = pytest.mark.e2e
pytest.importorskip("playwright")

FILL = {"session_id": "run", "camera": "front", "m": "0", "job_id": "nope", "tab_id": "tabevil01"}


class Recorder:
    """ASGI wrapper that records (method, path, status, origin) of every request the app answers."""

    def __init__(self, app):
        self.app, self.seen = app, []

    async def __call__(self, scope, receive, send):
        if scope["type"] not in ("http", "websocket"):
            return await self.app(scope, receive, send)
        origin = dict(scope.get("headers", [])).get(b"origin", b"").decode()
        rec = {"method": scope.get("method", "WS"), "path": scope["path"], "status": None, "origin": origin}
        self.seen.append(rec)

        async def spy(msg):
            if msg["type"] == "http.response.start":
                rec["status"] = msg["status"]
            elif msg["type"] == "websocket.accept":
                rec["status"] = 101
            elif msg["type"] == "websocket.close" and rec["status"] is None:
                rec["status"] = msg.get("code", 1000)
            await send(msg)

        return await self.app(scope, receive, spy)


EVIL_PAGE = """<!doctype html><html><body><h1>a page on another origin</h1><script>
window.attack = async (target, routes) => {
  const out = [];
  for (const [method, path] of routes) {
    const url = target + path + (path.includes("?") ? "&" : "?") + "base_version=0";
    try {
      if (method === "POST") await fetch(url, {method, mode: "no-cors", body: "session,t_start,class\\nrun,0,grass\\n",
                                               headers: {"Content-Type": "text/plain"}});
      else await fetch(url, {method, mode: "cors", body: "x", headers: {"Content-Type": "text/plain"}});
      out.push([method, path, "sent"]);
    } catch (e) { out.push([method, path, "blocked: " + e.message]); }
    if (method === "POST") {
      for (const enctype of ["text/plain", "application/x-www-form-urlencoded"]) {
        const frame = document.createElement("iframe"); frame.name = "f" + Math.random().toString(36).slice(2);
        document.body.append(frame);
        const form = document.createElement("form");
        form.method = "POST"; form.action = url; form.enctype = enctype; form.target = frame.name;
        const i = document.createElement("input"); i.name = '{"name": "pwned", "color": "#000000", "x": "'; i.value = '"}';
        form.append(i); document.body.append(form);
        await new Promise((res) => { frame.onload = res; form.submit(); setTimeout(res, 3000); });
      }
    }
  }
  const ws = (u) => new Promise((res) => {
    const s = new WebSocket(u); let opened = false;
    s.onopen = () => { opened = true; }; s.onclose = () => res(opened); s.onerror = () => {};
    setTimeout(() => res(opened), 5000);
  });
  const wsTarget = target.replace("http", "ws");
  out.push(["WS", "/api/tabs/tabevil01/events", await ws(wsTarget + "/api/tabs/tabevil01/events")]);
  out.push(["WS", "/viser/tabevil01", await ws(wsTarget + "/viser/tabevil01")]);
  return out;
};
</script></body></html>"""


@pytest.fixture(scope="module")
def servers(small_session, copy_session):
    from terrainstudio.server.app import create_app

    data = copy_session(small_session).parent
    rec = Recorder(create_app(data, viser_port=0))
    evil = FastAPI()

    @evil.get("/")
    def page():
        return HTMLResponse(EVIL_PAGE)

    with serve(rec, ws="websockets-sansio") as base, serve(evil) as evil_base:
        yield base, evil_base, rec


def _state(base):
    lab = httpx.get(f"{base}/api/sessions/run/labels").json()
    holds = httpx.get(f"{base}/api/sessions/run/holds/front/0/state").json()
    return {"labels": (lab["version"], lab["transitions"]), "classes": httpx.get(f"{base}/api/labels/classes").json(),
            "jobs": httpx.get(f"{base}/api/jobs").json()["jobs"], "holds": holds["version"],
            "tab": httpx.get(f"{base}/api/tabs/tabevil01").status_code}


def test_foreign_page_changes_nothing(servers, chromium_path):
    from playwright.sync_api import sync_playwright

    base, evil_base, rec = servers
    doc = httpx.get(f"{base}/openapi.json").json()
    routes = []
    for path, ops in doc["paths"].items():
        for method in ops:
            if method.upper() in ("POST", "PUT", "PATCH", "DELETE"):
                routes.append([method.upper(), re.sub(r"\{(\w+)\}", lambda m: FILL.get(m.group(1), "x"), path)])
    assert len(routes) >= 15 and ["POST", "/api/sessions/run/labels/import"] in routes
    before = _state(base)
    port = base.rsplit(":", 1)[1]
    with sync_playwright() as p:
        browser = p.chromium.launch(executable_path=chromium_path, headless=True,
                                    args=CHROMIUM_ARGS + ["--host-resolver-rules=MAP rebind.test 127.0.0.1"])
        page = browser.new_page()
        page.goto(evil_base + "/")
        rec.seen.clear()
        out = page.evaluate("([t, r]) => window.attack(t, r)", [base, routes])
        # DNS rebinding: a name that resolves to the server is refused by the Host check
        r = page.goto(f"http://rebind.test:{port}/api/health")
        assert r.status == 400 and "host" in r.text()
        # the app's own page keeps working (same origin: its Origin is accepted)
        page.goto(base + "/")
        own = page.evaluate("""async () => (await fetch('/api/labels/classes', {method: 'POST', body: JSON.stringify(
            {name: 'own page', color: '#123456'}), headers: {'Content-Type': 'application/json'}})).status""")
        assert own == 200
        browser.close()
    assert ["WS", "/api/tabs/tabevil01/events", False] in out and ["WS", "/viser/tabevil01", False] in out
    evil_origin = evil_base
    foreign = [s for s in rec.seen if s["origin"] == evil_origin]
    unsafe = [s for s in foreign if s["method"] in ("POST", "PUT", "PATCH", "DELETE")]
    posts = {s["path"] for s in unsafe if s["method"] == "POST"}
    assert posts == {p for m, p in routes if m == "POST"}, "every POST reached the server (and was refused)"
    assert all(s["status"] == 403 for s in unsafe), [s for s in unsafe if s["status"] != 403]
    assert all(s["status"] == 1008 for s in foreign if s["method"] == "WS"), [s for s in foreign if s["method"] == "WS"]
    after = _state(base)
    after["classes"] = [c for c in after["classes"] if c["name"] != "own page"]
    assert after == before
    print(f"{len(unsafe)} cross-site requests refused (403), {len(foreign) - len(unsafe)} pre-flights / WebSockets refused")


def test_stale_tab_cannot_delete_a_new_class(servers, chromium_path):
    """Two session pages: A adds a class; B, still on the older vocabulary, saves its class list
    (which lacks the new class): B gets the conflict message and the current classes, the class stays."""
    from playwright.sync_api import sync_playwright

    base = servers[0]
    with sync_playwright() as p:
        browser = p.chromium.launch(executable_path=chromium_path, headless=True, args=CHROMIUM_ARGS)
        a, b = browser.new_page(), browser.new_page()
        for pg in (b, a):
            pg.goto(f"{base}/session/run?tab=labels")  # the side panel's labels tab
            pg.wait_for_function("() => window.TS && window.TS.labels && window.TS.labels.classes.length > 0"
                                 " && document.querySelectorAll('.lb-vocab-row').length === window.TS.labels.classes.length"
                                 " && document.querySelector('#lb-new-name') && document.querySelector('#lb-save-vocab')", timeout=30_000, polling=200)
        n0 = len(httpx.get(f"{base}/api/labels/classes").json())
        a.bring_to_front()
        a.evaluate("""() => { document.querySelector('#lb-new-name').value = 'fresh snow';
                              document.querySelector('#lb-add-class').click(); }""")
        try:  # generous: with training jobs beside the suite on 2 cores this took over 20 s once
            a.wait_for_function("() => window.TS.labels.classes.some(c => c.name === 'fresh snow')", timeout=60_000, polling=200)
        except Exception:
            raise AssertionError(a.evaluate("() => [document.querySelector('#labels-msg')?.textContent,"
                                            " window.TS.labels.classes.map(c => c.name)]"))
        assert len(httpx.get(f"{base}/api/labels/classes").json()) == n0 + 1
        b.bring_to_front()
        b.evaluate("() => document.querySelector('#lb-save-vocab').closest('details').open = true")
        b.click("#lb-save-vocab")  # a real click: the button takes the focus
        try:
            b.wait_for_function("() => window.TS.labels.classes.some(c => c.name === 'fresh snow')", timeout=60_000, polling=200)
        except Exception:
            raise AssertionError(b.evaluate("() => [document.querySelector('#labels-msg')?.textContent, window.TS.labels.classesVersion,"
                                            " document.querySelectorAll('.lb-vocab-row').length]"))
        msg = b.evaluate("() => document.querySelector('#labels-msg')?.textContent || ''")
        names = [c["name"] for c in httpx.get(f"{base}/api/labels/classes").json()]
        assert "fresh snow" in names
        # B now holds the current version: its save goes through
        b.click("#lb-save-vocab")
        b.wait_for_function("() => (document.querySelector('#labels-msg')?.textContent || '').includes('classes saved')", timeout=60_000, polling=200)
        assert "fresh snow" in [c["name"] for c in httpx.get(f"{base}/api/labels/classes").json()]
        # and again (the rows were redrawn with the version they show: no spurious conflict)
        b.evaluate("() => { document.querySelector('#labels-msg').textContent = ''; }")
        b.click("#lb-save-vocab")
        b.wait_for_function("() => (document.querySelector('#labels-msg')?.textContent || '').includes('classes saved')", timeout=60_000, polling=200)
        browser.close()
    assert "another tab" in msg, msg
