"""End-to-end: the session browser and session view in headless Chromium (Playwright), checked
against the server-side viser scene of each tab.

Set ``TS_SCREENSHOT_DIR`` (e.g. ``docs/img``) to keep the screenshots of the main views.
"""

from __future__ import annotations

import os
import socket
import threading
import time
from pathlib import Path

import httpx
import numpy as np
import pytest

from terrainstudio.sessions import SessionReader
from terrainstudio.sessions.synthetic import make_synthetic_session

pytestmark = pytest.mark.e2e

ARGS = ["--no-sandbox", "--disable-gpu", "--disable-background-networking", "--disable-component-update",
        "--disable-sync", "--no-first-run", "--use-gl=swiftshader", "--enable-unsafe-swiftshader"]


@pytest.fixture(scope="module")
def data_dir(tmp_path_factory):
    d = tmp_path_factory.mktemp("e2e")
    make_synthetic_session(d, "demo_run", n_frames=60, n_keyframes=4, grid_shape=(128, 128), n_images=4,
                           image_size=(160, 120), lidar_points=400)
    return d


@pytest.fixture(scope="module")
def server(data_dir):
    import uvicorn

    from terrainstudio.server import create_app

    app = create_app(data_dir)
    s = socket.socket()
    s.bind(("127.0.0.1", 0))
    port = s.getsockname()[1]
    s.close()
    srv = uvicorn.Server(uvicorn.Config(app, host="127.0.0.1", port=port, log_level="warning", ws="websockets-sansio"))
    th = threading.Thread(target=srv.run, daemon=True)
    th.start()
    t0 = time.time()
    while not srv.started:
        assert time.time() - t0 < 60, "server did not start"
        time.sleep(0.1)
    yield f"http://127.0.0.1:{port}", app
    srv.should_exit = True
    th.join(10)


@pytest.fixture(scope="module")
def browser(chromium_path):
    from playwright.sync_api import sync_playwright

    with sync_playwright() as p:
        b = p.chromium.launch(executable_path=chromium_path, headless=True, args=ARGS)
        yield b
        b.close()


def _shot(page, name: str) -> None:
    d = os.environ.get("TS_SCREENSHOT_DIR")
    if d:
        Path(d).mkdir(parents=True, exist_ok=True)
        page.screenshot(path=str(Path(d) / name))


def _scene(base: str, tab: str) -> dict:
    return httpx.get(f"{base}/api/tabs/{tab}/scene", timeout=10).json()


def _wait_scene(base: str, tab: str, pred, timeout: float = 90.0) -> dict:
    t0 = time.time()
    last = None
    while time.time() - t0 < timeout:
        last = _scene(base, tab)
        if last.get("connected") and last.get("scene") and last["applied_version"] >= last["version"] and pred(last):
            return last
        time.sleep(0.3)
    raise AssertionError(f"scene of tab {tab} did not reach the expected state: {str(last)[:800]}")


def _open_session(browser, base: str):
    page = browser.new_page(viewport={"width": 1600, "height": 1000})
    page.set_default_timeout(120000)  # software WebGL on a shared CPU is slow
    errors = []
    page.on("pageerror", lambda e: errors.append(str(e)))
    page.goto(base + "/")
    page.wait_for_selector("a.session-link")
    return page, errors


def _check_frame(scene: dict, reader: SessionReader, k: int) -> None:
    s = scene["scene"]
    assert s["frame"] == k
    kf = int(reader.keyframe_for_frame(k))
    assert s["keyframe"] == kf
    pose_kf = np.asarray(reader.poses[int(reader.keyframe_indices[kf])])
    gt = reader.ground_truth_heightmap(kf).elevation
    m = s["maps"]["ground_truth"]
    assert m["visible"] and m["keyframe"] == kf
    np.testing.assert_allclose(m["position"], pose_kf[:3], atol=1e-6)
    assert m["n_vertices_known"] == int(np.isfinite(gt).sum())
    assert m["z_world_mean"] == pytest.approx(float(np.nanmean(gt)) + pose_kf[2], abs=1e-4)
    np.testing.assert_allclose(s["robot"]["position"], reader.poses[k][:3], atol=1e-6)
    np.testing.assert_allclose(s["robot"]["rpy"], reader.poses[k][3:], atol=1e-6)


