"""Export and import terrain labels (see ``docs/LABELS.md`` for the file formats).

* transitions CSV: ``session, t_start, t_end, class, class_id, frame_start, frame_end`` — one row
  per interval, ``[t_start, t_end)`` in int64 ns (the last interval ends one ns after the last frame);
* transitions JSON: ``{"session", "classes": [...], "transitions": [...], "intervals": [...]}``;
* per-frame class ``frame_class.npy``: ``(N,) uint8``, 0 = unlabelled;
* per-image PNG class masks ``masks/<camera>/<m:06d>.png``: 8-bit, 0 = unlabelled, else the class id
  of the vocabulary (written by :func:`~terrainstudio.labels.propagate.propagate`).

Import reads a transitions CSV (columns ``t_start`` and ``class`` or ``class_id``; ``session`` is
checked when present) and maps each ``t_start`` to the first frame at or after it.

Example:
    >>> import numpy as np, io
    >>> from terrainstudio.labels.store import TerrainClass, Transition
    >>> vocab = [TerrainClass(1, "asphalt", "#808080"), TerrainClass(3, "grass", "#2ca02c")]
    >>> ts = np.arange(5, dtype=np.int64) * 100
    >>> text = transitions_csv("run", [Transition(1, 100, 3)], ts, vocab)
    >>> print(text.splitlines()[1])
    run,100,401,grass,3,1,4
    >>> parse_transitions_csv(text, ts, vocab, session="run")
    [Transition(frame=1, t_ns=100, class_id=3)]
"""

from __future__ import annotations

import csv
import io
import json
from collections.abc import Sequence
from pathlib import Path

import numpy as np

from .store import LabelError, LabelStore, TerrainClass, Transition
from .transitions import frame_classes, frames_at_times, intervals

__all__ = [
    "CSV_COLUMNS",
    "FORMATS",
    "transitions_csv",
    "transitions_json",
    "parse_transitions_csv",
    "parse_transitions_json",
    "export_labels",
    "import_labels",
    "default_export_dir",
]

CSV_COLUMNS = ["session", "t_start", "t_end", "class", "class_id", "frame_start", "frame_end"]
FORMATS = ("csv", "json", "npy", "png", "all")


def _names(vocab: Sequence[TerrainClass]) -> dict[int, str]:
    return {c.id: c.name for c in vocab}


def transitions_csv(session: str, transitions: Sequence[Transition], timestamps: np.ndarray,
                    vocab: Sequence[TerrainClass]) -> str:
    """The transitions CSV text (header + one row per interval)."""
    names = _names(vocab)
    buf = io.StringIO()
    w = csv.writer(buf, lineterminator="\n")
    w.writerow(CSV_COLUMNS)
    for iv in intervals(transitions, timestamps):
        w.writerow([session, iv.t_start, iv.t_end, names.get(iv.class_id, f"class_{iv.class_id}"), iv.class_id,
                    iv.frame_start, iv.frame_end])
    return buf.getvalue()


def transitions_json(session: str, transitions: Sequence[Transition], timestamps: np.ndarray,
                     vocab: Sequence[TerrainClass], version: int | None = None) -> dict:
    """The transitions JSON document (a dict)."""
    names = _names(vocab)
    return {
        "format": "terrainstudio.labels.transitions",
        "format_version": 1,
        "session": session,
        "version": version,
        "classes": [{"id": c.id, "name": c.name, "color": c.color} for c in vocab],
        "transitions": [{"frame": t.frame, "t_ns": t.t_ns, "class_id": t.class_id, "class": names.get(t.class_id)}
                        for t in sorted(transitions, key=lambda t: t.frame)],
        "intervals": [
            {"session": session, "t_start": iv.t_start, "t_end": iv.t_end, "class": names.get(iv.class_id),
             "class_id": iv.class_id, "frame_start": iv.frame_start, "frame_end": iv.frame_end}
            for iv in intervals(transitions, timestamps)
        ],
    }


