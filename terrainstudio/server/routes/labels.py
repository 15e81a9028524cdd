"""Terrain labels API: vocabulary, transitions edits (optimistic concurrency, undo / redo),
history, export / import, propagation to image masks and the map.

Every edit carries ``base_version`` (the transitions version the client saw). A stale edit gets
HTTP 409 with ``{"detail": <message>, "conflict": true, "current_version": v, "labels": <current>}``;
an accepted edit's response is sent only after the store committed it (durable).
"""

from __future__ import annotations

import io
from pathlib import Path
from typing import Literal

import numpy as np
from fastapi import APIRouter, Body, HTTPException, Query
from fastapi.responses import JSONResponse, Response
from pydantic import BaseModel, Field

from terrainstudio.workspace import NotFound

from ..deps import State

router = APIRouter(tags=["labels"])


# ---------------------------------------------------------------- models
class TerrainClassModel(BaseModel):
    id: int = Field(..., ge=1, le=255, description="value in masks and per-frame arrays")
    name: str = Field(..., max_length=64)
    color: str = Field(..., description="#rrggbb")


INT64 = 2**63 - 1  # SQLite's INTEGER range: larger ints are refused as request errors (422), never stored


class ClassesIn(BaseModel):
    classes: list[TerrainClassModel] = Field(..., max_length=255)
    base_version: int = Field(..., ge=0, le=INT64, description="the vocabulary version the edit was made on "
                              "(`classes_version` of the labels, header X-Classes-Version); 409 when stale")
    client_id: str = Field("", max_length=128)


class NewClassIn(BaseModel):
    name: str = Field(..., max_length=64)
    color: str = Field(..., max_length=7)
    base_version: int | None = Field(None, ge=0, le=INT64, description="optional: refuse (409) when the vocabulary changed since")
    client_id: str = Field("", max_length=128)


class TransitionModel(BaseModel):
    frame: int
    t_ns: int
    class_id: int


class LabelsOut(BaseModel):
    session: str
    version: int
    transitions: list[TransitionModel]
    can_undo: bool
    can_redo: bool
    n_frames: int
    classes: list[TerrainClassModel]
    classes_version: int


class EditIn(BaseModel):
    op: Literal["insert", "move", "delete", "set_class"] = Field(
        ..., description="insert: 'from frame on, class_id'; move: frame -> to_frame; delete; set_class")
    base_version: int = Field(..., ge=0, le=INT64, description="the transitions version this edit was made against")
    frame: int = Field(..., ge=0, le=INT64)
    to_frame: int | None = Field(None, ge=0, le=INT64, description="move: the new frame")
    class_id: int | None = Field(None, ge=0, le=255, description="insert / set_class: the class")
    client_id: str = Field("", max_length=128)


class UndoIn(BaseModel):
    base_version: int = Field(..., ge=0, le=INT64)
    client_id: str = Field("", max_length=128)


class ExportIn(BaseModel):
    formats: list[Literal["csv", "json", "npy", "png", "all"]] = ["all"]


class PropagateIn(BaseModel):
    radius: float = Field(0.1, gt=0, le=2.0, description="foothold circle radius, m")
    class_from: Literal["nearest_pass", "contact"] = "nearest_pass"
    use_depth: bool = True


# ---------------------------------------------------------------- helpers
def _store(st: State):
    return st.workspace.label_store  # Unavailable (503) when the label database cannot be opened


def _sid(st: State, session_id: str) -> str:
    return st.canonical_id(session_id)


def _labels(store, sid: str, reader) -> dict:
    st = store.state(sid)
    return {
        "session": sid,
        "version": st.version,
        "transitions": [{"frame": t.frame, "t_ns": t.t_ns, "class_id": t.class_id} for t in st.transitions],
        "can_undo": st.can_undo,
        "can_redo": st.can_redo,
        "n_frames": int(reader.n_frames),
        "classes": [{"id": c.id, "name": c.name, "color": c.color} for c in store.classes()],
        "classes_version": store.classes_version(),
    }


