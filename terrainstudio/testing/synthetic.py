"""A small, fast, deterministic synthetic session (no physics solver, no open3d).

A robot drives a figure-eight over an analytic terrain: a smooth rigid support
``support(x, y)`` with a bump, crossed by bands of asphalt, grass (whose measured surface lies
``GRASS_HEIGHT`` above the support, as lidar sees vegetation) and gravel. Everything is
computed in closed form, so the session is consistent by construction:

* poses: ``z = support + BASE_HEIGHT``; roll / pitch put base_link's z axis on the support normal
  (exact, from the analytic gradient), plus small SLAM-like noise;
* keyframes: the robot-centric **sparse input** holds only cells within lidar range of the poses
  up to that frame (thinned with distance, with NaN holes), the **ground truth** every cell within
  range of the whole run; both are the *measured* surface (support + vegetation) minus base_link z;
  truth layers give the rigid support and the class per cell;
* lidar scans: points of the measured surface around the robot, in base_link at the frame;
* a tilting RGB-D camera ray-marched against the measured surface (per-image extrinsics, tilt =
  elevation of the optical axis above the horizontal), with true hold masks and class maps;
* IMU from finite differences (specific force + angular rate in base_link), odometry with drift,
  velocity, power from CoT per class and slope (CoT = P / (m g v)), flipper mode per slope, and feet
  (force, contact, positions) for legged robots.

Used by the tests of every area (through ``tests/conftest.py``) and by ``benchmarks/bench_sessions.py``.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np

from terrainstudio.core.rotations import rpy_to_matrix

__all__ = ["make_synthetic_session", "CLASS_NAMES", "support_height", "measured_height", "terrain_class"]

CLASS_NAMES = ["none", "asphalt", "grass", "gravel"]
GRASS_HEIGHT = 0.2  # m of vegetation above the rigid support on grass
BASE_HEIGHT = 0.15  # m of base_link above the support
LIDAR_RANGE = 8.0
MASS = 60.0
G = 9.81
COT = {1: 0.25, 2: 0.6, 3: 0.45}
FLIPPER_MODES = ["unstable_terrain", "compact", "front_obstacle", "back_obstacle", "edge"]
FLIPPER_ANGLES = np.deg2rad(np.array([[0, 0], [-165, 115], [-45, 10], [-10, 45], [40, -40]], float))  # doc 002 Table 2.1
FLIPPER_JOINTS = ["front_left_flipper_j", "front_right_flipper_j", "rear_left_flipper_j", "rear_right_flipper_j"]
LEGGED = {"quadruped": 4, "hexapod": 6}


def support_height(x, y):
    """Rigid support height [m] at world ``(x, y)`` (arrays of one shape)."""
    x = np.asarray(x, float)
    y = np.asarray(y, float)
    return 0.25 * np.sin(0.35 * x) * np.cos(0.25 * y) + 0.35 * np.exp(-((x - 4.0) ** 2 + (y - 2.5) ** 2) / 3.0) + 0.02 * x


def _support_grad(x, y):
    x = np.asarray(x, float)
    y = np.asarray(y, float)
    e = 0.35 * np.exp(-((x - 4.0) ** 2 + (y - 2.5) ** 2) / 3.0)
    hx = 0.25 * 0.35 * np.cos(0.35 * x) * np.cos(0.25 * y) + e * (-2 * (x - 4.0) / 3.0) + 0.02
    hy = -0.25 * 0.25 * np.sin(0.35 * x) * np.sin(0.25 * y) + e * (-2 * (y - 2.5) / 3.0)
    return hx, hy


def terrain_class(x, y):
    """Terrain class id (1 asphalt, 2 grass, 3 gravel) at world ``(x, y)``: bands along x."""
    x = np.asarray(x, float)
    y = np.asarray(y, float)
    s = np.sin(0.3 * x + 0.15 * y)
    return np.where(s > 0.45, 2, np.where(s < -0.45, 3, 1)).astype(np.int16)


def measured_height(x, y):
    """Surface a lidar measures [m]: the support, plus vegetation on grass."""
    return support_height(x, y) + np.where(terrain_class(x, y) == 2, GRASS_HEIGHT, 0.0)


def _rpy_to_R(r, p, yw):
    """``(N, 3, 3)`` R = Rz(yaw) Ry(pitch) Rx(roll)."""
    return rpy_to_matrix(r, p, yw)


def _trajectory(n_frames: int, dt: float, speed: float):
    """Figure-eight ``x = 9 sin(a), y = 5 sin(2a)`` at roughly constant ``speed``; true poses (N, 6)."""
    a_f = np.linspace(0, 2 * np.pi, 4001)
    dx = 9 * np.cos(a_f)
    dy = 10 * np.cos(2 * a_f)
    seg = np.hypot(dx, dy)
    s = np.concatenate([[0], np.cumsum(0.5 * (seg[1:] + seg[:-1]) * np.diff(a_f))])
    dist = (np.arange(n_frames) * dt * speed) % s[-1]
    a = np.interp(dist, s, a_f)
    x, y = 9 * np.sin(a), 5 * np.sin(2 * a)
    yaw = np.arctan2(10 * np.cos(2 * a), 9 * np.cos(a))
    hx, hy = _support_grad(x, y)
    c, sn = np.cos(yaw), np.sin(yaw)
    s_f = hx * c + hy * sn
    s_l = -hx * sn + hy * c
    norm = np.sqrt(1 + s_f**2 + s_l**2)
    roll = np.arcsin(s_l / norm)
    pitch = np.arctan2(-s_f, 1.0)
    z = support_height(x, y) + BASE_HEIGHT
    return np.stack([x, y, z, roll, pitch, yaw], -1)


def _wrap(a):
    return (a + np.pi) % (2 * np.pi) - np.pi


def _first_crossing(origin: np.ndarray, dirs: np.ndarray, steps: np.ndarray, surface) -> tuple[np.ndarray, np.ndarray]:
    """Index of the first step at or below ``surface`` for each ray (dirs: (P, 3)), and a hit mask."""
    pts = origin[None, None, :] + steps[None, :, None] * dirs[:, None, :]
    below = pts[..., 2] <= surface(pts[..., 0], pts[..., 1])
    return np.argmax(below, 1), below.any(1)


def _ray_march(origin: np.ndarray, dirs: np.ndarray, max_range: float, raster=None) -> np.ndarray:
    """Parameter ``s`` where ``origin + s * dirs`` (dirs: (P, 3), z-depth scaled) first meets the measured surface; NaN: no hit.

    ``raster(x, y)`` (a cheap approximation of :func:`measured_height`) brackets the crossing; the
    analytic surface then confirms it in a window of five steps (rays whose window fails are
    marched analytically) and bisection finds it to 0.3 / 2**9 m.
    """
    steps = np.arange(0.3, max_range + 1e-9, 0.3)
    n, S = len(dirs), len(steps)
    if raster is None:
        first, hit = _first_crossing(origin, dirs, steps, measured_height)
    else:
        first, hit = _first_crossing(origin, dirs, steps, raster)
        win = np.clip(first[:, None] + np.arange(-2, 3)[None], 0, S - 1)
        pw = origin[None, None, :] + steps[win][..., None] * dirs[:, None, :]
        bw = pw[..., 2] <= measured_height(pw[..., 0], pw[..., 1])
        ok = bw.any(1)
        first = np.where(ok, win[np.arange(n), np.argmax(bw, 1)], first)
        redo = hit & ~ok
        if redo.any():
            f2, h2 = _first_crossing(origin, dirs[redo], steps, measured_height)
            first[redo], hit[redo] = f2, h2
        hit &= ok | redo
    lo = np.where(first > 0, steps[np.maximum(first - 1, 0)], 0.0)
    hi = steps[first]
    for _ in range(9):
        mid = 0.5 * (lo + hi)
        p = origin[None, :] + mid[:, None] * dirs
        b = p[:, 2] <= measured_height(p[:, 0], p[:, 1])
        hi = np.where(b, mid, hi)
        lo = np.where(b, lo, mid)
    s = 0.5 * (lo + hi)
    return np.where(hit & (first > 0), s, np.nan)


def _robot_model(robot: str):
    """The robot package's model of ``robot`` for its joint / mode / foot names, or None."""
    try:
        from terrainstudio.robots import load_robot

        return load_robot(robot)
    except Exception:  # noqa: BLE001 - the package may be absent or not know the name: store the name only
        return None


