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

import re
from typing import Literal

from fastapi import APIRouter, HTTPException
from fastapi.responses import FileResponse, JSONResponse, Response
from pydantic import BaseModel, ConfigDict, Field

from terrainstudio.workspace import InvalidRequest

from ..deps import State

__all__ = ["router"]


router = APIRouter(tags=["rerun"])


class RecordingIn(BaseModel):
    """What to write (all optional)."""

    model_config = ConfigDict(extra="forbid", json_schema_extra={"examples": [{"frames": "0:2000", "with_derived": True}]})

    frames: str | None = Field(None, max_length=64, description='half-open frame range "A:B" (default: all)')
    with_derived: bool = Field(False, description="include cached predictions and their errors")
    labels: bool = Field(True, description="include the terrain labels")
    cameras: list[str] | None = Field(None, max_length=64, description="camera names (default: all)")
    image_every: int = Field(1, ge=1, le=100000, description="log every n-th camera image")
    max_meshes: int = Field(200, ge=0, le=100000, description="at most this many keyframes get 3-D meshes")
    depth: Literal["encoded", "raw", "none"] = "encoded"


class ViewerIn(BaseModel):
    model_config = ConfigDict(extra="forbid", json_schema_extra={"examples": [{"file": "run_0-500.rrd"}]})

    file: str | None = Field(None, max_length=255, description="a recording name from the listing (default: the latest)")


@router.post("/api/sessions/{session_id}/rerun", status_code=202)
def write_recording(session_id: str, st: State, body: RecordingIn | None = None):
    """Start writing a recording of the session as a job (kind ``rerun``; 202 with the job, 409
    while one is being written)."""
    from terrainstudio.viz.rerun_log import RerunLogConfig, parse_frames

    body = body or RecordingIn()
    reader = st.reader(session_id)
    try:
        frames = parse_frames(body.frames, int(reader.n_frames))
        if body.cameras is not None:
            unknown = [c for c in body.cameras if c not in reader.cameras]
            if unknown:
                raise ValueError(f"cameras: expected names from {reader.cameras}, found {unknown}")
        cfg = RerunLogConfig(frames=frames, with_derived=body.with_derived, cameras=body.cameras,
                             image_every=body.image_every, max_meshes=body.max_meshes, depth=body.depth)
    except (TypeError, ValueError) as exc:
        raise InvalidRequest(str(exc)) from None
    job = st.workspace.submit_recording(session_id, cfg, labels=body.labels)
    return JSONResponse(job.to_json(), status_code=202)


@router.get("/api/sessions/{session_id}/rerun")
def recording_status(session_id: str, st: State) -> dict:
    """The session's latest recording job (null when none ran in this server), its recordings and
    the viewer's status."""
    sid = st.canonical_id(session_id)
    job = st.jobs.latest("rerun", sid)
    v = st.workspace.rerun_viewer.status()
    if v.get("running") and v.get("session_id"):
        v = _viewer_url(v["session_id"], v)  # the page's viewer link goes through the app too
    return {"recording": job.to_json() if job else None, "recordings": st.workspace.recordings(sid), "viewer": v}


@router.get("/api/sessions/{session_id}/rerun/file")
def download_recording(session_id: str, st: State, name: str | None = None):
    """Download a recording (``name`` from the listing; default the latest)."""
    path = st.workspace.recording_path(session_id, name)
    return FileResponse(path, media_type="application/octet-stream", filename=path.name)


@router.get("/api/sessions/{session_id}/rerun/files/{name}")
def recording_file(session_id: str, name: str, st: State):
    """A recording by name, at a path that ends in ``.rrd`` (the web viewer loads it from there)."""
    path = st.workspace.recording_path(session_id, name)
    return FileResponse(path, media_type="application/octet-stream")


def _viewer_url(sid: str, status: dict) -> dict:
    """``app_viewer`` / ``app_rrd``: the viewer through this app, loading the recording from the app
    itself (``app_viewer?url=<origin + app_rrd>``): every request of that page stays on the app's
    origin (CSP)."""
    if status.get("running"):
        from urllib.parse import quote

        rrd = f"/api/sessions/{quote(sid.replace('/', '~'), safe='')}/rerun/files/{quote(status['file'], safe='')}"
        status = {**status, "app_rrd": rrd, "app_viewer": "/rerun-viewer/"}  # open app_viewer?url=<origin + app_rrd>
    return status


@router.post("/api/sessions/{session_id}/rerun/viewer")
def start_viewer(session_id: str, st: State, body: ViewerIn | None = None) -> dict:
    """Serve a recording in a local rerun web viewer on 127.0.0.1 (replaces a running one); answers
    its status with ``url`` (the viewer's own port) and ``app_viewer`` / ``app_rrd`` (through this
    app, offline)."""
    sid = st.canonical_id(session_id)
    path = st.workspace.recording_path(sid, (body or ViewerIn()).file)
    try:
        return _viewer_url(sid, st.workspace.rerun_viewer.start(path, session_id=sid))
    except FileNotFoundError as exc:
        raise HTTPException(503, str(exc)) from None
    except RuntimeError as exc:
        raise HTTPException(502, str(exc)) from None


# The rerun web viewer's page links web fonts, an analytics script and GitHub: through the app it is
# served without them and under a Content-Security-Policy that allows only the app's own origin, so
# the page makes no outside request (tests/test_e2e_ux.py checks it in Chromium).
VIEWER_CSP = ("default-src 'self'; script-src 'self' 'unsafe-inline' 'wasm-unsafe-eval'; style-src 'self' 'unsafe-inline'; "
              "img-src 'self' data: blob:; font-src 'self' data:; connect-src 'self'; worker-src 'self' blob:; "
              "frame-ancestors 'self'; form-action 'self'; base-uri 'self'")
_OUTSIDE = re.compile(r'<link[^>]+href="https?://[^"]*"[^>]*>|<script[^>]+src="https?://[^"]*"[^>]*>\s*</script>', re.I)


@router.get("/rerun-viewer/{path:path}", include_in_schema=False)
async def viewer_assets(path: str, st: State):
    """The running rerun web viewer's files, through the app (CSP: only this origin)."""
    import httpx

    status = st.workspace.rerun_viewer.status()
    if not status.get("running"):
        raise HTTPException(404, "rerun viewer: none running (POST /api/sessions/{id}/rerun/viewer first)")
    if ".." in path.split("/"):
        raise HTTPException(400, "path: '..' is not allowed")
    async with httpx.AsyncClient(timeout=30.0) as client:
        r = await client.get(f"http://127.0.0.1:{status['web_port']}/{path}", headers={"Accept-Encoding": "identity"})
    body, ctype = r.content, r.headers.get("content-type", "application/octet-stream")
    if ctype.startswith("text/html"):
        body = _OUTSIDE.sub("", r.text).encode()
    return Response(body, status_code=r.status_code, media_type=ctype.split(";")[0],
                    headers={"Content-Security-Policy": VIEWER_CSP, "Cache-Control": "no-cache"})


@router.get("/api/rerun/viewer")
def viewer_status(st: State) -> dict:
    status = st.workspace.rerun_viewer.status()
    return _viewer_url(status["session_id"], status) if status.get("running") and status.get("session_id") else status


@router.delete("/api/rerun/viewer")
def stop_viewer(st: State) -> dict:
    """Stop the viewer; ``stopped`` is false when none was running."""
    return {"stopped": st.workspace.rerun_viewer.stop()}