def test_session_view_scrub_layers_and_jobs(server, browser, data_dir):
    base, app = server
    reader = SessionReader(data_dir / "demo_run")
    page, errors = _open_session(browser, base)
    assert "demo_run" in page.inner_text("#sessions")
    _shot(page, "session_browser.png")
    page.click("a.session-link")
    page.wait_for_function("window.TS && window.TS.nFrames === 60")
    tab = page.evaluate("window.TS.tabId")
    _wait_scene(base, tab, lambda s: s["scene"]["frame"] == 0)

    # keys: right x3, shift+right (big step = 60 / 20 = 3) -> frame 6; then the frame box -> 37
    for _ in range(3):
        page.keyboard.press("ArrowRight")
    page.keyboard.press("Shift+ArrowRight")
    sc = _wait_scene(base, tab, lambda s: s["scene"]["frame"] == 6)
    _check_frame(sc, reader, 6)
    page.fill("#frame-input", "37")
    page.press("#frame-input", "Enter")
    sc = _wait_scene(base, tab, lambda s: s["scene"]["frame"] == 37)
    _check_frame(sc, reader, 37)
    assert page.evaluate("window.TS.frame") == 37
    # the camera image follows the frame
    assert "/frames/37" in page.get_attribute("#camera-img", "src")

    # switch a layer off: the tab's viser scene hides it
    page.wait_for_selector('input[data-layer="input"]', timeout=30000)
    page.uncheck('input[data-layer="input"]')
    _wait_scene(base, tab, lambda s: s["scene"]["maps"]["input"]["visible"] is False)
    page.check('input[data-layer="input"]')
    _wait_scene(base, tab, lambda s: s["scene"]["maps"]["input"]["visible"] is True)

    # a pick straight down reports the cell of every map under it
    x, y = reader.poses[37][:2] + np.array([1.0, 0.5])
    rep = httpx.post(f"{base}/api/tabs/{tab}/pick", json={"origin": [x, y, 50.0], "direction": [0, 0, -1]}, timeout=180).json()
    assert rep["x"] == pytest.approx(x, abs=1e-6) and rep["y"] == pytest.approx(y, abs=1e-6)
    assert rep["maps"]["ground_truth"]["inside"] and "elevation" in rep["maps"]["ground_truth"]["layers"]
    page.wait_for_function("document.querySelector('#cell-report').textContent.includes('ground_truth [')")
    _shot(page, "session_view.png")

    # run li + pose (solve on the li map) for this frame; read the Table I cells
    page.select_option("#pose-map", "li")
    page.click("#run-pose-frame")
    page.wait_for_selector('tr[data-row="all.heightmap"] td[data-col="li"]', timeout=600000)
    page.wait_for_function(
        "() => { const c = document.querySelector('tr[data-row=\"all.roll\"] td[data-col=\"li\"]'); return c && c.textContent !== '—'; }",
        timeout=600000)
    res = httpx.get(f"{base}/api/sessions/demo_run/results").json()["table"]["blocks"]["all"]
    shown_hm = float(page.inner_text('tr[data-row="all.heightmap"] td[data-col="li"]'))
    shown_roll = float(page.inner_text('tr[data-row="all.roll"] td[data-col="li"]'))
    assert shown_hm == pytest.approx(res["heightmap"]["li"], abs=6e-4)
    assert shown_roll == pytest.approx(res["roll"]["li"], abs=6e-4)
    # the predicted map is now a layer of the scene; robot on it, the solver robot shown from the cache
    page.evaluate("window.TS.seek(36)")
    _wait_scene(base, tab, lambda s: s["scene"]["frame"] == 36)
    page.evaluate("window.TS.seek(37)")
    sc = _wait_scene(base, tab, lambda s: s["scene"]["frame"] == 37 and "predicted:li" in s["scene"]["maps"])
    page.wait_for_function("[...document.querySelectorAll('#robot-map option')].some(o => o.value === 'predicted:li')")
    page.select_option("#robot-map", "predicted:li")
    sc = _wait_scene(base, tab, lambda s: s["scene"]["robot"]["map"] == "predicted:li"
                     and (s["scene"]["solver"] or {}).get("status") == "shown", timeout=300)
    assert sc["scene"]["solver"]["origin"] == "cache"
    page.select_option("#color-mode", "error")
    _wait_scene(base, tab, lambda s: s["scene"]["maps"]["predicted:li"].get("color_mode") == "error")
    time.sleep(2.0)
    _shot(page, "session_results.png")
    assert not errors, errors
    page.close()


