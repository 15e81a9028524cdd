"""The terrain-label overlay of the 3D view, as plain arrays (no viser).

The labels area's propagation (:func:`terrainstudio.labels.propagate.propagate`) writes into
``<session>/derived/labels``:

* ``label_map.npz`` -- ``label (H, W) uint8`` (axis 0 = x, axis 1 = y, 0 = unlabelled),
  ``resolution``, ``center`` of a world grid (frame ``map``);
* ``footholds.npz`` -- ``center (P, 3)`` world, ``frame``, ``class_id (P,)``, ``source``.

The overlay draws the labelled cells that lie on the terrain shown as quads in their class colour
(one mesh per class: the colour and the layer's opacity are node properties, so recolouring or a
new opacity sends no geometry), draped on the shown map (its four corners take the map's world z,
bilinear) and raised a little so they stay visible above it; and all footholds of the run as
class-coloured points.

Example:
    >>> import numpy as np
    >>> ov = LabelOverlay(np.array([[0, 2], [0, 0]], np.uint8), 0.5, (0.0, 0.0), np.zeros((0, 3)), np.zeros(0, np.uint8), "k")
    >>> ov.labelled_cells().tolist()
    [[0, 1]]
    >>> ov.cell_center(0, 1).tolist()
    [-0.25, 0.25]
"""

from __future__ import annotations

import os
from dataclasses import dataclass
from pathlib import Path

import numpy as np

__all__ = [
    "LABEL_DIR",
    "UNKNOWN_CLASS_RGB",
    "LabelOverlay",
    "load_label_overlay",
    "class_color_lut",
    "label_cells_mesh",
]

LABEL_DIR = Path("derived") / "labels"
UNKNOWN_CLASS_RGB = (200, 200, 200)  # a class id that is not (any more) in the vocabulary


@dataclass
class LabelOverlay:
    """A session's propagated labels: the world label grid and the footholds.

    Attributes:
        label: ``(H, W)`` uint8 class ids (axis 0 = x, axis 1 = y, 0 = unlabelled).
        resolution: cell size (m); center: world ``(x, y)`` of the grid centre.
        foothold_center: ``(P, 3)`` world positions; foothold_class: ``(P,)`` class ids.
        key: identifies the files' version (paths + modification times + sizes).
    """

    label: np.ndarray
    resolution: float
    center: tuple[float, float]
    foothold_center: np.ndarray
    foothold_class: np.ndarray
    key: str

    @property
    def shape(self) -> tuple[int, int]:
        return tuple(int(v) for v in self.label.shape)  # type: ignore[return-value]

    @property
    def origin(self) -> np.ndarray:
        """World ``(x, y)`` of the lower corner of cell ``(0, 0)``."""
        return np.asarray(self.center, float) - np.asarray(self.shape, float) * self.resolution / 2.0

    def labelled_cells(self) -> np.ndarray:
        """``(C, 2)`` int ``(i, j)`` of the labelled cells (row-major order)."""
        return np.argwhere(self.label > 0)

    def cell_center(self, i, j) -> np.ndarray:
        """World ``(..., 2)`` centre of cell(s) ``(i, j)``."""
        ij = np.stack(np.broadcast_arrays(np.asarray(i, float), np.asarray(j, float)), -1)
        return self.origin + (ij + 0.5) * self.resolution

    def class_at(self, xy) -> np.ndarray:
        """Class id ``(*S,)`` (0 = unlabelled or outside) of the cells under world points ``xy: (*S, 2)``."""
        xy = np.asarray(xy, float)
        ij = np.floor((xy - self.origin) / self.resolution).astype(np.int64)
        H, W = self.shape
        ok = (ij[..., 0] >= 0) & (ij[..., 0] < H) & (ij[..., 1] >= 0) & (ij[..., 1] < W)
        out = np.zeros(xy.shape[:-1], np.uint8)
        out[ok] = self.label[ij[ok][:, 0], ij[ok][:, 1]]
        return out


def _file_key(*paths: Path) -> str | None:
    parts = []
    for p in paths:
        try:
            st = os.stat(p)
        except FileNotFoundError:
            parts.append(f"{p.name}:-")
            continue
        parts.append(f"{p.name}:{st.st_mtime_ns}:{st.st_size}")
    return "|".join(parts)


def load_label_overlay(session_path, cache: dict | None = None) -> LabelOverlay | None:
    """The propagated labels of the session at ``session_path`` (None before any propagation).

    ``cache``: a dict reused between calls; the files are read again only when their modification
    time or size changed (one ``stat`` per file otherwise), so calling this on every frame is cheap.
    A malformed file raises ValueError naming it.
    """
    d = Path(session_path) / LABEL_DIR
    pm, pf = d / "label_map.npz", d / "footholds.npz"
    if not pm.is_file():
        return None
    key = f"{session_path}|" + _file_key(pm, pf)
    if cache is not None and cache.get("key") == key:
        return cache["overlay"]
    try:
        with np.load(pm, allow_pickle=False) as z:
            label = np.asarray(z["label"])
            res = float(z["resolution"])
            center = tuple(float(v) for v in np.asarray(z["center"], float).reshape(-1)[:2])
    except Exception as exc:
        raise ValueError(f"{pm}: expected label (H, W) uint8, resolution, center, found an unreadable file ({exc})") from exc
    if label.ndim != 2 or not np.issubdtype(label.dtype, np.integer):
        raise ValueError(f"{pm}: label: expected an (H, W) integer array, found {label.dtype} {label.shape}")
    if not (res > 0 and len(center) == 2):
        raise ValueError(f"{pm}: expected resolution > 0 and a 2-vector center, found {res}, {center}")
    fc, fk = np.zeros((0, 3)), np.zeros(0, np.uint8)
    if pf.is_file():
        try:
            with np.load(pf, allow_pickle=False) as z:
                fc = np.asarray(z["center"], float).reshape(-1, 3)
                fk = np.asarray(z["class_id"]).reshape(-1).astype(np.uint8)
        except Exception as exc:
            raise ValueError(f"{pf}: expected center (P, 3) and class_id (P,), found an unreadable file ({exc})") from exc
        if len(fc) != len(fk):
            raise ValueError(f"{pf}: class_id: expected {len(fc)} values (one per foothold), found {len(fk)}")
    ov = LabelOverlay(label.astype(np.uint8, copy=False), res, center, fc, fk, key)  # type: ignore[arg-type]
    if cache is not None:
        cache["key"], cache["overlay"] = key, ov
    return ov


