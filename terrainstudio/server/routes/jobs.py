"""Inference on demand and the job list: methods, jobs of every kind (progress, cancel), cached
results and metrics. Every job is one of the workspace's job service (kinds ``infer``,
``propagate``, ``rerun``, ``import``); one status vocabulary: queued / running / done / failed /
cancelled."""

from __future__ import annotations

from typing import Any, Literal, Union

from fastapi import APIRouter
from fastapi.responses import JSONResponse
from pydantic import BaseModel, ConfigDict, Field

from ..deps import State

router = APIRouter(tags=["inference"])


class JobIn(BaseModel):
    """An inference job request."""

    model_config = ConfigDict(extra="forbid", json_schema_extra={"examples": [
        {"session_id": "run_01", "method": "pose", "frames": "all", "params": {"map": "li"}}]})

    session_id: str = Field(..., max_length=512, description="the session id (``/`` or ``~`` between folders)")
    method: str = Field(..., max_length=200, description="a method name from /api/methods")
    frames: Union[Literal["all", "keyframes"], int, list[int]] = Field(
        "all", description='"all" | "keyframes" | a frame index | a list of frame indices')
    params: dict[str, Any] = Field(default_factory=dict, description="the method's parameters (see /api/methods)")


@router.get("/api/methods")
def methods(st: State) -> dict:
    """Registered inference methods (name, version, kind map|pose, title, default params; learned
    models with ``info.card``) and the model folders that are not offered with the reason."""
    return {"methods": st.workspace.methods(), "model_errors": st.workspace.model_errors()}


@router.post("/api/jobs", status_code=202)
def submit_job(body: JobIn, st: State):
    """Start an inference job (kind ``infer``). Returns the job (202); 404 for frame indices out of
    range, 422 for an unknown method or parameter."""
    job = st.workspace.submit_inference(body.session_id, body.method, frames=body.frames, params=body.params)
    return JSONResponse(job.to_json(), status_code=202)


@router.get("/api/jobs")
def list_jobs(st: State, session_id: str | None = None, kind: str | None = None) -> dict:
    """Jobs of every kind in submission order (optionally of one session / kind)."""
    sid = st.canonical_id(session_id) if session_id else None
    return {"jobs": [j.to_json() for j in st.jobs.list(sid, kind)]}


@router.get("/api/jobs/{job_id}")
def get_job(job_id: str, st: State) -> dict:
    return st.jobs.get(job_id).to_json()


@router.delete("/api/jobs/{job_id}")
def cancel_job(job_id: str, st: State) -> dict:
    """Cancel a queued or running job (it stops at its next check, within one batch)."""
    return st.jobs.cancel(job_id).to_json()


@router.get("/api/sessions/{session_id}/results")
def results(session_id: str, st: State) -> dict:
    """Cached results of the session: the doc 000 Table I (RMS roll, pitch [rad], z [m], heightmap
    RMS [m] on cells with ground truth below 0.3 m; blocks "measured" and "all"), per-frame pose
    errors (prediction - ground truth) of each map's pose, per-keyframe heightmap RMS."""
    return st.workspace.results(session_id)
