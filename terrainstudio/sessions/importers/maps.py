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

from terrainstudio.core.dem import DEM_STATISTICS
from terrainstudio.core.grid import BilinearCorners, robot_centric_xy
from terrainstudio.core.heightmap import Heightmap
from terrainstudio.core.gapfill import FILL_METHODS, fill_heightmap

from .errors import ImporterError

__all__ = [
    "MapConfig",
    "ScanAccumulator",
    "WorldGrid",
    "select_keyframes",
    "keyframe_maps",
    "keep_tiles_for",
    "crop_geometry",
    "window_cells",
    "CropSampler",
]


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
    """All scans of a run as world points (float32, relative to ``origin``) in time order.

    Each scan also keeps the robot height when it was taken (``robot_z``, absolute map z), which the
    ceiling removal of :func:`keyframe_maps` is relative to.
    """

    def __init__(self, origin) -> None:
        self.origin = np.asarray(origin, np.float64).reshape(3)
        self._chunks: list[np.ndarray] = []
        self._times: list[int] = []
        self._counts: list[int] = []
        self._robot_z: list[float] = []
        self._points: np.ndarray | None = None

    def add(self, t_ns: int, points_world, robot_z: float) -> None:
        """One scan taken at ``t_ns``.

        Args:
            points_world: ``(P, >=3)`` float64 map-frame points (absolute coordinates).
            robot_z: map-frame z of base_link when the scan was taken [m].
        """
        if self._times and t_ns < self._times[-1]:
            raise ValueError(f"t_ns: expected scans in time order, found {t_ns} after {self._times[-1]}")
        if not np.isfinite(robot_z):
            raise ValueError(f"robot_z: expected a finite height in m, found {robot_z}")
        p = (np.asarray(points_world, np.float64)[:, :3] - self.origin).astype(np.float32)
        self._chunks.append(p)
        self._times.append(int(t_ns))
        self._counts.append(len(p))
        self._robot_z.append(float(robot_z) - float(self.origin[2]))
        self._points = None

    @property
    def n_scans(self) -> int:
        return len(self._times)

    @property
    def times(self) -> np.ndarray:
        """``(S,)`` int64 scan times."""
        return np.asarray(self._times, np.int64)

    @property
    def counts(self) -> np.ndarray:
        """``(S,)`` int64 points per scan."""
        return np.asarray(self._counts, np.int64)

    @property
    def robot_z(self) -> np.ndarray:
        """``(S,)`` float64 robot z per scan, relative to ``origin``."""
        return np.asarray(self._robot_z, np.float64)

    @property
    def points(self) -> np.ndarray:
        """``(P, 3)`` float32 relative world points of all scans, in time order."""
        if self._points is None:
            self._points = np.concatenate(self._chunks) if self._chunks else np.zeros((0, 3), np.float32)
            self._chunks = [self._points]
        return self._points

    def count_until(self, t_ns: int) -> int:
        """Number of leading points that belong to scans taken at or before ``t_ns``."""
        n = int(np.searchsorted(self.times, t_ns, side="right"))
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


_TILE_SHIFT = 7  # tiles of 128 x 128 cells
_TILE = 1 << _TILE_SHIFT
_KEY_OFF = 1 << 30  # tile coordinates are shifted by this to pack (ti, tj) into one int64


def _tile_key(ti: np.ndarray, tj: np.ndarray) -> np.ndarray:
    return (ti + _KEY_OFF) * (2 * _KEY_OFF) + (tj + _KEY_OFF)


