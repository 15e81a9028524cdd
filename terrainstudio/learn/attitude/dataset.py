"""The data of doc 002 Alg. 2: robot-centric DEM regions of interest paired with a later attitude.

For every frame ``i`` of a tracked-robot run:

* **DEM** (doc 002 sec. 3.1): the lidar returns of frames ``<= i`` (registered with the recorded
  poses, returns more than ``ceiling`` above the base_link of their own scan dropped) are first
  reduced to voxel centroids (``voxel`` m, the octomap of doc 002 sec. 2.3.2 "of one order higher
  resolution" than the DEM; a voxel exists from the first frame that saw it and its centroid is
  that of the returns of that frame, so nothing recorded after frame ``i`` enters), then binned into
  cells of 0.1 m of a yaw-aligned, gravity-aligned grid at base_link of frame ``i`` (heights
  relative to base_link z). Per cell: ``elevation = mean + 2 std`` of the centroid heights and
  ``variance`` (the issue's reading of doc 002's "mean elevation of all points inside plus two
  times their variance": the variance itself is in m^2 and does not add to metres, its square
  root does).
* **ROI**: 20 x 5 cells (2.0 m along x, 0.5 m along y, the robot's width between the flippers),
  centred on base_link and shifted by ``D`` cells (``D = 0..7`` dm) forward in the direction of
  travel (doc 002 Fig. 3.6).
* **Future sample** (Alg. 2, eq. 4.1): the travelled distance ``d_t = d_{t-1} + v_x dt cos(pitch)``
  (``v_x`` the measured body-frame speed; negative speeds count as 0: the robot only drives
  forwards, doc 002 sec. 4.1.1); the target of frame ``i`` is the roll and pitch of the first
  frame ``j >= i`` with ``|d_j - d_i - D| < tolerance`` (5 cm). For ``D = 0`` that is frame ``i``
  itself (the training samples of doc 002 sec. 4.1.1: the ROI under the robot's footprint).
* **Skipped**: frames with ``v_x <= min_speed`` (standing still, e.g. while the flippers move),
  ROIs with more than ``max_unknown`` (T = 2) unknown cells, frames without a future sample.
* **Gap filling**: the remaining unknown cells get the value of the least-squares plane through
  the known cells of the same ROI within ``fill_radius`` cells (doc 002 sec. 3.1; the batched
  version of :func:`terrainstudio.core.gapfill.fill_plane`'s first pass, tested against it).
* **Flipper mode**: the mode of frame ``i`` (Alg. 2 line 10) and its desired front / hind flipper
  angles (Table 2.1), which enter the feature vector.

Everything is vectorised: voxel / frame pairs come from a coarse world hash grid (no Python loop
over frames or points), cell moments from ``np.bincount``.

Example:
    >>> from terrainstudio.sessions.reader import SessionReader
    >>> r = SessionReader("sample_data/indoor_obstacles")            # doctest: +SKIP
    >>> s = attitude_samples(r, shift_dm=2)                           # doctest: +SKIP
    >>> s.heights.shape[1:], s.pitch.shape == s.roll.shape             # doctest: +SKIP
    ((20, 5), True)
"""

from __future__ import annotations

from dataclasses import asdict, dataclass, field, replace

import numpy as np

__all__ = [
    "AttitudeDataConfig",
    "AttitudeSamples",
    "ATTITUDE_ROBOT",
    "WorldVoxels",
    "travelled_distance",
    "future_frames",
    "world_voxels",
    "robot_centric_moments",
    "fill_plane_batch",
    "attitude_samples",
    "check_attitude_robot",
]

ATTITUDE_ROBOT = "tracked_flippers"


@dataclass(frozen=True)
class AttitudeDataConfig:
    """Settings of the Alg. 2 samples (defaults: doc 002).

    Attributes:
        resolution: DEM cell size (m), 0.1.
        roi_shape: ROI cells along x and y, (20, 5).
        voxel: voxel size of the point reduction before binning (m).
        ceiling: returns higher than this above base_link of their scan are dropped (m).
        max_unknown: most unknown ROI cells of a kept sample (T = 2).
        tolerance: epsilon of the travelled-distance match (m), 0.05.
        min_speed: a frame with ``v_x`` at most this (m/s) stands still and is skipped.
        fill_radius: plane-fit neighbourhood radius (cells).
    """

    resolution: float = 0.1
    roi_shape: tuple[int, int] = (20, 5)
    voxel: float = 0.05
    ceiling: float = 1.5
    max_unknown: int = 2
    tolerance: float = 0.05
    min_speed: float = 0.02
    fill_radius: int = 2

    def to_dict(self) -> dict:
        d = asdict(self)
        d["roi_shape"] = list(self.roi_shape)
        return d

    @classmethod
    def from_dict(cls, d: dict) -> "AttitudeDataConfig":
        d = dict(d)
        if "roi_shape" in d:
            d["roi_shape"] = tuple(int(v) for v in d["roi_shape"])
        return cls(**d)


