"""CoT map of a whole area from an aerial coloured scan (doc 003 Fig. 1: the annotated aerial cost map).

The scan is binned into square cells of ``resolution`` metres (axis 0 = x, axis 1 = y, cell
centres at ``origin + (i + 0.5) res``, the project's grid convention); each cell with points is
described at its point nearest to the cell centre (:func:`~.features.compute_features` over the
whole scan, the map frame's horizontal plane as the ground plane) and one learner of a
:class:`~.model.CotModel` predicts its CoT. Cells without points are NaN.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from .dataset import MAP_PLANE
from .features import compute_features

__all__ = ["CotMap", "cot_map", "cot_along_path"]


@dataclass
class CotMap:
    """A predicted CoT map.

    Attributes:
        cot: ``(H, W)`` float32 predicted CoT (NaN = no scan point in the cell).
        elevation: ``(H, W)`` float32 mean height of the scan points of the cell.
        origin: ``(x0, y0)`` of the map's lower corner; resolution: cell size (m).
        learner: the ``LEARNER/COLOUR/GEOMETRY`` that predicted it.
    """

    cot: np.ndarray
    elevation: np.ndarray
    origin: tuple[float, float]
    resolution: float
    learner: str

    def cell_centres(self) -> tuple[np.ndarray, np.ndarray]:
        H, W = self.cot.shape
        return (self.origin[0] + (np.arange(H) + 0.5) * self.resolution, self.origin[1] + (np.arange(W) + 0.5) * self.resolution)

    def sample(self, xy) -> np.ndarray:
        """Nearest-cell CoT at ``xy (N, 2)`` (NaN outside)."""
        xy = np.asarray(xy, np.float64).reshape(-1, 2)
        i = np.floor((xy[:, 0] - self.origin[0]) / self.resolution).astype(np.int64)
        j = np.floor((xy[:, 1] - self.origin[1]) / self.resolution).astype(np.int64)
        H, W = self.cot.shape
        ok = (i >= 0) & (i < H) & (j >= 0) & (j < W)
        out = np.full(len(xy), np.nan)
        out[ok] = self.cot[i[ok], j[ok]]
        return out


def cot_map(xyz, rgb, model, key=None, resolution: float = 0.5, chunk: int = 200_000, progress=None) -> CotMap:
    """Predict the CoT map of a scan.

    Args:
        xyz: ``(N, 3)`` map-frame points; rgb: ``(N, 3)`` colours in 0..1.
        model: a :class:`~.model.CotModel`; key: ``(learner, colour, geometry)`` (None: ``model.best()``).
        resolution: cell size (m).
        progress: ``progress(stage, done, total)`` after each step (``"features"`` 0 / 1, then
            ``"predicting"`` per ``chunk`` cells); it may raise to stop the map (a cancelled job).
    """
    progress = progress or (lambda stage, done, total: None)
    xyz = np.asarray(xyz, np.float64)
    if len(xyz) == 0:
        raise ValueError("aerial scan: expected points, found none")
    if resolution <= 0:
        raise ValueError(f"resolution: expected a positive cell size in metres, found {resolution}")
    key = tuple(key) if key is not None else model.best()
    lo = np.floor(xyz[:, :2].min(0) / resolution) * resolution
    ij = np.floor((xyz[:, :2] - lo) / resolution).astype(np.int64)
    H, W = (ij.max(0) + 1).tolist()
    cell = ij[:, 0] * W + ij[:, 1]
    centre = lo + (ij + 0.5) * resolution
    d2 = ((xyz[:, :2] - centre) ** 2).sum(1)
    # the point nearest each cell centre: sort by (cell, distance), first of each cell
    order = np.lexsort((d2, cell))
    first = order[np.r_[True, cell[order][1:] != cell[order][:-1]]]
    cnt = np.bincount(cell, minlength=H * W)
    zsum = np.bincount(cell, weights=xyz[:, 2], minlength=H * W)
    elev = np.where(cnt > 0, zsum / np.maximum(cnt, 1), np.nan).reshape(H, W).astype(np.float32)
    progress("features", 0, 1)
    F, _ = compute_features(xyz, rgb, queries=xyz[first], plane=MAP_PLANE)
    progress("features", 1, 1)
    starts = range(0, len(F), chunk)
    pred = []
    for n, a in enumerate(starts):
        pred.append(model.predict(key, F[a:a + chunk]))
        progress("predicting", n + 1, len(starts))
    pred = np.concatenate(pred)
    cot = np.full(H * W, np.nan, np.float32)
    cot[cell[first]] = pred
    return CotMap(cot.reshape(H, W), elev, (float(lo[0]), float(lo[1])), float(resolution), "/".join(key))


def cot_along_path(cmap: CotMap, xy) -> np.ndarray:
    """The map's CoT under each path position ``xy (S, 2)`` (for comparison with the measured CoT)."""
    return cmap.sample(xy)
