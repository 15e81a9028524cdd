"""Hold painting API (doc 004): images to paint, durable strokes, undo / redo, masks, truth and IoU,
the proposal grid with its labels, PNG / COCO export and PNG import.

All paths live under ``/api/sessions/{session_id}/holds``; an image is ``{camera}/{m}`` (``m`` = the
camera's image index). Mask bytes are the raw ``(height, width)`` uint8 class map, row-major
(0 none, 1 foot, 2 hand, 3 both), with ``X-Hold-Version``, ``X-Width`` and ``X-Height`` headers.
Strokes carry the exact pixels the painter saw (``bbox`` + ``pixels`` = base64 of the MSB-first
packed bits of the bbox, row-major). A stale undo / redo / import answers 409 with
``current_version``. See docs/HOLDS.md.
"""

from __future__ import annotations

import base64
import binascii
import io
import json
import threading
import zipfile
from typing import Literal

import numpy as np
from fastapi import APIRouter, HTTPException, Query, Request
from fastapi.responses import JSONResponse, Response
from pydantic import BaseModel, Field

from ..deps import State

router = APIRouter(tags=["holds"])
_lock = threading.Lock()
PREFIX = "/api/sessions/{session_id}/holds"


# ----------------------------------------------------------------------------- helpers
def _hold_store(st: State):
    return st.workspace.hold_store  # Unavailable (503) when the label database cannot be opened


def _sid(st: State, session_id: str) -> str:
    return st.canonical_id(session_id)


def _camera(reader, camera: str) -> None:
    if camera not in (reader.cameras or []):
        raise HTTPException(404, f"camera: expected one of {list(reader.cameras or [])}, found {camera!r}")


def _image(reader, camera: str, m: int) -> tuple[int, int]:
    """Checks camera and image index; returns (height, width)."""
    _camera(reader, camera)
    n = len(reader.camera_frames(camera))
    if not 0 <= m < n:
        raise HTTPException(404, f"m: expected an image index of camera {camera!r} in [0, {n - 1}], found {m}")
    info = reader.camera(camera)
    return int(info.height), int(info.width)


def _tilt(reader, camera: str, m: int) -> float | None:
    t = reader.camera_tilt(camera)
    return None if t is None or m >= len(t) else float(t[m])


def _mask_response(mask: np.ndarray, version: int, fmt: str, extra: dict | None = None) -> Response:
    headers = {"X-Hold-Version": str(version), "X-Width": str(mask.shape[1]), "X-Height": str(mask.shape[0]),
               "Cache-Control": "no-store", **(extra or {})}
    if fmt == "raw":
        return Response(np.ascontiguousarray(mask, np.uint8).tobytes(), media_type="application/octet-stream", headers=headers)
    from terrainstudio.labels.holds import class_png_bytes

    return Response(class_png_bytes(mask, color=(fmt == "color")), media_type="image/png", headers=headers)


def _label_errors(fn):
    """Run fn(); map the label store's errors to HTTP (409 conflict, 400 bad edit)."""
    from terrainstudio.labels.store import ConflictError, LabelError

    try:
        return fn()
    except ConflictError as exc:
        return JSONResponse({"detail": str(exc), "current_version": exc.current_version,
                             "base_version": exc.base_version}, status_code=409)
    except (LabelError, ValueError) as exc:
        raise HTTPException(400, str(exc)) from None


def _tell_tabs(st: State, sid: str, camera: str, m: int, client_id: str, answer: dict) -> dict:
    """A committed hold edit goes to every tab of the session: event ``{"type": "holds_changed",
    session_id, camera, m, version, client_id}`` on the tabs' event WebSocket (their painters reload
    that image's mask when they show it). Returns ``answer``."""
    if isinstance(answer, dict) and "version" in answer:
        st.broadcast(sid, {"type": "holds_changed", "session_id": sid, "camera": camera, "m": int(m),
                           "version": int(answer["version"]), "client_id": client_id})
    return answer


