"""Rerun recordings from the web app: write a session's ``.rrd``, download it, serve it in a local
rerun web viewer bound to 127.0.0.1.

* ``POST /api/sessions/{id}/rerun`` — start writing ``<session>/derived/rerun/<name>.rrd`` in the
  background (202). Body (all optional): ``frames`` ("A:B", half-open), ``with_derived``,
  ``labels`` (default true), ``cameras`` (list), ``image_every``, ``max_meshes``, ``depth``.
* ``GET /api/sessions/{id}/rerun`` — the recording job (state, stage, done/total, summary), the
  session's recordings and the viewer's status.
* ``GET /api/sessions/{id}/rerun/file?name=...`` — download a recording (default: the latest).
* ``POST /api/sessions/{id}/rerun/viewer`` — start the viewer on a recording (body ``{"file"}``,
  default the latest); answers its ``url`` (http://127.0.0.1:PORT/?url=...).
* ``GET /api/rerun/viewer`` / ``DELETE /api/rerun/viewer`` — viewer status / stop it.
"""

from __future__ import annotations

import threading
from pathlib import Path

from fastapi import APIRouter, Body, HTTPException, Request
from fastapi.responses import FileResponse, JSONResponse

from ..deps import get_reader, get_state

__all__ = ["router"]


def _shutdown() -> None:
    from terrainstudio.viz.rerun_service import _stop_all

    _stop_all()


router = APIRouter(tags=["rerun"], on_shutdown=[_shutdown])
_LOCK = threading.Lock()


class _Rerun:
    def __init__(self) -> None:
        from terrainstudio.viz.rerun_service import RerunRecorder, RerunViewer

        self.recorder = RerunRecorder()
        self.viewer = RerunViewer()


def _services(request: Request) -> _Rerun:
    app_state = request.app.state
    with _LOCK:
        svc = getattr(app_state, "rerun", None)
        if svc is None:
            svc = _Rerun()
            app_state.rerun = svc
    return svc


def _rerun_dir(reader) -> Path:
    return Path(reader.path) / "derived" / "rerun"


def _recordings(reader) -> list[dict]:
    d = _rerun_dir(reader)
    if not d.is_dir():
        return []
    files = sorted((p for p in d.glob("*.rrd") if p.is_file()), key=lambda p: p.stat().st_mtime)
    return [{"name": p.name, "bytes": p.stat().st_size, "modified": p.stat().st_mtime} for p in files]


def _recording_path(reader, name: str | None) -> Path:
    recs = _recordings(reader)
    if not recs:
        raise HTTPException(404, "recording: expected a written recording of this session, found none (POST .../rerun first)")
    if name is None:
        return _rerun_dir(reader) / recs[-1]["name"]
    names = [r["name"] for r in recs]
    if name not in names:  # only names listed in the folder: no path from the request is opened
        raise HTTPException(404, f"name: expected one of {names}, found {name!r}")
    return _rerun_dir(reader) / name


@router.post("/api/sessions/{session_id}/rerun", status_code=202)
def write_recording(
    session_id: str,
    request: Request,
    body: dict | None = Body(None, examples=[{"frames": "0:2000", "with_derived": True}]),
):
    """Start writing a recording of the session (202 with the job; 409 while one is running)."""
    from terrainstudio.viz.rerun_log import RerunLogConfig, parse_frames
    from terrainstudio.viz.rerun_service import recording_name
    from terrainstudio.viz.rerun_sources import load_labels

    st = get_state(request)
    reader = get_reader(request, session_id)
    sid = st.sessions.canonical_id(session_id)
    body = body or {}
    if not isinstance(body, dict):
        raise HTTPException(422, f"body: expected an object, found {type(body).__name__}")
    allowed = {"frames", "with_derived", "labels", "cameras", "image_every", "max_meshes", "depth"}
    extra = sorted(set(body) - allowed)
    if extra:
        raise HTTPException(422, f"body: expected keys among {sorted(allowed)}, found {extra}")
    try:
        frames = parse_frames(body.get("frames"), int(reader.n_frames))
        cams = body.get("cameras")
        if cams is not None and (not isinstance(cams, list) or not all(isinstance(c, str) for c in cams)):
            raise ValueError(f"cameras: expected a list of camera names, found {cams!r}")
        cfg = RerunLogConfig(
            frames=frames,
            with_derived=bool(body.get("with_derived", False)),
            cameras=cams,
            image_every=int(body.get("image_every", 1)),
            max_meshes=int(body.get("max_meshes", 200)),
            depth=str(body.get("depth", "encoded")),
        )
        if cams is not None:
            unknown = [c for c in cams if c not in reader.cameras]
            if unknown:
                raise ValueError(f"cameras: expected names from {reader.cameras}, found {unknown}")
    except (TypeError, ValueError) as exc:
        raise HTTPException(422, str(exc)) from None
    labels = None
    if body.get("labels", True) and st.label_store is not None:
        labels = load_labels(st.label_store, sid, reader)
    out = _rerun_dir(reader) / recording_name(str(reader.name), frames, cfg.with_derived)
    try:
        job = _services(request).recorder.start(sid, reader, out, cfg, labels=labels)
    except RuntimeError as exc:
        raise HTTPException(409, str(exc)) from None
    return JSONResponse(job.to_json(), status_code=202)


@router.get("/api/sessions/{session_id}/rerun")
def recording_status(session_id: str, request: Request) -> dict:
    """The recording job of the session, its recordings and the viewer's status."""
    st = get_state(request)
    reader = get_reader(request, session_id)
    sid = st.sessions.canonical_id(session_id)
    svc = _services(request)
    return {"recording": svc.recorder.get(sid).to_json(), "recordings": _recordings(reader), "viewer": svc.viewer.status()}


@router.get("/api/sessions/{session_id}/rerun/file")
def download_recording(session_id: str, request: Request, name: str | None = None):
    """Download a recording (``name`` from the listing; default the latest)."""
    reader = get_reader(request, session_id)
    path = _recording_path(reader, name)
    return FileResponse(path, media_type="application/octet-stream", filename=path.name)


@router.post("/api/sessions/{session_id}/rerun/viewer")
def start_viewer(session_id: str, request: Request, body: dict | None = Body(None, examples=[{"file": "run_0-500.rrd"}])) -> dict:
    """Serve a recording in a local rerun web viewer on 127.0.0.1 (replaces a running one)."""
    st = get_state(request)
    reader = get_reader(request, session_id)
    sid = st.sessions.canonical_id(session_id)
    name = (body or {}).get("file") if isinstance(body, dict) else None
    path = _recording_path(reader, name)
    try:
        return _services(request).viewer.start(path, session_id=sid)
    except FileNotFoundError as exc:
        raise HTTPException(503, str(exc)) from None
    except RuntimeError as exc:
        raise HTTPException(502, str(exc)) from None


@router.get("/api/rerun/viewer")
def viewer_status(request: Request) -> dict:
    return _services(request).viewer.status()


@router.delete("/api/rerun/viewer")
def stop_viewer(request: Request) -> dict:
    """Stop the viewer; ``stopped`` is false when none was running."""
    return {"stopped": _services(request).viewer.stop()}
