"""The app as a user lives in it (issue 19), in a real headless Chromium (Playwright): the side
panels in tabs that remember their state, viser's developer panel folded away, the camera image
visible under the label overlay, the job list updated in place, ...

One browser (conftest ``browser``) and one server with viser per module; a 60-frame synthetic
session with 64 x 64 maps keeps software WebGL cheap. Every wait is on a condition.
"""

from __future__ import annotations

from contextlib import contextmanager

import pytest

from terrainstudio.testing.synthetic import make_synthetic_session
from _support import serve

pytestmark = pytest.mark.e2e
pytest.importorskip("playwright")

N = 60
VIEWPORT = {"width": 1400, "height": 950}  # the 950 px window
_APPS: dict = {}  # base URL -> the app (its workspace)


@pytest.fixture(scope="module")
def data_dir(tmp_path_factory):
    d = tmp_path_factory.mktemp("ux_e2e")
    make_synthetic_session(d, "demo_run", n_frames=N, n_keyframes=4, grid_shape=(64, 64), n_images=4,
                           image_size=(160, 120), lidar_points=200)
    _bare_session(d, "zz_bare", 30)
    return d


BARE_KEYFRAME = 12  # the bare run's only map comes at frame 12 (t = 1.2 s): the page opens before it


def _bare_session(out, name, n):
    """Frames and one late keyframe (like a bag import without images or point clouds, whose first
    map comes after the start): a second row for the browser."""
    import numpy as np

    from terrainstudio.core import Heightmap
    from terrainstudio.sessions import SessionWriter

    with SessionWriter(out, name, "tracked_flippers") as w:
        t = np.arange(n, dtype=np.int64) * 100_000_000
        pose = np.zeros((n, 6))
        pose[:, 0] = np.linspace(0.0, 3.0, n)
        w.set_frames(t, pose, odom=pose.copy())
        flat = Heightmap.zeros((16, 16), 0.1, (0.0, 0.0), "base_link")
        w.add_keyframe(BARE_KEYFRAME, flat, flat)


@pytest.fixture(scope="module")
def server(data_dir):
    from terrainstudio.server import create_app

    app = create_app(data_dir)
    with serve(app, ws="websockets-sansio") as base:
        _APPS[base] = app
        yield base


def _open(browser, url, viewport=VIEWPORT, context=None, viser=False):
    """A page at ``url`` once its session is loaded; without ``viser`` the 3D view's iframe is not
    loaded (its software WebGL would slow the test down; the page works without it)."""
    page = context.new_page() if context is not None else browser.new_page(viewport=viewport)
    page.set_default_timeout(90_000)
    if not viser:
        page.route("**/viser/**", lambda route: route.abort())
    page.goto(url)
    page.wait_for_function(f"() => window.TS && window.TS.nFrames === {N} && window.TS.session", polling=100)
    return page


@contextmanager
def _session_page(browser, url, viewport=VIEWPORT, viser=False, **context_args):
    """:func:`_open` in a fresh browser context (its own storage; ``context_args`` go to
    ``new_context``); the context closes with every page of it at the end (``page.context``: more pages)."""
    with browser.new_context(viewport=viewport, **context_args) as ctx:
        yield _open(browser, url, context=ctx, viser=viser)


def _visible_ids(page, ids):
    return [i for i in ids if page.locator(f"#{i}").is_visible()]


# ---------------------------------------------------------------------- point 8: layout
def test_side_panels_in_tabs_remembered(browser, server):
    with _session_page(browser, f"{server}/session/demo_run") as page:
        ctx = page.context
        page.wait_for_selector("#lb-root", state="attached")
        page.wait_for_selector("#rerun-panel", state="attached")
        tabs = page.eval_on_selector_all("#side-tabs [data-tab-button]", "bs => bs.map(b => b.dataset.tabButton)")
        assert tabs[:5] == ["view", "infer", "labels", "holds", "rerun"], tabs
        panels = {"view": ["plots", "color-mode", "cell-report"], "infer": ["run-li-frame", "run-pose-all"],
                  "labels": ["lb-root"], "holds": ["paint"], "rerun": ["rerun-write"]}
        every = [i for ids in panels.values() for i in ids]
        # the default tab is "view": only its panels show, the camera above the tabs
        assert page.evaluate("window.TS.tabs.current()") == "view"
        assert _visible_ids(page, every) == panels["view"]
        assert page.locator("#camera-img").is_visible()
        for name, ids in panels.items():
            page.click(f'#side-tabs [data-tab-button="{name}"]')
            assert _visible_ids(page, every) == ids, name
            # the tab's content starts above the fold of the 950 px window
            top = page.locator(f"#{ids[0]}").bounding_box()["y"]
            assert top < VIEWPORT["height"] - 100, (name, top)
            assert page.get_attribute(f'#side-tabs [data-tab-button="{name}"]', "aria-selected") == "true"
        # the holds tab has its own image: the camera panel hides there
        page.click('#side-tabs [data-tab-button="holds"]')
        assert not page.locator("#camera-img").is_visible()
        # remembered: a reload (and another page of the browser) opens on the holds tab
        page.reload()
        page.wait_for_function("() => window.TS && window.TS.tabs && window.TS.tabs.current() === 'holds'")
        page.wait_for_selector("#paint")  # the hold painter mounted and shown
        assert not page.locator("#color-mode").is_visible()
        # ?tab= opens a tab without changing the remembered one
        other = _open(browser, f"{server}/session/demo_run?tab=rerun", context=ctx)
        assert other.evaluate("window.TS.tabs.current()") == "rerun"
        assert other.evaluate("localStorage.getItem('ts.sideTab')") == "holds"
        other.close()
        # a new panel needs only its data-tab attribute to get a tab
        page.evaluate("""() => document.querySelector('#side').append(Object.assign(document.createElement('div'),
            { id: 'ux-demo-panel', textContent: 'a new area here' }))""")
        page.evaluate("() => document.querySelector('#ux-demo-panel').dataset.tab = 'uxdemo'")
        page.wait_for_selector('#side-tabs [data-tab-button="uxdemo"]')
        assert not page.locator("#ux-demo-panel").is_visible()
        page.click('#side-tabs [data-tab-button="uxdemo"]')
        assert page.locator("#ux-demo-panel").is_visible() and not page.locator("#paint-panel").is_visible()


