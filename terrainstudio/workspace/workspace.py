"""The Workspace: one data folder and everything that works on it, under both front doors (the
``terrainstudio`` CLI and the HTTP / WebSocket API).

A :class:`Workspace` owns the session catalogue, the label and hold stores, the inference
registry's results and ONE :class:`~terrainstudio.workspace.jobs.JobService` whose job kinds are
``infer``, ``propagate``, ``rerun`` and ``import`` (and whatever a later area registers). The CLI
and the server call the same methods; nothing here imports FastAPI.

Example:
    >>> ws = Workspace("sample_data")                                        # doctest: +SKIP
    >>> job = ws.submit_inference("indoor_obstacles", "pose", "keyframes", {"map": "li"})  # doctest: +SKIP
    >>> ws.jobs.follow(job).status                                           # doctest: +SKIP
    'done'
    >>> ws.results("indoor_obstacles")["table"]["blocks"]["all"]["z"]        # doctest: +SKIP
"""

from __future__ import annotations

import json
import threading
from pathlib import Path
import numpy as np

from .catalogue import SessionCatalogue, session_id_for
from .errors import InvalidRequest, NotFound, Unavailable
from .jobs import Job, JobContext, JobKind, JobService
from .attitude import attitude_job_kinds
from .cot import cot_job_kinds
from .holds_model import holds_job_kinds
from .terrain import terrain_job_kinds

__all__ = ["Workspace", "DEFAULT_DB_NAME"]

DEFAULT_DB_NAME = "labels.sqlite"


