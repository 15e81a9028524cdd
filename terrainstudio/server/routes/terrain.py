"""Terrain properties from images (doc 001, issue 16): models, image overlays, the ground reaction
score, the cost grid and path planning, training from the app.

* ``GET  /api/terrain/models``                                      terrain checkpoints (shipped + trained here)
* ``POST /api/terrain/train``                                       train on sessions' current transitions (job ``train_terrain``)
* ``GET  /api/sessions/{id}/terrain``                               what the panel can show (clear messages without images / forces)
* ``GET  /api/sessions/{id}/terrain/overlay/{camera}/{m}.png``      ``?kind=class|score|confidence&model=&opacity=`` RGBA overlay
* ``GET  /api/sessions/{id}/terrain/predict/{camera}/{m}``          class / score statistics of one image
* ``POST /api/sessions/{id}/terrain/ground-reaction``               compute the ground reaction score (job ``ground_reaction``)
* ``GET  /api/sessions/{id}/terrain/ground-reaction``               the stored score as a signal under the timeline
* ``POST /api/sessions/{id}/terrain/costmap``                       build the cost grid (job ``terrain_costmap``)
* ``POST /api/sessions/{id}/terrain/costmap/show``                  the cost grid as a layer of a tab's 3D view
* ``POST /api/sessions/{id}/terrain/plan``                          Dijkstra between two points; drawn in the tab's 3D view
* ``POST /api/sessions/{id}/terrain/rerun``                         write the cost grid (+ path) to ``derived/terrain/terrain.rrd``

Errors: an unknown model / image 404; a session without images or forces 422 with the reason.
"""

from __future__ import annotations

import threading

import numpy as np
from fastapi import APIRouter, HTTPException, Query
from fastapi.responses import Response
from pydantic import BaseModel, ConfigDict, Field

from ..deps import State

router = APIRouter(tags=["terrain"])
PREFIX = "/api/sessions/{session_id}/terrain"
_HANDLES: dict = {}  # tab id -> {layer: viser handle}
_LOCK = threading.Lock()


class TrainIn(BaseModel):
    model_config = ConfigDict(extra="forbid", json_schema_extra={"examples": [{"sessions": ["terrain_classes_s0"]}]})

    sessions: list[str] = Field(min_length=1, description="sessions whose current transitions are the labels")
    name: str | None = Field(None, max_length=64, description="model folder under <data folder>/models/ (default: a timestamp)")
    max_steps: int = Field(200, ge=1, le=100_000)
    val_session: str | None = None


class CostmapIn(BaseModel):
    model_config = ConfigDict(extra="forbid")

    model: str | None = Field(None, description="terrain model id (default: the first listed)")


class ShowIn(BaseModel):
    model_config = ConfigDict(extra="forbid")

    tab_id: str = Field(min_length=1, max_length=64)
    model: str | None = None
    visible: bool = True


class PlanIn(BaseModel):
    model_config = ConfigDict(extra="forbid", json_schema_extra={"examples": [{"start": [0, 0], "goal": [5, 2], "tab_id": "t1"}]})

    start: list[float] = Field(min_length=2, max_length=3, description="world x, y (z ignored)")
    goal: list[float] = Field(min_length=2, max_length=3)
    model: str | None = None
    tab_id: str | None = Field(None, max_length=64, description="draw the path in this tab's 3D view")


class RerunIn(BaseModel):
    model_config = ConfigDict(extra="forbid")

    model: str | None = None
    start: list[float] | None = Field(None, min_length=2, max_length=3)
    goal: list[float] | None = Field(None, min_length=2, max_length=3)


@router.get("/api/terrain/models")
def get_models(st: State) -> dict:
    from terrainstudio.workspace.terrain import terrain_models

    return {"models": terrain_models(st.workspace)}


