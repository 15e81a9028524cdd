"""End-to-end (headless Chromium): the terrain panel of doc 001 (issue 16 point 5).

A simulated legged run with camera images and foot forces, a terrain model in the data folder's
models/: the panel lists the model, its class overlay appears over the camera image (and its PNG
has the image's size and the vocabulary's colours), the ground reaction score is computed and
drawn, the cost grid is built (a job) and shown in the 3D view, two clicks in the 3D view (the
pick API, which is what a click sends) plan a Dijkstra path that the tab's scene then holds and
the page reports. A session without images or forces gets its messages instead of empty controls.
"""

from __future__ import annotations

import io
import time

import httpx
import numpy as np
import pytest
import torch

from _support import open_session_page, serve, wait_until

pytestmark = [pytest.mark.e2e, pytest.mark.slow]

MODEL = "tiny_terrain"


@pytest.fixture(scope="module")
def server(tmp_path_factory):
    from terrainstudio.learn.checkpoint import ModelCard, save_checkpoint
    from terrainstudio.learn.terrain.networks import ARCH, TerrainERFNet
    from terrainstudio.server import create_app
    from terrainstudio.sessions.simulate.run import SimConfig, simulate
    from terrainstudio.testing.synthetic import make_synthetic_session
    from terrainstudio.workspace import Workspace

    d = tmp_path_factory.mktemp("e2e_terrain") / "data"
    simulate(SimConfig(world="terrain_classes", seed=8, duration_s=16.0, features=False, keyframe_interval_s=2.0,
                       camera_rate_hz=1.0, image_width=160, image_height=120, name="legged"), d)
    make_synthetic_session(d, "tracked", n_frames=30, n_keyframes=1, grid_shape=(32, 32), n_images=0,
                           robot="tracked_flippers", lidar_points=100)
    torch.manual_seed(0)
    kw = {"n_classes": 5, "widths": [8, 16, 24], "n_mid": 1, "dilations": [2, 4]}
    net = TerrainERFNet(**kw)
    card = ModelCard(name=MODEL, task="terrain", method="erfnet_skip+mt", robot="",
                     architecture={"name": ARCH, "kwargs": kw}, input_channels=["r", "g", "b"], data=[], config={},
                     git_commit=None, metrics={}, train_time_s=0.0, n_parameters=0, weights_sha256="", created="",
                     extra={"class_ids": [1, 2, 3, 4, 5], "class_names": ["asphalt", "path", "grass", "dirt", "sand"],
                            "image_size": [160, 120]})
    save_checkpoint(d / "models" / MODEL, net, card)
    ws = Workspace(d)
    app = create_app(ws)
    with serve(app, ws="websockets-sansio") as base:
        yield base, app, d
    ws.close()


def _wait(fn, timeout=120.0, what="condition"):
    return wait_until(fn, what, timeout)


def _open(browser, base, sid):
    page, errors = open_session_page(browser, base, sid)
    page.evaluate("window.TS.showTab && window.TS.showTab('terrain')")
    page.wait_for_selector("#terrain-panel[data-ready='1']", state="attached")
    return page, errors