def test_viser_developer_panel_hidden_by_default(browser, server):
    with _session_page(browser, f"{server}/session/demo_run", viewport={"width": 1100, "height": 720}, viser=True) as page:
        page.wait_for_function("() => document.querySelector('#viewer').dataset.viserPanel === 'hidden'", polling=200)
        ctl = "[aria-expanded][aria-label='Minimize panel'], [aria-expanded][aria-label='Expand column'], [data-dock-region-collapse]"
        frame = page.frame_locator("#viewer")
        assert frame.locator(ctl).first.get_attribute("aria-expanded") == "false"
        # the 3D canvas takes (nearly) the whole iframe: no panel over a third of the view
        iw = page.locator("#viewer").bounding_box()["width"]
        page.wait_for_function("""() => { const d = document.querySelector('#viewer').contentDocument;
            const c = d && d.querySelector('canvas');
            return c && c.getBoundingClientRect().width > 0.9 * document.querySelector('#viewer').getBoundingClientRect().width; }""",
                               polling=200)
        # the toggle brings it back (the canvas narrows), and is remembered
        page.check("#show_viser_panel")
        page.wait_for_function("""(ctl) => { const d = document.querySelector('#viewer').contentDocument;
            const c = d.querySelector(ctl); return c && c.getAttribute('aria-expanded') === 'true'
              && d.querySelector('canvas').getBoundingClientRect().width < 0.8 * document.querySelector('#viewer').getBoundingClientRect().width; }""",
                               arg=ctl, polling=200)
        assert page.evaluate("localStorage.getItem('ts.viserPanel')") == "1"
        assert iw > 0


# ---------------------------------------------------------------------- helpers: labels through the API
def _label_and_propagate(base, sid="demo_run", marks=((0, 3),)):
    import time

    import httpx

    v = httpx.get(f"{base}/api/sessions/{sid}/labels").json()["version"]
    for frame, cls in marks:
        r = httpx.post(f"{base}/api/sessions/{sid}/labels/edits",
                       json={"op": "insert", "frame": frame, "class_id": cls, "base_version": v, "client_id": "api"})
        assert r.status_code == 200, r.text
        v = r.json()["version"]
    assert httpx.post(f"{base}/api/sessions/{sid}/labels/propagate", json={}).status_code == 200
    t0 = time.time()
    while True:
        st = httpx.get(f"{base}/api/sessions/{sid}/labels/propagate").json()
        if st["status"] not in ("queued", "running"):
            assert st["status"] == "done", st
            return st
        assert time.time() - t0 < 120
        time.sleep(0.2)


def _png(data: bytes):
    import cv2
    import numpy as np

    return cv2.imdecode(np.frombuffer(data, np.uint8), cv2.IMREAD_UNCHANGED)


# ---------------------------------------------------------------------- point 1 (+ the mask probe of point 10)
def test_camera_image_visible_under_the_label_overlay(browser, server):
    import httpx
    import numpy as np

    with browser.new_context(viewport=VIEWPORT) as ctx:
        # a session page before any propagation asks no mask (no 404 on every page)
        bad: list = []
        page = ctx.new_page()
        page.route("**/viser/**", lambda route: route.abort())
        page.on("response", lambda r: bad.append(r.url) if r.status == 404 else None)
        page.goto(f"{server}/session/demo_run?tab=labels")
        page.wait_for_function("() => window.TS && window.TS.labels && window.TS.labels.ready", polling=100)
        page.wait_for_function("() => document.querySelector('#camera-img').complete", polling=100)
        assert not [u for u in bad if "/labels/" in u], bad
        page.close()

        _label_and_propagate(server)
        info = httpx.get(f"{server}/api/sessions/demo_run").json()
        cam = info["cameras"][0]
        masks = [_png(httpx.get(f"{server}/api/sessions/demo_run/labels/masks/{cam['name']}/{i}", params={"style": "raw"}).content) > 0
                 for i in range(len(cam["frames"]))]
        m = int(np.argmax([k.mean() for k in masks]))  # the image with the most labelled pixels
        frame, labelled = cam["frames"][m], masks[m]
        assert 0.0 < labelled.mean() < 0.9
        page = _open(browser, f"{server}/session/demo_run?tab=labels&frame={frame}", context=ctx)
        page.wait_for_function("() => window.TS && window.TS.labels && window.TS.labels.ready", polling=100)
        # the overlay is on after a propagation, drawn over the camera image
        page.wait_for_function("""() => { const o = document.querySelector('#lb-mask-overlay');
            return o && o.style.display === 'block' && o.complete && o.naturalWidth > 0; }""", polling=100)
        page.wait_for_function("() => document.querySelector('#camera-img').complete", polling=100)
        box = page.locator("#camera-img").bounding_box()
        with_overlay = _png(page.screenshot(clip=box)).astype(float)[..., :3]
        page.uncheck("#lb-overlay")
        page.wait_for_function("() => document.querySelector('#lb-mask-overlay').style.display === 'none'")
        without = _png(page.screenshot(clip=box)).astype(float)[..., :3]
        assert without.mean() > 20  # the camera image itself is not black
        same = (np.abs(with_overlay - without).max(axis=2) <= 12).mean()
        # the unlabelled pixels (transparent overlay) show the image unchanged
        assert same >= 0.8 * (1.0 - labelled.mean()), (same, labelled.mean())
        # and where labelled the image still shows through: the overlay's alpha is partial
        ov = _png(httpx.get(f"{server}/api/sessions/demo_run/labels/masks/{cam['name']}/{m}").content)
        alpha = ov[..., 3]
        assert set(np.unique(alpha[labelled]).tolist()) == {120} and not alpha[~labelled].any()
        assert with_overlay.mean() > 0.5 * without.mean()


