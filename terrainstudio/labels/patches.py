"""Perspective-corrected hold patches of doc 004 (sec. III-A region proposal, III-C labelling).

Pure numpy / OpenCV, vectorised over patches (no Python loop over pixels or patches; the only
loops run over the <= 3 image-pyramid levels and the 9 augmentation variants, which are
array-wide operations).

Geometry (pixel convention)
---------------------------
Pixel ``(r, c)`` (row, column) covers the continuous square ``[c, c + 1) x [r, r + 1)``; its
centre is ``(c + 0.5, r + 0.5)``. Points are written ``(x, y) = (column, row)``.

* **Grid.** ``rows x cols`` vertices (14 x 19) with ``spacing`` px (32), centred on the image:
  vertex ``(a, b)`` sits on pixel ``x = ox + b * spacing``, ``y = oy + a * spacing`` with
  ``ox = (W - (cols - 1) * spacing) // 2``, ``oy = (H - (rows - 1) * spacing) // 2``.  On a
  640 x 480 image this is ``x = 32, 64, ..., 608`` and ``y = 32, 64, ..., 448``: the interior
  vertices of a 32 px lattice, 14 * 19 = 266 patches (doc 004: "266 observations per image").
* **Vertex depth** ``d_i``: mean of the *known* depths (finite, > 0) in the 50 x 50 window of
  pixels ``x - 25 .. x + 24``, ``y - 25 .. y + 24`` (clipped to the image), from an integral
  image. NaN when the window has no known depth.
* **Patch size** ``s_i = round(s_far * d_far / d_i)`` (round half up, at least 1 px) with
  ``s_far = 10`` px. ``d_far`` is *the farthest detectable distance*: we read it as the depth
  camera's maximum range (``PatchConfig.d_far = 8.0`` m, the Orbbec Astra Pro of the doc, whose
  range 0.4 - 8 m the doc gives); ``d_far=None`` instead takes the largest vertex depth of the
  image. A vertex without depth gets ``d_i = d_far`` (so ``s_i = s_far``) and ``depth_valid = False``.
* **Patch square**: pixels ``x0 .. x0 + s - 1`` with ``x0 = x - s // 2`` (same for y), i.e.
  continuous ``[x0, x0 + s)``. It is resampled to 60 x 60 with sample ``k`` at continuous
  ``x0 + (k + 0.5) * s / 60`` (bilinear; patches larger than 120 px are sampled from an
  area-averaged pyramid level so they are not aliased). Parts outside the image are unknown.
* **Central 80 %**: the continuous square ``[x0 + 0.1 s, x0 + 0.9 s]`` in x and y (80 % of the
  side, linear); a pixel belongs to it when its centre lies inside (both ends closed, so the region
  is symmetric and a mirrored patch keeps its labels).

Labels (doc 004 sec. III-C)
---------------------------
Class map values: 0 none, 1 foot (painted blue), 2 hand (green), 3 both (red). A patch is a
positive foothold when its central region holds **more than** ``min_pixels = 20`` pixels of class
1 or 3, a positive handhold likewise with classes 2 or 3. The target ``(x, y)`` of a positive hold
is the centroid of those labelled pixel centres in the central region, in patch coordinates
normalised to ``[0, 1]^2`` (``x = (c + 0.5 - x0) / s``); negative holds get ``(0.5, 0.5)``, which the
multi-task loss (eq. 1) ignores. Mirroring a patch horizontally maps ``x -> 1 - x``.

Normalisation (sec. III-A)
--------------------------
* depth: divided by the absolute depth range ``d_far - d_near`` of the sensor (7.6 m), then the
  mean of the patch's known pixels subtracted; unknown pixels are 0 (the patch mean).
* intensity: the grey value ``Y = 0.299 R + 0.587 G + 0.114 B`` mapped linearly to ``[-1, 1]``
  (``Y / 127.5 - 1``, ``intensity="fixed"``, the default) or stretched per patch from its min / max
  to ``[-1, 1]`` (``intensity="minmax"``); outside the image 0.

Augmentation (x9)
-----------------
Variant 0 is the patch itself, variant 1 its mirror image, variants 2..8 draw a random contrast
``c ~ U[0.7, 1.3]`` and brightness ``b ~ U[-0.2, 0.2]`` per patch (``I' = clip(c I + b, -1, 1)``), odd
variants mirrored. Mirroring flips both channels and maps target ``x -> 1 - x``.

Side channels: ``(cos θ, sin θ, θ / 90°)`` with θ the camera tilt in radians.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Literal

import cv2
import numpy as np

CLASS_NONE, CLASS_FOOT, CLASS_HAND, CLASS_BOTH = 0, 1, 2, 3
CLASS_NAMES = {CLASS_NONE: "none", CLASS_FOOT: "foot", CLASS_HAND: "hand", CLASS_BOTH: "both"}


@dataclass(frozen=True)
class PatchConfig:
    """Parameters of doc 004's region proposal, labelling and augmentation."""

    rows: int = 14
    cols: int = 19
    spacing: int = 32
    depth_window: int = 50
    s_far: float = 10.0
    d_far: float | None = 8.0  # m; None: the largest vertex depth of each image
    d_near: float = 0.4  # m; with d_far the sensor's absolute depth range
    patch_size: int = 60
    central_fraction: float = 0.8
    min_pixels: int = 20  # positive when the central region holds MORE than this many pixels
    intensity: Literal["fixed", "minmax"] = "fixed"
    n_variants: int = 9
    contrast_range: tuple[float, float] = (0.7, 1.3)
    brightness_range: tuple[float, float] = (-0.2, 0.2)

    def __post_init__(self) -> None:
        for name in ("rows", "cols", "spacing", "depth_window", "patch_size", "n_variants"):
            v = getattr(self, name)
            if not isinstance(v, (int, np.integer)) or v < 1:
                raise ValueError(f"PatchConfig.{name}: expected a positive integer, found {v!r}")
        if not 0.0 < self.central_fraction <= 1.0:
            raise ValueError(f"PatchConfig.central_fraction: expected in (0, 1], found {self.central_fraction}")
        if self.s_far <= 0:
            raise ValueError(f"PatchConfig.s_far: expected > 0, found {self.s_far}")
        if self.d_far is not None and not self.d_far > self.d_near:
            raise ValueError(f"PatchConfig.d_far: expected > d_near={self.d_near}, found {self.d_far}")
        if self.intensity not in ("fixed", "minmax"):
            raise ValueError(f"PatchConfig.intensity: expected 'fixed' or 'minmax', found {self.intensity!r}")

    @property
    def depth_range(self) -> float:
        """The absolute depth range used to normalise depth, metres."""
        d_far = 8.0 if self.d_far is None else self.d_far
        return float(d_far - self.d_near)


