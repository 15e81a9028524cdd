"""The driver: moves the robot along a world's closed path, changes flipper modes before obstacles.

Doc 002: an operator drives the tracked robot across obstacles and picks one of five flipper
configuration modes (Table 2.1) *before* each obstacle: 3 = front obstacle (climbing up),
4 = back obstacle (going down), 5 = edge / peak traversing, 1 = unstable terrain with holes,
2 = compact (best lidar view, flat ground). The mode is chosen from the support profile along the
path within ``lookahead_m`` ahead; at each change the robot stops while the flippers move
(doc 002 Fig. 6.2: the pitch changes while the robot does not move).

Everything is vectorised over path samples and frames: the motion is planned as arc length
``s(t)`` through knots ``(time, s, joint angles)`` and sampled at the frame times.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from .materials import MATERIALS
from .worlds import World

__all__ = ["DriverConfig", "Drive", "smooth_loop", "plan_drive", "choose_modes"]

_COT = np.array([m.cot for m in MATERIALS])


@dataclass
class DriverConfig:
    """How the operator drives.

    Attributes:
        ds: path sampling step (m).
        lookahead_m: distance ahead the operator looks to pick the flipper mode.
        threshold_m: height change within the lookahead that calls for an obstacle mode.
        rough_std_m: profile roughness (std) above which mode 1 (unstable terrain) is used.
        min_segment_m: mode segments shorter than this are merged into the previous mode.
        flipper_speed: flipper angular speed during a mode change (rad/s).
        obstacle_speed_factor: speed factor while in an obstacle mode (3, 4, 5).
        wobble_m: lateral deviation from the path (std, smooth).
    """

    ds: float = 0.05
    lookahead_m: float = 1.5
    threshold_m: float = 0.07
    rough_std_m: float = 0.03
    min_segment_m: float = 0.6
    flipper_speed: float = np.radians(90.0)
    obstacle_speed_factor: float = 0.6
    wobble_m: float = 0.04


@dataclass
class Drive:
    """A planned drive sampled at the frames.

    Attributes:
        t_s: ``(N,)`` frame times (s).
        x, y, yaw: ``(N,)`` commanded planar pose (the true x, y, yaw of the run).
        s: ``(N,)`` arc length driven (m, cumulative over loops).
        mode: ``(N,)`` int flipper mode number (Table 2.1) or ``None`` for robots without modes.
        joints: ``(N, J)`` joint angles (rad) or ``None``.
        speed: ``(N,)`` planar speed (m/s).
    """

    t_s: np.ndarray
    x: np.ndarray
    y: np.ndarray
    yaw: np.ndarray
    s: np.ndarray
    mode: np.ndarray | None
    joints: np.ndarray | None
    speed: np.ndarray


def smooth_loop(waypoints: np.ndarray, iterations: int = 4) -> np.ndarray:
    """Chaikin corner cutting of a closed polygon ``(P, 2) -> (P * 2**iterations, 2)``."""
    p = np.asarray(waypoints, float)
    if p.ndim != 2 or p.shape[1] != 2 or len(p) < 3:
        raise ValueError(f"waypoints: expected a closed loop (P >= 3, 2), found shape {p.shape}")
    for _ in range(iterations):
        q = np.roll(p, -1, axis=0)
        p = np.stack([0.75 * p + 0.25 * q, 0.25 * p + 0.75 * q], 1).reshape(-1, 2)
    return p


def _resample_loop(poly: np.ndarray, ds: float) -> tuple[np.ndarray, np.ndarray, float]:
    closed = np.concatenate([poly, poly[:1]])
    seg = np.linalg.norm(np.diff(closed, axis=0), axis=1)
    cum = np.concatenate([[0.0], np.cumsum(seg)])
    L = float(cum[-1])
    s = np.arange(0.0, L, ds)
    xy = np.stack([np.interp(s, cum, closed[:, 0]), np.interp(s, cum, closed[:, 1])], -1)
    return s, xy, L


def choose_modes(profile: np.ndarray, cfg: DriverConfig) -> np.ndarray:
    """Flipper mode number per path sample from the support profile ``(S,)`` along a closed path.

    Returns:
        ``(S,)`` int in 1..5 (doc 002 Table 2.1).
    """
    S = len(profile)
    n = max(int(round(cfg.lookahead_m / cfg.ds)), 1)
    ahead = np.stack([np.roll(profile, -k) for k in range(n + 1)])  # (n+1, S): profile[i + k]
    rise = ahead.max(0) - profile
    drop = profile - ahead.min(0)
    around = np.stack([np.roll(profile, k) for k in range(-n, n + 1)])
    rough = around.std(0)
    up, down = rise > cfg.threshold_m, drop > cfg.threshold_m
    mode = np.where(up & down, 5, np.where(up, 3, np.where(down, 4, np.where(rough > cfg.rough_std_m, 1, 2))))
    # merge short segments into the previous mode (a loop over segments, not samples)
    min_len = max(int(round(cfg.min_segment_m / cfg.ds)), 1)
    for _ in range(3):
        change = np.flatnonzero(np.diff(mode) != 0) + 1
        starts = np.concatenate([[0], change])
        ends = np.concatenate([change, [S]])
        short = (ends - starts) < min_len
        if not short[1:].any():
            break
        for a, b, sh in zip(starts[1:], ends[1:], short[1:]):
            if sh:
                mode[a:b] = mode[a - 1]
    return mode.astype(np.int32)


def _smooth_noise_1d(t: np.ndarray, rng: np.random.Generator, std: float, period: float, n: int = 6) -> np.ndarray:
    out = np.zeros_like(t, dtype=float)
    for _ in range(n):
        out += np.sin(2 * np.pi * t / (period * rng.uniform(0.5, 1.5)) + rng.uniform(0, 2 * np.pi))
    return std * out * np.sqrt(2.0 / n)


def plan_drive(world: World, robot, duration_s: float, rate_hz: float, rng: np.random.Generator, cfg: DriverConfig | None = None) -> Drive:
    """Plan the drive of a whole run.

    Args:
        world: the world (its ``path`` is a closed loop, driven repeatedly if the run is long).
        robot: a :class:`~terrainstudio.robots.RobotModel` (modes are used when it has
            ``mode_numbers`` 1..5, i.e. the tracked robot).
        duration_s, rate_hz: run length and frame rate.
    """
    cfg = cfg or DriverConfig()
    if not (duration_s > 0 and rate_hz > 0):
        raise ValueError(f"duration/rate: expected positive seconds and Hz, found {duration_s}, {rate_hz}")
    poly = smooth_loop(world.path)
    s_path, xy, L = _resample_loop(poly, cfg.ds)
    xy = np.roll(xy, -int(np.argmin(np.linalg.norm(xy - np.asarray(world.path[0], float), axis=1))), axis=0)
    S = len(s_path)
    tang = np.roll(xy, -1, axis=0) - np.roll(xy, 1, axis=0)
    yaw_path = np.arctan2(tang[:, 1], tang[:, 0])
    normal = np.stack([-np.sin(yaw_path), np.cos(yaw_path)], -1)
    # support profile across the robot's width (max over 5 lateral samples)
    half_w = 0.5 * float(getattr(robot, "width", 0.5))
    offs = np.linspace(-half_w, half_w, 5)
    samp = xy[:, None, :] + offs[None, :, None] * normal[:, None, :]
    prof = np.nanmax(world.grid.sample(samp.reshape(-1, 2), "elevation", "nearest").reshape(S, 5), axis=1)
    prof = np.nan_to_num(prof, nan=0.0)
    mats = world.grid.sample(xy, "material", "nearest").astype(np.int64)
    has_modes = set(getattr(robot, "mode_numbers", {}) or {}) >= {1, 2, 3, 4, 5}
    mode_path = choose_modes(prof, cfg) if has_modes else None
    # speed along the path: slower on costly materials and in obstacle modes
    v = world.speed * np.clip(0.5 / np.maximum(_COT[mats], 0.3), 0.5, 1.0) ** 0.5
    if mode_path is not None:
        v = np.where(np.isin(mode_path, (3, 4, 5)), v * cfg.obstacle_speed_factor, v)
    need_s = world.speed * duration_s * 1.2 + L
    n_loops = int(np.ceil(need_s / L)) + 1
    s_all = (s_path[None, :] + L * np.arange(n_loops)[:, None]).reshape(-1)
    v_all = np.tile(v, n_loops)
    dt = np.concatenate([[0.0], cfg.ds / v_all[:-1]])
    J = getattr(robot, "n_joints", 0)
    if mode_path is not None and J:
        mode_all = np.tile(mode_path, n_loops)
        angles = {m: robot.mode_angles(m) for m in (1, 2, 3, 4, 5)}
        A = np.stack([angles[m] for m in range(1, 6)])  # (5, J)
        first = mode_all[0]
        prev = np.concatenate([[first], mode_all[:-1]])
        change = mode_all != prev
        dmax = np.abs(A[mode_all - 1] - A[prev - 1]).max(1)
        pause = np.where(change, dmax / cfg.flipper_speed + 0.5, 0.0)
        T = np.cumsum(dt + pause)
        k_T = np.concatenate([T, (T - pause)[change]])
        k_S = np.concatenate([s_all, s_all[change]])
        k_J = np.concatenate([A[mode_all - 1], A[prev[change] - 1]])
        k_M = np.concatenate([mode_all, mode_all[change]])
        order = np.lexsort((np.concatenate([np.ones(len(T)), np.zeros(int(change.sum()))]), k_T))
        k_T, k_S, k_J, k_M = k_T[order], k_S[order], k_J[order], k_M[order]
    else:
        T = np.cumsum(dt)
        k_T, k_S, k_M = T, s_all, None
        k_J = None
    t_s = np.arange(int(round(duration_s * rate_hz))) / rate_hz
    if t_s[-1] > k_T[-1]:
        raise ValueError(f"duration: expected a run the planned path can fill, found {duration_s} s > {k_T[-1]:.1f} s")
    s = np.interp(t_s, k_T, k_S)
    s_mod = np.mod(s, L)
    x = np.interp(s_mod, s_path, xy[:, 0], period=L)
    y = np.interp(s_mod, s_path, xy[:, 1], period=L)
    c, sn = np.interp(s_mod, s_path, np.cos(yaw_path), period=L), np.interp(s_mod, s_path, np.sin(yaw_path), period=L)
    yaw = np.arctan2(sn, c)
    wob = _smooth_noise_1d(s, rng, cfg.wobble_m, 6.0)
    x, y = x - np.sin(yaw) * wob, y + np.cos(yaw) * wob
    yaw = yaw + _smooth_noise_1d(s, rng, np.radians(1.0), 4.0)
    if k_J is not None:
        joints = np.stack([np.interp(t_s, k_T, k_J[:, j]) for j in range(J)], -1)
        idx = np.clip(np.searchsorted(k_T, t_s, side="right") - 1, 0, len(k_T) - 1)
        mode = k_M[idx].astype(np.int32)
    else:
        joints = None
        mode = None
    speed = np.gradient(s, t_s) if len(t_s) > 1 else np.zeros(1)
    return Drive(t_s, x, y, yaw, s, mode, joints, speed)