# ---------------------------------------------------------------------- point 3: the job list
def test_job_list_updated_in_place_and_cancel_lands(browser, server):
    import time

    import httpx

    ws = _APPS[server].state.ts.workspace
    target = None
    ctx = browser.new_context(viewport=VIEWPORT)
    try:
        page = _open(browser, f"{server}/session/demo_run?tab=infer", context=ctx)
        # a job that runs until it is cancelled, moving its progress (a job kind of the real job
        # service, so the list and the cancel go through the app's routes as any job's)
        from terrainstudio.workspace.jobs import JobKind

        def hold(ctx, params):
            for i in range(2400):  # at most 2 minutes
                ctx.progress("holding", i % 100, 100)
                ctx.check_cancelled()
                time.sleep(0.05)
            return {}

        ws.jobs.register_kind(JobKind("ux_hold", hold, title=lambda p: "hold (until cancelled)"), replace=True)
        target = ws.jobs.submit("ux_hold", "demo_run", {}).id
        sel = f'#jobs .job[data-job="{target}"] button.job-cancel'
        polls: list = []
        page.on("request", lambda r: polls.append(r.url) if "/api/jobs?session_id" in r.url else None)
        page.reload()  # the page reads the list at load and polls it while a job is active
        page.wait_for_selector(sel)
        btn = page.query_selector(sel)
        row = page.query_selector(f'#jobs .job[data-job="{target}"]')
        width0 = row.evaluate("r => r.querySelector('.progress > i').style.width")
        n0 = len(polls)
        t0 = time.time()
        while len(polls) < n0 + 2:  # two refreshes of the list
            assert time.time() - t0 < 30
            page.wait_for_timeout(50)
        # the same elements after the refreshes: a pointer on the button stays on it
        assert btn.evaluate("b => b.isConnected") and row.evaluate("r => r.isConnected")
        assert row.evaluate("r => r.querySelector('.progress > i').style.width") != width0  # the row itself moved on
        page.hover(sel)
        n1 = len(polls)
        while len(polls) < n1 + 1:  # one more refresh under the pointer
            page.wait_for_timeout(50)
        assert btn.evaluate("b => b.isConnected && b.matches(':hover')")
        page.mouse.down()
        page.mouse.up()
        page.wait_for_function(f"""() => {{ const r = document.querySelector('#jobs .job[data-job="{target}"]');
            return r && r.dataset.status === 'cancelled'; }}""", polling=100)
        assert httpx.get(f"{server}/api/jobs/{target}").json()["status"] == "cancelled"
    finally:
        if target is not None and not ws.jobs.get(target).finished:
            ws.jobs.cancel(target)
        ctx.close()


# ---------------------------------------------------------------------- point 5: conflicts, live labels
def _labels_ready(page):
    page.wait_for_function("() => window.TS && window.TS.labels && window.TS.labels.ready", polling=100)


def _tr(page):
    return [tuple(t) for t in page.evaluate("() => window.TS.labels.transitions.map(t => [t.frame, t.class_id])")]


def test_refused_edit_kept_reapplied_and_labels_live_in_every_tab(browser, server):
    import re

    import httpx

    from _support import LiveEventGate

    ctx = browser.new_context(viewport=VIEWPORT)
    try:
        gate = LiveEventGate(ctx)  # forwards the tab event sockets (and can hold events back for a tab)
        a = _open(browser, f"{server}/session/demo_run?tab=labels", context=ctx)
        b = _open(browser, f"{server}/session/demo_run?tab=labels", context=ctx)
        for pg in (a, b):
            _labels_ready(pg)
            pg.wait_for_function("() => window.TS.labels.ready", polling=100)
        tab_a = a.evaluate("window.TS.tabId")
        # neither tab can poll the labels from here on: what reaches them comes as a pushed event
        for pg in (a, b):
            pg.route(re.compile(r".*/api/sessions/demo_run/labels$"), lambda route: route.abort() if route.request.method == "GET" else route.continue_())
        # live: an edit in tab b appears in tab a without a reload, by the event the server pushed
        b.evaluate("() => { window.TS.seek(10); document.activeElement && document.activeElement.blur(); }")
        b.keyboard.press("4")
        a.wait_for_function("() => window.TS.labels.transitions.some(t => t.frame === 10 && t.class_id === 4)", polling=100)
        v10 = httpx.get(f"{server}/api/sessions/demo_run/labels").json()["version"]
        assert a.evaluate("window.TS.labels.live") == {"by": "event", "version": v10}
        assert any(t == tab_a and ev["type"] == "labels_changed" and ev["labels"]["version"] == v10 for t, ev in gate.delivered)
        assert "changed in another tab" in a.text_content("#labels-msg")
        # tab a misses the next change (its events are held back): its edit is refused, but kept
        gate.hold(tab_a, "labels_changed")
        r = httpx.post(f"{server}/api/sessions/demo_run/labels/edits",
                       json={"op": "insert", "frame": 40, "class_id": 5, "base_version": v10, "client_id": "another"})
        assert r.status_code == 200
        a.evaluate("() => { window.TS.seek(20); document.activeElement && document.activeElement.blur(); }")
        a.keyboard.press("2")
        a.wait_for_selector("#lb-reapply")
        msg = a.text_content("#labels-msg")
        assert "another tab" in msg and "conflict: conflict" not in msg and msg.count("conflict") == 1, msg
        assert (40, 5) in _tr(a) and (20, 2) not in _tr(a)  # the other change is shown, the refused edit listed
        assert "from frame 20" in a.text_content("#lb-rejected")
        gate.held.clear()
        a.click("#lb-reapply")
        a.wait_for_function("() => !document.querySelector('#lb-reapply') && window.TS.labels.pending === 0", polling=100)
        server_tr = [(t["frame"], t["class_id"]) for t in httpx.get(f"{server}/api/sessions/demo_run/labels").json()["transitions"]]
        assert (20, 2) in server_tr and (40, 5) in server_tr and (10, 4) in server_tr
        assert _tr(a) == server_tr
        # and tab b follows without a reload (by event: its GETs are blocked)
        b.wait_for_function("() => window.TS.labels.transitions.some(t => t.frame === 20 && t.class_id === 2)", polling=100)
        assert _tr(b) == server_tr and b.evaluate("window.TS.labels.live.by") == "event"
    finally:
        ctx.close()