def _class_id(value: str | None, cid: str | None, vocab: Sequence[TerrainClass], where: str) -> int:
    """The class id of a row: from ``class`` (a name, or a small id) or ``class_id``; both given and
    naming different classes is refused (neither silently wins)."""
    if value not in (None, "") and cid not in (None, ""):
        a, b = _class_id(value, None, vocab, where), _class_id(None, cid, vocab, where)
        if a != b:
            raise LabelError(f"{where} class and class_id disagree: class {value!r} is id {a}, class_id is {b}")
        return a
    by_name = {c.name: c.id for c in vocab}
    ids = {c.id for c in vocab}
    if value not in (None, ""):
        if value in by_name:
            return by_name[value]
        if str(value).strip().isdigit() and len(str(value).strip()) <= 3 and int(value) in ids:
            return int(value)
        raise LabelError(f"{where} class: expected one of the vocabulary's classes {sorted(by_name)}, found {value!r}")
    if cid not in (None, ""):
        try:
            k = _int64(cid)
        except ValueError:
            raise LabelError(f"{where} class_id: expected an integer, found {cid!r}") from None
        if k not in ids:
            raise LabelError(f"{where} class_id: expected one of {sorted(ids)}, found {k}")
        return k
    raise LabelError(f"{where}: expected a 'class' or 'class_id' value, found neither")


def _int64(v) -> int:
    """``int(v)`` within int64 (ValueError beyond it, for a float or a bool)."""
    if isinstance(v, (bool, float)):
        raise ValueError(f"expected an integer, found {v!r}")
    i = int(v)
    if not -(2**63) <= i < 2**63:
        raise ValueError(f"expected a 64-bit integer, found {i}")
    return i


def parse_transitions_csv(text: str, timestamps: np.ndarray, vocab: Sequence[TerrainClass],
                          session: str | None = None) -> list[Transition]:
    """Transitions from a transitions CSV (ours, or any CSV with ``t_start`` and ``class``/``class_id``).

    Args:
        text: the CSV text.
        timestamps: ``(N,)`` int64 ns of the session the labels are for.
        vocab: the vocabulary (class names -> ids).
        session: when given, rows whose ``session`` column names another session are refused.
    """
    reader = csv.DictReader(io.StringIO(text.lstrip("\ufeff")))
    cols = [c.strip() for c in (reader.fieldnames or [])]
    if "t_start" not in cols or not ({"class", "class_id"} & set(cols)):
        raise LabelError(f"CSV header: expected columns t_start and class (or class_id), found {cols}")
    t_start, cls = [], []
    for n, row in enumerate(reader, start=2):
        row = {(k or "").strip(): (v or "").strip() for k, v in row.items()}
        where = f"CSV line {n}:"
        if session is not None and row.get("session") not in (None, "", session):
            raise LabelError(f"{where} session: expected {session!r}, found {row['session']!r}")
        try:
            t_start.append(_int64(row["t_start"]))
        except ValueError:
            raise LabelError(f"{where} t_start: expected an integer time in ns (64-bit), found {row['t_start'][:40]!r}") from None
        cls.append(_class_id(row.get("class"), row.get("class_id"), vocab, where))
    return _to_transitions(np.array(t_start, np.int64), cls, timestamps)


def parse_transitions_json(doc: dict | str, timestamps: np.ndarray, vocab: Sequence[TerrainClass],
                           session: str | None = None) -> list[Transition]:
    """Transitions from a transitions JSON document (ours)."""
    d = json.loads(doc) if isinstance(doc, str) else doc
    if not isinstance(d, dict) or "transitions" not in d:
        raise LabelError("JSON: expected an object with a 'transitions' list, found something else")
    if session is not None and d.get("session") not in (None, session):
        raise LabelError(f"JSON session: expected {session!r}, found {d.get('session')!r}")
    t, cls = [], []
    for i, tr in enumerate(d["transitions"]):
        where = f"JSON transitions[{i}]:"
        try:
            t.append(_int64(tr["t_ns"]))
        except (KeyError, TypeError, ValueError):
            raise LabelError(f"{where} t_ns: expected an integer time in ns, found {tr!r}") from None
        cls.append(_class_id(tr.get("class"), tr.get("class_id"), vocab, where))
    return _to_transitions(np.array(t, np.int64), cls, timestamps)


def _to_transitions(t_start: np.ndarray, cls: list[int], timestamps: np.ndarray) -> list[Transition]:
    ts = np.asarray(timestamps, np.int64)
    if t_start.size == 0:
        return []
    neg = np.flatnonzero(t_start < 0)
    if neg.size:  # a negative time is a unit or offset mistake, not "frame 0"
        i = int(neg[0])
        raise LabelError(f"t_start: expected times >= 0 ns (this session's frames run from {int(ts[0])} to "
                         f"{int(ts[-1])} ns), found {int(t_start[i])} in transition {i + 1}")
    frames = frames_at_times(t_start, ts)
    order = np.argsort(frames, kind="stable")
    out: dict[int, Transition] = {}
    for i in order.tolist():
        f = int(frames[i])
        if f in out:
            raise LabelError(f"t_start: two transitions fall on frame {f} (t = {int(ts[f])} ns)")
        out[f] = Transition(f, int(ts[f]), int(cls[i]))
    return [out[f] for f in sorted(out)]


