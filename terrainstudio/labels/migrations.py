"""Versioned schema migrations of the label store (``labels.sqlite``).

``MIGRATIONS[i]`` is the SQL script that takes the database from schema version ``i`` to
``i + 1``; the applied version is kept in ``PRAGMA user_version``. Scripts are applied in order,
each inside its own transaction, when a :class:`~terrainstudio.labels.store.LabelStore` opens the
database. **Never edit a script that has shipped**: append a new one (the holds engineer appends
the stroke / hold-mask tables here).

Shared tables (schema 1), usable by every label area:

* ``versions(session, scope, version)`` — the optimistic-concurrency counter. ``scope`` names an
  independently edited thing inside a session: ``"transitions"`` for the terrain transitions;
  e.g. ``"holds/<camera>/<image>"`` for a hold mask. Every accepted edit bumps it by one.
* ``edits`` — the edit history (append-only, one row per accepted edit): when (``created_at``,
  unix seconds), what (``op`` + ``payload`` JSON with what is needed to undo and redo it), who
  (``client_id``), the scope version it produced, and ``state``: ``done`` / ``undone`` (on the
  redo stack) / ``discarded`` (undone, then superseded by a new edit) / ``meta`` (rows that record
  an undo or redo, with ``target`` = the edit they undid / redid; never undone themselves).
* ``terrain_classes(id, name, color, ord)`` — the terrain-class vocabulary of this data folder
  (``id`` 1..255 is the value in masks and per-frame arrays, 0 = unlabelled); its version is scope
  ``classes`` of session ``""`` in ``versions`` (schema 3).
* ``transitions(session, frame, t_ns, class_id)`` — "from this frame on, the class is ...".
"""

from __future__ import annotations

MIGRATIONS: list[str] = [
    # ---- 1: shared edit machinery, terrain vocabulary, transitions (labels engineer)
    """
    CREATE TABLE versions (
        session TEXT NOT NULL,
        scope   TEXT NOT NULL,
        version INTEGER NOT NULL DEFAULT 0,
        PRIMARY KEY (session, scope)
    );
    CREATE TABLE edits (
        id         INTEGER PRIMARY KEY AUTOINCREMENT,
        session    TEXT NOT NULL,
        scope      TEXT NOT NULL,
        version    INTEGER NOT NULL,
        created_at REAL NOT NULL,
        client_id  TEXT NOT NULL DEFAULT '',
        op         TEXT NOT NULL,
        payload    TEXT NOT NULL DEFAULT '{}',
        state      TEXT NOT NULL DEFAULT 'done' CHECK (state IN ('done', 'undone', 'discarded', 'meta')),
        target     INTEGER REFERENCES edits(id)
    );
    CREATE INDEX edits_by_scope ON edits(session, scope, state, id);
    CREATE TABLE terrain_classes (
        id    INTEGER PRIMARY KEY CHECK (id BETWEEN 1 AND 255),
        name  TEXT NOT NULL UNIQUE,
        color TEXT NOT NULL,
        ord   INTEGER NOT NULL DEFAULT 0
    );
    INSERT INTO terrain_classes (id, name, color, ord) VALUES
        (1, 'asphalt', '#808080', 1),
        (2, 'path',    '#d62728', 2),
        (3, 'grass',   '#2ca02c', 3),
        (4, 'dirt',    '#8c564b', 4),
        (5, 'sand',    '#e6c229', 5);
    CREATE TABLE transitions (
        session  TEXT NOT NULL,
        frame    INTEGER NOT NULL CHECK (frame >= 0),
        t_ns     INTEGER NOT NULL,
        class_id INTEGER NOT NULL REFERENCES terrain_classes(id),
        PRIMARY KEY (session, frame)
    );
    """,
    # ---- 2+: appended by other label areas (holds: strokes, hold masks). Append below this line.
    # ---- 2: hold painting (holds engineer; terrainstudio/labels/holds_store.py). Scope of an image:
    # "holds/<camera>/<image index>" in `versions` / `edits`. `hold_strokes` is the append-only stroke
    # log (only `active` changes, materialised from the undo / redo history); `hold_masks` holds
    # the materialised class map (zlib of the (height, width) uint8 map: 0 none 1 foot 2 hand 3 both).
    """
    CREATE TABLE hold_strokes (
        id               INTEGER PRIMARY KEY AUTOINCREMENT,
        session          TEXT NOT NULL,
        camera           TEXT NOT NULL,
        image            INTEGER NOT NULL CHECK (image >= 0),
        version          INTEGER NOT NULL,
        created_at       REAL NOT NULL,
        client_id        TEXT NOT NULL DEFAULT '',
        client_stroke_id TEXT,
        tool             TEXT NOT NULL CHECK (tool IN ('brush', 'eraser', 'import')),
        class_id         INTEGER NOT NULL CHECK (class_id BETWEEN 0 AND 3),
        radius           REAL NOT NULL DEFAULT 0,
        points           TEXT NOT NULL DEFAULT '[]',
        x0 INTEGER NOT NULL, y0 INTEGER NOT NULL, w INTEGER NOT NULL, h INTEGER NOT NULL,
        pixels           BLOB NOT NULL,
        active           INTEGER NOT NULL DEFAULT 1,
        UNIQUE (session, camera, image, client_stroke_id)
    );
    CREATE INDEX hold_strokes_by_image ON hold_strokes(session, camera, image, id);
    CREATE TABLE hold_masks (
        session    TEXT NOT NULL,
        camera     TEXT NOT NULL,
        image      INTEGER NOT NULL,
        width      INTEGER NOT NULL,
        height     INTEGER NOT NULL,
        mask       BLOB NOT NULL,
        updated_at REAL NOT NULL,
        PRIMARY KEY (session, camera, image)
    );
    """,
    # ---- 3: the terrain-class vocabulary's version (issue 14). Scope "classes" of session "" in
    # `versions`: every vocabulary change bumps it and PUT /api/labels/classes requires the version it
    # was made on (a stale tab can no longer delete a class another tab just added). Stores that never
    # changed their vocabulary get the row at version 0.
    """
    INSERT OR IGNORE INTO versions (session, scope, version) VALUES ('', 'classes', 0);
    """,
]