def test_hold_strokes_reach_the_other_tab_by_event(browser, server):
    import re

    import httpx

    from _support import LiveEventGate

    ctx = browser.new_context(viewport=VIEWPORT)
    try:
        gate = LiveEventGate(ctx)
        a = _open(browser, f"{server}/session/demo_run?tab=holds", context=ctx)
        b = _open(browser, f"{server}/session/demo_run?tab=holds", context=ctx)
        for pg in (a, b):
            pg.wait_for_function("() => window.TS.paint && window.TS.paint.loaded && window.TS.paint.cam", polling=100)
            pg.wait_for_function("() => window.TS.paint.queued === 0 && !window.TS.paint.reloading", polling=100)
        cam, m = a.evaluate("[window.TS.paint.cam, window.TS.paint.m]")
        assert b.evaluate("[window.TS.paint.cam, window.TS.paint.m]") == [cam, m]
        v0 = a.evaluate("window.TS.paint.version")
        # tab a cannot poll the image's state any more: what it learns comes by the pushed event
        a.route(re.compile(r".*/api/sessions/demo_run/holds/[^/]+/\d+/state$"), lambda route: route.abort())
        b.click("#paint-expand")
        b.evaluate("window.TS.paint.fit()")
        box = b.locator("#paint-overlay").bounding_box()
        W, H = b.evaluate("[window.TS.paint.W, window.TS.paint.H]")
        to = lambda x, y: (box["x"] + x * box["width"] / W, box["y"] + y * box["height"] / H)  # noqa: E731
        b.mouse.move(*to(W * 0.3, H * 0.5))
        b.mouse.down()
        b.mouse.move(*to(W * 0.7, H * 0.5), steps=6)
        b.mouse.up()
        b.wait_for_function(f"() => window.TS.paint.queued === 0 && window.TS.paint.version > {v0}", polling=100)
        vb = b.evaluate("window.TS.paint.version")
        a.wait_for_function(f"() => window.TS.paint.live && window.TS.paint.live.version === {vb}", polling=100)
        assert a.evaluate("window.TS.paint.live.by") == "event"
        r = httpx.get(f"{server}/api/sessions/demo_run/holds/{cam}/{m}/mask")
        assert int(r.headers["X-Hold-Version"]) == vb
        server_mask = list(r.content)
        local = a.evaluate("Array.from(window.TS.paint.mask)")
        assert local == server_mask and sum(1 for v in local if v) > 10
        assert any(ev["type"] == "holds_changed" and ev["camera"] == cam and ev["m"] == m for _, ev in gate.delivered)
    finally:
        ctx.close()


# ---------------------------------------------------------------------- point 4: key feedback, help
def _toasts(page):
    return page.eval_on_selector_all("#toasts .toast", "ts => ts.map(t => t.textContent)")


def test_keys_say_what_they_did_and_the_help_overlay(browser, server):
    with _session_page(browser, f"{server}/session/demo_run?tab=labels") as page:
        _labels_ready(page)
        page.evaluate("() => { window.TS.seek(7); document.activeElement && document.activeElement.blur(); }")
        # ? opens the help with the rules of every context; Esc closes it
        page.keyboard.press("?")
        assert page.locator("#help-overlay").is_visible()
        text = page.text_content("#help-overlay")
        for w in ("1", "9", "replaces", "hold painting", "text / number box", "3D view", "Esc", "ctrl"):
            assert w in text, w
        page.keyboard.press("Escape")
        assert not page.locator("#help-overlay").is_visible()
        # a class key says what it did; a second one on the same frame says it replaced the first
        names = {c["id"]: c["name"] for c in page.evaluate("() => window.TS.labels.classes")}
        page.keyboard.press("2")
        page.wait_for_function("() => [...document.querySelectorAll('#toasts .toast')].some(t => t.textContent.includes('frame 7'))")
        assert any(names[2] in t and "frame 7" in t for t in _toasts(page)), _toasts(page)
        page.keyboard.press("5")
        page.wait_for_function("() => [...document.querySelectorAll('#toasts .toast')].some(t => t.textContent.startsWith('replaced'))")
        assert any(t == f"replaced {names[2]} with {names[5]} at frame 7" for t in _toasts(page)), _toasts(page)
        # digits over the hold painting go to the painter, and the page says so
        page.click('#side-tabs [data-tab-button="holds"]')
        page.wait_for_selector("#paint-panel canvas")
        before = page.evaluate("() => window.TS.labels.transitions.length")
        page.hover("#paint-panel", position={"x": 40, "y": 10})
        page.keyboard.press("4")
        page.wait_for_function("() => [...document.querySelectorAll('#toasts .toast')].some(t => t.textContent.includes('hold painter'))")
        assert page.evaluate("() => window.TS.labels.transitions.length") == before
        # arrows in a text box edit the box (and say how to get out); Esc hands the keys back
        page.click('#side-tabs [data-tab-button="view"]')
        page.click("#frame-input")
        page.keyboard.press("ArrowRight")
        page.wait_for_function("() => [...document.querySelectorAll('#toasts .toast')].some(t => t.textContent.includes('Esc'))")
        assert page.evaluate("() => window.TS.frame") == 7
        page.keyboard.press("Escape")
        assert page.evaluate("() => document.activeElement === document.body")
        page.keyboard.press("ArrowRight")
        page.wait_for_function("() => window.TS.frame === 8")


