"""A small, analytic simulated run for the label tests: a quadruped trotting along +x over a flat
world of terrain stripes, a forward camera pitched down, exact per-pixel truth classes and depth
from ray-plane intersection, written with the real ``SessionWriter``.

Used by the label, label API and label end-to-end tests (``make_striped_session``); ``render``,
``camera_T`` and ``class_at_x`` are the references they compare with.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np

from terrainstudio.sessions.simulate.materials import MATERIAL_NAMES

# stripes along x: [x_start, class name]; the world is flat at z = 0
STRIPES = [(-100.0, "asphalt"), (4.0, "grass"), (9.0, "sand"), (13.0, "dirt"), (18.0, "gravel")]
COLORS = {"asphalt": (70, 70, 75), "grass": (70, 140, 55), "sand": (215, 190, 130), "dirt": (110, 80, 55),
          "gravel": (150, 120, 100)}
FOOT_OFFSETS = np.array([[0.3, 0.2], [0.3, -0.2], [-0.3, 0.2], [-0.3, -0.2]])
FOOT_NAMES = ["LF", "RF", "LH", "RH"]


def class_at_x(x: np.ndarray) -> np.ndarray:
    """Truth class id (material index) of the stripe at x."""
    starts = np.array([s for s, _ in STRIPES])
    ids = np.array([MATERIAL_NAMES.index(n) for _, n in STRIPES])
    return ids[np.searchsorted(starts, np.asarray(x), side="right") - 1]


def camera_T(pitch_down: float = 0.5, height: float = 0.5, forward: float = 0.3) -> np.ndarray:
    """T_base_camera of a forward camera pitched down by ``pitch_down`` rad."""
    c, s = np.cos(pitch_down), np.sin(pitch_down)
    R_pitch = np.array([[c, 0, s], [0, 1, 0], [-s, 0, c]])
    R_opt = np.array([[0.0, 0.0, 1.0], [-1.0, 0.0, 0.0], [0.0, -1.0, 0.0]])
    T = np.eye(4)
    T[:3, :3] = R_pitch @ R_opt
    T[:3, 3] = [forward, 0.0, height]
    return T


def render(pose: np.ndarray, K: np.ndarray, T_bc: np.ndarray, w: int, h: int):
    """RGB, depth (NaN sky) and truth class (0 sky) of the flat striped world."""
    from terrainstudio.core.rotations import rpy_to_matrix

    T_wb = np.eye(4)
    T_wb[:3, :3] = rpy_to_matrix(pose[3], pose[4], pose[5])
    T_wb[:3, 3] = pose[:3]
    T_wc = T_wb @ T_bc
    jj, ii = np.meshgrid(np.arange(w, dtype=float), np.arange(h, dtype=float))  # pixel i centred on i
    rays = np.stack([jj, ii, np.ones_like(jj)], -1) @ np.linalg.inv(K).T  # camera frame, z = 1
    d = rays @ T_wc[:3, :3].T
    o = T_wc[:3, 3]
    with np.errstate(divide="ignore", invalid="ignore"):
        t = -o[2] / d[..., 2]
    hit = (d[..., 2] < 0) & (t > 0) & (t < 30)
    X = o[0] + t * d[..., 0]
    cls = np.where(hit, class_at_x(np.where(hit, X, 0.0)), 0).astype(np.uint8)
    depth = np.where(hit, t, np.nan).astype(np.float32)
    rgb = np.zeros((h, w, 3), np.uint8)
    for name, col in COLORS.items():
        rgb[cls == MATERIAL_NAMES.index(name)] = col
    rgb[cls == 0] = (150, 190, 230)
    return rgb, depth, cls


def make_striped_session(out_dir: Path, name: str = "stripes", n_frames: int = 400, dt: float = 0.1,
                         speed: float = 0.6, image_every: int = 10, w: int = 160, h: int = 120,
                         with_truth: bool = True, images: bool = True) -> Path:
    """Write the run; returns its folder. Trot gait: diagonal pairs alternate stance every 0.5 s;
    a foot in stance stays where it touched down."""
    from terrainstudio.sessions.writer import SessionWriter

    N = n_frames
    t = np.arange(N) * dt
    x = -1.0 + speed * t
    y = 0.05 * np.sin(0.2 * t)
    yaw = np.gradient(y, x)
    pose = np.column_stack([x, y, np.full(N, 0.5), np.zeros(N), np.zeros(N), np.arctan(yaw)])
    period = 1.0
    phase = (t % period) / period
    contact = np.zeros((N, 4), bool)
    contact[:, [0, 3]] = (phase < 0.5)[:, None]
    contact[:, [1, 2]] = (phase >= 0.5)[:, None]
    feet = np.zeros((N, 4, 3))
    for f in range(4):  # a foot is placed at touchdown and stays during its stance
        nominal = pose[:, :2] + FOOT_OFFSETS[f]
        start = np.zeros(N, np.int64)
        k0 = 0
        for k in range(N):
            if contact[k, f] and (k == 0 or not contact[k - 1, f]):
                k0 = k
            start[k] = k0
        feet[:, f, :2] = np.where(contact[:, f, None], nominal[start], nominal)
        feet[:, f, 2] = np.where(contact[:, f], 0.0, 0.08)
    K = np.array([[120.0, 0, (w - 1) / 2], [0, 120.0, (h - 1) / 2], [0, 0, 1]])
    T_bc = camera_T()
    with SessionWriter(out_dir, name, robot="quadruped", description="labels test: striped flat world") as wr:
        wr.set_frames((t * 1e9).astype(np.int64) + 1_000, pose, foot_contact=contact, foot_names=FOOT_NAMES,
                      foot_positions=feet)
        if with_truth:
            wr.set_frame_truth_class(class_at_x(x), MATERIAL_NAMES)
        if images:
            wr.add_camera("front", K, w, h, T_bc)
            for k in range(0, N, image_every):
                rgb, depth, cls = render(pose[k], K, T_bc, w, h)
                wr.add_image("front", k, rgb, depth=depth, truth_class=cls if with_truth else None)
    return Path(out_dir) / name
