"""The workspace side of doc 001 (issue 16): training as a job, the ground reaction score, image
predictions for the camera panel, the cost grid and path planning.

Job kinds (registered by :func:`terrain_job_kinds` in ``Workspace._job_kinds``):

* ``train_terrain`` (lane ``compute``): train a terrain model. From the app
  (:func:`submit_app_training`) the job first propagates each chosen session's *current*
  transitions (with foothold index masks) and computes its ground reaction score, then trains;
  the card records the label-store version of every session. The model is written to
  ``<data folder>/models/<name>`` and appears in the camera panel's model list;
* ``ground_reaction``: the session's ground reaction score (``derived/terrain/ground_reaction.npz``);
* ``terrain_costmap`` (lane ``compute``): the sec. III-E cost grid of a session from a model's
  predictions (``derived/terrain/costmap/<model>/costmap.npz``).
"""

from __future__ import annotations

import hashlib

import threading
import time
from pathlib import Path

import numpy as np

from .errors import InvalidRequest, NotFound
from .jobs import JobContext, JobKind

__all__ = [
    "terrain_job_kinds",
    "submit_terrain_training",
    "submit_app_training",
    "terrain_models",
    "resolve_terrain_model",
    "predict_image",
    "submit_ground_reaction",
    "ground_reaction_signal",
    "submit_costmap",
    "load_costmap",
    "plan_path",
    "terrain_status",
]

_MODEL_CACHE: dict = {}
_LOCK = threading.Lock()


# ---------------------------------------------------------------- models
def terrain_models(ws) -> list[dict]:
    """Terrain checkpoints: the shipped ones (``models/``) and those trained in this data folder."""
    from terrainstudio.learn.checkpoint import read_card

    from .training import checkpoint_dirs

    out = []
    for d, origin in checkpoint_dirs(ws):
        try:
            card = read_card(d)
        except ValueError:
            continue
        if card.task != "terrain":
            continue
        out.append({"id": f"{origin}:{d.name}", "name": d.name, "origin": origin, "path": str(d),
                    "method": card.method, "classes": card.extra.get("class_names", []),
                    "metrics": {k: v for k, v in card.metrics.items() if k.startswith("val_")},
                    "label_version": card.extra.get("label_version"), "created": card.created})
    return out


def resolve_terrain_model(ws, model_id: str | None) -> dict:
    models = terrain_models(ws)
    if not models:
        raise NotFound("no terrain model: train one (train terrain model) or ship one in models/")
    if not model_id:
        return models[0]
    for m in models:
        if model_id in (m["id"], m["name"]):
            return m
    raise NotFound(f"terrain model: expected one of {[m['id'] for m in models]}, found {model_id!r}")


def _load(path: str):
    from terrainstudio.learn.terrain.evaluate import load_terrain_model

    key = (path, (Path(path) / "model.safetensors").stat().st_mtime_ns)
    with _LOCK:
        if key not in _MODEL_CACHE:
            if len(_MODEL_CACHE) > 4:
                _MODEL_CACHE.clear()
            _MODEL_CACHE[key] = load_terrain_model(path)
        return _MODEL_CACHE[key]


def terrain_status(ws, session_id: str) -> dict:
    """What the terrain panel can show for a session (clear messages where it cannot)."""
    sid = ws.canonical_id(session_id)
    r = ws.reader(sid)
    msgs = []
    has_images = bool(r.cameras) and any(len(r.camera_frames(c)) for c in r.cameras)
    has_forces = r.foot_force is not None
    if not has_images:
        msgs.append("this session has no camera images: no terrain class / score overlay and no cost grid")
    if not has_forces:
        msgs.append("this session records no foot force signals: no ground reaction score (a legged robot "
                    "with force-torque sensors on its feet is needed)")
    grs = ground_reaction_signal(ws, sid)
    return {"session_id": sid, "has_images": has_images, "has_forces": has_forces, "messages": msgs,
            "cameras": list(r.cameras), "models": terrain_models(ws), "ground_reaction": grs is not None,
            "costmaps": sorted(p.parent.name for p in (r.path / "derived" / "terrain" / "costmap").glob("*/costmap.npz"))}


def predict_image(ws, session_id: str, camera: str, m: int, model_id: str | None) -> dict:
    """Prediction of a model on image ``m``: ``{"cls": (h, w) label id, "prob", "score", "sigma",
    "model": info, "class_ids", "class_names"}`` at the image's recorded size."""
    import cv2

    from terrainstudio.learn.terrain.evaluate import predict_images

    sid = ws.canonical_id(session_id)
    r = ws.reader(sid)
    if camera not in r.cameras:
        raise NotFound(f"camera: expected one of {list(r.cameras)}, found {camera!r}")
    n = len(r.camera_frames(camera))
    if not 0 <= m < n:
        raise NotFound(f"image: expected 0..{n - 1}, found {m}")
    info = resolve_terrain_model(ws, model_id)
    model, card = _load(info["path"])
    rgb = r.image(camera, m)
    h, w = rgb.shape[:2]
    size = tuple(card.extra["image_size"])
    x = cv2.resize(rgb, size, interpolation=cv2.INTER_AREA) if (w, h) != size else rgb
    p = predict_images(model, x[None])
    ids = np.asarray(card.extra["class_ids"], np.int64)
    out = {}
    for k in ("cls", "prob", "score", "sigma"):
        a = p[k][0]
        interp = cv2.INTER_NEAREST if k == "cls" else cv2.INTER_LINEAR
        a = cv2.resize(a.astype(np.float32), (w, h), interpolation=interp) if (w, h) != size else a
        out[k] = a
    out["cls"] = ids[np.asarray(out["cls"]).astype(np.int64)]
    out.update(model=info, class_ids=ids.tolist(), class_names=card.extra["class_names"])
    return out


