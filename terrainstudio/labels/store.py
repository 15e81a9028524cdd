"""The label store: one SQLite database per data folder (default ``<data_dir>/labels.sqlite``).

Durability: WAL journal, ``synchronous=FULL`` and one transaction per edit, committed before the
call returns — an edit the server acknowledged survives a ``SIGKILL`` of the server and a power
cut of the machine.

Concurrency: optimistic. Every edit names the version of its *scope* it was made against
(``base_version``); inside the write transaction (``BEGIN IMMEDIATE``, so writers are serialised
across threads and processes) the store compares it with the current version and refuses a stale
edit with :class:`ConflictError` (HTTP 409) — never a silent overwrite. A scope is an independently
edited thing inside a session: ``"transitions"`` here, e.g. ``"holds/<camera>/<image>"`` for the
holds engineer's masks.

History: every accepted edit is a row of ``edits`` (when, op, payload, client id, version it
produced). Undo / redo walk that table, so they work across page reloads and server restarts.
Each scope family registers an undo handler (:meth:`LabelStore.register_undo_handler`); the
transitions family keeps full before / after snapshots of the (small) transition list.

Extending the store (holds engineer): append SQL to :data:`~terrainstudio.labels.migrations.MIGRATIONS`;
write your edits as::

    with store.transaction() as conn:
        version = store.record_edit(conn, session, scope, base_version, "stroke", payload, client_id)
        conn.execute("INSERT INTO strokes ...")

and register ``LabelStore.register_undo_handler("holds", fn)`` with
``fn(conn, session, scope, payload: dict, direction: "undo" | "redo")``.

Example:
    >>> import tempfile, pathlib
    >>> store = LabelStore(pathlib.Path(tempfile.mkdtemp()) / "labels.sqlite")
    >>> st = store.insert_transition("run1", frame=10, t_ns=1_000_000_000, class_id=3, base_version=0)
    >>> st.version, [(t.frame, t.class_id) for t in st.transitions]
    (1, [(10, 3)])
    >>> store.undo("run1", base_version=1).transitions
    []
"""

from __future__ import annotations

import json
import re
import sqlite3
import threading
import time
from collections.abc import Callable, Iterable, Iterator
from contextlib import contextmanager
from dataclasses import asdict, dataclass
from pathlib import Path

from .migrations import MIGRATIONS

__all__ = [
    "LabelStore",
    "LabelError",
    "ConflictError",
    "TerrainClass",
    "Transition",
    "LabelState",
    "Edit",
    "TRANSITIONS_SCOPE",
    "CLASSES_SCOPE",
    "DEFAULT_DB_NAME",
]

TRANSITIONS_SCOPE = "transitions"
CLASSES_SCOPE = "classes"  # the vocabulary's version: session "" in `versions`
DEFAULT_DB_NAME = "labels.sqlite"
_COLOR_RE = re.compile(r"^#[0-9a-fA-F]{6}$")

UndoHandler = Callable[[sqlite3.Connection, str, str, dict, str], None]


class LabelError(ValueError):
    """An edit or query the store refuses (bad argument, nothing to undo, ...). HTTP 400 / 422."""


class ConflictError(LabelError):
    """An edit made against a stale version of its scope. HTTP 409.

    Attributes:
        session, scope: what was edited.
        base_version: the version the edit was made against.
        current_version: the version in the store now.
    """

    def __init__(self, session: str, scope: str, base_version: int, current_version: int):
        self.session, self.scope = session, scope
        self.base_version, self.current_version = int(base_version), int(current_version)
        super().__init__(
            f"conflict: the {scope} of session {session!r} were changed by someone else "
            f"(your edit was made against version {base_version}, the store is at version "
            f"{current_version}); reload the current labels and redo your edit"
        )


@dataclass(frozen=True)
class TerrainClass:
    """A terrain class of the vocabulary: ``id`` (1..255) is the value in masks and arrays."""

    id: int
    name: str
    color: str  # "#rrggbb"