def class_color_lut(classes) -> np.ndarray:
    """``(256, 3)`` uint8 RGB per class id from a vocabulary (objects or dicts with ``id`` and
    ``color`` ``"#rrggbb"``); ids not in it get :data:`UNKNOWN_CLASS_RGB`."""
    lut = np.tile(np.array(UNKNOWN_CLASS_RGB, np.uint8), (256, 1))
    lut[0] = 0
    for c in classes or []:
        cid = int(c["id"] if isinstance(c, dict) else c.id)
        col = str(c["color"] if isinstance(c, dict) else c.color)
        if not (1 <= cid <= 255):
            raise ValueError(f"class id: expected 1..255, found {cid}")
        if len(col) != 7 or col[0] != "#":
            raise ValueError(f"class {cid} color: expected '#rrggbb', found {col!r}")
        lut[cid] = (int(col[1:3], 16), int(col[3:5], 16), int(col[5:7], 16))
    return lut


def _nearest_z(xy: np.ndarray, pts: np.ndarray) -> np.ndarray:
    if len(pts) == 0:
        return np.zeros(len(xy))
    from scipy.spatial import cKDTree

    _, idx = cKDTree(pts[:, :2]).query(xy, k=1)
    return pts[idx, 2]


def _first_known(surfaces, xy: np.ndarray) -> np.ndarray:
    z = np.full(len(xy), np.nan)
    for s in surfaces:
        todo = ~np.isfinite(z)
        if not todo.any():
            break
        z[todo] = np.asarray(s.sample_world(xy[todo]), float)
    return z


def label_cells_mesh(ov: LabelOverlay, surfaces=(), lift: float = 0.03):
    """Quads of the labelled cells on the terrain, sorted by class.

    Args:
        ov: the overlay.
        surfaces: maps to drape on, in order of preference: objects with ``sample_world(xy (*S, 2))
            -> (*S,)`` world z (NaN where unknown), e.g. :class:`~terrainstudio.viz.scene_data.PlacedMap`.
            A cell is drawn where a surface knows the height at its centre (the labels lie on the
            terrain shown; elsewhere the footholds show them); its corners take the surface's z
            there (the centre's z where a corner is unknown), so neighbouring quads join. Without
            surfaces (a session without maps) every labelled cell is drawn at the z of the nearest
            foothold (0 without footholds).
        lift: metres above the surface.

    Returns:
        ``vertices (4C, 3)`` float32 (corners of cell c at ``4c .. 4c+3``), ``faces (2C, 3)`` uint32
        (counter-clockwise from +z), ``class_id (C,)`` uint8 (ascending), ``cells (C, 2)`` int, and
        ``draped (4C,)`` bool (corner z read from a surface).
    """
    cells = ov.labelled_cells()
    surfaces = list(surfaces)
    centres = ov.cell_center(cells[:, 0], cells[:, 1]).reshape(-1, 2)
    if surfaces:
        zc = _first_known(surfaces, centres)
        keep = np.isfinite(zc)
        cells, centres, zc = cells[keep], centres[keep], zc[keep]
    else:
        zc = _nearest_z(centres, ov.foothold_center)
    cls = ov.label[cells[:, 0], cells[:, 1]]
    order = np.argsort(cls, kind="stable")
    cells, zc, cls = cells[order], zc[order], cls[order]
    C = len(cells)
    if C == 0:
        return (np.zeros((0, 3), np.float32), np.zeros((0, 3), np.uint32), np.zeros(0, np.uint8), cells,
                np.zeros(0, bool))
    off = np.array([[0, 0], [1, 0], [1, 1], [0, 1]], np.int64)  # (i, j) corner offsets, CCW in (x, y)
    corner_ij = (cells[:, None, :] + off[None]).reshape(-1, 2)  # (4C, 2) corner-grid indices
    if surfaces:
        # each corner is shared by up to four cells: sample the unique ones once
        W1 = ov.shape[1] + 1
        lin = corner_ij[:, 0] * W1 + corner_ij[:, 1]
        uniq, inv = np.unique(lin, return_inverse=True)
        uxy = ov.origin + np.stack([uniq // W1, uniq % W1], -1) * ov.resolution
        z = _first_known(surfaces, uxy)[inv]
        draped = np.isfinite(z)
        z = np.where(draped, z, np.repeat(zc, 4))
    else:
        z = np.repeat(zc, 4)
        draped = np.zeros(len(z), bool)
    v = np.empty((4 * C, 3), np.float32)
    v[:, :2] = ov.origin + corner_ij * ov.resolution
    v[:, 2] = z + lift
    base = (np.arange(C, dtype=np.uint32) * 4)[:, None]
    f = np.empty((2 * C, 3), np.uint32)
    f[0::2] = base + np.array([0, 1, 2], np.uint32)
    f[1::2] = base + np.array([0, 2, 3], np.uint32)
    return v, f, cls, cells, draped
