"""Assemble one simulated run: world -> drive -> true poses -> sensors -> maps -> session folder.

Pipeline (all batched over frames):

1. the world (:mod:`.worlds`) and the robot (:func:`terrainstudio.robots.load_robot`);
2. the drive (:mod:`.driver`): planar x, y, yaw, flipper modes and joint angles per frame;
3. the **true pose**: :func:`terrainstudio.physics.solve_pose` of the robot on the true support at
   the driver's x, y, yaw, for all frames at once (each frame on an axis-aligned window of the
   world grid cut exactly on its cells, so no resampling touches the support);
4. the **recorded pose** = true pose + SLAM-like error (smooth, centimetres / tenths of a degree);
   **odometry** = integrated noisy track velocities and yaw rate (drifts); **IMU** from the true
   motion; **velocity**; **power** from terrain, slope and speed (``P = m g (CoT v + v_z) + P_0``,
   so ``CoT = P / (m g v)`` of doc 003 recovers the material's value on flat ground);
5. legged robots: foot contacts, footholds and stance forces (:mod:`.legged`);
6. lidar scans (:mod:`.sensors`, ray-cast from the true poses, stored in base_link);
7. keyframes every ``keyframe_interval_s`` (:func:`keyframe_maps`, through the importers'
   ``maps.keyframe_maps``: world DEMs built once / grown in time order, cropped per keyframe):
   the robot-centric **sparse input** (doc 000: scans up
   to time t registered with the *recorded* poses, ceiling removed, binned into 256 x 256 cells of
   0.1 m) and the **dense ground truth** (all scans of the run, same procedure), optional visual
   features (lidar intensity and surface colour per cell), the true support and class crops;
8. RGB-D images (JPEG RGB, 16-bit PNG depth) with per-pixel truth classes and hold masks;
9. the session folder through :class:`terrainstudio.sessions.SessionWriter`.

Determinism: every random draw comes from ``numpy.random.default_rng([seed, stream])``; the same
arguments give byte-identical files.
"""

from __future__ import annotations

import time
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from terrainstudio.core import BilinearCorners, Heightmap, pose_to_matrix, robot_centric_xy, rpy_to_matrix, wrap_angle

from .driver import DriverConfig, plan_drive
from .legged import GaitConfig, legged_signals
from .materials import HOLD_CLASS_NAMES, MATERIAL_NAMES, MATERIALS
from .raycast import WorldScene
from .sensors import CameraConfig, ImuConfig, LidarConfig, camera_intrinsics, render_cameras, simulate_imu, simulate_lidar
from .worlds import World, make_world

__all__ = ["SimConfig", "SimResult", "simulate", "true_poses", "keyframe_maps", "FEATURE_NAMES"]

FEATURE_NAMES = ["lidar_intensity", "red", "green", "blue", "lidar_height_spread"]
"""Visual / lidar feature channels of the keyframes (``--features``): the per-cell mean of each
return's intensity and surface colour, and ``lidar_height_spread``, the per-cell max minus mean of
the return heights (returns from inside vegetation spread below its top, doc 000's flexible
terrain; rigid surfaces: the range noise only)."""
_COT = np.array([m.cot for m in MATERIALS])
_STIFF = np.array([m.stiffness for m in MATERIALS])