def _run_store(fn, store, sid, reader, st: State | None = None, client_id: str = ""):
    """Run a store call; map its errors to 409 (conflict) / 400 (bad edit). A committed change goes
    to every tab of the session (with ``st``): event ``{"type": "labels_changed", session_id,
    client_id, labels}`` on the tabs' event WebSocket, ``labels`` as ``GET .../labels`` answers."""
    from terrainstudio.labels.store import ConflictError, LabelError

    try:
        fn()
    except ConflictError as exc:
        return JSONResponse(
            {"detail": str(exc), "conflict": True, "current_version": exc.current_version,
             "labels": _labels(store, sid, reader)},
            status_code=409,
        )
    except LabelError as exc:
        return JSONResponse({"detail": str(exc)}, status_code=400)
    out = _labels(store, sid, reader)
    if st is not None:
        st.broadcast(sid, {"type": "labels_changed", "session_id": sid, "client_id": client_id, "labels": out})
    return out


def _frame(reader, frame: int, name: str) -> int:
    n = int(reader.n_frames)
    if not 0 <= int(frame) < n:
        raise HTTPException(400, f"{name}: expected a frame index in [0, {n - 1}], found {frame}")
    return int(frame)


# ---------------------------------------------------------------- vocabulary
def _classes_answer(store, status: int = 200, detail: str | None = None) -> JSONResponse:
    """The vocabulary as a list, its version in header ``X-Classes-Version`` (409: with ``detail``)."""
    v = store.classes_version()
    cl = [{"id": c.id, "name": c.name, "color": c.color} for c in store.classes()]
    body = cl if detail is None else {"detail": detail, "conflict": True, "current_version": v, "classes": cl}
    return JSONResponse(body, status_code=status, headers={"X-Classes-Version": str(v), "Cache-Control": "no-store"})


def _vocab_edit(store, fn):
    from terrainstudio.labels.store import ConflictError, LabelError

    try:
        return fn()
    except ConflictError as exc:
        return _classes_answer(store, 409, str(exc))
    except LabelError as exc:
        raise HTTPException(400, str(exc)) from None


@router.get("/api/labels/classes", response_model=list[TerrainClassModel])
def get_classes(st: State):
    """The terrain-class vocabulary of the data folder (display order; keys 1-9 pick the first nine);
    its version in header ``X-Classes-Version``."""
    return _classes_answer(_store(st))


@router.put("/api/labels/classes", response_model=list[TerrainClassModel],
            responses={409: {"description": "stale base_version: the vocabulary changed (body has the current classes)"}})
def put_classes(body: ClassesIn, st: State):
    """Replace the vocabulary (rename, recolour, reorder, remove unused classes), made on vocabulary
    version ``base_version`` (409 with the current classes when it changed since)."""
    from terrainstudio.labels.store import TerrainClass

    store = _store(st)
    new = [TerrainClass(c.id, c.name, c.color) for c in body.classes]
    return _vocab_edit(store, lambda: (store.set_classes(new, client_id=body.client_id, base_version=body.base_version),
                                       _classes_answer(store))[1])


@router.post("/api/labels/classes", response_model=TerrainClassModel)
def add_class(body: NewClassIn, st: State):
    """Add a class with the next free id (header ``X-Classes-Version``: the new vocabulary version)."""
    store = _store(st)

    def run():
        c = store.add_class(body.name, body.color, client_id=body.client_id, base_version=body.base_version)
        return JSONResponse({"id": c.id, "name": c.name, "color": c.color},
                            headers={"X-Classes-Version": str(store.classes_version())})

    return _vocab_edit(store, run)


# ---------------------------------------------------------------- transitions
@router.get("/api/sessions/{session_id}/labels", response_model=LabelsOut)
def get_labels(session_id: str, st: State):
    """The session's transitions, their version, undo / redo availability and the vocabulary."""
    reader = st.reader(session_id)
    return _labels(_store(st), _sid(st, session_id), reader)