def test_two_tabs_show_their_own_frames(server, browser, data_dir):
    base, _ = server
    reader = SessionReader(data_dir / "demo_run")
    pages, tabs = [], []
    for _ in range(2):
        page, errors = _open_session(browser, base)
        page.click("a.session-link")
        page.wait_for_function("window.TS && window.TS.nFrames === 60")
        tab = page.evaluate("window.TS.tabId")
        _wait_scene(base, tab, lambda s: s["scene"]["frame"] == 0)
        pages.append(page)
        tabs.append(tab)
    assert tabs[0] != tabs[1]
    pages[0].evaluate("window.TS.seek(5)")
    pages[1].evaluate("window.TS.seek(50)")
    a = _wait_scene(base, tabs[0], lambda s: s["scene"]["frame"] == 5)
    b = _wait_scene(base, tabs[1], lambda s: s["scene"]["frame"] == 50)
    _check_frame(a, reader, 5)
    _check_frame(b, reader, 50)
    # moving one tab leaves the other where it was
    pages[1].evaluate("window.TS.seek(20)")
    _wait_scene(base, tabs[1], lambda s: s["scene"]["frame"] == 20)
    assert _scene(base, tabs[0])["scene"]["frame"] == 5
    assert pages[0].evaluate("window.TS.frame") == 5
    for p in pages:
        p.close()


def test_token_protected_viewer_works_through_the_proxy(data_dir, browser):
    """With a token (as when bound to non-loopback) the page, its API calls, the viser iframe and
    both WebSockets work with ?token= once, and nothing works without it."""
    import uvicorn

    from terrainstudio.server import create_app

    app = create_app(data_dir, token="e2e-token")
    s = socket.socket()
    s.bind(("127.0.0.1", 0))
    port = s.getsockname()[1]
    s.close()
    srv = uvicorn.Server(uvicorn.Config(app, host="127.0.0.1", port=port, log_level="warning", ws="websockets-sansio"))
    th = threading.Thread(target=srv.run, daemon=True)
    th.start()
    while not srv.started:
        time.sleep(0.1)
    base = f"http://127.0.0.1:{port}"
    try:
        assert httpx.get(base + "/viser/abcd1234/").status_code == 401
        assert httpx.get(base + "/api/sessions").status_code == 401
        page = browser.new_page()
        page.set_default_timeout(120000)
        page.goto(base + "/?token=e2e-token")
        page.click("a.session-link")
        page.wait_for_function("window.TS && window.TS.nFrames === 60")
        tab = page.evaluate("window.TS.tabId")
        h = {"Authorization": "Bearer e2e-token"}
        t0 = time.time()
        while time.time() - t0 < 120:
            r = httpx.get(f"{base}/api/tabs/{tab}/scene", headers=h, timeout=10).json()
            if r["connected"] and r.get("scene"):
                break
            time.sleep(0.5)
        assert r["connected"] and r["scene"]["frame"] == 0
        page.close()
    finally:
        srv.should_exit = True
        th.join(10)