@dataclass(frozen=True)
class Transition:
    """From ``frame`` (timestamp ``t_ns``) on, the terrain is ``class_id`` — until the next one."""

    frame: int
    t_ns: int
    class_id: int


@dataclass(frozen=True)
class LabelState:
    """The transitions of one session at one version."""

    session: str
    version: int
    transitions: list[Transition]
    can_undo: bool
    can_redo: bool

    def to_dict(self) -> dict:
        d = asdict(self)
        return d


@dataclass(frozen=True)
class Edit:
    """One row of the edit history."""

    id: int
    session: str
    scope: str
    version: int
    created_at: float
    client_id: str
    op: str
    payload: dict
    state: str
    target: int | None


class LabelStore:
    """SQLite-backed label store (see the module docstring).

    Args:
        db_path: the database file; created (with parent folders) and migrated on open.
        timeout: seconds a writer waits for another writer's lock before failing.
    """

    _undo_handlers: dict[str, UndoHandler] = {}

    def __init__(self, db_path: str | Path, timeout: float = 30.0):
        self.path = Path(db_path)
        self.timeout = float(timeout)
        self.path.parent.mkdir(parents=True, exist_ok=True)
        self._local = threading.local()
        self._migrate()

    @classmethod
    def for_data_dir(cls, data_dir: str | Path, db_path: str | Path | None = None) -> "LabelStore":
        """The store of a data folder: ``db_path`` if given, else ``<data_dir>/labels.sqlite``."""
        return cls(Path(db_path) if db_path is not None else Path(data_dir) / DEFAULT_DB_NAME)

    # ------------------------------------------------------------------ connections
    def connect(self) -> sqlite3.Connection:
        """A new connection in autocommit mode with the store's pragmas (WAL, synchronous=FULL,
        foreign keys, busy timeout). Use :meth:`transaction` for writes."""
        conn = sqlite3.connect(self.path, timeout=self.timeout, isolation_level=None, check_same_thread=False)
        conn.row_factory = sqlite3.Row
        conn.execute("PRAGMA journal_mode=WAL")
        conn.execute("PRAGMA synchronous=FULL")
        conn.execute("PRAGMA foreign_keys=ON")
        conn.execute(f"PRAGMA busy_timeout={int(self.timeout * 1000)}")
        return conn

    def _conn(self) -> sqlite3.Connection:
        conn = getattr(self._local, "conn", None)
        if conn is None:
            conn = self._local.conn = self.connect()
        return conn

    @contextmanager
    def transaction(self) -> Iterator[sqlite3.Connection]:
        """``BEGIN IMMEDIATE`` ... ``COMMIT`` (rolled back on an exception). Writers are serialised;
        when the block exits normally the data are on disk."""
        conn = self._conn()
        conn.execute("BEGIN IMMEDIATE")
        try:
            yield conn
        except OverflowError as exc:  # sqlite3: a Python int beyond SQLite's signed 64-bit INTEGER
            conn.execute("ROLLBACK")
            raise LabelError(f"an integer argument: expected a value in SQLite's signed 64-bit range, found a larger one ({exc})") from None
        except BaseException:
            conn.execute("ROLLBACK")
            raise
        else:
            conn.execute("COMMIT")

    @contextmanager
    def read(self) -> Iterator[sqlite3.Connection]:
        """A consistent read snapshot (``BEGIN`` ... ``COMMIT``)."""
        conn = self._conn()
        conn.execute("BEGIN")
        try:
            yield conn
        except OverflowError as exc:
            raise LabelError(f"an integer argument: expected a value in SQLite's signed 64-bit range, found a larger one ({exc})") from None
        finally:
            conn.execute("COMMIT")

    def close(self) -> None:
        """Close this thread's connection (others close when their thread ends)."""
        conn = getattr(self._local, "conn", None)
        if conn is not None:
            conn.close()
            self._local.conn = None

    def _migrate(self) -> None:
        conn = self._conn()
        for target in range(1, len(MIGRATIONS) + 1):
            conn.execute("BEGIN IMMEDIATE")
            try:
                current = conn.execute("PRAGMA user_version").fetchone()[0]
                if current > len(MIGRATIONS):
                    raise LabelError(
                        f"db_path {self.path}: expected a label store of schema version <= {len(MIGRATIONS)}, "
                        f"found version {current} (written by a newer TerrainStudio)"
                    )
                if current < target:
                    for stmt in _split_sql(MIGRATIONS[target - 1]):
                        conn.execute(stmt)
                    conn.execute(f"PRAGMA user_version = {target}")
            except BaseException:
                conn.execute("ROLLBACK")
                raise
            conn.execute("COMMIT")

    @property
    def schema_version(self) -> int:
        return int(self._conn().execute("PRAGMA user_version").fetchone()[0])

    # ------------------------------------------------------------------ versions & history
    @staticmethod
    def _version(conn: sqlite3.Connection, session: str, scope: str) -> int:
        row = conn.execute("SELECT version FROM versions WHERE session=? AND scope=?", (session, scope)).fetchone()
        return int(row[0]) if row else 0

    def version(self, session: str, scope: str = TRANSITIONS_SCOPE) -> int:
        """The current version of ``scope`` in ``session`` (0 before the first edit)."""
        return self._version(self._conn(), session, scope)

    @classmethod
    def _bump(cls, conn: sqlite3.Connection, session: str, scope: str) -> int:
        conn.execute(
            "INSERT INTO versions(session, scope, version) VALUES (?, ?, 1) "
            "ON CONFLICT(session, scope) DO UPDATE SET version = version + 1",
            (session, scope),
        )
        return cls._version(conn, session, scope)

    @classmethod
    def check_version(cls, conn: sqlite3.Connection, session: str, scope: str, base_version: int | None) -> int:
        """Raise :class:`ConflictError` unless ``base_version`` is the current version (``None``
        skips the check: only for tools that own the session, e.g. the importer)."""
        current = cls._version(conn, session, scope)
        if base_version is not None and int(base_version) != current:
            raise ConflictError(session, scope, int(base_version), current)
        return current

    def record_edit(
        self,
        conn: sqlite3.Connection,
        session: str,
        scope: str,
        base_version: int | None,
        op: str,
        payload: dict,
        client_id: str = "",
    ) -> int:
        """Inside :meth:`transaction`: check ``base_version``, bump the scope's version, drop the
        scope's redo stack and append the edit to the history. Returns the new version."""
        self.check_version(conn, session, scope, base_version)
        conn.execute(
            "UPDATE edits SET state='discarded' WHERE session=? AND scope=? AND state='undone'", (session, scope)
        )
        version = self._bump(conn, session, scope)
        conn.execute(
            "INSERT INTO edits(session, scope, version, created_at, client_id, op, payload, state) "
            "VALUES (?, ?, ?, ?, ?, ?, ?, 'done')",
            (session, scope, version, time.time(), str(client_id or ""), op, json.dumps(payload)),
        )
        return version

    @classmethod
    def register_undo_handler(cls, family: str, handler: UndoHandler) -> None:
        """Register ``handler(conn, session, scope, payload, direction)`` for the scopes whose name
        is ``family`` or starts with ``family + "/"``."""
        cls._undo_handlers[family] = handler

    @classmethod
    def _handler(cls, scope: str) -> UndoHandler:
        family = scope.split("/", 1)[0]
        if family not in cls._undo_handlers:
            raise LabelError(f"scope: no undo handler registered for {family!r} (known: {sorted(cls._undo_handlers)})")
        return cls._undo_handlers[family]

    def _undo_redo(self, session: str, scope: str, base_version: int | None, client_id: str, direction: str) -> int:
        with self.transaction() as conn:
            self.check_version(conn, session, scope, base_version)
            if direction == "undo":
                row = conn.execute(
                    "SELECT id, payload FROM edits WHERE session=? AND scope=? AND state='done' ORDER BY id DESC LIMIT 1",
                    (session, scope),
                ).fetchone()
            else:
                row = conn.execute(
                    "SELECT id, payload FROM edits WHERE session=? AND scope=? AND state='undone' ORDER BY id ASC LIMIT 1",
                    (session, scope),
                ).fetchone()
            if row is None:
                raise LabelError(f"{direction}: nothing to {direction} in the {scope} of session {session!r}")
            self._handler(scope)(conn, session, scope, json.loads(row["payload"]), direction)
            conn.execute(
                "UPDATE edits SET state=? WHERE id=?", ("undone" if direction == "undo" else "done", row["id"])
            )
            version = self._bump(conn, session, scope)
            conn.execute(
                "INSERT INTO edits(session, scope, version, created_at, client_id, op, payload, state, target) "
                "VALUES (?, ?, ?, ?, ?, ?, '{}', 'meta', ?)",
                (session, scope, version, time.time(), str(client_id or ""), direction, row["id"]),
            )
            return version

    def undo_scope(self, session: str, scope: str, base_version: int | None, client_id: str = "") -> int:
        """Undo the latest edit of ``scope``; returns the new version."""
        return self._undo_redo(session, scope, base_version, client_id, "undo")

    def redo_scope(self, session: str, scope: str, base_version: int | None, client_id: str = "") -> int:
        """Redo the most recently undone edit of ``scope``; returns the new version."""
        return self._undo_redo(session, scope, base_version, client_id, "redo")

    def can_undo_redo(self, session: str, scope: str, conn: sqlite3.Connection | None = None) -> tuple[bool, bool]:
        conn = conn or self._conn()
        rows = dict(
            conn.execute(
                "SELECT state, COUNT(*) FROM edits WHERE session=? AND scope=? AND state IN ('done','undone') GROUP BY state",
                (session, scope),
            ).fetchall()
        )
        return rows.get("done", 0) > 0, rows.get("undone", 0) > 0

    def history(self, session: str, scope: str | None = None, limit: int = 1000) -> list[Edit]:
        """The edit history of ``session`` (newest first), optionally of one scope."""
        q = "SELECT * FROM edits WHERE session=?"
        args: list = [session]
        if scope is not None:
            q += " AND scope=?"
            args.append(scope)
        q += " ORDER BY id DESC LIMIT ?"
        args.append(int(limit))
        return [
            Edit(
                id=r["id"], session=r["session"], scope=r["scope"], version=r["version"], created_at=r["created_at"],
                client_id=r["client_id"], op=r["op"], payload=json.loads(r["payload"]), state=r["state"],
                target=r["target"],
            )
            for r in self._conn().execute(q, args).fetchall()
        ]

    # ------------------------------------------------------------------ terrain-class vocabulary
    def classes(self) -> list[TerrainClass]:
        """The vocabulary in display order (keys 1..9 pick the first nine)."""
        rows = self._conn().execute("SELECT id, name, color FROM terrain_classes ORDER BY ord, id").fetchall()
        return [TerrainClass(r["id"], r["name"], r["color"]) for r in rows]

    def classes_version(self) -> int:
        """The vocabulary's version (scope ``classes`` of session ``""``): bumped by every change."""
        return self.version("", CLASSES_SCOPE)

    def set_classes(self, classes: Iterable[TerrainClass | dict], client_id: str = "",
                    base_version: int | None = None) -> list[TerrainClass]:
        """Replace the vocabulary (order = display order). Classes keep their ids; a class still
        used by a transition cannot be removed. ``base_version``: the :meth:`classes_version` the
        edit was made on (:class:`ConflictError` when it changed since; ``None`` only for tools
        that own the store)."""
        with self.transaction() as conn:
            self.check_version(conn, "", CLASSES_SCOPE, base_version)
            self._set_classes(conn, classes, client_id)
        return self.classes()

    def _set_classes(self, conn: sqlite3.Connection, classes, client_id: str) -> None:
        new = [c if isinstance(c, TerrainClass) else TerrainClass(int(c["id"]), str(c["name"]), str(c["color"])) for c in classes]
        ids, names = [c.id for c in new], [c.name.strip() for c in new]
        for c in new:
            if not 1 <= c.id <= 255:
                raise LabelError(f"classes[].id: expected an integer in 1..255, found {c.id}")
            if not c.name.strip():
                raise LabelError(f"classes[{c.id}].name: expected a non-empty name, found {c.name!r}")
            if not _COLOR_RE.match(c.color):
                raise LabelError(f"classes[{c.id}].color: expected '#rrggbb', found {c.color!r}")
        if len(set(ids)) != len(ids):
            raise LabelError(f"classes[].id: expected unique ids, found {ids}")
        if len(set(names)) != len(names):
            raise LabelError(f"classes[].name: expected unique names, found {names}")
        used = {r[0] for r in conn.execute("SELECT DISTINCT class_id FROM transitions").fetchall()}
        missing = sorted(used - set(ids))
        if missing:
            raise LabelError(f"classes: ids {missing} are used by transitions and cannot be removed")
        conn.execute("DELETE FROM terrain_classes WHERE id NOT IN (%s)" % ",".join("?" * len(ids)), ids)
        # two-step rename so that swapping names does not trip the UNIQUE constraint
        for c in new:
            conn.execute("UPDATE terrain_classes SET name=? WHERE id=?", (f"\x00tmp{c.id}", c.id))
        for k, c in enumerate(new):
            conn.execute(
                "INSERT INTO terrain_classes(id, name, color, ord) VALUES (?, ?, ?, ?) "
                "ON CONFLICT(id) DO UPDATE SET name=excluded.name, color=excluded.color, ord=excluded.ord",
                (c.id, c.name.strip(), c.color.lower(), k + 1),
            )
        version = self._bump(conn, "", CLASSES_SCOPE)
        conn.execute(
            "INSERT INTO edits(session, scope, version, created_at, client_id, op, payload, state) "
            "VALUES ('', 'classes', ?, ?, ?, 'set_classes', ?, 'meta')",
            (version, time.time(), str(client_id or ""), json.dumps([asdict(c) for c in new])),
        )

    def add_class(self, name: str, color: str, client_id: str = "", base_version: int | None = None) -> TerrainClass:
        """Append a class with the next free id (atomic: two tabs adding at once get two ids).
        ``base_version`` as for :meth:`set_classes` (an addition never removes anything, so the
        app sends none)."""
        with self.transaction() as conn:
            self.check_version(conn, "", CLASSES_SCOPE, base_version)
            rows = conn.execute("SELECT id, name, color FROM terrain_classes ORDER BY ord, id").fetchall()
            cur = [TerrainClass(r["id"], r["name"], r["color"]) for r in rows]
            used = {c.id for c in cur}
            free = next((i for i in range(1, 256) if i not in used), None)
            if free is None:
                raise LabelError("classes: the vocabulary is full (255 classes)")
            self._set_classes(conn, [*cur, TerrainClass(free, name, color)], client_id)
        return next(c for c in self.classes() if c.id == free)

    def class_by_name(self) -> dict[str, int]:
        return {c.name: c.id for c in self.classes()}

    def _check_class(self, conn: sqlite3.Connection, class_id: int) -> int:
        try:
            cid = int(class_id)
        except (TypeError, ValueError, OverflowError):
            raise LabelError(f"class_id: expected an integer class id, found {class_id!r}") from None
        if not 1 <= cid <= 255 or conn.execute("SELECT 1 FROM terrain_classes WHERE id=?", (cid,)).fetchone() is None:
            known = [r[0] for r in conn.execute("SELECT id FROM terrain_classes ORDER BY id").fetchall()]
            raise LabelError(f"class_id: expected one of the vocabulary's ids {known}, found {cid}")
        return cid

    # ------------------------------------------------------------------ transitions
    @staticmethod
    def _transitions(conn: sqlite3.Connection, session: str) -> list[Transition]:
        rows = conn.execute(
            "SELECT frame, t_ns, class_id FROM transitions WHERE session=? ORDER BY frame", (session,)
        ).fetchall()
        return [Transition(int(r[0]), int(r[1]), int(r[2])) for r in rows]

    def transitions(self, session: str) -> list[Transition]:
        """The transitions of ``session`` sorted by frame."""
        return self._transitions(self._conn(), session)

    def state(self, session: str) -> LabelState:
        """Transitions, version and undo / redo availability, read in one snapshot."""
        with self.read() as conn:
            tr = self._transitions(conn, session)
            version = self._version(conn, session, TRANSITIONS_SCOPE)
            can_undo, can_redo = self.can_undo_redo(session, TRANSITIONS_SCOPE, conn)
        return LabelState(session, version, tr, can_undo, can_redo)

    def sessions(self) -> list[str]:
        """Sessions that have transitions or a transitions history."""
        rows = self._conn().execute(
            "SELECT session FROM versions WHERE scope=? UNION SELECT session FROM transitions ORDER BY 1",
            (TRANSITIONS_SCOPE,),
        ).fetchall()
        return [r[0] for r in rows]

    @staticmethod
    def _write_transitions(conn: sqlite3.Connection, session: str, transitions: Iterable[Transition | dict]) -> None:
        conn.execute("DELETE FROM transitions WHERE session=?", (session,))
        conn.executemany(
            "INSERT INTO transitions(session, frame, t_ns, class_id) VALUES (?, ?, ?, ?)",
            [
                (session, int(t.frame), int(t.t_ns), int(t.class_id))
                if isinstance(t, Transition)
                else (session, int(t["frame"]), int(t["t_ns"]), int(t["class_id"]))
                for t in transitions
            ],
        )

    def _edit_transitions(
        self,
        session: str,
        base_version: int | None,
        client_id: str,
        op: str,
        args: dict,
        change: Callable[[sqlite3.Connection, list[Transition]], list[Transition]],
    ) -> LabelState:
        _check_session(session)
        with self.transaction() as conn:
            self.check_version(conn, session, TRANSITIONS_SCOPE, base_version)
            before = self._transitions(conn, session)
            after = sorted(change(conn, list(before)), key=lambda t: t.frame)
            frames = [t.frame for t in after]
            if len(set(frames)) != len(frames):
                raise LabelError(f"frame: expected at most one transition per frame, found frames {frames}")
            self._write_transitions(conn, session, after)
            payload = {"args": args, "before": [asdict(t) for t in before], "after": [asdict(t) for t in after]}
            self.record_edit(conn, session, TRANSITIONS_SCOPE, base_version, op, payload, client_id)
        return self.state(session)

    def insert_transition(
        self, session: str, frame: int, t_ns: int, class_id: int, base_version: int | None, client_id: str = ""
    ) -> LabelState:
        """"From ``frame`` on, class ``class_id``": adds a transition, or changes the class of the
        one already at ``frame``."""
        frame, t_ns = check_index(frame), int(t_ns)

        def change(conn, tr):
            cid = self._check_class(conn, class_id)
            return [t for t in tr if t.frame != frame] + [Transition(frame, t_ns, cid)]

        return self._edit_transitions(
            session, base_version, client_id, "insert", {"frame": frame, "t_ns": t_ns, "class_id": class_id}, change
        )

    def move_transition(
        self, session: str, frame: int, to_frame: int, to_t_ns: int, base_version: int | None, client_id: str = ""
    ) -> LabelState:
        """Move the boundary at ``frame`` to ``to_frame``; it must stay strictly between its
        neighbours (a boundary never jumps over another)."""
        frame, to_frame = check_index(frame), check_index(to_frame, "to_frame")

        def change(conn, tr):
            idx = _index_of(tr, frame, session)
            lo = tr[idx - 1].frame if idx > 0 else -1
            hi = tr[idx + 1].frame if idx + 1 < len(tr) else None
            if to_frame <= lo or (hi is not None and to_frame >= hi):
                raise LabelError(
                    f"to_frame: expected a frame strictly between the neighbouring transitions "
                    f"({lo if lo >= 0 else 'start'}, {hi if hi is not None else 'end'}), found {to_frame}"
                )
            tr[idx] = Transition(to_frame, int(to_t_ns), tr[idx].class_id)
            return tr

        return self._edit_transitions(
            session, base_version, client_id, "move", {"frame": frame, "to_frame": to_frame, "to_t_ns": int(to_t_ns)}, change
        )

    def delete_transition(self, session: str, frame: int, base_version: int | None, client_id: str = "") -> LabelState:
        """Delete the transition at ``frame`` (the previous class then holds until the next one)."""
        frame = check_index(frame)

        def change(conn, tr):
            del tr[_index_of(tr, frame, session)]
            return tr

        return self._edit_transitions(session, base_version, client_id, "delete", {"frame": frame}, change)

    def set_transition_class(
        self, session: str, frame: int, class_id: int, base_version: int | None, client_id: str = ""
    ) -> LabelState:
        """Change the class of the transition at ``frame``."""
        frame = check_index(frame)

        def change(conn, tr):
            idx = _index_of(tr, frame, session)
            tr[idx] = Transition(frame, tr[idx].t_ns, self._check_class(conn, class_id))
            return tr

        return self._edit_transitions(
            session, base_version, client_id, "set_class", {"frame": frame, "class_id": class_id}, change
        )

    def replace_transitions(
        self,
        session: str,
        transitions: Iterable[Transition],
        base_version: int | None,
        client_id: str = "",
        op: str = "replace",
    ) -> LabelState:
        """Replace all transitions of ``session`` (import); one undoable edit."""
        new = list(transitions)
        for t in new:
            check_index(t.frame)

        def change(conn, tr):
            return [Transition(t.frame, int(t.t_ns), self._check_class(conn, t.class_id)) for t in new]

        return self._edit_transitions(session, base_version, client_id, op, {"n": len(new)}, change)

    def undo(self, session: str, base_version: int | None, client_id: str = "") -> LabelState:
        """Undo the latest transitions edit of ``session`` (ctrl+z)."""
        self.undo_scope(session, TRANSITIONS_SCOPE, base_version, client_id)
        return self.state(session)

    def redo(self, session: str, base_version: int | None, client_id: str = "") -> LabelState:
        """Redo the most recently undone transitions edit of ``session`` (ctrl+shift+z)."""
        self.redo_scope(session, TRANSITIONS_SCOPE, base_version, client_id)
        return self.state(session)


