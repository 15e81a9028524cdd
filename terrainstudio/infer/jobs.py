"""Inference runs: which indices a request means, what is cached, and the staged run of a method
(its missing dependencies first). Pure functions over a session reader and its result cache
(:mod:`.cache`); the job service of :mod:`terrainstudio.workspace` runs them in the background.

Example:
    >>> m = get_method("pose")                                              # doctest: +SKIP
    >>> idx = resolve_indices(reader, m, "keyframes")                       # doctest: +SKIP
    >>> run_inference(reader, m, m.resolve_params({"map": "li"}), idx)      # doctest: +SKIP
    {'computed': 10, 'cached': 0}
"""

from __future__ import annotations

import threading
from typing import Callable

import numpy as np

from .cache import ResultCache
from .registry import InferenceMethod, RunContext, get_method, list_methods

__all__ = ["resolve_indices", "plan_stages", "run_inference", "cached_maps", "cached_map_stacks", "cached_poses"]


def resolve_indices(reader, method: InferenceMethod, frames) -> np.ndarray:
    """Indices a job works on.

    ``frames`` is ``"all"`` (every frame / every keyframe), ``"keyframes"`` (pose at keyframe
    frames only), an int (one frame) or a list of frame indices. Map methods work on keyframes:
    frame indices are turned into the keyframes in force at them. Frames before the first keyframe
    are left out (no map is in force there); a session without keyframes raises ValueError.
    """
    N = int(reader.n_frames)
    kfi = np.asarray(reader.keyframe_indices, int)
    if isinstance(frames, str):
        if frames == "all":
            f = np.arange(N)
        elif frames == "keyframes":
            f = kfi.copy()
        else:
            raise ValueError(f"frames: expected 'all', 'keyframes', a frame index or a list of them, found {frames!r}")
    else:
        f = np.atleast_1d(np.asarray(frames))
        if f.size == 0 or not np.issubdtype(f.dtype, np.integer):
            raise ValueError(f"frames: expected integer frame indices, found {frames!r}")
        bad = f[(f < 0) | (f >= N)]
        if bad.size:
            raise ValueError(f"frames: expected indices in [0, {N - 1}], found {bad[:5].tolist()}")
        f = np.unique(f.astype(int))
    if kfi.size == 0:
        raise ValueError(
            f"session {getattr(reader, 'name', '?')!r}: method {method.name!r} expected keyframe heightmaps, found none"
            " (a session recorded without point clouds or maps has no keyframes)")
    # every method works on keyframe maps: frames before the first keyframe have none
    kf_of = np.searchsorted(kfi, f, side="right") - 1
    if not (kf_of >= 0).any():
        raise ValueError(f"frames: expected frames at or after the first keyframe (frame {int(kfi[0])}), found {f[:5].tolist()}")
    if method.kind == "map":
        return np.unique(kf_of[kf_of >= 0]).astype(int)
    return f[kf_of >= 0].astype(int)


def plan_stages(m: InferenceMethod, params: dict, reader, idx: np.ndarray, cache: ResultCache) -> list:
    """Stages ``[(method, params, indices)]``: missing dependency results first, then the job's own
    indices that are not cached yet (results are keyed by method, version and params)."""
    stages = []
    for dep_name in (m.depends_on(params) if m.depends_on else []):
        dep = get_method(dep_name)
        dparams = dep.resolve_params(None)
        if dep.kind != "map":
            raise ValueError(f"method {m.name!r}: dependency {dep_name!r} must be a map method")
        need = np.unique([int(reader.keyframe_for_frame(int(k))) for k in idx]) if m.kind == "pose" else idx
        got = cache.load_maps(dep, dparams)
        if got is not None:
            need = need[~got[1][need]]
        if len(need):
            stages.append((dep, dparams, need.astype(int)))
    if m.kind == "map":
        got = cache.load_maps(m, params)
        todo = idx if got is None else idx[~got[1][idx]]
    else:
        got = cache.load_poses(m, params)
        todo = idx if got is None or len(got["done"]) != int(reader.n_frames) else idx[~got["done"][idx]]
    if len(todo):
        stages.append((m, params, todo.astype(int)))
    return stages


def run_inference(
    reader,
    m: InferenceMethod,
    params: dict,
    idx: np.ndarray,
    progress: Callable[[str, int, int], None] = lambda stage, done, total: None,
    cancel_event: threading.Event | None = None,
) -> dict:
    """Run ``m`` on ``idx`` (what is not cached yet, dependencies first) and cache the results.

    Args:
        reader: the session reader; m, params: the method and its resolved parameters;
        idx: ``(M,)`` indices from :func:`resolve_indices`.
        progress: ``progress(stage, done, total)`` over all stages (stage = the running method's name).
        cancel_event: set to stop (raises :class:`~terrainstudio.infer.registry.Cancelled`).

    Returns:
        ``{"computed": n, "cached": c}``: indices computed (all stages) and job indices found cached.
    """
    cache = ResultCache(reader)
    cancel_event = cancel_event or threading.Event()
    stages = plan_stages(m, params, reader, idx, cache)
    total = sum(len(s[2]) for s in stages)
    cached = len(idx) - (len(stages[-1][2]) if stages and stages[-1][0] is m else 0)
    progress(m.name, 0, total)
    offset = 0
    for meth, mparams, sidx in stages:
        def stage_progress(done, _total, message="", _o=offset, _name=meth.name):
            progress(_name, _o + int(done), total)

        ctx = RunContext(reader, sidx, mparams, stage_progress, cancel_event, cache)
        ctx.check_cancelled()
        if meth.kind == "map":
            cache.store_maps(meth, mparams, sidx, meth.run_keyframes(ctx))
        else:
            cache.store_poses(meth, mparams, sidx, meth.run_frames(ctx))
        offset += len(sidx)
        progress(meth.name, offset, total)
    return {"computed": total, "cached": int(cached)}


def cached_map_stacks(reader) -> dict:
    """``{method name: (maps (K, H, W), done (K,))}`` of every map method with cached results
    (default parameters)."""
    cache = ResultCache(reader)
    out = {}
    for mm in list_methods():
        if mm.kind == "map":
            got = cache.load_maps(mm, mm.resolve_params(None))
            if got is not None:
                out[mm.name] = got
    return out


def cached_maps(reader, kf: int) -> dict:
    """``{method name: Heightmap}`` of every map method with a cached result at keyframe ``kf``
    (default parameters), on the grid of the keyframe's input map."""
    from terrainstudio.core import Heightmap

    out = {}
    base = None
    for name, (maps, done) in cached_map_stacks(reader).items():
        if kf >= len(done) or not done[kf]:
            continue
        if base is None:
            base = reader.input_heightmap(kf)
        m = get_method(name)
        out[name] = Heightmap({"elevation": maps[kf]}, base.resolution, base.center, base.frame,
                              {"method": name, "version": m.version})
    return out


def cached_poses(reader) -> dict:
    """``{map source: pose arrays}`` of the cached ``pose`` results (default tolerance)."""
    from .methods.baselines import POSE, pose_map_sources

    cache = ResultCache(reader)
    out = {}
    for src in pose_map_sources():
        got = cache.load_poses(POSE, POSE.resolve_params({"map": src}))
        if got is not None and got["done"].any():
            out[src] = got
    return out
