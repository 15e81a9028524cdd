"""Haar-like edge features of a DEM ROI from integral images (doc 002 sec. 3.2.1, eq. 3.1).

Two kinds of edge feature (doc 002 Fig. 3.4): two rectangles of the same size ``h x w`` cells,
adjacent along x (``"pitch"`` kind: front minus back) or along y (``"roll"`` kind: left minus
right); the value is the difference of their sums of cell values. Every size and position that
fits the 20 x 5 ROI is in the pool: 1500 pitch-kind and 1260 roll-kind features per channel, on two
channels (``elevation`` = mean + 2 std and ``variance``), 5520 in all, plus the two desired flipper
angles of the mode (front, hind; Alg. 2 line 11), 5522 features.

Sums come from the zero-padded integral image ``ii[a, b] = sum_{a' < a, b' < b} roi[a', b']``:
a rectangle's sum is ``ii[a1, b1] - ii[a0, b1] - ii[a1, b0] + ii[a0, b0]`` (three additions,
Fig. 3.5), so a feature is a fixed combination of at most 8 integral-image entries; the pool is
computed with gathers, any subset (``index``) alone for per-frame inference.

Example:
    >>> import numpy as np
    >>> pool = HaarPool((20, 5))
    >>> roi = np.zeros((1, 20, 5)); roi[:, 10:] = 1.0       # a step up at the middle
    >>> f = pool.compute(roi, roi * 0, np.zeros((1, 2)))
    >>> f.shape, float(f[0, pool.names.index("elevation/pitch/a0b0h10w5")])
    ((1, 5522), 50.0)
"""

from __future__ import annotations

import numpy as np

__all__ = ["HaarPool", "integral_image", "CHANNELS"]

CHANNELS = ("elevation", "variance")


def integral_image(x: np.ndarray) -> np.ndarray:
    """``(B, H, W) -> (B, H + 1, W + 1)`` float64, ``ii[:, a, b] = x[:, :a, :b].sum()`` (eq. 3.1)."""
    x = np.asarray(x, np.float64)
    B, H, W = x.shape
    ii = np.zeros((B, H + 1, W + 1))
    ii[:, 1:, 1:] = x.cumsum(1).cumsum(2)
    return ii


class HaarPool:
    """The feature pool of one ROI shape.

    Attributes:
        names: ``(F,)`` feature names ``"<channel>/<kind>/a<row>b<col>h<h>w<w>"`` and
            ``"flipper/front"``, ``"flipper/hind"``.
        corners: ``(F_haar, 8)`` flat integral-image indices and ``signs (F_haar, 8)``.
    """

    def __init__(self, roi_shape=(20, 5)) -> None:
        H, W = int(roi_shape[0]), int(roi_shape[1])
        self.roi_shape = (H, W)
        W1 = W + 1
        rects = []  # (kind, a0, b0, h, w)
        for h in range(1, H // 2 + 1):
            for w in range(1, W + 1):
                for a0 in range(H - 2 * h + 1):
                    for b0 in range(W - w + 1):
                        rects.append(("pitch", a0, b0, h, w))
        for h in range(1, H + 1):
            for w in range(1, W // 2 + 1):
                for a0 in range(H - h + 1):
                    for b0 in range(W - 2 * w + 1):
                        rects.append(("roll", a0, b0, h, w))

        def box(a0, b0, a1, b1, sign):
            return [(a1 * W1 + b1, sign), (a0 * W1 + b1, -sign), (a1 * W1 + b0, -sign), (a0 * W1 + b0, sign)]

        corners, signs, names = [], [], []
        for ch in range(len(CHANNELS)):
            for kind, a0, b0, h, w in rects:
                if kind == "pitch":  # front (larger x, rows a0+h..a0+2h) minus back
                    terms = box(a0 + h, b0, a0 + 2 * h, b0 + w, 1.0) + box(a0, b0, a0 + h, b0 + w, -1.0)
                else:  # left (larger y, cols b0+w..b0+2w) minus right
                    terms = box(a0, b0 + w, a0 + h, b0 + 2 * w, 1.0) + box(a0, b0, a0 + h, b0 + w, -1.0)
                corners.append([ch * (H + 1) * W1 + t[0] for t in terms])
                signs.append([t[1] for t in terms])
                names.append(f"{CHANNELS[ch]}/{kind}/a{a0}b{b0}h{h}w{w}")
        self.corners = np.asarray(corners, np.int64)
        self.signs = np.asarray(signs, np.float64)
        self.n_haar = len(names)
        self.names = names + ["flipper/front", "flipper/hind"]
        self.rects = rects

    @property
    def n_features(self) -> int:
        return len(self.names)

    def compute(self, elevation: np.ndarray, variance: np.ndarray, flippers: np.ndarray, index=None) -> np.ndarray:
        """Features ``(B, F)`` (or ``(B, len(index))``) float64.

        Args:
            elevation, variance: ``(B, H, W)`` gap-free ROIs; flippers: ``(B, 2)`` rad.
            index: optional feature indices to compute (others are not computed).
        """
        e = np.asarray(elevation, np.float64)
        if e.ndim != 3 or e.shape[1:] != self.roi_shape:
            raise ValueError(f"elevation: expected (B, {self.roi_shape[0]}, {self.roi_shape[1]}), found shape {e.shape}")
        B = len(e)
        ii = np.concatenate([integral_image(e).reshape(B, -1), integral_image(variance).reshape(B, -1)], 1)
        fl = np.asarray(flippers, np.float64).reshape(B, 2)
        idx = np.arange(self.n_features) if index is None else np.asarray(index, np.int64)
        haar = idx[idx < self.n_haar]
        out = np.empty((B, len(idx)))
        pos_h = np.flatnonzero(idx < self.n_haar)
        if len(haar):
            c, s = self.corners[haar], self.signs[haar]
            vals = np.zeros((B, len(haar)))
            for t in range(c.shape[1]):
                vals += ii[:, c[:, t]] * s[:, t]
            out[:, pos_h] = vals
        pos_f = np.flatnonzero(idx >= self.n_haar)
        if len(pos_f):
            out[:, pos_f] = fl[:, idx[pos_f] - self.n_haar]
        return out