# ---------------------------------------------------------------------- points 6, 7, 9: legends, Table I, replay
def test_legends_one_robot_table_by_method_and_replay(browser, server):
    import httpx

    with _session_page(browser, f"{server}/session/demo_run?frame=12", viewport={"width": 1100, "height": 720}, viser=True) as page:
        # point 9: a link to frame K opens at K, and the URL follows the frame
        assert page.evaluate("window.TS.frame") == 12
        page.evaluate("() => document.activeElement && document.activeElement.blur()")
        page.keyboard.press("ArrowRight")
        page.wait_for_function("() => new URL(location.href).searchParams.get('frame') === '13'", polling=100)
        # the image's own time against the playhead
        info = httpx.get(f"{server}/api/sessions/demo_run").json()
        cam = info["cameras"][0]
        m = max(i for i, f in enumerate(cam["frames"]) if f <= 13)
        page.wait_for_function(f"() => document.querySelector('#camera-info').dataset.imageFrame === '{cam['frames'][m]}'", polling=100)
        txt = page.text_content("#camera-info")
        assert f"t = {info['t_s'][cam['frames'][m]]:.2f} s" in txt and f"playhead {info['t_s'][13]:.2f} s" in txt, txt
        # bookmarks: m marks the frame, a click on it comes back
        page.keyboard.press("m")
        page.wait_for_selector('#bookmarks .bookmark[data-frame="13"]')
        page.evaluate("window.TS.seek(30)")
        page.click('#bookmarks .bookmark[data-frame="13"] .bm-go')
        page.wait_for_function("() => window.TS.frame === 13")
        # hover values and a time axis on the signal plots
        box = page.locator("#plots").bounding_box()
        page.mouse.move(box["x"] + box["width"] * 0.5, box["y"] + 20)
        page.wait_for_function("() => document.querySelector('#plots').dataset.hover", polling=100)
        hov = page.evaluate("JSON.parse(document.querySelector('#plots').dataset.hover)")
        sig = httpx.get(f"{server}/api/sessions/demo_run/signals").json()
        assert hov["values"]["roll [rad]"][0] == pytest.approx(sig["roll"][hov["k"]], abs=1e-9)
        assert hov["t"] == pytest.approx(sig["t_s"][hov["k"]])
        # point 6: one robot by default (the solver's is a toggle), legends with units
        tab = page.evaluate("window.TS.tabId")
        assert not page.is_checked("#show_solver")
        import time
        # the legend shows the colour range of the scene as applied: wait until the server has applied
        # the newest state (frame 13; the seek to 30 may still be in flight on a slow machine) and the
        # page's legend agrees with that scene's range (a later re-apply may move it: read it again)
        t0 = time.time()
        while True:
            sc = httpx.get(f"{server}/api/tabs/{tab}/scene", params={"wait": 2.0}, timeout=30).json()
            settled = (sc.get("scene") and sc["scene"].get("color_range") and sc["state"]["frame"] == 13
                       and sc["applied_version"] >= sc["version"])
            if settled:
                lo, hi = sc["scene"]["color_range"]
                shown = (page.text_content("#legend-lo"), page.text_content("#legend-hi"))
                if shown == (f"{lo:.2f}", f"{hi:.2f} m"):
                    break
            assert time.time() - t0 < 90, (sc.get("state"), sc.get("scene", {}) and sc["scene"].get("color_range"),
                                           page.text_content("#legend-hi"))
            time.sleep(0.3)
        assert sc["state"]["show_solver"] is False
        assert "[m]" in page.text_content("#legend-map-title")
        # units in the cell report: a click (a pick straight down next to the robot) shows every
        # layer of every map with its unit; heights in m (core HEIGHT_LAYERS)
        from terrainstudio.core import HEIGHT_LAYERS

        x, y = _APPS[server].state.ts.workspace.reader("demo_run").poses[13][:2]
        rep = httpx.post(f"{server}/api/tabs/{tab}/pick", json={"origin": [float(x) + 0.5, float(y) + 0.3, 50.0],
                                                               "direction": [0, 0, -1]}, timeout=120).json()
        inside = {n: m for n, m in rep["maps"].items() if m["inside"]}
        assert inside, rep
        page.wait_for_function("(n) => document.querySelector('#cell-report').textContent.includes(n + ' [')",
                               arg=next(iter(inside)), polling=100)
        report = page.text_content("#cell-report")
        n_height = 0
        for name, m in inside.items():
            line = next(ln for ln in report.splitlines() if ln.startswith(f"{name} ["))
            for k, v in m["layers"].items():
                if v is None:
                    assert f"{k}=unknown" in line
                    continue
                unit = m["units"][k]
                assert unit, (name, k)
                shown = f"{k}={v:.3f} {unit}" if unit in ("m", "m²", "rad") else f"{k}={v:.3f} ({unit})"
                assert shown in line, (shown, line)
                if k in HEIGHT_LAYERS:
                    assert unit == "m"
                    n_height += 1
        assert n_height >= 1
        page.select_option("#color-mode", "error")
        assert page.text_content("#legend-hi") == "+0.30 m" and "too low" in page.text_content("#legend-map-title")
        assert "in collision" in page.text_content("#legend-robot") and page.locator("#legend-robot .swatch").count() == 4
        classes = httpx.get(f"{server}/api/labels/classes").json()
        page.wait_for_selector("#legend-classes .swatch")
        shown = page.eval_on_selector_all("#legend-classes .swatch", "ss => ss.map(s => [s.dataset.class, getComputedStyle(s).backgroundColor])")
        want = [[c["name"], "rgb(%d, %d, %d)" % tuple(int(c["color"][i:i + 2], 16) for i in (1, 3, 5))] for c in classes]
        assert shown == want
        page.check("#show_solver")
        t0 = time.time()
        while httpx.get(f"{server}/api/tabs/{tab}/scene").json()["state"]["show_solver"] is not True:
            assert time.time() - t0 < 30
            time.sleep(0.2)
        # the depth image gets its scale
        page.select_option("#camera-kind", "depth")
        page.wait_for_function("() => !document.querySelector('#depth-legend').hidden && document.querySelector('#depth-max').textContent.endsWith(' m')", polling=100)
        # point 7: Table I by method; ground truth against itself is the reference, not 0.000
        page.evaluate("window.TS.showTab('infer')")
        page.select_option("#pose-map", "ground_truth")
        page.click("#run-pose-frame")
        page.wait_for_function("() => document.querySelector('#table-i td[data-col=\"ground_truth\"][data-reference]')", polling=200)
        head = page.text_content('#table-i th[data-col="ground_truth"]')
        assert "first principle" in head
        assert page.text_content('tr[data-row="all.heightmap"] td[data-col="ground_truth"]') == "ref."
        page.wait_for_selector("#error-legend .swatch")


