"""Helpers shared by the tests that start real servers and browsers."""

from __future__ import annotations

import socket
import threading
import time
from contextlib import contextmanager
from pathlib import Path

# Debian chromium, headless, as root, on a machine with no outside network.
CHROMIUM_ARGS = ["--no-sandbox", "--disable-gpu", "--disable-background-networking", "--disable-component-update",
                 "--disable-sync", "--no-first-run"]


def wait_until(fn, what: str = "condition", timeout: float = 120.0, every: float = 0.2):
    """``fn()``'s first truthy value, polled every ``every`` s (server state, never a fixed sleep);
    fails after ``timeout`` s naming ``what`` and the last value seen."""
    t0, last = time.monotonic(), None
    while time.monotonic() - t0 < timeout:
        last = fn()
        if last:
            return last
        time.sleep(every)
    raise AssertionError(f"timed out after {timeout:.0f} s waiting for {what} (last: {str(last)[:400]})")


def free_port() -> int:
    """A TCP port on 127.0.0.1 that nothing listens on right now."""
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def open_session_page(browser, base: str, sid: str, viewport=(1200, 800), timeout_ms: int = 120000, frames: str = "> 0"):
    """A new page of ``browser`` on ``{base}/session/{sid}``, waited until the session is loaded
    (``window.TS.nFrames {frames}``); returns ``(page, errors)``, the page's uncaught errors
    collected into the list as they happen."""
    errors: list = []
    page = browser.new_page(viewport={"width": viewport[0], "height": viewport[1]})
    page.set_default_timeout(timeout_ms)
    page.on("pageerror", lambda e: errors.append(str(e)))
    page.goto(f"{base}/session/{sid}")
    page.wait_for_function(f"window.TS && window.TS.nFrames {frames}", polling=100)
    return page, errors


@contextmanager
def serve(app, timeout_s: float = 60.0, **config):
    """Run ``app`` under uvicorn in a daemon thread on a free 127.0.0.1 port; yields its base URL.
    ``config`` goes on to ``uvicorn.Config`` (e.g. ``ws="websockets-sansio"``)."""
    import uvicorn

    port = free_port()
    srv = uvicorn.Server(uvicorn.Config(app, host="127.0.0.1", port=port, log_level="warning", **config))
    th = threading.Thread(target=srv.run, daemon=True)
    th.start()
    t0 = time.monotonic()
    while not srv.started:
        if not th.is_alive() or time.monotonic() - t0 > timeout_s:
            raise RuntimeError(f"uvicorn did not start on port {port} within {timeout_s} s")
        time.sleep(0.05)
    try:
        yield f"http://127.0.0.1:{port}"
    finally:
        srv.should_exit = True
        th.join(10)


# ---------------------------------------------------------------------- a real server process
SERVER_SCRIPT = (
    "import sys, uvicorn\n"
    "from terrainstudio.server import create_app\n"
    "uvicorn.run(create_app(sys.argv[1], start_viser=False), host='127.0.0.1', port=int(sys.argv[2]), log_level='warning')\n"
)


def start_server(data_dir: Path, port: int, timeout: float = 60.0):
    """Start ``create_app(data_dir)`` under uvicorn in a child process; wait for /api/health."""
    import subprocess
    import sys
    import time

    import httpx

    proc = subprocess.Popen([sys.executable, "-c", SERVER_SCRIPT, str(data_dir), str(port)],
                            stdout=subprocess.DEVNULL, stderr=subprocess.PIPE)
    t0 = time.monotonic()
    while time.monotonic() - t0 < timeout:
        if proc.poll() is not None:
            raise RuntimeError(f"server exited: {proc.stderr.read().decode()[-2000:]}")
        try:
            if httpx.get(f"http://127.0.0.1:{port}/api/health", timeout=1.0).status_code == 200:
                return proc
        except httpx.HTTPError:
            pass
        time.sleep(0.2)
    proc.kill()
    raise RuntimeError("server did not start")


def kill_hard(proc) -> None:
    """SIGKILL the server process (no shutdown handlers, no flushing) and reap it."""
    import signal

    proc.send_signal(signal.SIGKILL)
    proc.wait(timeout=10)


class LiveEventGate:
    """Forward the tab event WebSockets (``/api/tabs/{tab}/events``) of a Playwright browser context
    and hold back the pushed events of chosen types for chosen tabs: a tab made to miss another
    tab's live change (to test what a stale tab does). Install it before the pages open."""

    def __init__(self, context):
        import re

        self.held: dict[str, set] = {}  # tab id -> event types not delivered
        self.dropped: list[dict] = []
        self.delivered: list[tuple[str, dict]] = []  # (tab id, event) of the types watched
        self._re = re.compile(r"/api/tabs/([^/?]+)/events")
        context.route_web_socket(re.compile(r".*/api/tabs/[^/?]+/events.*"), self._route)

    def hold(self, tab_id: str, *types: str) -> None:
        self.held.setdefault(tab_id, set()).update(types)

    def _route(self, ws) -> None:
        import json

        m = self._re.search(ws.url)
        tab = m.group(1) if m else ""
        server = ws.connect_to_server()

        def down(msg):
            try:
                ev = json.loads(msg) if isinstance(msg, str) else None
            except ValueError:
                ev = None
            kind = ev.get("type") if isinstance(ev, dict) else None
            if kind is not None and kind in self.held.get(tab, ()):
                self.dropped.append(ev)
                return
            if kind in ("labels_changed", "holds_changed"):
                self.delivered.append((tab, ev))
            ws.send(msg)

        server.on_message(down)
