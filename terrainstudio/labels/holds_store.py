"""Durable hold painting on top of the label store (:class:`~terrainstudio.labels.store.LabelStore`).

Each painted image is one *scope* ``"holds/<camera>/<image index>"`` of its session in the store's
shared ``versions`` / ``edits`` tables (schema 2 in :mod:`terrainstudio.labels.migrations` adds
``hold_strokes`` and ``hold_masks``):

* **Stroke log** (``hold_strokes``, append-only): one row per stroke, written when the pointer lifts,
  with the exact pixels it covers (``pixels`` = zlib of the MSB-first packed bits of its bbox; an
  ``import`` stroke carries a whole class map), the brush radius and the polyline (provenance), the
  tool (brush paints its class, eraser paints 0) and the client's idempotency key
  (``client_stroke_id``: a retried POST never paints twice). Only ``active`` ever changes: it is
  materialised from the undo / redo history.
* **Materialised mask** (``hold_masks``): the class map after all active strokes in log order, updated
  in the same transaction as the stroke, so a read is one row.
* **Durability**: every stroke / undo / redo is one ``BEGIN IMMEDIATE`` transaction committed with
  ``synchronous=FULL`` before the call returns: an acknowledged stroke survives ``SIGKILL``.
* **Two tabs**: strokes are additive and ordered by the store (arrival order), they carry no base
  version and never conflict; each answer reports ``prev_version`` so a tab sees that another one
  painted in between and reloads the mask. Undo / redo name the version they were made against and
  are refused with :class:`~terrainstudio.labels.store.ConflictError` (HTTP 409) when it is stale —
  never a silent overwrite. Undo takes back the latest active stroke of the image (whoever painted
  it), redo the most recently undone one; a new stroke drops the redo stack.

Example:
    >>> import tempfile, pathlib, numpy as np
    >>> from terrainstudio.labels.store import LabelStore
    >>> hs = HoldStore(LabelStore(pathlib.Path(tempfile.mkdtemp()) / "labels.sqlite"))
    >>> r = hs.add_stroke("run1", "front", 0, (48, 64), tool="brush", class_id=1, radius=3, points=[[10, 10], [20, 12]])
    >>> r.version, int((hs.mask("run1", "front", 0)[0] == 1).sum()) > 0
    (1, True)
    >>> hs.undo("run1", "front", 0, base_version=1).version
    2
"""

from __future__ import annotations

import json
import time
import zlib
from dataclasses import dataclass

import numpy as np

from .holds import apply_stroke, check_class_map, pack_bits, rasterise_stroke, stroke_work, unpack_bits
from .store import ConflictError, LabelError, LabelStore, check_index

__all__ = ["HoldStore", "StrokeResult", "HoldState", "StrokeRecord", "holds_scope", "ConflictError", "LabelError"]

HOLDS_FAMILY = "holds"
MAX_POINTS = 100_000
#: the most pixel tests (segments x brush box, clipped to the image) a stroke without pixels may
#: cost the server to rasterise (about a second); a stroke with its pixels costs none
MAX_STROKE_WORK = 50_000_000


def holds_scope(camera: str, image: int) -> str:
    """The label-store scope of one camera image."""
    return f"{HOLDS_FAMILY}/{camera}/{int(image)}"


@dataclass(frozen=True)
class StrokeResult:
    """Answer to an accepted stroke: the version it produced, the version before it (``prev_version
    != version - 1`` never happens; a client whose own last known version differs from
    ``prev_version`` learns that another tab painted in between), its id and whether it was a retry."""

    stroke_id: int
    version: int
    prev_version: int
    duplicate: bool


@dataclass(frozen=True)
class HoldState:
    session: str
    camera: str
    image: int
    version: int
    width: int | None
    height: int | None
    n_strokes: int
    n_active: int
    can_undo: bool
    can_redo: bool

    def to_dict(self) -> dict:
        return dict(self.__dict__)