@dataclass
class SimConfig:
    """What to simulate (the CLI's options).

    Attributes:
        world: world name (:data:`~.worlds.WORLD_NAMES`).
        seed: random seed (same seed, same files).
        duration_s: run length.
        rate_hz: frame rate (default: the world's, 10 Hz).
        keyframe_interval_s: time between keyframes.
        name: session folder name (default ``<world>_s<seed>``).
        robot: robot model name (default: the world's).
        features: store visual feature channels with the keyframes.
        camera: render RGB-D images.
        camera_rate_hz, image_width, image_height: override the world's camera.
        world_truth_resolution: cell size of the stored world truth (None: the world's 0.05 m).
        lidar: lidar configuration.
        map_shape, map_resolution: robot-centric keyframe grid (doc 000: 256 x 256 x 0.1 m).
        statistic: DEM cell statistic of the keyframe maps (``max`` / ``mean`` / ``upper``).
        jpeg_quality: quality of the RGB JPEGs.
    """

    world: str
    seed: int = 0
    duration_s: float = 20.0
    rate_hz: float | None = None
    keyframe_interval_s: float = 1.0
    name: str | None = None
    robot: str | None = None
    features: bool = True
    camera: bool = True
    camera_rate_hz: float | None = None
    image_width: int | None = None
    image_height: int | None = None
    world_truth_resolution: float | None = None
    lidar: LidarConfig = field(default_factory=LidarConfig)
    map_shape: tuple[int, int] = (256, 256)
    map_resolution: float = 0.1
    statistic: str = "max"
    jpeg_quality: int = 90


@dataclass
class SimResult:
    """What a run produced, in memory (for tests and benchmarks).

    Attributes:
        path: the session folder.
        world: the :class:`~.worlds.World`.
        robot: the robot model.
        true_pose, recorded_pose: ``(N, 6)``.
        contact, points_world, max_violation: the pose solver's output for the true poses.
        joints: ``(N, J)`` or ``None``.
        lidar_world: ``(P, 7)`` true world positions of the returns, their frame index, colour.
        keyframes: ``(K,)`` frame indices.
        timings: wall seconds per stage; cpu_timings: CPU seconds (all threads) per stage.
    """

    path: Path
    world: World
    robot: object
    true_pose: np.ndarray
    recorded_pose: np.ndarray
    contact: np.ndarray
    points_world: np.ndarray
    max_violation: np.ndarray
    joints: np.ndarray | None
    lidar_world: np.ndarray
    keyframes: np.ndarray
    timings: dict[str, float]
    cpu_timings: dict[str, float] = field(default_factory=dict)


def _rngs(seed: int):
    names = ["drive", "slam", "odom", "imu", "lidar", "camera", "legs", "power", "velocity"]
    return {n: np.random.default_rng([int(seed), 1000 + i]) for i, n in enumerate(names)}


def _smooth(t: np.ndarray, rng: np.random.Generator, std: float, period: float, n: int = 6) -> np.ndarray:
    out = np.zeros_like(t, dtype=float)
    for _ in range(n):
        out += np.sin(2 * np.pi * t / (period * rng.uniform(0.5, 1.5)) + rng.uniform(0, 2 * np.pi))
    return std * out * np.sqrt(2.0 / n)