@dataclass
class Proposal:
    """The region proposal of one image: N = rows * cols patches, row-major over the grid.

    centers: (N, 2) int64 pixel (x, y) of each vertex; grid: (N, 2) int64 (row, col) in the grid;
    depth: (N,) float64 vertex depth d_i (m, NaN without depth); size: (N,) int64 s_i px;
    origin: (N, 2) int64 top-left pixel (x0, y0) of each patch; depth_valid: (N,) bool;
    d_far: the d_far used (m).
    """

    centers: np.ndarray
    grid: np.ndarray
    depth: np.ndarray
    size: np.ndarray
    origin: np.ndarray
    depth_valid: np.ndarray
    d_far: float

    def __len__(self) -> int:
        return int(self.centers.shape[0])


@dataclass
class PatchLabels:
    """Labels of the N patches of a proposal.

    foot, hand: (N,) bool; counts: (N, 2) int64 labelled pixels (foot-or-both, hand-or-both) in the
    central region; targets: (N, 4) float32 (xf, yf, xh, yh) in [0, 1] (0.5 for negatives).
    """

    foot: np.ndarray
    hand: np.ndarray
    counts: np.ndarray
    targets: np.ndarray


@dataclass
class PatchSet:
    """A dataset of normalised patches (one or more images, all variants).

    images: (M, 2, P, P) float32 (intensity, depth); side: (M, 3) float32 (cos θ, sin θ, θ/90°);
    labels: (M, 2) uint8 (foot, hand); targets: (M, 4) float32 (xf, yf, xh, yh);
    counts: (M, 2) int32; centers: (M, 2) int32 px; sizes: (M,) int32; depth: (M,) float32;
    depth_valid: (M,) bool; variant: (M,) uint8; mirrored: (M,) bool; contrast, brightness: (M,)
    float32; image_index: (M,) int32 (index into ``sources``); tilt: (M,) float32 rad.
    """

    images: np.ndarray
    side: np.ndarray
    labels: np.ndarray
    targets: np.ndarray
    counts: np.ndarray
    centers: np.ndarray
    sizes: np.ndarray
    depth: np.ndarray
    depth_valid: np.ndarray
    variant: np.ndarray
    mirrored: np.ndarray
    contrast: np.ndarray
    brightness: np.ndarray
    image_index: np.ndarray
    tilt: np.ndarray
    sources: list[str] = field(default_factory=list)

    ARRAYS = (
        "images", "side", "labels", "targets", "counts", "centers", "sizes", "depth", "depth_valid",
        "variant", "mirrored", "contrast", "brightness", "image_index", "tilt",
    )

    def __len__(self) -> int:
        return int(self.images.shape[0])

    def save_npz(self, path, compress: bool = False) -> None:
        """Write all arrays (and ``sources`` as a string array) to one ``.npz`` file."""
        arrays = {k: getattr(self, k) for k in self.ARRAYS}
        arrays["sources"] = np.asarray(self.sources, dtype=np.str_)
        (np.savez_compressed if compress else np.savez)(path, **arrays)

    @classmethod
    def load_npz(cls, path) -> PatchSet:
        with np.load(path, allow_pickle=False) as z:
            missing = [k for k in (*cls.ARRAYS, "sources") if k not in z.files]
            if missing:
                raise ValueError(f"{path}: expected holds-dataset arrays, missing {missing}")
            kw = {k: z[k] for k in cls.ARRAYS}
            return cls(**kw, sources=[str(s) for s in z["sources"]])

    @classmethod
    def concatenate(cls, sets: list[PatchSet]) -> PatchSet:
        if not sets:
            raise ValueError("PatchSet.concatenate: expected at least one set, found none")
        sources: list[str] = []
        parts = []
        for s in sets:
            part = {k: getattr(s, k) for k in cls.ARRAYS}
            part["image_index"] = s.image_index + len(sources)
            sources += list(s.sources)
            parts.append(part)
        return cls(**{k: np.concatenate([p[k] for p in parts]) for k in cls.ARRAYS}, sources=sources)