@router.post("/api/terrain/train", status_code=202)
def post_train(body: TrainIn, st: State) -> dict:
    from terrainstudio.workspace.terrain import submit_app_training

    job = submit_app_training(st.workspace, body.sessions, body.name, body.max_steps, body.val_session)
    return {"job_id": job.id, "status": job.status, "out": job.params["out"]}


@router.get(PREFIX)
def get_status(session_id: str, st: State) -> dict:
    from terrainstudio.workspace.terrain import terrain_status

    return terrain_status(st.workspace, session_id)


def _hex_rgb(c: str) -> tuple[int, int, int]:
    c = c.lstrip("#")
    return tuple(int(c[i:i + 2], 16) for i in (0, 2, 4)) if len(c) == 6 else (200, 200, 200)


@router.get(PREFIX + "/overlay/{camera}/{m}.png")
def get_overlay(session_id: str, camera: str, m: int, st: State, kind: str = Query("class", pattern="^(class|score|confidence)$"),
                model: str | None = Query(None, max_length=128), opacity: float = Query(0.6, ge=0.0, le=1.0)) -> Response:
    """The prediction of image ``m`` as an RGBA PNG of the image's size: class colours (the
    vocabulary's), the score (red low .. green high, doc 001 Fig. 6) or the confidence (grey)."""
    import cv2

    from terrainstudio.workspace.terrain import predict_image

    p = predict_image(st.workspace, session_id, camera, m, model)
    h, w = p["cls"].shape
    rgba = np.zeros((h, w, 4), np.uint8)
    if kind == "class":
        colors = {c.id: _hex_rgb(c.color) for c in st.workspace.label_store.classes()}
        lut = np.zeros((max(p["class_ids"]) + 1, 3), np.uint8)
        for cid in p["class_ids"]:
            lut[cid] = colors.get(cid, (200, 200, 200))
        rgba[..., :3] = lut[p["cls"]]
    elif kind == "score":
        t = np.clip((p["score"] + 2.0) / 4.0, 0, 1)  # standardised score: -2 .. 2
        rgba[..., 0] = (255 * np.clip(2 * (1 - t), 0, 1)).astype(np.uint8)
        rgba[..., 1] = (255 * np.clip(2 * t, 0, 1)).astype(np.uint8)
    else:
        rgba[..., :3] = (255 * np.clip(p["prob"], 0, 1)).astype(np.uint8)[..., None]
    rgba[..., 3] = int(round(255 * opacity))
    ok, png = cv2.imencode(".png", cv2.cvtColor(rgba, cv2.COLOR_RGBA2BGRA))
    if not ok:  # pragma: no cover
        raise HTTPException(500, "PNG encoding failed")
    return Response(png.tobytes(), media_type="image/png", headers={"Cache-Control": "no-store",
                                                                    "X-Terrain-Model": p["model"]["id"]})


@router.get(PREFIX + "/predict/{camera}/{m}")
def get_predict(session_id: str, camera: str, m: int, st: State, model: str | None = Query(None, max_length=128)) -> dict:
    """Pixel share of each predicted class, the mean score and sigma of image ``m``."""
    from terrainstudio.workspace.terrain import predict_image

    p = predict_image(st.workspace, session_id, camera, m, model)
    n = p["cls"].size
    share = {name: float(np.count_nonzero(p["cls"] == cid)) / n for cid, name in zip(p["class_ids"], p["class_names"])}
    return {"model": p["model"]["id"], "classes": share, "score_mean": float(np.mean(p["score"])),
            "sigma_mean": float(np.mean(p["sigma"])), "confidence_mean": float(np.mean(p["prob"]))}


@router.post(PREFIX + "/ground-reaction", status_code=202)
def post_grs(session_id: str, st: State) -> dict:
    from terrainstudio.workspace.terrain import submit_ground_reaction

    job = submit_ground_reaction(st.workspace, session_id)
    return {"job_id": job.id, "status": job.status}


@router.get(PREFIX + "/ground-reaction")
def get_grs(session_id: str, st: State) -> dict:
    from terrainstudio.workspace.terrain import ground_reaction_signal

    sig = ground_reaction_signal(st.workspace, session_id)
    if sig is None:
        raise HTTPException(404, "ground reaction score: not computed yet (compute it first)")
    return sig