# ------------------------------------------------------------------------------------ true poses
def true_poses(world: World, robot, x, y, yaw, joints=None, chunk: int = 512):
    """Solve the robot's pose on the true support for every frame (batched).

    Each frame gets the axis-aligned window of the world grid around ``(x, y)`` that holds the
    robot (cut on the grid's own cells, so the support is not resampled); the solver works in
    the window's frame and the result is shifted back.

    Args:
        x, y, yaw: ``(N,)``; joints: ``(N, J)`` or ``None``.

    Returns:
        ``pose (N, 6)``, ``contact (N, P) bool``, ``points_world (N, P, 3)``, ``max_violation (N,)``.
    """
    from terrainstudio.physics import solve_pose

    g = world.grid
    res = g.resolution
    reach = 0.5 * float(np.hypot(robot.length, robot.width)) + 0.6
    n = 2 * int(np.ceil(reach / res)) + 2
    pad = n
    sup = np.pad(world.support, pad, mode="edge")
    x, y, yaw = (np.asarray(a, float) for a in (x, y, yaw))
    N = len(x)
    i, j, _ = g.world_to_cell(np.stack([x, y], -1))
    i0 = i - n // 2 + pad
    j0 = j - n // 2 + pad
    # centre of the window in world coordinates
    cx = g.cell_to_world(i0 - pad + (n - 1) / 2, j0 - pad + (n - 1) / 2)
    ii = i0[:, None] + np.arange(n)[None, :]
    jj = j0[:, None] + np.arange(n)[None, :]
    out_pose = np.zeros((N, 6))
    contact, pts, viol = [], [], []
    for a in range(0, N, chunk):  # chunks bound the memory of the batched solver
        b = min(a + chunk, N)
        win = sup[ii[a:b, :, None], jj[a:b, None, :]].astype(np.float32)  # (B, n, n)
        ja = None if joints is None else joints[a:b]
        sol = solve_pose(win, x[a:b] - cx[a:b, 0], y[a:b] - cx[a:b, 1], yaw[a:b], robot, joint_angles=ja, resolution=res, center=(0.0, 0.0))
        out_pose[a:b] = np.stack([x[a:b], y[a:b], sol.z, sol.roll, sol.pitch, yaw[a:b]], -1)
        pw = np.asarray(sol.points_world, float).copy()
        pw[..., 0] += cx[a:b, 0, None]
        pw[..., 1] += cx[a:b, 1, None]
        pts.append(pw)
        contact.append(np.asarray(sol.contact))
        viol.append(np.asarray(sol.max_violation))
    return out_pose, np.concatenate(contact), np.concatenate(pts), np.concatenate(viol)


