"""End-to-end hold prediction in headless Chromium (Playwright) against a real server process:
predict holds on an image, see true / false positives, accept them (one edit), undo the accept,
reload the page: the painted mask is intact. Also the route button and a clear error for a
corrupted checkpoint."""

from __future__ import annotations

import base64
import time

import httpx
import numpy as np
import pytest

from terrainstudio.labels.holds import pack_bits, rasterise_stroke
from terrainstudio.testing.wall import make_wall_session
from _support import CHROMIUM_ARGS, free_port, kill_hard, start_server
from test_holds_model_api import write_tiny_model

pytestmark = [pytest.mark.e2e, pytest.mark.slow]
BROWSER_ARGS = CHROMIUM_ARGS  # the conftest's module-scoped browser, launched with these

W, H = 640, 480
API = "/api/sessions/wall/holds/arm"
MASK_JS = """() => { const m = window.TS.paint.mask; let s = ""; for (let i = 0; i < m.length; i += 0x8000)
  s += String.fromCharCode.apply(null, m.subarray(i, i + 0x8000)); return btoa(s); }"""


@pytest.fixture()
def server(tmp_path):
    make_wall_session(tmp_path)
    write_tiny_model(tmp_path)
    port = free_port()
    proc = start_server(tmp_path, port)
    yield {"proc": proc, "port": port, "data": tmp_path}
    if proc.poll() is None:
        kill_hard(proc)


def _open(browser, port):
    page = browser.new_page(viewport={"width": 1400, "height": 1000})
    errors: list[str] = []
    page.on("pageerror", lambda e: errors.append(str(e)))
    page.goto(f"http://127.0.0.1:{port}/session/wall?tab=holds")
    page.wait_for_function("window.TS && window.TS.paint && window.TS.paint.loaded", timeout=60_000)
    page.wait_for_function("document.querySelector('#paint-model').options.length > 0", timeout=30_000)
    page.click("#paint-expand")
    return page, errors


def _local(page) -> np.ndarray:
    return np.frombuffer(base64.b64decode(page.evaluate(MASK_JS)), np.uint8).reshape(H, W)


def _server(port) -> tuple[np.ndarray, int]:
    r = httpx.get(f"http://127.0.0.1:{port}{API}/0/mask", timeout=30)
    return np.frombuffer(r.content, np.uint8).reshape(H, W).copy(), int(r.headers["X-Hold-Version"])


def _settle(page):
    page.wait_for_function("window.TS.paint.queued === 0 && !window.TS.paint.stroke && !window.TS.paint.stale", timeout=60_000)
    time.sleep(0.3)


def test_predict_accept_undo_reload(server, browser):
    port = server["port"]
    bbox, bits = rasterise_stroke([[120, 100], [140, 110]], 16, (H, W))
    r = httpx.post(f"http://127.0.0.1:{port}{API}/0/strokes", timeout=30,
                   json={"tool": "brush", "class_id": 1, "radius": 16, "points": [[120, 100], [140, 110]],
                         "bbox": list(bbox), "pixels": base64.b64encode(pack_bits(bits)).decode()})
    assert r.status_code == 200
    painted, v0 = _server(port)
    page, errors = _open(browser, port)
    page.select_option("#paint-model", "tiny")
    page.click("#paint-predict")
    page.wait_for_function("window.TS.paint.pred && window.TS.paint.pred.n > 0", timeout=60_000)
    pred = page.evaluate("window.TS.paint.pred")
    low = max(0.05, np.floor(min(pred["p_foot"] + pred["p_hand"]) * 20) / 20)
    page.evaluate(f"(() => {{ const s = document.querySelector('#paint-threshold'); s.value = {low}; s.dispatchEvent(new Event('input')); }})()")
    info = page.inner_text("#paint-pred-info")
    assert "tiny" in info and "TP" in info and "FP" in info
    counts = page.evaluate("window.TS.paint.predCounts()")
    assert counts["foot"][0] >= 1 and counts["foot"][0] + counts["foot"][1] == pred["n"]  # the painted hold: a dot
    drawn = page.evaluate("""() => { const c = document.querySelector('#paint-predlayer'); const d = c.getContext('2d').getImageData(0, 0, c.width, c.height).data;
      let n = 0; for (let i = 3; i < d.length; i += 4) if (d[i]) n++; return n; }""")
    assert drawn > 100
    page.click("#paint-accept")
    page.wait_for_function("window.TS.paint.lastAccept", timeout=60_000)
    _settle(page)
    accepted, v1 = _server(port)
    assert v1 == v0 + 1 and (accepted > 0).sum() > (painted > 0).sum()
    assert np.array_equal(_local(page), accepted)
    assert "accepted" in page.inner_text("#paint-pred-info")
    page.mouse.move(700, 400)
    page.click("#paint-undo")
    _settle(page)
    back, v2 = _server(port)
    assert v2 == v1 + 1 and np.array_equal(back, painted)
    page.wait_for_function("window.TS.paint.version === %d" % v2, timeout=30_000)
    assert np.array_equal(_local(page), painted)
    page.reload()
    page.wait_for_function("window.TS && window.TS.paint && window.TS.paint.loaded && window.TS.paint.version === %d" % v2, timeout=60_000)
    assert np.array_equal(_local(page), painted)  # the painted mask is intact after the reload
    page.wait_for_function("[...document.querySelector('#paint-image').options].every(o => o.dataset.status)", timeout=30_000)
    status = page.evaluate("[...document.querySelector('#paint-image').options].map(o => o.dataset.status)")
    assert status == ["painted", "untouched"]
    # the route button answers (found or with its reason) and draws nothing broken
    page.select_option("#paint-model", "tiny")
    page.click("#paint-route")
    page.wait_for_function("window.TS.paint.route", timeout=60_000)
    assert "route" in page.inner_text("#paint-pred-info")
    assert not errors, errors


def test_corrupted_checkpoint_is_a_clear_error(server, browser):
    w = server["data"] / "models" / "tiny" / "model.safetensors"
    w.write_bytes(w.read_bytes()[:-8] + b"garbage!")
    page, errors = _open(browser, server["port"])
    page.select_option("#paint-model", "tiny")
    page.click("#paint-predict")
    page.wait_for_function("document.querySelector('#paint-pred-info').textContent.includes('predict:')", timeout=60_000)
    assert "corrupted" in page.inner_text("#paint-pred-info")
    assert not errors, errors
