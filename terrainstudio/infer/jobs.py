"""Background inference jobs: progress, cancel, results cached per session (see :mod:`.cache`).

Example:
    >>> jm = JobManager(session_cache)                                   # doctest: +SKIP
    >>> job = jm.submit("run_01", "pose", frames="all", params={"map": "li"})
    >>> jm.wait(job.id).status
    'done'

Jobs run one at a time on a worker thread (the machine's cores belong to the solver's torch
threads). A job of a method that depends on another (``pose`` on the ``li`` map) first runs the
missing part of the dependency; its progress covers both stages.
"""

from __future__ import annotations

import itertools
import logging
import threading
import time
import traceback
from concurrent.futures import ThreadPoolExecutor
from dataclasses import dataclass, field

import numpy as np

from .cache import ResultCache
from .registry import Cancelled, InferenceMethod, RunContext, get_method

__all__ = ["Job", "JobManager", "resolve_indices"]

log = logging.getLogger("terrainstudio.infer")

JOB_STATES = ("queued", "running", "done", "failed", "cancelled")


@dataclass
class Job:
    """One job (its public fields are the ``/api/jobs`` JSON)."""

    id: str
    session_id: str
    method: str
    params: dict
    frames: list[int]
    status: str = "queued"
    progress: float = 0.0
    done: int = 0
    total: int = 0
    message: str = ""
    error: str | None = None
    cached: int = 0  # indices of the job that were already in the cache
    created_at: float = field(default_factory=time.time)
    started_at: float | None = None
    finished_at: float | None = None
    cancel_event: threading.Event = field(default_factory=threading.Event, repr=False)
    finished_event: threading.Event = field(default_factory=threading.Event, repr=False)

    def to_json(self) -> dict:
        n = len(self.frames)
        return {
            "id": self.id, "session_id": self.session_id, "method": self.method, "params": self.params,
            "n_indices": n, "indices_preview": self.frames[:10],
            "status": self.status, "progress": self.progress, "done": self.done, "total": self.total,
            "message": self.message, "error": self.error, "cached": self.cached, "created_at": self.created_at,
            "started_at": self.started_at, "finished_at": self.finished_at,
        }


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


