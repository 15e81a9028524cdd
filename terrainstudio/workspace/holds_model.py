"""The workspace side of the doc 004 hold models (issue 15): prediction on one image for the paint
panel, acceptance of predictions as painted labels, prediction of a whole run as a job, the
per-image status, the sec. IV route plan and training from painted images as a job.

Job kinds (registered by :func:`holds_job_kinds` in ``Workspace._job_kinds``):

* ``predict_holds`` (lane ``compute``): every image of a camera; the results go to
  ``<session>/derived/holds_model/<model>/<version>/<camera>.npz`` (the run's image status reads them);
* ``train_holds`` (lane ``compute``): train a hold model on the painted images of sessions; the
  model goes to ``<data folder>/models/<name>`` (its card records the label-store version of every
  mask it learned from) and appears in the paint panel's model list.
"""

from __future__ import annotations

import threading
from pathlib import Path

import numpy as np

from .errors import InvalidRequest, NotFound
from .jobs import JobContext, JobKind

__all__ = ["holds_job_kinds", "hold_models", "resolve_hold_model", "predict_holds_image", "accept_predictions",
           "submit_run_prediction", "image_status", "submit_hold_training", "plan_route_image"]

APP_MODELS_DIR = "models"
DERIVED = "holds_model"
_CACHE: dict = {}
_LOCK = threading.Lock()


def _shipped_models_dir() -> Path:
    return Path(__file__).resolve().parents[2] / "models"


def hold_models(ws) -> list[dict]:
    """Hold checkpoints: the shipped ones (``models/``) and those trained in this data folder."""
    import json

    out = []
    for root, origin in ((_shipped_models_dir(), "shipped"), (ws.data_dir / APP_MODELS_DIR, "data")):
        if not root.is_dir():
            continue
        for d in sorted(root.iterdir()):
            try:
                card = json.loads((d / "card.json").read_text())
            except (OSError, ValueError):
                continue
            if card.get("task") != "holds":
                continue
            out.append({"name": d.name, "method": card.get("method"), "version": str(card.get("weights_sha256", ""))[:12],
                        "origin": origin, "path": str(d), "metrics": {k: v for k, v in (card.get("metrics") or {}).items()
                                                                      if isinstance(v, (int, float))}})
    return out


def resolve_hold_model(ws, name: str | None):
    """``(model, card, entry)`` of a hold model by name (default: the shipped CNN ``holds_cnn``, else
    the first). NotFound for an unknown name, InvalidRequest for a checkpoint that does not load
    (corrupted weights, a card that is not a hold model's)."""
    from terrainstudio.learn.holds.predict import load_hold_model

    models = hold_models(ws)
    if not models:
        raise NotFound("model: no hold model found (models/ or <data folder>/models/)")
    if name is None:
        entry = next((m for m in models if m["name"] == "holds_cnn"), models[0])
    else:
        entry = next((m for m in models if m["name"] == name), None)
        if entry is None:
            raise NotFound(f"model: expected one of {[m['name'] for m in models]}, found {name!r}")
    key = (entry["path"], entry["version"])
    with _LOCK:
        hit = _CACHE.get(key)
    if hit is None:
        try:
            model, card = load_hold_model(entry["path"])
        except ValueError as e:
            raise InvalidRequest(f"model {entry['name']}: {e}") from e
        hit = (model, card)
        with _LOCK:
            _CACHE[key] = hit
    return hit[0], hit[1], entry