@router.post("/api/sessions/{session_id}/labels/edits", response_model=LabelsOut,
             responses={409: {"description": "stale base_version: reload the labels"}, 400: {"description": "bad edit"}})
def post_edit(session_id: str, body: EditIn, st: State):
    """Apply one edit; answered after the store committed it."""
    reader = st.reader(session_id)
    store, sid = _store(st), _sid(st, session_id)
    ts = np.asarray(reader.timestamps)
    frame = _frame(reader, body.frame, "frame")
    if body.op == "insert":
        if body.class_id is None:
            raise HTTPException(400, "class_id: expected a class id for op 'insert', found none")
        fn = lambda: store.insert_transition(sid, frame, int(ts[frame]), body.class_id, body.base_version, body.client_id)  # noqa: E731
    elif body.op == "move":
        if body.to_frame is None:
            raise HTTPException(400, "to_frame: expected the new frame for op 'move', found none")
        to = _frame(reader, body.to_frame, "to_frame")
        fn = lambda: store.move_transition(sid, frame, to, int(ts[to]), body.base_version, body.client_id)  # noqa: E731
    elif body.op == "delete":
        fn = lambda: store.delete_transition(sid, frame, body.base_version, body.client_id)  # noqa: E731
    else:
        if body.class_id is None:
            raise HTTPException(400, "class_id: expected a class id for op 'set_class', found none")
        fn = lambda: store.set_transition_class(sid, frame, body.class_id, body.base_version, body.client_id)  # noqa: E731
    return _run_store(fn, store, sid, reader, st, body.client_id)


@router.post("/api/sessions/{session_id}/labels/undo", response_model=LabelsOut)
def post_undo(session_id: str, body: UndoIn, st: State):
    """Undo the latest transitions edit (ctrl+z); works across reloads and restarts."""
    reader = st.reader(session_id)
    store, sid = _store(st), _sid(st, session_id)
    return _run_store(lambda: store.undo(sid, body.base_version, body.client_id), store, sid, reader, st, body.client_id)


@router.post("/api/sessions/{session_id}/labels/redo", response_model=LabelsOut)
def post_redo(session_id: str, body: UndoIn, st: State):
    """Redo the most recently undone edit (ctrl+shift+z)."""
    reader = st.reader(session_id)
    store, sid = _store(st), _sid(st, session_id)
    return _run_store(lambda: store.redo(sid, body.base_version, body.client_id), store, sid, reader, st, body.client_id)


@router.get("/api/sessions/{session_id}/labels/history")
def get_history(session_id: str, st: State, limit: int = Query(200, ge=1, le=10000)):
    """The edit history (newest first): when, what, which client."""
    st.reader(session_id)
    store, sid = _store(st), _sid(st, session_id)
    return [
        {"id": e.id, "version": e.version, "created_at": e.created_at, "client_id": e.client_id, "op": e.op,
         "state": e.state, "target": e.target, "args": e.payload.get("args") if isinstance(e.payload, dict) else None}
        for e in store.history(sid, "transitions", limit=limit)
    ]


# ---------------------------------------------------------------- export / import
@router.get("/api/sessions/{session_id}/labels/export.csv")
def export_csv(session_id: str, st: State):
    """Transitions CSV (session, t_start, t_end, class, class_id, frame_start, frame_end)."""
    from terrainstudio.labels.export import transitions_csv

    reader = st.reader(session_id)
    store, sid = _store(st), _sid(st, session_id)
    text = transitions_csv(sid, store.transitions(sid), np.asarray(reader.timestamps), store.classes())
    name = sid.replace("/", "_")
    return Response(text, media_type="text/csv", headers={"Content-Disposition": f'attachment; filename="{name}_transitions.csv"'})


