"""End-to-end hold painting in headless Chromium (Playwright) against a real server process.

Paint strokes with the mouse, switch class, erase, undo, zoom / pan, reload (the mask is as left),
check the stroke latency (painted under the pointer at the next animation frame), the COCO export
round trip (pycocotools decodes exactly the painted mask), two tabs painting one image, and the
crash test (SIGKILL after an acknowledged stroke).
"""

from __future__ import annotations

import base64
import time

import httpx
import numpy as np
import pytest

from terrainstudio.labels.holds import rasterise_stroke
from terrainstudio.testing.wall import make_wall_session
from _support import CHROMIUM_ARGS, free_port, kill_hard, start_server

pytestmark = [pytest.mark.e2e, pytest.mark.slow]

ARGS = CHROMIUM_ARGS
W, H = 640, 480
MASK_JS = """() => { const m = window.TS.paint.mask; let s = ""; for (let i = 0; i < m.length; i += 0x8000)
  s += String.fromCharCode.apply(null, m.subarray(i, i + 0x8000)); return btoa(s); }"""


@pytest.fixture()
def server(tmp_path):
    make_wall_session(tmp_path)
    port = free_port()
    proc = start_server(tmp_path, port)
    box = {"proc": proc, "port": port, "data": tmp_path}
    yield box
    if box["proc"].poll() is None:
        kill_hard(box["proc"])


@pytest.fixture()
def browser(chromium_path):
    from playwright.sync_api import sync_playwright

    with sync_playwright() as p:
        b = p.chromium.launch(executable_path=chromium_path, headless=True, args=ARGS)
        yield b
        b.close()


def _open(browser, port):
    page = browser.new_page(viewport={"width": 1400, "height": 1000})
    errors: list[str] = []
    page.on("pageerror", lambda e: errors.append(str(e)))
    page.goto(f"http://127.0.0.1:{port}/session/wall?tab=holds")  # the side panel's holds tab
    page.wait_for_function("window.TS && window.TS.paint && window.TS.paint.loaded", timeout=60_000)
    page.click("#paint-expand")
    page.evaluate("window.TS.paint.fit()")
    page._holds_errors = errors  # noqa: SLF001
    return page


def _local_mask(page) -> np.ndarray:
    return np.frombuffer(base64.b64decode(page.evaluate(MASK_JS)), np.uint8).reshape(H, W)


def _server_mask(port, m=0) -> tuple[np.ndarray, int]:
    r = httpx.get(f"http://127.0.0.1:{port}/api/sessions/wall/holds/arm/{m}/mask", timeout=30)
    return np.frombuffer(r.content, np.uint8).reshape(H, W).copy(), int(r.headers["X-Hold-Version"])


def _settle(page, timeout=30_000):
    page.wait_for_function("window.TS.paint.queued === 0 && !window.TS.paint.stroke", timeout=timeout)


def _to_screen(page, x, y):
    b = page.locator("#paint-overlay").bounding_box()
    return b["x"] + x * b["width"] / W, b["y"] + y * b["height"] / H


def _stroke(page, pts, steps=8):
    page.mouse.move(*_to_screen(page, *pts[0]))
    page.mouse.down()
    for p in pts[1:]:
        page.mouse.move(*_to_screen(page, *p), steps=steps)
    page.mouse.up()


