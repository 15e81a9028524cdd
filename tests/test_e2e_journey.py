"""The app as a user lives in it (issue 19): a new user's whole path, in a real headless Chromium
(Playwright), through the visible UI only: clicks on links, tabs and buttons, keys, a drag of the
mouse; the server is read over HTTP only to assert and to wait.

The server is the app ``./scripts/serve.sh`` starts (``create_app`` with the viser 3D server, the
shipped models of models/) on a copy of the bundled sample_data/. The journey:

1. the session browser lists the four sample runs; a click on ``climbing_wall`` opens it;
2. labels tab: "1 asphalt" (a class button) at frame 0; "jump to t" 4 s, then key 3 (grass) marks
   a transition at frame 40; two bands on the timeline, the label saved;
3. holds tab: the painter follows the timeline to image 4 (frame 40); "hand", a drag paints a stroke;
4. "predict holds" (the shipped holds_cnn), "accept": the predictions become painted labels;
5. infer tab: the shipped support-terrain models are for tracked_flippers: the tab says why none
   fits this quadruped run (instead of offering models whose job can only fail);
6. the labels' CSV and the holds' COCO JSON downloaded through the panels' links: the CSV has the
   two labels, the COCO decodes (pycocotools) to the server's mask, the stroke's pixels as "hand";
7. a reload shows everything again (bands, transitions, painted mask drawn, image marked painted);
8. back to the session browser (the home link): climbing_wall shows its labelled / painted
   progress; ``indoor_obstacles`` (a tracked run): infer tab, "predict: run" with the first model
   offered (rigid_r: flexible_r needs visual features this run lacks), its Table I column filled;
   after a reload the column is still there.

No console error on any page of the journey. The 3D view's page is answered blank (software
WebGL is not under test here and would slow the journey down; tests/test_e2e_models.py draws it).
"""

from __future__ import annotations

import csv
import io
import json
import re
import shutil
import time
from pathlib import Path

import httpx
import numpy as np
import pytest

from _support import CHROMIUM_ARGS, serve, wait_until

pytestmark = [pytest.mark.e2e, pytest.mark.slow]
pytest.importorskip("playwright")

BROWSER_ARGS = CHROMIUM_ARGS  # the conftest's module-scoped browser, launched with these (no 3D view drawn)
REPO = Path(__file__).resolve().parents[1]
VIEWPORT = {"width": 1400, "height": 950}
WAIT_S = 90.0
WALL, RUN = "climbing_wall", "indoor_obstacles"
W, H = 640, 480  # the climbing wall's arm camera


@pytest.fixture(scope="module")
def server(tmp_path_factory):
    from terrainstudio.server import create_app

    data = tmp_path_factory.mktemp("journey") / "sample_data"
    shutil.copytree(REPO / "sample_data", data, ignore=shutil.ignore_patterns("derived", "labels.sqlite*"))
    with serve(create_app(data), ws="websockets-sansio") as base:
        yield base


def _until(fn, what, timeout=WAIT_S):
    return wait_until(fn, what, timeout)


def _labels(base, sid=WALL):
    lab = httpx.get(f"{base}/api/sessions/{sid}/labels", timeout=30).json()
    return lab["version"], [(t["frame"], t["class_id"]) for t in lab["transitions"]]


def _server_mask(base, m):
    r = httpx.get(f"{base}/api/sessions/{WALL}/holds/arm/{m}/mask", timeout=30)
    return np.frombuffer(r.content, np.uint8).reshape(H, W).copy(), int(r.headers["X-Hold-Version"])


def _tab(page, name):
    page.get_by_role("tab", name=name, exact=True).click()
    page.wait_for_function("(n) => document.querySelector(`#side-tabs [data-tab-button=\"${n}\"]`).getAttribute('aria-selected') === 'true'",
                           arg=name, polling=100)


