"""A local rerun web viewer for the web app (no FastAPI here); recordings are written by the
workspace's job service (job kind ``rerun``).

* :class:`RerunViewer` runs the ``rerun`` CLI as a subprocess serving one recording to a browser:
  ``rerun FILE --serve-web --bind 127.0.0.1 --web-viewer-port W --port G`` — both the web page
  and the gRPC proxy listen on loopback only (the SDK's ``serve_web_viewer`` / ``serve_grpc``
  would bind 0.0.0.0). One viewer at a time; starting another stops the first.

Example:
    >>> viewer = RerunViewer()                                   # doctest: +SKIP
    >>> info = viewer.start("run.rrd"); info["url"]              # doctest: +SKIP
    'http://127.0.0.1:41234/?url=rerun%2Bhttp%3A%2F%2F127.0.0.1%3A41235%2Fproxy'
    >>> viewer.stop()                                            # doctest: +SKIP
"""

from __future__ import annotations

import atexit
import os
import shutil
import signal
import socket
import subprocess
import sys
import threading
import time
import urllib.parse
import weakref
from pathlib import Path

__all__ = ["RerunViewer", "rerun_executable", "recording_name"]

LOOPBACK = "127.0.0.1"


def rerun_executable() -> str:
    """The rerun viewer binary: the one bundled in ``rerun_cli`` (so that the process we start is
    the server itself, not the Python wrapper script that would spawn it), else ``rerun`` next to
    the interpreter or on PATH."""
    try:
        import rerun_cli

        binary = Path(rerun_cli.__file__).with_name("rerun")
        if binary.is_file() and os.access(binary, os.X_OK):
            return str(binary)
    except ImportError:
        pass
    cand = Path(sys.executable).with_name("rerun")
    if cand.is_file() and os.access(cand, os.X_OK):
        return str(cand)
    found = shutil.which("rerun")
    if found is None:
        raise FileNotFoundError("rerun: expected the rerun CLI (from rerun-sdk) next to the Python interpreter or on PATH, found none")
    return found


def recording_name(session_name: str, frames: tuple[int, int], with_derived: bool) -> str:
    """``<session>_<a>-<b>[_derived].rrd``."""
    safe = "".join(ch if ch.isalnum() or ch in "_-." else "_" for ch in session_name)
    return f"{safe}_{frames[0]}-{frames[1]}{'_derived' if with_derived else ''}.rrd"


def _free_port() -> int:
    with socket.socket(socket.AF_INET, socket.SOCK_STREAM) as s:
        s.bind((LOOPBACK, 0))
        return int(s.getsockname()[1])


def _port_open(port: int) -> bool:
    with socket.socket(socket.AF_INET, socket.SOCK_STREAM) as s:
        s.settimeout(0.2)
        return s.connect_ex((LOOPBACK, port)) == 0


_LIVE: "weakref.WeakSet[RerunViewer]" = weakref.WeakSet()


@atexit.register
def _stop_all() -> None:  # pragma: no cover - interpreter shutdown
    for v in list(_LIVE):
        v.stop()


class RerunViewer:
    """A local rerun web viewer serving one ``.rrd`` (a subprocess of the ``rerun`` CLI)."""

    def __init__(self, startup_timeout: float = 20.0) -> None:
        self.startup_timeout = float(startup_timeout)
        self._proc: subprocess.Popen | None = None
        self._info: dict | None = None
        self._lock = threading.Lock()
        _LIVE.add(self)

    def start(self, rrd: str | Path, session_id: str | None = None) -> dict:
        """Serve ``rrd``; returns :meth:`status`. Stops a viewer already running."""
        rrd = Path(rrd)
        if not rrd.is_file() or rrd.suffix != ".rrd":
            raise ValueError(f"rrd: expected an existing .rrd file, found {str(rrd)!r}")
        self.stop()
        with self._lock:
            web, grpc = _free_port(), _free_port()
            while grpc == web:
                grpc = _free_port()
            cmd = [
                rerun_executable(), str(rrd), "--serve-web", "--bind", LOOPBACK,
                "--web-viewer-port", str(web), "--port", str(grpc), "--hide-welcome-screen",
            ]
            env = dict(os.environ, RERUN_APP_ONLY="true")
            proc = subprocess.Popen(cmd, stdin=subprocess.DEVNULL, stdout=subprocess.DEVNULL, stderr=subprocess.PIPE, env=env,
                                    start_new_session=True)
            deadline = time.monotonic() + self.startup_timeout
            while time.monotonic() < deadline:
                if proc.poll() is not None:
                    err = proc.stderr.read().decode(errors="replace")[-2000:] if proc.stderr else ""
                    raise RuntimeError(f"rerun viewer exited with code {proc.returncode}: {err.strip()}")
                if _port_open(web) and _port_open(grpc):
                    break
                time.sleep(0.1)
            else:
                _signal_group(proc, signal.SIGTERM)
                raise RuntimeError(f"rerun viewer: expected ports {web} (web) and {grpc} (gRPC) on {LOOPBACK} within {self.startup_timeout:.0f} s, found them closed")
            if proc.stderr is not None:  # keep the pipe from filling up
                threading.Thread(target=_drain, args=(proc.stderr,), daemon=True).start()
            proxy = f"rerun+http://{LOOPBACK}:{grpc}/proxy"
            self._proc = proc
            self._info = {
                "file": rrd.name,
                "path": str(rrd),
                "session_id": session_id,
                "web_port": web,
                "grpc_port": grpc,
                "bind": LOOPBACK,
                "url": f"http://{LOOPBACK}:{web}/?url={urllib.parse.quote(proxy, safe='')}",
                "pid": proc.pid,
                "started_at": time.time(),
            }
        return self.status()

    def status(self) -> dict:
        with self._lock:
            running = self._proc is not None and self._proc.poll() is None
            if not running:
                return {"running": False}
            return {"running": True, **(self._info or {})}

    def stop(self) -> bool:
        """Stop the viewer (True when one was running)."""
        with self._lock:
            proc, self._proc, self._info = self._proc, None, None
        if proc is None:
            return False
        was_running = proc.poll() is None
        if was_running:
            _signal_group(proc, signal.SIGTERM)
            try:
                proc.wait(timeout=5)
            except subprocess.TimeoutExpired:
                _signal_group(proc, signal.SIGKILL)
                proc.wait(timeout=5)
        else:
            _signal_group(proc, signal.SIGTERM)  # children of a wrapper that already exited
        return was_running


def _signal_group(proc: subprocess.Popen, sig: int) -> None:
    """Signal the viewer's own process group (it was started in a new session: its pid is the
    group id), so that a wrapper's child goes too."""
    try:
        os.killpg(proc.pid, sig)
    except (ProcessLookupError, PermissionError):
        pass


def _drain(pipe) -> None:
    try:
        for _ in iter(lambda: pipe.read(65536), b""):
            pass
    except (OSError, ValueError):
        pass
