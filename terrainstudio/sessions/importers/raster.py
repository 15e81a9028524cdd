"""Import one elevation raster (GeoTIFF / TIFF, or an 8/16-bit image with a height range) as a
one-frame session whose keyframe map can be viewed and labelled.

Orientation: the raster is read as a map seen from above, image up = +y, image right = +x, so
``layer[i, j] = image[H_img - 1 - j, i]`` (docs/CONVENTIONS.md: axis 0 along x). The map is
centred on base_link at the single frame (pose 0), heights are absolute (in the raster's units
converted to metres).

Image heights: ``h = min_height + value / max_value * height_range`` (``max_value`` 255 or 65535);
the range may come from a file name ending ``_<range>cm`` (as the elevation_mapping exports);
pixels equal to ``unknown_value`` (default 0 for images) or with alpha 0 become NaN.
"""

from __future__ import annotations

import inspect
import re
from pathlib import Path

import numpy as np

from terrainstudio.core import Heightmap

from .errors import ImporterError

__all__ = ["read_raster", "import_dem"]

_RANGE_RE = re.compile(r"_(\d+(?:\.\d+)?)cm$")


def _geotiff_meta(path: Path) -> tuple[float | None, float | None]:
    """(pixel size, nodata) from GeoTIFF tags when present."""
    import tifffile

    with tifffile.TiffFile(str(path)) as tf:
        tags = tf.pages[0].tags
        scale = tags.get(33550)  # ModelPixelScaleTag
        nodata = tags.get(42113)  # GDAL_NODATA
        res = None
        if scale is not None:
            sx, sy = float(scale.value[0]), float(scale.value[1])
            if abs(sx - sy) > 1e-9 * max(sx, sy):
                raise ImporterError(f"{path}: ModelPixelScale: expected square pixels, found {sx} x {sy}")
            res = sx
        nd = None
        if nodata is not None:
            try:
                nd = float(str(nodata.value).strip().strip("\x00"))
            except ValueError:
                nd = None
    return res, nd


