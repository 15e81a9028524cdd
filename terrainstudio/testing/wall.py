"""Small climbing-wall sessions for the holds tests (a ``SessionWriter`` session with true hold masks).

``make_wall_session`` writes a 640 x 480 RGB-D camera ``arm`` looking at a wall with round holds:
depth grows linearly with the row (1.5 m .. 3.0 m), true holds are discs of class 1 / 2 / 3.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np

from terrainstudio.sessions import SessionWriter

__all__ = ["WALL_W", "WALL_H", "HOLDS", "wall_truth", "make_wall_session"]

WALL_W, WALL_H = 640, 480
#: (x, y, radius, class) of the true holds
HOLDS = [(120, 100, 18, 1), (300, 160, 22, 2), (500, 120, 16, 3), (200, 330, 25, 1), (450, 360, 20, 3), (580, 260, 14, 2)]


def wall_truth() -> np.ndarray:
    """The (H, W) true hold classes of the wall (0 none, 1 foot, 2 hand, 3 both)."""
    yy, xx = np.mgrid[0:WALL_H, 0:WALL_W]
    m = np.zeros((WALL_H, WALL_W), np.uint8)
    for x, y, r, c in HOLDS:
        m[(xx + 0.5 - x) ** 2 + (yy + 0.5 - y) ** 2 <= r * r] = c
    return m


def make_wall_session(root: Path, name: str = "wall", n_images: int = 2) -> Path:
    """Write ``<root>/<name>``: 10 frames and ``n_images`` images of camera ``arm`` (image m at frame
    4 m, tilted 0.2 + 0.3 m rad), each with the same picture, depth and true hold mask; returns its folder."""
    yy, xx = np.mgrid[0:WALL_H, 0:WALL_W]
    truth = wall_truth()
    depth = (1.5 + 1.5 * yy / WALL_H).astype(np.float32)
    depth = np.where(truth > 0, depth - 0.05, depth).astype(np.float32)
    depth[:8, :8] = np.nan
    base = (120 + 40 * np.sin(xx / 23.0) * np.cos(yy / 31.0)).astype(np.float64)
    rgb = np.stack([base, base * 0.9, base * 0.8], -1)
    rgb[truth > 0] = (200, 60, 40)
    rgb = np.clip(rgb, 0, 255).astype(np.uint8)
    n = 10
    with SessionWriter(root, name, robot="quadruped", overwrite=True) as w:
        w.set_frames(np.arange(n, dtype=np.int64) * 100_000_000, np.zeros((n, 6)))
        K = np.array([[525.0, 0, 319.5], [0, 525.0, 239.5], [0, 0, 1]])
        T = np.eye(4)
        T[:3, :3] = [[0, 0, 1], [-1, 0, 0], [0, -1, 0]]
        w.add_camera("arm", K, WALL_W, WALL_H, T)
        for m in range(n_images):
            w.add_image("arm", m * 4, rgb, depth=depth, tilt=0.2 + 0.3 * m, truth_holds=truth)
        path = w.close()
    return Path(path)
