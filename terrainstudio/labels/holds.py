"""Hold class maps: the lossless painted labels of doc 004 sec. III-C.

A hold mask is an ``(H, W)`` uint8 class map: 0 none, 1 foot (painted blue), 2 hand (green),
3 both (red). This module holds the pure functions on such maps: the stroke rasteriser shared with
the browser (``web/paint.js`` implements exactly the same rule), bit packing of stroke pixels,
IoU against the simulator's true holds, and PNG reading / writing (grey class maps or the
doc's colour coding).

Stroke rule: a brush stroke of radius ``r`` through the points ``p_0 .. p_K`` (continuous image
coordinates, pixel ``(row, col)`` covering ``[col, col+1) x [row, row+1)``) covers every pixel whose
centre ``(col + 0.5, row + 0.5)`` lies within distance ``r`` (``d^2 <= r^2``) of the polyline.
"""

from __future__ import annotations

import io
from pathlib import Path

import numpy as np

from .patches import CLASS_BOTH, CLASS_FOOT, CLASS_HAND, CLASS_NAMES, CLASS_NONE, check_class_map

__all__ = [
    "CLASS_NONE", "CLASS_FOOT", "CLASS_HAND", "CLASS_BOTH", "CLASS_NAMES", "CLASS_COLORS",
    "rasterise_stroke", "stroke_work", "pack_bits", "unpack_bits", "apply_stroke", "iou_per_class",
    "class_map_to_rgb", "rgb_to_class_map", "write_class_png", "read_class_png", "check_class_map",
]

#: display / colour-PNG colours (doc 004 Fig. 5): foot blue, hand green, both red.
CLASS_COLORS = {CLASS_NONE: (0, 0, 0), CLASS_FOOT: (0, 0, 255), CLASS_HAND: (0, 255, 0), CLASS_BOTH: (255, 0, 0)}


def rasterise_stroke(points, radius: float, shape: tuple[int, int]) -> tuple[tuple[int, int, int, int], np.ndarray]:
    """Pixels covered by a round brush of ``radius`` px swept along ``points``.

    points: (K, 2) float (x, y) continuous image coordinates, K >= 1; shape: (H, W) of the image.
    Returns ``bbox = (x0, y0, w, h)`` (clipped to the image) and ``bits: (h, w) bool``.
    """
    pts = np.asarray(points, dtype=np.float64).reshape(-1, 2)
    if pts.shape[0] < 1 or not np.isfinite(pts).all():
        raise ValueError(f"points: expected (K >= 1, 2) finite coordinates, found shape {pts.shape}")
    r = float(radius)
    if not (r > 0 and np.isfinite(r)):
        raise ValueError(f"radius: expected > 0 px, found {radius}")
    H, W = shape
    x0 = int(max(0, np.floor(pts[:, 0].min() - r - 1)))
    y0 = int(max(0, np.floor(pts[:, 1].min() - r - 1)))
    x1 = int(min(W, np.ceil(pts[:, 0].max() + r + 1)))
    y1 = int(min(H, np.ceil(pts[:, 1].max() + r + 1)))
    if x1 <= x0 or y1 <= y0:
        return (0, 0, 0, 0), np.zeros((0, 0), dtype=bool)
    bits = np.zeros((y1 - y0, x1 - x0), dtype=bool)
    a = pts[:-1] if len(pts) > 1 else pts
    b = pts[1:] if len(pts) > 1 else pts
    r2 = r * r
    for (ax, ay), (bx, by), (sx0, sy0, sx1, sy1) in zip(a, b, _segment_boxes(a, b, r, shape)):
        # loop over segments, the pixels of each segment's own box vectorised
        if sx1 <= sx0 or sy1 <= sy0:
            continue
        px = (np.arange(sx0, sx1, dtype=np.float64) + 0.5)[None, :]
        py = (np.arange(sy0, sy1, dtype=np.float64) + 0.5)[:, None]
        dx, dy = bx - ax, by - ay
        ll = dx * dx + dy * dy
        if ll > 0:
            t = ((px - ax) * dx + (py - ay) * dy) / ll
            t = np.clip(t, 0.0, 1.0)
        else:
            t = np.zeros(np.broadcast_shapes(px.shape, py.shape))
        qx = ax + t * dx
        qy = ay + t * dy
        ex = px - qx
        ey = py - qy
        bits[sy0 - y0:sy1 - y0, sx0 - x0:sx1 - x0] |= (ex * ex + ey * ey) <= r2
    return (x0, y0, x1 - x0, y1 - y0), bits