# ------------------------------------------------------------------------------------ keyframe maps
def keyframe_maps(
    scans_world: list[np.ndarray],
    t_ns: np.ndarray,
    pose: np.ndarray,
    keyframes: np.ndarray,
    shape=(256, 256),
    res: float = 0.1,
    ceiling: float | None = None,
    statistic: str = "max",
    values: list[np.ndarray] | None = None,
):
    """Robot-centric sparse inputs, dense ground truths and features of all keyframes, O(points).

    The maps come from :func:`terrainstudio.sessions.importers.maps.keyframe_maps` (the same code
    the importers use): the **ground truth** is one world-frame DEM of every scan of the run (cells
    of ``res``, aligned so that an unrotated crop is cell-aligned), built once and cropped at each
    keyframe's pose; the **sparse input** is a second world DEM grown scan by scan in time order, so
    at keyframe ``k`` it holds exactly the scans of frames ``<= k``; it is cropped the same way. A
    return is dropped when it lies more than ``ceiling`` above the robot of its own scan. Crops:
    bilinear (NaN-aware) in the world DEM, NaN where the world cell under the cell centre is empty.

    The feature channels (``values``) are per-world-cell means of the returns up to ``t`` (grown
    the same way, one :class:`~terrainstudio.sessions.importers.maps.WorldGrid` per channel), then
    one more channel, the per-cell max minus mean of the return heights (:data:`FEATURE_NAMES`),
    cropped with the same sampler, NaN where the sparse input is unknown.

    Args:
        scans_world: N arrays ``(P_k, 3)`` float64: the returns of frame k registered with the
            recorded poses (map frame).
        t_ns: ``(N,)`` frame times; pose: ``(N, 6)`` recorded poses; keyframes: ``(K,)`` frames.
        values: N arrays ``(P_k, C)`` per-return feature values, or ``None``.

    Returns:
        a list of ``(k, sparse, ground_truth, features)``: Heightmaps (``frame="base_link"``, layers
        ``elevation`` and ``count``) and ``(C, H, W)`` float32 or ``None``.
    """
    from terrainstudio.sessions.importers.maps import (
        CropSampler, MapConfig, ScanAccumulator, WorldGrid, crop_geometry, keep_tiles_for, window_cells,
    )
    from terrainstudio.sessions.importers.maps import keyframe_maps as import_keyframe_maps

    cfg = MapConfig(resolution=float(res), shape=tuple(shape), ceiling=ceiling, statistic=statistic).check()
    keyframes = np.asarray(keyframes, np.int64)
    acc = ScanAccumulator((0.0, 0.0, 0.0))  # simulated worlds are centred on the origin
    for k, p in enumerate(scans_world):  # one entry per scan (not per point)
        acc.add(int(t_ns[k]), p, float(pose[k, 2]))
    feats = None
    if values is not None:
        offset, radius = crop_geometry(cfg)
        keep = keep_tiles_for(np.asarray(pose, float)[keyframes, :2], cfg)
        pts = acc.points
        counts = acc.counts
        vals = np.concatenate(values).astype(np.float32) if len(values) else np.zeros((0, 0), np.float32)
        keep_pt = np.ones(len(pts), bool)
        if ceiling is not None:  # the importers' rule: z <= robot z of the scan + ceiling
            keep_pt = pts[:, 2].astype(np.float64) <= np.repeat(acc.robot_z + ceiling, counts)
        frame_of = np.repeat(np.arange(len(counts)), counts)[keep_pt]
        xy = pts[keep_pt, :2]
        vals = vals[keep_pt]
        grids = []
        for c in range(vals.shape[1]):  # a few channels
            g = WorldGrid(cfg.resolution, offset, moments=True, keep_tiles=keep)
            g.zref = 0.0  # plain sums of the values
            grids.append((g, np.concatenate([xy, vals[:, c:c + 1]], 1)))
        gz = WorldGrid(cfg.resolution, offset, moments=True, keep_tiles=keep)  # the return heights
        grids.append((gz, pts[keep_pt]))
        upto = np.searchsorted(frame_of, keyframes, side="right")  # kept returns of frames <= k
        feats = []
        done = 0
        for n, k in enumerate(keyframes):
            if upto[n] > done:
                for g, pv in grids:
                    g.add(pv[done:upto[n]])
                done = int(upto[n])
            x, y, _, _, _, yaw = (float(v) for v in pose[k])
            cells = window_cells(grids[0][0], x, y, radius)
            wins = [g.window(*cells, "mean") for g, _ in grids[:-1]]
            spread = gz.window(*cells, "max").elevation - gz.window(*cells, "mean").elevation
            sampler = CropSampler(wins[0], x, y, 0.0, yaw, cfg.shape, cfg.resolution)
            feats.append(sampler.bilinear(np.stack([w.elevation for w in wins] + [spread]), np.float32))
    out = []
    for n, (k, sp, gt) in enumerate(import_keyframe_maps(acc, t_ns, pose, keyframes, cfg)):
        fe = None
        if feats is not None:
            fe = feats[n]
            fe[:, ~np.isfinite(sp.elevation)] = np.nan  # features where the sparse input has data
        out.append((int(k), sp, gt, fe))
    return out


def truth_crops(world: World, poses: np.ndarray, shape=(256, 256), res: float = 0.1):
    """Robot-centric crops of the true support and class map at ``poses (K, 6)`` (numpy, batched).

    The geometry and sampling rules of :meth:`terrainstudio.core.Heightmap.crop_robot_centric`
    (:func:`terrainstudio.core.grid.robot_centric_xy`, :class:`~terrainstudio.core.grid.BilinearCorners`:
    cell ``(i, j)`` centre ``p`` taken from the world at ``Rz(yaw) p + (x, y)``, heights minus
    ``z``): the support bilinearly, the class by nearest cell; NaN / 0 outside the world.

    Returns:
        ``support (K, H, W) float32``, ``classes (K, H, W) int16``.
    """
    g = world.grid
    sup_w, mat_w = world.support, world.grid.layers["material"]
    out_s = np.empty((len(poses),) + tuple(shape), np.float32)
    out_c = np.empty((len(poses),) + tuple(shape), np.int16)
    for n, (x, y, z, _, _, yaw) in enumerate(np.asarray(poses, float)):  # one crop per keyframe
        corners = BilinearCorners(g.world_to_uv(robot_centric_xy(x, y, yaw, shape, res)), g.shape)
        out_s[n] = corners.bilinear(sup_w) - z
        out_c[n] = corners.nearest(mat_w, 0)
    return out_s, out_c


