"""Keyframe heightmaps from registered scans (doc 000 sec. IV-A), built with the core DEM code.

Given every scan as world points with its time, and the robot poses:

* the **sparse input** at keyframe time ``t`` is the DEM of the points of all scans taken up to
  ``t`` (the measurements available then);
* the **ground truth** is the DEM of the points of *all* scans of the run (it contains future
  measurements, so it is denser);

both transformed into the robot-centric frame at ``t`` (origin at base_link, yaw-aligned,
gravity-aligned), with the ceiling removed (points higher than ``ceiling`` above base_link are
dropped) and binned into ``shape`` cells of ``resolution`` by :func:`terrainstudio.core.dem.build_dem`.

World points are kept as float32 *relative to an origin* (the first pose) so that georeferenced
coordinates (e.g. 6e5 m eastings in LAS files) keep millimetre precision.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from terrainstudio.core.dem import DEM_STATISTICS, build_dem
from terrainstudio.core.gapfill import FILL_METHODS, fill_heightmap

from .errors import ImporterError

__all__ = ["MapConfig", "ScanAccumulator", "select_keyframes", "keyframe_maps"]


@dataclass
class MapConfig:
    """How keyframe heightmaps are built.

    Attributes:
        resolution: cell size [m] (doc 000 / 002: 0.1).
        shape: ``(H, W)`` cells (doc 000: 256 x 256).
        ceiling: points higher than this above base_link are dropped [m]; None keeps all.
        statistic: DEM cell value: ``max`` (doc 000), ``mean`` or ``upper`` (mean + 2 var, doc 002).
        keyframe_spacing: travelled distance between keyframes [m].
        keyframe_every_s: if set, a keyframe every so many seconds instead.
        min_range, max_range: keep scan points whose distance to the sensor is within [m].
        fill: None, ``"linear"`` or ``"plane"``: fill small holes of the ground truth.
        fill_max_hole_cells: largest hole that is filled.
    """

    resolution: float = 0.1
    shape: tuple[int, int] = (256, 256)
    ceiling: float | None = 2.0
    statistic: str = "max"
    keyframe_spacing: float = 1.0
    keyframe_every_s: float | None = None
    min_range: float = 0.3
    max_range: float | None = None
    fill: str | None = None
    fill_max_hole_cells: int = 9
    extra: dict = field(default_factory=dict)

    def check(self) -> "MapConfig":
        if not (self.resolution > 0):
            raise ImporterError(f"map.resolution: expected a positive cell size in m, found {self.resolution}")
        if len(self.shape) != 2 or min(self.shape) <= 0:
            raise ImporterError(f"map.shape: expected [H, W] positive integers, found {self.shape}")
        self.shape = (int(self.shape[0]), int(self.shape[1]))
        if self.statistic not in DEM_STATISTICS:
            raise ImporterError(f"map.statistic: expected one of {DEM_STATISTICS}, found {self.statistic!r}")
        if not (self.keyframe_spacing > 0):
            raise ImporterError(f"map.keyframe_spacing: expected a positive distance in m, found {self.keyframe_spacing}")
        if self.keyframe_every_s is not None and not (self.keyframe_every_s > 0):
            raise ImporterError(f"map.keyframe_every_s: expected a positive number of seconds, found {self.keyframe_every_s}")
        if self.fill is not None and self.fill not in FILL_METHODS:
            raise ImporterError(f"map.fill: expected one of {FILL_METHODS} or null, found {self.fill!r}")
        return self


class ScanAccumulator:
    """All scans of a run as world points (float32, relative to ``origin``) in time order."""

    def __init__(self, origin) -> None:
        self.origin = np.asarray(origin, np.float64).reshape(3)
        self._chunks: list[np.ndarray] = []
        self._times: list[int] = []
        self._counts: list[int] = []
        self._points: np.ndarray | None = None

    def add(self, t_ns: int, points_world) -> None:
        """``points_world: (P, >=3)`` float64 map-frame points of one scan taken at ``t_ns``."""
        if self._times and t_ns < self._times[-1]:
            raise ValueError(f"t_ns: expected scans in time order, found {t_ns} after {self._times[-1]}")
        p = (np.asarray(points_world, np.float64)[:, :3] - self.origin).astype(np.float32)
        self._chunks.append(p)
        self._times.append(int(t_ns))
        self._counts.append(len(p))
        self._points = None

    @property
    def n_scans(self) -> int:
        return len(self._times)

    @property
    def points(self) -> np.ndarray:
        """``(P, 3)`` float32 relative world points of all scans, in time order."""
        if self._points is None:
            self._points = np.concatenate(self._chunks) if self._chunks else np.zeros((0, 3), np.float32)
            self._chunks = [self._points]
        return self._points

    def count_until(self, t_ns: int) -> int:
        """Number of leading points that belong to scans taken at or before ``t_ns``."""
        n = int(np.searchsorted(np.asarray(self._times, np.int64), t_ns, side="right"))
        return int(np.sum(self._counts[:n]))


def select_keyframes(t_ns: np.ndarray, poses: np.ndarray, cfg: MapConfig) -> np.ndarray:
    """Frame numbers of keyframes: the first frame, then every ``keyframe_spacing`` m of path
    (or every ``keyframe_every_s`` s). ``t_ns: (N,)``, ``poses: (N, 6)`` -> ``(K,)`` int64."""
    N = len(t_ns)
    if N == 0:
        return np.zeros(0, np.int64)
    if cfg.keyframe_every_s is not None:
        key = (np.asarray(t_ns, np.int64) - t_ns[0]) * 1e-9
        step = cfg.keyframe_every_s
    else:
        d = np.linalg.norm(np.diff(np.asarray(poses)[:, :3], axis=0), axis=1)
        key = np.concatenate([[0.0], np.cumsum(d)])
        step = cfg.keyframe_spacing
    # first frame whose key reaches each multiple of step (vectorised)
    bins = np.floor(key / step + 1e-9).astype(np.int64)
    first = np.concatenate([[True], bins[1:] != bins[:-1]])
    return np.flatnonzero(first).astype(np.int64)


def _robot_centric(points_rel: np.ndarray, pose_rel: np.ndarray, radius: float) -> tuple[np.ndarray, np.ndarray]:
    """World points (relative to the origin) near the pose -> gravity- and yaw-aligned frame there.

    Returns ``(local (M, 3) float32, index (M,))``: only points within ``radius`` (per axis) of the
    robot are transformed (a cheap box test first; the map drops the rest anyway).
    """
    dx = points_rel[:, 0] - np.float32(pose_rel[0])
    dy = points_rel[:, 1] - np.float32(pose_rel[1])
    r = np.float32(radius)
    idx = np.flatnonzero((np.abs(dx) <= r) & (np.abs(dy) <= r))
    dx, dy = dx[idx], dy[idx]
    c, s = np.float32(np.cos(pose_rel[5])), np.float32(np.sin(pose_rel[5]))
    local = np.empty((len(idx), 3), np.float32)
    local[:, 0] = c * dx + s * dy  # R^T (dx, dy) with R = Rz(yaw)
    local[:, 1] = c * dy - s * dx
    local[:, 2] = points_rel[idx, 2] - np.float32(pose_rel[2])
    return local, idx


def keyframe_maps(acc: ScanAccumulator, t_ns: np.ndarray, poses: np.ndarray, keyframes: np.ndarray, cfg: MapConfig, progress=None):
    """Yield ``(frame_index, sparse, ground_truth)`` robot-centric :class:`Heightmap` pairs.

    Args:
        acc: the run's scans in world coordinates.
        t_ns: ``(N,)`` frame times; poses: ``(N, 6)`` map-frame poses (absolute, not relative).
        keyframes: ``(K,)`` frame numbers.
        progress: optional ``callable(n_done)``.
    """
    pts = acc.points
    radius = 0.5 * np.hypot(cfg.shape[0], cfg.shape[1]) * cfg.resolution + cfg.resolution
    for n, k in enumerate(np.asarray(keyframes, np.int64)):
        pose_rel = np.asarray(poses[k], np.float64).copy()
        pose_rel[:3] -= acc.origin
        local, idx = _robot_centric(pts, pose_rel, radius)
        n_sparse = acc.count_until(int(t_ns[k]))
        kw = dict(resolution=cfg.resolution, shape=cfg.shape, frame="base_link", ceiling=cfg.ceiling, statistic=cfg.statistic)
        gt = build_dem(local, **kw)
        # idx is sorted, so the points of the scans up to t are a prefix of the selection
        sparse = build_dem(local[: int(np.searchsorted(idx, n_sparse))], **kw)
        if cfg.fill is not None:
            gt = fill_heightmap(gt, method=cfg.fill, max_hole_cells=cfg.fill_max_hole_cells)
        for hm in (sparse, gt):
            hm.meta["pose"] = [float(v) for v in poses[k]]
        yield int(k), sparse, gt
        if progress is not None:
            progress(n + 1)