# ---------------------------------------------------------------------- no console error on a fresh page
SIDE_TABS = ["view", "infer", "labels", "holds", "rerun", "cot", "attitude", "terrain"]


def test_no_console_error_on_a_fresh_session_page_with_any_tab(browser, server):
    """A fresh session page (nothing computed yet: no CoT map, no masks, no predictions) opened on
    each side tab logs no console error and throws nothing (a 404 of a probe would show here)."""
    for name in SIDE_TABS:
        ctx = browser.new_context(viewport=VIEWPORT)
        try:
            page = ctx.new_page()
            page.set_default_timeout(90_000)
            errors: list = []
            page.on("console", lambda m: errors.append(f"console {m.type}: {m.text} {m.location}") if m.type == "error" else None)
            page.on("pageerror", lambda e: errors.append(f"pageerror: {e}"))
            # the 3D view's page answered blank (its software WebGL is not under test; an aborted load would log)
            page.route("**/viser/**", lambda route: route.fulfill(status=200, content_type="text/html", body="<!doctype html><title>3D</title>"))
            page.goto(f"{server}/session/demo_run?tab={name}")
            page.wait_for_function(f"() => window.TS && window.TS.session && window.TS.tabs && window.TS.tabs.current() === '{name}'", polling=100)
            page.wait_for_function("() => window.TS.labels && window.TS.labels.ready && window.TS.paint && window.TS.paint.loaded", polling=100)
            page.wait_for_load_state("networkidle")
            assert not errors, (name, errors)
        finally:
            ctx.close()


# ---------------------------------------------------------------------- point 9: follow camera, frame 0
def _settled_scene(server, tab, frame, cond=lambda sc: True):
    """The tab's scene once the server applied its newest state at ``frame`` and ``cond`` holds."""
    import time

    import httpx

    t0 = time.time()
    while True:
        sc = httpx.get(f"{server}/api/tabs/{tab}/scene", params={"wait": 2.0}, timeout=30).json()
        if sc["state"]["frame"] == frame and sc["applied_version"] >= sc["version"] and sc.get("scene") and cond(sc):
            return sc
        assert time.time() - t0 < 120, (sc["state"], sc.get("scene", {}).get("camera"))
        time.sleep(0.2)


def test_follow_robot_camera_and_the_first_map_note(browser, server):
    import numpy as np

    ctx = browser.new_context(viewport=VIEWPORT)
    try:
        reader = _APPS[server].state.ts.workspace.reader("demo_run")
        page = _open(browser, f"{server}/session/demo_run?frame=5", context=ctx, viser=True)
        tab = page.evaluate("window.TS.tabId")
        assert not page.is_checked("#follow_camera")  # off by default: the user's camera stays put
        _settled_scene(server, tab, 5)
        page.check("#follow_camera")
        robot = lambda k: np.asarray(reader.poses[k][:3], float)  # noqa: E731
        sc = _settled_scene(server, tab, 5, lambda sc: sc["state"]["follow_camera"] and sc["scene"].get("camera"))
        cam5 = sc["scene"]["camera"]
        assert np.allclose(cam5["look_at"], robot(5), atol=1e-6)
        off5 = np.subtract(cam5["position"], cam5["look_at"])
        viser_cam = _APPS[server].state.ts.viz.tab(tab).client.camera  # the viser client's camera, as the server has it
        page.evaluate("() => { window.TS.seek(40); document.activeElement && document.activeElement.blur(); }")
        sc = _settled_scene(server, tab, 40, lambda sc: sc["scene"].get("camera") and np.allclose(sc["scene"]["camera"]["look_at"], robot(40), atol=1e-6))
        cam40 = sc["scene"]["camera"]
        assert np.linalg.norm(robot(40) - robot(5)) > 1.0  # the robot moved: so did the camera, with it
        assert np.allclose(np.subtract(cam40["position"], cam40["look_at"]), off5, atol=1e-3)  # same angle and distance
        assert np.allclose(viser_cam.look_at, robot(40), atol=1e-3)
        # off again: the camera stays where it is when the robot moves on
        page.uncheck("#follow_camera")
        _settled_scene(server, tab, 40, lambda sc: sc["state"]["follow_camera"] is False)
        page.evaluate("window.TS.seek(50)")
        sc = _settled_scene(server, tab, 50)
        assert "camera" not in sc["scene"] and np.allclose(viser_cam.look_at, robot(40), atol=1e-3)

        # a session whose first map comes later opens at frame 0 with a note saying when, not at the keyframe
        info = _APPS[server].state.ts.workspace.reader("zz_bare")
        t_first = (info.timestamps[BARE_KEYFRAME] - info.timestamps[0]) / 1e9
        bare = _open_bare(browser, f"{server}/session/zz_bare", ctx)
        assert bare.evaluate("window.TS.frame") == 0
        bare.wait_for_selector("#map-note:not([hidden])")
        note = bare.text_content("#map-note")
        assert f"no map before t = {t_first:.2f} s (frame {BARE_KEYFRAME}" in note, note
        bare.click("#go-first-map")
        bare.wait_for_function(f"() => window.TS.frame === {BARE_KEYFRAME} && document.querySelector('#map-note').hidden", polling=100)
        bare.wait_for_function(f"() => new URL(location.href).searchParams.get('frame') === '{BARE_KEYFRAME}'", polling=100)
    finally:
        ctx.close()