# ----------------------------------------------------------------------------- proposal
def _check_image(name: str, arr: np.ndarray, ndim: tuple[int, ...]) -> np.ndarray:
    arr = np.asarray(arr)
    if arr.ndim not in ndim:
        raise ValueError(f"{name}: expected {' or '.join(f'{n}-D' for n in ndim)} array, found shape {arr.shape}")
    return arr


def grid_vertices(height: int, width: int, cfg: PatchConfig = PatchConfig()) -> tuple[np.ndarray, np.ndarray]:
    """Pixel positions of the proposal grid, row-major.

    Returns centers: (rows*cols, 2) int64 (x, y) and grid: (rows*cols, 2) int64 (row, col).
    """
    ox = (width - (cfg.cols - 1) * cfg.spacing) // 2
    oy = (height - (cfg.rows - 1) * cfg.spacing) // 2
    if ox < 0 or oy < 0:
        raise ValueError(
            f"image: expected at least {(cfg.cols - 1) * cfg.spacing + 1} x {(cfg.rows - 1) * cfg.spacing + 1} px "
            f"for a {cfg.rows} x {cfg.cols} grid of {cfg.spacing} px, found {width} x {height}"
        )
    a, b = np.meshgrid(np.arange(cfg.rows), np.arange(cfg.cols), indexing="ij")
    grid = np.stack([a.ravel(), b.ravel()], axis=1).astype(np.int64)
    centers = np.stack([ox + grid[:, 1] * cfg.spacing, oy + grid[:, 0] * cfg.spacing], axis=1)
    return centers, grid