def test_paint_switch_erase_undo_zoom_reload_export(server, browser):
    from pycocotools import mask as mask_utils

    port = server["port"]
    page = _open(browser, port)
    assert "tilt 11.5°" in page.inner_text("#paint-tilt")
    page.evaluate("window.TS.paint.stats.probe = true")

    _stroke(page, [(100, 100), (200, 140), (260, 100)])  # foot (default class)
    page.click("#paint-class-hand")
    _stroke(page, [(300, 300), (360, 330)])
    page.mouse.move(*_to_screen(page, 320, 200))
    page.keyboard.press("3")  # both, by key over the panel
    page.keyboard.press("]")  # bigger brush
    _stroke(page, [(420, 200), (470, 240)])
    page.click("#paint-eraser")
    _stroke(page, [(150, 90), (150, 150)])  # erase through the foot stroke
    _settle(page)
    before_undo = _local_mask(page)
    assert (before_undo[90:150, 146:154] == 0).all()
    page.mouse.move(*_to_screen(page, 320, 200))
    page.keyboard.press("Control+z")  # undo the eraser stroke
    _settle(page)
    page.wait_for_function("window.TS.paint.stale === false")
    time.sleep(0.3)
    mask = _local_mask(page)
    assert mask[120, 150] == 1 and (mask == 2).sum() > 100 and (mask == 3).sum() > 100

    # zoom in at a point and pan; a dot painted there lands on the same image pixel
    page.click("#paint-brush")
    page.click("#paint-class-foot")
    page.mouse.move(*_to_screen(page, 520, 400))
    page.mouse.wheel(0, -600)
    b = page.locator("#paint-view-painted").bounding_box()
    page.mouse.move(b["x"] + 200, b["y"] + 200)
    page.mouse.down(button="right")
    page.mouse.move(b["x"] + 150, b["y"] + 170, steps=4)
    page.mouse.up(button="right")
    zoom = page.evaluate("window.TS.paint.zoom")
    assert zoom > 1.2
    _stroke(page, [(520, 400)])
    _settle(page)
    server_mask, version = _server_mask(port)
    assert server_mask[400, 520] == 1 and version == 6  # 4 strokes + undo + dot
    assert np.array_equal(server_mask, _local_mask(page))

    # the browser's pixels equal the Python rasteriser on the stored polylines (same rule)
    strokes = httpx.get(f"http://127.0.0.1:{port}/api/sessions/wall/holds/arm/0/strokes", timeout=30).json()["strokes"]
    assert [s["tool"] for s in strokes] == ["brush", "brush", "brush", "eraser", "brush"]
    assert [s["active"] for s in strokes] == [True, True, True, False, True]
    assert [s["class_id"] for s in strokes] == [1, 2, 3, 0, 1]
    for s in strokes:
        bbox, bits = rasterise_stroke(s["points"], s["radius"], (H, W))
        sent = np.unpackbits(np.frombuffer(base64.b64decode(s["pixels"]), np.uint8), count=s["bbox"][2] * s["bbox"][3])
        full_py = np.zeros((H, W), bool)
        full_js = np.zeros((H, W), bool)
        full_py[bbox[1]:bbox[1] + bbox[3], bbox[0]:bbox[0] + bbox[2]] = bits
        x0, y0, w, h = s["bbox"]
        full_js[y0:y0 + h, x0:x0 + w] = sent.reshape(h, w).astype(bool)
        assert np.array_equal(full_js, full_py)

    # latency: every probed pointer event had its pixel on the overlay at the next animation frame
    stats = page.evaluate("({lat: window.TS.paint.stats.latencies, h: window.TS.paint.stats.handlerMs, miss: window.TS.paint.stats.misses})")
    lat, hms = np.array(stats["lat"]), np.array(stats["h"])
    print(f"\nstroke latency event->next frame: median {np.median(lat):.1f} ms, p95 {np.percentile(lat, 95):.1f} ms, "
          f"max {lat.max():.1f} ms over {lat.size} events; paint handler median {np.median(hms):.2f} ms, p95 {np.percentile(hms, 95):.2f} ms")
    assert lat.size >= 20 and stats["miss"] == 0
    assert np.percentile(hms, 95) < 16.0  # the synchronous paint work fits well inside one frame

    # export round trip: pycocotools decodes exactly the painted mask
    coco = httpx.get(f"http://127.0.0.1:{port}/api/sessions/wall/holds/export/coco", timeout=30).json()
    decoded = np.zeros((H, W), np.uint8)
    for a in coco["annotations"]:
        rle = {"size": a["segmentation"]["size"], "counts": a["segmentation"]["counts"].encode()}
        decoded[mask_utils.decode(rle).astype(bool)] = a["category_id"]
    assert np.array_equal(decoded, server_mask)

    # checking a painter: truth beside with IoU per class (same numbers as the API), proposal grid
    page.check("#paint-truth")
    page.wait_for_selector("#paint-iou tr[data-class=foot] td.iou", timeout=20_000)
    cmp = httpx.get(f"http://127.0.0.1:{port}/api/sessions/wall/holds/arm/0/compare", timeout=30).json()
    for k in ("foot", "hand", "both"):
        shown = page.inner_text(f"#paint-iou tr[data-class={k}] td.iou")
        assert shown == f"{cmp['iou'][k]:.3f}"
    assert page.locator("#paint-view-truth").is_visible()
    page.check("#paint-grid")
    page.wait_for_function("window.TS.paint.proposal && window.TS.paint.proposal.version === 6", timeout=20_000)
    prop = page.evaluate("window.TS.paint.proposal")
    assert len(prop["centers"]) == 266 and any(prop["foot"]) and any(prop["hand"])

    # reload: the mask is as left, undo / redo still work
    painted = _local_mask(page)
    page.reload()
    page.wait_for_function("window.TS && window.TS.paint && window.TS.paint.loaded", timeout=60_000)
    time.sleep(0.3)
    assert np.array_equal(_local_mask(page), painted)
    assert page.evaluate("window.TS.paint.version") == 6
    page.click("#paint-undo")  # takes back the dot (survives the reload)
    _settle(page)
    page.wait_for_function("window.TS.paint.stale === false && window.TS.paint.version === 7")
    assert _local_mask(page)[400, 520] == 0 and _server_mask(port)[0][400, 520] == 0
    assert not page._holds_errors or all("viser" in e or "3D viewer" in e for e in page._holds_errors)  # noqa: SLF001


