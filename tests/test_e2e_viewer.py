"""End-to-end: the session browser and session view in headless Chromium (Playwright), checked
against the server-side viser scene of each tab.

One browser and one server (with viser) per module; small sessions (64 x 64 maps) and a small
viewport keep SwiftShader's software WebGL cheap; every wait is on a condition (the tab's scene
is read with ``?wait=`` so the server answers as soon as the state is applied), never a fixed sleep.

Set ``TS_SCREENSHOT_DIR`` (e.g. ``docs/img``) to keep the screenshots of the main views (JPEG, taken
at 1600 x 1000; the test's own viewport is smaller); scripts/screenshots.py takes the learned-model one.
"""

from __future__ import annotations

import os
import time
from pathlib import Path

import httpx
import numpy as np
import pytest

from terrainstudio.sessions import SessionReader, SessionWriter
from terrainstudio.testing.synthetic import make_synthetic_session
from _support import serve

pytestmark = pytest.mark.e2e

SHOTS = os.environ.get("TS_SCREENSHOT_DIR")
VIEWPORT = {"width": 1600, "height": 1000} if SHOTS else {"width": 1100, "height": 720}
# the labels, paint and rerun panels: each mounts once, when the page's store has the session
PANELS = ["#lb-root", "#paint", "#rerun-panel"]


def _bare_session(out: Path, name: str = "bare_import", n: int = 30) -> Path:
    """Frames only, like a bag import without point clouds or images: no keyframes, no cameras."""
    with SessionWriter(out, name, "tracked_flippers") as w:
        t = np.arange(n, dtype=np.int64) * 100_000_000
        pose = np.zeros((n, 6))
        pose[:, 0] = np.linspace(0.0, 3.0, n)
        w.set_frames(t, pose, odom=pose.copy())
    return out / name


@pytest.fixture(scope="module")
def data_dir(tmp_path_factory):
    d = tmp_path_factory.mktemp("e2e")
    make_synthetic_session(d, "demo_run", n_frames=60, n_keyframes=4, grid_shape=(64, 64), n_images=4,
                           image_size=(160, 120), lidar_points=200)
    _bare_session(d)
    return d


def _serve(app):
    return serve(app, ws="websockets-sansio")


@pytest.fixture(scope="module")
def server(data_dir):
    from terrainstudio.server import create_app

    app = create_app(data_dir)
    with _serve(app) as base:
        yield base, app


def _shot(page, name: str) -> None:
    """Keep a screenshot ``name`` (a JPEG, small enough for the README) when TS_SCREENSHOT_DIR is set."""
    if SHOTS:
        Path(SHOTS).mkdir(parents=True, exist_ok=True)
        if page.query_selector("#viewer"):  # viser's own notices (e.g. "software WebGL") are not the app's
            page.frame_locator("#viewer").locator("body").evaluate(
                "b => b.ownerDocument.querySelectorAll('.mantine-Notification-root, .mantine-Notifications-notification').forEach((e) => e.remove())")
        page.screenshot(path=str(Path(SHOTS) / name), type="jpeg", quality=80)


def _scene(base: str, tab: str, wait: float = 0.0) -> dict:
    return httpx.get(f"{base}/api/tabs/{tab}/scene", params={"wait": wait} if wait else None, timeout=wait + 20).json()


def _wait_scene(base: str, tab: str, pred, timeout: float = 90.0) -> dict:
    """The tab's scene once it is applied and ``pred`` holds (the server blocks up to 2 s per poll
    until the latest state is applied, so this returns right after the update)."""
    t0 = time.time()
    last = None
    while time.time() - t0 < timeout:
        last = _scene(base, tab, wait=2.0)
        if last.get("connected") and last.get("scene") and last["applied_version"] >= last["version"] and pred(last):
            return last
        time.sleep(0.15)
    raise AssertionError(f"scene of tab {tab} did not reach the expected state: {str(last)[:800]}")


def _new_page(browser, errors: list | None = None):
    page = browser.new_page(viewport=VIEWPORT)
    page.set_default_timeout(120000)  # software WebGL on a shared CPU is slow
    if errors is not None:
        page.on("pageerror", lambda e: errors.append(str(e)))
    return page


def _panels_mounted_once(page) -> None:
    for sel in PANELS:
        page.wait_for_selector(sel, state="attached")
    assert page.evaluate(f"{PANELS!r}.map((s) => document.querySelectorAll(s).length)") == [1] * len(PANELS)


def _open_index(browser, base: str):
    errors: list = []
    page = _new_page(browser, errors)
    page.goto(base + "/")
    page.wait_for_selector("a.session-link")
    return page, errors