class WorldGrid:
    """A world-frame DEM accumulated point by point: per-cell running count, max, and (optionally)
    the sums of ``z - zref`` and ``(z - zref)^2`` for mean / variance.

    The infinite grid has cell ``(n, m)`` centred at ``(offset[0] + n * res, offset[1] + m * res)``
    (relative coordinates, see :class:`ScanAccumulator`). Storage is tiled (128 x 128 cells) and
    allocated on first use; with ``keep_tiles`` only those tiles are stored and points elsewhere are
    ignored (the cells no keyframe crop can reach), so memory follows the trajectory, not the
    bounding box of everything the lidar saw.

    :meth:`add` costs O(points added) plus O(tiles touched); :meth:`window` O(window cells). Both
    loop in Python over tiles only, never over points or cells.
    """

    def __init__(self, resolution: float, offset=(0.0, 0.0), moments: bool = True, keep_tiles: set[int] | None = None) -> None:
        self.res = float(resolution)
        self.offset = (float(offset[0]), float(offset[1]))
        self.moments = bool(moments)
        self.keep_tiles = keep_tiles
        self.zref: float | None = None
        self._tiles: dict[int, dict[str, np.ndarray]] = {}

    @property
    def n_tiles(self) -> int:
        return len(self._tiles)

    def cell_of(self, xy: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Integer cell ``(n, m)`` of points ``xy: (P, >=2)`` (same rounding as build_dem)."""
        n = np.floor((xy[:, 0].astype(np.float64) - self.offset[0]) / self.res + 0.5)
        m = np.floor((xy[:, 1].astype(np.float64) - self.offset[1]) / self.res + 0.5)
        return n.astype(np.int64), m.astype(np.int64)

    def tiles_for_window(self, n0: int, m0: int, h: int, w: int) -> np.ndarray:
        """Keys of the tiles that cells ``[n0, n0 + h) x [m0, m0 + w)`` lie in."""
        ti = np.arange(n0 >> _TILE_SHIFT, ((n0 + h - 1) >> _TILE_SHIFT) + 1)
        tj = np.arange(m0 >> _TILE_SHIFT, ((m0 + w - 1) >> _TILE_SHIFT) + 1)
        TI, TJ = np.meshgrid(ti, tj, indexing="ij")
        return _tile_key(TI.ravel(), TJ.ravel())

    def add(self, points: np.ndarray, z_max: np.ndarray | float | None = None) -> int:
        """Bin ``points: (P, >=3)`` into the grid; points with ``z > z_max`` (scalar or ``(P,)``),
        a non-finite coordinate, or outside ``keep_tiles`` are dropped. Returns the number binned."""
        pts = np.asarray(points)
        if len(pts) == 0:
            return 0
        z = pts[:, 2].astype(np.float64)
        ok = np.isfinite(pts[:, 0]) & np.isfinite(pts[:, 1])
        ok &= (z <= z_max) if z_max is not None else np.isfinite(z)
        if not ok.all():
            pts, z = pts[ok], z[ok]
        if len(pts) == 0:
            return 0
        n, m = self.cell_of(pts)
        ti, tj = n >> _TILE_SHIFT, m >> _TILE_SHIFT
        local = (n & (_TILE - 1)) * _TILE + (m & (_TILE - 1))
        if self.zref is None:
            self.zref = float(np.median(z[:1024]))
        # number the tiles of this batch within their bounding box (no sort); far outliers that make
        # the box huge fall back to np.unique
        ti0, tj0 = int(ti.min()), int(tj.min())
        nti, ntj = int(ti.max()) - ti0 + 1, int(tj.max()) - tj0 + 1
        if nti * ntj <= 1 << 20:
            tl = (ti - ti0) * ntj + (tj - tj0)
            ids = np.flatnonzero(np.bincount(tl, minlength=nti * ntj))
            keys = _tile_key(ti0 + ids // ntj, tj0 + ids % ntj)
            lut = np.full(nti * ntj, -1, np.int64)
        else:
            keys, tl = np.unique(_tile_key(ti, tj), return_inverse=True)
            ids = np.arange(len(keys))
            lut = np.full(len(keys), -1, np.int64)
        wanted = [q for q, k in enumerate(keys.tolist()) if self.keep_tiles is None or k in self.keep_tiles]
        if not wanted:
            return 0
        lut[ids[wanted]] = np.arange(len(wanted))
        slot = lut[tl]
        if len(wanted) < len(keys):
            sel = slot >= 0
            slot, local, z = slot[sel], local[sel], z[sel]
        # one bincount / maximum.at over the wanted tiles laid end to end, then added to each tile
        ncell = _TILE * _TILE
        size = len(wanted) * ncell
        flat = slot * ncell + local
        cnt = np.bincount(flat, minlength=size)
        mx = np.full(size, -np.inf, np.float32)
        np.maximum.at(mx, flat, z.astype(np.float32))
        if self.moments:
            d = z - self.zref
            s1 = np.bincount(flat, weights=d, minlength=size)
            s2 = np.bincount(flat, weights=d * d, minlength=size)
        for q, k in enumerate(keys[wanted].tolist()):
            t = self._tiles.get(k)
            if t is None:
                t = {"count": np.zeros(ncell, np.int32), "max": np.full(ncell, -np.inf, np.float32)}
                if self.moments:
                    t["s1"] = np.zeros(ncell)
                    t["s2"] = np.zeros(ncell)
                self._tiles[k] = t
            part = slice(q * ncell, (q + 1) * ncell)
            t["count"] += cnt[part].astype(np.int32)
            np.maximum(t["max"], mx[part], out=t["max"])
            if self.moments:
                t["s1"] += s1[part]
                t["s2"] += s2[part]
        return len(z)

    def window(self, n0: int, m0: int, h: int, w: int, statistic: str = "max") -> Heightmap:
        """Cells ``[n0, n0 + h) x [m0, m0 + w)`` as a map-frame :class:`Heightmap` (relative
        coordinates) with layers ``elevation`` (the statistic, NaN without points) and ``count``."""
        count = np.zeros((h, w), np.int32)
        val = np.full((h, w), np.nan, np.float64)
        s1 = np.zeros((h, w)) if statistic != "max" else None
        s2 = np.zeros((h, w)) if statistic == "upper" else None
        if statistic != "max" and not self.moments:
            raise ValueError(f"statistic: expected 'max' for a grid without moments, found {statistic!r}")
        for ti in range(n0 >> _TILE_SHIFT, ((n0 + h - 1) >> _TILE_SHIFT) + 1):
            for tj in range(m0 >> _TILE_SHIFT, ((m0 + w - 1) >> _TILE_SHIFT) + 1):
                t = self._tiles.get(int(_tile_key(np.int64(ti), np.int64(tj))))
                if t is None:
                    continue
                # intersection of the tile and the window, in window and in tile coordinates
                a0, a1 = max(n0, ti * _TILE), min(n0 + h, (ti + 1) * _TILE)
                b0, b1 = max(m0, tj * _TILE), min(m0 + w, (tj + 1) * _TILE)
                win = (slice(a0 - n0, a1 - n0), slice(b0 - m0, b1 - m0))
                til = (slice(a0 - ti * _TILE, a1 - ti * _TILE), slice(b0 - tj * _TILE, b1 - tj * _TILE))
                count[win] = t["count"].reshape(_TILE, _TILE)[til]
                if statistic == "max":
                    val[win] = t["max"].reshape(_TILE, _TILE)[til]
                else:
                    s1[win] = t["s1"].reshape(_TILE, _TILE)[til]
                    if s2 is not None:
                        s2[win] = t["s2"].reshape(_TILE, _TILE)[til]
        has = count > 0
        if statistic != "max":
            c = np.maximum(count, 1)
            m1 = s1 / c
            val = m1 + self.zref
            if statistic == "upper":
                val = val + 2.0 * np.maximum(s2 / c - m1 * m1, 0.0)
        val[~has] = np.nan
        center = (self.offset[0] + (n0 + (h - 1) / 2) * self.res, self.offset[1] + (m0 + (w - 1) / 2) * self.res)
        return Heightmap({"elevation": val.astype(np.float32), "count": count}, self.res, center, "map")


def crop_geometry(cfg: MapConfig) -> tuple[tuple[float, float], float]:
    """World-grid cell offset (so that a crop at the origin with yaw 0 is cell-aligned) and the
    radius [m] around base_link that a crop's bilinear samples can reach."""
    H, W = cfg.shape
    res = cfg.resolution
    offset = (0.5 * res if H % 2 == 0 else 0.0, 0.5 * res if W % 2 == 0 else 0.0)
    radius = 0.5 * np.hypot(H - 1, W - 1) * res
    return offset, radius


def window_cells(grid: WorldGrid, x: float, y: float, radius: float) -> tuple[int, int, int, int]:
    """Cells ``(n0, m0, h, w)`` of ``grid`` covering a disc of ``radius`` around ``(x, y)``, plus the
    bilinear neighbours (what :meth:`WorldGrid.window` takes)."""
    (n_lo, n_hi), (m_lo, m_hi) = (
        (int(np.floor((c - radius - o) / grid.res)) - 1, int(np.ceil((c + radius - o) / grid.res)) + 1)
        for c, o in ((x, grid.offset[0]), (y, grid.offset[1]))
    )
    return n_lo, m_lo, n_hi - n_lo + 1, m_hi - m_lo + 1


class CropSampler:
    """Where the cells of a robot-centric crop at ``(x, y, z, yaw)`` fall in a map-frame window.

    The geometry of :meth:`Heightmap.crop_robot_centric` (:func:`terrainstudio.core.grid.robot_centric_xy`)
    and the core's NaN-aware bilinear / nearest rules (:class:`terrainstudio.core.grid.BilinearCorners`),
    computed once per keyframe and applied to any number of windows and layers that share the
    window's grid (the sparse and the ground-truth window, feature channels). Tested equal to
    ``crop_robot_centric``.
    """

    def __init__(self, window: Heightmap, x: float, y: float, z: float, yaw: float, shape: tuple[int, int], resolution: float) -> None:
        self.corners = BilinearCorners(window.world_to_uv(robot_centric_xy(x, y, yaw, shape, resolution)), window.shape)
        self.shape, self.z, self.resolution = (int(shape[0]), int(shape[1])), float(z), float(resolution)
        self.pose = [float(x), float(y), float(z), float(yaw)]

    def bilinear(self, layer: np.ndarray, dtype=np.float64) -> np.ndarray:
        """``(*C, H, W)`` NaN-aware bilinear values of window layers ``(*C, Hw, Ww)``."""
        return self.corners.bilinear(layer, dtype)

    def nearest(self, layer: np.ndarray) -> np.ndarray:
        """``(*C, H, W)`` values of the containing window cells (0 outside the window)."""
        return self.corners.nearest(layer, 0)

    def crop(self, window: Heightmap) -> Heightmap:
        """Robot-centric map: ``elevation`` (bilinear, minus z; NaN where the world cell under the
        cell centre has no point) and ``count`` (nearest) of the window."""
        count = self.nearest(window.layers["count"]).astype(np.int32)
        elev = (self.bilinear(window.elevation) - self.z).astype(np.float32)
        elev[count == 0] = np.nan  # never denser than the world grid
        return Heightmap({"elevation": elev, "count": count}, self.resolution, (0.0, 0.0), "base_link", {"pose_xyz_yaw": list(self.pose)})


_CropSampler = CropSampler  # the former private name (kept for existing callers)


def keep_tiles_for(poses_rel_xy: np.ndarray, cfg: MapConfig) -> set[int]:
    """Tile keys that the crops at ``poses_rel_xy: (K, 2)`` (relative x, y) read."""
    offset, radius = crop_geometry(cfg)
    g = WorldGrid(cfg.resolution, offset)
    keys: set[int] = set()
    for x, y in np.asarray(poses_rel_xy, np.float64).reshape(-1, 2):
        keys.update(g.tiles_for_window(*window_cells(g, x, y, radius)).tolist())
    return keys


def keyframe_maps(acc: ScanAccumulator, t_ns: np.ndarray, poses: np.ndarray, keyframes: np.ndarray, cfg: MapConfig, progress=None):
    """Yield ``(frame_index, sparse, ground_truth)`` robot-centric :class:`Heightmap` pairs.

    One world-frame DEM of all scans (the ground truth) is built once, and a second one is grown
    scan by scan in time order (the sparse input): at keyframe ``k`` it holds exactly the scans taken
    at or before ``t_ns[k]``. Both are cropped robot-centric at the keyframe pose. The ceiling
    (``cfg.ceiling``) is removed per point relative to the robot z when its scan was taken. Total
    cost: O(points) binning + O(keyframes x map cells) cropping.

    Args:
        acc: the run's scans in world coordinates.
        t_ns: ``(N,)`` frame times; poses: ``(N, 6)`` map-frame poses (absolute, not relative).
        keyframes: ``(K,)`` frame numbers, in increasing order.
        progress: optional ``callable(n_done)``.

    Returns:
        a generator; each map has layers ``elevation`` (float32, NaN unknown) and ``count`` (int32
        points in the world cell under the cell centre) and ``meta["pose"]``.
    """
    keyframes = np.asarray(keyframes, np.int64)
    if len(keyframes) and np.any(np.diff(keyframes) <= 0):
        raise ValueError(f"keyframes: expected strictly increasing frame numbers, found {keyframes.tolist()}")
    pts = acc.points
    counts = acc.counts
    ends = np.cumsum(counts)
    z_max_scan = acc.robot_z + cfg.ceiling if cfg.ceiling is not None else None
    poses_rel = np.asarray(poses, np.float64)[keyframes].copy()
    poses_rel[:, :3] -= acc.origin
    offset, radius = crop_geometry(cfg)
    keep = keep_tiles_for(poses_rel[:, :2], cfg)
    moments = cfg.statistic != "max"

    def z_max_for(s0: int, s1: int):
        if z_max_scan is None:
            return None
        return np.repeat(z_max_scan[s0:s1], counts[s0:s1])

    def add_scans(grid: WorldGrid, s0: int, s1: int, chunk: int = 2_000_000) -> None:
        # scans s0..s1-1 in chunks of about `chunk` points (bounded temporaries)
        while s0 < s1:
            p0 = int(ends[s0 - 1]) if s0 else 0
            s_end = max(s0 + 1, int(np.searchsorted(ends, p0 + chunk, side="right")))
            s_end = min(s_end, s1)
            grid.add(pts[p0 : int(ends[s_end - 1])], z_max_for(s0, s_end))
            s0 = s_end

    full = WorldGrid(cfg.resolution, offset, moments, keep)
    add_scans(full, 0, acc.n_scans)
    sparse_grid = WorldGrid(cfg.resolution, offset, moments, keep)
    sparse_grid.zref = full.zref  # same reference height: same rounding in both maps
    times = acc.times
    done_scans = 0
    for n, k in enumerate(keyframes):
        upto = int(np.searchsorted(times, int(t_ns[k]), side="right"))
        if upto > done_scans:
            add_scans(sparse_grid, done_scans, upto)
            done_scans = upto
        x, y, z, yaw = (float(poses_rel[n, i]) for i in (0, 1, 2, 5))
        cells = window_cells(full, x, y, radius)
        gt_win = full.window(*cells, cfg.statistic)
        sampler = CropSampler(gt_win, x, y, z, yaw, cfg.shape, cfg.resolution)
        sparse = sampler.crop(sparse_grid.window(*cells, cfg.statistic))
        gt = sampler.crop(gt_win)
        if cfg.fill is not None:
            gt = fill_heightmap(gt, method=cfg.fill, max_hole_cells=cfg.fill_max_hole_cells)
        for hm in (sparse, gt):
            hm.meta["pose"] = [float(v) for v in poses[k]]
            hm.meta["statistic"] = cfg.statistic
        yield int(k), sparse, gt
        if progress is not None:
            progress(n + 1)