def _truth(reader, camera: str, m: int) -> np.ndarray | None:
    t = reader.truth_holds(camera, m)
    return None if t is None else np.asarray(t, dtype=np.uint8)


# ----------------------------------------------------------------------------- models
class StrokeIn(BaseModel):
    """One stroke, sent when the pointer lifts."""

    tool: Literal["brush", "eraser"]
    class_id: int = Field(ge=0, le=3, description="1 foot, 2 hand, 3 both (brush); ignored by the eraser")
    radius: float = Field(gt=0, le=1000, description="brush radius, image px")
    points: list[list[float]] = Field(default_factory=list, max_length=100_000, description="[[x, y], ...] image px")
    bbox: list[int] | None = Field(default=None, min_length=4, max_length=4, description="[x0, y0, w, h] of pixels")
    pixels: str | None = Field(default=None, description="base64 of np.packbits(bits of the bbox, row-major)")
    client_id: str = Field(default="", max_length=128)
    client_stroke_id: str | None = Field(default=None, max_length=128, description="idempotency key")


class VersionIn(BaseModel):
    base_version: int = Field(ge=0, description="the image's version the request was made against")
    client_id: str = Field(default="", max_length=128)


# ----------------------------------------------------------------------------- routes
@router.get(PREFIX)
def holds_overview(session_id: str, st: State) -> dict:
    """Cameras with their images (frames, tilt, depth, truth) and the painted images of the session."""
    reader = st.reader(session_id)
    sid = _sid(st, session_id)
    cams = []
    for name in reader.cameras or []:
        info = reader.camera(name)
        tilt = reader.camera_tilt(name)
        frames = np.asarray(reader.camera_frames(name)).astype(int).tolist()
        truth_cam = ((reader.manifest.get("truth") or {}).get("cameras") or {}).get(name, {})
        cams.append({
            "name": name, "width": int(info.width), "height": int(info.height), "frames": frames,
            "tilt": None if tilt is None else np.asarray(tilt, float).tolist(),
            "has_depth": bool(reader._cam(name).get("depth", False)) if hasattr(reader, "_cam") else True,
            "has_truth": bool(truth_cam.get("holds")),
        })
    return {"session": sid, "cameras": cams, "painted": _hold_store(st).painted_images(sid),
            "classes": {"0": "none", "1": "foot", "2": "hand", "3": "both"},
            "colors": {"1": "#0000ff", "2": "#00ff00", "3": "#ff0000"}}


@router.get(PREFIX + "/{camera}/{m}/image")
def hold_image(session_id: str, camera: str, m: int, st: State,
               view: str = Query("intensity", pattern="^(intensity|depth|rgb)$")):
    """PNG of image m: ``intensity`` (grey, what doc 004 uses), ``depth`` (turbo colours, unknown
    black, range in ``X-Depth-Min`` / ``X-Depth-Max``) or ``rgb``."""
    import cv2

    reader = st.reader(session_id)
    _image(reader, camera, m)
    headers = {"Cache-Control": "private, max-age=3600"}
    if view == "depth":
        d = reader.depth(camera, m)
        if d is None:
            raise HTTPException(404, f"camera {camera!r} has no depth image {m}")
        d = np.asarray(d, np.float32)
        ok = np.isfinite(d) & (d > 0)
        lo = float(np.percentile(d[ok], 1)) if ok.any() else 0.0
        hi = float(np.percentile(d[ok], 99)) if ok.any() else 1.0
        g = np.clip((np.where(ok, d, lo) - lo) / max(hi - lo, 1e-6) * 255, 0, 255).astype(np.uint8)
        img = cv2.applyColorMap(g, cv2.COLORMAP_TURBO)[..., ::-1].copy()
        img[~ok] = 0
        headers.update({"X-Depth-Min": f"{lo:.3f}", "X-Depth-Max": f"{hi:.3f}"})
    else:
        rgb = np.asarray(reader.image(camera, m))
        if view == "intensity":
            from terrainstudio.labels.patches import rgb_to_intensity

            img = np.clip(np.rint(rgb_to_intensity(rgb)), 0, 255).astype(np.uint8)
        else:
            img = rgb
    ok, buf = cv2.imencode(".png", img if img.ndim == 2 else img[..., ::-1], [cv2.IMWRITE_PNG_COMPRESSION, 1])
    return Response(buf.tobytes(), media_type="image/png", headers=headers)


