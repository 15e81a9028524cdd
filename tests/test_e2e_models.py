"""End-to-end (headless Chromium): a learned support-terrain model in the app. The inference panel
offers the model; predicting a run makes its map a layer of the tab's 3D scene (the rendered
pixels change when it is shown); the Table I panel gains the model's column; the pose solved on
the model's map fills a band of the pose-error strip under the timeline, and a click on the strip
goes to that frame."""

from __future__ import annotations

import time

import httpx
import numpy as np
import pytest
import torch

from terrainstudio.testing.synthetic import make_synthetic_session
from _support import open_session_page, serve

pytestmark = pytest.mark.e2e

MODEL = "tiny_rkkt"


@pytest.fixture(scope="module")
def server(tmp_path_factory):
    from terrainstudio.infer.registry import unregister_method
    from terrainstudio.learn.checkpoint import ModelCard, save_checkpoint
    from terrainstudio.learn.support.networks import RigidTerrainNet
    from terrainstudio.server import create_app
    from terrainstudio.workspace import Workspace

    d = tmp_path_factory.mktemp("e2e_models")
    make_synthetic_session(d / "data", "run", n_frames=40, n_keyframes=2, grid_shape=(64, 64), n_images=2,
                           image_size=(160, 120), lidar_points=200)
    torch.manual_seed(0)
    net = RigidTerrainNet(2, width=4)
    with torch.no_grad():  # a model whose map differs visibly from the others: ground lifted by 0.5 m
        net.net.head.bias.fill_(0.5)
    card = ModelCard(name=MODEL, task="support", method="r+kkt", robot="tracked_flippers",
                     architecture={"name": "support_rigid_v1", "kwargs": {"in_channels": 2, "width": 4}},
                     input_channels=["height", "known"], data=[], config={}, git_commit=None, metrics={},
                     train_time_s=0.0, n_parameters=0, weights_sha256="", created="")
    save_checkpoint(d / "models" / MODEL, net, card)
    ws = Workspace(d / "data")
    assert ws.add_models([d / "models"]) == [MODEL]
    app = create_app(ws)
    with serve(app, ws="websockets-sansio") as base:
        yield base, app, d / "data"
    ws.close()
    unregister_method(MODEL)


def _scene(base, tab, pred, timeout=120.0):
    t0, last = time.time(), None
    while time.time() - t0 < timeout:
        last = httpx.get(f"{base}/api/tabs/{tab}/scene", params={"wait": 2.0}, timeout=30).json()
        if last.get("connected") and last.get("scene") and last["applied_version"] >= last["version"] and pred(last):
            return last
        time.sleep(0.15)
    raise AssertionError(f"scene did not reach the expected state: {str(last)[:600]}")


def _settled_pixels(page, timeout=60.0) -> np.ndarray:
    """The 3D view's pixels once two pictures 0.5 s apart agree (the renderer has caught up)."""
    prev, t0 = _viewer_pixels(page), time.time()
    while time.time() - t0 < timeout:
        time.sleep(0.5)
        cur = _viewer_pixels(page)
        if float((np.abs(cur - prev).sum(axis=2) > 30).mean()) < 1e-4:
            return cur
        prev = cur
    return prev


def _viewer_pixels(page) -> np.ndarray:
    import io

    from PIL import Image

    png = page.locator("#viewer").screenshot()
    return np.asarray(Image.open(io.BytesIO(png)).convert("RGB"), np.int16)


def test_predict_a_run_show_the_layer_and_read_the_models_column(server, browser):
    base, app, data = server
    page, errors = open_session_page(browser, base, "run", viewport=(1100, 720), timeout_ms=180000, frames="=== 40")
    tab = page.evaluate("window.TS.tabId")
    _scene(base, tab, lambda s: "ground_truth" in s["scene"]["maps"])
    # the inference panel offers the model (and the pose on its map)
    page.wait_for_function(f"[...document.querySelectorAll('#model-select option')].some(o => o.value === '{MODEL}')", polling=100)
    page.evaluate("window.TS.showTab('infer')")  # the side panel's tabs (web/tabs.js)
    assert page.is_visible("#run-model-all") and not page.is_visible("#no-models")
    assert page.evaluate("[...document.querySelectorAll('#pose-map option')].map(o => o.value)").count(MODEL) == 1

    page.select_option("#model-select", MODEL)
    page.click("#run-model-all")
    page.wait_for_function(
        f"() => {{ const c = document.querySelector('tr[data-row=\"all.heightmap\"] td[data-col=\"{MODEL}\"]'); return c && c.textContent !== '—'; }}",
        polling=200)
    res = httpx.get(f"{base}/api/sessions/run/results").json()
    shown = float(page.inner_text(f'tr[data-row="all.heightmap"] td[data-col="{MODEL}"]'))
    assert shown == pytest.approx(res["table"]["blocks"]["all"]["heightmap"][MODEL], abs=6e-4)
    assert res["cached"]["maps"][MODEL] == 2

    # the prediction is its own layer of the tab's scene; showing it changes what is drawn
    sc = _scene(base, tab, lambda s: f"predicted:{MODEL}" in s["scene"]["maps"])
    layer = f"predicted:{MODEL}"
    page.evaluate("window.TS.showTab('view')")
    page.wait_for_selector(f'input[data-layer="{layer}"]')
    for other in ("ground_truth", "input"):
        if page.is_checked(f'input[data-layer="{other}"]'):
            page.uncheck(f'input[data-layer="{other}"]')
    page.uncheck(f'input[data-layer="{layer}"]')
    _scene(base, tab, lambda s: not s["scene"]["maps"][layer]["visible"] and not s["scene"]["maps"]["ground_truth"]["visible"])
    hidden = _settled_pixels(page)  # software WebGL: the frame without the layer, once drawn
    page.check(f'input[data-layer="{layer}"]')
    sc = _scene(base, tab, lambda s: s["scene"]["maps"][layer]["visible"])
    assert sc["scene"]["maps"][layer]["n_vertices_known"] > 0
    changed, t0 = 0.0, time.time()
    while time.time() - t0 < 90:  # until the (software) renderer has drawn the mesh; slow under load
        time.sleep(0.5)
        changed = float((np.abs(_viewer_pixels(page) - hidden).sum(axis=2) > 30).mean())
        if changed > 0.01:
            break
    assert changed > 0.01, f"only {changed:.4f} of the 3D view's pixels changed when the model's layer was shown"

    # the pose on the model's map: a column of the pose rows and a band of the error strip
    page.evaluate("window.TS.showTab('infer')")
    page.select_option("#pose-map", MODEL)
    page.click("#run-pose-all")
    page.wait_for_function(
        f"() => {{ const c = document.querySelector('tr[data-row=\"all.roll\"] td[data-col=\"{MODEL}\"]'); return c && c.textContent !== '—'; }}",
        polling=200)
    page.wait_for_function(f"document.querySelector('#error-strip').dataset.sources.split(',').includes('{MODEL}')", polling=100)
    assert page.is_visible("#error-strip")
    strip = page.locator("#error-strip").bounding_box()
    page.mouse.click(strip["x"] + strip["width"] * 0.75, strip["y"] + 3)
    page.wait_for_function("Math.abs(window.TS.frame - 30) <= 1", polling=100)
    assert not errors, errors
    page.close()