# the session page of the first test, reused by later tests of this module while it is open: a viser
# page costs ~10-15 s of software-WebGL start-up on this machine (its iframe shares the page's main thread)
_SHARED: dict = {}


def _shared_session_page(browser, base: str):
    """``(page, errors, tab)`` of a demo_run session page, reused when the first test left one open."""
    got = _SHARED.get(base)
    if got is not None and not got[0].is_closed():
        page, errors = got
        page.evaluate("window.TS.seek(0)")
        return page, errors
    page, errors = _open_session(browser, base, "demo_run", 60)
    _SHARED[base] = (page, errors)
    return page, errors


def _open_session(browser, base: str, sid: str, n_frames: int):
    errors: list = []
    page = _new_page(browser, errors)
    page.goto(f"{base}/session/{sid}")
    page.wait_for_function(f"window.TS && window.TS.nFrames === {n_frames}", polling=100)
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


def _real_click_reports_the_cell(page, app, tab: str, reader: SessionReader) -> None:
    t = app.state.ts.viz.tab(tab)
    canvas = page.frame_locator("#viewer").locator("canvas").first
    canvas.wait_for()
    box = canvas.bounding_box()
    assert box and box["width"] > 100 and box["height"] > 100, box
    cx, cy = box["x"] + box["width"] / 2, box["y"] + box["height"] / 2
    before = t.last_click
    page.mouse.move(cx, cy)
    page.mouse.down()
    page.mouse.up()
    page.wait_for_function("document.querySelector('#cell-report').textContent.includes('(frame 0, keyframe 0, hit ')", polling=100)
    rep = t.last_click
    assert rep is not None and rep is not before and rep["ray"]["source"] == "viser"
    cam = t.client.camera
    o, d = np.asarray(rep["ray"]["origin"]), np.asarray(rep["ray"]["direction"])
    fwd = np.asarray(cam.look_at) - np.asarray(cam.position)
    cos = float(d @ fwd / np.linalg.norm(d) / np.linalg.norm(fwd))
    assert cos > np.cos(np.radians(3.0)), (d, fwd)  # the centre pixel looks along the view axis
    np.testing.assert_allclose(o, cam.position, atol=0.05)
    hit = np.asarray(rep["hit"]["point"])
    assert np.linalg.norm(np.cross(hit - o, d)) / np.linalg.norm(d) < 1e-3  # the hit lies on the ray
    from terrainstudio.viz.scene_data import FrameMaps

    hit_map = FrameMaps.load(reader, 0).maps[rep["hit"]["map"]]  # the first visible map on the ray
    assert hit[2] == pytest.approx(float(hit_map.sample_world(hit[None, :2])[0]), abs=0.02)  # ... and on the terrain
    assert f"hit {rep['hit']['map']})" in page.inner_text("#cell-report")
    g = rep["maps"]["ground_truth"]
    assert g["inside"] and f"ground_truth [{g['i']}, {g['j']}]" in page.inner_text("#cell-report")
    assert g["layers"]["elevation"] == pytest.approx(float(reader.ground_truth_heightmap(0).elevation[g["i"], g["j"]])
                                                     + float(reader.poses[int(reader.keyframe_indices[0])][2]), abs=1e-5)


