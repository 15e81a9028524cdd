"""Service side of doc 002 (docs/ATTITUDE.md): predicted attitude ahead, danger bands, mode advisor.

Both front doors call these functions with the :class:`~terrainstudio.workspace.Workspace`:

* :func:`attitude_models`: the attitude checkpoints of ``models/`` (and ``TERRAINSTUDIO_MODELS``);
* :func:`submit_attitude_prediction`: "predict attitude over the run" as a job of the one job
  service (kind ``predict_attitude``, lane ``compute``: progress per stage and chunk of frames,
  cancel between them), written to ``<session>/derived/attitude/<model>-<weights hash>/d<D>.json``
  (the raw recording is never modified);
* :func:`attitude_series`: per frame the measured roll / pitch and every method's prediction
  ``D`` ahead (from that cache; without one it submits the job and waits for it) placed at the
  frame where the robot gets there, with the danger intervals where the advising method's
  prediction passes the limits (applied to the cached predictions on each call);
* :func:`attitude_advice`: the five-mode advisor for one frame.

A session of another robot (or without flipper modes) raises :class:`InvalidRequest` with the reason
(HTTP 422 through the server's error table); an unknown model :class:`NotFound`.
"""

from __future__ import annotations

import json
import threading
from pathlib import Path

import numpy as np

from .errors import InvalidRequest, NotFound

__all__ = ["attitude_models", "attitude_series", "attitude_advice", "submit_attitude_prediction", "attitude_job_kinds", "DERIVED"]

DERIVED = "attitude"
_lock = threading.Lock()
_models_cache: dict = {}


def _model_dirs() -> list[Path]:
    from terrainstudio.infer.methods.learned import _checkpoint_dirs, default_model_dirs
    from terrainstudio.learn.checkpoint import read_card

    out = []
    for folder in default_model_dirs():
        for p in _checkpoint_dirs(folder):
            try:
                if read_card(p).task == "attitude":
                    out.append(p)
            except ValueError:
                continue
    return out


def attitude_models(ws=None) -> list[dict]:
    """``[{"name", "methods", "robot", "path"}]`` of the attitude checkpoints found."""
    from terrainstudio.learn.checkpoint import read_card

    rows = []
    for p in _model_dirs():
        card = read_card(p)
        rows.append({"name": p.name, "methods": list(card.config.get("methods", [])), "robot": card.robot, "path": str(p)})
    return rows


def _model(name: str | None):
    from terrainstudio.learn.attitude.models import AttitudeModel

    dirs = _model_dirs()
    if not dirs:
        raise NotFound("no attitude model: train one with `terrainstudio train attitude` into models/")
    if name is None:
        path = dirs[0]
    else:
        hits = [p for p in dirs if p.name == name]
        if not hits:
            raise NotFound(f"model: expected one of {[p.name for p in dirs]}, found {name!r}")
        path = hits[0]
    key = (str(path), (path / "model.safetensors").stat().st_mtime_ns)
    with _lock:
        m = _models_cache.get(key)
        if m is None:
            m = _models_cache[key] = AttitudeModel.load(path)
    return path, m


def _reader(ws, session_id: str):
    from terrainstudio.learn.attitude.dataset import check_attitude_robot

    reader = ws.reader(session_id)
    try:
        check_attitude_robot(reader)
    except ValueError as e:
        raise InvalidRequest(str(e)) from None
    return reader


def _shift(distance_cm: int) -> int:
    if isinstance(distance_cm, bool) or not isinstance(distance_cm, int) or distance_cm % 10 or not 0 <= distance_cm <= 70:
        raise InvalidRequest(f"distance_cm: expected a multiple of 10 in 0..70 (doc 002: the ROI moves by whole cells), found {distance_cm!r}")
    return distance_cm // 10


def _limits(pitch_limit_deg: float, roll_limit_deg: float) -> dict:
    for name, v in (("pitch_limit_deg", pitch_limit_deg), ("roll_limit_deg", roll_limit_deg)):
        if not (np.isfinite(v) and 0 < v <= 90):
            raise InvalidRequest(f"{name}: expected degrees in (0, 90], found {v!r}")
    return {"pitch": float(pitch_limit_deg), "roll": float(roll_limit_deg)}


def _deg(a) -> list:
    return [None if not np.isfinite(v) else round(float(v), 3) for v in np.degrees(np.asarray(a, np.float64))]


def _cache_path(reader, path: Path, D: int) -> Path:
    from terrainstudio.learn.checkpoint import checkpoint_hash

    return Path(reader.derived_dir) / DERIVED / f"{path.name}-{checkpoint_hash(path)}" / f"d{D}.json"


def submit_attitude_prediction(ws, session_id: str, model: str | None = None, distance_cm: int = 30):
    """Queue "predict attitude over the run" as a ``predict_attitude`` job (progress, cancel; the
    result cached as ``derived/attitude/<model>-<hash>/d<D>.json``, which
    :func:`attitude_series` then serves). The request is checked before it is queued: another
    robot's session, a bad distance or an unknown model fail here with the reason."""
    sid = ws.canonical_id(session_id)
    _reader(ws, sid)
    D = _shift(distance_cm)
    path, _ = _model(model)
    return ws.jobs.submit("predict_attitude", sid, {"model": path.name, "distance_cm": D * 10},
                          title=f"predict attitude {D * 10} cm ahead ({path.name})")