# ---------------------------------------------------------------- training
def submit_terrain_training(ws, sessions, options, config, task=None, prepare: dict | None = None):
    """Queue training a terrain model (kind ``train_terrain``). ``prepare``: ``{session path:
    label-store session id}`` to propagate the current transitions first (the app's loop)."""
    out = Path(config.out_dir)
    params = {"task": "terrain", "out": str(out), "sessions": [str(p) for p in sessions],
              "prepare": sorted(prepare or {})}
    return ws.jobs.submit("train_terrain", None, params, payload=(list(sessions), options, config, task, prepare or {}),
                          title=f"train terrain -> {out.name}")


def submit_app_training(ws, session_ids: list[str], name: str | None = None, max_steps: int = 200,
                        val_session: str | None = None):
    """"Train terrain model" from the app: the chosen sessions' current transitions -> propagate ->
    ground reaction score -> train (a job of kind ``train_terrain``); the model goes to
    ``<data folder>/models/<name>``."""
    from terrainstudio.learn.terrain.train import TerrainOptions
    from terrainstudio.learn.trainer import TrainConfig

    if not session_ids:
        raise InvalidRequest("sessions: expected at least one session to train on")
    sids = [ws.canonical_id(s) for s in session_ids]
    store = ws.label_store
    for sid in sids:
        r = ws.reader(sid)
        if not r.cameras:
            raise InvalidRequest(f"session {sid!r} has no camera images to train on")
        if not store.state(sid).transitions:
            raise InvalidRequest(f"session {sid!r} has no terrain transitions: mark them first")
    vocab = store.classes()
    name = name or time.strftime("terrain_%Y%m%d_%H%M%S", time.gmtime())
    if not name.replace("_", "").replace("-", "").isalnum():
        raise InvalidRequest(f"name: expected letters, digits, '_' or '-', found {name!r}")
    paths = [str(ws.reader(s).path) for s in sids]
    val = [str(ws.reader(ws.canonical_id(val_session)).path)] if val_session else None
    opts = TerrainOptions(class_ids=[c.id for c in vocab], class_names=[c.name for c in vocab], val_sessions=val,
                          label_version={sid: store.state(sid).version for sid in sids})
    from .training import APP_MODELS_DIR

    cfg = TrainConfig(out_dir=ws.data_dir / APP_MODELS_DIR / name, epochs=1000, max_steps=max_steps, batch_size=8, lr=2e-3,
                      threads=1, progress=False, keep_last=False,
                      select_metric="val_mean_acc" if val else "train_loss", select_mode="max" if val else "min")
    return submit_terrain_training(ws, paths, opts, cfg, prepare=dict(zip(paths, sids)))


def _run_train(ws, ctx: JobContext, params: dict) -> dict:
    from terrainstudio.learn.terrain.dataset import prepare_weak_labels
    from terrainstudio.learn.terrain.train import TerrainTask

    from .training import train_in_job

    sessions, options, config, task, prepare = ctx.job.payload
    if prepare:
        names = {c.id: c.name for c in ws.label_store.classes()}
        for i, (path, sid) in enumerate(prepare.items()):
            ctx.check_cancelled()
            ctx.progress(f"labels of {sid}", i, len(prepare))
            prepare_weak_labels(path, ws.label_store.state(sid).transitions, class_names=names)
    return train_in_job(ctx, task or TerrainTask(sessions, options, seed=config.seed), config)


# ---------------------------------------------------------------- ground reaction score
def submit_ground_reaction(ws, session_id: str):
    sid = ws.canonical_id(session_id)
    r = ws.reader(sid)
    if r.foot_force is None:
        raise InvalidRequest(f"session {sid!r} records no foot force signals: the ground reaction score needs "
                             "force-torque sensors on the feet")
    return ws.jobs.submit("ground_reaction", sid, {}, title=f"ground reaction score of {sid}")


def _run_grs(ws, ctx: JobContext, params: dict) -> dict:
    from terrainstudio.learn.terrain.ground_reaction import ground_reaction_score, separation_report, stance_truth_class

    r = ws.reader(ctx.job.session_id)
    res = ground_reaction_score(r)
    out = {"stances": int(len(res.foot)), "scored": int(np.isfinite(res.score).sum()),
           "explained": {str(k): v for k, v in res.explained.items()}}
    cls = stance_truth_class(r, res)
    if cls is not None:
        out["separation"] = separation_report(res.score, cls, r.truth_class_names)
    return out