def _open_bare(browser, url, ctx):
    page = ctx.new_page()
    page.set_default_timeout(90_000)
    page.route("**/viser/**", lambda route: route.abort())
    page.goto(url)
    page.wait_for_function("() => window.TS && window.TS.session && window.TS.nFrames === 30", polling=100)
    return page


# ---------------------------------------------------------------------- point 10: downloads, /docs, pages
def test_downloads_offline_docs_unknown_session_and_the_browser(browser, server):
    import httpx

    with browser.new_context(viewport=VIEWPORT, accept_downloads=True) as ctx:
        outside: list = []
        ctx.on("request", lambda r: outside.append(r.url) if not r.url.startswith(server) and not r.url.startswith("data:") else None)
        # the session browser: counts, painted progress, a thumbnail, search and sort
        page = ctx.new_page()
        page.goto(server + "/")
        page.wait_for_selector('tr[data-session="demo_run"]')
        row = 'tr[data-session="demo_run"]'
        s_demo = next(x for x in httpx.get(f"{server}/api/sessions").json()["sessions"] if x["id"] == "demo_run")
        # the painted images as the server counts them (another test of this module may have painted one)
        assert page.text_content(f'{row} td[data-col="painted"]').strip().endswith(f"({s_demo['n_painted_images']}/4)")
        page.wait_for_function(f"() => {{ const i = document.querySelector('{row} img.thumb'); return i && i.complete && i.naturalWidth > 0; }}")
        assert page.locator('tr[data-session="zz_bare"] img.thumb').count() == 0
        page.fill("#session-search", "bare")
        page.wait_for_function("() => document.querySelectorAll('#sessions tbody tr[data-session]').length === 1")
        assert page.get_attribute("#sessions tbody tr[data-session]", "data-session") == "zz_bare"
        page.fill("#session-search", "")
        page.click('#sessions th[data-sort="n_frames"]')  # ascending: the 30-frame run first
        assert page.eval_on_selector_all("#sessions tbody tr[data-session]", "rs => rs.map(r => r.dataset.session)") == ["zz_bare", "demo_run"]
        page.click('#sessions th[data-sort="n_frames"]')
        assert page.eval_on_selector_all("#sessions tbody tr[data-session]", "rs => rs.map(r => r.dataset.session)") == ["demo_run", "zz_bare"]
        # /docs: the API reference from the app itself, no CDN
        page.goto(server + "/docs")
        page.wait_for_selector("#ops details.op")
        n_ops = page.locator("#ops details.op").count()
        spec = httpx.get(f"{server}/openapi.json").json()
        assert n_ops == sum(1 for item in spec["paths"].values() for m in item if m in ("get", "post", "put", "patch", "delete"))
        page.fill("#filter", "labels import")
        assert page.locator("#ops details.op:not([hidden])").count() >= 1
        # an unknown session: a page (404) that says so and leads back
        r = page.goto(server + "/session/no_such_run")
        assert r.status == 404 and "text/html" in r.headers["content-type"]
        page.wait_for_selector("#no-session")
        assert "no_such_run" in page.text_content("#no-session h2")
        page.click("#back-to-sessions")
        page.wait_for_selector("a.session-link")
        # exports download in the browser
        page = _open(browser, f"{server}/session/demo_run?tab=labels", context=ctx)
        _labels_ready(page)
        with page.expect_download() as dl:
            page.click('#lb-downloads a[data-format="CSV"]')
        got = open(dl.value.path()).read()
        assert dl.value.suggested_filename == "demo_run_transitions.csv"
        assert got == httpx.get(f"{server}/api/sessions/demo_run/labels/export.csv").text
        with page.expect_download() as dl:
            page.click('#lb-downloads a[data-format=".npy"]')
        assert dl.value.suggested_filename == "demo_run_frame_class.npy"
        assert not outside, outside