@dataclass(frozen=True)
class StrokeRecord:
    id: int
    version: int
    created_at: float
    client_id: str
    tool: str
    class_id: int
    radius: float
    points: list
    bbox: tuple[int, int, int, int]
    active: bool
    pixels: np.ndarray  # (h, w) bool for brush / eraser, (H, W) uint8 class map for import


def _encode_mask(mask: np.ndarray) -> bytes:
    return zlib.compress(np.ascontiguousarray(mask, dtype=np.uint8).tobytes(), 1)


def _decode_mask(blob: bytes, width: int, height: int) -> np.ndarray:
    return np.frombuffer(zlib.decompress(blob), dtype=np.uint8).reshape(height, width).copy()


def _check_ident(name: str, value) -> str:
    if not isinstance(value, str) or not value or "/" in value or len(value) > 256:
        raise LabelError(f"{name}: expected a non-empty name without '/', found {value!r}")
    return value


def _check_image_index(image) -> int:
    return check_index(image, "image", "an image index")


class HoldStore:
    """Hold strokes and masks in a :class:`LabelStore` database (see the module docstring)."""

    def __init__(self, store: LabelStore):
        if int(store.schema_version) < 2:
            raise LabelError(f"db_path {store.path}: expected label-store schema >= 2 (hold strokes), found {store.schema_version}")
        self.store = store

    # ------------------------------------------------------------------ reads
    def mask(self, session: str, camera: str, image: int) -> tuple[np.ndarray | None, int]:
        """The materialised class map ``(H, W) uint8`` (None before the first stroke) and its version."""
        scope = holds_scope(_check_ident("camera", camera), _check_image_index(image))
        with self.store.read() as conn:
            version = LabelStore._version(conn, session, scope)
            row = conn.execute(
                "SELECT width, height, mask FROM hold_masks WHERE session=? AND camera=? AND image=?",
                (session, camera, int(image)),
            ).fetchone()
        if row is None:
            return None, version
        return _decode_mask(row["mask"], row["width"], row["height"]), version

    def state(self, session: str, camera: str, image: int) -> HoldState:
        scope = holds_scope(_check_ident("camera", camera), _check_image_index(image))
        with self.store.read() as conn:
            version = LabelStore._version(conn, session, scope)
            row = conn.execute(
                "SELECT width, height FROM hold_masks WHERE session=? AND camera=? AND image=?", (session, camera, int(image))
            ).fetchone()
            n, n_active = conn.execute(
                "SELECT COUNT(*), COALESCE(SUM(active), 0) FROM hold_strokes WHERE session=? AND camera=? AND image=?",
                (session, camera, int(image)),
            ).fetchone()
            can_undo, can_redo = self.store.can_undo_redo(session, scope, conn)
        return HoldState(
            session=session, camera=camera, image=int(image), version=version,
            width=None if row is None else int(row["width"]), height=None if row is None else int(row["height"]),
            n_strokes=int(n), n_active=int(n_active), can_undo=can_undo, can_redo=can_redo,
        )

    def strokes(self, session: str, camera: str, image: int, active_only: bool = False) -> list[StrokeRecord]:
        """The stroke log of one image in order (oldest first)."""
        q = "SELECT * FROM hold_strokes WHERE session=? AND camera=? AND image=?"
        if active_only:
            q += " AND active=1"
        with self.store.read() as conn:
            rows = conn.execute(q + " ORDER BY id", (session, camera, int(image))).fetchall()
            dims = conn.execute(
                "SELECT width, height FROM hold_masks WHERE session=? AND camera=? AND image=?", (session, camera, int(image))
            ).fetchone()
        out = []
        for r in rows:
            if r["tool"] == "import":
                px = _decode_mask(r["pixels"], dims["width"], dims["height"])
            else:
                px = unpack_bits(zlib.decompress(r["pixels"]), r["w"], r["h"])
            out.append(StrokeRecord(
                id=r["id"], version=r["version"], created_at=r["created_at"], client_id=r["client_id"], tool=r["tool"],
                class_id=r["class_id"], radius=r["radius"], points=json.loads(r["points"]),
                bbox=(r["x0"], r["y0"], r["w"], r["h"]), active=bool(r["active"]), pixels=px,
            ))
        return out

    def painted_images(self, session: str | None = None) -> list[dict]:
        """Images that have a mask: ``[{session, camera, image, width, height, version}]``."""
        q = "SELECT m.session, m.camera, m.image, m.width, m.height, COALESCE(v.version, 0) AS version FROM hold_masks m " \
            "LEFT JOIN versions v ON v.session = m.session AND v.scope = 'holds/' || m.camera || '/' || m.image"
        args: tuple = ()
        if session is not None:
            q += " WHERE m.session=?"
            args = (session,)
        with self.store.read() as conn:
            rows = conn.execute(q + " ORDER BY m.session, m.camera, m.image", args).fetchall()
        return [dict(r) for r in rows]

    # ------------------------------------------------------------------ writes
    def add_stroke(
        self,
        session: str,
        camera: str,
        image: int,
        shape: tuple[int, int],
        tool: str,
        class_id: int,
        radius: float,
        points,
        bbox: tuple[int, int, int, int] | None = None,
        bits: np.ndarray | None = None,
        client_id: str = "",
        client_stroke_id: str | None = None,
    ) -> StrokeResult:
        """Append one stroke (brush: paints ``class_id`` 1..3; eraser: paints 0).

        shape: (H, W) of the image. ``bbox`` = (x0, y0, w, h) and ``bits: (h, w) bool`` are the exact
        pixels the painter saw (from the browser); when omitted they are rasterised from ``points``
        (``(K, 2)`` x, y px) and ``radius`` with :func:`~terrainstudio.labels.holds.rasterise_stroke`.
        """
        camera = _check_ident("camera", camera)
        image = _check_image_index(image)
        H, W = (int(shape[0]), int(shape[1]))
        if tool not in ("brush", "eraser"):
            raise LabelError(f"tool: expected 'brush' or 'eraser', found {tool!r}")
        try:
            class_id = int(class_id)
        except (TypeError, ValueError):
            raise LabelError(f"class_id: expected 1 foot, 2 hand or 3 both, found {class_id!r}") from None
        if tool == "brush" and class_id not in (1, 2, 3):
            raise LabelError(f"class_id: expected 1 foot, 2 hand or 3 both for a brush stroke, found {class_id}")
        value = class_id if tool == "brush" else 0
        try:
            radius = float(radius)
        except (TypeError, ValueError):
            raise LabelError(f"radius: expected a brush radius in px, found {radius!r}") from None
        if not (0 < radius <= 1000):
            raise LabelError(f"radius: expected a brush radius in (0, 1000] px, found {radius}")
        try:
            pts = np.asarray([] if points is None else points, dtype=np.float64).reshape(-1, 2)
        except (TypeError, ValueError):
            raise LabelError(f"points: expected a list of (x, y) points, found {str(points)[:80]!r}") from None
        if len(pts) > MAX_POINTS or not np.isfinite(pts).all():
            raise LabelError(f"points: expected at most {MAX_POINTS} finite (x, y) points, found {len(pts)}")
        if bits is None:
            if len(pts) == 0:
                raise LabelError("points: expected at least one (x, y) point when no pixels are given, found none")
            work = stroke_work(pts, radius, (H, W))
            if work > MAX_STROKE_WORK:
                raise LabelError(f"points: expected a stroke of at most {MAX_STROKE_WORK} pixel tests (segments x the brush's "
                                 f"box, clipped to the image) to rasterise, found {work}; send fewer points, or its pixels")
            bbox, bits = rasterise_stroke(pts, radius, (H, W))
        else:
            if bbox is None:
                raise LabelError("bbox: expected (x0, y0, w, h) with the stroke's pixels, found none")
            x0, y0, w, h = (int(v) for v in bbox)
            bits = np.asarray(bits, dtype=bool)
            if w < 0 or h < 0 or x0 < 0 or y0 < 0 or x0 + w > W or y0 + h > H:
                raise LabelError(f"bbox: expected a box inside the {W} x {H} image, found {(x0, y0, w, h)}")
            if bits.shape != (h, w):
                raise LabelError(f"pixels: expected a ({h}, {w}) bit mask for bbox {(x0, y0, w, h)}, found {bits.shape}")
            bbox = (x0, y0, w, h)
        if client_stroke_id is not None and (not isinstance(client_stroke_id, str) or len(client_stroke_id) > 128):
            raise LabelError(f"client_stroke_id: expected a string of at most 128 characters, found {client_stroke_id!r}")
        scope = holds_scope(camera, image)
        payload_pts = json.dumps(np.round(pts, 2).tolist())
        blob = zlib.compress(pack_bits(bits), 6)
        with self.store.transaction() as conn:
            if client_stroke_id:
                dup = conn.execute(
                    "SELECT id, version FROM hold_strokes WHERE session=? AND camera=? AND image=? AND client_stroke_id=?",
                    (session, camera, image, client_stroke_id),
                ).fetchone()
                if dup is not None:
                    return StrokeResult(int(dup["id"]), int(dup["version"]), int(dup["version"]) - 1, True)
            mask = self._load_mask(conn, session, camera, image, (H, W))
            prev = LabelStore._version(conn, session, scope)
            cur = conn.execute(
                "INSERT INTO hold_strokes(session, camera, image, version, created_at, client_id, client_stroke_id, tool, "
                "class_id, radius, points, x0, y0, w, h, pixels, active) VALUES (?,?,?,?,?,?,?,?,?,?,?,?,?,?,?,?,1)",
                (session, camera, image, prev + 1, time.time(), str(client_id or ""), client_stroke_id, tool, value, radius,
                 payload_pts, *bbox, blob),
            )
            sid = int(cur.lastrowid)
            version = self.store.record_edit(conn, session, scope, None, "stroke", {"stroke_id": sid}, client_id)
            if version != prev + 1:  # pragma: no cover - BEGIN IMMEDIATE serialises writers
                raise LabelError(f"version: expected {prev + 1}, found {version}")
            apply_stroke(mask, bbox, bits, value)
            self._save_mask(conn, session, camera, image, mask)
        return StrokeResult(sid, version, prev, False)

    def import_mask(
        self, session: str, camera: str, image: int, mask: np.ndarray, base_version: int | None = None, client_id: str = ""
    ) -> int:
        """Replace the mask of one image by ``mask: (H, W)`` class map, as one undoable ``import`` stroke.

        ``base_version`` (optional) refuses the import with ConflictError when the image changed since.
        Returns the new version.
        """
        camera = _check_ident("camera", camera)
        image = _check_image_index(image)
        mask = check_class_map("mask", mask)
        H, W = mask.shape
        scope = holds_scope(camera, image)
        with self.store.transaction() as conn:
            old = conn.execute(
                "SELECT width, height FROM hold_masks WHERE session=? AND camera=? AND image=?", (session, camera, image)
            ).fetchone()
            if old is not None and (old["height"], old["width"]) != (H, W):
                raise LabelError(f"mask: expected the image's {old['width']} x {old['height']} px, found {W} x {H}")
            prev = LabelStore.check_version(conn, session, scope, base_version)
            cur = conn.execute(
                "INSERT INTO hold_strokes(session, camera, image, version, created_at, client_id, tool, class_id, radius, "
                "points, x0, y0, w, h, pixels, active) VALUES (?,?,?,?,?,?,'import',0,0,'[]',0,0,?,?,?,1)",
                (session, camera, image, prev + 1, time.time(), str(client_id or ""), W, H, _encode_mask(mask)),
            )
            version = self.store.record_edit(conn, session, scope, None, "import", {"stroke_id": int(cur.lastrowid)}, client_id)
            self._save_mask(conn, session, camera, image, mask)
        return version

    def undo(self, session: str, camera: str, image: int, base_version: int | None, client_id: str = "") -> HoldState:
        """Undo the latest active stroke of the image (ConflictError when ``base_version`` is stale)."""
        scope = holds_scope(_check_ident("camera", camera), _check_image_index(image))
        self.store.undo_scope(session, scope, base_version, client_id)
        return self.state(session, camera, image)

    def redo(self, session: str, camera: str, image: int, base_version: int | None, client_id: str = "") -> HoldState:
        """Redo the most recently undone stroke (ConflictError when ``base_version`` is stale)."""
        scope = holds_scope(_check_ident("camera", camera), _check_image_index(image))
        self.store.redo_scope(session, scope, base_version, client_id)
        return self.state(session, camera, image)

    # ------------------------------------------------------------------ internals
    @staticmethod
    def _load_mask(conn, session: str, camera: str, image: int, shape: tuple[int, int]) -> np.ndarray:
        row = conn.execute(
            "SELECT width, height, mask FROM hold_masks WHERE session=? AND camera=? AND image=?", (session, camera, image)
        ).fetchone()
        if row is None:
            return np.zeros(shape, dtype=np.uint8)
        if (row["height"], row["width"]) != tuple(shape):
            raise LabelError(f"shape: expected the stored mask's {row['height']} x {row['width']}, found {tuple(shape)}")
        return _decode_mask(row["mask"], row["width"], row["height"])

    @staticmethod
    def _save_mask(conn, session: str, camera: str, image: int, mask: np.ndarray) -> None:
        conn.execute(
            "INSERT INTO hold_masks(session, camera, image, width, height, mask, updated_at) VALUES (?,?,?,?,?,?,?) "
            "ON CONFLICT(session, camera, image) DO UPDATE SET mask=excluded.mask, updated_at=excluded.updated_at",
            (session, camera, image, mask.shape[1], mask.shape[0], _encode_mask(mask), time.time()),
        )

    @classmethod
    def rematerialise(cls, conn, session: str, camera: str, image: int) -> np.ndarray:
        """Rebuild the mask from the active strokes in log order (after undo / redo)."""
        dims = conn.execute(
            "SELECT width, height FROM hold_masks WHERE session=? AND camera=? AND image=?", (session, camera, image)
        ).fetchone()
        if dims is None:
            raise LabelError(f"image: no hold mask for {camera}/{image} of {session!r}")
        W, H = int(dims["width"]), int(dims["height"])
        rows = conn.execute(
            "SELECT id, tool, class_id, x0, y0, w, h, pixels FROM hold_strokes WHERE session=? AND camera=? AND image=? "
            "AND active=1 ORDER BY id",
            (session, camera, image),
        ).fetchall()
        start = 0
        for k in range(len(rows) - 1, -1, -1):  # replay from the latest active import
            if rows[k]["tool"] == "import":
                start = k
                break
        mask = np.zeros((H, W), dtype=np.uint8)
        for r in rows[start:]:
            if r["tool"] == "import":
                mask = _decode_mask(r["pixels"], W, H)
            else:
                bits = unpack_bits(zlib.decompress(r["pixels"]), r["w"], r["h"])
                apply_stroke(mask, (r["x0"], r["y0"], r["w"], r["h"]), bits, r["class_id"])
        cls._save_mask(conn, session, camera, image, mask)
        return mask


def _holds_undo(conn, session: str, scope: str, payload: dict, direction: str) -> None:
    """Undo handler of the ``holds`` scope family: toggle the stroke, rebuild the mask."""
    _, camera, image = scope.split("/", 2)
    conn.execute("UPDATE hold_strokes SET active=? WHERE id=?", (1 if direction == "redo" else 0, int(payload["stroke_id"])))
    HoldStore.rematerialise(conn, session, camera, int(image))


LabelStore.register_undo_handler(HOLDS_FAMILY, _holds_undo)