def ground_reaction_signal(ws, session_id: str) -> dict | None:
    """The stored score as a plottable signal: ``{"t": seconds, "score": per-frame mean over the
    feet in stance (None where none), "stances": [...]}``, or None before it was computed."""
    from terrainstudio.learn.terrain.ground_reaction import load_ground_reaction

    r = ws.reader(ws.canonical_id(session_id))
    g = load_ground_reaction(r.path)
    if g is None:
        return None
    t = (np.asarray(r.timestamps, np.int64) - int(r.timestamps[0])) * 1e-9
    fsc = np.where(np.isfinite(g.frame_score), g.frame_score, 0.0)
    n = np.isfinite(g.frame_score).sum(1)
    fs = np.where(n > 0, fsc.sum(1) / np.maximum(n, 1), np.nan)
    step = max(1, len(t) // 2000)
    return {"t": [round(float(v), 3) for v in t[::step]],
            "score": [None if not np.isfinite(v) else round(float(v), 4) for v in fs[::step]],
            "frames": list(range(0, len(t), step)),
            "stances": [{"foot": int(f), "frame": int(m), "score": float(s)} for f, m, s in zip(g.foot, g.mid, g.score)
                        if np.isfinite(s)]}


# ---------------------------------------------------------------- cost grid and planning
def _model_key(info: dict) -> str:
    return hashlib.sha1(info["id"].encode()).hexdigest()[:10]


def submit_costmap(ws, session_id: str, model_id: str | None = None):
    sid = ws.canonical_id(session_id)
    r = ws.reader(sid)
    if not r.cameras:
        raise InvalidRequest(f"session {sid!r} has no camera images: the cost grid is built from image predictions")
    info = resolve_terrain_model(ws, model_id)
    return ws.jobs.submit("terrain_costmap", sid, {"model": info["id"]}, title=f"cost grid of {sid} ({info['name']})")


def _costmap_path(r, info) -> Path:
    return r.path / "derived" / "terrain" / "costmap" / info["name"] / "costmap.npz"


def _run_costmap(ws, ctx: JobContext, params: dict) -> dict:
    from terrainstudio.learn.terrain.costmap import CostGridConfig, build_cost_grid
    from terrainstudio.learn.terrain.evaluate import predict_images

    sid = ctx.job.session_id
    r = ws.reader(sid)
    info = resolve_terrain_model(ws, params["model"])
    model, card = _load(info["path"])
    t0 = time.perf_counter()
    grid = build_cost_grid(r, lambda rgb: predict_images(model, rgb), CostGridConfig(),
                           image_size=tuple(card.extra["image_size"]),
                           progress=lambda d, n: (ctx.check_cancelled(), ctx.progress("cost grid", d, n)))
    p = _costmap_path(r, info)
    grid.save(p)
    return {"model": info["id"], "path": str(p.relative_to(r.path)), "shape": list(grid.mean.shape),
            "observed_cells": int(np.isfinite(grid.mean).sum()), "seconds": time.perf_counter() - t0}


def load_costmap(ws, session_id: str, model_id: str | None = None):
    from terrainstudio.learn.terrain.costmap import CostGrid

    sid = ws.canonical_id(session_id)
    r = ws.reader(sid)
    info = resolve_terrain_model(ws, model_id)
    p = _costmap_path(r, info)
    if not p.exists():
        raise NotFound(f"cost grid of {sid!r} with {info['name']!r}: not built yet (build the cost grid first)")
    return CostGrid.load(p), info


def plan_path(ws, session_id: str, start_xy, goal_xy, model_id: str | None = None) -> dict:
    """Dijkstra on the session's cost grid between two world points: ``{"path": [[x, y, z]...],
    "cost", "length_m", "cells"}``."""
    from terrainstudio.learn.terrain.costmap import dijkstra_path

    grid, info = load_costmap(ws, session_id, model_id)
    try:
        res = dijkstra_path(grid, np.asarray(start_xy, float), np.asarray(goal_xy, float))
    except ValueError as e:
        raise InvalidRequest(str(e)) from e
    res["model"] = info["id"]
    return res


def terrain_job_kinds(ws) -> list[JobKind]:
    """The job kinds of this module (one line in ``Workspace._job_kinds``)."""
    return [
        JobKind("train_terrain", lambda ctx, p: _run_train(ws, ctx, p), lane="compute"),
        JobKind("ground_reaction", lambda ctx, p: _run_grs(ws, ctx, p), one_per_session="returns",
                on_done=lambda j: ws.notify_changed(j.session_id, "signals")),
        JobKind("terrain_costmap", lambda ctx, p: _run_costmap(ws, ctx, p), lane="compute", one_per_session="returns",
                on_done=lambda j: ws.notify_changed(j.session_id, "predictions")),
    ]