def make_synthetic_session(
    out_dir,
    name: str = "synthetic",
    n_frames: int = 200,
    n_keyframes: int = 10,
    with_camera: bool = True,
    with_lidar: bool = True,
    robot: str = "tracked_flippers",
    seed: int = 0,
    *,
    rate_hz: float = 10.0,
    speed: float = 0.5,
    grid_shape: tuple[int, int] = (256, 256),
    resolution: float = 0.1,
    n_images: int = 6,
    image_size: tuple[int, int] = (160, 120),
    lidar_every: int = 1,
    lidar_points: int = 256,
    n_features: int = 0,
    with_truth: bool = True,
    rgb_format: str = "png",
    overwrite: bool = False,
) -> Path:
    """Write a deterministic synthetic session to ``<out_dir>/<name>`` and return its path.

    Args:
        n_frames: frames N at ``rate_hz``; n_keyframes: K keyframes spread evenly over the run.
        robot: stored as the session's robot name; legged robots (``quadruped``, ``hexapod``) get
            foot force / contact / position arrays, others four flipper joints and flipper modes.
        grid_shape, resolution: the robot-centric keyframe grid (default doc 000's 256 x 256 x 0.1 m).
        n_images, image_size: camera images spread over the run, ``(width, height)`` pixels.
        lidar_every, lidar_points: a scan every ``lidar_every`` frames with that many points.
        n_features: visual feature channels per keyframe (0: none).
        with_truth: write truth layers (world support/class, keyframe support/class, frame class,
            image hold / class masks).
    Same arguments, same files (byte for byte).
    """
    from scipy.ndimage import distance_transform_edt
    from scipy.spatial import cKDTree

    from terrainstudio.core.heightmap import Heightmap

    from terrainstudio.sessions.writer import SessionWriter

    rng = np.random.default_rng(seed)
    N = int(n_frames)
    if N < 2:
        raise ValueError(f"n_frames: expected at least 2, found {n_frames}")
    if not 0 <= n_keyframes <= N:
        raise ValueError(f"n_keyframes: expected 0..{N}, found {n_keyframes}")
    dt = 1.0 / rate_hz
    t_ns = np.round(np.arange(N) * dt * 1e9).astype(np.int64)
    true_pose = _trajectory(N, dt, speed)
    pose = true_pose + rng.normal(0, 1, (N, 6)) * np.array([0.01, 0.01, 0.005, 0.002, 0.002, 0.003])
    pose[:, 3:] = _wrap(pose[:, 3:])
    drift = np.cumsum(rng.normal(0, 1, (N, 6)) * np.array([0.002, 0.002, 0.001, 0.0005, 0.0005, 0.001]), 0)
    odom = true_pose + drift
    odom[:, 3:] = _wrap(odom[:, 3:])

    # velocity, IMU, classes, power
    xy = true_pose[:, :2]
    dxy = np.gradient(xy, dt, axis=0)
    yaw_u = np.unwrap(true_pose[:, 5])
    wz = np.gradient(yaw_u, dt)
    vx = dxy[:, 0] * np.cos(yaw_u) + dxy[:, 1] * np.sin(yaw_u)
    vy = -dxy[:, 0] * np.sin(yaw_u) + dxy[:, 1] * np.cos(yaw_u)
    velocity = np.stack([vx, vy, wz], -1) + rng.normal(0, 0.01, (N, 3))
    R = _rpy_to_R(true_pose[:, 3], true_pose[:, 4], true_pose[:, 5])
    acc_w = np.gradient(np.gradient(true_pose[:, :3], dt, axis=0), dt, axis=0) + np.array([0, 0, G])
    acc_b = np.einsum("nji,nj->ni", R, acc_w)
    dR = np.einsum("nji,njk->nik", R[:-1], R[1:])  # R_k^T R_{k+1}
    ang = np.stack([dR[:, 2, 1] - dR[:, 1, 2], dR[:, 0, 2] - dR[:, 2, 0], dR[:, 1, 0] - dR[:, 0, 1]], -1) / (2 * dt)
    gyro = np.concatenate([ang, ang[-1:]], 0)
    imu = np.concatenate([acc_b, gyro], 1) + rng.normal(0, 1, (N, 6)) * np.array([0.05, 0.05, 0.05, 0.005, 0.005, 0.005])
    frame_class = terrain_class(xy[:, 0], xy[:, 1])
    v = np.hypot(vx, vy)
    cot = np.array([0.0, COT[1], COT[2], COT[3]])[frame_class]
    climb = np.maximum(-np.sin(true_pose[:, 4]), 0.0)  # nose up = negative pitch
    power = MASS * G * v * (cot + climb) + 40.0 + rng.normal(0, 2.0, N)

    kw: dict = {}
    model = _robot_model(robot)
    n_feet = LEGGED.get(robot)
    if model is not None and len(getattr(model, "foot_names", []) or []) > 0:
        n_feet = len(model.foot_names)
    if model is not None and n_feet is None and not len(model.joint_names):
        pass  # a rigid robot without joints: no joint or mode arrays
    elif n_feet is None:
        hx, hy = _support_grad(xy[:, 0], xy[:, 1])
        slope = np.hypot(hx, hy)
        ahead = np.roll(slope, -10)
        mode = np.where(slope > 0.25, 4, np.where(ahead > slope + 0.05, 2, np.where(ahead < slope - 0.05, 3, 0))).astype(np.int32)
        ang_fh = FLIPPER_ANGLES[mode]
        joints = np.stack([ang_fh[:, 0], ang_fh[:, 0], ang_fh[:, 1], ang_fh[:, 1]], -1)
        jn, mn = FLIPPER_JOINTS, FLIPPER_MODES
        if model is not None and len(model.joint_names) == 4 and len(model.modes) == 5:
            jn, mn = list(model.joint_names), list(model.modes)  # the robot package's names (same order: FL, FR, RL, RR)
        kw.update(joints=joints, joint_names=jn, flipper_mode=mode, mode_names=mn)
    else:
        names = [f"{s}{side}" for s in ("front_", "middle_", "rear_")[: n_feet // 2] for side in ("left", "right")]
        if n_feet == 4:
            names = ["front_left", "front_right", "rear_left", "rear_right"]
        fx = np.linspace(0.35, -0.35, n_feet // 2).repeat(2)
        fy = np.tile([0.2, -0.2], n_feet // 2)
        leg_joints = [f"{n}_{j}" for n in names for j in ("hip", "thigh", "knee")]
        if model is not None and len(model.foot_names) == n_feet:
            names = list(model.foot_names)
            fx, fy = np.asarray(model.foot_positions_nominal)[:, 0], np.asarray(model.foot_positions_nominal)[:, 1]
            if len(model.joint_names) == 3 * n_feet:
                leg_joints = list(model.joint_names)
        right = np.asarray(fy) < 0
        rank = np.array([np.sum((right == right[f]) & (np.asarray(fx) > fx[f] + 1e-9)) for f in range(n_feet)])
        group = (rank + right) % 2  # trot (4 feet) / tripod (6 feet): alternate along each side and across
        phase = (np.arange(N)[:, None] * dt * 2.0 + group[None] * 0.5) % 1.0
        contact = phase < 0.6
        c, sn = np.cos(true_pose[:, 5])[:, None], np.sin(true_pose[:, 5])[:, None]
        px = true_pose[:, 0:1] + c * fx - sn * fy
        py = true_pose[:, 1:2] + sn * fx + c * fy
        pz = support_height(px, py) + np.where(contact, 0.0, 0.08 * np.sin(np.pi * (phase - 0.6) / 0.4))
        n_st = np.maximum(contact.sum(1, keepdims=True), 1)
        fz = np.where(contact, MASS * G / n_st, 0.0) + rng.normal(0, 3.0, (N, n_feet)) * contact
        force = np.stack([0.05 * fz * rng.normal(0, 1, (N, n_feet)), 0.05 * fz * rng.normal(0, 1, (N, n_feet)), fz], -1)
        leg_j = np.stack([0.1 * np.sin(2 * np.pi * phase), 0.6 + 0.3 * np.cos(2 * np.pi * phase), -1.2 + 0.3 * np.sin(2 * np.pi * phase)], -1).reshape(N, -1)
        kw.update(
            joints=leg_j,
            joint_names=leg_joints,
            foot_force=force,
            foot_contact=contact,
            foot_names=names,
            foot_positions=np.stack([px, py, pz], -1),
        )

    # world truth grid around the run
    lo_xy = xy.min(0) - LIDAR_RANGE - 1
    hi_xy = xy.max(0) + LIDAR_RANGE + 1
    wres = 0.1
    wshape = (int(np.ceil((hi_xy[0] - lo_xy[0]) / wres)), int(np.ceil((hi_xy[1] - lo_xy[1]) / wres)))
    world = Heightmap.zeros(wshape, wres, tuple((lo_xy + hi_xy) / 2), "map")
    WX, WY = world.cell_centers()
    world.layers["elevation"] = support_height(WX, WY).astype(np.float32)
    world_class = terrain_class(WX, WY)

    # which frames have lidar; positions the sensor has seen from
    lidar_frames = np.arange(0, N, max(int(lidar_every), 1)) if with_lidar else np.arange(0, N, 5)
    wi, wj, _ = world.world_to_cell(xy)  # the path lies well inside the world grid

    def seen_distance(frames: np.ndarray) -> np.ndarray:
        """(HW, WW) distance [m] from each world cell to the nearest sensor position of ``frames`` (raster, <= 0.071 m too small)."""
        occ = np.zeros(wshape, bool)
        occ[wi[frames], wj[frames]] = True
        return distance_transform_edt(~occ) * wres

    def lookup(dmap: np.ndarray, wx: np.ndarray, wy: np.ndarray) -> np.ndarray:
        i, j, inside = world.world_to_cell(np.stack([wx, wy], -1))
        return np.where(inside, dmap[np.clip(i, 0, wshape[0] - 1), np.clip(j, 0, wshape[1] - 1)], np.inf)

    seen_range = LIDAR_RANGE - 0.1  # conservative: every kept cell is within LIDAR_RANGE of a sensor position
    dist_all = seen_distance(lidar_frames)
    kf_frames = np.unique(np.round(np.linspace(0, N - 1, n_keyframes)).astype(np.int64)) if n_keyframes else np.zeros(0, np.int64)
    H, W = grid_shape
    base = Heightmap.zeros((H, W), resolution, (0.0, 0.0), "base_link")
    BX, BY = base.cell_centers()
    hole_phase = rng.uniform(0, 2 * np.pi, 4)

    meta = {"synthetic": True, "seed": int(seed), "base_height": BASE_HEIGHT, "grass_height": GRASS_HEIGHT}
    with SessionWriter(out_dir, name, robot=robot, robot_params={}, description=f"synthetic figure-eight run (seed {seed}) for tests", overwrite=overwrite) as w:
        w.manifest["synthetic"] = meta
        w.set_frames(t_ns, pose, odom=odom, imu=imu, velocity=velocity, power=power, **kw)
        if with_truth:
            w.set_world_truth(world, world_class, CLASS_NAMES)
            w.set_frame_truth_class(frame_class, CLASS_NAMES)
        for kfi in kf_frames:
            x, y, z, yaw = true_pose[kfi, 0], true_pose[kfi, 1], true_pose[kfi, 2], true_pose[kfi, 5]
            c, sn = np.cos(yaw), np.sin(yaw)
            wx = x + c * BX - sn * BY
            wy = y + sn * BX + c * BY
            meas = measured_height(wx, wy) - z
            seen_all = lookup(dist_all, wx, wy) <= seen_range
            d_past = lookup(seen_distance(lidar_frames[lidar_frames <= kfi]), wx, wy)
            keep = (d_past <= seen_range) & (rng.random((H, W)) < np.exp(-np.minimum(d_past, 1e3) / 6.0))
            holes = np.sin(1.7 * wx + hole_phase[0]) * np.sin(1.3 * wy + hole_phase[1]) > 0.8
            sparse = np.where(keep & ~holes, meas + rng.normal(0, 0.01, (H, W)), np.nan).astype(np.float32)
            gt = np.where(seen_all, meas, np.nan).astype(np.float32)
            feats = None
            if n_features:
                cls = terrain_class(wx, wy)
                chans = [np.where(np.isfinite(sparse), (cls == (1 + i % 3)).astype(np.float32), np.nan) for i in range(n_features)]
                feats = np.stack(chans).astype(np.float32)
            w.add_keyframe(
                int(kfi),
                Heightmap({"elevation": sparse}, resolution, (0.0, 0.0), "base_link"),
                Heightmap({"elevation": gt}, resolution, (0.0, 0.0), "base_link"),
                features=feats,
                truth_support=Heightmap({"elevation": (support_height(wx, wy) - z).astype(np.float32)}, resolution, (0.0, 0.0), "base_link") if with_truth else None,
                truth_class=terrain_class(wx, wy) if with_truth else None,
                feature_names=[f"class_{CLASS_NAMES[1 + i % 3]}" for i in range(n_features)] if n_features else None,
            )
        if with_lidar:
            w.set_lidar_info(model="synthetic rotating 2D lidar", range_m=LIDAR_RANGE)
            nP = int(lidar_points)
            intensity = np.array([0.0, 0.3, 0.6, 0.45], np.float32)
            for b0 in range(0, len(lidar_frames), 1000):  # vectorised over blocks of scans
                fr = lidar_frames[b0 : b0 + 1000]
                nb = len(fr)
                r = np.sqrt(rng.uniform(0.5**2, LIDAR_RANGE**2, (nb, nP)))
                th = rng.uniform(-np.pi, np.pi, (nb, nP))
                px = true_pose[fr, 0:1] + r * np.cos(th)
                py = true_pose[fr, 1:2] + r * np.sin(th)
                pw = np.stack([px, py, measured_height(px, py)], -1) + rng.normal(0, 0.01, (nb, nP, 3))
                pb = np.einsum("bpi,bij->bpj", pw - true_pose[fr, None, :3], R[fr])  # R^T (p - t)
                inten = intensity[terrain_class(px, py)]
                pts = np.concatenate([pb, inten[..., None]], -1).astype(np.float32)
                for b, k in enumerate(fr):
                    w.add_lidar_scan(int(k), pts[b])
        if with_camera and n_images > 0:
            iw, ih = image_size
            f = 0.9 * iw
            K = np.array([[f, 0, (iw - 1) / 2], [0, f, (ih - 1) / 2], [0, 0, 1.0]])
            R_bc = np.array([[0, 0, 1], [-1, 0, 0], [0, -1, 0]], float)  # optical -> base (looking forward)
            T0 = np.eye(4)
            T0[:3, :3] = R_bc
            T0[:3, 3] = [0.3, 0.0, 0.45]
            w.add_camera("front", K, iw, ih, T0, depth_scale=0.001, rgb_format=rgb_format)
            cam_frames = np.unique(np.round(np.linspace(0, N - 1, n_images)).astype(np.int64))
            uu, vv = np.meshgrid(np.arange(iw), np.arange(ih))
            rays_c = np.stack([(uu - K[0, 2]) / f, (vv - K[1, 2]) / f, np.ones_like(uu, dtype=float)], -1).reshape(-1, 3)
            holds_xy = np.stack([9 * np.sin(np.linspace(0, 2 * np.pi, 40, endpoint=False)), 5 * np.sin(2 * np.linspace(0, 2 * np.pi, 40, endpoint=False))], -1) + rng.normal(0, 1.0, (40, 2))
            hold_tree = cKDTree(holds_xy)
            meas_w = measured_height(WX, WY)

            def raster(x, y):
                i, j, inside = world.world_to_cell(np.stack([x, y], -1))
                return np.where(inside, meas_w[np.clip(i, 0, wshape[0] - 1), np.clip(j, 0, wshape[1] - 1)], -np.inf)

            palette = np.array([[135, 180, 235], [110, 110, 115], [70, 150, 60], [170, 150, 110]], float)
            for j, k in enumerate(cam_frames):
                down = -0.55 + 0.45 * np.sin(j * 1.3)  # arm camera pitching between about -1.0 and -0.1 rad
                cd, sd = np.cos(down), np.sin(down)
                Rt = np.array([[1, 0, 0], [0, cd, -sd], [0, sd, cd]])  # rotation about the optical x axis
                Tk = T0.copy()
                Tk[:3, :3] = R_bc @ Rt
                Rw = R[k] @ Tk[:3, :3]
                origin = true_pose[k, :3] + R[k] @ Tk[:3, 3]
                tilt = float(np.arcsin(np.clip(Rw[2, 2], -1, 1)))
                dirs = rays_c @ Rw.T
                s = _ray_march(origin, dirs, LIDAR_RANGE, raster)
                hit = np.isfinite(s)
                pw = origin[None] + np.nan_to_num(s)[:, None] * dirs
                cls = np.where(hit, terrain_class(pw[:, 0], pw[:, 1]), 0)
                shade = 0.75 + 0.25 * np.sin(3.0 * pw[:, 0]) * np.sin(3.0 * pw[:, 1])
                rgb = palette[cls] * np.where(hit, shade, 1.0)[:, None]
                rgb = np.clip(rgb + rng.normal(0, 3.0, rgb.shape), 0, 255).astype(np.uint8).reshape(ih, iw, 3)
                depth = np.where(hit, s, np.nan).astype(np.float32).reshape(ih, iw)
                dh, _ = hold_tree.query(pw[:, :2])
                holds = np.where(hit & (dh < 0.25), np.where(cls == 3, 3, 1), 0).astype(np.uint8).reshape(ih, iw)
                w.add_image(
                    "front",
                    int(k),
                    rgb,
                    depth=depth,
                    tilt=tilt,
                    truth_holds=holds if with_truth else None,
                    truth_class=cls.astype(np.uint8).reshape(ih, iw) if with_truth else None,
                    T_base_camera=Tk,
                )
    return w.path