def test_overlay_cost_grid_and_a_planned_path(server, browser):
    from PIL import Image

    base, app, data = server
    page, errors = _open(browser, base, "legged")
    tab = page.evaluate("window.TS.tabId")
    assert page.locator("#tr-model option").count() >= 1
    assert MODEL in page.locator("#tr-model").inner_text()
    # the class overlay over the camera image
    page.evaluate("window.TS.seek(100)")
    page.check("#tr-overlay-on")
    page.wait_for_function("document.querySelector('#tr-overlay') && document.querySelector('#tr-overlay').dataset.loaded", polling=200)
    assert page.eval_on_selector("#tr-overlay", "e => getComputedStyle(e).display") == "block"
    url = page.eval_on_selector("#tr-overlay", "e => e.dataset.url")
    png = httpx.get(base + url, timeout=60)
    assert png.status_code == 200 and png.headers["content-type"] == "image/png"
    im = np.asarray(Image.open(io.BytesIO(png.content)))
    assert im.shape == (120, 160, 4)
    vocab = {(0x80, 0x80, 0x80), (0xd6, 0x27, 0x28), (0x2c, 0xa0, 0x2c), (0x8c, 0x56, 0x4b), (0xe6, 0xc2, 0x29)}
    assert {tuple(c) for c in im[..., :3].reshape(-1, 3)[::97]} <= vocab
    assert abs(int(im[0, 0, 3]) - 153) <= 1  # opacity 0.6
    page.select_option("#tr-kind", "score")
    page.wait_for_function("document.querySelector('#tr-overlay').dataset.loaded.includes('kind=score')", polling=200)
    # the ground reaction score, drawn as a signal
    page.click("#tr-grs")
    page.wait_for_function("document.querySelector('#tr-grs-info').textContent.includes('stances')", polling=300)
    assert not page.locator("#tr-grs-plot").is_hidden()
    assert page.evaluate("document.querySelector('#timeline-bands').nextElementSibling.id") == "tr-grs-plot"  # under the timeline
    # the cost grid (a job), shown in the 3D view
    page.click("#tr-costmap")
    page.wait_for_function("document.querySelector('#tr-status').textContent.includes('cost grid in the 3D view')",
                           polling=300, timeout=240000)
    scene = httpx.get(f"{base}/api/tabs/{tab}/scene", timeout=30).json()
    assert scene["scene"]["terrain"]["costgrid"] > 100
    # plan: two clicks in the 3D view (the pick API sends what a click sends) -> the path is drawn
    page.click("#tr-plan")
    from terrainstudio.sessions import SessionReader

    r = SessionReader(data / "legged")
    k = 100

    seen = []

    def at_frame():  # the 3D view shows frame k (its keyframe map is what a click hits)
        # a seek made before the tab's socket opened can be lost (the page then skips a seek to the
        # frame it believes it sent): step off and back
        page.evaluate(f"window.TS.seek({k - 1}); window.TS.seek({k})")
        s = httpx.get(f"{base}/api/tabs/{tab}/scene", params={"wait": 2.0}, timeout=30).json()
        seen[:] = [{key: s.get(key) for key in ("connected", "version", "applied_version", "error")} | {"frame": s["state"].get("frame")}]
        return s["connected"] and s["state"]["frame"] == k and s["applied_version"] >= s["version"]

    try:
        _wait(at_frame, what=f"the 3D view at frame {k}")
    except AssertionError as e:
        raise AssertionError(f"{e}: {seen}") from None

    x, y = r.poses[k, :2]
    for dx in (1.0, 2.5):
        _wait(lambda: httpx.post(f"{base}/api/tabs/{tab}/pick", timeout=60,
                                 json={"origin": [x + dx, y, 30.0], "direction": [0, 0, -1]}).status_code == 200,
              what="a pick on the map")
        time.sleep(0.5)
    page.wait_for_function("document.querySelector('#tr-path').textContent.startsWith('path:')", polling=200)
    scene = _wait(lambda: (s := httpx.get(f"{base}/api/tabs/{tab}/scene", timeout=30).json())["scene"].get("terrain", {}).get("path") and s,
                  what="the path in the scene")
    assert scene["scene"]["terrain"]["path"] >= 2 and scene["scene"]["terrain"]["path_length_m"] > 1.0
    assert "drawn in the 3D view" in page.inner_text("#tr-path")
    assert not errors, errors
    page.close()


def test_session_without_images_or_forces_says_so(server, browser):
    base, app, data = server
    page, errors = _open(browser, base, "tracked")
    text = page.inner_text("#terrain-panel")
    assert "no camera images" in text and "no foot force signals" in text
    assert page.locator("#tr-overlay-on").count() == 0 and page.locator("#tr-grs").count() == 0
    r = httpx.post(f"{base}/api/sessions/tracked/terrain/ground-reaction", timeout=30)
    assert r.status_code == 422 and "foot force" in r.json()["detail"]
    assert not errors, errors
    page.close()