def default_export_dir(session_path: str | Path) -> Path:
    """``<session>/derived/labels``."""
    return Path(session_path) / "derived" / "labels"


def export_labels(reader, session_id: str, store: LabelStore, out_dir: str | Path | None = None,
                  formats: Sequence[str] = ("all",), progress=True, propagation_config=None) -> dict[str, list[str]]:
    """Write the labels of a session.

    Args:
        reader: the session's SessionReader.
        session_id: the session's id in the store.
        out_dir: target folder (default ``<session>/derived/labels``).
        formats: any of ``csv``, ``json``, ``npy``, ``png``, ``all``.

    Returns:
        format -> list of written paths (PNG masks: their folder).
    """
    bad = [f for f in formats if f not in FORMATS]
    if bad or not formats:
        raise LabelError(f"format: expected some of {list(FORMATS)}, found {list(formats)}")
    fm = set(FORMATS[:-1]) if "all" in formats else set(formats)
    out = Path(out_dir) if out_dir is not None else default_export_dir(reader.path)
    out.mkdir(parents=True, exist_ok=True)
    state = store.state(session_id)
    vocab = store.classes()
    ts = np.asarray(reader.timestamps)
    written: dict[str, list[str]] = {}
    stem = Path(session_id).name
    if "csv" in fm:
        p = out / f"{stem}_transitions.csv"
        p.write_text(transitions_csv(session_id, state.transitions, ts, vocab))
        written["csv"] = [str(p)]
    if "json" in fm:
        p = out / f"{stem}_transitions.json"
        p.write_text(json.dumps(transitions_json(session_id, state.transitions, ts, vocab, state.version), indent=1))
        written["json"] = [str(p)]
    if "png" in fm:
        from .propagate import MASK_DIR, propagate

        res = propagate(reader, state.transitions, propagation_config, out_dir=out, progress=progress)
        written["png"] = [str(out / MASK_DIR)]
        written["npy"] = [str(out / "frame_class.npy")]
        written["map"] = [str(out / "label_map.npz")]
        (out / "propagation.json").write_text(json.dumps({
            "session": session_id, "version": state.version, "n_footholds": len(res.footholds),
            "n_images": len(res.images), "seconds": res.seconds,
            "images": [{"camera": s.camera, "index": s.index, "frame": s.frame, "n_labelled": s.n_labelled}
                       for s in res.images],
        }))
    elif "npy" in fm:
        p = out / "frame_class.npy"
        np.save(p, frame_classes(state.transitions, reader.n_frames))
        written["npy"] = [str(p)]
    return written


def refuse_empty(transitions: list[Transition], allowed: bool, source: str) -> None:
    """LabelError for an import without transitions unless ``allowed`` (it would replace every
    transition of the session with nothing)."""
    if not transitions and not allowed:
        raise LabelError(f"{source}: expected at least one transition, found none (importing it would delete every "
                         "transition of the session; pass --replace-with-empty / replace_with_empty=true to do that)")


def import_labels(reader, session_id: str, store: LabelStore, path: str | Path, base_version: int | None = None,
                  client_id: str = "import", check_session: bool = True, replace_with_empty: bool = False) -> list[Transition]:
    """Replace the session's transitions by those of a CSV (or our JSON) file: one undoable edit.

    ``check_session``: refuse rows whose ``session`` column names another session.
    ``replace_with_empty``: allow a file without transitions (else refused: it would delete every
    transition of the session)."""
    p = Path(path)
    if not p.is_file():
        raise LabelError(f"FILE: expected a transitions CSV file, found no file at {str(p)!r}")
    text = p.read_text()
    vocab = store.classes()
    ts = np.asarray(reader.timestamps)
    if p.suffix.lower() == ".json":
        tr = parse_transitions_json(text, ts, vocab, session=session_id if check_session else None)
    else:
        tr = parse_transitions_csv(text, ts, vocab, session=session_id if check_session else None)
    refuse_empty(tr, replace_with_empty, str(p))
    if base_version is None:
        base_version = store.version(session_id)
    return store.replace_transitions(session_id, tr, base_version, client_id=client_id, op="import").transitions
