"""The one job service: every long task (inference, label propagation, rerun recordings, imports,
training) is a job of a registered :class:`JobKind`.

One status vocabulary (:data:`JOB_STATUSES`: queued / running / done / failed / cancelled), one
progress callback ``progress(stage, done, total)``, cancel, errors kept with the job. Jobs stay
listable by id for the lifetime of the service (a page reload finds them again); a CLI run shows
the same progress as a tqdm bar (:meth:`JobService.follow`).

Each kind runs in its own *lane* (one worker thread per lane by default): inference jobs run one at
a time (the machine's cores belong to the solver's threads) while a propagation or a recording
runs beside them.

Example (a new job kind, added in one place)::

    from terrainstudio.workspace.jobs import JobKind

    def count(ctx, params):
        for i in range(params["n"]):
            ctx.check_cancelled()
            ctx.progress("counting", i + 1, params["n"])
        return {"counted": params["n"]}

    ws.jobs.register_kind(JobKind("count", count, title=lambda p: f"count to {p['n']}"))
    job = ws.jobs.submit("count", params={"n": 10})
    ws.jobs.wait(job.id).result        # {'counted': 10}
"""

from __future__ import annotations

import itertools
import logging
import threading
import time
import traceback
from concurrent.futures import ThreadPoolExecutor
from dataclasses import dataclass, field
from typing import Any, Callable

from terrainstudio.infer.registry import Cancelled

from .errors import Conflict, InvalidRequest, JobNotFound, TooMany

__all__ = ["JOB_STATUSES", "Job", "JobKind", "JobContext", "JobService", "Cancelled"]

log = logging.getLogger("terrainstudio.jobs")

JOB_STATUSES = ("queued", "running", "done", "failed", "cancelled")
FINISHED = ("done", "failed", "cancelled")


@dataclass
class Job:
    """One job. Its public fields are the ``/api/jobs`` JSON (:meth:`to_json`)."""

    id: str
    kind: str
    session_id: str | None
    params: dict
    title: str = ""
    status: str = "queued"
    stage: str = ""
    done: int = 0
    total: int = 0
    message: str = ""
    error: str | None = None
    result: Any = None
    info: dict = field(default_factory=dict)  # kind-specific fields, merged into the JSON
    payload: Any = field(default=None, repr=False)  # run inputs kept out of the JSON (e.g. long index lists)
    created_at: float = field(default_factory=time.time)
    started_at: float | None = None
    finished_at: float | None = None
    cancel_event: threading.Event = field(default_factory=threading.Event, repr=False)
    finished_event: threading.Event = field(default_factory=threading.Event, repr=False)

    @property
    def progress(self) -> float:
        """Fraction done in [0, 1]."""
        if self.status == "done":
            return 1.0
        return min(1.0, self.done / self.total) if self.total else 0.0

    @property
    def finished(self) -> bool:
        return self.status in FINISHED

    def to_json(self) -> dict:
        return {
            **self.info,
            "id": self.id, "kind": self.kind, "session_id": self.session_id, "title": self.title, "params": self.params,
            "status": self.status, "stage": self.stage, "done": self.done, "total": self.total, "progress": self.progress,
            "message": self.message, "error": self.error, "result": self.result,
            "created_at": self.created_at, "started_at": self.started_at, "finished_at": self.finished_at,
        }


@dataclass
class JobContext:
    """What a running job receives: its :class:`Job`, ``progress(stage, done, total)`` and the cancel flag."""

    job: Job

    @property
    def cancel_event(self) -> threading.Event:
        return self.job.cancel_event

    def progress(self, stage: str, done: int, total: int) -> None:
        """Report progress: ``done`` of ``total`` units of ``stage``."""
        self.job.stage, self.job.done, self.job.total = str(stage), int(done), int(total)
        self.job.message = f"{stage} {int(done)}/{int(total)}" if total else str(stage)

    def check_cancelled(self) -> None:
        """Raise :class:`Cancelled` when the job was cancelled (call it often)."""
        if self.job.cancel_event.is_set():
            raise Cancelled()


