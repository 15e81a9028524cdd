"""Georeferenced feature store with delayed pairing (doc 003 sec. III-C), persisted in SQLite.

The robot sees the terrain ahead before it walks on it, and knows the terrain's CoT only after the
stride over it. The store keeps the features extracted from the robot's view with their map
position and time; when the robot reaches a location, :meth:`FeatureStore.pair` returns every
feature stored within ``radius`` (0.2 m, doc 003) of it, to be paired with the CoT measured there.

The distance is horizontal (x, y): the robot's position is its base_link, which stands above the
ground points that the features describe. The store has a capacity; when an insert overflows it,
random rows are pruned (doc 003: "randomly pruned when its capacity overflows"), with a seeded
generator so that a replay is reproducible.

Layout (one file, e.g. ``<data folder>/cot_features.sqlite``; WAL mode)::

    meta(key TEXT PRIMARY KEY, value TEXT)             columns, dimension, capacity, seed
    features(id INTEGER PRIMARY KEY, session TEXT, t_ns INTEGER, x REAL, y REAL, z REAL, f BLOB)
    features_xy  R*Tree(id, x0, x1, y0, y1)             the spatial index

``f`` is the feature vector as little-endian float64 bytes (no pickles).

Example:
    >>> with FeatureStore(data / "cot_features.sqlite", dim=23) as fs:
    ...     fs.add("run_s100", t_ns, xyz, F)           # features seen at time t
    ...     X, ids = fs.pair(robot_xy, radius=0.2)      # later: what lies under the robot
"""

from __future__ import annotations

import json
import sqlite3
from pathlib import Path

import numpy as np

__all__ = ["FeatureStore"]

_SCHEMA = """
CREATE TABLE IF NOT EXISTS meta(key TEXT PRIMARY KEY, value TEXT NOT NULL);
CREATE TABLE IF NOT EXISTS features(id INTEGER PRIMARY KEY, session TEXT NOT NULL, t_ns INTEGER NOT NULL,
                                    x REAL NOT NULL, y REAL NOT NULL, z REAL NOT NULL, f BLOB NOT NULL);
CREATE VIRTUAL TABLE IF NOT EXISTS features_xy USING rtree(id, x0, x1, y0, y1);
"""


