"""The session catalogue of a data folder: ids, folders, opened readers.

Session ids are folder paths relative to the data folder, written with ``/`` between components
(``run_01`` or ``site_a/run_01``); in URL paths the ``/`` of a nested id is written ``~``
(``site_a~run_01``), so an id always fits one path segment. :func:`resolve_session_id` refuses
anything that would leave the data folder.

Example:
    >>> cat = SessionCatalogue("sample_data")                   # doctest: +SKIP
    >>> cat.get("indoor_obstacles").n_frames                    # doctest: +SKIP
    300
"""

from __future__ import annotations

import re
import threading
from pathlib import Path
from typing import Any

from .errors import InvalidSessionId, SessionLoadFailed, SessionNotFound

__all__ = ["SessionCatalogue", "resolve_session_id", "session_id_for", "problem_dict"]

_COMPONENT = re.compile(r"^[A-Za-z0-9][A-Za-z0-9._\-]*$")


def session_id_for(data_dir: Path, path: Path) -> str:
    """The id of session folder ``path`` inside ``data_dir`` (relative posix path; symlinks resolved,
    except for a link that leads outside ``data_dir``: then the link's own relative path)."""
    root = Path(data_dir).resolve()
    try:
        return Path(path).resolve().relative_to(root).as_posix()
    except ValueError:
        p = Path(path)
        return (p.relative_to(root) if p.is_absolute() and p.is_relative_to(root) else p).as_posix()


def resolve_session_id(data_dir: Path, session_id: str) -> Path:
    """The folder of ``session_id`` inside ``data_dir``.

    ``session_id`` is a relative path of components made of letters, digits, ``.``, ``_`` and
    ``-`` (not starting with ``.``), separated by ``/`` or ``~``. Raises :class:`InvalidSessionId`
    for anything else (absolute paths, ``..``, empty components, symlinks leading outside
    ``data_dir``) and :class:`SessionNotFound` when no such folder exists.
    """
    if not isinstance(session_id, str) or not session_id or len(session_id) > 512:
        raise InvalidSessionId(f"session id: expected a non-empty relative folder name, found {session_id!r}")
    parts = session_id.replace("~", "/").split("/")
    for p in parts:
        if not _COMPONENT.match(p) or p in (".", ".."):
            raise InvalidSessionId(
                f"session id: expected folder names of letters, digits, '.', '_', '-' (not starting with '.'),"
                f" found component {p!r} in {session_id!r}"
            )
    root = Path(data_dir).resolve()
    path = (root.joinpath(*parts)).resolve()
    try:
        path.relative_to(root)
    except ValueError:
        raise InvalidSessionId(f"session id: {session_id!r} resolves outside the data folder") from None
    if not path.is_dir():
        raise SessionNotFound(f"session {session_id!r}: no such folder in the data folder")
    return path


def problem_dict(p: Any) -> dict:
    """A validation problem (object or dict) as a JSON-able dict."""
    if isinstance(p, dict):
        return p
    out = {}
    for k in ("file", "field", "expected", "found", "message", "severity"):
        v = getattr(p, k, None)
        if v is not None:
            out[k] = v if isinstance(v, (str, int, float, bool)) else str(v)
    if not out:
        out["message"] = str(p)
    return out


class SessionCatalogue:
    """Opened :class:`~terrainstudio.sessions.SessionReader` objects by session id (thread-safe).

    A session that fails to load raises :class:`SessionLoadFailed` (with the validation problems)
    and is not cached, so a fixed session loads on the next request. The listing and the readers
    share one validation (the full one of ``terrainstudio validate``), cached by each folder's
    content stamp (:func:`~terrainstudio.sessions.validate.session_stamp`): a session the listing
    shows as invalid is never served, and an unchanged folder is not validated twice.
    """

    def __init__(self, data_dir: Path, max_open: int = 16):
        self.data_dir = Path(data_dir).resolve()
        self.max_open = max_open
        self._readers: dict[str, Any] = {}
        self._lock = threading.Lock()
        self._checked: dict = {}  # validation problems by (folder, options) with the folder's stamp
        self._memo: dict = {}  # (folder, what) -> (stamp, value): see memo()

    def path(self, session_id: str) -> Path:
        """The folder of ``session_id`` (InvalidSessionId / SessionNotFound)."""
        return resolve_session_id(self.data_dir, session_id)

    def canonical_id(self, session_id: str) -> str:
        """``session_id`` in its canonical form (``/`` separators, symlinks resolved)."""
        return session_id_for(self.data_dir, self.path(session_id))

    def get(self, session_id: str):
        """The reader of ``session_id``; raises InvalidSessionId / SessionNotFound / SessionLoadFailed."""
        path = self.path(session_id)
        sid = session_id_for(self.data_dir, path)
        with self._lock:
            r = self._readers.get(sid)
            if r is not None:
                return r
        from terrainstudio.sessions import SessionReader
        from terrainstudio.sessions.validate import validate_cached

        try:
            problems = [p for p in validate_cached(path, self._checked) if p.severity == "error"]
            if problems:
                raise SessionLoadFailed(sid, f"{len(problems)} validation error(s), first: {problems[0]}",
                                        [problem_dict(p) for p in problems])
            reader = SessionReader(path, validate=False)  # validated just above (or unchanged since)
        except SessionLoadFailed:
            raise
        except Exception as exc:  # SessionError or any other failure: never take the server down
            problems = [problem_dict(p) for p in getattr(exc, "problems", [])]
            raise SessionLoadFailed(sid, str(exc), problems) from exc
        with self._lock:
            if len(self._readers) >= self.max_open:
                self._readers.pop(next(iter(self._readers)))
            self._readers[sid] = reader
        return reader

    def memo(self, session_id: str, what: str, compute):
        """``compute()`` for ``session_id``, reused while the session folder's content stamp is
        unchanged (e.g. the browser row of ``GET /api/sessions``)."""
        from terrainstudio.sessions.validate import session_stamp

        path = self.path(session_id)
        stamp = session_stamp(path)
        key = (str(path), what)
        hit = self._memo.get(key)
        if hit is not None and hit[0] == stamp:
            return hit[1]
        value = compute()
        self._memo[key] = (stamp, value)
        return value

    def forget(self, session_id: str) -> None:
        """Drop the cached reader (the next :meth:`get` reopens the folder)."""
        with self._lock:
            self._readers.pop(session_id, None)

    def scan(self) -> tuple[list[tuple[str, Path]], list[tuple[str, Path, list[dict]]]]:
        """All sessions of the data folder: ``(valid [(id, path)], invalid [(id, path, problems)])``."""
        from terrainstudio.sessions import find_sessions

        valid, invalid = find_sessions(self.data_dir, cache=self._checked)
        v = [(session_id_for(self.data_dir, p), Path(p)) for p in valid]
        inv = [(session_id_for(self.data_dir, p), Path(p), [problem_dict(x) for x in probs]) for p, probs in invalid]
        return sorted(v), sorted(inv, key=lambda t: t[0])