def _run_predict(ws, ctx, params: dict) -> dict:
    """The ``predict_attitude`` job: every frame's prediction ``distance_cm`` ahead, written to the cache."""
    import time

    from terrainstudio.learn.attitude.predict import predict_run

    t0 = time.perf_counter()
    reader = _reader(ws, ctx.job.session_id)
    D = _shift(int(params["distance_cm"]))
    path, m = _model(params.get("model"))
    cache = _cache_path(reader, path, D)
    ctx.check_cancelled()
    cached = cache.is_file()
    if not cached:
        out = predict_run(m, reader, D, progress=ctx.progress, check_cancelled=ctx.check_cancelled)
        pred = {"frame": out["frame"].tolist(), "arrival_frame": out["arrival_frame"].tolist(), "mode": out["mode"].tolist(),
                "predicted": {meth: {k: _deg(v) for k, v in d.items()} for meth, d in out["predicted"].items()}}
        cache.parent.mkdir(parents=True, exist_ok=True)
        tmp = cache.with_name(f".{cache.name}.{ctx.job.id}.tmp")
        tmp.write_text(json.dumps(pred))
        tmp.replace(cache)
        n = len(pred["frame"])
    else:
        n = len(json.loads(cache.read_text())["frame"])
    return {"model": path.name, "distance_cm": D * 10, "frames": n, "cached": cached,
            "cache": str(cache.relative_to(reader.path)), "seconds": round(time.perf_counter() - t0, 3)}


def attitude_series(ws, session_id: str, model: str | None = None, distance_cm: int = 30,
                    pitch_limit_deg: float = 45.0, roll_limit_deg: float = 35.0) -> dict:
    """Measured and predicted attitude of a session, with danger intervals (degrees, JSON-able).

    The predictions come from the cache that a ``predict_attitude`` job wrote; when there is none
    yet, one such job is submitted and waited for (the same job service, so it shows in the job
    list and queues behind the other compute jobs)."""
    from terrainstudio.learn.attitude.predict import danger_intervals

    from .errors import Conflict

    sid = ws.canonical_id(session_id)
    reader = _reader(ws, sid)
    D = _shift(distance_cm)
    lim = _limits(pitch_limit_deg, roll_limit_deg)
    path, m = _model(model)
    cache = _cache_path(reader, path, D)
    if not cache.is_file():
        job = ws.jobs.wait(submit_attitude_prediction(ws, sid, path.name, D * 10).id)
        if job.status != "done":
            raise Conflict(f"attitude prediction job {job.id}: {job.status}{': ' + job.error if job.error else ''}")
    pred = json.loads(cache.read_text())
    method = "gp" if "gp" in pred["predicted"] else next(iter(pred["predicted"]))
    bands = danger_intervals(np.asarray(pred["frame"], np.int64),
                             np.radians(np.asarray(pred["predicted"][method]["roll"], float)),
                             np.radians(np.asarray(pred["predicted"][method]["pitch"], float)), lim)
    poses = np.asarray(reader.poses, np.float64)
    return {
        "session": sid, "model": path.name, "methods": list(pred["predicted"]), "method": method,
        "distance_cm": D * 10, "limits_deg": lim,
        "t_s": [round(float(t), 4) for t in (np.asarray(reader.timestamps, np.int64) - int(reader.timestamps[0])) * 1e-9],
        "measured": {"roll": _deg(poses[:, 3]), "pitch": _deg(poses[:, 4])},
        **pred, "danger": bands,
    }


def attitude_advice(ws, session_id: str, frame: int, model: str | None = None, distance_cm: int = 30,
                    pitch_limit_deg: float = 45.0, roll_limit_deg: float = 35.0, physics: bool = True) -> dict:
    """The five-mode advisor for the DEM ``distance_cm`` ahead of ``frame``."""
    from terrainstudio.learn.attitude.predict import advise_modes

    reader = _reader(ws, session_id)
    D = _shift(distance_cm)
    lim = _limits(pitch_limit_deg, roll_limit_deg)
    path, m = _model(model)
    if isinstance(frame, bool) or not isinstance(frame, int) or not 0 <= frame < reader.n_frames:
        raise InvalidRequest(f"frame: expected 0..{reader.n_frames - 1}, found {frame!r}")
    try:
        out = advise_modes(m, reader, frame, D, limits_deg=lim, physics=physics)
    except ValueError as e:  # e.g. no DEM under the robot ahead of this frame (the pose solver's column)
        raise InvalidRequest(f"frame {frame}: no advice: {e}") from None
    return {"session": session_id, "model": path.name, **out}


def attitude_job_kinds(ws) -> list:
    """The job kinds of this module (one line in ``Workspace._job_kinds``): ``predict_attitude``."""
    from .jobs import JobKind

    return [JobKind("predict_attitude", lambda ctx, p: _run_predict(ws, ctx, p), lane="compute",
                    title=lambda p: f"predict attitude {p.get('distance_cm')} cm ahead ({p.get('model')})")]
