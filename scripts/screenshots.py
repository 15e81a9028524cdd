"""Retake the README screenshot of a learned model in the app (docs/img/session_models.jpg).

    .venv/bin/python scripts/screenshots.py [--out docs/img] [--model soft_r_kkt]

A copy of sample_data/outdoor_flexible is served by the app (with the shipped models/); the model
predicts the run's support terrain and the pose is solved on it (the app's own jobs, through the
HTTP API); then the session page, in headless Debian Chromium (Playwright) with the 3D view, shows
the model's map with the robot solved on it, its Table I / II column on the infer tab and the
pose-error strip under the timeline. Written as a JPEG (small: < 200 KB).

The other screenshots (session_browser / view / results / labels .jpg) come from the end-to-end
test of the viewer: ``TS_SCREENSHOT_DIR=docs/img .venv/bin/python -m pytest tests/test_e2e_viewer.py``.
"""

from __future__ import annotations

import argparse
import shutil
import sys
import tempfile
import threading
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
CHROMIUM = "/usr/bin/chromium"
ARGS = ["--no-sandbox", "--disable-gpu", "--disable-background-networking", "--disable-component-update", "--disable-sync",
        "--no-first-run"]


def _serve(app):
    import socket

    import uvicorn

    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        port = s.getsockname()[1]
    srv = uvicorn.Server(uvicorn.Config(app, host="127.0.0.1", port=port, log_level="warning", ws="websockets-sansio"))
    th = threading.Thread(target=srv.run, daemon=True)
    th.start()
    while not srv.started:
        if not th.is_alive():
            raise RuntimeError("the app did not start")
        time.sleep(0.05)
    return srv, th, f"http://127.0.0.1:{port}"


def _job(base: str, body: dict, timeout: float = 900.0) -> dict:
    import httpx

    r = httpx.post(f"{base}/api/jobs", json=body, timeout=60)
    r.raise_for_status()
    jid = r.json()["id"]
    t0 = time.time()
    while True:
        j = httpx.get(f"{base}/api/jobs/{jid}", timeout=30).json()
        if j["status"] not in ("queued", "running"):
            if j["status"] != "done":
                raise RuntimeError(f"job {body}: {j['status']}: {j.get('error')}")
            return j
        if time.time() - t0 > timeout:
            raise TimeoutError(f"job {body} still {j['status']} after {timeout} s")
        time.sleep(0.5)


def _scene(base: str, tab: str, pred, timeout: float = 300.0) -> dict:
    import httpx

    t0 = time.time()
    while True:
        sc = httpx.get(f"{base}/api/tabs/{tab}/scene", params={"wait": 2.0}, timeout=30).json()
        if sc.get("connected") and sc.get("scene") and sc["applied_version"] >= sc["version"] and pred(sc):
            return sc
        if time.time() - t0 > timeout:
            raise TimeoutError(f"the scene of tab {tab} did not settle: {str(sc)[:400]}")
        time.sleep(0.2)


def hide_viser_notices(page) -> None:
    """Remove viser's notifications (e.g. "Software WebGL rendering detected" of a headless
    browser) from the 3D view's iframe (same origin, through the app's proxy)."""
    frame = page.frame_locator("#viewer").locator("body")
    try:
        frame.evaluate("b => b.ownerDocument.querySelectorAll('.mantine-Notification-root, .mantine-Notifications-notification')"
                       ".forEach((e) => e.remove())")
    except Exception:  # no 3D view: nothing to hide
        pass


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--out", type=Path, default=ROOT / "docs" / "img")
    ap.add_argument("--model", default="soft_r_kkt")
    ap.add_argument("--session", default="outdoor_flexible")
    ap.add_argument("--frame", type=int, default=150, help="the frame shown")
    ap.add_argument("--quality", type=int, default=80, help="JPEG quality")
    a = ap.parse_args(argv)

    from playwright.sync_api import sync_playwright

    from terrainstudio.server import create_app

    tmp = Path(tempfile.mkdtemp(prefix="ts_shots_"))
    try:
        shutil.copytree(ROOT / "sample_data" / a.session, tmp / a.session, ignore=shutil.ignore_patterns("derived"))
        app = create_app(tmp)
        srv, th, base = _serve(app)
        try:
            import httpx

            names = [m["name"] for m in httpx.get(f"{base}/api/methods", timeout=30).json()["methods"]]
            if a.model not in names:
                raise SystemExit(f"--model: expected one of {names}, found {a.model!r}")
            sid = a.session
            _job(base, {"session_id": sid, "method": a.model, "frames": "all", "params": {}})
            _job(base, {"session_id": sid, "method": "pose", "frames": "all", "params": {"map": a.model}})
            with sync_playwright() as p:
                b = p.chromium.launch(executable_path=CHROMIUM, headless=True, args=ARGS)
                page = b.new_page(viewport={"width": 1600, "height": 1000})
                page.set_default_timeout(300_000)
                page.goto(f"{base}/session/{sid}?tab=infer&frame={a.frame}")
                page.wait_for_function("() => window.TS && window.TS.session && window.TS.tabId", polling=200)
                tab = page.evaluate("window.TS.tabId")
                layer = f"predicted:{a.model}"  # the scene's name of the model's map
                _scene(base, tab, lambda sc: layer in (sc["scene"].get("maps") or {}))
                httpx.put(f"{base}/api/tabs/{tab}", json={"robot_map": layer, "show_solver": True,
                                                           "layers": {"input": {"visible": False}}}, timeout=30)
                page.evaluate("() => { const s = document.querySelector('#show_solver'); if (s) s.checked = true; }")
                _scene(base, tab, lambda sc: sc["state"]["robot_map"] == layer and sc["state"]["frame"] == a.frame)
                page.wait_for_selector(f'#table-i th[data-col="{a.model}"]')
                page.wait_for_function("() => !document.querySelector('#error-strip-box').hidden", polling=200)
                page.wait_for_function("() => document.querySelector('#layers tbody tr')", polling=200)
                time.sleep(4.0)  # a screenshot, not a test: let the software renderer finish its frame
                hide_viser_notices(page)
                a.out.mkdir(parents=True, exist_ok=True)
                out = a.out / "session_models.jpg"
                page.screenshot(path=str(out), type="jpeg", quality=a.quality)
                b.close()
            print(f"wrote {out} ({out.stat().st_size / 1e3:.0f} KB)")
        finally:
            srv.should_exit = True
            th.join(10)
    finally:
        shutil.rmtree(tmp, ignore_errors=True)
    return 0


if __name__ == "__main__":
    sys.exit(main())