@dataclass
class AttitudeSamples:
    """Samples of one run and one prediction distance (M samples).

    Attributes:
        heights: ``(M, 20, 5)`` float32 ROI elevations (mean + 2 std, m, relative to base_link z of
            frame ``i``), gaps filled.
        variance: ``(M, 20, 5)`` float32 per-cell height variance (m^2), gaps filled.
        frame: ``(M,)`` int64 the frame ``i`` whose DEM the ROI is cut from.
        target_frame: ``(M,)`` int64 the frame ``j`` whose attitude is the target.
        roll, pitch: ``(M,)`` float64 target attitude (rad) of frame ``j`` (recorded pose).
        mode: ``(M,)`` int flipper mode number (1..5, Table 2.1) of frame ``i``.
        flippers: ``(M, 2)`` float64 desired front and hind flipper angles (rad) of that mode.
        unknown: ``(M,)`` int unknown ROI cells before filling (<= T).
        shift_dm: the prediction distance D in decimetres.
        session: the run's name.
    """

    heights: np.ndarray
    variance: np.ndarray
    frame: np.ndarray
    target_frame: np.ndarray
    roll: np.ndarray
    pitch: np.ndarray
    mode: np.ndarray
    flippers: np.ndarray
    unknown: np.ndarray
    shift_dm: int = 0
    session: str = ""
    extra: dict = field(default_factory=dict)

    def __len__(self) -> int:
        return len(self.frame)

    def take(self, idx) -> "AttitudeSamples":
        idx = np.asarray(idx)
        return replace(
            self,
            **{k: getattr(self, k)[idx] for k in ("heights", "variance", "frame", "target_frame", "roll", "pitch", "mode", "flippers", "unknown")},
        )

    @staticmethod
    def concatenate(parts: list["AttitudeSamples"]) -> "AttitudeSamples":
        if not parts:
            raise ValueError("parts: expected at least one AttitudeSamples")
        keys = ("heights", "variance", "frame", "target_frame", "roll", "pitch", "mode", "flippers", "unknown")
        cat = {k: np.concatenate([getattr(p, k) for p in parts]) for k in keys}
        return AttitudeSamples(**cat, shift_dm=parts[0].shift_dm, session="+".join(p.session for p in parts))


# ---------------------------------------------------------------------------------------------
# travelled distance and the future sample


def travelled_distance(t_s: np.ndarray, vx: np.ndarray, pitch: np.ndarray) -> np.ndarray:
    """Doc 002 eq. 4.1: ``d_t = d_{t-1} + v_x,{t-1} dt cos(pitch_{t-1})``, ``d_0 = 0``.

    Args:
        t_s: ``(N,)`` frame times (s); vx: ``(N,)`` body-frame forward speed (m/s; negative values
            count as 0, the robot drives only forwards); pitch: ``(N,)`` rad.

    Returns:
        ``(N,)`` float64, non-decreasing.
    """
    t = np.asarray(t_s, np.float64)
    v = np.clip(np.asarray(vx, np.float64), 0.0, None)
    step = v[:-1] * np.diff(t) * np.cos(np.asarray(pitch, np.float64)[:-1])
    return np.concatenate([[0.0], np.cumsum(step)])