@router.get(PREFIX + "/{camera}/{m}/state")
def hold_state(session_id: str, camera: str, m: int, st: State) -> dict:
    """Version, undo / redo availability, stroke counts, image size, frame and camera tilt."""
    reader = st.reader(session_id)
    H, W = _image(reader, camera, m)
    out = _hold_store(st).state(_sid(st, session_id), camera, m).to_dict()
    tilt = _tilt(reader, camera, m)
    out.update({"width": W, "height": H, "frame": int(np.asarray(reader.camera_frames(camera))[m]),
                "tilt": tilt, "tilt_deg": None if tilt is None else float(np.degrees(tilt)),
                "has_truth": _truth(reader, camera, m) is not None})
    return out


@router.get(PREFIX + "/{camera}/{m}/mask")
def hold_mask(session_id: str, camera: str, m: int, st: State,
              format: str = Query("raw", pattern="^(raw|png|color)$")):
    """The materialised class map: raw bytes (default), grey PNG (values 0..3) or colour PNG."""
    reader = st.reader(session_id)
    H, W = _image(reader, camera, m)
    mask, version = _hold_store(st).mask(_sid(st, session_id), camera, m)
    if mask is None:
        mask = np.zeros((H, W), np.uint8)
    return _mask_response(mask, version, format)


@router.put(PREFIX + "/{camera}/{m}/mask", openapi_extra={"requestBody": {"required": True, "content": {
    "image/png": {"schema": {"type": "string", "format": "binary"}}}}})
async def import_hold_mask(session_id: str, camera: str, m: int, st: State, request: Request,
                           base_version: int = Query(..., ge=0, le=2**62, description="the image's version the mask replaces"),
                           client_id: str = Query("", max_length=128)):
    """Import a PNG mask (grey 0..3 or the blue / green / red colour coding, ``Content-Type:
    image/png``) as one undoable edit; 409 when ``base_version`` is stale."""
    from terrainstudio.labels.holds import read_class_png

    reader = st.reader(session_id)
    H, W = _image(reader, camera, m)
    body = await request.body()
    try:
        mask = read_class_png(body, shape=(H, W), name="request body")
    except ValueError as exc:
        raise HTTPException(400, str(exc)) from None
    hs = _hold_store(st)
    sid = _sid(st, session_id)

    def run():
        v = hs.import_mask(sid, camera, m, mask, base_version=base_version, client_id=client_id)
        return _tell_tabs(st, sid, camera, m, client_id, {"version": v})

    return _label_errors(run)


@router.post(PREFIX + "/{camera}/{m}/strokes")
def add_hold_stroke(session_id: str, camera: str, m: int, body: StrokeIn, st: State):
    """Append a stroke (durable when this answers). Strokes never conflict: they are ordered by
    arrival; ``prev_version`` tells the tab whether someone else painted since its last answer."""
    from terrainstudio.labels.holds import unpack_bits

    reader = st.reader(session_id)
    H, W = _image(reader, camera, m)
    bits = None
    bbox = None
    if body.pixels is not None:
        if body.bbox is None:
            raise HTTPException(400, "bbox: expected [x0, y0, w, h] with pixels, found none")
        try:
            raw = base64.b64decode(body.pixels, validate=True)
        except (binascii.Error, ValueError):
            raise HTTPException(400, "pixels: expected base64 of the packed stroke bits, found invalid base64") from None
        x0, y0, w, h = body.bbox
        if w < 0 or h < 0 or w * h > H * W:
            raise HTTPException(400, f"bbox: expected a box inside the {W} x {H} image, found {body.bbox}")
        try:
            bits = unpack_bits(raw, w, h)
        except ValueError as exc:
            raise HTTPException(400, str(exc)) from None
        bbox = tuple(body.bbox)
    hs = _hold_store(st)
    sid = _sid(st, session_id)

    def run():
        r = hs.add_stroke(sid, camera, m, (H, W), tool=body.tool, class_id=body.class_id, radius=body.radius,
                          points=body.points or None, bbox=bbox, bits=bits, client_id=body.client_id,
                          client_stroke_id=body.client_stroke_id)
        out = {"stroke_id": r.stroke_id, "version": r.version, "prev_version": r.prev_version, "duplicate": r.duplicate}
        return out if r.duplicate else _tell_tabs(st, sid, camera, m, body.client_id, out)

    return _label_errors(run)