def _integral(img: np.ndarray) -> np.ndarray:
    """(H, W) -> (H+1, W+1) float64 summed-area table, S[r, c] = sum of img[:r, :c] (cv2.integral)."""
    img = np.ascontiguousarray(img)
    if img.dtype not in (np.uint8, np.float32, np.float64):
        img = img.astype(np.float64)
    return cv2.integral(img, sdepth=cv2.CV_64F)


def _box_sums(S: np.ndarray, x0: np.ndarray, y0: np.ndarray, x1: np.ndarray, y1: np.ndarray) -> np.ndarray:
    """Sums over pixel boxes [x0, x1) x [y0, y1) (clipped to the image) from a summed-area table."""
    H, W = S.shape[0] - 1, S.shape[1] - 1
    x0 = np.clip(x0, 0, W)
    x1 = np.clip(x1, 0, W)
    y0 = np.clip(y0, 0, H)
    y1 = np.clip(y1, 0, H)
    x1 = np.maximum(x1, x0)
    y1 = np.maximum(y1, y0)
    return S[y1, x1] - S[y0, x1] - S[y1, x0] + S[y0, x0]


def known_depth(depth: np.ndarray) -> np.ndarray:
    """(H, W) bool: depth pixels that are known (finite and > 0)."""
    return np.isfinite(depth) & (depth > 0)


