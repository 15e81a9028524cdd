"""End to end in headless Chromium: the session page's CoT tab shows the CoT per stride, makes the
aerial CoT map of the sample terrain_patches run (shipped model; a ``cot_map`` job the tab follows)
with the measured CoT on its path, shows the stored map again after a reload, never asks for a map
that is not there (no 404, no console error), and a session without power gets a clear message."""

from __future__ import annotations

import shutil
from pathlib import Path

import httpx
import numpy as np
import pytest

from terrainstudio.sessions import SessionWriter
from _support import CHROMIUM_ARGS, free_port, kill_hard, start_server

pytestmark = [pytest.mark.e2e, pytest.mark.slow]
REPO = Path(__file__).resolve().parents[1]


@pytest.fixture()
def server(tmp_path):
    shutil.copytree(REPO / "sample_data" / "terrain_patches", tmp_path / "terrain_patches")
    shutil.copy(REPO / "sample_data" / "terrain_patches_aerial.laz", tmp_path / "terrain_patches_aerial.laz")
    with SessionWriter(tmp_path, "nopower", robot="quadruped") as w:
        pose = np.zeros((40, 6))
        pose[:, 0] = np.linspace(0, 2, 40)
        w.set_frames(np.arange(40, dtype=np.int64) * 50_000_000, pose)
    port = free_port()
    proc = start_server(tmp_path, port)
    yield port
    kill_hard(proc)


@pytest.mark.skipif(not (REPO / "models" / "cot" / "card.json").is_file(), reason="models/cot not trained")
def test_cot_map_in_the_browser(server, chromium_path, tmp_path):
    from playwright.sync_api import sync_playwright

    with sync_playwright() as p:
        b = p.chromium.launch(executable_path=chromium_path, headless=True, args=CHROMIUM_ARGS)
        page = b.new_page(viewport={"width": 1400, "height": 1000})
        errors: list[str] = []
        page.on("pageerror", lambda e: errors.append(str(e)))
        console: list[str] = []  # a failed fetch shows as a console error too
        page.on("console", lambda m: console.append((m.text, m.location.get("url"))) if m.type == "error" else None)
        cot_answers: list[tuple[str, int]] = []
        page.on("response", lambda r: cot_answers.append((r.url, r.status)) if "/cot" in r.url else None)
        page.goto(f"http://127.0.0.1:{server}/session/terrain_patches?tab=cot")
        page.wait_for_function("document.querySelector('#cot-status') && document.querySelector('#cot-status').textContent.includes('CoT per stride')",
                               timeout=60_000)
        assert "stride" in page.text_content("#cot-status")
        # before any map: the tab asks the status, not the map (no 404)
        page.wait_for_function("() => performance.getEntriesByType('resource').some(e => e.name.includes('/cot/map/status'))", timeout=60_000)
        assert [u for u, _ in cot_answers if u.endswith("/cot/map")] == [] and all(c < 400 for _, c in cot_answers), cot_answers
        page.click("#cot-map-btn")
        page.wait_for_function("document.querySelector('#cot-map').dataset.cells > 0", timeout=120_000)
        jobs = httpx.get(f"http://127.0.0.1:{server}/api/jobs", params={"session_id": "terrain_patches", "kind": "cot_map"}).json()["jobs"]
        assert [j["status"] for j in jobs] == ["done"] and jobs[0]["result"]["shape"] == [60, 60]
        assert int(page.get_attribute("#cot-map", "data-cells")) > 3000  # 60 x 60 cells of 0.5 m
        info = page.text_content("#cot-map-info")
        assert "60 x 60 cells" in info and "mean |error|" in info
        # the canvas really shows a map: many distinct colours
        colours = page.evaluate("""() => { const c = document.querySelector('#cot-map'); const d = c.getContext('2d')
            .getImageData(0, 0, c.width, c.height).data; const s = new Set(); for (let i = 0; i < d.length; i += 16) s.add(d[i] * 65536 + d[i+1] * 256 + d[i+2]);
            return s.size; }""")
        assert colours > 20
        page.screenshot(path=str(tmp_path / "cot.png"))
        # a reload shows the stored map without a new job
        page.reload()
        page.wait_for_function("document.querySelector('#cot-map') && document.querySelector('#cot-map').dataset.cells > 3000", timeout=60_000)
        assert "60 x 60 cells" in page.text_content("#cot-map-info")
        assert len(httpx.get(f"http://127.0.0.1:{server}/api/jobs", params={"kind": "cot_map"}).json()["jobs"]) == 1
        assert not [c for c in console if "/cot" in (c[1] or "")], console  # (the favicon's 404 is not the tab's)
        # a session without power or velocity: a clear message in the panel (its 422 is the answer)
        page.goto(f"http://127.0.0.1:{server}/session/nopower?tab=cot")
        page.wait_for_function("document.querySelector('#cot-status') && document.querySelector('#cot-status').classList.contains('error')",
                               timeout=60_000)
        msg = page.text_content("#cot-status")
        assert "needs the power and the velocity" in msg and "no power" in msg
        assert page.is_disabled("#cot-map-btn")
        assert not errors, errors
        b.close()