@router.get(PREFIX + "/{camera}/{m}/strokes")
def list_hold_strokes(session_id: str, camera: str, m: int, st: State) -> dict:
    """The stroke log of the image (metadata; pixels as base64 packed bits)."""
    from terrainstudio.labels.holds import pack_bits

    reader = st.reader(session_id)
    _image(reader, camera, m)
    out = []
    for s in _hold_store(st).strokes(_sid(st, session_id), camera, m):
        d = {"id": s.id, "version": s.version, "created_at": s.created_at, "client_id": s.client_id, "tool": s.tool,
             "class_id": s.class_id, "radius": s.radius, "points": s.points, "bbox": list(s.bbox), "active": s.active}
        if s.tool != "import":
            d["pixels"] = base64.b64encode(pack_bits(s.pixels)).decode("ascii")
        out.append(d)
    return {"strokes": out}


def _undo_redo(session_id: str, camera: str, m: int, body: VersionIn, st: State, direction: str):
    reader = st.reader(session_id)
    _image(reader, camera, m)
    hs = _hold_store(st)
    sid = _sid(st, session_id)
    fn = hs.undo if direction == "undo" else hs.redo
    return _label_errors(lambda: _tell_tabs(st, sid, camera, m, body.client_id,
                                            fn(sid, camera, m, body.base_version, body.client_id).to_dict()))


@router.post(PREFIX + "/{camera}/{m}/undo")
def undo_hold_stroke(session_id: str, camera: str, m: int, body: VersionIn, st: State):
    """Undo the latest active stroke; 409 when ``base_version`` is stale."""
    return _undo_redo(session_id, camera, m, body, st, "undo")


@router.post(PREFIX + "/{camera}/{m}/redo")
def redo_hold_stroke(session_id: str, camera: str, m: int, body: VersionIn, st: State):
    """Redo the most recently undone stroke; 409 when ``base_version`` is stale."""
    return _undo_redo(session_id, camera, m, body, st, "redo")


@router.get(PREFIX + "/{camera}/{m}/truth")
def hold_truth(session_id: str, camera: str, m: int, st: State,
               format: str = Query("raw", pattern="^(raw|png|color)$")):
    """The true hold class map of a simulated image (404 when the session has none)."""
    reader = st.reader(session_id)
    _image(reader, camera, m)
    t = _truth(reader, camera, m)
    if t is None:
        raise HTTPException(404, f"camera {camera!r} image {m}: the session has no true hold mask")
    return _mask_response(t, 0, format)


@router.get(PREFIX + "/{camera}/{m}/compare")
def hold_compare(session_id: str, camera: str, m: int, st: State) -> dict:
    """IoU of the painted mask against the true holds per class (foot, hand, both) and per usable
    group (foot-or-both, hand-or-both, any); None where both are empty."""
    from terrainstudio.labels.holds import iou_per_class

    reader = st.reader(session_id)
    H, W = _image(reader, camera, m)
    t = _truth(reader, camera, m)
    if t is None:
        raise HTTPException(404, f"camera {camera!r} image {m}: the session has no true hold mask")
    mask, version = _hold_store(st).mask(_sid(st, session_id), camera, m)
    if mask is None:
        mask = np.zeros((H, W), np.uint8)
    counts = {name: {"painted": int((mask == k).sum()), "truth": int((t == k).sum())}
              for k, name in ((1, "foot"), (2, "hand"), (3, "both"))}
    return {"version": version, "iou": iou_per_class(mask, t), "pixels": counts}


