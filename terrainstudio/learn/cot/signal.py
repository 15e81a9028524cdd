"""Cost of transport per stride (doc 003 eq. 1): ``CoT = P / (m g v)``.

Doc 003 measures the instantaneous power ``P`` (62 Hz) and the speed ``v`` from the localisation and
learns one CoT value per location the robot reaches. Instantaneous ``P / v`` is useless for a
legged robot (power and speed oscillate within a gait cycle, and ``v`` passes near zero), so the
averaging window is **one stride**: the time between two touchdowns of the same foot (the first
foot of the session's ``foot_contact``). Over a stride the CoT is the energy per distance and
weight::

    CoT_s = (sum_k P_k dt_k) / (m g sum_k v_k dt_k) = mean(P) / (m g mean(v))

A session without foot contacts (a wheeled / tracked run) uses fixed windows of
``window_s`` seconds instead. Windows in which the robot barely moves (mean speed below
``min_speed``) have no CoT (NaN): the ratio is unbounded there.

The result is a derived signal (``<session>/derived/cot/cot_per_stride.npz``); the raw recording is
never modified.
"""

from __future__ import annotations

import json
from dataclasses import dataclass
from pathlib import Path

import numpy as np

__all__ = ["G", "CotSignal", "CotSignalError", "cot_per_stride", "stride_windows", "write_cot_signal", "read_cot_signal",
           "COT_SIGNAL_FILE"]

G = 9.81
COT_SIGNAL_FILE = "cot/cot_per_stride.npz"


class CotSignalError(ValueError):
    """A session lacks what the cost of transport needs (power, velocity or a robot mass)."""


@dataclass
class CotSignal:
    """The CoT of every stride of a run.

    Attributes:
        start, end: ``(S,)`` first and one-past-last frame of each stride.
        t_ns: ``(S,)`` int64 time of the stride's middle.
        xyz: ``(S, 3)`` mean recorded base_link position over the stride (map frame).
        power: ``(S,)`` mean power (W).
        speed: ``(S,)`` mean planar speed (m/s).
        cot: ``(S,)`` dimensionless CoT (NaN where the robot barely moved).
        mass: robot mass (kg).
        window: ``"stride"`` (foot touchdowns) or ``"fixed"``.
    """

    start: np.ndarray
    end: np.ndarray
    t_ns: np.ndarray
    xyz: np.ndarray
    power: np.ndarray
    speed: np.ndarray
    cot: np.ndarray
    mass: float
    window: str

    def __len__(self) -> int:
        return len(self.cot)

    def valid(self) -> np.ndarray:
        """``(S,)`` bool: strides with a finite CoT."""
        return np.isfinite(self.cot)


def stride_windows(t_s: np.ndarray, foot_contact: np.ndarray | None, window_s: float = 1.0) -> np.ndarray:
    """Window boundaries ``(S + 1,)`` (frame indices): touchdowns of the first foot, else every ``window_s``.

    Args:
        t_s: ``(N,)`` frame times (s).
        foot_contact: ``(N, F)`` bool or None.
    """
    N = len(t_s)
    if foot_contact is not None and len(foot_contact) == N and foot_contact.ndim == 2 and foot_contact.shape[1] > 0:
        c = np.asarray(foot_contact[:, 0], bool)
        td = np.flatnonzero(c[1:] & ~c[:-1]) + 1  # touchdowns
        if len(td) >= 2:
            return td
    if N < 2:
        return np.array([0, N])
    edges = np.searchsorted(t_s, np.arange(t_s[0], t_s[-1] + 1e-9, window_s))
    return np.unique(np.append(edges, N))