def test_two_tabs_and_sigkill_after_acknowledged_stroke(server, browser):
    port = server["port"]
    a = _open(browser, port)
    b = _open(browser, port)
    _stroke(a, [(100, 100), (200, 100)])
    _settle(a)
    a.evaluate("window.TS.paint.poll = () => {}; window.TS.paint.onLive = () => {}")  # A neither looks at the server nor takes its events until it acts
    b.click("#paint-class-hand")
    _stroke(b, [(150, 80), (150, 130)])  # crosses A's stroke
    _settle(b)
    b.wait_for_function("window.TS.paint.version === 2 && window.TS.paint.stale === false")
    # A, unaware of B's stroke, presses undo: refused (409), told, reloaded -- B's stroke is kept
    a.click("#paint-undo")
    a.wait_for_function("window.TS.paint.version === 2 && window.TS.paint.queued === 0 && !window.TS.paint.stale", timeout=20_000)
    assert "undo refused: another tab changed this image" in a.inner_text("#paint-status")
    time.sleep(0.3)
    server_mask, v = _server_mask(port)
    assert v == 2 and (server_mask == 1).sum() > 50 and (server_mask == 2).sum() > 50
    assert np.array_equal(_local_mask(a), server_mask) and np.array_equal(_local_mask(b), server_mask)

    # crash test: one more stroke, acknowledged, then SIGKILL; after the restart it is there
    a.click("#paint-class-both")
    _stroke(a, [(400, 300), (450, 350)])
    _settle(a)
    a.wait_for_function("window.TS.paint.version === 3")
    acked = _local_mask(a)
    assert (acked == 3).sum() > 50
    kill_hard(server["proc"])
    server["proc"] = start_server(server["data"], port)
    a.reload()
    a.wait_for_function("window.TS && window.TS.paint && window.TS.paint.loaded", timeout=60_000)
    time.sleep(0.3)
    assert a.evaluate("window.TS.paint.version") == 3
    assert np.array_equal(_local_mask(a), acked)
    assert np.array_equal(_server_mask(port)[0], acked)
