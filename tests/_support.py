"""Helpers shared by the tests that start real servers and browsers."""

from __future__ import annotations

import socket
import threading
import time
from contextlib import contextmanager

# Debian chromium, headless, as root, on a machine with no outside network.
CHROMIUM_ARGS = ["--no-sandbox", "--disable-gpu", "--disable-background-networking", "--disable-component-update",
                 "--disable-sync", "--no-first-run"]


def free_port() -> int:
    """A TCP port on 127.0.0.1 that nothing listens on right now."""
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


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