class FeatureStore:
    """A persistent georeferenced feature store (see the module docstring).

    Args:
        path: the SQLite file (created with its folder).
        dim: feature dimension (checked against a reopened store; None: take the stored one).
        capacity: most rows kept (None: unbounded); overflow prunes random rows.
        seed: seed of the pruning generator.
    """

    def __init__(self, path, dim: int | None = None, capacity: int | None = None, seed: int = 0) -> None:
        self.path = Path(path)
        self.path.parent.mkdir(parents=True, exist_ok=True)
        self._db = sqlite3.connect(str(self.path))
        self._db.execute("PRAGMA journal_mode=WAL")
        self._db.executescript(_SCHEMA)
        meta = dict(self._db.execute("SELECT key, value FROM meta").fetchall())
        if "dim" in meta:
            stored = int(meta["dim"])
            if dim is not None and dim != stored:
                self._db.close()
                raise ValueError(f"{self.path}: expected a feature store of dimension {dim}, found dimension {stored}")
            self.dim = stored
            self.capacity = json.loads(meta["capacity"]) if capacity is None else int(capacity)
        else:
            if dim is None:
                self._db.close()
                raise ValueError(f"{self.path}: a new feature store needs its dimension (dim)")
            self.dim = int(dim)
            self.capacity = None if capacity is None else int(capacity)
            with self._db:
                self._db.executemany("INSERT INTO meta VALUES (?, ?)", [("dim", str(self.dim)), ("capacity", json.dumps(self.capacity))])
        self._rng = np.random.default_rng(seed)

    # ------------------------------------------------------------------ context / lifetime
    def close(self) -> None:
        self._db.close()

    def __enter__(self) -> FeatureStore:
        return self

    def __exit__(self, *exc) -> None:
        self.close()

    def __len__(self) -> int:
        return int(self._db.execute("SELECT COUNT(*) FROM features").fetchone()[0])

    # ------------------------------------------------------------------ writing
    def add(self, session: str, t_ns, xyz, features) -> int:
        """Store ``features (M, dim)`` seen at ``xyz (M, 3)`` (map frame) at times ``t_ns`` (scalar or (M,)).

        Returns the number of rows pruned to respect the capacity.
        """
        X = np.ascontiguousarray(features, "<f8")
        P = np.asarray(xyz, np.float64).reshape(-1, 3)
        if X.ndim != 2 or X.shape[1] != self.dim or len(X) != len(P):
            raise ValueError(f"features / xyz: expected (M, {self.dim}) and (M, 3), found {X.shape} and {P.shape}")
        t = np.broadcast_to(np.asarray(t_ns, np.int64), (len(P),))
        with self._db:
            start = int(self._db.execute("SELECT COALESCE(MAX(id), 0) FROM features").fetchone()[0]) + 1
            ids = np.arange(start, start + len(P))
            self._db.executemany(
                "INSERT INTO features VALUES (?, ?, ?, ?, ?, ?, ?)",
                ((int(i), session, int(tt), float(p[0]), float(p[1]), float(p[2]), x.tobytes()) for i, tt, p, x in zip(ids, t, P, X)))
            self._db.executemany("INSERT INTO features_xy VALUES (?, ?, ?, ?, ?)",
                                 ((int(i), float(p[0]), float(p[0]), float(p[1]), float(p[1])) for i, p in zip(ids, P)))
            return self._prune()

    def _prune(self) -> int:
        if self.capacity is None:
            return 0
        n = len(self)
        over = n - self.capacity
        if over <= 0:
            return 0
        all_ids = np.array([r[0] for r in self._db.execute("SELECT id FROM features ORDER BY id")], np.int64)
        drop = self._rng.choice(all_ids, size=over, replace=False)
        self._db.executemany("DELETE FROM features WHERE id = ?", ((int(i),) for i in drop))
        self._db.executemany("DELETE FROM features_xy WHERE id = ?", ((int(i),) for i in drop))
        return int(over)

    def clear(self, session: str | None = None) -> None:
        """Remove every row (of one session)."""
        with self._db:
            if session is None:
                self._db.execute("DELETE FROM features")
                self._db.execute("DELETE FROM features_xy")
            else:
                self._db.execute("DELETE FROM features_xy WHERE id IN (SELECT id FROM features WHERE session = ?)", (session,))
                self._db.execute("DELETE FROM features WHERE session = ?", (session,))

    # ------------------------------------------------------------------ reading
    def features(self, session: str | None = None) -> np.ndarray:
        """Every stored feature vector (of one session): ``(K, dim)``."""
        sql, args = "SELECT f FROM features", ()
        if session is not None:
            sql, args = sql + " WHERE session = ?", (session,)
        blob = b"".join(r[0] for r in self._db.execute(sql + " ORDER BY id", args))
        return np.frombuffer(blob, "<f8").reshape(-1, self.dim).copy()

    def pair(self, xy, radius: float = 0.2, session: str | None = None, before_t_ns: int | None = None):
        """Features stored within ``radius`` (horizontal) of ``xy``: ``(features (K, dim), ids (K,), xyz (K, 3))``.

        Args:
            session: only rows of this session; before_t_ns: only rows seen before this time (the
                robot cannot pair what it has not seen yet).
        """
        x, y = float(xy[0]), float(xy[1])
        sql = ("SELECT f.id, f.x, f.y, f.z, f.f FROM features_xy r JOIN features f ON f.id = r.id "
               "WHERE r.x0 <= ? AND r.x1 >= ? AND r.y0 <= ? AND r.y1 >= ?")
        args: list = [x + radius, x - radius, y + radius, y - radius]
        if session is not None:
            sql += " AND f.session = ?"
            args.append(session)
        if before_t_ns is not None:
            sql += " AND f.t_ns < ?"
            args.append(int(before_t_ns))
        rows = self._db.execute(sql + " ORDER BY f.id", args).fetchall()
        if not rows:
            return np.zeros((0, self.dim)), np.zeros(0, np.int64), np.zeros((0, 3))
        ids = np.array([r[0] for r in rows], np.int64)
        xyz = np.array([r[1:4] for r in rows], np.float64)
        keep = (xyz[:, 0] - x) ** 2 + (xyz[:, 1] - y) ** 2 <= radius * radius
        F = np.frombuffer(b"".join(r[4] for r in rows), "<f8").reshape(-1, self.dim)
        return F[keep].copy(), ids[keep], xyz[keep]