def test_session_view_scrub_layers_and_jobs(server, browser, data_dir):
    base, app = server
    reader = SessionReader(data_dir / "demo_run")
    page, errors = _open_index(browser, base)
    assert "demo_run" in page.inner_text("#sessions")
    _shot(page, "session_browser.jpg")
    page.click('a.session-link[href$="/session/demo_run"]')
    page.wait_for_function("window.TS && window.TS.nFrames === 60", polling=100)
    _panels_mounted_once(page)
    tab = page.evaluate("window.TS.tabId")
    _wait_scene(base, tab, lambda s: s["scene"]["frame"] == 0)

    # a real mouse click in the viser iframe, on the terrain at the centre of the 3D canvas: viser
    # sends the click ray, the server intersects it with the shown meshes (open3d) and the page shows
    # the cell report. The centre pixel's ray is the camera's viewing direction.
    _real_click_reports_the_cell(page, app, tab, reader)
    # the click gave the 3D view the keyboard: space (a page key) still reaches the page; Escape
    # hands the focus back so the arrows step frames again (inside the view they move the camera)
    assert page.evaluate("document.activeElement.id") == "viewer"
    page.keyboard.press("Space")
    page.wait_for_function("document.querySelector('#play').textContent.includes('pause')", polling=100)
    page.keyboard.press("Space")
    page.wait_for_function("document.querySelector('#play').textContent.includes('play')", polling=100)
    page.keyboard.press("Escape")
    page.wait_for_function("document.activeElement.id !== 'viewer'", polling=100)
    page.evaluate("window.TS.seek(0)")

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
    page.wait_for_function("document.querySelector('#cell-report').textContent.includes('ground_truth [')", polling=100)
    _shot(page, "session_view.jpg")

    # run li + pose (solve on the li map) for this frame; read the Table I cells
    page.evaluate("window.TS.showTab('infer')")  # the side panel's tabs (web/tabs.js)
    page.select_option("#pose-map", "li")
    page.click("#run-pose-frame")
    page.wait_for_function(
        "() => { const c = document.querySelector('tr[data-row=\"all.roll\"] td[data-col=\"li\"]'); return c && c.textContent !== '—'; }",
        timeout=600000, polling=200)
    page.wait_for_selector('tr[data-row="all.heightmap"] td[data-col="li"]')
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
    page.wait_for_function("[...document.querySelectorAll('#robot-map option')].some(o => o.value === 'predicted:li')", polling=100)
    page.evaluate("window.TS.showTab('view')")
    page.check("#show_solver")  # the solver's robot is a toggle (one robot by default)
    page.select_option("#robot-map", "predicted:li")
    sc = _wait_scene(base, tab, lambda s: s["scene"]["robot"]["map"] == "predicted:li"
                     and (s["scene"]["solver"] or {}).get("status") == "shown", timeout=300)
    assert sc["scene"]["solver"]["origin"] == "cache"
    page.select_option("#color-mode", "error")
    _wait_scene(base, tab, lambda s: s["scene"]["maps"]["predicted:li"].get("color_mode") == "error")
    if SHOTS:
        time.sleep(2.0)  # let the software renderer draw the new colours before the picture
    page.evaluate("window.TS.showTab('infer')")  # Table I and the error plots in the picture
    _shot(page, "session_results.jpg")
    assert not errors, errors
    _SHARED[base] = (page, errors)  # the next tests go on in this page (its tab keeps its own state)


