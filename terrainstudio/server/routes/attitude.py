"""Attitude ahead of the robot (doc 002, docs/ATTITUDE.md): predicted roll / pitch, danger bands,
flipper-mode advisor. A session of another robot answers 422 with the reason; no attitude model
(or an unknown one) 404.

* ``POST /api/sessions/{id}/attitude/predict``   predict over the run (202, job ``predict_attitude``)
* ``GET  /api/sessions/{id}/attitude``           the cached predictions with the measured attitude and
  the danger bands (without a cache: the same job, waited for)
* ``GET  /api/sessions/{id}/attitude/advice``    the five-mode advisor for one frame
"""

from __future__ import annotations

from typing import Optional

from fastapi import APIRouter, Query
from pydantic import BaseModel, ConfigDict, Field

from ..deps import State

router = APIRouter(tags=["attitude"])


@router.get("/api/attitude/models")
def attitude_models(st: State) -> dict:
    """The attitude checkpoints the server found (``models/``, ``TERRAINSTUDIO_MODELS``)."""
    from terrainstudio.workspace.attitude import attitude_models as _models

    return {"models": _models(st.workspace)}


class PredictIn(BaseModel):
    model_config = ConfigDict(extra="forbid", json_schema_extra={"examples": [{"distance_cm": 30}]})

    model: Optional[str] = Field(None, max_length=128, description="attitude checkpoint name (default: the first found)")
    distance_cm: int = Field(30, description="prediction distance (multiple of 10, 0..70)")


@router.post("/api/sessions/{session_id}/attitude/predict", status_code=202)
def attitude_predict(session_id: str, body: PredictIn, st: State) -> dict:
    """Predict roll / pitch ``distance_cm`` ahead over the whole run as a ``predict_attitude`` job
    (``GET /api/jobs/{id}``: progress, ``DELETE``: cancel); its result is cached and served by
    ``GET .../attitude``."""
    from terrainstudio.workspace.attitude import submit_attitude_prediction

    job = submit_attitude_prediction(st.workspace, st.canonical_id(session_id), body.model, body.distance_cm)
    return {"job_id": job.id, "status": job.status}


@router.get("/api/sessions/{session_id}/attitude")
def attitude_series(
    session_id: str,
    st: State,
    model: Optional[str] = Query(None, description="attitude checkpoint name (default: the first found)"),
    distance_cm: int = Query(30, description="prediction distance (multiple of 10, 0..70)"),
    pitch_limit_deg: float = Query(45.0, description="overturning limit of pitch (doc 002: 45)"),
    roll_limit_deg: float = Query(35.0, description="overturning limit of roll (doc 002: 35)"),
) -> dict:
    """Per frame: measured roll / pitch (deg); per predicted frame: every method's roll / pitch
    ``distance_cm`` ahead (deg) and its arrival frame; the danger intervals ``[[first, last], ...]``
    of the advising method (GP)."""
    from terrainstudio.workspace.attitude import attitude_series as _series

    return _series(st.workspace, st.canonical_id(session_id), model, distance_cm, pitch_limit_deg, roll_limit_deg)


@router.get("/api/sessions/{session_id}/attitude/advice")
def attitude_advice(
    session_id: str,
    st: State,
    frame: int = Query(..., description="the frame whose DEM ahead is judged"),
    model: Optional[str] = Query(None),
    distance_cm: int = Query(30),
    pitch_limit_deg: float = Query(45.0),
    roll_limit_deg: float = Query(35.0),
    physics: bool = Query(True, description="add the pose solver's attitude in each mode"),
) -> dict:
    """The attitude predicted in each of the five flipper modes (Table 2.1), the safest marked."""
    from terrainstudio.workspace.attitude import attitude_advice as _advice

    return _advice(st.workspace, st.canonical_id(session_id), frame, model, distance_cm, pitch_limit_deg, roll_limit_deg, physics)
