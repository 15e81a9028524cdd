"""The 22 hand-crafted features of doc 004 sec. III-E (the foot-cost features of [25]-[27]).

For each of three square sub-images of the normalised depth patch centred on its centre (10 x 10,
30 x 30 and 50 x 50 of the 60 x 60 patch), seven features of the "heights" (the normalised depth
channel): standard deviation; maximum and minimum relative to the height at the centre (the mean
of the central 2 x 2 pixels); mean slope in x and in y (mean of the first differences along the
columns / the rows); mean curvature in x and in y (mean of the second differences); then the camera
tilt angle θ (rad): ``f ∈ R^22``, ordered scale-major (10: std, max, min, sx, sy, cx, cy; 30: ...).
"""

from __future__ import annotations

import numpy as np

__all__ = ["hold_features", "FEATURE_NAMES", "SCALES"]

SCALES = (10, 30, 50)
_PER_SCALE = ("std", "max_rel", "min_rel", "slope_x", "slope_y", "curv_x", "curv_y")
FEATURE_NAMES = [f"{n}_{s}" for s in SCALES for n in _PER_SCALE] + ["tilt"]


def hold_features(depth: np.ndarray, tilt: np.ndarray) -> np.ndarray:
    """depth: (N, P, P) normalised depth patches (channel 1 of the patch dataset); tilt: (N,) rad.
    Returns (N, 22) float64."""
    depth = np.asarray(depth, dtype=np.float64)
    if depth.ndim != 3 or depth.shape[1] != depth.shape[2]:
        raise ValueError(f"depth: expected (N, P, P) patches, found shape {depth.shape}")
    N, P, _ = depth.shape
    c0 = P // 2 - 1
    centre = depth[:, c0:c0 + 2, c0:c0 + 2].mean(axis=(1, 2))
    out = np.empty((N, len(FEATURE_NAMES)), dtype=np.float64)
    for k, s in enumerate(SCALES):  # three scales, each vectorised over patches
        a = (P - s) // 2
        sub = depth[:, a:a + s, a:a + s]
        col = 7 * k
        out[:, col] = sub.reshape(N, -1).std(axis=1)
        out[:, col + 1] = sub.max(axis=(1, 2)) - centre
        out[:, col + 2] = sub.min(axis=(1, 2)) - centre
        out[:, col + 3] = np.diff(sub, axis=2).mean(axis=(1, 2))
        out[:, col + 4] = np.diff(sub, axis=1).mean(axis=(1, 2))
        out[:, col + 5] = np.diff(sub, n=2, axis=2).mean(axis=(1, 2))
        out[:, col + 6] = np.diff(sub, n=2, axis=1).mean(axis=(1, 2))
    out[:, -1] = np.asarray(tilt, dtype=np.float64).reshape(N)
    return out
