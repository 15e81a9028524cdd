"""Service side of doc 003 (docs/COT.md): the CoT per stride and the aerial CoT map of a session.

Results go to ``<session>/derived/cot/`` (``cot_per_stride.npz``, ``map.npz``); the raw recording is
never modified. A session without power or velocity raises :class:`InvalidRequest` with the
reason (HTTP 422 with that message through the server's error table).

The map is a job of the workspace's job service (kind ``cot_map``, lane ``compute``, registered
by :func:`cot_job_kinds` in ``Workspace._job_kinds``): :func:`submit_cot_map` checks the input at
once (no power / velocity, no aerial scan, no model), the job reports ``reading the scan``,
``features``, ``predicting`` progress and stops at the next stage when cancelled. The stored map
is the cache: a job asked for the same scan, model, learner and cell size finds it (unchanged
inputs) and returns it without predicting again (``result.cached``).
"""

from __future__ import annotations

import json
import time
from pathlib import Path

import numpy as np

from .errors import InvalidRequest, NotFound
from .jobs import JobContext, JobKind

__all__ = ["cot_signal_json", "compute_cot_map", "submit_cot_map", "cot_map_status", "cot_job_kinds", "read_cot_map",
           "cot_map_json", "default_cot_model", "resolve_aerial", "MAP_FILE"]

MAP_FILE = "cot/map.npz"


def _reader(session):
    from terrainstudio.sessions import SessionReader

    return session if hasattr(session, "derived_dir") else SessionReader(session)


def _signal(reader):
    from terrainstudio.learn.cot.signal import CotSignalError, cot_per_stride, write_cot_signal

    try:
        sig = cot_per_stride(reader)
    except CotSignalError as e:
        raise InvalidRequest(str(e)) from None
    write_cot_signal(reader, sig)
    return sig


def cot_signal_json(reader) -> dict:
    """The CoT per stride (written to derived/ too) as JSON: time (s), CoT, position, speed, power."""
    sig = _signal(reader)
    t0 = int(reader.timestamps[0])
    fin = lambda a: [None if not np.isfinite(v) else round(float(v), 5) for v in a]  # noqa: E731
    return {"window": sig.window, "mass_kg": sig.mass, "t_s": [round((int(t) - t0) / 1e9, 4) for t in sig.t_ns],
            "cot": fin(sig.cot), "speed": fin(sig.speed), "power": fin(sig.power),
            "x": fin(sig.xyz[:, 0]), "y": fin(sig.xyz[:, 1]), "start": sig.start.tolist(), "end": sig.end.tolist()}


def default_cot_model() -> Path:
    """``models/cot`` of the checkout, else the first ``cot`` checkpoint in ``TERRAINSTUDIO_MODELS``."""
    from terrainstudio.infer.methods.learned import default_model_dirs

    for d in default_model_dirs():
        for cand in (d / "cot", d):
            if (cand / "card.json").is_file() and '"cot_table1"' in (cand / "card.json").read_text():
                return cand
    raise NotFound("no CoT model: expected models/cot (scripts/train_models.sh, chain cot) or one in TERRAINSTUDIO_MODELS")


def resolve_aerial(session_path: Path, aerial=None) -> Path:
    """The coloured scan to map: a LAS / LAZ file, a session imported from one (``import clouds``:
    its manifest names the source file, whose colours the importer does not keep), or by default
    ``<data folder>/<session>_aerial.laz``."""
    from terrainstudio.sessions.simulate.aerial import aerial_scan_path

    p = Path(aerial) if aerial is not None else aerial_scan_path(session_path)
    if p.is_dir() and (p / "manifest.json").is_file():
        src = (json.loads((p / "manifest.json").read_text()).get("source") or {})
        if src.get("importer") != "clouds" or not src.get("path"):
            raise InvalidRequest(f"{p}: expected a session imported from a coloured cloud (import clouds), found source {src.get('importer')!r}")
        cands = [Path(src["path"]), p.parent / Path(src["path"]).name]  # as given on import, or in the data folder
        p = next((c for c in cands if c.is_file()), cands[0])
    if not p.is_file():
        raise InvalidRequest(f"aerial scan: expected a coloured LAS / LAZ file, found no such file {p} "
                             f"(terrainstudio simulate --world terrain_patches ... --aerial 0.1 writes one)")
    return p


