"""The FastAPI application factory.

``create_app`` builds the app that ``terrainstudio serve`` runs: the session browser and session
pages of ``web/``, the JSON API of every router module in :mod:`terrainstudio.server.routes`
(included dynamically: a router module that is missing or fails to import is reported in
``GET /api/health`` and never breaks the app), the token check, and the in-process viser server
(bound to 127.0.0.1) whose page and WebSocket are proxied behind the same token under
``/viser/<tab>/``.

Example:
    >>> from terrainstudio.server import create_app
    >>> app = create_app("sample_data", start_viser=False)   # doctest: +SKIP
"""

from __future__ import annotations

import contextlib
import importlib
import logging
import pkgutil
import traceback
from pathlib import Path

from fastapi import FastAPI, Request
from fastapi.exceptions import RequestValidationError
from fastapi.responses import FileResponse, JSONResponse
from fastapi.staticfiles import StaticFiles

from .state import AppState, InvalidSessionId, SessionCache, SessionLoadFailed, SessionNotFound

__all__ = ["create_app", "WEB_DIR"]

log = logging.getLogger("terrainstudio.server")

WEB_DIR = Path(__file__).resolve().parents[2] / "web"


def _include_routers(app: FastAPI, state: AppState) -> None:
    from . import routes as routes_pkg

    for info in sorted(pkgutil.iter_modules(routes_pkg.__path__), key=lambda m: m.name):
        if info.name.startswith("_"):
            continue
        modname = f"{routes_pkg.__name__}.{info.name}"
        try:
            mod = importlib.import_module(modname)
            router = getattr(mod, "router")
            app.include_router(router)
            state.routers.append(info.name)
        except Exception as exc:  # a broken router of another area must not break the app
            state.router_errors[info.name] = f"{type(exc).__name__}: {exc}"
            log.error("router %s failed to load:\n%s", modname, traceback.format_exc())


def create_app(
    data_dir,
    token: str | None = None,
    db_path: Path | None = None,
    viser_port: int = 0,
    start_viser: bool = True,
) -> FastAPI:
    """Build the TerrainStudio web app.

    Args:
        data_dir: folder of session folders (searched recursively).
        token: when given, every request and WebSocket must carry it (see
            :mod:`terrainstudio.server.auth`). ``terrainstudio serve`` always sets one when bound
            to anything but loopback.
        db_path: label database (default ``<data_dir>/labels.sqlite``).
        viser_port: port of the in-process viser server on 127.0.0.1 (0 = any free port; the
            bound port is read back with ``server.get_port()``).
        start_viser: False for API-only apps (tests); the 3D view routes then answer 503.
    """
    data_dir = Path(data_dir)
    if not data_dir.is_dir():
        raise ValueError(f"data_dir: expected an existing folder, found {str(data_dir)!r}")
    state = AppState(
        data_dir=data_dir.resolve(),
        sessions=SessionCache(data_dir),
        token=token or None,
        db_path=Path(db_path) if db_path else data_dir.resolve() / "labels.sqlite",
    )
    from terrainstudio.infer.jobs import JobManager

    state.jobs = JobManager(state.sessions)
    if start_viser:
        from .viewer import ViewerManager

        def _label_classes():
            store = state.label_store
            return store.classes() if store is not None else []

        state.viz = ViewerManager(state.sessions, viser_port=viser_port, jobs=state.jobs, label_classes=_label_classes)

    @contextlib.asynccontextmanager
    async def lifespan(_app):
        yield
        state.jobs.shutdown()
        if state.viz is not None:
            state.viz.stop()

    app = FastAPI(
        lifespan=lifespan,
        title="TerrainStudio",
        version=_version(),
        description="HTTP / WebSocket API of TerrainStudio (see docs/HTTP_API.md).",
    )
    app.state.ts = state

    @app.exception_handler(InvalidSessionId)
    async def _bad_id(_: Request, exc: InvalidSessionId):
        return JSONResponse({"detail": str(exc)}, status_code=400)

    @app.exception_handler(SessionNotFound)
    async def _not_found(_: Request, exc: SessionNotFound):
        return JSONResponse({"detail": str(exc)}, status_code=404)

    @app.exception_handler(SessionLoadFailed)
    async def _load_failed(_: Request, exc: SessionLoadFailed):
        return JSONResponse({"detail": str(exc), "problems": exc.problems}, status_code=422)

    @app.exception_handler(RequestValidationError)
    async def _validation(_: Request, exc: RequestValidationError):
        errs = [
            {k: (v if isinstance(v, (str, int, float, bool, list, type(None))) else str(v)) for k, v in e.items() if k != "ctx"}
            for e in exc.errors()
        ]
        return JSONResponse({"detail": "request validation failed", "errors": errs}, status_code=422)

    @app.exception_handler(Exception)
    async def _internal(_: Request, exc: Exception):
        log.error("unhandled error: %s", traceback.format_exc())
        return JSONResponse({"detail": f"internal error: {type(exc).__name__}: {exc}"}, status_code=500)

    _include_routers(app, state)

    @app.get("/", include_in_schema=False)
    def index_page():
        return FileResponse(WEB_DIR / "index.html")

    @app.get("/session/{session_id}", include_in_schema=False)
    def session_page(session_id: str):
        state.sessions.path(session_id)  # 400 / 404 for bad ids before the page loads
        return FileResponse(WEB_DIR / "session.html")

    app.mount("/web", StaticFiles(directory=WEB_DIR), name="web")

    if state.token:
        from .auth import TokenAuthMiddleware

        app.add_middleware(TokenAuthMiddleware, token=state.token)
    return app


def _version() -> str:
    from terrainstudio import __version__

    return __version__
