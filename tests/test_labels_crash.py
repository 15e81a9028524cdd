"""Durability and concurrency against a real server process: SIGKILL right after an acknowledged
edit (after restart the edit is there), and two writers racing with the same base version."""

from __future__ import annotations

import os
import signal
import subprocess
import sys
import threading
import time

import httpx
import pytest

from _support import free_port as _free_port
from terrainstudio.testing.striped import make_striped_session

SERVER = """
import sys, uvicorn
from terrainstudio.server.app import create_app
app = create_app(sys.argv[1], db_path=sys.argv[2], start_viser=False)
uvicorn.run(app, host="127.0.0.1", port=int(sys.argv[3]), log_level="warning")
"""


class Server:
    def __init__(self, data_dir, db):
        self.data_dir, self.db = data_dir, db
        self.proc = None
        self.port = None

    def start(self):
        self.port = _free_port()
        self.proc = subprocess.Popen([sys.executable, "-c", SERVER, str(self.data_dir), str(self.db), str(self.port)],
                                     stdout=subprocess.DEVNULL, stderr=subprocess.PIPE)
        deadline = time.time() + 60
        while time.time() < deadline:
            if self.proc.poll() is not None:
                raise RuntimeError(f"server exited: {self.proc.stderr.read().decode()[-2000:]}")
            try:
                if httpx.get(self.url("/api/sessions/run/labels"), timeout=1).status_code == 200:
                    return self
            except httpx.HTTPError:
                pass
            time.sleep(0.2)
        raise RuntimeError("server did not start in 60 s")

    def url(self, path):
        return f"http://127.0.0.1:{self.port}{path}"

    def kill(self):
        os.kill(self.proc.pid, signal.SIGKILL)
        self.proc.wait(10)
        assert self.proc.returncode == -signal.SIGKILL


@pytest.fixture(scope="module")
def data_dir(tmp_path_factory):
    d = tmp_path_factory.mktemp("crash")
    make_striped_session(d, "run", n_frames=120, image_every=60)
    return d


@pytest.mark.slow
def test_sigkill_right_after_acknowledged_edit(data_dir, tmp_path):
    db = tmp_path / "labels.sqlite"
    srv = Server(data_dir, db).start()
    try:
        v = 0
        acked = []
        for i, (frame, cls) in enumerate([(0, 1), (20, 3), (40, 2), (60, 5), (80, 4)]):
            r = httpx.post(srv.url("/api/sessions/run/labels/edits"),
                           json={"op": "insert", "base_version": v, "frame": frame, "class_id": cls, "client_id": "t"})
            assert r.status_code == 200
            v = r.json()["version"]
            acked.append((frame, cls))
        r = httpx.post(srv.url("/api/sessions/run/labels/undo"), json={"base_version": v})
        assert r.status_code == 200
        v = r.json()["version"]
        acked.pop()
        r = httpx.post(srv.url("/api/sessions/run/labels/edits"),
                       json={"op": "move", "base_version": v, "frame": 60, "to_frame": 61})
        assert r.status_code == 200
        srv.kill()  # immediately after the acknowledgement: no clean shutdown, no checkpoint
    finally:
        if srv.proc.poll() is None:
            srv.proc.kill()
    acked[-1] = (61, 5)
    srv2 = Server(data_dir, db).start()
    try:
        lab = httpx.get(srv2.url("/api/sessions/run/labels")).json()
        assert [(t["frame"], t["class_id"]) for t in lab["transitions"]] == acked
        assert lab["version"] == v + 1 and lab["can_redo"] is False
        # the history survived too: undo after restart reverts the move
        r = httpx.post(srv2.url("/api/sessions/run/labels/undo"), json={"base_version": lab["version"]})
        assert [t["frame"] for t in r.json()["transitions"]] == [0, 20, 40, 60]
    finally:
        srv2.proc.kill()
        srv2.proc.wait(10)


@pytest.mark.slow
def test_two_writers_same_version(data_dir, tmp_path):
    srv = Server(data_dir, tmp_path / "labels.sqlite").start()
    try:
        results = []
        barrier = threading.Barrier(2)

        def writer(name, frame, cls):
            with httpx.Client() as c:
                barrier.wait()
                r = c.post(srv.url("/api/sessions/run/labels/edits"),
                           json={"op": "insert", "base_version": 0, "frame": frame, "class_id": cls, "client_id": name})
                results.append((name, r.status_code, r.json()))

        th = [threading.Thread(target=writer, args=a) for a in (("a", 10, 1), ("b", 30, 2))]
        for t in th:
            t.start()
        for t in th:
            t.join(30)
        codes = sorted(r[1] for r in results)
        assert codes == [200, 409], results
        loser = next(r for r in results if r[1] == 409)
        winner = next(r for r in results if r[1] == 200)
        assert "version 0" in loser[2]["detail"] and loser[2]["current_version"] == 1
        # the loser's response carries the winner's labels: never a silent overwrite
        assert loser[2]["labels"]["transitions"] == winner[2]["transitions"]
        final = httpx.get(srv.url("/api/sessions/run/labels")).json()
        assert len(final["transitions"]) == 1 and final["version"] == 1
        hist = httpx.get(srv.url("/api/sessions/run/labels/history")).json()
        assert [h["client_id"] for h in hist] == [winner[0]]
    finally:
        srv.proc.kill()
        srv.proc.wait(10)