@dataclass
class JobKind:
    """A kind of job.

    Attributes:
        name: the kind (``"infer"``, ``"propagate"``, ``"rerun"``, ``"import"``, ``"train"``).
        run: ``run(ctx, params) -> result`` (JSON-able; kept as ``job.result``). Raise
            :class:`Cancelled` (via ``ctx.check_cancelled()``) to stop.
        title: ``title(params) -> str`` for lists.
        lane: jobs of one lane run one at a time, in submission order (default: the kind's name).
        one_per_session: while a job of this kind for the same session is queued or running, a new
            submission ``"returns"`` that job, is refused (``"conflict"``: :class:`Conflict`), or
            ``"queues"`` behind it.
        on_done: ``on_done(job)`` after a job finished successfully (e.g. refresh the 3D views).
    """

    name: str
    run: Callable[[JobContext, dict], Any]
    title: Callable[[dict], str] | None = None
    lane: str | None = None
    one_per_session: str = "queues"
    on_done: Callable[[Job], None] | None = None

    def __post_init__(self) -> None:
        if self.one_per_session not in ("returns", "conflict", "queues"):
            raise ValueError(f"one_per_session: expected 'returns', 'conflict' or 'queues', found {self.one_per_session!r}")


class JobService:
    """Runs jobs of registered kinds in the background; thread-safe."""

    def __init__(self, keep: int = 500, max_pending: int = 256):
        """``keep``: finished jobs remembered; ``max_pending``: queued + running jobs at most (one more
        is refused with :class:`TooMany`, HTTP 429)."""
        self.keep = int(keep)
        self.max_pending = int(max_pending)
        self._kinds: dict[str, JobKind] = {}
        self._lanes: dict[str, ThreadPoolExecutor] = {}
        self._jobs: dict[str, Job] = {}
        self._lock = threading.Lock()
        self._ids = itertools.count(1)
        self._listeners: list[Callable[[Job], None]] = []
        self._closed = False

    # ---------------------------------------------------------------- kinds
    def register_kind(self, kind: JobKind, replace: bool = False) -> JobKind:
        """Register ``kind`` (ValueError when the name is taken and not ``replace``)."""
        with self._lock:
            if kind.name in self._kinds and not replace:
                raise ValueError(f"job kind: {kind.name!r} is already registered")
            self._kinds[kind.name] = kind
        return kind

    def kinds(self) -> list[str]:
        with self._lock:
            return sorted(self._kinds)

    # ---------------------------------------------------------------- submit / query
    def submit(self, kind: str, session_id: str | None = None, params: dict | None = None,
               info: dict | None = None, title: str | None = None, payload: Any = None) -> Job:
        """Queue a job of ``kind`` (InvalidRequest for an unknown kind). ``params`` (JSON-able) are
        shown with the job; ``payload`` reaches the run as ``ctx.job.payload`` without being shown."""
        with self._lock:
            if self._closed:
                raise Conflict("jobs: the job service is shut down")
            k = self._kinds.get(kind)
            if k is None:
                raise InvalidRequest(f"kind: expected one of {sorted(self._kinds)}, found {kind!r}")
            params = dict(params or {})
            if session_id is not None and k.one_per_session != "queues":
                cur = next((j for j in reversed(self._jobs.values())
                            if j.kind == kind and j.session_id == session_id and not j.finished), None)
                if cur is not None:
                    if k.one_per_session == "returns":
                        return cur
                    raise Conflict(f"session {session_id!r}: a {kind} job is already {cur.status} ({cur.id}: {cur.message or cur.title})")
            pending = sum(1 for j in self._jobs.values() if not j.finished)
            if pending >= self.max_pending:
                raise TooMany(f"jobs: expected at most {self.max_pending} queued or running jobs, found {pending}; "
                              "wait for some to finish or cancel them")
            job = Job(id=f"j{next(self._ids)}", kind=kind, session_id=session_id, params=params,
                      title=title or (k.title(params) if k.title else kind), info=dict(info or {}), payload=payload)
            self._jobs[job.id] = job
            self._trim()
            lane = k.lane or k.name
            pool = self._lanes.get(lane)
            if pool is None:
                pool = self._lanes[lane] = ThreadPoolExecutor(max_workers=1, thread_name_prefix=f"ts-{lane}")
        pool.submit(self._run, job, k)
        return job

    def get(self, job_id: str) -> Job:
        """The job ``job_id`` (:class:`JobNotFound`)."""
        with self._lock:
            job = self._jobs.get(job_id)
        if job is None:
            raise JobNotFound(f"job: no job {job_id!r}")
        return job

    def list(self, session_id: str | None = None, kind: str | None = None) -> list[Job]:
        """Jobs in submission order, optionally of one session and / or kind."""
        with self._lock:
            jobs = list(self._jobs.values())
        return [j for j in jobs if (session_id is None or j.session_id == session_id) and (kind is None or j.kind == kind)]

    def latest(self, kind: str, session_id: str | None = None) -> Job | None:
        """The newest job of ``kind`` (for ``session_id``), or None."""
        jobs = self.list(session_id, kind)
        return jobs[-1] if jobs else None

    def cancel(self, job_id: str) -> Job:
        """Cancel a queued or running job (it stops at its next check)."""
        job = self.get(job_id)
        job.cancel_event.set()
        with self._lock:
            if job.status == "queued":
                self._finish(job, "cancelled", "cancelled")
        return job

    def wait(self, job_id: str, timeout: float | None = None) -> Job:
        """Block until the job finished (or ``timeout`` s passed); returns it."""
        job = self.get(job_id)
        job.finished_event.wait(timeout)
        return job

    def follow(self, job: Job, bar: bool = True, desc: str | None = None) -> Job:
        """Wait for ``job`` showing its progress as a tqdm bar on stderr (the CLI's view of a job);
        Ctrl-C cancels it."""
        from tqdm import tqdm

        pbar = tqdm(total=max(job.total, 1), desc=desc or job.title, unit="", disable=not bar, leave=True)
        try:
            while not job.finished_event.wait(0.2):
                pbar.total = max(job.total, 1)
                pbar.n = job.done
                pbar.set_postfix_str(job.stage, refresh=False)
                pbar.refresh()
            pbar.total = max(job.total, 1)
            pbar.n = job.done if job.status != "done" else pbar.total
            pbar.set_postfix_str(job.status, refresh=False)
            pbar.refresh()
        except KeyboardInterrupt:
            self.cancel(job.id)
            job.finished_event.wait(30)
        finally:
            pbar.close()
        return job

    def add_listener(self, fn: Callable[[Job], None]) -> None:
        """``fn(job)`` is called (on the worker thread) whenever a job finishes, whatever its status."""
        self._listeners.append(fn)

    def shutdown(self, wait: bool = False) -> None:
        """Cancel every job and stop the lanes."""
        with self._lock:
            self._closed = True
            lanes = list(self._lanes.values())
            jobs = list(self._jobs.values())
        for j in jobs:
            self.cancel(j.id)
        for pool in lanes:
            pool.shutdown(wait=wait, cancel_futures=True)

    # ---------------------------------------------------------------- worker
    def _trim(self) -> None:
        extra = len(self._jobs) - self.keep
        if extra > 0:
            for jid in [j for j, v in self._jobs.items() if v.finished][:extra]:
                self._jobs.pop(jid, None)

    def _finish(self, job: Job, status: str, message: str) -> None:
        job.status, job.message = status, message
        job.finished_at = time.time()
        job.finished_event.set()

    def _run(self, job: Job, kind: JobKind) -> None:
        with self._lock:
            if job.finished:  # cancelled while queued
                return
            if job.cancel_event.is_set():
                self._finish(job, "cancelled", "cancelled")
                return
            job.status = "running"
            job.started_at = time.time()
        try:
            job.result = kind.run(JobContext(job), job.params)
            job.done = job.total
            self._finish(job, "done", "done")
        except Cancelled:
            self._finish(job, "cancelled", "cancelled")
        except Exception as exc:  # kept with the job, never raised into the server
            job.error = f"{type(exc).__name__}: {exc}"
            log.error("job %s (%s) failed:\n%s", job.id, job.kind, traceback.format_exc())
            self._finish(job, "failed", job.error)
        if job.status == "done" and kind.on_done is not None:
            try:
                kind.on_done(job)
            except Exception:
                log.error("job %s: on_done failed:\n%s", job.id, traceback.format_exc())
        for fn in list(self._listeners):
            try:
                fn(job)
            except Exception:
                log.error("job listener failed:\n%s", traceback.format_exc())
