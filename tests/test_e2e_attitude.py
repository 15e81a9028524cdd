"""End-to-end (headless Chromium): the attitude panel of doc 002. Predicting draws the measured and
the predicted pitch / roll curves (the GP's colour appears on the canvas), the danger band follows
the configured limits on the timeline, the mode advisor lists the five flipper modes with the
safest marked and follows the frame; a session of another robot gets the server's message."""

from __future__ import annotations

import pytest

from _attitude_support import attitude_workspace
from _support import serve

pytestmark = pytest.mark.e2e

GP_RGB = (0x3F, 0xB9, 0x50)
COUNT_COLOUR = """([id, rgb]) => {
  const c = document.getElementById(id); const d = c.getContext('2d').getImageData(0, 0, c.width, c.height).data;
  let n = 0; for (let i = 0; i < d.length; i += 4) if (Math.abs(d[i] - rgb[0]) < 12 && Math.abs(d[i + 1] - rgb[1]) < 12 && Math.abs(d[i + 2] - rgb[2]) < 12) n++;
  return n; }"""


@pytest.fixture(scope="module")
def server(tmp_path_factory):
    from terrainstudio.server import create_app

    with attitude_workspace(tmp_path_factory.mktemp("e2e_att")) as (ws, _), serve(create_app(ws), ws="websockets-sansio") as base:
        yield base, ws


def _open(browser, base, sid, n):
    page = browser.new_page(viewport={"width": 1200, "height": 800})
    page.set_default_timeout(120000)
    errors: list = []
    page.on("pageerror", lambda e: errors.append(str(e)))
    page.goto(f"{base}/session/{sid}?tab=attitude")
    page.wait_for_function(f"window.TS && window.TS.nFrames === {n}", polling=100)
    page.wait_for_selector("#attitude-predict")
    if page.evaluate("typeof window.TS.showTab") == "function":
        page.evaluate("window.TS.showTab('attitude')")
    return page, errors


def test_predicted_curves_danger_band_and_mode_advisor(server, browser):
    base, ws = server
    page, errors = _open(browser, base, "indoor_obstacles", 300)
    page.fill("#attitude-pitch-limit", "10")  # tight limits, so the sample run has danger intervals
    page.click("#attitude-predict")
    # "Predict" is a predict_attitude job of the server's job service: wait for that job, then for
    # the page to have drawn its result
    page.wait_for_function("document.querySelector('#attitude-status').dataset.job", polling=100)
    job = ws.jobs.wait(page.evaluate("document.querySelector('#attitude-status').dataset.job"), timeout=300)
    assert job.kind == "predict_attitude" and job.status == "done" and job.result["distance_cm"] == 30, job
    page.wait_for_function("document.querySelector('#attitude-status').textContent.includes('frames predicted')", polling=100)
    status = page.inner_text("#attitude-status")
    assert "30 cm ahead" in status and "0 danger" not in status
    assert f"{job.result['frames']} frames predicted" in status
    for canvas in ("attitude-pitch-plot", "attitude-roll-plot"):
        assert page.evaluate(COUNT_COLOUR, [canvas, list(GP_RGB)]) > 20, canvas  # the GP curve is drawn
        assert page.evaluate(COUNT_COLOUR, [canvas, [0xC9, 0xD1, 0xD9]]) > 20, canvas  # the measured one too
    assert page.locator("#attitude-danger-band .attitude-danger").count() >= 1
    page.wait_for_selector("#attitude-advisor table")
    rows = page.locator("#attitude-advisor tr[data-mode]")
    assert rows.count() == 5
    assert page.locator("#attitude-advisor tr.safest").count() == 1
    assert "safest" in page.inner_text("#attitude-advisor tr.safest")
    first = page.inner_text("#attitude-advisor .muted")
    page.evaluate("window.TS.seek(150)")
    page.wait_for_function("document.querySelector('#attitude-advisor .muted') && document.querySelector('#attitude-advisor .muted').textContent.startsWith('frame 150')", polling=100)
    assert first != page.inner_text("#attitude-advisor .muted")
    assert not errors, errors
    page.close()


def test_another_robot_gets_a_clear_message(server, browser):
    page, errors = _open(browser, server[0], "terrain_patches", 480)
    page.click("#attitude-predict")
    page.wait_for_function("document.querySelector('#attitude-status').className === 'error'", polling=100)
    msg = page.inner_text("#attitude-status")
    assert "tracked robot with flipper modes" in msg and "quadruped" in msg
    assert not errors, errors
    page.close()