def _transitions_undo(conn: sqlite3.Connection, session: str, scope: str, payload: dict, direction: str) -> None:
    LabelStore._write_transitions(conn, session, payload["before" if direction == "undo" else "after"])


LabelStore.register_undo_handler(TRANSITIONS_SCOPE, _transitions_undo)


def _check_session(session: str) -> None:
    if not isinstance(session, str) or not session:
        raise LabelError(f"session: expected a non-empty session id, found {session!r}")


def check_index(value, name: str = "frame", what: str = "a frame index") -> int:
    """``value`` as an int >= 0, or a :class:`LabelError` naming ``name``, the expected and the found."""
    try:
        i = int(value)
    except (TypeError, ValueError):
        raise LabelError(f"{name}: expected {what} (integer >= 0), found {value!r}") from None
    if i != value or i < 0:
        raise LabelError(f"{name}: expected {what} (integer >= 0), found {value!r}")
    if i >= 2**63:
        raise LabelError(f"{name}: expected {what} below 2^63, found {value!r}")
    return i


def _index_of(tr: list[Transition], frame: int, session: str) -> int:
    for i, t in enumerate(tr):
        if t.frame == frame:
            return i
    raise LabelError(f"frame: expected the frame of an existing transition of {session!r} {[t.frame for t in tr]}, found {frame}")


def _split_sql(script: str) -> list[str]:
    """Split a migration script into complete statements (``sqlite3.complete_statement`` knows
    about triggers' ``BEGIN ... END``)."""
    out, buf = [], ""
    for line in script.splitlines(keepends=True):
        buf += line
        if sqlite3.complete_statement(buf):
            if buf.strip():
                out.append(buf.strip())
            buf = ""
    if buf.strip() and not buf.strip().startswith("--"):
        if sqlite3.complete_statement(buf + ";"):
            out.append(buf.strip())
    return out