def _saved(page, version):
    page.wait_for_function(f"""() => {{ const s = document.querySelector('#labels-saved');
        return s && s.dataset.state === 'saved' && s.dataset.version === '{version}'; }}""", polling=100)


def _toast(page, text):
    page.wait_for_function("(t) => [...document.querySelectorAll('#toasts .toast')].some(x => x.textContent.includes(t))",
                           arg=text, polling=100)


def _paint_status(page, text):
    page.wait_for_function("(t) => document.querySelector('#paint-status').textContent.includes(t)", arg=text, polling=100)


def _drawn_mask(page) -> np.ndarray:
    """The hold classes as the painting panel draws them (its overlay canvas: blue foot, green hand, red both)."""
    rgba = page.evaluate("""() => { const c = document.querySelector('#paint-overlay');
        return Array.from(c.getContext('2d').getImageData(0, 0, c.width, c.height).data); }""")
    px = np.asarray(rgba, np.uint8).reshape(H, W, 4)
    out = np.zeros((H, W), np.uint8)
    on = px[..., 3] > 0
    out[on & (px[..., 2] == 255)] = 1
    out[on & (px[..., 1] == 255)] = 2
    out[on & (px[..., 0] == 255)] = 3
    return out


def _table_cell(page, model):
    return page.locator(f'#metrics-table tr[data-row="all.heightmap"] td[data-col="{model}"]')