def propose_regions(depth: np.ndarray, cfg: PatchConfig = PatchConfig()) -> Proposal:
    """Doc 004 sec. III-A region proposal on a depth image.

    depth: (H, W) float metres, NaN or <= 0 = unknown.
    """
    depth = _check_image("depth", depth, (2,))
    if not np.issubdtype(depth.dtype, np.floating):
        raise ValueError(f"depth: expected float metres, found dtype {depth.dtype}")
    H, W = depth.shape
    centers, grid = grid_vertices(H, W, cfg)
    known = known_depth(depth)
    S_d = _integral(np.where(known, depth, 0).astype(np.float64))
    S_n = _integral(known.view(np.uint8))
    half = cfg.depth_window // 2
    x, y = centers[:, 0], centers[:, 1]
    bx0, by0 = x - half, y - half
    bx1, by1 = bx0 + cfg.depth_window, by0 + cfg.depth_window
    tot = _box_sums(S_d, bx0, by0, bx1, by1)
    cnt = _box_sums(S_n, bx0, by0, bx1, by1)
    with np.errstate(invalid="ignore", divide="ignore"):
        d = np.where(cnt > 0, tot / np.maximum(cnt, 1), np.nan)
    valid = np.isfinite(d)
    if cfg.d_far is None:
        d_far = float(np.nanmax(d)) if valid.any() else 1.0
    else:
        d_far = float(cfg.d_far)
    d_eff = np.where(valid, d, d_far)
    size = np.maximum(1, np.floor(cfg.s_far * d_far / d_eff + 0.5)).astype(np.int64)
    origin = centers - (size // 2)[:, None]
    return Proposal(centers=centers, grid=grid, depth=d, size=size, origin=origin, depth_valid=valid, d_far=d_far)


# ----------------------------------------------------------------------------- labels
def check_class_map(name: str, class_map: np.ndarray, shape: tuple[int, int] | None = None) -> np.ndarray:
    """Validate a hold class map: (H, W) integer values in {0, 1, 2, 3}; returns it as uint8."""
    class_map = np.asarray(class_map)
    if class_map.ndim != 2:
        raise ValueError(f"{name}: expected a 2-D class map, found shape {class_map.shape}")
    if shape is not None and class_map.shape != tuple(shape):
        raise ValueError(f"{name}: expected shape {tuple(shape)}, found {class_map.shape}")
    if not np.issubdtype(class_map.dtype, np.integer) and class_map.dtype != np.bool_:
        raise ValueError(f"{name}: expected an integer class map, found dtype {class_map.dtype}")
    if class_map.size and (class_map.min() < 0 or class_map.max() > 3):
        raise ValueError(
            f"{name}: expected classes 0 none, 1 foot, 2 hand, 3 both, found values in "
            f"[{class_map.min()}, {class_map.max()}]"
        )
    return class_map.astype(np.uint8, copy=False)


def central_bounds(origin: np.ndarray, size: np.ndarray, fraction: float = 0.8) -> tuple[np.ndarray, np.ndarray]:
    """Pixel index bounds [lo, hi) of the central ``fraction`` of patches along one axis.

    origin, size: (N,) patch start pixel and side. A pixel c is inside when its centre c + 0.5 lies in
    the closed interval [origin + m, origin + s - m] with m = (1 - fraction) / 2 * s. The region is
    symmetric: pixel ``origin + k`` is inside exactly when its mirror ``origin + s - 1 - k`` is (both
    ends are closed, and the margin ``ceil(m - 0.5)`` is computed once and used on both sides, so a
    patch and its horizontal mirror get the same labels and counts).
    """
    size = np.asarray(size)
    m = (1.0 - fraction) / 2.0 * size
    k = np.maximum(np.ceil(m - 0.5 - 1e-9), 0).astype(np.int64)  # pixels left out on each side
    lo = (np.asarray(origin) + k).astype(np.int64)
    hi = (np.asarray(origin) + size - k).astype(np.int64)
    return lo, hi


def label_patches(class_map: np.ndarray, proposal: Proposal, cfg: PatchConfig = PatchConfig()) -> PatchLabels:
    """Doc 004 sec. III-C labelling rule for every patch of ``proposal``.

    class_map: (H, W) uint8 in {0 none, 1 foot, 2 hand, 3 both}.
    """
    class_map = check_class_map("class_map", class_map)
    H, W = class_map.shape
    xlo, xhi = central_bounds(proposal.origin[:, 0], proposal.size, cfg.central_fraction)
    ylo, yhi = central_bounds(proposal.origin[:, 1], proposal.size, cfg.central_fraction)
    cols = np.arange(W, dtype=np.float64)[None, :] + 0.5
    rows = np.arange(H, dtype=np.float64)[:, None] + 0.5
    lut = np.zeros((2, 256), dtype=np.uint8)
    lut[0, [CLASS_FOOT, CLASS_BOTH]] = 1
    lut[1, [CLASS_HAND, CLASS_BOTH]] = 1
    counts = np.zeros((len(proposal), 2), dtype=np.int64)
    targets = np.full((len(proposal), 4), 0.5, dtype=np.float32)
    positive = []
    s = proposal.size.astype(np.float64)
    for k in range(2):  # foot-or-both, hand-or-both
        mu8 = lut[k][class_map]
        m = mu8.astype(np.float64)
        n = _box_sums(_integral(mu8), xlo, ylo, xhi, yhi)
        sx = _box_sums(_integral(m * cols), xlo, ylo, xhi, yhi)
        sy = _box_sums(_integral(m * rows), xlo, ylo, xhi, yhi)
        counts[:, k] = np.rint(n).astype(np.int64)
        pos = counts[:, k] > cfg.min_pixels
        with np.errstate(invalid="ignore", divide="ignore"):
            tx = (sx / n - proposal.origin[:, 0]) / s
            ty = (sy / n - proposal.origin[:, 1]) / s
        targets[pos, 2 * k] = tx[pos]
        targets[pos, 2 * k + 1] = ty[pos]
        positive.append(pos)
    return PatchLabels(foot=positive[0], hand=positive[1], counts=counts, targets=targets)


# ----------------------------------------------------------------------------- extraction
def rgb_to_intensity(rgb: np.ndarray) -> np.ndarray:
    """(H, W, 3) uint8 RGB (or (H, W) grey) -> (H, W) float32 grey 0..255 (ITU-R BT.601 luma)."""
    rgb = _check_image("rgb", rgb, (2, 3))
    if rgb.ndim == 2:
        return rgb.astype(np.float32)
    if rgb.shape[2] != 3:
        raise ValueError(f"rgb: expected (H, W, 3), found shape {rgb.shape}")
    r, g, b = (rgb[..., i].astype(np.float32) for i in range(3))
    return 0.299 * r + 0.587 * g + 0.114 * b


def _sample_patches(
    channels: np.ndarray, proposal: Proposal, out: int, idx: np.ndarray | None = None
) -> np.ndarray:
    """Bilinear resampling of every patch square to out x out, anti-aliased by pyramid levels.

    channels: (H, W, C) float32. Returns (N, out, out, C) float32; outside the image 0.
    """
    H, W, C = channels.shape
    n = len(proposal)
    result = np.zeros((n, out, out, C), dtype=np.float32)
    size = proposal.size.astype(np.float64)
    # pyramid level L halves the image L times: used when the patch is >= 2^(L+1) * out px wide.
    level = np.clip(np.floor(np.log2(np.maximum(size / out, 1.0))).astype(np.int64) - 0, 0, 6)
    level = np.where(size >= 2 * out, level, 0)
    frac = (np.arange(out, dtype=np.float64) + 0.5) / out  # (out,)
    src = channels
    for L in range(int(level.max()) + 1):
        if L > 0:
            h2, w2 = max(1, src.shape[0] // 2), max(1, src.shape[1] // 2)
            src = cv2.resize(src, (w2, h2), interpolation=cv2.INTER_AREA)
            if src.ndim == 2:
                src = src[..., None]
        sel = np.nonzero(level == L)[0]
        if sel.size == 0:
            continue
        fx, fy = W / src.shape[1], H / src.shape[0]
        ux = proposal.origin[sel, 0, None] + frac[None, :] * size[sel, None]  # (n, out) continuous x
        uy = proposal.origin[sel, 1, None] + frac[None, :] * size[sel, None]
        map_x = np.broadcast_to((ux / fx - 0.5)[:, None, :], (sel.size, out, out))
        map_y = np.broadcast_to((uy / fy - 0.5)[:, :, None], (sel.size, out, out))
        mx = np.ascontiguousarray(map_x.reshape(sel.size * out, out), dtype=np.float32)
        my = np.ascontiguousarray(map_y.reshape(sel.size * out, out), dtype=np.float32)
        # remap handles at most 4 channels; the stack here has 3 (intensity, depth*known, known)
        r = cv2.remap(src, mx, my, interpolation=cv2.INTER_LINEAR, borderMode=cv2.BORDER_CONSTANT, borderValue=0)
        if r.ndim == 2:
            r = r[..., None]
        result[sel] = r.reshape(sel.size, out, out, C)
    return result


def extract_patches(
    rgb: np.ndarray, depth: np.ndarray, proposal: Proposal, cfg: PatchConfig = PatchConfig()
) -> np.ndarray:
    """Normalised patches (doc 004 sec. III-A): (N, 2, P, P) float32, channel 0 intensity in [-1, 1],
    channel 1 depth / (d_far - d_near) minus the patch mean (0 where unknown).

    rgb: (H, W, 3) uint8 or (H, W) grey 0..255; depth: (H, W) float metres (NaN / <= 0 unknown).
    """
    grey = rgb_to_intensity(rgb)
    depth = _check_image("depth", depth, (2,))
    if depth.shape != grey.shape:
        raise ValueError(f"depth: expected the image's shape {grey.shape}, found {depth.shape}")
    known = known_depth(depth)
    stack = np.empty(grey.shape + (3,), dtype=np.float32)
    stack[..., 0] = grey / 127.5 - 1.0 if cfg.intensity == "fixed" else grey
    stack[..., 1] = np.where(known, depth, 0.0)
    stack[..., 2] = known
    P = cfg.patch_size
    samp = _sample_patches(stack, proposal, P)  # (N, P, P, 3)
    n = len(proposal)
    inten, dsum, w = samp[..., 0], samp[..., 1], samp[..., 2]
    if cfg.intensity == "minmax":
        inside = _inside_mask(proposal, P, grey.shape)
        big = np.float32(1e9)
        lo = np.where(inside, inten, big).min(axis=(1, 2), keepdims=True)
        hi = np.where(inside, inten, -big).max(axis=(1, 2), keepdims=True)
        span = hi - lo
        inten = np.where(span > 1e-6, 2.0 * (inten - lo) / np.maximum(span, 1e-6) - 1.0, 0.0)
        inten = np.where(inside, inten, 0.0)
    unknown = w <= 1e-3
    out = np.empty((n, 2, P, P), dtype=np.float32)
    np.clip(inten, -1.0, 1.0, out=out[:, 0])
    d = out[:, 1]
    np.divide(dsum, np.maximum(w, 1e-3) * np.float32(cfg.depth_range), out=d)
    np.copyto(d, 0.0, where=unknown)
    n_ok = P * P - np.count_nonzero(unknown.reshape(n, -1), axis=1)
    mean = (d.reshape(n, -1).sum(axis=1) / np.maximum(n_ok, 1)).astype(np.float32)
    d -= mean[:, None, None]
    np.copyto(d, 0.0, where=unknown)
    return out


def _inside_mask(proposal: Proposal, P: int, shape: tuple[int, int]) -> np.ndarray:
    """(N, P, P) bool: samples whose continuous position lies inside the image."""
    H, W = shape
    frac = (np.arange(P) + 0.5) / P
    ux = proposal.origin[:, 0, None] + frac[None] * proposal.size[:, None]
    uy = proposal.origin[:, 1, None] + frac[None] * proposal.size[:, None]
    ix = (ux >= 0) & (ux < W)
    iy = (uy >= 0) & (uy < H)
    return iy[:, :, None] & ix[:, None, :]


def side_channels(tilt: float | np.ndarray) -> np.ndarray:
    """Doc 004 side channels: tilt θ (rad) (...,) -> (..., 3) float32 (cos θ, sin θ, θ / 90°)."""
    t = np.asarray(tilt, dtype=np.float64)
    return np.stack([np.cos(t), np.sin(t), t / (np.pi / 2)], axis=-1).astype(np.float32)


def augment(
    patches: np.ndarray, targets: np.ndarray, cfg: PatchConfig = PatchConfig(), rng: np.random.Generator | None = None
) -> dict[str, np.ndarray]:
    """x n_variants augmentation (variant-major: all patches of variant 0, then variant 1, ...).

    patches: (N, 2, P, P) float32; targets: (N, 4) float32 (xf, yf, xh, yh).
    Returns dict with images (V*N, 2, P, P), targets (V*N, 4), variant, mirrored, contrast, brightness (V*N,).
    """
    rng = np.random.default_rng(0) if rng is None else rng
    N = patches.shape[0]
    V = cfg.n_variants
    v = np.repeat(np.arange(V), N)
    mirrored = (v % 2) == 1
    contrast = np.ones(V * N, dtype=np.float32)
    brightness = np.zeros(V * N, dtype=np.float32)
    jit = v >= 2
    contrast[jit] = rng.uniform(*cfg.contrast_range, size=int(jit.sum()))
    brightness[jit] = rng.uniform(*cfg.brightness_range, size=int(jit.sum()))
    images = np.empty((V * N,) + patches.shape[1:], dtype=np.float32)
    per_v = images.reshape(V, N, *patches.shape[1:])
    flipped = np.ascontiguousarray(patches[..., ::-1])
    chunk = max(1, (256 * 1024) // max(1, patches[0, 0].nbytes))  # cache-sized blocks of patches
    for k in range(V):  # 9 variants; within each, array ops over cache-sized blocks of patches
        src = flipped if k % 2 == 1 else patches
        if k < 2:  # variants 0 and 1 are unjittered (c = 1, b = 0)
            per_v[k] = src
            continue
        per_v[k, :, 1:] = src[:, 1:]
        cv = contrast[k * N:(k + 1) * N, None, None]
        bv = brightness[k * N:(k + 1) * N, None, None]
        for i in range(0, N, chunk):
            dst = per_v[k, i:i + chunk, 0]
            np.multiply(src[i:i + chunk, 0], cv[i:i + chunk], out=dst)
            np.add(dst, bv[i:i + chunk], out=dst)
            np.clip(dst, -1.0, 1.0, out=dst)
    t = np.tile(targets, (V, 1))
    t[mirrored, 0] = 1.0 - t[mirrored, 0]
    t[mirrored, 2] = 1.0 - t[mirrored, 2]
    return {"images": images, "targets": t, "variant": v.astype(np.uint8), "mirrored": mirrored,
            "contrast": contrast, "brightness": brightness}


def build_image_patches(
    rgb: np.ndarray,
    depth: np.ndarray,
    class_map: np.ndarray,
    tilt: float,
    cfg: PatchConfig = PatchConfig(),
    rng: np.random.Generator | None = None,
    source: str = "",
) -> PatchSet:
    """The full doc 004 pipeline for one image: proposal, labels, normalised patches, x9 augmentation.

    rgb: (H, W, 3) uint8; depth: (H, W) float m; class_map: (H, W) uint8 {0..3}; tilt: rad.
    Returns a PatchSet of n_variants * rows * cols observations.
    """
    depth = _check_image("depth", depth, (2,))
    class_map = check_class_map("class_map", class_map, depth.shape)
    if not np.isfinite(tilt):
        raise ValueError(f"tilt: expected a finite camera tilt in rad, found {tilt}")
    prop = propose_regions(depth, cfg)
    lab = label_patches(class_map, prop, cfg)
    patches = extract_patches(rgb, depth, prop, cfg)
    aug = augment(patches, lab.targets, cfg, rng)
    V = cfg.n_variants
    rep = lambda a: np.tile(a, (V,) + (1,) * (a.ndim - 1))  # noqa: E731
    M = aug["images"].shape[0]
    return PatchSet(
        images=aug["images"],
        side=np.tile(side_channels(tilt), (M, 1)),
        labels=rep(np.stack([lab.foot, lab.hand], axis=1).astype(np.uint8)),
        targets=aug["targets"].astype(np.float32),
        counts=rep(lab.counts.astype(np.int32)),
        centers=rep(prop.centers.astype(np.int32)),
        sizes=rep(prop.size.astype(np.int32)),
        depth=rep(prop.depth.astype(np.float32)),
        depth_valid=rep(prop.depth_valid),
        variant=aug["variant"],
        mirrored=aug["mirrored"],
        contrast=aug["contrast"],
        brightness=aug["brightness"],
        image_index=np.zeros(M, dtype=np.int32),
        tilt=np.full(M, tilt, dtype=np.float32),
        sources=[source],
    )


def proposal_summary(depth: np.ndarray, class_map: np.ndarray, cfg: PatchConfig = PatchConfig()) -> dict:
    """JSON-ready proposal grid with each patch's labels (for the paint panel's overlay)."""
    prop = propose_regions(depth, cfg)
    lab = label_patches(check_class_map("class_map", class_map, np.asarray(depth).shape), prop, cfg)
    return {
        "rows": cfg.rows, "cols": cfg.cols, "spacing": cfg.spacing, "d_far": prop.d_far,
        "centers": prop.centers.tolist(), "origin": prop.origin.tolist(), "size": prop.size.tolist(),
        "depth": [None if not np.isfinite(d) else round(float(d), 4) for d in prop.depth],
        "foot": lab.foot.tolist(), "hand": lab.hand.tolist(), "counts": lab.counts.tolist(),
        "targets": np.round(lab.targets, 4).tolist(), "central_fraction": cfg.central_fraction,
    }
