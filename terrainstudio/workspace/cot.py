"""Service side of doc 003 (docs/COT.md): the CoT per stride and the aerial CoT map of a session.

Results go to ``<session>/derived/cot/`` (``cot_per_stride.npz``, ``map.npz``); the raw recording is
never modified. A session without power or velocity raises :class:`InvalidRequest` with the
reason (HTTP 422 with that message through the server's error table).
"""

from __future__ import annotations

import json
import time
from pathlib import Path

import numpy as np

from .errors import InvalidRequest, NotFound

__all__ = ["cot_signal_json", "compute_cot_map", "read_cot_map", "cot_map_json", "default_cot_model", "resolve_aerial",
           "MAP_FILE"]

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


def compute_cot_map(session, aerial=None, model=None, learner: str | None = None, resolution: float = 0.5) -> dict:
    """Predict the CoT map of the aerial scan and store it with the measured CoT along the path."""
    from terrainstudio.learn.cot.aerial import cot_map
    from terrainstudio.learn.cot.model import load_cot_model
    from terrainstudio.sessions.simulate.aerial import read_aerial_scan

    tic = time.perf_counter()
    reader = _reader(session)
    sig = _signal(reader)  # a clear error for a run without power / velocity, before the heavy part
    path = resolve_aerial(Path(reader.path), aerial)
    try:
        m = load_cot_model(model or default_cot_model())
        xyz, rgb, _ = read_aerial_scan(path)
        key = tuple(learner.split("/")) if learner else None
        cm = cot_map(xyz, rgb, m, key, resolution)
    except ValueError as e:
        raise InvalidRequest(str(e)) from None
    predicted_on_path = cm.sample(sig.xyz[:, :2])
    out = Path(reader.derived_dir) / MAP_FILE
    out.parent.mkdir(parents=True, exist_ok=True)
    meta = {"origin": list(cm.origin), "resolution": cm.resolution, "learner": cm.learner, "aerial": str(path),
            "model": str(model or default_cot_model())}
    tmp = out.with_name(".map.tmp.npz")
    np.savez(tmp, cot=cm.cot, elevation=cm.elevation, path_xy=sig.xyz[:, :2], path_cot=sig.cot, path_predicted=predicted_on_path,
             meta=np.frombuffer(json.dumps(meta).encode(), np.uint8))
    tmp.replace(out)
    return {"path": str(out), "shape": list(cm.cot.shape), "resolution": cm.resolution, "learner": cm.learner,
            "seconds": time.perf_counter() - tic}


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
        raise NotFound(f"session {reader.name}: no CoT map yet (POST .../cot/map makes one)")
    fin = lambda a: [None if not np.isfinite(v) else round(float(v), 4) for v in np.ravel(a)]  # noqa: E731
    pc, pp = d["path_cot"], d["path_predicted"]
    both = np.isfinite(pc) & np.isfinite(pp)
    return {**d["meta"], "shape": list(d["cot"].shape), "cot": fin(d["cot"]),
            "path": {"x": fin(d["path_xy"][:, 0]), "y": fin(d["path_xy"][:, 1]), "measured": fin(pc), "predicted": fin(pp)},
            "path_mean_abs_error": float(np.abs(pc[both] - pp[both]).mean()) if both.any() else None,
            "range": [float(np.nanmin(d["cot"])), float(np.nanmax(d["cot"]))]}
