"""Terrain labelling in a real headless Chromium (Playwright): label a run with key presses while it
plays, nudge a boundary, undo, reload — the labels are as left; 8 transitions take at most 20 key
presses and clicks (counted); a stale tab gets the conflict message and the current labels."""

from __future__ import annotations

import time

import httpx
import pytest

from terrainstudio.testing.striped import make_striped_session
from _support import CHROMIUM_ARGS, serve

pytestmark = pytest.mark.e2e
pytest.importorskip("playwright")

ARGS = CHROMIUM_ARGS


@pytest.fixture(scope="module")
def server(tmp_path_factory):
    from terrainstudio.server.app import create_app

    d = tmp_path_factory.mktemp("labels_e2e")
    # 150 s at 10 Hz: at 8x the run lasts ~19 s, so the 8 presses land while it plays even on a loaded machine
    make_striped_session(d, "walk", n_frames=1500, image_every=75)
    with serve(create_app(d, viser_port=0)) as base:
        yield base


def _server_labels(base):
    lab = httpx.get(f"{base}/api/sessions/walk/labels").json()
    return lab["version"], [(t["frame"], t["class_id"]) for t in lab["transitions"]]


def _page_labels(page):
    return page.evaluate("() => window.TS.labels.transitions.map(t => [t.frame, t.class_id])")


def _wait_saved(page, version=None, timeout=20_000):
    cond = "el => el.dataset.state === 'saved'" + (f" && el.dataset.version === '{version}'" if version is not None else "")
    page.wait_for_function(f"() => {{ const el = document.querySelector('#labels-saved'); return el && ({cond})(el); }}",
                           timeout=timeout)


class Counter:
    """Every key press and click of the labelling session goes through here."""

    def __init__(self, page):
        self.page, self.n = page, 0

    def press(self, key):
        self.n += 1
        self.page.keyboard.press(key)

    def click(self, selector):
        self.n += 1
        self.page.click(selector)

    def select(self, selector, value):
        self.n += 1
        self.page.select_option(selector, value)


def test_label_while_playing_nudge_undo_reload(server, chromium_path):
    from playwright.sync_api import sync_playwright

    with sync_playwright() as p:
        browser = p.chromium.launch(executable_path=chromium_path, headless=True, args=ARGS)
        try:
            page = browser.new_page(viewport={"width": 1400, "height": 900})
            page.goto(f"{server}/session/walk")
            page.wait_for_function("() => window.TS && window.TS.labels && window.TS.labels.ready", timeout=60_000)
            _wait_saved(page, 0)
            assert page.text_content("#lb-classes").count("asphalt") == 1
            ui = Counter(page)
            # ---- label 8 transitions while the run plays at 8x
            ui.select("#speed", "8")
            page.locator("body").focus()
            page.evaluate("() => document.activeElement && document.activeElement.blur()")
            ui.press("Space")
            keys = ["1", "3", "5", "4", "2", "3", "1", "5"]
            frames_seen = []
            for k in keys:
                time.sleep(0.45)
                frames_seen.append(page.evaluate("() => window.TS.frame"))
                ui.press(k)
            ui.press("Space")  # pause
            labelling_actions = ui.n
            _wait_saved(page, 8)
            version, tr = _server_labels(server)
            assert version == 8 and len(tr) == 8, tr
            assert [c for _, c in tr] == [int(k) for k in keys]
            frames = [f for f, _ in tr]
            assert frames == sorted(frames) and len(set(frames)) == 8
            assert frames[-1] - frames[0] > 40  # they were pressed while playing
            assert labelling_actions <= 20, f"{labelling_actions} key presses and clicks for 8 transitions"
            assert _page_labels(page) == [list(t) for t in tr]
            # the timeline shows 8 coloured bands in the classes' colours
            assert page.locator("#timeline-bands .lb-band").count() == 8
            assert page.locator("#timeline-bands .lb-band").nth(1).get_attribute("data-class") == "grass"
            # ---- nudge the third boundary: select it, one frame right, then one second right
            f3 = frames[2]
            ui.click(f'#timeline-bands .lb-handle[data-frame="{f3}"]')
            ui.press(".")
            _wait_saved(page, 9)
            ui.press(">")
            _wait_saved(page, 10)
            _, tr = _server_labels(server)
            assert tr[2][0] == min(f3 + 1 + 10, frames[3] - 1)
            # ---- undo the one-second nudge
            ui.press("Control+z")
            _wait_saved(page, 11)
            _, tr = _server_labels(server)
            assert tr[2] == (f3 + 1, 5)
            left_as = tr
            assert ui.n <= 20, f"{ui.n} key presses and clicks in total"
            # ---- reload: the labels are as left (also in the bands), and undo still works
            page.reload()
            page.wait_for_function("() => window.TS && window.TS.labels && window.TS.labels.ready", timeout=60_000)
            _wait_saved(page, 11)
            assert [tuple(t) for t in _page_labels(page)] == left_as
            assert page.locator("#timeline-bands .lb-band").count() == 8
            assert page.locator(f'#timeline-bands .lb-handle[data-frame="{f3 + 1}"]').count() == 1
            page.evaluate("() => document.activeElement && document.activeElement.blur()")
            page.keyboard.press("Control+z")
            _wait_saved(page, 12)
            assert _server_labels(server)[1][2] == (f3, 5)
            page.keyboard.press("Control+Shift+z")
            _wait_saved(page, 13)
            assert _server_labels(server)[1] == left_as
            print(f"labelling 8 transitions: {labelling_actions} key presses / clicks; whole session {ui.n}")
        finally:
            browser.close()


def test_stale_tab_gets_conflict_and_reloads(server, chromium_path):
    from playwright.sync_api import sync_playwright

    with sync_playwright() as p:
        browser = p.chromium.launch(executable_path=chromium_path, headless=True, args=ARGS)
        try:
            from _support import LiveEventGate

            ctx = browser.new_context(viewport={"width": 1400, "height": 900})
            gate = LiveEventGate(ctx)
            a, b = ctx.new_page(), ctx.new_page()
            for pg in (a, b):
                pg.goto(f"{server}/session/walk")
                pg.wait_for_function("() => window.TS && window.TS.labels && window.TS.labels.ready", timeout=60_000)
            v0, _ = _server_labels(server)
            # tab a misses b's change: its live polls of the labels and the pushed events are held back
            # (else it would show it)
            import re
            gate.hold(a.evaluate("window.TS.tabId"), "labels_changed")
            a.route(re.compile(r".*/api/sessions/walk/labels$"), lambda route: route.abort() if route.request.method == "GET" else route.continue_())
            # tab b edits first
            b.evaluate("() => window.TS.seek(300)")
            b.evaluate("() => document.activeElement && document.activeElement.blur()")
            b.keyboard.press("2")
            _wait_saved(b, v0 + 1)
            # tab a still shows version v0: its edit is refused, it shows why and reloads
            a.evaluate("() => window.TS.seek(310)")
            a.evaluate("() => document.activeElement && document.activeElement.blur()")
            a.keyboard.press("4")
            a.wait_for_function("() => document.querySelector('#labels-msg').textContent.includes('conflict')", timeout=20_000)
            _wait_saved(a, v0 + 1)
            v, tr = _server_labels(server)
            assert v == v0 + 1 and (300, 2) in tr and all(f != 310 for f, _ in tr)
            assert [tuple(t) for t in _page_labels(a)] == tr
        finally:
            browser.close()