@router.get("/api/sessions/{session_id}/labels/export.json")
def export_json(session_id: str, st: State):
    """Transitions JSON (classes, transitions, intervals)."""
    from terrainstudio.labels.export import transitions_json

    reader = st.reader(session_id)
    store, sid = _store(st), _sid(st, session_id)
    state = store.state(sid)
    doc = transitions_json(sid, state.transitions, np.asarray(reader.timestamps), store.classes(), state.version)
    name = sid.replace("/", "_")
    return JSONResponse(doc, headers={"Content-Disposition": f'attachment; filename="{name}_transitions.json"'})


@router.get("/api/sessions/{session_id}/labels/frame_class.npy")
def export_npy(session_id: str, st: State):
    """Per-frame class ``(N,) uint8`` as a .npy file (0 = unlabelled)."""
    from terrainstudio.labels.transitions import frame_classes

    reader = st.reader(session_id)
    store, sid = _store(st), _sid(st, session_id)
    buf = io.BytesIO()
    np.save(buf, frame_classes(store.transitions(sid), reader.n_frames))
    name = sid.replace("/", "_")
    return Response(buf.getvalue(), media_type="application/octet-stream",
                    headers={"Content-Disposition": f'attachment; filename="{name}_frame_class.npy"'})


@router.post("/api/sessions/{session_id}/labels/export")
def export_files(session_id: str, st: State, body: ExportIn = Body(default_factory=ExportIn)):
    """Write the chosen formats into ``<session>/derived/labels`` (the page's Export button):
    ``csv`` / ``json`` / ``npy`` at once (200, ``{written}``); ``png`` / ``all`` run the propagation,
    whose work grows with the run, so they become a job (kind ``export``: 202 with the job, its
    ``result.written`` once done)."""
    from terrainstudio.labels.store import LabelError

    reader = st.reader(session_id)
    _store(st)
    sid = _sid(st, session_id)
    if {"png", "all"} & set(body.formats):
        return JSONResponse(st.workspace.submit_export(sid, body.formats).to_json(), status_code=202)
    try:
        written = st.workspace.export_labels(sid, body.formats, progress=False)
    except LabelError as exc:
        raise HTTPException(400, str(exc)) from None
    st.workspace.notify_changed(sid, "labels")
    root = reader.path
    return {"written": {k: [str(Path(p).relative_to(root)) for p in v] for k, v in written.items()}}


@router.post("/api/sessions/{session_id}/labels/import", response_model=LabelsOut,
             responses={409: {"description": "stale base_version"}, 400: {"description": "bad CSV"}})
def import_csv(session_id: str, st: State, text: str = Body(..., media_type="text/csv"),
               base_version: int = Query(..., ge=0, le=INT64), client_id: str = Query("import", max_length=128),
               check_session: bool = Query(True), replace_with_empty: bool = Query(False)):
    """Replace the transitions by those of a transitions CSV (one undoable edit). Refused (400): a
    CSV without transitions (unless ``replace_with_empty``), negative times, a ``class`` that
    disagrees with its ``class_id``."""
    from terrainstudio.labels.export import parse_transitions_csv, refuse_empty
    from terrainstudio.labels.store import LabelError

    reader = st.reader(session_id)
    store, sid = _store(st), _sid(st, session_id)
    try:
        tr = parse_transitions_csv(text, np.asarray(reader.timestamps), store.classes(), sid if check_session else None)
        refuse_empty(tr, replace_with_empty, "CSV")
    except LabelError as exc:
        return JSONResponse({"detail": str(exc)}, status_code=400)
    return _run_store(lambda: store.replace_transitions(sid, tr, base_version, client_id, op="import"), store, sid, reader, st, client_id)