def read_raster(
    path,
    resolution: float | None = None,
    height_range: float | None = None,
    min_height: float = 0.0,
    unknown_value: float | None = None,
    z_scale: float = 1.0,
) -> Heightmap:
    """Raster file -> map-frame :class:`Heightmap` centred at (0, 0), NaN for unknown.

    Args:
        path: ``.tif`` / ``.tiff`` (float heights in metres x ``z_scale``), or ``.png`` / ``.jpg`` /
            ``.pgm`` (8 or 16 bit, scaled by ``height_range``).
        resolution: cell size in m (GeoTIFF: from ModelPixelScale when None).
        height_range: metres spanned by the full pixel range (images; from an ``_<N>cm`` file name
            when None).
        min_height: height of pixel value 0 (images).
        unknown_value: pixel value meaning unknown (images default 0, TIFF default its nodata tag).
        z_scale: multiply heights by this (e.g. 0.3048 for feet).
    """
    p = Path(path)
    if not p.is_file():
        raise ImporterError(f"{p}: expected an elevation raster file, found no such file")
    suf = p.suffix.lower()
    if suf in (".tif", ".tiff"):
        import tifffile

        try:
            img = np.asarray(tifffile.imread(str(p)), np.float64)
        except Exception as exc:
            raise ImporterError(f"{p}: expected a readable TIFF, found an error: {exc}") from None
        if img.ndim == 3 and img.shape[-1] == 1:
            img = img[..., 0]
        if img.ndim != 2:
            raise ImporterError(f"{p}: expected a single-band elevation raster, found shape {img.shape}")
        res_tag, nodata = _geotiff_meta(p)
        if resolution is None:
            resolution = res_tag
        if unknown_value is None:
            unknown_value = nodata
        unknown = ~np.isfinite(img)
        if unknown_value is not None:
            unknown |= img == unknown_value
        heights = img * z_scale
    elif suf in (".png", ".jpg", ".jpeg", ".pgm", ".bmp"):
        import cv2

        img = cv2.imread(str(p), cv2.IMREAD_UNCHANGED)
        if img is None:
            raise ImporterError(f"{p}: expected a readable image, found data OpenCV cannot decode")
        alpha = None
        if img.ndim == 3:
            if img.shape[2] == 4:
                alpha = img[..., 3]
            colour = img[..., :3]
            if not (np.array_equal(colour[..., 0], colour[..., 1]) and np.array_equal(colour[..., 1], colour[..., 2])):
                raise ImporterError(f"{p}: expected a grayscale elevation image, found differing colour channels")
            img = colour[..., 0]
        maxval = 65535.0 if img.dtype == np.uint16 else 255.0
        if img.dtype not in (np.uint8, np.uint16):
            raise ImporterError(f"{p}: expected an 8- or 16-bit image, found dtype {img.dtype}")
        if height_range is None:
            m = _RANGE_RE.search(p.stem)
            if m is None:
                raise ImporterError(f"{p}: height range: expected --height-range or a file name ending _<range>cm, found neither")
            height_range = float(m.group(1)) / 100.0
        if unknown_value is None:
            unknown_value = 0
        unknown = img == unknown_value
        if alpha is not None:
            unknown |= alpha == 0
        heights = min_height + img.astype(np.float64) / maxval * float(height_range)
    else:
        raise ImporterError(f"{p}: expected a raster with suffix .tif/.tiff/.png/.jpg/.pgm, found {p.suffix!r}")
    if resolution is None:
        raise ImporterError(f"{p}: resolution: expected --resolution (cell size in m), found none in the file")
    if not (resolution > 0):
        raise ImporterError(f"{p}: resolution: expected a positive cell size in m, found {resolution}")
    heights = np.where(unknown, np.nan, heights)
    layer = heights[::-1, :].T  # image up = +y, right = +x  ->  axis 0 along x
    return Heightmap({"elevation": np.ascontiguousarray(layer, np.float32)}, float(resolution), (0.0, 0.0), "map", {"source": str(p)})


def import_dem(path, out_dir, name: str | None = None, robot: str = "tracked_flippers", overwrite: bool = False,
               progress=None, **raster) -> Path:
    """Import one raster as a one-frame session.

    Args:
        path, raster: the file and the keyword options of :func:`read_raster` (``resolution``,
            ``height_range``, ``min_height``, ``unknown_value``, ``z_scale``).
        out_dir, name, robot, overwrite: where the session goes (name default: the file's stem).
        progress: ``callable(stage, done, total)`` like the other importers.

    Returns:
        the session folder; its keyframe 0 holds the raster as both sparse input and ground truth.
    """
    from terrainstudio.sessions import SessionWriter

    if progress is not None:
        progress("raster", 0, 2)
    hm = read_raster(path, **raster)
    opts = {k: raster.get(k, v.default) for k, v in inspect.signature(read_raster).parameters.items() if k != "path"}
    if progress is not None:
        progress("raster", 1, 2)
    if not np.isfinite(hm.elevation).any():
        raise ImporterError(f"{path}: expected some known cells, found every cell unknown")
    p = Path(path)
    local = Heightmap({"elevation": hm.elevation}, hm.resolution, (0.0, 0.0), "base_link")
    with SessionWriter(out_dir, name or p.stem, robot=robot, description=f"elevation raster {p.name}", overwrite=overwrite) as w:
        w.set_frames(np.array([0], np.int64), np.zeros((1, 6)))
        w.add_keyframe(0, local, local)
        w.manifest["source"] = {
            "importer": "dem",
            "path": str(p),
            "resolution": hm.resolution,
            "height_range": opts["height_range"],
            "min_height": opts["min_height"],
            "unknown_value": opts["unknown_value"],
            "orientation": "image up = +y, image right = +x",
            "known_fraction": hm.known_fraction(),
        }
    if progress is not None:
        progress("raster", 2, 2)
    return w.path