# ------------------------------------------------------------------------------------ noise models
def slam_pose(true_pose: np.ndarray, t_s: np.ndarray, rng: np.random.Generator) -> np.ndarray:
    """Recorded pose ``(N, 6)``: the true pose plus a smooth SLAM-like error (2 cm, 1 cm z, 0.1/0.3 deg)."""
    std = np.array([0.02, 0.02, 0.01, np.radians(0.1), np.radians(0.1), np.radians(0.3)])
    err = np.stack([_smooth(t_s, rng, s, 15.0) for s in std], -1)
    err += rng.normal(0.0, 1.0, err.shape) * std * 0.1
    out = true_pose + err
    out[:, 5] = wrap_angle(out[:, 5])
    return out


def odometry(true_pose: np.ndarray, t_s: np.ndarray, mats: np.ndarray, rng: np.random.Generator):
    """Drifting odometry ``(N, 6)`` and measured velocity ``(N, 3)`` [vx, vy, wz] in base_link.

    Track slip scales the measured speed (more on soft materials), the yaw rate has a scale error
    and a bias; x, y, yaw are integrated from frame 0 (where odometry equals the true pose), z from
    the pitch along the way, roll and pitch come from the IMU attitude (0.2 deg noise).
    """
    N = len(t_s)
    dt = np.diff(t_s, prepend=t_s[0])
    yaw_u = np.unwrap(true_pose[:, 5])
    dx = np.gradient(true_pose[:, 0], t_s) if N > 1 else np.zeros(N)
    dy = np.gradient(true_pose[:, 1], t_s) if N > 1 else np.zeros(N)
    wz = np.gradient(yaw_u, t_s) if N > 1 else np.zeros(N)
    c, s = np.cos(yaw_u), np.sin(yaw_u)
    vx_true, vy_true = c * dx + s * dy, -s * dx + c * dy
    slip = 1.0 + rng.normal(0, 0.01) + 0.08 * (1.0 - _STIFF[mats])
    vx_m = vx_true * slip + rng.normal(0, 0.01, N)
    vy_m = vy_true * 0.0 + rng.normal(0, 0.005, N)  # a skid-steer reports no lateral speed
    wz_m = wz * (1.0 + rng.normal(0, 0.03)) + rng.normal(0, 0.004) + rng.normal(0, 0.01, N)
    yaw_o = true_pose[0, 5] + np.cumsum(wz_m * dt)
    x_o = true_pose[0, 0] + np.cumsum((np.cos(yaw_o) * vx_m - np.sin(yaw_o) * vy_m) * dt)
    y_o = true_pose[0, 1] + np.cumsum((np.sin(yaw_o) * vx_m + np.cos(yaw_o) * vy_m) * dt)
    roll_o = true_pose[:, 3] + rng.normal(0, np.radians(0.2), N)
    pitch_o = true_pose[:, 4] + rng.normal(0, np.radians(0.2), N)
    z_o = true_pose[0, 2] + np.cumsum(-np.sin(pitch_o) * vx_m * dt)
    odom = np.stack([x_o, y_o, z_o, roll_o, pitch_o, wrap_angle(yaw_o)], -1)
    return odom, np.stack([vx_m, vy_m, wz_m], -1)


def power_signal(true_pose, t_s, mats, mass: float, rng: np.random.Generator, idle_w: float = 40.0, extra=None) -> np.ndarray:
    """Power ``(N,)`` W: ``P_0 + m g (CoT(material) v + v_z)`` (regeneration limited) + 3 % noise."""
    N = len(t_s)
    if N < 2:
        return np.full(N, idle_w)
    v = np.hypot(np.gradient(true_pose[:, 0], t_s), np.gradient(true_pose[:, 1], t_s))
    vz = np.gradient(true_pose[:, 2], t_s)
    kern = np.ones(5) / 5
    vz = np.convolve(np.pad(vz, 2, mode="edge"), kern, "valid")
    loc = mass * 9.81 * (_COT[mats] * v + vz)
    loc = np.maximum(loc, 0.2 * mass * 9.81 * _COT[mats] * v)
    p = idle_w + loc + (0.0 if extra is None else extra)
    return p * (1.0 + rng.normal(0, 0.03, N))


