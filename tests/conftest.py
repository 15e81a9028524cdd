"""Shared test configuration and fixtures.

Sessions that several test files read are built once per test run here (session scope, from
:mod:`terrainstudio.testing`); a test that writes into a session (``derived/`` results, labels)
takes a private copy with ``copy_session``, so the shared one stays as built.
"""

from __future__ import annotations

import os
import shutil
from pathlib import Path

import pytest

REPO = Path(__file__).resolve().parents[1]
SHARED_REALDATA = REPO.parent / "shared" / "realdata"
CHROMIUM = "/usr/bin/chromium"


@pytest.fixture(scope="session")
def repo_root() -> Path:
    return REPO


@pytest.fixture(scope="session")
def realdata() -> Path:
    """``../shared/realdata``; tests using it are skipped when it is absent."""
    if not SHARED_REALDATA.is_dir():
        pytest.skip("../shared/realdata is absent")
    return SHARED_REALDATA


@pytest.fixture(scope="session")
def chromium_path() -> str:
    if not os.path.exists(CHROMIUM):
        pytest.skip("Debian chromium is not installed")
    return CHROMIUM


@pytest.fixture(scope="module")
def browser(request, chromium_path):
    """A headless Debian Chromium (Playwright), one per test module; a module sets ``BROWSER_ARGS``
    for its launch arguments (default: ``_support.CHROMIUM_ARGS`` with software WebGL)."""
    from playwright.sync_api import sync_playwright

    from _support import CHROMIUM_ARGS

    args = getattr(request.module, "BROWSER_ARGS", CHROMIUM_ARGS + ["--use-gl=swiftshader", "--enable-unsafe-swiftshader"])
    with sync_playwright() as p:
        b = p.chromium.launch(executable_path=chromium_path, headless=True, args=args)
        yield b
        b.close()


# ---------------------------------------------------------------------- sessions
@pytest.fixture(scope="session")
def copy_session(tmp_path_factory):
    """``copy_session(src, name=None) -> Path``: a private copy of a session folder in a fresh
    temporary data folder (``name`` renames the folder; the manifest keeps its name)."""

    def copy(src: Path, name: str | None = None) -> Path:
        dst = tmp_path_factory.mktemp("copy") / (name or Path(src).name)
        shutil.copytree(src, dst)
        return dst

    return copy


@pytest.fixture(scope="session")
def small_session(tmp_path_factory) -> Path:
    """A 30-frame synthetic session ``run`` (2 keyframes of 64 x 64 cells, 2 images of 32 x 24 px,
    64 lidar points a scan), alone in its data folder. Read-only: copy it to write into it."""
    from terrainstudio.testing.synthetic import make_synthetic_session

    return make_synthetic_session(tmp_path_factory.mktemp("small"), "run", n_frames=30, n_keyframes=2,
                                  grid_shape=(64, 64), n_images=2, image_size=(32, 24), lidar_points=64)


# ---------------------------------------------------------------------- servers and backends
@pytest.fixture(scope="module")
def viser_server():
    """An in-process viser server on 127.0.0.1 (any free port), one per test module."""
    import viser

    srv = viser.ViserServer(host="127.0.0.1", port=0, verbose=False)
    yield srv
    srv.stop()


@pytest.fixture(params=["kernels", "torch"])
def physics_backend(request, monkeypatch):
    """Runs a test on both physics implementations: the compiled CPU kernels and the torch code
    (a physics test module applies it to every test with ``pytestmark = pytest.mark.usefixtures``)."""
    monkeypatch.setenv("TERRAINSTUDIO_KERNELS", "auto" if request.param == "kernels" else "torch")
    return request.param