def _image_inputs(reader, camera: str, m: int):
    if camera not in (reader.cameras or []):
        raise NotFound(f"camera: expected one of {list(reader.cameras or [])}, found {camera!r}")
    n = len(reader.camera_frames(camera))
    if not 0 <= m < n:
        raise NotFound(f"m: expected an image index of camera {camera!r} in [0, {n - 1}], found {m}")
    info = reader.camera(camera)
    if not info.has_depth:
        raise InvalidRequest(f"session {reader.name!r} camera {camera!r}: hold prediction needs a depth image "
                             "(doc 004 region proposal), and this camera recorded none")
    depth = reader.depth(camera, m)
    if depth is None:
        raise InvalidRequest(f"camera {camera!r} image {m}: hold prediction needs a depth image, found none")
    rgb = reader.image(camera, m)
    t = reader.camera_tilt(camera)
    if t is not None and m < len(t):
        tilt = float(t[m])
    else:  # the tilt from the camera pose: elevation of the optical axis (z of the optical frame)
        T = np.asarray(reader.camera_pose(camera, m))
        tilt = float(np.arcsin(np.clip(T[2, 2], -1, 1)))
    return rgb, depth, tilt


def _predict(ws, session_id: str, camera: str, m: int, model_name: str | None):
    from terrainstudio.learn.holds.predict import predict_image

    reader = ws.reader(session_id)
    rgb, depth, tilt = _image_inputs(reader, camera, m)
    model, card, entry = resolve_hold_model(ws, model_name)
    try:
        pred = predict_image(model, card, rgb, depth, tilt)
    except ValueError as e:  # an image of another size than its depth, an image smaller than the grid
        raise InvalidRequest(f"camera {camera!r} image {m}: {e}") from e
    return pred, entry, tilt, depth.shape


def predict_holds_image(ws, session_id: str, camera: str, m: int, model_name: str | None = None) -> dict:
    """Predictions of one image for the paint panel: per patch with depth its centre, size, p_f, p_h,
    the regressed foot / hand positions (image px) and whether the painted mask labels the patch a
    foot- / handhold (doc 004 sec. III-C rule), so the panel draws true positives as dots and false
    positives as crosses at any threshold."""
    from terrainstudio.labels.patches import PatchConfig, label_patches, propose_regions

    sid = ws.canonical_id(session_id)
    pred, entry, tilt, shape = _predict(ws, sid, camera, m, model_name)
    mask, version = ws.hold_store.mask(sid, camera, m)
    if mask is not None and mask.shape != tuple(shape):
        raise InvalidRequest(f"mask: the painted mask is {mask.shape[1]} x {mask.shape[0]} px, the image "
                             f"{shape[1]} x {shape[0]}")
    painted = mask is not None and bool(mask.any())
    lab = label_patches(mask if mask is not None else np.zeros(shape, np.uint8),
                        propose_regions(ws.reader(sid).depth(camera, m), PatchConfig()))
    ok = np.nonzero(pred["depth_valid"])[0]
    r4 = lambda a: np.round(np.asarray(a, float), 4).tolist()  # noqa: E731
    return {"model": entry["name"], "version": entry["version"], "method": entry["method"], "tilt": tilt,
            "mask_version": version, "painted": painted, "n": int(ok.size),
            "center": pred["centers"][ok].tolist(), "size": pred["size"][ok].tolist(),
            "p_foot": r4(pred["prob"][ok, 0]), "p_hand": r4(pred["prob"][ok, 1]),
            "foot_xy": r4(pred["foot_xy"][ok]), "hand_xy": r4(pred["hand_xy"][ok]),
            "label_foot": lab.foot[ok].tolist(), "label_hand": lab.hand[ok].tolist()}