def _segment_boxes(a: np.ndarray, b: np.ndarray, r: float, shape: tuple[int, int]) -> np.ndarray:
    """``(K, 4)`` int pixel boxes ``x0, y0, x1, y1`` (clipped to the image) of the segments ``a -> b``
    grown by the radius."""
    H, W = shape
    lo = np.floor(np.minimum(a, b) - r - 1)
    hi = np.ceil(np.maximum(a, b) + r + 1)
    x0 = np.clip(lo[:, 0], 0, W)
    y0 = np.clip(lo[:, 1], 0, H)
    x1 = np.clip(hi[:, 0], 0, W)
    y1 = np.clip(hi[:, 1], 0, H)
    return np.stack([x0, y0, x1, y1], axis=1).astype(np.int64)


def stroke_work(points, radius: float, shape: tuple[int, int]) -> int:
    """Pixel tests :func:`rasterise_stroke` makes for this stroke: the sum of the segments' boxes
    (grown by the radius, clipped to the image). Bounded by the hold store per request."""
    pts = np.asarray(points, dtype=np.float64).reshape(-1, 2)
    if pts.shape[0] < 1 or not np.isfinite(pts).all() or not (float(radius) > 0 and np.isfinite(float(radius))):
        return 0
    a = pts[:-1] if len(pts) > 1 else pts
    b = pts[1:] if len(pts) > 1 else pts
    bx = _segment_boxes(a, b, float(radius), shape)
    return int((np.maximum(bx[:, 2] - bx[:, 0], 0) * np.maximum(bx[:, 3] - bx[:, 1], 0)).sum())


def pack_bits(bits: np.ndarray) -> bytes:
    """(h, w) bool -> bytes, row-major, most significant bit first (``np.packbits``)."""
    return np.packbits(np.asarray(bits, dtype=bool).ravel()).tobytes()


def unpack_bits(data: bytes, w: int, h: int) -> np.ndarray:
    """Inverse of :func:`pack_bits`: bytes -> (h, w) bool. Raises ValueError on a wrong length."""
    n = w * h
    expected = (n + 7) // 8
    if len(data) != expected:
        raise ValueError(f"pixels: expected {expected} bytes for a {w} x {h} bbox, found {len(data)}")
    return np.unpackbits(np.frombuffer(data, dtype=np.uint8), count=n).astype(bool).reshape(h, w)


def apply_stroke(mask: np.ndarray, bbox: tuple[int, int, int, int], bits: np.ndarray, value: int) -> None:
    """In place: ``mask[bbox][bits] = value`` (``value`` 0 erases)."""
    x0, y0, w, h = bbox
    if w and h:
        mask[y0:y0 + h, x0:x0 + w][bits] = value


def iou_per_class(painted: np.ndarray, truth: np.ndarray) -> dict[str, float | None]:
    """IoU of two class maps per class and for the usable-by unions.

    painted, truth: (H, W) class maps. Keys ``foot``, ``hand``, ``both`` (exact class), ``foot_usable``
    (classes 1 or 3), ``hand_usable`` (2 or 3), ``any`` (non-zero); None where both are empty.
    """
    painted = check_class_map("painted", painted)
    truth = check_class_map("truth", truth, painted.shape)
    groups = {
        "foot": (CLASS_FOOT,), "hand": (CLASS_HAND,), "both": (CLASS_BOTH,),
        "foot_usable": (CLASS_FOOT, CLASS_BOTH), "hand_usable": (CLASS_HAND, CLASS_BOTH),
        "any": (CLASS_FOOT, CLASS_HAND, CLASS_BOTH),
    }
    out: dict[str, float | None] = {}
    for name, cls in groups.items():
        lut = np.zeros(256, dtype=bool)
        lut[list(cls)] = True
        p, t = lut[painted], lut[truth]
        union = int(np.count_nonzero(p | t))
        out[name] = None if union == 0 else int(np.count_nonzero(p & t)) / union
    return out


def class_map_to_rgb(mask: np.ndarray) -> np.ndarray:
    """(H, W) class map -> (H, W, 3) uint8 in the doc's colours (foot blue, hand green, both red)."""
    mask = check_class_map("mask", mask)
    lut = np.array([CLASS_COLORS[k] for k in range(4)], dtype=np.uint8)
    return lut[mask]


