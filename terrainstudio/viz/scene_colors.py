"""Colour maps for the 3D scene and the camera depth view (pure numpy + an OpenCV lookup table).

Example:
    >>> import numpy as np
    >>> apply_colormap(np.array([0.0, 1.0, np.nan]), 0.0, 1.0).shape
    (3, 3)
"""

from __future__ import annotations

from functools import lru_cache

import numpy as np

__all__ = ["colormap_lut", "apply_colormap", "error_colors", "NAN_RGB"]

NAN_RGB = (40, 40, 40)
_CV2 = {"turbo": "COLORMAP_TURBO", "viridis": "COLORMAP_VIRIDIS", "jet": "COLORMAP_JET", "coolwarm": None}


@lru_cache(maxsize=8)
def colormap_lut(name: str = "turbo") -> np.ndarray:
    """``(256, 3)`` uint8 RGB lookup table of colour map ``name`` ("turbo", "viridis", "jet", "coolwarm")."""
    if name not in _CV2:
        raise ValueError(f"colormap: expected one of {sorted(_CV2)}, found {name!r}")
    if name == "coolwarm":  # diverging blue - white - red, for signed errors
        t = np.linspace(-1.0, 1.0, 256)[:, None]
        blue, white, red = np.array([59, 76, 192]), np.array([221, 221, 221]), np.array([180, 4, 38])
        lut = np.where(t < 0, white + (blue - white) * (-t), white + (red - white) * t)
        return np.clip(lut, 0, 255).astype(np.uint8)
    import cv2

    ramp = np.arange(256, dtype=np.uint8)[:, None]
    bgr = cv2.applyColorMap(ramp, getattr(cv2, _CV2[name]))[:, 0, :]
    return np.ascontiguousarray(bgr[:, ::-1])


def apply_colormap(values, vmin: float, vmax: float, name: str = "turbo", nan_rgb=NAN_RGB) -> np.ndarray:
    """Colour ``values: (*S,)`` linearly between ``vmin`` and ``vmax``; NaN -> ``nan_rgb``.

    Returns:
        ``(*S, 3)`` uint8 RGB.
    """
    v = np.asarray(values, np.float32)
    span = float(vmax) - float(vmin)
    if not np.isfinite(span) or span <= 0:
        span = 1.0
    t = np.clip((v - float(vmin)) / span, 0.0, 1.0)
    idx = np.nan_to_num(t * 255.0, nan=0.0).astype(np.int32)
    out = colormap_lut(name)[idx]
    out[~np.isfinite(v)] = nan_rgb
    return out


def error_colors(error, limit: float = 0.3) -> np.ndarray:
    """Signed error ``(*S,)`` (m) coloured blue (too low) - white - red (too high), saturating at ``limit``."""
    return apply_colormap(error, -limit, limit, "coolwarm")
