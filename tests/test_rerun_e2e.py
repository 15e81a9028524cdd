"""The rerun action on the session page, in a real headless Chromium."""

from __future__ import annotations

import pytest
from _support import CHROMIUM_ARGS, serve

pytestmark = pytest.mark.e2e

pytest.importorskip("playwright")
pytest.importorskip("rerun")


@pytest.fixture(scope="module")
def server(tmp_path_factory):
    from terrainstudio.server.app import create_app
    from terrainstudio.testing.rerun_testdata import write_rerun_test_session

    d = tmp_path_factory.mktemp("rerun_e2e")
    write_rerun_test_session(d, "run_e2e", n_frames=40, keyframe_every=10, image_every=5)
    # the session page needs its 3D view to finish loading
    with serve(create_app(d, viser_port=0)) as base:
        yield base, d


def test_write_and_open_viewer_from_the_session_page(server, chromium_path):
    from playwright.sync_api import sync_playwright

    base, data_dir = server
    with sync_playwright() as p:
        browser = p.chromium.launch(
            executable_path=chromium_path, headless=True,
            args=CHROMIUM_ARGS,
        )
        try:
            page = browser.new_page()
            page.add_init_script("window.__opened = []; window.open = (u) => { window.__opened.push(String(u)); return null; };")
            page.goto(f"{base}/session/run_e2e?tab=rerun")  # the side panel's rerun tab
            page.wait_for_selector("#actions #rerun-write", timeout=90_000)
            page.fill("#rerun-frames", "5:30")
            page.click("#rerun-write")
            page.wait_for_selector("#rerun-download:not([hidden])", timeout=90_000)
            assert "run_e2e_5-30.rrd" in page.text_content("#rerun-download")
            assert (data_dir / "run_e2e" / "derived" / "rerun" / "run_e2e_5-30.rrd").is_file()
            # dispatch_event: no scroll / stability waits while the 3-D view keeps the CPU busy
            page.dispatch_event("#rerun-open", "click")
            # window.open is recorded instead of loading the viewer's WASM under software rendering
            page.wait_for_function("window.__opened.length > 0", timeout=90_000)
            url = page.evaluate("window.__opened[0]")
            assert url.startswith(f"{base}/rerun-viewer/?url=")  # through the app (CSP: no outside request)
            import httpx

            assert httpx.get(url, timeout=30).status_code == 200  # the rerun web viewer answers
            page.wait_for_selector("#rerun-viewer-link:not([hidden])", timeout=90_000)
            page.dispatch_event("#rerun-stop", "click")
            page.wait_for_selector("#rerun-stop[hidden]", state="attached", timeout=90_000)
            assert httpx.get(f"{base}/api/rerun/viewer", timeout=10).json() == {"running": False}
        finally:
            browser.close()
            import httpx

            httpx.delete(f"{base}/api/rerun/viewer", timeout=10)