def test_labels_overlay_in_the_3d_view(server, browser, data_dir):
    """Transitions marked with keys, propagated with the labels panel's button: the tab's viser
    scene gets the labelled cells in the class colours (checked at a known labelled cell of the
    label map) and the footholds; the page's layer row switches it off and on."""
    base, app = server
    page, errors = _shared_session_page(browser, base)
    tab = page.evaluate("window.TS.tabId")
    _wait_scene(base, tab, lambda s: s["scene"]["frame"] == 0)
    page.evaluate("window.TS.showTab('labels')")
    page.wait_for_selector("#labels-panel button", timeout=60000)
    classes = httpx.get(f"{base}/api/labels/classes").json()
    # class 3 ("grass" by default) from frame 0, class 5 from frame 30 (keys 3 and 5 at those frames)
    page.evaluate("document.activeElement && document.activeElement.blur()")  # keys go to the page
    page.keyboard.press("Digit3")
    page.evaluate("window.TS.seek(30)")
    page.keyboard.press("Digit5")
    t0 = time.time()
    while len(httpx.get(f"{base}/api/sessions/demo_run/labels").json()["transitions"]) < 2:
        assert time.time() - t0 < 60, "the key presses did not reach the label store"
        time.sleep(0.1)
    page.click("#lb-propagate")
    sc = _wait_scene(base, tab, lambda s: (s["scene"].get("labels") or {}).get("available") is True
                     and s["scene"]["frame"] == 30, timeout=120)
    lab = sc["scene"]["labels"]
    z = np.load(data_dir / "demo_run" / "derived" / "labels" / "label_map.npz")
    label, res, center = z["label"], float(z["resolution"]), np.asarray(z["center"], float)
    assert lab["visible"] and lab["n_cells"] == int((label > 0).sum()) > 0
    assert set(lab["cells_per_class"]) <= {"3", "5"} and lab["n_footholds"] > 0
    # the meshes the tab's viser client got: the quad of a known labelled cell on the shown terrain
    # is in the mesh of its class, whose colour is the vocabulary's
    tscene = app.state.ts.viz.tab(tab).scene
    cells = tscene.label_handles()["cells"]
    assert lab["n_drawn"] > 0 and set(cells) == {int(c) for c in lab["drawn_per_class"]}
    c0 = min(cells)
    v = np.asarray(cells[c0].vertices).reshape(-1, 4, 3)
    centre = v[len(v) // 2, :, :2].mean(0)
    i, j = np.floor((centre - (center - np.array(label.shape) * res / 2)) / res).astype(int)
    assert int(label[i, j]) == c0  # the label map's class of that cell
    want = next(c["color"] for c in classes if c["id"] == c0)
    assert tuple(int(x) for x in cells[c0].color) == tuple(int(want[n:n + 2], 16) for n in (1, 3, 5))
    assert cells[c0].opacity == pytest.approx(lab["opacity"])
    feet = tscene.label_handles()["feet"]
    assert len(feet.points) == lab["n_footholds"]
    # the layer row of the page switches the overlay
    page.evaluate("window.TS.showTab('view')")
    page.wait_for_selector('input[data-layer="labels"]', timeout=60000)
    page.uncheck('input[data-layer="labels"]')
    _wait_scene(base, tab, lambda s: s["scene"]["labels"]["visible"] is False)
    assert not any(h.visible for h in tscene.label_handles()["cells"].values())
    page.check('input[data-layer="labels"]')
    _wait_scene(base, tab, lambda s: s["scene"]["labels"]["visible"] is True)
    if SHOTS:
        time.sleep(2.0)
    page.evaluate("window.TS.showTab('labels')")
    _shot(page, "session_labels.jpg")
    assert not errors, errors


def test_two_tabs_show_their_own_frames(server, browser, data_dir):
    base, _ = server
    reader = SessionReader(data_dir / "demo_run")
    # one tab of the earlier tests (if still open) and a new one
    pages = [_shared_session_page(browser, base)[0], _open_session(browser, base, "demo_run", 60)[0]]
    tabs = [p.evaluate("window.TS.tabId") for p in pages]
    for tab in tabs:
        _wait_scene(base, tab, lambda s: s["scene"]["frame"] == 0)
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
    _SHARED.pop(base, None)


def test_imported_session_without_keyframes_or_cameras(server, browser):
    """A bag import without point clouds or images opens: the panels mount, the 3D view shows the
    robot and no map, scrubbing works, no page error."""
    base, _ = server
    page, errors = _open_session(browser, base, "bare_import", 30)
    _panels_mounted_once(page)
    tab = page.evaluate("window.TS.tabId")
    sc = _wait_scene(base, tab, lambda s: s["scene"]["frame"] == 0)
    assert sc["scene"]["maps"] == {} and sc["scene"]["keyframe"] is None
    page.keyboard.press("ArrowRight")
    sc = _wait_scene(base, tab, lambda s: s["scene"]["frame"] == 1)
    assert sc["scene"]["robot"]["position"][0] == pytest.approx(3.0 / 29, abs=1e-6)
    page.wait_for_selector("#labels-panel button", state="attached")
    page.wait_for_selector("#rerun-panel", state="attached")
    assert "no cameras" in page.inner_text("#camera-panel")
    assert page.inner_text("#status") == "" or "error" not in page.get_attribute("#status", "class")
    assert not errors, errors
    page.close()


def test_panels_mount_without_the_3d_view(data_dir, browser):
    """Without viser (PUT /api/tabs answers 503) the page still loads the session: the labels, paint
    and rerun panels mount once, the timeline works and the 3D view says why it is off."""
    from terrainstudio.server import create_app

    app = create_app(data_dir, start_viser=False)
    with _serve(app) as base:
        page, errors = _open_session(browser, base, "demo_run", 60)
        page.wait_for_selector("#viewer-off")
        assert "3D view unavailable" in page.inner_text("#viewer-off")
        _panels_mounted_once(page)
        page.wait_for_selector("#labels-panel button", state="attached")
        page.wait_for_selector("#rerun-panel", state="attached")
        page.wait_for_selector("#paint-panel[data-mounted]", state="attached")
        page.keyboard.press("ArrowRight")
        page.wait_for_function("window.TS.frame === 1", polling=100)
        page.wait_for_function("document.querySelector('#camera-img').src.includes('/frames/1')", polling=100)
        assert not errors, errors
        page.close()


def test_token_protected_viewer_works_through_the_proxy(data_dir, browser):
    """With a token (as when bound to non-loopback) the page, its API calls, the viser iframe and
    both WebSockets work with ?token= once, and nothing works without it."""
    from terrainstudio.server import create_app

    app = create_app(data_dir, token="e2e-token")
    with _serve(app) as base:
        assert httpx.get(base + "/viser/abcd1234/").status_code == 401
        assert httpx.get(base + "/api/sessions").status_code == 401
        page = _new_page(browser)
        page.goto(base + "/?token=e2e-token")
        page.click('a.session-link[href*="/session/demo_run"]')
        page.wait_for_function("window.TS && window.TS.nFrames === 60", polling=100)
        tab = page.evaluate("window.TS.tabId")
        h = {"Authorization": "Bearer e2e-token"}
        t0 = time.time()
        while time.time() - t0 < 120:
            r = httpx.get(f"{base}/api/tabs/{tab}/scene", params={"wait": 2}, headers=h, timeout=20).json()
            if r["connected"] and r.get("scene"):
                break
            time.sleep(0.1)
        assert r["connected"] and r["scene"]["frame"] == 0
        page.close()