# ------------------------------------------------------------------------------------ simulate
def _world_truth(world: World, res: float | None) -> Heightmap:
    g = world.grid
    sup, mat = g.layers["elevation"], g.layers["material"]
    if res is None or abs(res - g.resolution) < 1e-9:
        return Heightmap({"elevation": sup.copy(), "material": mat.copy()}, g.resolution, g.center, "map")
    f = int(round(res / g.resolution))
    if f < 1 or abs(f * g.resolution - res) > 1e-9 or g.shape[0] % f or g.shape[1] % f:
        raise ValueError(f"world_truth_resolution: expected a multiple of {g.resolution} m dividing the grid {g.shape}, found {res}")
    H, W = g.shape[0] // f, g.shape[1] // f
    s = sup.reshape(H, f, W, f).mean((1, 3))  # coarse centres sit on fine corners: the bilinear value
    m = mat.reshape(H, f, W, f)[:, f // 2, :, f // 2]
    return Heightmap({"elevation": s.astype(np.float32), "material": m.astype(np.int16)}, res, g.center, "map")


def simulate(cfg: SimConfig, out_dir, overwrite: bool = False, progress=None) -> SimResult:
    """Simulate one run and write it as a session folder ``<out_dir>/<name>``.

    Args:
        cfg: the :class:`SimConfig`.
        out_dir: parent folder of the session.
        overwrite: replace an existing session of the same name.
        progress: optional callable ``progress(stage: str)``.

    Returns:
        a :class:`SimResult` (the path and the in-memory truth).
    """
    from terrainstudio.robots import load_robot
    from terrainstudio.sessions import SessionWriter

    if cfg.duration_s <= 0:
        raise ValueError(f"duration: expected a positive number of seconds, found {cfg.duration_s}")
    if cfg.keyframe_interval_s <= 0:
        raise ValueError(f"keyframe_interval_s: expected a positive number of seconds, found {cfg.keyframe_interval_s}")
    timings: dict[str, float] = {}
    cpu_timings: dict[str, float] = {}
    tic, ctic = time.perf_counter(), time.process_time()

    def stage(name: str) -> None:
        nonlocal tic, ctic
        now, cnow = time.perf_counter(), time.process_time()
        timings[name] = now - tic
        cpu_timings[name] = cnow - ctic
        tic, ctic = now, cnow
        if progress is not None:
            progress(name)

    world = make_world(cfg.world, cfg.seed)
    robot = load_robot(cfg.robot or world.robot)
    rate = float(cfg.rate_hz or world.rate_hz)
    if rate <= 0:
        raise ValueError(f"rate: expected a positive frame rate in Hz, found {rate}")
    rngs = _rngs(cfg.seed)
    scene = WorldScene(world)
    stage("world")

    drive = plan_drive(world, robot, cfg.duration_s, rate, rngs["drive"], DriverConfig())
    t_s = drive.t_s
    N = len(t_s)
    t_ns = np.round(t_s * 1e9).astype(np.int64)
    stage("drive")

    legged = len(robot.foot_names) > 0
    pose, contact, pts_world, viol = true_poses(world, robot, drive.x, drive.y, drive.yaw, drive.joints)
    stage("poses")

    mats = world.grid.sample(pose[:, :2], "material", "nearest").astype(np.int64)
    rec = slam_pose(pose, t_s, rngs["slam"])
    odom, vel = odometry(pose, t_s, mats, rngs["odom"])
    imu = simulate_imu(t_s, pose, ImuConfig(), rngs["imu"])
    flip_power = None
    if drive.joints is not None:
        jv = np.abs(np.gradient(drive.joints, t_s, axis=0)).sum(1) if N > 1 else np.zeros(N)
        flip_power = 15.0 * jv  # flipper motors while changing mode
    power = power_signal(pose, t_s, mats, robot.total_mass, rngs["power"], extra=flip_power)
    feet = legged_signals(t_s, drive.x, drive.y, drive.yaw, pose, drive.speed, robot, world, rngs["legs"], GaitConfig()) if legged else None
    stage("signals")

    scans, lidar_world = simulate_lidar(scene, world, cfg.lidar, t_s, pose, rngs["lidar"])
    stage("lidar")

    # register the scans with the recorded poses (as a SLAM pipeline would)
    Rr = rpy_to_matrix(rec[:, 3], rec[:, 4], rec[:, 5])
    scans_world = [s_[:, :3].astype(np.float64) @ Rr[k].T + rec[k, :3] for k, s_ in enumerate(scans)]
    values = None
    if cfg.features:
        counts = np.array([len(s_) for s_ in scans], np.int64)
        v = np.concatenate([np.concatenate(scans)[:, 3:4], lidar_world[:, 4:7]], -1) if counts.sum() else np.zeros((0, 4))
        values = np.split(v, np.cumsum(counts)[:-1])
    step = max(int(round(cfg.keyframe_interval_s * rate)), 1)
    kf = np.arange(step, N, step) if N > step else np.array([N - 1])
    maps = keyframe_maps(scans_world, t_ns, rec, kf, cfg.map_shape, cfg.map_resolution, world.ceiling_m, cfg.statistic, values)
    # truth crops at the recorded poses (the keyframe frames)
    ts_all, tc_all = truth_crops(world, rec[kf], cfg.map_shape, cfg.map_resolution)
    truth_kf = [(Heightmap({"elevation": ts_all[n]}, cfg.map_resolution, (0.0, 0.0), "base_link"), tc_all[n]) for n in range(len(kf))]
    stage("keyframes")

    images = []
    cam_cfg = None
    if cfg.camera and world.camera:
        cam_cfg = CameraConfig(**world.camera)
        if cfg.image_width:
            cam_cfg.width = int(cfg.image_width)
        if cfg.image_height:
            cam_cfg.height = int(cfg.image_height)
        if cfg.camera_rate_hz:
            cam_cfg.rate_hz = float(cfg.camera_rate_hz)
        cstep = max(int(round(rate / cam_cfg.rate_hz)), 1)
        T0 = cam_cfg.T_base_camera()
        cam_k = np.arange(0, N, cstep)
        if cam_cfg.tilt_range_deg is not None:
            lo, hi = np.radians(cam_cfg.tilt_range_deg)
            tilt_cmd = 0.5 * (lo + hi) + 0.5 * (hi - lo) * np.sin(2 * np.pi * t_s[cam_k] / cam_cfg.tilt_period_s)
            Rt = np.tile(np.eye(4), (len(cam_k), 1, 1))
            ct, st_ = np.cos(tilt_cmd), np.sin(tilt_cmd)
            Rt[:, 1, 1], Rt[:, 1, 2], Rt[:, 2, 1], Rt[:, 2, 2] = ct, -st_, st_, ct  # about the optical x axis: + looks up
            T_bc = T0 @ Rt
        else:
            T_bc = np.broadcast_to(T0, (len(cam_k), 4, 4))
        T_wb = pose_to_matrix(pose[cam_k])
        T_wc = T_wb @ T_bc
        imgs = render_cameras(scene, cam_cfg, T_wc, rngs["camera"],  # all images, batched ray casts
                              appearance=getattr(world, "appearance", None))
        tilts = np.arcsin(np.clip(T_wc[:, 2, 2], -1, 1))  # elevation of the optical axis
        for m, k in enumerate(cam_k):
            img = {key: v[m] for key, v in imgs.items()}
            images.append((int(k), img, float(tilts[m]), np.array(T_bc[m])))
    stage("camera")

    name = cfg.name or f"{cfg.world}_s{cfg.seed}"
    robot_params = {"spacing": float(robot.spacing)}
    with SessionWriter(out_dir, name, robot.name, robot_params, description=world.description, overwrite=overwrite) as w:
        w.manifest["simulator"] = {
            "world": world.name,
            "seed": int(cfg.seed),
            "duration_s": float(cfg.duration_s),
            "rate_hz": rate,
            "keyframe_interval_s": float(cfg.keyframe_interval_s),
            "statistic": cfg.statistic,
            "pose_noise": "recorded pose = true pose + smooth SLAM-like error (2 cm xy, 1 cm z, 0.1 deg roll/pitch, 0.3 deg yaw)",
            "keyframe_frame": "robot-centric maps are built at the recorded pose of the keyframe",
        }
        mode_names = None
        fm = None
        if drive.mode is not None:
            mode_names = [robot.mode_numbers[m] for m in (1, 2, 3, 4, 5)]
            fm = drive.mode - 1
        w.set_frames(
            t_ns, rec, odom=odom, imu=imu,
            joints=drive.joints, joint_names=list(robot.joint_names) if drive.joints is not None else None,
            flipper_mode=fm, mode_names=mode_names, velocity=vel, power=power,
            foot_force=None if feet is None else feet["force"],
            foot_contact=None if feet is None else feet["contact"],
            foot_names=None if feet is None else list(robot.foot_names),
            foot_positions=None if feet is None else feet["positions"],
        )
        w.set_lidar_info(model="rotating 2D lidar (SICK LMS-151-like)", beams=cfg.lidar.beams, fov_deg=cfg.lidar.fov_deg,
                         line_rate_hz=cfg.lidar.line_rate_hz, rotation_hz=cfg.lidar.rotation_hz,
                         range_m=[cfg.lidar.min_range, cfg.lidar.max_range], mount_xyz=list(cfg.lidar.xyz))
        for k, scan in enumerate(scans):
            if len(scan):
                w.add_lidar_scan(k, scan)
        for (k, sp, gt, fe), (ts, tc) in zip(maps, truth_kf):
            w.add_keyframe(
                k, sp, gt, features=fe, truth_support=ts, truth_class=tc,
                feature_names=FEATURE_NAMES if fe is not None else None,
            )
        if cam_cfg is not None and images:
            cam_name = "arm" if cam_cfg.tilt_range_deg is not None else "front"
            w.add_camera(cam_name, camera_intrinsics(cam_cfg), cam_cfg.width, cam_cfg.height, cam_cfg.T_base_camera(),
                         depth_scale=0.001, rgb_format="jpg", jpeg_quality=cfg.jpeg_quality)
            per_image = cam_cfg.tilt_range_deg is not None
            for k, img, tilt, T_bc in images:
                w.add_image(cam_name, int(k), img["rgb"], img["depth"], tilt=tilt, truth_holds=img["hold"],
                            truth_class=img["material"], T_base_camera=T_bc if per_image else None)
        w.set_world_truth(support=_world_truth(world, cfg.world_truth_resolution),
                          class_map=_world_truth(world, cfg.world_truth_resolution), class_names=MATERIAL_NAMES)
        w.set_frame_truth_class(mats.astype(np.int16), MATERIAL_NAMES)
        w.set_truth_poses(pose)  # the true (noise-free) poses; frames/pose.npy holds the recorded ones
        w.manifest["simulator"]["hold_class_names"] = HOLD_CLASS_NAMES
        path = w.close()
    stage("write")
    return SimResult(path, world, robot, pose, rec, contact, pts_world, viol, drive.joints, lidar_world, kf, timings, cpu_timings)