def future_frames(d: np.ndarray, distance: float, tolerance: float = 0.05) -> np.ndarray:
    """For each frame ``i`` the first frame ``j >= i`` with ``|d_j - d_i - distance| < tolerance``.

    Args:
        d: ``(N,)`` non-decreasing travelled distance (m); distance: how far ahead (m, >= 0).

    Returns:
        ``(N,)`` int64 frame indices, -1 where no frame matches.
    """
    d = np.asarray(d, np.float64)
    N = len(d)
    i = np.arange(N)
    D = float(distance)
    # a candidate by bisection (with slack), then moved on while Alg. 2's own test says "too
    # near" (the same floating-point expression as the test, so no rounding disagreement)
    j = np.maximum(np.searchsorted(d, d + D - tolerance - 1e-9, side="left"), i)
    for _ in range(8):
        jc = np.minimum(j, N - 1)
        near = (j < N) & (d[jc] - d - D <= -tolerance)
        if not near.any():
            break
        j = j + near
    jc = np.minimum(j, N - 1)
    gap = d[jc] - d - D
    ok = (j < N) & (gap > -tolerance) & (gap < tolerance)
    return np.where(ok, jc, -1).astype(np.int64)


# ---------------------------------------------------------------------------------------------
# voxelised world points and robot-centric cell moments


@dataclass
class WorldVoxels:
    """Voxel centroids of a run's lidar returns in the map frame.

    Attributes:
        xyz: ``(V, 3)`` float64 centroids; first_frame: ``(V,)`` int64 first frame that saw each.
        hash_*: the coarse world hash grid (cell size ``hash_cell``) the pairs are drawn from.
    """

    xyz: np.ndarray
    first_frame: np.ndarray
    hash_cell: float = 0.25
    hash_origin: tuple[float, float] = (0.0, 0.0)
    hash_shape: tuple[int, int] = (1, 1)
    hash_start: np.ndarray = field(default_factory=lambda: np.zeros(2, np.int64))

    @classmethod
    def build(cls, xyz: np.ndarray, first_frame: np.ndarray, hash_cell: float = 0.25) -> "WorldVoxels":
        xyz = np.asarray(xyz, np.float64)
        ff = np.asarray(first_frame, np.int64)
        if len(xyz) == 0:
            return cls(xyz.reshape(0, 3), ff, hash_cell)
        lo = xyz[:, :2].min(0) - hash_cell
        ci = np.floor((xyz[:, :2] - lo) / hash_cell).astype(np.int64)
        shape = (int(ci[:, 0].max()) + 2, int(ci[:, 1].max()) + 2)
        key = ci[:, 0] * shape[1] + ci[:, 1]
        order = np.argsort(key, kind="stable")
        start = np.searchsorted(key[order], np.arange(shape[0] * shape[1] + 1))
        return cls(xyz[order], ff[order], float(hash_cell), (float(lo[0]), float(lo[1])), shape, start)


def world_voxels(reader, cfg: AttitudeDataConfig = AttitudeDataConfig()) -> WorldVoxels:
    """The run's lidar returns (recorded poses, ceiling removed) reduced to voxel centroids."""
    from ...core.rotations import rpy_to_matrix

    frames = np.asarray(reader.lidar_frames, np.int64)
    poses = np.asarray(reader.poses, np.float64)
    if len(frames) == 0:
        return WorldVoxels.build(np.zeros((0, 3)), np.zeros(0, np.int64))
    from ...sessions import format as F

    off = np.asarray(reader._arr(F.LIDAR_ARRAYS["offsets"].path), np.int64)
    pts = np.asarray(reader._arr(F.LIDAR_ARRAYS["points"].path)[: off[-1], :3], np.float64)
    counts = np.diff(off)
    scan_of = np.repeat(np.arange(len(frames)), counts)
    P = poses[frames]
    R = rpy_to_matrix(P[:, 3], P[:, 4], P[:, 5])  # (S, 3, 3)
    world = np.einsum("nij,nj->ni", R[scan_of], pts) + P[scan_of, :3]
    keep = np.isfinite(world).all(1) & (world[:, 2] <= P[scan_of, 2] + cfg.ceiling)
    world, fr = world[keep], frames[scan_of[keep]]
    v = np.floor(world / cfg.voxel).astype(np.int64)
    v -= v.min(0)
    dims = v.max(0) + 1
    key = (v[:, 0] * dims[1] + v[:, 1]) * dims[2] + v[:, 2]
    uniq, inv = np.unique(key, return_inverse=True)
    first = np.full(len(uniq), np.iinfo(np.int64).max)
    np.minimum.at(first, inv, fr)
    # the centroid of the returns of the first frame that saw the voxel: a DEM of frame i then holds
    # nothing recorded after frame i (the centroid of all the run's returns would move a voxel seen
    # at frame i by the returns of later frames, when the robot is nearer)
    w = (fr == first[inv]).astype(np.float64)
    n = np.bincount(inv, weights=w, minlength=len(uniq))
    cen = np.stack([np.bincount(inv, weights=w * world[:, k], minlength=len(uniq)) for k in range(3)], 1) / n[:, None]
    return WorldVoxels.build(cen, first)