def accepted_mask(mask: np.ndarray, pred: dict, threshold: float, radius_fraction: float = 0.12,
                  min_radius: float = 3.0) -> np.ndarray:
    """The painted mask with a disc at every prediction above ``threshold``: foot discs class 1 at
    the foot positions, hand discs class 2 at the hand positions, 3 where they overlap; radius
    ``max(min_radius, radius_fraction * patch side)``. Only unpainted pixels change (a painter's
    labels win)."""
    H, W = mask.shape
    add = np.zeros((H, W), np.uint8)
    yy, xx = np.mgrid[0:H, 0:W]
    for k, key in ((0, "foot_xy"), (1, "hand_xy")):
        for i in np.nonzero(pred["prob"][:, k] >= threshold)[0]:
            x, y = pred[key][i]
            r = max(min_radius, radius_fraction * float(pred["size"][i]))
            x0, x1 = int(max(0, np.floor(x - r))), int(min(W, np.ceil(x + r) + 1))
            y0, y1 = int(max(0, np.floor(y - r))), int(min(H, np.ceil(y + r) + 1))
            if x0 >= x1 or y0 >= y1:
                continue
            sub = (xx[y0:y1, x0:x1] + 0.5 - x) ** 2 + (yy[y0:y1, x0:x1] + 0.5 - y) ** 2 <= r * r
            add[y0:y1, x0:x1] |= np.where(sub, k + 1, 0).astype(np.uint8)
    out = mask.copy()
    free = out == 0
    out[free] = add[free]
    return out


def accept_predictions(ws, session_id: str, camera: str, m: int, model_name: str | None, threshold: float,
                       base_version: int | None) -> dict:
    """Turn the predictions above ``threshold`` into painted labels: ONE undoable edit of the image's
    mask (an ``import`` stroke whose client id is ``model:<name>@<version>``, so the stroke log
    records which model painted it). ConflictError (409) when ``base_version`` is stale."""
    if not 0.0 < float(threshold) < 1.0:
        raise InvalidRequest(f"threshold: expected a probability in (0, 1), found {threshold}")
    sid = ws.canonical_id(session_id)
    pred, entry, _tilt, shape = _predict(ws, sid, camera, m, model_name)
    hs = ws.hold_store
    mask, _version = hs.mask(sid, camera, m)
    mask = np.zeros(shape, np.uint8) if mask is None else mask
    new = accepted_mask(mask, pred, float(threshold))
    n_foot = int((pred["prob"][:, 0] >= threshold).sum())
    n_hand = int((pred["prob"][:, 1] >= threshold).sum())
    version = hs.import_mask(sid, camera, m, new, base_version=base_version,
                             client_id=f"model:{entry['name']}@{entry['version']}")
    ws.notify_changed(sid, "holds")
    return {"version": version, "model": entry["name"], "model_version": entry["version"], "threshold": threshold,
            "accepted_foot": n_foot, "accepted_hand": n_hand, "changed_pixels": int((new != mask).sum())}


# ---------------------------------------------------------------- a whole run
def _run_dir(ws, sid: str, entry: dict) -> Path:
    return ws.sessions.path(sid) / "derived" / DERIVED / entry["name"] / entry["version"]


def submit_run_prediction(ws, session_id: str, camera: str, model_name: str | None = None):
    """Predict every image of ``camera`` as a ``predict_holds`` job."""
    sid = ws.canonical_id(session_id)
    reader = ws.reader(sid)
    if camera not in (reader.cameras or []):
        raise NotFound(f"camera: expected one of {list(reader.cameras or [])}, found {camera!r}")
    if not reader.camera(camera).has_depth:
        raise InvalidRequest(f"session {reader.name!r} camera {camera!r}: hold prediction needs depth images, found none")
    _, _, entry = resolve_hold_model(ws, model_name)
    return ws.jobs.submit("predict_holds", session_id=sid, params={"camera": camera, "model": entry["name"]})