@router.post(PREFIX + "/costmap", status_code=202)
def post_costmap(session_id: str, body: CostmapIn, st: State) -> dict:
    from terrainstudio.workspace.terrain import submit_costmap

    job = submit_costmap(st.workspace, session_id, body.model)
    return {"job_id": job.id, "status": job.status}


def _tab_scene(st, tab_id: str):
    if st.viz is None:
        raise HTTPException(503, "the 3D view is not available (no viser)")
    try:
        t = st.viz.tab(tab_id, create=False)
    except KeyError as e:
        raise HTTPException(404, str(e)) from None
    if t.client is None or t.scene is None:
        raise HTTPException(409, "the tab's 3D view is not connected yet")
    return t


@router.post(PREFIX + "/costmap/show")
def post_show(session_id: str, body: ShowIn, st: State) -> dict:
    from terrainstudio.learn.terrain.costmap import planning_cost
    from terrainstudio.viz.terrain import clear_terrain_layers, show_terrain_layers
    from terrainstudio.workspace.terrain import load_costmap

    t = _tab_scene(st, body.tab_id)
    with _LOCK:
        handles = _HANDLES.setdefault(body.tab_id, {})
        if not body.visible:
            h = handles.pop("costgrid", None)
            if h is not None:
                h.remove()
            return {"costgrid": None}
        grid, info = load_costmap(st.workspace, session_id, body.model)
        out = show_terrain_layers(t.client.scene, handles, grid=grid, cost=planning_cost(grid))
    t.summary = {**(t.summary or {}), "terrain": {**(t.summary or {}).get("terrain", {}), **out}}
    return {**out, "model": info["id"], "shape": list(grid.mean.shape)}


@router.post(PREFIX + "/plan")
def post_plan(session_id: str, body: PlanIn, st: State) -> dict:
    """Dijkstra on the cost grid between ``start`` and ``goal``; with ``tab_id`` the path is drawn
    in that tab's 3D view (``/terrain/path``)."""
    from terrainstudio.viz.terrain import show_terrain_layers
    from terrainstudio.workspace.terrain import plan_path

    res = plan_path(st.workspace, session_id, body.start[:2], body.goal[:2], body.model)
    if body.tab_id:
        t = _tab_scene(st, body.tab_id)
        with _LOCK:
            out = show_terrain_layers(t.client.scene, _HANDLES.setdefault(body.tab_id, {}), path=res["path"])
        t.summary = {**(t.summary or {}), "terrain": {**(t.summary or {}).get("terrain", {}), **out,
                                                      "path_length_m": res["length_m"]}}
        res["drawn"] = True
    return res


@router.post(PREFIX + "/rerun")
def post_rerun(session_id: str, body: RerunIn, st: State) -> dict:
    """The cost grid (and a planned path) as a rerun recording ``derived/terrain/terrain.rrd``."""
    import rerun as rr

    from terrainstudio.learn.terrain.costmap import planning_cost
    from terrainstudio.viz.terrain import log_terrain_rerun
    from terrainstudio.workspace.terrain import load_costmap, plan_path

    grid, info = load_costmap(st.workspace, session_id, body.model)
    path = None
    if body.start and body.goal:
        path = plan_path(st.workspace, session_id, body.start[:2], body.goal[:2], body.model)["path"]
    reader = st.workspace.reader(st.workspace.canonical_id(session_id))
    out = reader.path / "derived" / "terrain" / "terrain.rrd"
    out.parent.mkdir(parents=True, exist_ok=True)
    rec = rr.RecordingStream("terrainstudio_terrain")
    rec.save(str(out))
    log_terrain_rerun(rec, grid, planning_cost(grid), path)
    rec.flush()
    return {"file": str(out.relative_to(reader.path)), "model": info["id"], "path": path is not None}