class JobManager:
    """Runs jobs in the background and answers what is cached."""

    def __init__(self, sessions, max_workers: int = 1, keep: int = 200):
        self.sessions = sessions
        self._pool = ThreadPoolExecutor(max_workers=max_workers, thread_name_prefix="ts-job")
        self._jobs: dict[str, Job] = {}
        self._lock = threading.Lock()
        self._ids = itertools.count(1)
        self.keep = keep
        self._listeners: list = []

    # ---------------------------------------------------------------- submit / query
    def submit(self, session_id: str, method: str, frames="all", params: dict | None = None) -> Job:
        """Queue a job; ValueError for unknown methods, bad params or bad frames."""
        m = get_method(method)
        p = m.resolve_params(params)
        sid = self.sessions.canonical_id(session_id)
        reader = self.sessions.get(sid)
        idx = resolve_indices(reader, m, frames)
        job = Job(id=f"j{next(self._ids)}", session_id=sid, method=m.name, params=p, frames=idx.tolist())
        with self._lock:
            self._jobs[job.id] = job
            if len(self._jobs) > self.keep:
                for jid in [j for j, v in self._jobs.items() if v.finished_event.is_set()][: len(self._jobs) - self.keep]:
                    self._jobs.pop(jid, None)
        self._pool.submit(self._run, job, m, reader, idx)
        return job

    def get(self, job_id: str) -> Job:
        with self._lock:
            if job_id not in self._jobs:
                raise KeyError(f"job: no job {job_id!r}")
            return self._jobs[job_id]

    def list(self, session_id: str | None = None) -> list[Job]:
        with self._lock:
            jobs = list(self._jobs.values())
        return [j for j in jobs if session_id is None or j.session_id == session_id]

    def cancel(self, job_id: str) -> Job:
        job = self.get(job_id)
        job.cancel_event.set()
        if job.status == "queued":
            job.status = "cancelled"
            job.finished_at = time.time()
            job.finished_event.set()
        return job

    def wait(self, job_id: str, timeout: float | None = None) -> Job:
        job = self.get(job_id)
        job.finished_event.wait(timeout)
        return job

    def shutdown(self) -> None:
        for j in self.list():
            j.cancel_event.set()
        self._pool.shutdown(wait=False, cancel_futures=True)

    def add_listener(self, fn) -> None:
        """``fn(job)`` is called (on the worker thread) whenever a job finishes successfully."""
        self._listeners.append(fn)

    # ---------------------------------------------------------------- cached results
    def cached_maps(self, session_id: str, reader, kf: int) -> dict:
        """``{method name: Heightmap}`` of every map method with a cached result at keyframe ``kf``
        (default parameters), on the grid of the keyframe's input map."""
        from .registry import list_methods

        out = {}
        cache = ResultCache(reader)
        base = None
        for m in list_methods():
            if m.kind != "map":
                continue
            got = cache.load_maps(m, m.resolve_params(None))
            if got is None or kf >= len(got[1]) or not got[1][kf]:
                continue
            if base is None:
                base = reader.input_heightmap(kf)
            from terrainstudio.core import Heightmap

            out[m.name] = Heightmap({"elevation": got[0][kf]}, base.resolution, base.center, base.frame,
                                    {"method": m.name, "version": m.version})
        return out

    def cached_poses(self, reader) -> dict:
        """``{map source: pose arrays}`` of the cached ``pose`` results (default tolerance)."""
        from .methods.baselines import POSE, POSE_MAPS

        cache = ResultCache(reader)
        out = {}
        for src in POSE_MAPS:
            got = cache.load_poses(POSE, POSE.resolve_params({"map": src}))
            if got is not None and got["done"].any():
                out[src] = got
        return out

    # ---------------------------------------------------------------- worker
    def _run(self, job: Job, m: InferenceMethod, reader, idx: np.ndarray) -> None:
        if job.cancel_event.is_set():
            job.status = "cancelled"
            job.finished_at = time.time()
            job.finished_event.set()
            return
        job.status = "running"
        job.started_at = time.time()
        cache = ResultCache(reader)
        try:
            stages = self._plan(m, job.params, reader, idx, cache)
            total = sum(len(s[2]) for s in stages)
            job.total = total
            job.cached = len(idx) - (len(stages[-1][2]) if stages and stages[-1][0] is m else 0)
            offset = 0
            for meth, params, sidx in stages:
                def progress(done, _total, message="", _o=offset):
                    job.done = _o + int(done)
                    job.progress = job.done / max(total, 1)
                    job.message = message

                ctx = RunContext(reader, sidx, params, progress, job.cancel_event, cache)
                if meth.kind == "map":
                    maps = meth.run_keyframes(ctx)
                    cache.store_maps(meth, params, sidx, maps)
                else:
                    vals = meth.run_frames(ctx)
                    cache.store_poses(meth, params, sidx, vals)
                offset += len(sidx)
            job.status = "done"
            job.progress = 1.0
            job.done = total
            job.message = "done"
        except Cancelled:
            job.status = "cancelled"
            job.message = "cancelled"
        except Exception as exc:
            job.status = "failed"
            job.error = f"{type(exc).__name__}: {exc}"
            log.error("job %s failed:\n%s", job.id, traceback.format_exc())
        finally:
            job.finished_at = time.time()
            job.finished_event.set()
        if job.status == "done":
            for fn in list(self._listeners):
                try:
                    fn(job)
                except Exception:
                    log.error("job listener failed:\n%s", traceback.format_exc())

    def _plan(self, m: InferenceMethod, params: dict, reader, idx: np.ndarray, cache: ResultCache) -> list:
        """Stages ``[(method, params, indices)]``: missing dependency results first, then the job."""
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
        # what is cached already is not computed again (results are keyed by method, version, params)
        if m.kind == "map":
            got = cache.load_maps(m, params)
            todo = idx if got is None else idx[~got[1][idx]]
        else:
            got = cache.load_poses(m, params)
            todo = idx if got is None or len(got["done"]) != int(reader.n_frames) else idx[~got["done"][idx]]
        if len(todo):
            stages.append((m, params, todo.astype(int)))
        return stages