def _run_predict(ws, ctx: JobContext, params: dict) -> dict:
    sid, camera = ctx.job.session_id, params["camera"]
    n = len(ws.reader(sid).camera_frames(camera))
    probs, foot, hand, valid = [], [], [], []
    entry = None
    for m in range(n):
        ctx.check_cancelled()
        pred, entry, _t, _s = _predict(ws, sid, camera, m, params["model"])
        probs.append(pred["prob"].astype(np.float32))
        foot.append(pred["foot_xy"].astype(np.float32))
        hand.append(pred["hand_xy"].astype(np.float32))
        valid.append(pred["depth_valid"])
        ctx.progress("predicting holds", m + 1, n)
    out = _run_dir(ws, sid, entry)
    out.mkdir(parents=True, exist_ok=True)
    tmp = out / f".{camera}.npz"
    with open(tmp, "wb") as f:
        np.savez(f, prob=np.stack(probs), foot_xy=np.stack(foot), hand_xy=np.stack(hand), depth_valid=np.stack(valid))
    tmp.replace(out / f"{camera}.npz")
    return {"images": n, "model": entry["name"], "version": entry["version"], "path": str(out / f"{camera}.npz"),
            "foot_holds": int((np.stack(probs)[..., 0] >= 0.5).sum()), "hand_holds": int((np.stack(probs)[..., 1] >= 0.5).sum())}


def image_status(ws, session_id: str, camera: str) -> dict:
    """Per image of ``camera``: ``painted`` (a mask with labels in the store), ``predicted`` (only
    predictions of a run job, any model) or ``untouched``."""
    sid = ws.canonical_id(session_id)
    reader = ws.reader(sid)
    if camera not in (reader.cameras or []):
        raise NotFound(f"camera: expected one of {list(reader.cameras or [])}, found {camera!r}")
    n = len(reader.camera_frames(camera))
    painted = {int(r["image"]) for r in ws.hold_store.painted_images(sid) if r["camera"] == camera}
    predicted: dict[int, list[str]] = {}
    root = ws.sessions.path(sid) / "derived" / DERIVED
    if root.is_dir():
        for f in sorted(root.glob(f"*/*/{camera}.npz")):
            try:
                k = int(np.load(f)["prob"].shape[0])
            except (OSError, ValueError, KeyError):
                continue
            for m in range(min(k, n)):
                predicted.setdefault(m, []).append(f.parent.parent.name)
    status = ["painted" if m in painted else "predicted" if m in predicted else "untouched" for m in range(n)]
    return {"camera": camera, "status": status, "models": {str(m): v for m, v in predicted.items()},
            "counts": {s: status.count(s) for s in ("painted", "predicted", "untouched")}}


# ---------------------------------------------------------------- training from the app
def submit_hold_training(ws, session_ids: list[str], name: str, method: str = "cnn", max_steps: int = 300,
                         seed: int = 0):
    """Train a hold model on the painted images of ``session_ids`` as a ``train_holds`` job; the model
    goes to ``<data folder>/models/<name>``."""
    from terrainstudio.learn.holds.train import METHODS

    if method not in METHODS:
        raise InvalidRequest(f"method: expected one of {list(METHODS)}, found {method!r}")
    if not name or not all(c.isalnum() or c in "-_." for c in name) or name.startswith("."):
        raise InvalidRequest(f"name: expected letters, digits, '-', '_' or '.', found {name!r}")
    sids = [ws.canonical_id(s) for s in session_ids]
    if not sids:
        raise InvalidRequest("sessions: expected at least one session, found none")
    for s in sids:
        if not any(True for _ in ws.hold_store.painted_images(s)):
            raise InvalidRequest(f"session {s!r}: expected painted hold masks to train on, found none")
    return ws.jobs.submit("train_holds", params={"sessions": sids, "name": name, "method": method,
                                                 "max_steps": int(max_steps), "seed": int(seed)})


