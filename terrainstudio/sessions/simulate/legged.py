"""Legged locomotion signals: gait phases, footholds, foot contacts and stance forces (doc 001).

A periodic gait (trot for 4 feet, alternating tripods for 6) with frequency ``f`` and duty factor
``beta``: foot ``i`` has phase ``phi_i(t) = f t + offset_i (mod 1)`` and is in stance while
``phi_i < beta``. During stance ``n`` of foot ``i`` it rests on a fixed foothold: the nominal foot
position transformed by the body pose at mid-stance, put on the true support (sunk by the
material's sinkage). In swing it moves on an arc to the next foothold.

Stance forces (force-torque sensors on the feet, expressed in base_link axes): the weight
``m g`` shared among the stance feet with a smooth loading profile, a touchdown transient whose
peak and damping depend on the terrain stiffness (hard ground: sharp impact; soft: damped,
doc 001 Fig. 7), fore-aft braking / propulsion, and sensor noise. The ground reaction score of
doc 001 is later computed from these signals.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from terrainstudio.core import rpy_to_matrix

from .materials import MATERIALS

__all__ = ["GaitConfig", "legged_signals"]

_STIFF = np.array([m.stiffness for m in MATERIALS])
_SINK = np.array([m.sinkage_m for m in MATERIALS])


@dataclass
class GaitConfig:
    """Gait parameters (ANYmal trotting at ~0.3 m/s, doc 001)."""

    frequency_hz: float = 1.2
    duty: float = 0.6
    swing_height: float = 0.08
    force_noise: float = 2.0


def _offsets(names: list[str]) -> np.ndarray:
    F = len(names)
    if F == 4:  # trot: diagonal pairs (LF, RH) and (RF, LH)
        diag = {"LF": 0.0, "RH": 0.0, "RF": 0.5, "LH": 0.5}
        if set(names) == set(diag):
            return np.array([diag[n] for n in names])
    return (np.arange(F) % 2) * 0.5  # alternating tripods / pairs


def legged_signals(
    t_s: np.ndarray,
    x: np.ndarray,
    y: np.ndarray,
    yaw: np.ndarray,
    body_pose: np.ndarray,
    speed: np.ndarray,
    robot,
    world,
    rng: np.random.Generator,
    cfg: GaitConfig | None = None,
) -> dict[str, np.ndarray]:
    """Foot contacts, world foot positions and stance forces of a legged run.

    Args:
        t_s: ``(N,)`` frame times; ``x, y, yaw``: ``(N,)`` planar pose; ``body_pose``: ``(N, 6)``
            true pose (for the force frame); ``speed``: ``(N,)`` m/s (standing still: all feet down).
        robot: a legged :class:`~terrainstudio.robots.RobotModel` (``foot_names``,
            ``foot_positions_nominal``, ``total_mass``).
        world: the :class:`~.worlds.World` (support and material).

    Returns:
        dict with ``contact (N, F) bool``, ``positions (N, F, 3)`` world, ``force (N, F, 3)``
        newtons in base_link axes, ``foothold_material (N, F)`` int.
    """
    cfg = cfg or GaitConfig()
    names = list(robot.foot_names)
    F = len(names)
    if F == 0:
        raise ValueError(f"robot: expected a legged robot with feet, found {robot.name!r} without foot_names")
    nom = np.asarray(robot.foot_positions_nominal, float)  # (F, 3)
    f, beta = cfg.frequency_hz, cfg.duty
    off = _offsets(names)
    cyc = f * t_s[:, None] + off[None, :]  # (N, F)
    n_step = np.floor(cyc)
    phi = cyc - n_step
    moving = np.convolve(speed > 0.02, np.ones(3), "same") > 0
    stance = (phi < beta) | ~moving[:, None]

    def foothold(step):  # step (N, F) int -> (N, F, 3) world foothold of that stance
        t_mid = (step - off[None, :] + beta / 2) / f
        xm, ym = np.interp(t_mid, t_s, x), np.interp(t_mid, t_s, y)
        c, s = np.cos(np.interp(t_mid, t_s, np.unwrap(yaw))), np.sin(np.interp(t_mid, t_s, np.unwrap(yaw)))
        px = xm + c * nom[None, :, 0] - s * nom[None, :, 1]
        py = ym + s * nom[None, :, 0] + c * nom[None, :, 1]
        xy = np.stack([px, py], -1)
        h = world.grid.sample(xy.reshape(-1, 2), "elevation", "bilinear").reshape(px.shape)
        m = world.grid.sample(xy.reshape(-1, 2), "material", "nearest").reshape(px.shape).astype(np.int64)
        return np.stack([px, py, h - _SINK[m]], -1), m

    cur, mat_cur = foothold(n_step)
    nxt, _ = foothold(n_step + 1)
    tau = np.clip((phi - beta) / (1 - beta), 0.0, 1.0)[..., None]
    swing_pos = (1 - tau) * cur + tau * nxt
    swing_pos[..., 2] += cfg.swing_height * np.sin(np.pi * tau[..., 0])
    positions = np.where(stance[..., None], cur, swing_pos)
    # stance forces: loading profile, weight shared among stance feet
    prog = np.clip(phi / beta, 0, 1)
    load = np.where(stance, np.sqrt(np.clip(np.sin(np.pi * np.clip(prog, 0.02, 0.98)), 0, None)), 0.0)
    load = np.where(~moving[:, None], 1.0, load)
    share = load / np.maximum(load.sum(1, keepdims=True), 1e-9)
    mg = robot.total_mass * 9.81
    stiff = _STIFF[mat_cur]
    tt = prog * beta / f  # time since touchdown (s)
    decay = 0.02 + 0.08 * (1 - stiff)
    impact = 0.8 * mg * stiff * np.exp(-tt / decay) * np.sin(np.pi * np.clip(tt / (2.5 * decay), 0, 1))
    impact = np.where(stance & moving[:, None], impact, 0.0)
    fz = mg * share + impact
    fx = -0.15 * fz * np.cos(np.pi * prog) * moving[:, None]
    fy = 0.05 * fz * rng.normal(0, 1, fz.shape)
    sink_wobble = (1 - stiff) * 0.1 * mg * share * np.sin(2 * np.pi * 6 * tt)
    fz = fz + sink_wobble
    f_world = np.stack([fx, fy, fz], -1) * stance[..., None]
    # express in base_link axes: R^T f
    R = rpy_to_matrix(body_pose[:, 3], body_pose[:, 4], body_pose[:, 5])
    c, s = np.cos(yaw), np.sin(yaw)
    fxw = c[:, None] * f_world[..., 0] - s[:, None] * f_world[..., 1]
    fyw = s[:, None] * f_world[..., 0] + c[:, None] * f_world[..., 1]
    f_map = np.stack([fxw, fyw, f_world[..., 2]], -1)
    force = np.einsum("nji,nfj->nfi", R, f_map) + rng.normal(0, cfg.force_noise, f_map.shape)
    return {"contact": stance, "positions": positions, "force": force, "foothold_material": mat_cur}