def rgb_to_class_map(rgb: np.ndarray, name: str = "image") -> np.ndarray:
    """(H, W, 3) uint8 colour-coded mask -> class map. Only black, blue, green and red are accepted."""
    rgb = np.asarray(rgb)
    if rgb.ndim != 3 or rgb.shape[2] < 3:
        raise ValueError(f"{name}: expected an (H, W, 3) colour mask, found shape {rgb.shape}")
    code = (rgb[..., 0].astype(np.uint32) << 16) | (rgb[..., 1].astype(np.uint32) << 8) | rgb[..., 2].astype(np.uint32)
    out = np.full(code.shape, 255, dtype=np.uint8)
    for k, (r, g, b) in CLASS_COLORS.items():
        out[code == ((r << 16) | (g << 8) | b)] = k
    bad = out == 255
    if bad.any():
        rr, cc = np.argwhere(bad)[0]
        raise ValueError(
            f"{name}: expected only black, blue (foot), green (hand) or red (both) pixels, found "
            f"{int(bad.sum())} other pixels, e.g. {tuple(int(v) for v in rgb[rr, cc, :3])} at row {rr}, col {cc}"
        )
    return out


def write_class_png(path_or_file, mask: np.ndarray, color: bool = False) -> None:
    """Write a class map as an 8-bit grey PNG (values 0..3, lossless) or as a colour PNG."""
    from PIL import Image

    mask = check_class_map("mask", mask)
    img = Image.fromarray(class_map_to_rgb(mask), mode="RGB") if color else Image.fromarray(mask, mode="L")
    img.save(path_or_file, format="PNG")


def class_png_bytes(mask: np.ndarray, color: bool = False) -> bytes:
    buf = io.BytesIO()
    write_class_png(buf, mask, color=color)
    return buf.getvalue()


def read_class_png(path_or_bytes, shape: tuple[int, int] | None = None, name: str | None = None) -> np.ndarray:
    """Read a PNG hold mask: grey / palette values 0..3, or the colour coding (black / blue / green / red).

    Returns the (H, W) uint8 class map; ValueError naming the file when it is neither.
    """
    from PIL import Image

    if isinstance(path_or_bytes, (bytes, bytearray)):
        src, label = io.BytesIO(path_or_bytes), name or "mask PNG"
    else:
        src, label = path_or_bytes, name or str(path_or_bytes)
        if isinstance(path_or_bytes, (str, Path)) and not Path(path_or_bytes).is_file():
            raise ValueError(f"{label}: expected a PNG file, found no such file")
    try:
        img = Image.open(src)
    except Exception as exc:
        raise ValueError(f"{label}: expected a PNG image, found an unreadable file ({exc})") from None
    if shape is not None and tuple(img.size) != (shape[1], shape[0]):  # before decoding the pixels
        raise ValueError(f"{label}: expected a {shape[1]} x {shape[0]} mask (the image's size), found {img.size[0]} x {img.size[1]}")
    try:
        img.load()
    except Exception as exc:
        raise ValueError(f"{label}: expected a PNG image, found an unreadable file ({exc})") from None
    if img.mode == "P":  # palette: through its colours when they are the colour coding, else indices
        try:
            mask = rgb_to_class_map(np.asarray(img.convert("RGB")), label)
        except ValueError:
            mask = _grey_classes(np.asarray(img), label)
    elif img.mode in ("L", "I", "I;16", "1"):
        mask = _grey_classes(np.asarray(img), label)
    elif img.mode in ("RGB", "RGBA"):
        mask = rgb_to_class_map(np.asarray(img.convert("RGB")), label)
    else:
        raise ValueError(f"{label}: expected a grey or RGB PNG, found mode {img.mode}")
    if shape is not None and mask.shape != tuple(shape):
        raise ValueError(f"{label}: expected a {shape[1]} x {shape[0]} mask (the image's size), found {mask.shape[1]} x {mask.shape[0]}")
    return mask


def _grey_classes(arr: np.ndarray, label: str) -> np.ndarray:
    arr = arr.astype(np.int64)
    if arr.size and (arr.min() < 0 or arr.max() > 3):
        raise ValueError(
            f"{label}: expected grey class values 0 none, 1 foot, 2 hand, 3 both, found values in "
            f"[{arr.min()}, {arr.max()}]"
        )
    return arr.astype(np.uint8)