# ---------------------------------------------------------------- propagation: a job of the workspace's job service
@router.post("/api/sessions/{session_id}/labels/propagate")
def start_propagation(session_id: str, st: State, body: PropagateIn = Body(default_factory=PropagateIn)) -> dict:
    """Start propagating the current transitions to footholds, image masks and the map
    (``<session>/derived/labels``) as a job (kind ``propagate``; while one runs for the session,
    that job is answered). Poll ``GET .../labels/propagate`` or ``GET /api/jobs/{id}``."""
    job = st.workspace.submit_propagation(session_id, radius=body.radius, class_from=body.class_from, use_depth=body.use_depth)
    return job.to_json()


@router.get("/api/sessions/{session_id}/labels/propagate")
def propagation_status(session_id: str, st: State) -> dict:
    """The latest propagation job of this session (404 when none ran in this server)."""
    sid = _sid(st, session_id)
    job = st.jobs.latest("propagate", sid)
    if job is None:
        raise NotFound(f"propagation: no propagation job of session {sid!r} in this server (POST .../labels/propagate first)")
    return job.to_json()


def _hex_rgb(color: str) -> tuple[int, int, int]:
    return int(color[1:3], 16), int(color[3:5], 16), int(color[5:7], 16)


@router.get("/api/sessions/{session_id}/labels/masks")
def masks_status(session_id: str, st: State) -> dict:
    """Which propagated image masks exist (``<session>/derived/labels/masks``): ``available`` and the
    number of masks per camera; the page asks this instead of probing a mask (no 404 per page)."""
    reader = st.reader(session_id)
    root = reader.path / "derived" / "labels" / "masks"
    counts = {cam: (len(list((root / cam).glob("*.png"))) if (root / cam).is_dir() else 0) for cam in reader.cameras}
    return {"available": any(counts.values()), "cameras": counts}


# the overlay's opacity of a labelled pixel: the camera image stays visible under the class colour
OVERLAY_ALPHA = 120


@router.get("/api/sessions/{session_id}/labels/masks/{camera}/{m}")
def get_mask(session_id: str, camera: str, m: int, st: State,
             style: Literal["raw", "overlay"] = Query("overlay")):
    """The propagated mask of image ``m``: ``raw`` = 8-bit class ids, ``overlay`` = RGBA in the
    classes' colours (transparent where unlabelled). 404 before a propagation ran."""
    import cv2

    reader = st.reader(session_id)
    if camera not in reader.cameras:
        raise HTTPException(404, f"camera: expected one of {reader.cameras}, found {camera!r}")
    n = int(len(reader.camera_frames(camera)))
    if not 0 <= m < n:
        raise HTTPException(404, f"m: expected an image index in [0, {n - 1}], found {m}")
    p = reader.path / "derived" / "labels" / "masks" / camera / f"{m:06d}.png"
    if not p.is_file():
        raise HTTPException(404, f"mask {camera}/{m}: none yet (run the propagation first)")
    mask = cv2.imread(str(p), cv2.IMREAD_UNCHANGED)
    if style == "raw":
        return Response(p.read_bytes(), media_type="image/png")
    lut = np.zeros((256, 4), np.uint8)
    for c in _store(st).classes():
        r, g, b = _hex_rgb(c.color)
        lut[c.id] = (b, g, r, OVERLAY_ALPHA)  # cv2 writes BGRA
    ok, png = cv2.imencode(".png", lut[mask])
    return Response(png.tobytes(), media_type="image/png")


@router.get("/api/sessions/{session_id}/labels/map")
def get_label_map(session_id: str, st: State):
    """The world label map of the latest propagation: grid geometry and the ``label`` layer
    (``(H, W)`` uint8 as nested lists, axis 0 = x, axis 1 = y; 0 = unlabelled)."""
    reader = st.reader(session_id)
    p = reader.path / "derived" / "labels" / "label_map.npz"
    if not p.is_file():
        raise HTTPException(404, "label map: none yet (run the propagation first)")
    z = np.load(p)
    return {"resolution": float(z["resolution"]), "center": [float(v) for v in z["center"]],
            "shape": list(z["label"].shape), "label": z["label"].tolist()}
