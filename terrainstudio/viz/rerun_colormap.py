"""Heightmap -> picture helpers for the rerun recordings (pure numpy + OpenCV, vectorised).

Orientation: a layer is ``layer[i, j]`` with axis 0 along x and axis 1 along y
(docs/CONVENTIONS.md). A map picture is the layer seen **from above with +x (forward) up and
+y (left) to the left**, i.e. ``picture = layer[::-1, ::-1]``: picture row ``r`` is cell
``i = H - 1 - r``, column ``c`` is cell ``j = W - 1 - c``.

Example:
    >>> import numpy as np
    >>> h = np.zeros((2, 3), np.float32); h[1, 0] = 1.0    # cell (i=1, j=0): +x, -y
    >>> map_picture_view(h)[0, 2]                             # top row, right column
    np.float32(1.0)
"""

from __future__ import annotations

import numpy as np

__all__ = [
    "map_picture_view",
    "colormap_lut",
    "colorize",
    "encode_jpeg",
    "encode_png",
    "robust_range",
    "hex_to_rgb",
    "default_class_color",
]

NAN_COLOR_RGB = (0, 0, 0)


def map_picture_view(layer: np.ndarray) -> np.ndarray:
    """``(..., H, W)`` layer -> the same values seen from above, +x up, +y left (a view, no copy)."""
    return np.asarray(layer)[..., ::-1, ::-1]


def colormap_lut(name: str = "turbo") -> np.ndarray:
    """A ``(256, 3)`` uint8 **RGB** lookup table.

    Args:
        name: ``"turbo"`` (heights; OpenCV's Turbo) or ``"diverging"`` (signed errors:
            blue - white - red, linear in each half).
    """
    if name == "turbo":
        import cv2

        ramp = np.arange(256, dtype=np.uint8).reshape(256, 1)
        bgr = cv2.applyColorMap(ramp, cv2.COLORMAP_TURBO).reshape(256, 3)
        return np.ascontiguousarray(bgr[:, ::-1])
    if name == "diverging":
        t = np.linspace(-1.0, 1.0, 256)
        blue = np.array([33, 102, 172], float)
        red = np.array([178, 24, 43], float)
        white = np.array([247, 247, 247], float)
        w = np.abs(t)[:, None]
        lut = np.where(t[:, None] < 0, white * (1 - w) + blue * w, white * (1 - w) + red * w)
        return np.round(lut).astype(np.uint8)
    raise ValueError(f"name: expected 'turbo' or 'diverging', found {name!r}")


def colorize(values: np.ndarray, vmin: float, vmax: float, lut: np.ndarray, nan_rgb=NAN_COLOR_RGB) -> np.ndarray:
    """Map values to colours through a LUT.

    Args:
        values: ``(..., H, W)`` float array, NaN = unknown.
        vmin, vmax: the values mapped to the first and last LUT entries (clipped outside).
        lut: ``(256, 3)`` uint8.
        nan_rgb: colour of unknown cells.

    Returns:
        ``(..., H, W, 3)`` uint8.
    """
    if not (np.isfinite(vmin) and np.isfinite(vmax) and vmax > vmin):
        raise ValueError(f"vmin, vmax: expected finite numbers with vmax > vmin, found {vmin}, {vmax}")
    import cv2

    vals = np.asarray(values, np.float32)
    shape = vals.shape
    scale = 255.0 / (vmax - vmin)
    # a contiguous copy with NaN -> vmin and everything below vmin raised to it (fmax); then one
    # saturating C pass v * scale - vmin * scale -> uint8 (0..255, rounded to nearest)
    v = np.array(vals, np.float32, order="C", copy=True)  # fast even from a reversed view
    nan = np.isnan(v)
    np.fmax(v, np.float32(vmin), out=v)
    v = v.reshape(-1, shape[-1] if vals.ndim >= 2 else 1)
    idx = cv2.convertScaleAbs(v, alpha=scale, beta=-vmin * scale)
    rgb = cv2.applyColorMap(idx, np.ascontiguousarray(lut, np.uint8).reshape(256, 1, 3))
    nan = nan.reshape(idx.shape)
    if nan.any():
        if tuple(nan_rgb) == (0, 0, 0):
            rgb = cv2.bitwise_and(rgb, rgb, mask=np.logical_not(nan).view(np.uint8))
        else:
            rgb = np.where(nan[..., None], np.asarray(nan_rgb, np.uint8), rgb)
    return rgb.reshape(*shape, 3)


def encode_jpeg(rgb: np.ndarray, quality: int = 85) -> bytes:
    """``(h, w, 3)`` uint8 RGB -> JPEG bytes."""
    import cv2

    ok, buf = cv2.imencode(".jpg", cv2.cvtColor(np.ascontiguousarray(rgb), cv2.COLOR_RGB2BGR), [cv2.IMWRITE_JPEG_QUALITY, int(quality)])
    if not ok:
        raise ValueError(f"rgb: JPEG encoding failed for an array of shape {rgb.shape} and dtype {rgb.dtype}")
    return buf.tobytes()


def encode_png(img: np.ndarray, compression: int = 1) -> bytes:
    """``(h, w)`` uint8/uint16 or ``(h, w, 3)`` uint8 RGB -> PNG bytes."""
    import cv2

    arr = np.ascontiguousarray(img[..., ::-1]) if img.ndim == 3 else np.ascontiguousarray(img)
    ok, buf = cv2.imencode(".png", arr, [cv2.IMWRITE_PNG_COMPRESSION, int(compression)])
    if not ok:
        raise ValueError(f"img: PNG encoding failed for an array of shape {img.shape} and dtype {img.dtype}")
    return buf.tobytes()


def robust_range(samples: np.ndarray, lo: float = 2.0, hi: float = 98.0, min_span: float = 0.1) -> tuple[float, float]:
    """Percentile range of the finite values of ``samples`` (any shape), at least ``min_span`` wide.

    Returns ``(-1, 1)`` when nothing is finite.
    """
    v = np.asarray(samples, np.float32)
    v = v[np.isfinite(v)]
    if v.size == 0:
        return -1.0, 1.0
    a, b = np.percentile(v, [lo, hi])
    a, b = float(a), float(b)
    if b - a < min_span:
        mid = 0.5 * (a + b)
        a, b = mid - 0.5 * min_span, mid + 0.5 * min_span
    return a, b


def hex_to_rgb(color: str) -> tuple[int, int, int]:
    """``'#rrggbb'`` (or ``'rrggbb'``) -> ``(r, g, b)`` ints."""
    s = str(color).strip().lstrip("#")
    if len(s) != 6:
        raise ValueError(f"color: expected '#rrggbb', found {color!r}")
    try:
        return int(s[0:2], 16), int(s[2:4], 16), int(s[4:6], 16)
    except ValueError as exc:
        raise ValueError(f"color: expected '#rrggbb', found {color!r}") from exc


_PALETTE = [
    (31, 119, 180), (255, 127, 14), (44, 160, 44), (214, 39, 40), (148, 103, 189),
    (140, 86, 75), (227, 119, 194), (127, 127, 127), (188, 189, 34), (23, 190, 207),
]


def default_class_color(class_id: int) -> tuple[int, int, int]:
    """A stable colour for a class id without one (tab10 palette, cycled)."""
    return _PALETTE[(int(class_id) - 1) % len(_PALETTE)]