def _inputs(path: Path, model: Path, learner: str | None, resolution: float) -> dict:
    """What a map is made from, with the files' size and modification time (the cache key)."""
    card = Path(model) / "card.json"
    stamp = lambda f: [f.stat().st_size, f.stat().st_mtime_ns] if f.is_file() else None  # noqa: E731
    return {"aerial": str(path), "aerial_file": stamp(Path(path)), "model": str(model), "model_card": stamp(card),
            "learner": learner, "resolution": float(resolution)}


def compute_cot_map(session, aerial=None, model=None, learner: str | None = None, resolution: float = 0.5,
                    progress=None, reuse: bool = True) -> dict:
    """Predict the CoT map of the aerial scan and store it with the measured CoT along the path.

    ``progress(stage, done, total)`` follows the stages (it may raise to stop: a cancelled job);
    with ``reuse`` a stored map made from the same inputs (scan and model files unchanged, same
    learner and cell size) is returned as it is (``cached: True``)."""
    from terrainstudio.learn.cot.aerial import cot_map
    from terrainstudio.learn.cot.model import load_cot_model
    from terrainstudio.sessions.simulate.aerial import read_aerial_scan

    progress = progress or (lambda stage, done, total: None)
    tic = time.perf_counter()
    reader = _reader(session)
    progress("CoT per stride", 0, 1)
    sig = _signal(reader)  # a clear error for a run without power / velocity, before the heavy part
    path = resolve_aerial(Path(reader.path), aerial)
    model = Path(model) if model is not None else default_cot_model()
    inputs = _inputs(path, model, learner, resolution)
    out = Path(reader.derived_dir) / MAP_FILE
    if reuse:
        old = read_cot_map(reader)
        if old is not None and old["meta"].get("inputs") == inputs:
            return {"path": str(out), "shape": list(old["cot"].shape), "resolution": old["meta"]["resolution"],
                    "learner": old["meta"]["learner"], "seconds": time.perf_counter() - tic, "cached": True}
    progress("reading the scan", 0, 1)
    try:
        m = load_cot_model(model)
        xyz, rgb, _ = read_aerial_scan(path)
        progress("reading the scan", 1, 1)
        key = tuple(learner.split("/")) if learner else None
        cm = cot_map(xyz, rgb, m, key, resolution, progress=progress)
    except ValueError as e:
        raise InvalidRequest(str(e)) from None
    predicted_on_path = cm.sample(sig.xyz[:, :2])
    out.parent.mkdir(parents=True, exist_ok=True)
    meta = {"origin": list(cm.origin), "resolution": cm.resolution, "learner": cm.learner, "aerial": str(path),
            "model": str(model), "inputs": inputs}
    tmp = out.with_name(".map.tmp.npz")
    np.savez(tmp, cot=cm.cot, elevation=cm.elevation, path_xy=sig.xyz[:, :2], path_cot=sig.cot, path_predicted=predicted_on_path,
             meta=np.frombuffer(json.dumps(meta).encode(), np.uint8))
    tmp.replace(out)
    return {"path": str(out), "shape": list(cm.cot.shape), "resolution": cm.resolution, "learner": cm.learner,
            "seconds": time.perf_counter() - tic, "cached": False}


