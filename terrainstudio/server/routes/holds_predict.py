"""Hold prediction (doc 004, issue 15): the models, prediction of an image or a whole run, accepting
predictions as painted labels, the per-image status, the sec. IV route and training from the app.

* ``GET  /api/holds/models``                                   hold checkpoints (shipped + trained here)
* ``POST /api/holds/train``                                    train on painted images (job ``train_holds``)
* ``POST /api/sessions/{session_id}/holds/{camera}/{m}/predict``   predictions of one image
* ``POST /api/sessions/{session_id}/holds/{camera}/{m}/accept``    predictions above a threshold -> one undoable edit
* ``POST /api/sessions/{session_id}/holds/{camera}/{m}/route``     the sec. IV coarse route
* ``POST /api/sessions/{session_id}/holds/{camera}/predict-run``   every image (job ``predict_holds``)
* ``GET  /api/sessions/{session_id}/holds/{camera}/status``        painted / predicted / untouched per image

Errors: an unknown model or image 404; a corrupted checkpoint, a camera without depth, an image of
another size than its depth or mask 422; a stale ``base_version`` 409.
"""

from __future__ import annotations

import numpy as np
from fastapi import APIRouter
from pydantic import BaseModel, ConfigDict, Field

from ..deps import State

router = APIRouter(tags=["holds"])
PREFIX = "/api/sessions/{session_id}/holds/{camera}"


class PredictIn(BaseModel):
    model_config = ConfigDict(extra="forbid")

    model: str | None = Field(None, description="hold model name (default: holds_cnn)")


class AcceptIn(BaseModel):
    model_config = ConfigDict(extra="forbid")

    model: str | None = None
    threshold: float = Field(0.5, gt=0.0, lt=1.0, description="probability at which a prediction is accepted")
    base_version: int = Field(ge=0, description="the mask version the painter saw (409 when stale)")


class RouteIn(BaseModel):
    model_config = ConfigDict(extra="forbid")

    model: str | None = None
    threshold: float = Field(0.5, gt=0.0, lt=1.0)
    tab_id: str | None = Field(None, description="also draw the route in this tab's 3D view (when connected)")


class TrainIn(BaseModel):
    model_config = ConfigDict(extra="forbid", json_schema_extra={"examples": [{"sessions": ["climbing_wall"], "name": "my_holds"}]})

    sessions: list[str] = Field(min_length=1, description="sessions whose painted images are the training set")
    name: str = Field(min_length=1, max_length=64, description="model folder name under <data folder>/models/")
    method: str = Field("cnn", description="cnn | no_angle | i_only | d_only | svm")
    max_steps: int = Field(300, ge=1, le=100_000, description="optimiser steps")
    seed: int = 0


@router.get("/api/holds/models")
def get_models(st: State) -> dict:
    from terrainstudio.workspace.holds_model import hold_models

    return {"models": hold_models(st.workspace)}


@router.post("/api/holds/train")
def post_train(body: TrainIn, st: State) -> dict:
    from terrainstudio.workspace.holds_model import submit_hold_training

    job = submit_hold_training(st.workspace, body.sessions, body.name, body.method, body.max_steps, body.seed)
    return {"job_id": job.id, "status": job.status}


@router.post(PREFIX + "/{m}/predict")
def post_predict(session_id: str, camera: str, m: int, body: PredictIn, st: State) -> dict:
    from terrainstudio.workspace.holds_model import predict_holds_image

    return predict_holds_image(st.workspace, session_id, camera, m, body.model)


@router.post(PREFIX + "/{m}/accept")
def post_accept(session_id: str, camera: str, m: int, body: AcceptIn, st: State) -> dict:
    from terrainstudio.workspace.holds_model import accept_predictions

    return accept_predictions(st.workspace, session_id, camera, m, body.model, body.threshold, body.base_version)


@router.post(PREFIX + "/{m}/route")
def post_route(session_id: str, camera: str, m: int, body: RouteIn, st: State) -> dict:
    from terrainstudio.workspace.holds_model import plan_route_image

    res = plan_route_image(st.workspace, session_id, camera, m, body.model, body.threshold)
    res["view_3d"] = _show_3d(st, body.tab_id, res)
    return res


def _show_3d(st, tab_id: str | None, res: dict) -> str:
    """Draw the route in the tab's viser view; says why not when it cannot (no viewer, no tab, no route)."""
    if not tab_id:
        return "not asked"
    if st.viz is None:
        return "no 3D viewer in this server"
    try:
        tab = st.viz.tab(tab_id, create=False)
    except (KeyError, ValueError) as exc:
        return f"tab {tab_id}: {exc}"
    if tab.client is None:
        return f"tab {tab_id}: no 3D view connected"
    from terrainstudio.viz.holds import remove_route_layer, show_route_layer

    if not res.get("found"):
        remove_route_layer(tab.client.scene)
        return "no route"
    show_route_layer(tab.client.scene, np.asarray(res["path_world"]), np.asarray(res["front_world"]), np.asarray(res["rear_world"]))
    return "shown"


@router.post(PREFIX + "/predict-run")
def post_predict_run(session_id: str, camera: str, body: PredictIn, st: State) -> dict:
    from terrainstudio.workspace.holds_model import submit_run_prediction

    job = submit_run_prediction(st.workspace, session_id, camera, body.model)
    return {"job_id": job.id, "status": job.status}


@router.get(PREFIX + "/status")
def get_status(session_id: str, camera: str, st: State) -> dict:
    from terrainstudio.workspace.holds_model import image_status

    return image_status(st.workspace, session_id, camera)