# ---------------------------------------------------------------------- point 11: the rerun web viewer, offline
@pytest.mark.slow  # the viewer's wasm starts in software WebGL: ~1-2 min on the shared 2-core machine
def test_rerun_web_viewer_through_the_app_makes_no_outside_request(browser, server):
    import re
    import time
    from urllib.parse import quote

    import httpx

    r = httpx.post(f"{server}/api/sessions/demo_run/rerun", json={"frames": "0:20", "max_meshes": 2})
    assert r.status_code == 202, r.text
    t0 = time.time()
    while (st := httpx.get(f"{server}/api/sessions/demo_run/rerun").json())["recording"]["status"] in ("queued", "running"):
        assert time.time() - t0 < 120
        time.sleep(0.3)
    assert st["recording"]["status"] == "done", st
    v = httpx.post(f"{server}/api/sessions/demo_run/rerun/viewer", json={}, timeout=60)
    if v.status_code == 503:
        pytest.skip(v.json()["detail"])
    v = v.json()
    try:
        url = f"{server}{v['app_viewer']}?url={quote(server + v['app_rrd'], safe='')}"
        page_r = httpx.get(url)
        assert page_r.status_code == 200 and "default-src 'self'" in page_r.headers["content-security-policy"]
        # no web-font links or outside scripts left in the page (its analytics snippet only runs on app.rerun.io)
        assert "fonts.googleapis" not in page_r.text and not re.search(r'<script[^>]+src="https?://', page_r.text)
        ctx = browser.new_context(viewport={"width": 900, "height": 600})
        try:
            requests: list = []
            ctx.on("request", lambda q: requests.append(q.url))
            page = ctx.new_page()
            page.goto(url)
            # the viewer starts (its canvas) and fetches the recording from the app
            page.wait_for_selector("canvas", timeout=90_000)
            t0 = time.time()
            while not any("/rerun/files/" in u for u in requests):
                assert time.time() - t0 < 60, requests
                page.wait_for_timeout(200)
            page.wait_for_timeout(1500)
            outside = [u for u in requests if not u.startswith(server) and not u.startswith(("data:", "blob:"))]
            assert not outside, outside
        finally:
            ctx.close()
    finally:
        httpx.delete(f"{server}/api/rerun/viewer")


def test_rerun_web_viewer_through_the_app_with_a_token(browser, data_dir):
    """The app run with a token: the session page's viewer link opens the viewer through the app and
    the viewer loads the recording (it fetches the .rrd without the page's cookie: the link's
    recording URL carries the token); no request of that page is refused."""
    import time

    import httpx

    from terrainstudio.server import create_app

    token = "s3cret-token"
    H = {"Authorization": f"Bearer {token}"}
    app = create_app(data_dir, token=token, start_viser=False)
    with serve(app, ws="websockets-sansio") as base:
        assert httpx.get(f"{base}/api/sessions/demo_run/rerun").status_code == 401
        r = httpx.post(f"{base}/api/sessions/demo_run/rerun", json={"frames": "0:12", "max_meshes": 1}, headers=H)
        assert r.status_code == 202, r.text
        t0 = time.time()
        while (st := httpx.get(f"{base}/api/sessions/demo_run/rerun", headers=H).json())["recording"]["status"] in ("queued", "running"):
            assert time.time() - t0 < 120
            time.sleep(0.3)
        assert st["recording"]["status"] == "done", st
        v = httpx.post(f"{base}/api/sessions/demo_run/rerun/viewer", json={"file": st["recording"]["result"]["file"]}, headers=H, timeout=60)
        if v.status_code == 503:
            pytest.skip(v.json()["detail"])
        ctx = browser.new_context(viewport={"width": 900, "height": 600})
        try:
            page = ctx.new_page()
            page.goto(f"{base}/session/demo_run?tab=rerun&token={token}")
            page.wait_for_selector("#rerun-viewer-link:not([hidden])", timeout=60_000)
            href = page.get_attribute("#rerun-viewer-link", "href")
            assert href.startswith(f"{base}/rerun-viewer/")
            answers: list = []
            viewer = ctx.new_page()
            viewer.on("response", lambda q: answers.append((q.status, q.url)))
            viewer.goto(href)
            viewer.wait_for_selector("canvas", timeout=90_000)
            t0 = time.time()
            while not any("/rerun/files/" in u for _, u in answers):
                assert time.time() - t0 < 60, answers
                viewer.wait_for_timeout(200)
            rrd = [(s, u) for s, u in answers if "/rerun/files/" in u]
            assert all(s == 200 for s, _ in rrd), rrd
            assert not [a for a in answers if a[0] >= 400], answers
        finally:
            ctx.close()
            httpx.delete(f"{base}/api/rerun/viewer", headers=H)


def test_timeline_zoom(browser, server):
    with _session_page(browser, f"{server}/session/demo_run?frame=30") as page:
        _labels_ready(page)
        page.click("#zoom-in")
        z = page.evaluate("() => [+document.querySelector('#frame-slider').min, +document.querySelector('#frame-slider').max]")
        assert z[0] <= 30 <= z[1] and z[1] - z[0] <= (N - 1) // 2 + 1
        # the label bands use the same window: a boundary at the window's start sits at the left edge
        page.evaluate(f"() => window.TS.seek({z[0]})")
        page.evaluate("() => document.activeElement && document.activeElement.blur()")
        page.keyboard.press("1")
        page.wait_for_selector(f'#timeline-bands .lb-handle[data-frame="{z[0]}"]')
        # (one read of both boxes: the bands are redrawn when the server confirms the edit)
        off = page.evaluate(f"""() => {{ const t = document.querySelector('#lb-track').getBoundingClientRect();
            const h = document.querySelector('#timeline-bands .lb-handle[data-frame="{z[0]}"]').getBoundingClientRect();
            return h.left + h.width / 2 - t.left; }}""")
        assert abs(off) < 3, off
        # the playhead leaving the window pans it; "all" shows the whole run again
        page.evaluate(f"() => window.TS.seek({N - 1})")
        z2 = page.evaluate("() => [+document.querySelector('#frame-slider').min, +document.querySelector('#frame-slider').max]")
        assert z2[1] == N - 1 and z2[1] - z2[0] == z[1] - z[0]
        page.click("#zoom-all")
        assert page.evaluate("() => [+document.querySelector('#frame-slider').min, +document.querySelector('#frame-slider').max]") == [0, N - 1]