def _run_train(ws, ctx: JobContext, params: dict) -> dict:
    from terrainstudio.learn.holds.train import HoldsOptions, train_holds
    from terrainstudio.learn.trainer import TrainConfig

    hs = ws.hold_store
    paths, images, versions = [], {}, {}
    for s in params["sessions"]:
        p = ws.sessions.path(s)
        paths.append(p)
        rows = list(hs.painted_images(s))
        images[p.name] = {int(r["image"]) for r in rows}
        versions[s] = {f"{r['camera']}/{r['image']}": int(hs.state(s, r["camera"], int(r["image"])).version) for r in rows}
    out = ws.data_dir / APP_MODELS_DIR / params["name"]
    # standardised inputs (--standardize): without them a short run learns from the intensity alone
    opts = HoldsOptions(method=params["method"], source="painted", epoch_size=1024, val_every=4, standardize=True)
    cfg = TrainConfig(out_dir=out, epochs=1000, batch_size=32, lr=1e-3, threads=1, max_steps=params["max_steps"],
                      seed=params["seed"], progress=False, keep_last=False, select_metric="val_f1", select_mode="max")
    if len(paths) > 1 and len({p.parent for p in paths}) > 1:
        raise InvalidRequest("sessions: expected sessions of this data folder")

    def on_progress(stage, done, total):
        ctx.progress(stage, done, total)

    d, card = train_holds(paths, opts, cfg, on_progress=on_progress, should_stop=ctx.cancel_event.is_set,
                          hold_store=hs, images=images, store_versions=versions)
    return {"out": str(d), "name": params["name"], "method": card.method, "version": card.weights_sha256[:12],
            "metrics": {k: v for k, v in card.metrics.items() if isinstance(v, (int, float))}}


# ---------------------------------------------------------------- route planning (doc 004 sec. IV)
def plan_route_image(ws, session_id: str, camera: str, m: int, model_name: str | None = None,
                     threshold: float = 0.5) -> dict:
    """The sec. IV coarse route on one image (:func:`terrainstudio.learn.holds.route.plan_route`)."""
    from terrainstudio.learn.holds.route import plan_route

    sid = ws.canonical_id(session_id)
    reader = ws.reader(sid)
    pred, entry, tilt, _shape = _predict(ws, sid, camera, m, model_name)
    depth = reader.depth(camera, m)
    info = reader.camera(camera)
    res = plan_route(pred, depth, np.asarray(info.K), tilt, threshold=threshold)
    res.update({"model": entry["name"], "version": entry["version"]})
    if res["found"]:  # the path and the footholds in the map frame (recorded pose x camera extrinsics)
        from terrainstudio.core import pose_to_matrix

        frame = int(reader.camera_frames(camera)[m])
        T = pose_to_matrix(np.asarray(reader.poses[frame], float)) @ np.asarray(reader.camera_pose(camera, m), float)
        to_world = lambda P: _level_to_optical(np.asarray(P, float).reshape(-1, 3), tilt) @ T[:3, :3].T + T[:3, 3]  # noqa: E731
        Hx = np.array([h["xyz"] for h in res["holds"]]).reshape(-1, 3)
        res["path_world"] = np.round(to_world(res["path_xyz"]), 3).tolist()
        for limbs, key in (((0, 1), "front_world"), ((2, 3), "rear_world")):
            ids = sorted({s["hold"] for s in res["steps"] if s["limb"] in limbs})
            res[key] = np.round(to_world(Hx[ids]), 3).tolist() if ids else []
    return res


def _level_to_optical(P: np.ndarray, tilt: float) -> np.ndarray:
    """Inverse of :func:`terrainstudio.learn.holds.route.backproject`'s frame change: (N, 3) points
    (forward, left, up; camera pitched up by ``tilt``) -> the optical frame (x right, y down, z forward)."""
    c, s = np.cos(tilt), np.sin(tilt)
    return np.stack([-P[:, 1], s * P[:, 0] - c * P[:, 2], c * P[:, 0] + s * P[:, 2]], 1)


def holds_job_kinds(ws) -> list[JobKind]:
    """The job kinds of this module, bound to ``ws``."""
    return [
        JobKind("predict_holds", lambda ctx, p: _run_predict(ws, ctx, p), lane="compute",
                title=lambda p: f"predict holds ({p.get('model')}, {p.get('camera')})",
                on_done=lambda j: ws.notify_changed(j.session_id, "holds")),
        JobKind("train_holds", lambda ctx, p: _run_train(ws, ctx, p), lane="compute",
                title=lambda p: f"train hold model {p.get('name')}"),
    ]