class Workspace:
    """One data folder of sessions with its stores and its job service.

    Args:
        data_dir: the folder of session folders (searched recursively).
        db: the label database (default ``<data_dir>/labels.sqlite``: one store per data folder,
            found the same way by every command and by ``serve``).
        max_open: readers kept open at once.
    """

    def __init__(self, data_dir, db: str | Path | None = None, max_open: int = 16):
        data_dir = Path(data_dir)
        if not data_dir.is_dir():
            raise InvalidRequest(f"data_dir: expected an existing folder, found {str(data_dir)!r}")
        self.data_dir = data_dir.resolve()
        self.db_path = Path(db).resolve() if db else self.data_dir / DEFAULT_DB_NAME
        self.sessions = SessionCatalogue(self.data_dir, max_open=max_open)
        self.jobs = JobService()
        self._lock = threading.Lock()
        self._label_store = None
        self._hold_store = None
        self._rerun_viewer = None
        self._session_changed: list = []
        for kind in self._job_kinds():
            self.jobs.register_kind(kind)

    @classmethod
    def for_session(cls, session, data_dir=None, db=None) -> tuple["Workspace", str]:
        """The workspace of a session folder given on a command line, and the session's id in it.

        ``data_dir`` defaults to the session's parent folder (so the default label store is the one
        ``terrainstudio serve <parent>`` uses)."""
        session = Path(session).resolve()
        if not (session / "manifest.json").is_file():
            raise InvalidRequest(f"SESSION: expected a session folder with manifest.json, found {str(session)!r}")
        root = Path(data_dir).resolve() if data_dir is not None else session.parent
        try:
            sid = session_id_for(root, session)
        except ValueError:
            raise InvalidRequest(f"--data-dir: expected a folder containing SESSION, found {str(root)!r}") from None
        return cls(root, db=db), sid

    # ---------------------------------------------------------------- sessions and stores
    def reader(self, session_id: str):
        """The session's reader (InvalidSessionId / SessionNotFound / SessionLoadFailed)."""
        return self.sessions.get(session_id)

    def canonical_id(self, session_id: str) -> str:
        return self.sessions.canonical_id(session_id)

    @property
    def label_store(self):
        """The :class:`~terrainstudio.labels.store.LabelStore` on :attr:`db_path` (opened on first
        use; :class:`Unavailable` when it cannot be opened)."""
        with self._lock:
            if self._label_store is None:
                from terrainstudio.labels.store import LabelStore

                try:
                    self._label_store = LabelStore(self.db_path)
                except Exception as exc:  # a broken database must not take the workspace down
                    raise Unavailable(f"label store {self.db_path}: {exc}") from exc
            return self._label_store

    @property
    def hold_store(self):
        """The :class:`~terrainstudio.labels.holds_store.HoldStore` (in the label database)."""
        store = self.label_store
        with self._lock:
            if self._hold_store is None:
                from terrainstudio.labels.holds_store import HoldStore

                self._hold_store = HoldStore(store)
            return self._hold_store

    def existing_label_store(self):
        """The label store when its database file exists (None otherwise: never creates one)."""
        return self.label_store if self.db_path.is_file() else None

    def on_session_changed(self, fn) -> None:
        """``fn(session_id, what)`` after a job changed what a session shows (``"labels"``,
        ``"predictions"``): the 3D viewer refreshes its tabs."""
        self._session_changed.append(fn)

    def notify_changed(self, session_id: str | None, what: str) -> None:
        """Tell the views that ``what`` of ``session_id`` changed."""
        for fn in list(self._session_changed):
            try:
                fn(session_id, what)
            except Exception:  # a view must never fail a job
                pass

    # ---------------------------------------------------------------- inference
    def methods(self) -> list[dict]:
        """Registered inference methods (name, version, kind, title, default params; learned models
        with their card in ``info``)."""
        from terrainstudio.infer.registry import list_methods

        return [m.describe() for m in list_methods()]

    def add_models(self, folders) -> list[str]:
        """Offer every support-terrain checkpoint of ``folders`` (a checkpoint folder or a folder of
        them) as an inference method besides ``models/``; returns their names."""
        from terrainstudio.infer.methods.learned import register_model_dirs

        return [m.name for m in register_model_dirs(list(folders))]

    @staticmethod
    def model_errors() -> dict:
        """``{folder: reason}`` of model folders that are not offered."""
        from terrainstudio.infer.methods.learned import LOAD_ERRORS

        return dict(LOAD_ERRORS)

    def submit_inference(self, session_id: str, method: str, frames="all", params: dict | None = None) -> Job:
        """Queue an inference job: ``method`` on ``frames`` ("all", "keyframes", an index or a list).

        Raises InvalidRequest (unknown method, bad params), NotFound (frame indices out of range)."""
        from terrainstudio.infer.jobs import resolve_indices
        from terrainstudio.infer.registry import get_method

        try:
            m = get_method(method)
            p = m.resolve_params(params)
        except ValueError as exc:
            raise InvalidRequest(str(exc)) from None
        sid = self.canonical_id(session_id)
        reader = self.reader(sid)
        try:
            idx = resolve_indices(reader, m, frames)
        except ValueError as exc:
            if "frames: expected indices" in str(exc):  # raised with that wording for out-of-range indices only
                raise NotFound(str(exc)) from None
            raise InvalidRequest(str(exc)) from None
        info = {"method": m.name, "n_indices": int(len(idx)), "indices_preview": idx[:10].tolist(), "cached": 0}
        return self.jobs.submit("infer", sid, p, info=info, payload=(m.name, idx),
                                title=f"{m.name} on {sid} ({len(idx)} {'keyframes' if m.kind == 'map' else 'frames'})")

    def _run_infer(self, ctx: JobContext, params: dict) -> dict:
        from terrainstudio.infer.jobs import run_inference
        from terrainstudio.infer.registry import get_method

        name, idx = ctx.job.payload
        reader = self.reader(ctx.job.session_id)
        out = run_inference(reader, get_method(name), params, idx, ctx.progress, ctx.cancel_event)
        ctx.job.info["cached"] = out["cached"]
        return out

    def cached_maps(self, session_id: str, kf: int) -> dict:
        """``{method: Heightmap}`` cached at keyframe ``kf``."""
        from terrainstudio.infer.jobs import cached_maps

        return cached_maps(self.reader(session_id), kf)

    def cached_poses(self, session_id: str) -> dict:
        from terrainstudio.infer.jobs import cached_poses

        return cached_poses(self.reader(session_id))

    def results(self, session_id: str) -> dict:
        """Cached results of the session: the doc 000 Table I, per-frame pose errors of each map's
        pose, per-keyframe heightmap RMS (see ``GET /api/sessions/{id}/results``)."""
        from terrainstudio.infer.jobs import cached_map_stacks, cached_poses
        from terrainstudio.infer.methods.baselines import LI
        from terrainstudio.infer.metrics import heightmap_errors, pose_error_series, table_i

        r = self.reader(session_id)
        maps = cached_map_stacks(r)
        poses = cached_poses(r)
        table = table_i(r, maps, poses)
        series = {src: {k: _nan_list(v) for k, v in pose_error_series(r, pr).items()} for src, pr in poses.items()}
        hm_series = {}
        ref = r.truth_support_heightmap if table.get("heightmap_reference") == "truth_support" else r.ground_truth_heightmap
        for name, (mp, done) in maps.items():
            per = np.full(len(done), np.nan)
            if done.any():
                idx = np.nonzero(done)[0]
                gt = np.stack([ref(int(k)).elevation for k in idx])
                per[idx] = heightmap_errors(mp[idx], gt)[1]
            hm_series[name] = _nan_list(per)
        return {
            "session_id": self.canonical_id(session_id),
            "table": table,
            "pose_errors": series,
            "heightmap_rms_per_keyframe": hm_series,
            "keyframe_indices": np.asarray(r.keyframe_indices).astype(int).tolist(),
            "cached": {"maps": {k: int(v[1].sum()) for k, v in maps.items()}, "poses": {k: int(v["done"].sum()) for k, v in poses.items()}},
            "li_version": LI.version,
        }

    # ---------------------------------------------------------------- labels
    def submit_propagation(self, session_id: str, radius: float = 0.1, class_from: str = "nearest_pass",
                           use_depth: bool = True) -> Job:
        """Queue propagating the session's current transitions to footholds, image masks and the map
        (``<session>/derived/labels``). While one runs for the session, that job is returned."""
        sid = self.canonical_id(session_id)
        self.reader(sid)
        version = self.label_store.state(sid).version
        params = {"radius": float(radius), "class_from": str(class_from), "use_depth": bool(use_depth), "version": int(version)}
        return self.jobs.submit("propagate", sid, params, title=f"propagate labels of {sid} (v{version})")

    def _run_propagate(self, ctx: JobContext, params: dict) -> dict:
        from terrainstudio.labels.propagate import PropagationConfig, propagate

        sid = ctx.job.session_id
        reader = self.reader(sid)
        st = self.label_store.state(sid)
        cfg = PropagationConfig(radius=params["radius"], class_from=params["class_from"], use_depth=params["use_depth"])
        out = reader.path / "derived" / "labels"

        def progress(frac, msg):
            ctx.check_cancelled()
            ctx.progress(str(msg), int(round(1000 * float(frac))), 1000)

        names = {c.id: c.name for c in self.label_store.classes()}
        res = propagate(reader, st.transitions, cfg, out_dir=out, progress=progress, class_names=names)
        result = {"n_footholds": len(res.footholds), "n_images": len(res.images), "seconds": res.seconds,
                  "labelled_pixels": int(sum(s.n_labelled for s in res.images)),
                  "images": {f"{s.camera}/{s.index}": s.n_labelled for s in res.images if s.n_labelled},
                  "version": st.version, "report": res.report, "warnings": res.warnings}
        (out / "propagation.json").write_text(json.dumps(result))
        return result

    def export_labels(self, session_id: str, formats=("all",), out=None, radius: float = 0.1, progress=True) -> dict:
        """Write the session's labels (csv / json / npy / png); ``{format: [paths]}``. ``png`` (and
        ``all``) runs the propagation: long for long runs (the server makes it a job,
        :meth:`submit_export`).

        Raises :class:`NotFound` when the label store does not exist (nothing to export)."""
        from terrainstudio.labels.export import export_labels
        from terrainstudio.labels.propagate import PropagationConfig

        store = self.existing_label_store()
        if store is None:
            raise NotFound(f"label store: expected {self.db_path}, found no such file (label the session first, or pass --db)")
        sid = self.canonical_id(session_id)
        return export_labels(self.reader(sid), sid, store, out, formats=list(formats), progress=progress,
                             propagation_config=PropagationConfig(radius=radius))

    def submit_export(self, session_id: str, formats=("all",), radius: float = 0.1) -> Job:
        """Queue exporting the session's labels into ``<session>/derived/labels`` as a job (kind
        ``export``; its result is ``{"written": {format: [paths relative to the session]}}``)."""
        sid = self.canonical_id(session_id)
        self.reader(sid)
        if self.existing_label_store() is None:
            raise NotFound(f"label store: expected {self.db_path}, found no such file (label the session first)")
        return self.jobs.submit("export", sid, {"formats": list(formats), "radius": float(radius)},
                                title=f"export labels of {sid} ({', '.join(formats)})")

    def _run_export(self, ctx: JobContext, params: dict) -> dict:
        def progress(frac, msg):
            ctx.check_cancelled()
            ctx.progress(str(msg), int(round(1000 * float(frac))), 1000)

        sid = ctx.job.session_id
        written = self.export_labels(sid, params["formats"], radius=params["radius"], progress=progress)
        root = Path(self.reader(sid).path)
        return {"written": {k: [str(Path(p).relative_to(root)) for p in v] for k, v in written.items()}}

    def import_labels(self, session_id: str, file, check_session: bool = True, replace_with_empty: bool = False):
        """Replace the session's transitions by those of a CSV (one undoable edit; an empty file only
        with ``replace_with_empty``)."""
        from terrainstudio.labels.export import import_labels

        sid = self.canonical_id(session_id)
        return import_labels(self.reader(sid), sid, self.label_store, file, check_session=check_session,
                             replace_with_empty=replace_with_empty)

    # ---------------------------------------------------------------- rerun
    def recordings(self, session_id: str) -> list[dict]:
        """The session's recordings (``<session>/derived/rerun/*.rrd``), oldest first."""
        d = Path(self.reader(session_id).path) / "derived" / "rerun"
        if not d.is_dir():
            return []
        files = sorted((p for p in d.glob("*.rrd") if p.is_file()), key=lambda p: p.stat().st_mtime)
        return [{"name": p.name, "bytes": p.stat().st_size, "modified": p.stat().st_mtime} for p in files]

    def recording_path(self, session_id: str, name: str | None = None) -> Path:
        """The path of a listed recording (default the latest); only listed names are opened."""
        recs = self.recordings(session_id)
        if not recs:
            raise NotFound("recording: expected a written recording of this session, found none (POST .../rerun first)")
        names = [r["name"] for r in recs]
        if name is None:
            name = names[-1]
        elif name not in names:
            raise NotFound(f"name: expected one of {names}, found {name!r}")
        return Path(self.reader(session_id).path) / "derived" / "rerun" / name

    def submit_recording(self, session_id: str, config, labels: bool = True, out: str | Path | None = None) -> Job:
        """Queue writing a rerun recording (``config``: a :class:`~terrainstudio.viz.rerun_log.RerunLogConfig`)
        to ``out`` (default ``<session>/derived/rerun/<name>.rrd``). :class:`Conflict` while one is
        being written for the session."""
        from terrainstudio.viz.rerun_service import recording_name

        sid = self.canonical_id(session_id)
        reader = self.reader(sid)
        if out is None:
            out = Path(reader.path) / "derived" / "rerun" / recording_name(str(reader.name), config.frames, config.with_derived)
        params = {"out": str(out), "labels": bool(labels), "frames": list(config.frames), "with_derived": bool(config.with_derived)}
        return self.jobs.submit("rerun", sid, params, title=f"rerun recording {Path(out).name}", payload=config)

    def _run_rerun(self, ctx: JobContext, params: dict) -> dict:
        from terrainstudio.viz.rerun_log import log_session
        from terrainstudio.viz.rerun_sources import load_labels

        sid = ctx.job.session_id
        reader = self.reader(sid)
        labels = None
        if params["labels"]:
            store = self.existing_label_store()
            labels = load_labels(store, sid, reader) if store is not None else None

        def progress(stage, done, total):
            ctx.check_cancelled()
            ctx.progress(stage, done, total)

        out = Path(params["out"])
        out.parent.mkdir(parents=True, exist_ok=True)
        summary = log_session(reader, out, ctx.job.payload, labels=labels, progress=progress)
        return {"file": out.name, "path": str(out), "summary": summary.as_dict()}

    @property
    def rerun_viewer(self):
        """The loopback-only rerun web viewer (one at a time)."""
        with self._lock:
            if self._rerun_viewer is None:
                from terrainstudio.viz.rerun_service import RerunViewer

                self._rerun_viewer = RerunViewer()
            return self._rerun_viewer

    # ---------------------------------------------------------------- imports
    IMPORTERS = ("bag", "clouds", "dem")

    def submit_import(self, importer: str, source, out: str | Path = ".", **kwargs) -> Job:
        """Queue an import: ``importer`` (``bag`` | ``clouds`` | ``dem``) reads ``source`` and writes a
        new session into ``out`` (a folder inside the data folder); ``kwargs`` go to the importer
        (:func:`~terrainstudio.sessions.importers.import_bag` etc.). The job's result names the new
        session's id."""
        if importer not in self.IMPORTERS:
            raise InvalidRequest(f"importer: expected one of {list(self.IMPORTERS)}, found {importer!r}")
        out = Path(out)
        out = (out if out.is_absolute() else self.data_dir / out).resolve()
        try:
            out.relative_to(self.data_dir)
        except ValueError:
            raise InvalidRequest(f"out: expected a folder inside the data folder, found {str(out)!r}") from None
        params = {"importer": importer, "source": str(source), "out": str(out), "kwargs": dict(kwargs)}
        return self.jobs.submit("import", None, params, title=f"import {importer} {Path(source).name}")

    def _run_import(self, ctx: JobContext, params: dict) -> dict:
        from terrainstudio.sessions import importers

        fn = getattr(importers, f"import_{params['importer']}")
        kwargs = dict(params["kwargs"])
        if params["importer"] != "dem":  # the raster importer is one step, without progress
            kwargs["progress"] = ctx.progress
        path = fn(params["source"], params["out"], **kwargs)
        return {"session_id": session_id_for(self.data_dir, Path(path)), "path": str(path)}

    # ---------------------------------------------------------------- training
    def submit_training(self, sessions, options, config, task=None) -> Job:
        """Queue training a doc 000 support-terrain model (kind ``train``, the ``compute`` lane, so it
        never runs beside an inference job): ``sessions`` (folders), ``options`` a
        :class:`~terrainstudio.learn.support.train.SupportOptions`, ``config`` a
        :class:`~terrainstudio.learn.trainer.TrainConfig`. Progress is the trainer's (epoch, batch);
        a cancel stops after the current step, keeping the checkpoint selected so far. The result:
        ``{out, stopped, metrics, n_parameters, train_time_s}``. ``task``: the
        :class:`~terrainstudio.learn.support.train.SupportTask` of these arguments when the caller
        already built it (to check the input), so its datasets are not built twice."""
        out = Path(config.out_dir)
        params = {"task": "support", "method": options.method, "soft": bool(options.soft), "out": str(out),
                  "sessions": [str(p) for p in sessions]}
        return self.jobs.submit("train", None, params, payload=(list(sessions), options, config, task),
                                title=f"train support {options.method}{' soft' if options.soft else ''} -> {out.name}")

    def _run_train(self, ctx: JobContext, params: dict) -> dict:
        from terrainstudio.learn.support.train import SupportTask

        from .training import train_in_job

        sessions, options, config, task = ctx.job.payload
        return train_in_job(ctx, task or SupportTask(sessions, options, seed=config.seed), config)

    # ---------------------------------------------------------------- kinds
    def _job_kinds(self) -> list[JobKind]:
        return [
            JobKind("infer", self._run_infer, lane="compute",
                    on_done=lambda j: self.notify_changed(j.session_id, "predictions")),
            JobKind("propagate", self._run_propagate, one_per_session="returns",
                    on_done=lambda j: self.notify_changed(j.session_id, "labels")),
            JobKind("export", self._run_export, lane="propagate", one_per_session="returns",
                    on_done=lambda j: self.notify_changed(j.session_id, "labels")),
            JobKind("rerun", self._run_rerun, one_per_session="conflict"),
            JobKind("import", self._run_import),
            JobKind("train", self._run_train, lane="compute"),
            *holds_job_kinds(self),
            *terrain_job_kinds(self),
            *cot_job_kinds(self),
            *attitude_job_kinds(self),
        ]

    def close(self) -> None:
        """Cancel the jobs, stop the rerun viewer."""
        self.jobs.shutdown()
        if self._rerun_viewer is not None:
            self._rerun_viewer.stop()


def _nan_list(a) -> list:
    a = np.asarray(a, float)
    return [None if not np.isfinite(v) else float(v) for v in a]

