"""Small climbing-wall sessions for the holds tests (a SessionWriter session with true hold masks).

``make_wall_session`` writes a 640 x 480 RGB-D camera ``arm`` looking at a wall with round holds:
depth grows linearly with the row (1.5 m .. 3.0 m), true holds are discs of class 1 / 2 / 3.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np

from terrainstudio.sessions import SessionReader, SessionWriter
from _support import free_port  # noqa: F401  (re-exported for the holds tests)

WALL_W, WALL_H = 640, 480
#: (x, y, radius, class) of the true holds
HOLDS = [(120, 100, 18, 1), (300, 160, 22, 2), (500, 120, 16, 3), (200, 330, 25, 1), (450, 360, 20, 3), (580, 260, 14, 2)]


def wall_truth() -> np.ndarray:
    yy, xx = np.mgrid[0:WALL_H, 0:WALL_W]
    m = np.zeros((WALL_H, WALL_W), np.uint8)
    for x, y, r, c in HOLDS:
        m[(xx + 0.5 - x) ** 2 + (yy + 0.5 - y) ** 2 <= r * r] = c
    return m


def make_wall_session(root: Path, name: str = "wall", n_images: int = 2) -> Path:
    yy, xx = np.mgrid[0:WALL_H, 0:WALL_W]
    truth = wall_truth()
    depth = (1.5 + 1.5 * yy / WALL_H).astype(np.float32)
    depth = np.where(truth > 0, depth - 0.05, depth).astype(np.float32)
    depth[:8, :8] = np.nan
    base = (120 + 40 * np.sin(xx / 23.0) * np.cos(yy / 31.0)).astype(np.float64)
    rgb = np.stack([base, base * 0.9, base * 0.8], -1)
    rgb[truth > 0] = (200, 60, 40)
    rgb = np.clip(rgb, 0, 255).astype(np.uint8)
    n = 10
    with SessionWriter(root, name, robot="quadruped", overwrite=True) as w:
        w.set_frames(np.arange(n, dtype=np.int64) * 100_000_000, np.zeros((n, 6)))
        K = np.array([[525.0, 0, 319.5], [0, 525.0, 239.5], [0, 0, 1]])
        T = np.eye(4)
        T[:3, :3] = [[0, 0, 1], [-1, 0, 0], [0, -1, 0]]
        w.add_camera("arm", K, WALL_W, WALL_H, T)
        for m in range(n_images):
            w.add_image("arm", m * 4, rgb, depth=depth, tilt=0.2 + 0.3 * m, truth_holds=truth)
        path = w.close()
    return Path(path)


def test_wall_session_reads_back(tmp_path):
    r = SessionReader(make_wall_session(tmp_path))
    assert r.cameras == ["arm"]
    assert np.array_equal(r.truth_holds("arm", 1), wall_truth())
    assert np.allclose(r.camera_tilt("arm"), [0.2, 0.5])
    d = r.depth("arm", 0)
    assert d.shape == (480, 640) and np.isnan(d[0, 0]) and abs(d[470, 630] - 2.96875) < 1e-3


# ----------------------------------------------------------------------------- a real server process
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