def cot_per_stride(reader, window_s: float = 1.0, min_speed: float = 0.02) -> CotSignal:
    """CoT per stride of a session (a :class:`~terrainstudio.sessions.SessionReader`).

    Raises:
        CotSignalError: the session has no power or no velocity (naming what is missing).
    """
    missing = [n for n, a in (("power (frames/power.npy)", reader.power), ("velocity (frames/velocity.npy)", reader.velocity)) if a is None]
    if missing:
        raise CotSignalError(
            f"session {reader.name}: the cost of transport (CoT = P / (m g v)) needs the power and the velocity of the run; "
            f"this session has no {' and no '.join(missing)}")
    try:
        mass = float(reader.robot().total_mass)
    except Exception as exc:  # noqa: BLE001 - any failure to load the robot means no mass
        raise CotSignalError(f"session {reader.name}: the cost of transport needs the robot's mass; its robot could not be loaded ({exc})") from None
    t_s = (np.asarray(reader.timestamps, np.int64) - int(reader.timestamps[0])) / 1e9
    P = np.asarray(reader.power, np.float64)
    vel = np.asarray(reader.velocity, np.float64)
    v = np.hypot(vel[:, 0], vel[:, 1])
    pose = np.asarray(reader.poses, np.float64)
    fc = reader.foot_contact
    edges = stride_windows(t_s, None if fc is None else np.asarray(fc), window_s)
    window = "stride" if fc is not None and len(edges) and edges[0] > 0 else "fixed"
    start, end = edges[:-1], edges[1:]
    keep = end > start
    start, end = start[keep], end[keep]
    if len(start) == 0:
        raise CotSignalError(f"session {reader.name}: the cost of transport needs at least one stride; the run has {len(t_s)} frames")
    # dt-weighted means over each window (trapezoid-free: each frame holds until the next)
    dt = np.diff(t_s, append=t_s[-1] + (t_s[-1] - t_s[-2] if len(t_s) > 1 else 1.0))
    cP = np.concatenate([[0.0], np.cumsum(P * dt)])
    cV = np.concatenate([[0.0], np.cumsum(v * dt)])
    cT = np.concatenate([[0.0], np.cumsum(dt)])
    cX = np.concatenate([np.zeros((1, 3)), np.cumsum(pose[:, :3] * dt[:, None], 0)])
    T = cT[end] - cT[start]
    p_mean = (cP[end] - cP[start]) / T
    v_mean = (cV[end] - cV[start]) / T
    xyz = (cX[end] - cX[start]) / T[:, None]
    with np.errstate(divide="ignore", invalid="ignore"):
        cot = np.where(v_mean >= min_speed, p_mean / (mass * G * v_mean), np.nan)
    mid = (start + end - 1) // 2
    t_ns = np.asarray(reader.timestamps, np.int64)[mid]
    return CotSignal(start, end, t_ns, xyz, p_mean, v_mean, cot, mass, window)


def write_cot_signal(reader, sig: CotSignal | None = None) -> Path:
    """Compute (unless given) and write ``<session>/derived/cot/cot_per_stride.npz``; returns the path."""
    sig = sig if sig is not None else cot_per_stride(reader)
    out = Path(reader.derived_dir) / COT_SIGNAL_FILE
    out.parent.mkdir(parents=True, exist_ok=True)
    tmp = out.with_name(f".{out.name}.tmp.npz")
    np.savez(tmp, start=sig.start, end=sig.end, t_ns=sig.t_ns, xyz=sig.xyz, power=sig.power, speed=sig.speed, cot=sig.cot,
             meta=np.frombuffer(json.dumps({"mass": sig.mass, "window": sig.window}).encode(), np.uint8))
    tmp.replace(out)
    return out


def read_cot_signal(path) -> CotSignal:
    """Read a signal written by :func:`write_cot_signal` (no pickles: ``allow_pickle=False``)."""
    with np.load(path, allow_pickle=False) as z:
        meta = json.loads(bytes(z["meta"]).decode())
        return CotSignal(z["start"], z["end"], z["t_ns"], z["xyz"], z["power"], z["speed"], z["cot"], float(meta["mass"]), meta["window"])