def submit_cot_map(ws, session_id: str, aerial=None, model=None, learner: str | None = None, resolution: float = 0.5):
    """Queue the CoT map of ``session_id`` as a ``cot_map`` job, after checking what it needs at once:
    the CoT per stride (InvalidRequest without power / velocity), the aerial scan (InvalidRequest)
    and the model (NotFound). The job's result: ``{path (relative to the session), shape,
    resolution, learner, seconds, cached}``."""
    sid = ws.canonical_id(session_id)
    reader = ws.reader(sid)
    _signal(reader)
    path = resolve_aerial(Path(reader.path), aerial)
    model = Path(model) if model is not None else default_cot_model()
    if not (model / "card.json").is_file():
        raise InvalidRequest(f"model: expected a CoT checkpoint folder with card.json, found {str(model)!r}")
    params = {"aerial": str(path), "model": str(model), "learner": learner, "resolution": float(resolution)}
    return ws.jobs.submit("cot_map", sid, params, title=f"CoT map of {sid} ({path.name}, {resolution:g} m)")


def _run_cot_map(ws, ctx: JobContext, params: dict) -> dict:
    def progress(stage, done, total):
        ctx.check_cancelled()
        ctx.progress(stage, done, total)

    reader = ws.reader(ctx.job.session_id)
    res = compute_cot_map(reader, aerial=params["aerial"], model=params["model"], learner=params["learner"],
                          resolution=params["resolution"], progress=progress)
    res["path"] = str(Path(res["path"]).relative_to(Path(reader.path)))
    return res


def cot_map_status(ws, session_id: str) -> dict:
    """Whether the session has a stored map (``available``, with its ``learner``, ``resolution``,
    ``shape``) and its latest ``cot_map`` job (JSON, or None): what the CoT tab asks on opening, so
    that it fetches the map only when there is one and follows a job still running."""
    sid = ws.canonical_id(session_id)
    p = Path(ws.reader(sid).derived_dir) / MAP_FILE
    job = ws.jobs.latest("cot_map", sid)
    out = {"available": p.is_file(), "job": job.to_json() if job is not None else None}
    if out["available"]:
        d = read_cot_map(ws.reader(sid))
        out.update({"learner": d["meta"]["learner"], "resolution": d["meta"]["resolution"], "shape": list(d["cot"].shape)})
    return out


def cot_job_kinds(ws) -> list[JobKind]:
    """The job kind of this module (one line in ``Workspace._job_kinds``)."""
    return [JobKind("cot_map", lambda ctx, p: _run_cot_map(ws, ctx, p), lane="compute",
                    title=lambda p: f"CoT map ({Path(p['aerial']).name})")]


def read_cot_map(reader) -> dict | None:
    """The stored map (arrays + meta) or None."""
    p = Path(reader.derived_dir) / MAP_FILE
    if not p.is_file():
        return None
    with np.load(p, allow_pickle=False) as z:
        d = {k: z[k] for k in z.files if k != "meta"}
        d["meta"] = json.loads(bytes(z["meta"]).decode())
    return d


def cot_map_json(reader) -> dict:
    """The stored map as JSON (rows = x cells, columns = y cells; null = no scan), with the path."""
    d = read_cot_map(reader)
    if d is None:
        raise NotFound(f"session {reader.name}: no CoT map yet (POST .../cot/map starts a job that makes one; "
                       "GET .../cot/map/status says whether one is stored or being made)")
    fin = lambda a: [None if not np.isfinite(v) else round(float(v), 4) for v in np.ravel(a)]  # noqa: E731
    pc, pp = d["path_cot"], d["path_predicted"]
    both = np.isfinite(pc) & np.isfinite(pp)
    return {**d["meta"], "shape": list(d["cot"].shape), "cot": fin(d["cot"]),
            "path": {"x": fin(d["path_xy"][:, 0]), "y": fin(d["path_xy"][:, 1]), "measured": fin(pc), "predicted": fin(pp)},
            "path_mean_abs_error": float(np.abs(pc[both] - pp[both]).mean()) if both.any() else None,
            "range": [float(np.nanmin(d["cot"])), float(np.nanmax(d["cot"]))]}
