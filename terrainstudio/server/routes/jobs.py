"""Inference on demand: methods, background jobs (progress, cancel), cached results and metrics."""

from __future__ import annotations

import numpy as np
from fastapi import APIRouter, Body, HTTPException, Request
from fastapi.responses import JSONResponse

from ..deps import get_reader, get_state

router = APIRouter(tags=["inference"])


@router.get("/api/methods")
def methods() -> dict:
    """Registered inference methods (name, version, kind map|pose, title, default params)."""
    from terrainstudio.infer.registry import list_methods

    return {"methods": [m.describe() for m in list_methods()]}


@router.post("/api/jobs", status_code=202)
def submit_job(
    request: Request,
    body: dict = Body(..., examples=[{"session_id": "run_01", "method": "pose", "frames": "all", "params": {"map": "li"}}]),
):
    """Start a job: ``method`` (see /api/methods), ``frames`` = "all" | "keyframes" | a frame index |
    a list of frame indices, ``params`` (the method's parameters). Returns the job (202)."""
    st = get_state(request)
    if not isinstance(body, dict) or "session_id" not in body or "method" not in body:
        raise HTTPException(422, "body: expected {session_id, method, frames?, params?}")
    frames = body.get("frames", "all")
    params = body.get("params") or {}
    if not isinstance(params, dict):
        raise HTTPException(422, f"params: expected an object, found {params!r}")
    from ..state import InvalidSessionId

    try:
        job = st.jobs.submit(str(body["session_id"]), str(body["method"]), frames=frames, params=params)
    except InvalidSessionId:
        raise
    except ValueError as exc:
        if "frames: expected indices" in str(exc):
            raise HTTPException(404, str(exc)) from None
        raise HTTPException(422, str(exc)) from None
    return JSONResponse(job.to_json(), status_code=202)


@router.get("/api/jobs")
def list_jobs(request: Request, session_id: str | None = None) -> dict:
    st = get_state(request)
    sid = st.sessions.canonical_id(session_id) if session_id else None
    return {"jobs": [j.to_json() for j in st.jobs.list(sid)]}


@router.get("/api/jobs/{job_id}")
def get_job(job_id: str, request: Request) -> dict:
    try:
        return get_state(request).jobs.get(job_id).to_json()
    except KeyError as exc:
        raise HTTPException(404, str(exc).strip("'\"")) from None


@router.delete("/api/jobs/{job_id}")
def cancel_job(job_id: str, request: Request) -> dict:
    """Cancel a queued or running job (it stops at its next check, within one batch)."""
    try:
        return get_state(request).jobs.cancel(job_id).to_json()
    except KeyError as exc:
        raise HTTPException(404, str(exc).strip("'\"")) from None


def _nan_list(a) -> list:
    a = np.asarray(a, float)
    return [None if not np.isfinite(v) else float(v) for v in a]


@router.get("/api/sessions/{session_id}/results")
def results(session_id: str, request: Request) -> dict:
    """Cached results of the session: the doc 000 Table I (RMS roll, pitch [rad], z [m], heightmap
    RMS [m] on cells with ground truth below 0.3 m; blocks "measured" and "all"), per-frame pose
    errors (prediction - ground truth) of each map's pose, per-keyframe heightmap RMS."""
    from terrainstudio.infer.cache import ResultCache
    from terrainstudio.infer.methods.baselines import LI
    from terrainstudio.infer.metrics import heightmap_errors, pose_error_series, table_i
    from terrainstudio.infer.registry import list_methods

    st = get_state(request)
    r = get_reader(request, session_id)
    cache = ResultCache(r)
    maps = {}
    for m in list_methods():
        if m.kind == "map":
            got = cache.load_maps(m, m.resolve_params(None))
            if got is not None:
                maps[m.name] = got
    poses = st.jobs.cached_poses(r)
    table = table_i(r, maps, poses)
    series = {src: {k: _nan_list(v) for k, v in pose_error_series(r, pr).items()} for src, pr in poses.items()}
    hm_series = {}
    for name, (mp, done) in maps.items():
        K = len(done)
        per = np.full(K, np.nan)
        if done.any():
            idx = np.nonzero(done)[0]
            gt = np.stack([r.ground_truth_heightmap(int(k)).elevation for k in idx])
            _, p = heightmap_errors(mp[idx], gt)
            per[idx] = p
        hm_series[name] = _nan_list(per)
    return {
        "session_id": st.sessions.canonical_id(session_id),
        "table": table,
        "pose_errors": series,
        "heightmap_rms_per_keyframe": hm_series,
        "keyframe_indices": np.asarray(r.keyframe_indices).astype(int).tolist(),
        "cached": {"maps": {k: int(v[1].sum()) for k, v in maps.items()}, "poses": {k: int(v["done"].sum()) for k, v in poses.items()}},
        "li_version": LI.version,
    }