def test_new_user_labels_paints_predicts_exports_and_finds_it_all_again(browser, server):
    from pycocotools import mask as mask_utils

    base = server
    t_start = time.monotonic()
    with browser.new_context(viewport=VIEWPORT, accept_downloads=True) as ctx:
        page = ctx.new_page()
        page.set_default_timeout(WAIT_S * 1000)
        errors: list = []
        page.on("console", lambda m: errors.append(f"console {m.type}: {m.text} {m.location}") if m.type == "error" else None)
        page.on("pageerror", lambda e: errors.append(f"pageerror: {e}"))
        page.route("**/viser/**", lambda route: route.fulfill(status=200, content_type="text/html",
                                                              body="<!doctype html><title>3D</title>"))

        # ---- 1. the session browser: the four sample runs; open the climbing wall
        page.goto(base + "/")
        page.wait_for_selector(f'#sessions tr[data-session="{WALL}"]')
        assert page.locator("#sessions tbody tr[data-session]").count() == 4
        assert page.text_content(f'#sessions tr[data-session="{WALL}"] td[data-col="painted"]').strip().endswith("(0/16)")
        page.get_by_role("link", name=WALL, exact=True).click()
        page.wait_for_url(re.compile(rf"/session/{WALL}"))
        page.wait_for_selector("#labels-saved[data-state='saved']", state="attached")
        assert WALL in page.text_content("#session-name")

        # ---- 2. terrain labels: a class button at frame 0, then a key at t = 4 s (frame 40)
        _tab(page, "labels")
        _saved(page, 0)
        page.get_by_role("button", name="1 asphalt", exact=True).click()
        _saved(page, 1)
        page.get_by_label("jump to t [s]").fill("4")
        page.get_by_label("jump to t [s]").press("Enter")
        page.wait_for_function("() => document.querySelector('#frame-input').value === '40'", polling=100)
        page.keyboard.press("Escape")  # the keys back to the page (the box said so), then: grass from now on
        page.keyboard.press("3")
        _toast(page, "grass from frame 40 on")
        _saved(page, 2)
        assert _labels(base) == (2, [(0, 1), (40, 3)])
        bands = page.locator("#timeline-bands .lb-band")
        assert bands.count() == 2 and bands.nth(1).get_attribute("data-class") == "grass"
        assert page.text_content("#lb-current") == "now: grass"

        # ---- 3. holds: the painter shows the image at the playhead; a hand stroke by mouse
        _tab(page, "holds")
        page.wait_for_function("() => document.querySelector('#paint-image').value === '4'", polling=100)
        _paint_status(page, "saved · version 0")
        page.wait_for_function("() => document.querySelector('#paint-model').options.length > 0", polling=100)
        page.get_by_role("button", name="hand", exact=True).click()
        box = page.locator("#paint-overlay").bounding_box()
        to = lambda x, y: (box["x"] + x * box["width"] / W, box["y"] + y * box["height"] / H)  # noqa: E731
        page.mouse.move(*to(60, 60))
        page.mouse.down()
        page.mouse.move(*to(140, 90), steps=8)
        page.mouse.up()
        _paint_status(page, "saved · version 1 · 1 strokes")
        stroke, v1 = _server_mask(base, 4)
        assert v1 == 1 and set(np.unique(stroke).tolist()) == {0, 2} and (stroke == 2).sum() > 200
        assert np.array_equal(_drawn_mask(page), stroke)

        # ---- 4. predict holds with the shipped model, accept them (one edit)
        assert page.input_value("#paint-model") == "holds_cnn"
        page.get_by_role("button", name="predict holds", exact=True).click()
        page.wait_for_function("() => /foot \\d+ TP \\/ \\d+ FP/.test(document.querySelector('#paint-pred-info').textContent)", polling=100)
        assert "holds_cnn" in page.text_content("#paint-pred-info")
        page.get_by_role("button", name="accept", exact=True).click()
        page.wait_for_function("() => document.querySelector('#paint-pred-info').textContent.startsWith('accepted')", polling=100)
        _paint_status(page, "saved · version 2")
        accepted, v2 = _server_mask(base, 4)
        assert v2 == 2 and (accepted > 0).sum() > (stroke > 0).sum() + 100  # the model's holds painted
        assert (accepted[stroke == 2] == 2).all()  # the painter's stroke is kept
        page.wait_for_function("() => document.querySelector('#paint-image').selectedOptions[0].textContent.startsWith('●')", polling=100)
        page.wait_for_function("(n) => { const c = document.querySelector('#paint-overlay'); const d = c.getContext('2d').getImageData(0, 0, c.width, c.height).data;"
                               " let k = 0; for (let i = 3; i < d.length; i += 4) if (d[i]) k++; return k === n; }",
                               arg=int((accepted > 0).sum()), polling=200)
        assert np.array_equal(_drawn_mask(page), accepted)

        # ---- 5. support-terrain models: none fits a quadruped run, and the tab says why
        _tab(page, "infer")
        page.wait_for_selector("#no-models:not([hidden])")
        why = page.text_content("#no-models")
        assert "fits this run" in why and "tracked_flippers, not quadruped" in why, why
        assert not page.is_visible("#run-model-all")

        # ---- 6. downloads: the labels as CSV (labels tab), the holds as COCO JSON (holds tab)
        _tab(page, "labels")
        with page.expect_download() as dl:
            page.locator("#lb-downloads").get_by_role("link", name="CSV", exact=True).click()
        assert dl.value.suggested_filename == f"{WALL}_transitions.csv"
        rows = list(csv.DictReader(io.StringIO(Path(dl.value.path()).read_text())))
        assert [(r["class"], int(r["frame_start"])) for r in rows] == [("asphalt", 0), ("grass", 40)], rows
        assert int(rows[0]["frame_end"]) == 39 and rows[1]["class_id"] == "3"
        _tab(page, "holds")
        with page.expect_download() as dl:
            page.get_by_role("link", name="COCO JSON", exact=True).click()
        assert dl.value.suggested_filename == f"{WALL}_holds_coco.json"
        coco = json.loads(Path(dl.value.path()).read_text())
        assert [(im["camera"], im["image_index"]) for im in coco["images"]] == [("arm", 4)]
        assert {c["id"]: c["name"] for c in coco["categories"]}[2] == "hand"
        decoded = np.zeros((H, W), np.uint8)
        for a in coco["annotations"]:
            rle = {"size": a["segmentation"]["size"], "counts": a["segmentation"]["counts"].encode()}
            decoded[mask_utils.decode(rle).astype(bool)] = a["category_id"]
        assert np.array_equal(decoded, accepted)  # exactly the server's mask: the stroke (hand) and the accepted holds
        assert (decoded[stroke == 2] == 2).all()

        # ---- 7. a reload: every label, the stroke and the accepted holds are still shown
        page.reload()
        page.wait_for_selector("#labels-saved[data-state='saved'][data-version='2']", state="attached")
        assert page.get_attribute('#side-tabs [data-tab-button="holds"]', "aria-selected") == "true"  # the tab it was on
        assert page.input_value("#frame-input") == "40"  # and the frame
        _paint_status(page, "saved · version 2")
        page.wait_for_function("() => document.querySelector('#paint-image').value === '4'"
                               " && document.querySelector('#paint-image').selectedOptions[0].textContent.startsWith('●')", polling=100)
        assert np.array_equal(_drawn_mask(page), accepted)
        bands = page.locator("#timeline-bands .lb-band")
        assert [bands.nth(i).get_attribute("data-class") for i in range(bands.count())] == ["asphalt", "grass"]
        _tab(page, "labels")
        assert page.locator("#lb-list tr").count() == 3  # header + the two transitions
        assert "grass" in page.text_content("#lb-list") and page.text_content("#lb-current") == "now: grass"

        # ---- 8. back to the sessions: the progress shows; a tracked run gets a support-terrain prediction
        page.get_by_role("link", name="TerrainStudio").click()
        page.wait_for_selector(f'#sessions tr[data-session="{WALL}"]')
        labelled = page.text_content(f'#sessions tr[data-session="{WALL}"] td[data-col="labelled"]').strip()
        assert labelled == "100%", labelled  # asphalt from frame 0 on: every frame labelled
        # the painted count follows the label store while the server runs (one image painted: image 4)
        n_painted = next(s for s in httpx.get(f"{base}/api/sessions", timeout=30).json()["sessions"] if s["id"] == WALL)["n_painted_images"]
        painted = page.text_content(f'#sessions tr[data-session="{WALL}"] td[data-col="painted"]').strip()
        assert n_painted == 1 and painted.endswith("(1/16)"), (n_painted, painted)
        page.get_by_role("link", name=RUN, exact=True).click()
        page.wait_for_url(re.compile(rf"/session/{RUN}"))
        page.wait_for_selector("#labels-saved[data-state='saved']", state="attached")
        _tab(page, "infer")
        page.wait_for_selector("#model-row:not([hidden])")
        model = page.input_value("#model-select")
        assert model == "rigid_r", model  # the first model that fits (flexible_r needs visual features)
        assert page.locator("#model-select option[value='flexible_r']").is_disabled()
        assert _table_cell(page, model).count() == 0  # no results of it yet
        page.get_by_role("button", name="predict: run", exact=True).click()
        page.wait_for_selector('#jobs .job[data-status="done"]')
        page.wait_for_function(f"""() => {{ const c = document.querySelector('#metrics-table tr[data-row="all.heightmap"] td[data-col="{model}"]');
            return c && c.textContent !== '—'; }}""", polling=200)
        res = _until(lambda: (r := httpx.get(f"{base}/api/sessions/{RUN}/results", timeout=30).json())["table"]["columns"] and r,
                     "the results of the prediction")
        want = res["table"]["blocks"]["all"]["heightmap"][model]
        assert float(_table_cell(page, model).text_content()) == pytest.approx(want, abs=6e-4)
        page.reload()
        page.wait_for_function(f"""() => {{ const c = document.querySelector('#metrics-table tr[data-row="all.heightmap"] td[data-col="{model}"]');
            return c && c.textContent !== '—'; }}""", polling=200)
        assert float(_table_cell(page, model).text_content()) == pytest.approx(want, abs=6e-4)
        page.wait_for_load_state("networkidle")
        assert not errors, errors
    print(f"\nthe journey took {time.monotonic() - t_start:.1f} s")
