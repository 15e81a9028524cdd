"""Cost of transport (doc 003, docs/COT.md): the CoT per stride, the aerial CoT map, its 3D layers.

* ``GET  /api/sessions/{session_id}/cot``            CoT per stride (422 naming what is missing
  for a run without power or velocity)
* ``POST /api/sessions/{session_id}/cot/map``        start a ``cot_map`` job predicting the map of an
  aerial scan (a path inside the data folder; default ``<session>_aerial.laz`` beside the
  session); 202 with the job (``/api/jobs/{id}``: progress, cancel, result)
* ``GET  /api/sessions/{session_id}/cot/map/status`` whether a map is stored, and the latest job
* ``GET  /api/sessions/{session_id}/cot/map``        the stored map and the path (measured and
  predicted CoT); 404 with a message before one exists
* ``POST /api/sessions/{session_id}/cot/layer``      show / hide the map in a tab's viser view
* ``POST /api/sessions/{session_id}/cot/rerun``      write ``derived/cot/cot.rrd`` (rerun layer)
"""

from __future__ import annotations

from pathlib import Path

from fastapi import APIRouter, HTTPException
from pydantic import BaseModel, ConfigDict, Field

from ..deps import State

router = APIRouter(tags=["cot"])
PREFIX = "/api/sessions/{session_id}/cot"


class CotMapIn(BaseModel):
    """What to map: the aerial scan (relative to the data folder), the learner and the cell size."""

    model_config = ConfigDict(extra="forbid", json_schema_extra={"examples": [{"resolution": 0.5}]})

    aerial: str | None = Field(None, description="LAS / LAZ file or imported survey session, relative to the data folder")
    learner: str | None = Field(None, description="LEARNER/COLOUR/GEOMETRY, e.g. igmn/RGB-M/Shape (default: the model's best)")
    resolution: float = Field(0.5, gt=0.05, le=10.0, description="cell size (m)")


class CotLayerIn(BaseModel):
    model_config = ConfigDict(extra="forbid")

    tab_id: str
    show: bool = True


def _inside(root: Path, rel: str) -> Path:
    p = (root / rel).resolve()
    if not p.is_relative_to(root.resolve()):
        raise HTTPException(400, f"aerial: expected a path inside the data folder, found {rel!r}")
    return p


@router.get(PREFIX)
def get_cot(session_id: str, st: State) -> dict:
    from terrainstudio.workspace.cot import cot_signal_json

    return cot_signal_json(st.reader(session_id))


@router.post(PREFIX + "/map", status_code=202)
def post_cot_map(session_id: str, body: CotMapIn, st: State) -> dict:
    """Start the map as a ``cot_map`` job (202: ``{job_id, status}``); 422 at once for a run
    without power or velocity or a missing aerial scan, 404 without a CoT model."""
    from terrainstudio.workspace.cot import submit_cot_map

    aerial = _inside(Path(st.workspace.data_dir), body.aerial) if body.aerial else None
    job = submit_cot_map(st.workspace, session_id, aerial=aerial, learner=body.learner, resolution=body.resolution)
    return {"job_id": job.id, "status": job.status}


@router.get(PREFIX + "/map/status")
def get_cot_map_status(session_id: str, st: State) -> dict:
    """``{available, job, learner?, resolution?, shape?}``: whether a map is stored and the latest
    ``cot_map`` job of the session (null when none ran in this server)."""
    from terrainstudio.workspace.cot import cot_map_status

    return cot_map_status(st.workspace, session_id)


@router.get(PREFIX + "/map")
def get_cot_map(session_id: str, st: State) -> dict:
    """The stored map; 404 ``no CoT map yet`` before a job made one."""
    from terrainstudio.workspace.cot import cot_map_json

    return cot_map_json(st.reader(session_id))


@router.post(PREFIX + "/layer")
def post_cot_layer(session_id: str, body: CotLayerIn, st: State) -> dict:
    from terrainstudio.viz.cot import remove_cot_layer, show_cot_layer
    from terrainstudio.workspace.cot import read_cot_map

    if st.viz is None:
        raise HTTPException(503, "the 3D viewer (viser) is not running in this server")
    reader = st.reader(session_id)
    try:
        tab = st.viz.tab(body.tab_id, create=False)
    except ValueError as exc:
        raise HTTPException(400, str(exc)) from None
    except KeyError as exc:
        raise HTTPException(404, str(exc)) from None
    if tab.client is None:
        raise HTTPException(409, f"tab {body.tab_id}: no 3D view is connected")
    if not body.show:
        remove_cot_layer(tab.client.scene)
        return {"shown": False}
    d = read_cot_map(reader)
    if d is None:
        raise HTTPException(404, f"session {reader.name}: no CoT map yet (POST {PREFIX}/map makes one)")
    return {"shown": True, **show_cot_layer(tab.client.scene, d)}


@router.post(PREFIX + "/rerun")
def post_cot_rerun(session_id: str, st: State) -> dict:
    from terrainstudio.viz.cot import log_cot_rerun
    from terrainstudio.workspace.cot import read_cot_map

    reader = st.reader(session_id)
    d = read_cot_map(reader)
    if d is None:
        raise HTTPException(404, f"session {reader.name}: no CoT map yet (POST {PREFIX}/map makes one)")
    out = log_cot_rerun(d, Path(reader.derived_dir) / "cot" / "cot.rrd", recording_id=f"cot_{reader.name}")
    return {"path": str(out.relative_to(Path(reader.path))), "bytes": out.stat().st_size}
