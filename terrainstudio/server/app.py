"""The FastAPI application factory.

``create_app(workspace)`` builds the app that ``terrainstudio serve`` runs: the session browser and
session pages of ``web/``, the JSON API of the routers in :mod:`terrainstudio.server.routes`
(included explicitly: an import error is an error), the token check, and the in-process viser
server (bound to 127.0.0.1) whose page and WebSocket are proxied behind the same token under
``/viser/<tab>/``. Its typed state (:class:`~terrainstudio.server.state.ServerState`) is built in
full here and reaches every route through ``Depends``; typed errors map to HTTP statuses in one
table (:mod:`terrainstudio.server.errors`).

Example:
    >>> from terrainstudio.server import create_app
    >>> from terrainstudio.workspace import Workspace
    >>> app = create_app(Workspace("sample_data"), start_viser=False)   # doctest: +SKIP
"""

from __future__ import annotations

import contextlib
import logging
import math
import traceback
from pathlib import Path

from fastapi import FastAPI, Request
from fastapi.exceptions import RequestValidationError
from fastapi.responses import FileResponse, JSONResponse
from fastapi.staticfiles import StaticFiles

from terrainstudio.workspace import SessionLoadFailed, Workspace

from .errors import STATUS, status_for
from .state import ServerState
from .web_assets import find_web_dir

__all__ = ["create_app", "WEB_DIR"]

log = logging.getLogger("terrainstudio.server")

WEB_DIR = find_web_dir()  # package data in a wheel install, else the checkout's web/


def create_app(
    workspace,
    token: str | None = None,
    db_path: Path | None = None,
    viser_port: int = 0,
    start_viser: bool = True,
    security=None,
) -> FastAPI:
    """Build the TerrainStudio web app.

    Args:
        workspace: a :class:`~terrainstudio.workspace.Workspace`, or a data folder (a workspace on it
            is made, with ``db_path`` as its label database, and closed with the app).
        token: when given, every request and WebSocket must carry it (see
            :mod:`terrainstudio.server.auth`). ``terrainstudio serve`` always sets one when bound
            to anything but loopback.
        db_path: label database when ``workspace`` is a folder (default ``<data_dir>/labels.sqlite``).
        viser_port: port of the in-process viser server on 127.0.0.1 (0 = any free port; the
            bound port is read back with ``server.get_port()``).
        start_viser: False for API-only apps (tests); the 3D view routes then answer 503.
        security: a :class:`~terrainstudio.server.security.SecurityConfig` (Host allow-list, body
            limit; default: the loopback names and 16 MiB). Always on: Host, Origin / Referer,
            content-type and body-size checks (:mod:`terrainstudio.server.security`).
    """
    owned = not isinstance(workspace, Workspace)
    if owned:
        data_dir = Path(workspace)
        if not data_dir.is_dir():
            raise ValueError(f"data_dir: expected an existing folder, found {str(data_dir)!r}")
        workspace = Workspace(data_dir, db=db_path)
    viz = None
    if start_viser:
        from .viewer import ViewerManager

        def _label_classes():
            return workspace.label_store.classes()

        viz = ViewerManager(workspace.sessions, viser_port=viser_port, jobs=workspace.jobs, label_classes=_label_classes)
        workspace.on_session_changed(viz.refresh_session)
    state = ServerState(workspace=workspace, token=token or None, viz=viz)

    @contextlib.asynccontextmanager
    async def lifespan(_app):
        yield
        if owned:
            workspace.close()
        elif workspace._rerun_viewer is not None:
            workspace.rerun_viewer.stop()
        if state.viz is not None:
            state.viz.stop()

    app = FastAPI(
        lifespan=lifespan,
        title="TerrainStudio",
        version=_version(),
        description="HTTP / WebSocket API of TerrainStudio (see docs/HTTP_API.md).",
        docs_url=None,  # /docs is the app's own offline page (web/apidocs.html), not Swagger UI from a CDN
        redoc_url=None,
    )
    app.state.ts = state

    for cls, status in STATUS:
        app.add_exception_handler(cls, _typed_handler(status))

    @app.exception_handler(RequestValidationError)
    async def _validation(_: Request, exc: RequestValidationError):
        errs = [{k: _jsonable(v) for k, v in e.items() if k != "ctx"} for e in list(exc.errors())[:50]]
        return JSONResponse({"detail": "request validation failed", "errors": errs}, status_code=422)

    @app.exception_handler(Exception)
    async def _internal(_: Request, exc: Exception):
        log.error("unhandled error: %s", traceback.format_exc())
        return JSONResponse({"detail": f"internal error: {type(exc).__name__}: {exc}"}, status_code=500)

    from .routes import ROUTERS

    for router in ROUTERS:
        app.include_router(router)

    @app.get("/", include_in_schema=False)
    def index_page():
        return FileResponse(WEB_DIR / "index.html")

    @app.get("/favicon.ico", include_in_schema=False)
    def favicon():  # pages link /web/favicon.svg; this answers a browser's own probe (no console 404)
        return FileResponse(WEB_DIR / "favicon.svg", media_type="image/svg+xml")

    @app.get("/docs", include_in_schema=False)
    def api_docs_page():
        return FileResponse(WEB_DIR / "apidocs.html")  # reads /openapi.json; no outside request

    @app.get("/session/{session_id}", include_in_schema=False)
    def session_page(session_id: str):
        # one page; app.js shows the session view, or (an unknown / bad id: same status) a page that
        # says so and links the session browser, never raw JSON
        try:
            state.sessions.path(session_id)
        except Exception as exc:  # noqa: BLE001 - the typed errors of the id check; others go on
            if status_for(exc) is None:
                raise
            return FileResponse(WEB_DIR / "index.html", status_code=status_for(exc))
        return FileResponse(WEB_DIR / "index.html")

    app.mount("/web", StaticFiles(directory=WEB_DIR), name="web")

    if state.token:
        from .auth import TokenAuthMiddleware

        app.add_middleware(TokenAuthMiddleware, token=state.token)
    from .security import SecurityConfig, SecurityMiddleware

    app.add_middleware(SecurityMiddleware, config=security or SecurityConfig(), fastapi_app=app)  # outermost
    return app


def _jsonable(v, depth: int = 0):
    """``v`` as strict JSON for an error answer: NaN / Infinity (valid in the request's JSON
    literals, not in strict JSON) and odd objects as strings, containers cut at 4 levels / 20 items,
    long strings at 200 characters."""
    if v is None or isinstance(v, bool):
        return v
    if isinstance(v, int):
        return v if -(2**63) <= v < 2**64 else str(v)[:40]
    if isinstance(v, float):
        return v if math.isfinite(v) else str(v)
    if isinstance(v, str):
        return v[:200]
    if depth >= 4:
        return "..."
    if isinstance(v, dict):
        return {str(k)[:100]: _jsonable(x, depth + 1) for k, x in list(v.items())[:20]}
    if isinstance(v, (list, tuple)):
        return [_jsonable(x, depth + 1) for x in list(v)[:20]]
    return str(v)[:200]


def _typed_handler(status: int):
    async def handler(_: Request, exc: Exception):
        body = {"detail": str(exc)}
        if isinstance(exc, SessionLoadFailed):
            body["problems"] = exc.problems
        return JSONResponse(body, status_code=status)

    return handler


def _version() -> str:
    from terrainstudio import __version__

    return __version__