@router.get(PREFIX + "/{camera}/{m}/proposal")
def hold_proposal(session_id: str, camera: str, m: int, st: State,
                  source: str = Query("painted", pattern="^(painted|truth)$")) -> dict:
    """Doc 004 region proposal of the image (14 x 19 vertices, patch sizes from depth) with each
    patch's foot / hand label and target from the painted (or true) mask."""
    from terrainstudio.labels.patches import proposal_summary

    reader = st.reader(session_id)
    H, W = _image(reader, camera, m)
    d = reader.depth(camera, m)
    if d is None:
        raise HTTPException(404, f"camera {camera!r} has no depth image {m}: the proposal needs depth")
    if source == "truth":
        mask = _truth(reader, camera, m)
        if mask is None:
            raise HTTPException(404, f"camera {camera!r} image {m}: the session has no true hold mask")
        version = 0
    else:
        mask, version = _hold_store(st).mask(_sid(st, session_id), camera, m)
        if mask is None:
            mask = np.zeros((H, W), np.uint8)
    try:
        out = proposal_summary(np.asarray(d), mask)
    except ValueError as exc:
        raise HTTPException(422, str(exc)) from None
    out["version"] = version
    return out


def _export_items(st: State, session_id: str) -> tuple[str, list[dict]]:
    reader = st.reader(session_id)
    sid = _sid(st, session_id)
    hs = _hold_store(st)
    items = []
    for row in hs.painted_images(sid):
        mask, version = hs.mask(sid, row["camera"], row["image"])
        frames = np.asarray(reader.camera_frames(row["camera"]))
        items.append({"camera": row["camera"], "image": int(row["image"]), "mask": mask, "session": sid,
                      "version": version, "frame": int(frames[row["image"]]) if row["image"] < len(frames) else None,
                      "tilt": _tilt(reader, row["camera"], int(row["image"]))})
    return sid, items


@router.get(PREFIX + "/export/coco")
def export_coco(session_id: str, st: State):
    """COCO JSON of every painted image: one annotation per connected component per class, with a
    compressed RLE made by pycocotools (decodes to exactly the painted mask)."""
    from terrainstudio.labels.holds_coco import masks_to_coco

    sid, items = _export_items(st, session_id)
    coco = masks_to_coco(items, info={"session": sid})
    name = sid.replace("/", "_")
    return Response(json.dumps(coco), media_type="application/json",
                    headers={"Content-Disposition": f'attachment; filename="{name}_holds_coco.json"'})


@router.get(PREFIX + "/export/masks.zip")
def export_masks_zip(session_id: str, st: State):
    """A zip of grey PNG class maps ``<camera>/<m:06d>.png`` (+ ``_color.png`` previews) and the COCO JSON."""
    from terrainstudio.labels.holds import class_png_bytes
    from terrainstudio.labels.holds_coco import mask_file_name, masks_to_coco

    sid, items = _export_items(st, session_id)
    buf = io.BytesIO()
    with zipfile.ZipFile(buf, "w", zipfile.ZIP_DEFLATED) as z:
        for it in items:
            fn = mask_file_name(it["camera"], it["image"])
            z.writestr(fn, class_png_bytes(it["mask"]))
            z.writestr(fn[:-4] + "_color.png", class_png_bytes(it["mask"], color=True))
        z.writestr("holds_coco.json", json.dumps(masks_to_coco(items, info={"session": sid})))
    name = sid.replace("/", "_")
    return Response(buf.getvalue(), media_type="application/zip",
                    headers={"Content-Disposition": f'attachment; filename="{name}_holds.zip"'})