def robot_centric_moments(
    vox: WorldVoxels,
    poses: np.ndarray,
    frames: np.ndarray,
    shape: tuple[int, int],
    offset_x: np.ndarray,
    resolution: float = 0.1,
    chunk_pairs: int = 4_000_000,
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Per-cell count, mean and variance of voxel heights in robot-centric grids.

    Grid ``q`` lies at base_link of frame ``frames[q]`` (yaw-aligned, gravity-aligned, heights
    relative to base_link z), has ``shape = (H, W)`` cells of ``resolution`` and its centre at
    ``(offset_x[q], 0)``; it holds the voxels with ``first_frame <= frames[q]``. Cell ``(a, b)``
    covers ``x in offset + [(a - H/2) res, (a + 1 - H/2) res)``, likewise y.

    Args:
        poses: ``(N, 6)`` recorded poses of the run; frames: ``(Q,)`` int; offset_x: ``(Q,)`` m.

    Returns:
        ``count (Q, H, W)`` int64, ``mean (Q, H, W)`` and ``variance (Q, H, W)`` float64 (NaN
        where the count is 0).
    """
    H, W = int(shape[0]), int(shape[1])
    frames = np.asarray(frames, np.int64)
    Q = len(frames)
    off = np.broadcast_to(np.asarray(offset_x, np.float64), (Q,))
    cnt = np.zeros(Q * H * W)
    s1 = np.zeros(Q * H * W)
    s2 = np.zeros(Q * H * W)
    if Q and len(vox.xyz):
        P = np.asarray(poses, np.float64)[frames]
        c, s = np.cos(P[:, 5]), np.sin(P[:, 5])
        cx = P[:, 0] + c * off
        cy = P[:, 1] + s * off
        reach = 0.5 * resolution * np.hypot(H, W) + vox.hash_cell
        k = int(np.ceil(2 * reach / vox.hash_cell)) + 1
        gi0 = np.floor((cx - reach - vox.hash_origin[0]) / vox.hash_cell).astype(np.int64)
        gj0 = np.floor((cy - reach - vox.hash_origin[1]) / vox.hash_cell).astype(np.int64)
        di, dj = np.meshgrid(np.arange(k), np.arange(k), indexing="ij")
        gi = gi0[:, None] + di.ravel()[None]
        gj = gj0[:, None] + dj.ravel()[None]
        inside = (gi >= 0) & (gi < vox.hash_shape[0]) & (gj >= 0) & (gj < vox.hash_shape[1])
        cell = np.where(inside, gi * vox.hash_shape[1] + gj, 0)
        a = np.where(inside, vox.hash_start[cell], 0)
        b = np.where(inside, vox.hash_start[cell + 1], 0)
        n_q = (b - a).sum(1)  # pairs per query
        bounds = np.concatenate([[0], np.cumsum(n_q)])
        q0 = 0
        while q0 < Q:
            q1 = int(np.searchsorted(bounds, bounds[q0] + chunk_pairs, side="right")) - 1
            q1 = min(max(q1, q0 + 1), Q)
            aa, bb = a[q0:q1].ravel(), b[q0:q1].ravel()
            ln = bb - aa
            qq = np.repeat(np.repeat(np.arange(q0, q1), k * k), ln)
            # voxel indices aa..bb-1 of every (query, hash cell), without a Python loop
            tot = int(ln.sum())
            if tot:
                starts = np.repeat(aa - np.concatenate([[0], np.cumsum(ln)[:-1]]), ln)
                vi = starts + np.arange(tot)
                ok = vox.first_frame[vi] <= frames[qq]
                vi, qq = vi[ok], qq[ok]
                dx = vox.xyz[vi, 0] - P[qq, 0]
                dy = vox.xyz[vi, 1] - P[qq, 1]
                u = c[qq] * dx + s[qq] * dy - off[qq]
                w = -s[qq] * dx + c[qq] * dy
                ia = np.floor(u / resolution + H / 2).astype(np.int64)
                ib = np.floor(w / resolution + W / 2).astype(np.int64)
                ok = (ia >= 0) & (ia < H) & (ib >= 0) & (ib < W)
                flat = (qq[ok] * H + ia[ok]) * W + ib[ok]
                z = vox.xyz[vi[ok], 2] - P[qq[ok], 2]
                n = Q * H * W
                cnt += np.bincount(flat, minlength=n)
                s1 += np.bincount(flat, weights=z, minlength=n)
                s2 += np.bincount(flat, weights=z * z, minlength=n)
            q0 = q1
    with np.errstate(invalid="ignore", divide="ignore"):
        mean = s1 / cnt
        var = np.maximum(s2 / cnt - mean * mean, 0.0)
    mean[cnt == 0] = np.nan
    var[cnt == 0] = np.nan
    sh = (Q, H, W)
    return cnt.astype(np.int64).reshape(sh), mean.reshape(sh), var.reshape(sh)


# ---------------------------------------------------------------------------------------------
# gap filling


def fill_plane_batch(maps: np.ndarray, radius_cells: int = 2, min_points: int = 4, fallback: bool = True) -> np.ndarray:
    """Plane-fit gap filling of a batch of small maps (doc 002 sec. 3.1).

    Each unknown cell gets the value at its centre of the least-squares plane ``z = a + b di + c dj``
    through the known cells of its own map within ``radius_cells`` (Euclidean); the first pass of
    :func:`terrainstudio.core.gapfill.fill_plane` for every map of the batch at once. A cell whose
    neighbours are too few or collinear gets the mean of its known neighbours, else of its map,
    else 0 (``fallback``; without it such cells stay NaN).

    Args:
        maps: ``(B, H, W)`` float, NaN = unknown.

    Returns:
        ``(B, H, W)`` float64 (without NaN when ``fallback``).
    """
    m = np.asarray(maps, np.float64)
    out = m.copy()
    bi, ii, jj = np.nonzero(~np.isfinite(m))
    if len(bi) == 0:
        return out
    B, H, W = m.shape
    r = int(radius_cells)
    oi, oj = np.meshgrid(np.arange(-r, r + 1), np.arange(-r, r + 1), indexing="ij")
    disk = oi * oi + oj * oj <= r * r
    oi, oj = oi[disk], oj[disk]
    ni = ii[:, None] + oi[None]
    nj = jj[:, None] + oj[None]
    inb = (ni >= 0) & (ni < H) & (nj >= 0) & (nj < W)
    z = m[bi[:, None], np.clip(ni, 0, H - 1), np.clip(nj, 0, W - 1)]
    wgt = (inb & np.isfinite(z)).astype(np.float64)
    z = np.where(wgt > 0, z, 0.0)
    a = np.stack([np.ones_like(z), oi[None] + 0 * z, oj[None] + 0 * z], -1)  # (U, K, 3)
    A = np.einsum("uk,uki,ukj->uij", wgt, a, a)
    rhs = np.einsum("uk,uki,uk->ui", wgt, a, z)
    n = A[:, 0, 0]
    ok = n >= max(min_points, 3)
    det = np.linalg.det(A / np.maximum(n, 1.0)[:, None, None])
    ok &= det > 1e-9
    vals = np.full(len(bi), np.nan)
    if ok.any():
        vals[ok] = np.linalg.solve(A[ok], rhs[ok][..., None])[:, 0, 0]
    nbr_mean = np.where(n > 0, (wgt * z).sum(1) / np.maximum(n, 1.0), np.nan)
    with np.errstate(invalid="ignore"):
        map_mean = np.nanmean(np.where(np.isfinite(m), m, np.nan).reshape(B, -1), axis=1) if B else np.zeros(0)
    if not fallback:
        out[bi, ii, jj] = vals
        return out
    vals = np.where(np.isfinite(vals), vals, nbr_mean)
    vals = np.where(np.isfinite(vals), vals, map_mean[bi])
    out[bi, ii, jj] = np.nan_to_num(vals, nan=0.0)
    return out


# ---------------------------------------------------------------------------------------------
# the samples


def check_attitude_robot(reader) -> None:
    """Raise ``ValueError`` with a clear message when the run is not of the tracked flipper robot."""
    name = reader.robot_name
    if name != ATTITUDE_ROBOT or reader.flipper_mode is None:
        raise ValueError(
            f"attitude prediction (doc 002) needs a run of the tracked robot with flipper modes "
            f"({ATTITUDE_ROBOT!r}); session {reader.name!r} is of robot {name!r}"
            + ("" if reader.flipper_mode is not None else " and records no flipper modes")
        )


def _mode_numbers(reader) -> np.ndarray:
    """Recorded ``flipper_mode`` (index into ``flipper_mode_names``) -> Table 2.1 numbers 1..5."""
    robot = reader.robot()
    names = reader.flipper_mode_names
    num_of = {v: k for k, v in robot.mode_numbers.items()}
    lut = np.array([num_of[n] for n in names], np.int64)
    return lut[np.asarray(reader.flipper_mode, np.int64)]


def mode_flippers(robot, modes: np.ndarray) -> np.ndarray:
    """``(M, 2)`` desired front and hind flipper angles (rad) of Table 2.1 mode numbers."""
    names = list(robot.joint_names)
    fi = names.index("flipper_front_left")
    hi = names.index("flipper_rear_left")
    table = {m: robot.mode_angles(m) for m in robot.mode_numbers}
    A = np.zeros((max(table) + 1, 2))
    for m, ang in table.items():
        A[m] = (ang[fi], ang[hi])
    return A[np.asarray(modes, np.int64)]


def roi_moments(vox: WorldVoxels, poses: np.ndarray, frames: np.ndarray, shift_dm, cfg: AttitudeDataConfig):
    """``count, mean, variance`` ``(Q, 20, 5)`` of the ROIs of ``frames`` shifted by ``shift_dm``."""
    off = np.asarray(shift_dm, np.float64) * cfg.resolution
    return robot_centric_moments(vox, poses, frames, cfg.roi_shape, off, cfg.resolution)


def dem_from_moments(count: np.ndarray, mean: np.ndarray, var: np.ndarray, fill_radius: int = 2):
    """``(elevation, variance, unknown)``: mean + 2 std and the variance, gaps plane-filled."""
    elev = mean + 2.0 * np.sqrt(var)
    unknown = (count == 0).reshape(len(count), -1).sum(1)
    return fill_plane_batch(elev, fill_radius), np.maximum(fill_plane_batch(var, fill_radius), 0.0), unknown


def attitude_samples(reader, shift_dm: int = 0, cfg: AttitudeDataConfig = AttitudeDataConfig(), vox: WorldVoxels | None = None,
                     require_future: bool = True) -> AttitudeSamples:
    """Doc 002 Alg. 2 on one run for one prediction distance ``D = shift_dm`` decimetres.

    With ``require_future=False`` (prediction, not evaluation) frames whose future sample lies past
    the end of the run are kept too, with ``target_frame`` -1 and NaN roll / pitch.

    Raises:
        ValueError: not a tracked-flipper run, or ``shift_dm`` outside 0..7.
    """
    check_attitude_robot(reader)
    if isinstance(shift_dm, bool) or not isinstance(shift_dm, (int, np.integer)) or not 0 <= shift_dm <= 7:
        raise ValueError(f"shift_dm: expected an integer prediction distance of 0..7 decimetres, found {shift_dm!r}")
    vox = vox if vox is not None else world_voxels(reader, cfg)
    poses = np.asarray(reader.poses, np.float64)
    t_s = np.asarray(reader.timestamps, np.int64) * 1e-9
    vx = np.asarray(reader.velocity, np.float64)[:, 0]
    d = travelled_distance(t_s, vx, poses[:, 4])
    j = future_frames(d, shift_dm * cfg.resolution, cfg.tolerance)
    cand = np.flatnonzero((vx > cfg.min_speed) & ((j >= 0) | (not require_future)))
    count, mean, var = roi_moments(vox, poses, cand, np.full(len(cand), shift_dm), cfg)
    elev, v, unknown = dem_from_moments(count, mean, var, cfg.fill_radius)
    keep = unknown <= cfg.max_unknown
    cand = cand[keep]
    modes = _mode_numbers(reader)[cand]
    robot = reader.robot()
    return AttitudeSamples(
        heights=elev[keep].astype(np.float32),
        variance=v[keep].astype(np.float32),
        frame=cand.astype(np.int64),
        target_frame=j[cand],
        roll=np.where(j[cand] >= 0, poses[j[cand], 3], np.nan),
        pitch=np.where(j[cand] >= 0, poses[j[cand], 4], np.nan),
        mode=modes,
        flippers=mode_flippers(robot, modes),
        unknown=unknown[keep],
        shift_dm=int(shift_dm),
        session=reader.name,
    )
