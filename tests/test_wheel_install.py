"""A non-editable install serves the web app: build the wheel from a copy of the checkout, install
it (no dependencies: they are this venv's) into a private folder put ahead on ``PYTHONPATH``, and,
from a working directory outside the checkout, GET the pages and every front-end file; the bytes
are the checkout's ``web/``."""

from __future__ import annotations

import json
import os
import shutil
import subprocess
import sys
from pathlib import Path

import pytest

pytestmark = pytest.mark.slow

REPO = Path(__file__).resolve().parents[1]
WEB = REPO / "web"

# Runs in the child: the installed package, an app on a one-session data folder, the answers.
CHILD = r"""
import json, sys
from pathlib import Path

import terrainstudio
from fastapi.testclient import TestClient

from terrainstudio.server.app import create_app
from terrainstudio.testing.synthetic import make_synthetic_session

data = Path(sys.argv[1])
make_synthetic_session(data, "run", n_frames=6, n_keyframes=1, grid_shape=(16, 16), n_images=1,
                       image_size=(16, 12), lidar_points=8)
out = {"package": terrainstudio.__file__, "files": {}}
with TestClient(create_app(data, start_viser=False)) as c:
    for path in ["/", "/session/run"] + ["/web/" + n for n in sys.argv[2:]]:
        r = c.get(path)
        out["files"][path] = [r.status_code, r.content.hex()]
    out["sessions"] = [s["id"] for s in c.get("/api/sessions").json()["sessions"]]
print(json.dumps(out))
"""


def _copy_checkout(dst: Path) -> None:
    """The files a build reads (the build writes build/ and *.egg-info next to them: not in the checkout)."""
    skip = shutil.ignore_patterns("__pycache__", "*.pyc", "*.egg-info")
    for name in ("terrainstudio", "web"):
        shutil.copytree(REPO / name, dst / name, ignore=skip)
    for name in ("pyproject.toml", "setup.py", "README.md"):
        shutil.copy2(REPO / name, dst / name)


def test_wheel_install_serves_the_web_app(tmp_path):
    src, dist, site, data = (tmp_path / n for n in ("src", "dist", "site", "data"))
    src.mkdir()
    data.mkdir()
    _copy_checkout(src)
    pip = [sys.executable, "-m", "pip", "--disable-pip-version-check", "-q"]
    subprocess.run(pip + ["wheel", "--no-deps", "--no-build-isolation", "-w", str(dist), str(src)], check=True, timeout=300)
    wheel = next(dist.glob("terrainstudio-*.whl"))
    subprocess.run(pip + ["install", "--no-deps", "--no-compile", "--target", str(site), str(wheel)], check=True, timeout=300)
    assert (site / "terrainstudio" / "_web" / "index.html").is_file()
    assert not (site / "web").exists()

    names = sorted(p.name for p in WEB.iterdir() if p.is_file())
    assert {"index.html", "lib.js", "app.js", "style.css"} <= set(names)
    env = {**os.environ, "PYTHONPATH": str(site)}  # ahead of the editable install's finder
    r = subprocess.run([sys.executable, "-c", CHILD, str(data), *names], cwd=tmp_path, env=env,
                       capture_output=True, text=True, timeout=300)
    assert r.returncode == 0, r.stderr[-3000:]
    out = json.loads(r.stdout.strip().splitlines()[-1])

    assert Path(out["package"]).resolve().is_relative_to(site.resolve()), out["package"]
    assert out["sessions"] == ["run"]
    want = {"/": WEB / "index.html", "/session/run": WEB / "index.html", **{"/web/" + n: WEB / n for n in names}}
    for path, f in want.items():
        status, body = out["files"][path]
        assert status == 200, path
        assert bytes.fromhex(body) == f.read_bytes(), f"{path} differs from {f}"
