"""Aerial coloured scan of a simulated world (doc 003: the UAV / survey view of the whole area).

A nadir scan: one vertical ray per point of a jittered grid of ``spacing`` metres over the world,
cast into the same open3d scene as the robot's sensors, so that it meets the same surface (the top
of the vegetation on grass). Each point carries the colour the robot's RGB-D camera would see
there: :func:`.sensors.surface_color` (material colour x procedural texture) x the same Lambert
shading (light ``(0.4, 0.3, 0.85)``), plus 1 % colour noise and 1 cm height noise. The point's
material (the truth) is kept as the LAS classification code.

Written as LAS 1.4 / point format 7 (x, y, z, RGB, classification; millimetre scale): ``.laz``
(compressed, lazrs) or ``.las``, readable by the clouds importer and by
:func:`read_aerial_scan` (which keeps the colour).

Example:
    >>> from terrainstudio.sessions.simulate.worlds import make_world
    >>> xyz, rgb, mat = aerial_scan(make_world("terrain_patches", 0), spacing=0.1, seed=0)
    >>> write_aerial_scan("terrain_patches_aerial.laz", xyz, rgb, mat)
"""

from __future__ import annotations

from pathlib import Path

import numpy as np

from .raycast import WorldScene
from .sensors import surface_color
from .worlds import World

__all__ = ["aerial_scan", "write_aerial_scan", "read_aerial_scan", "aerial_scan_path", "AERIAL_SUFFIX"]

AERIAL_SUFFIX = "_aerial.laz"
_LIGHT = np.array([0.4, 0.3, 0.85]) / np.linalg.norm([0.4, 0.3, 0.85])


def aerial_scan(world: World, spacing: float = 0.1, seed: int = 0, altitude: float = 60.0, scene: WorldScene | None = None):
    """Scan ``world`` from above: ``(xyz (N, 3) float64, rgb (N, 3) uint8, material (N,) uint8)``."""
    if spacing <= 0:
        raise ValueError(f"spacing: expected a positive distance in metres, found {spacing}")
    rng = np.random.default_rng([seed, 9103])
    g = world.grid
    half = np.array(g.shape) * g.resolution / 2
    lo = np.asarray(g.center) - half + spacing / 2
    hi = np.asarray(g.center) + half - spacing / 2
    xs = np.arange(lo[0], hi[0] + 1e-9, spacing)
    ys = np.arange(lo[1], hi[1] + 1e-9, spacing)
    X, Y = np.meshgrid(xs, ys, indexing="ij")
    xy = np.column_stack([X.ravel(), Y.ravel()]) + rng.uniform(-0.25, 0.25, (X.size, 2)) * spacing
    scene = scene or WorldScene(world)
    rays = np.zeros((len(xy), 6), np.float32)
    rays[:, :2] = xy
    rays[:, 2] = altitude
    rays[:, 5] = -1.0
    hit = scene.cast_rays(rays)
    t = hit["t"].astype(np.float64)
    ok = np.isfinite(t)
    p = np.column_stack([xy[ok], altitude - t[ok]])
    mat = hit["material"][ok].astype(np.int64)
    albedo = surface_color(p, mat, hit["color"][ok])
    shade = 0.35 + 0.65 * np.clip(np.abs(hit["normal"][ok] @ _LIGHT.astype(np.float32)), 0, 1)
    rgb = albedo * shade[:, None] + rng.normal(0, 0.01, albedo.shape)
    p[:, 2] += rng.normal(0, 0.01, len(p))
    return p, (np.clip(rgb, 0, 1) * 255 + 0.5).astype(np.uint8), mat.astype(np.uint8)


def write_aerial_scan(path, xyz, rgb, material=None) -> Path:
    """Write a coloured scan as LAS / LAZ (point format 7; RGB scaled to 16 bits)."""
    import laspy

    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    xyz = np.asarray(xyz, np.float64)
    header = laspy.LasHeader(point_format=7, version="1.4")
    header.scales = np.array([0.001, 0.001, 0.001])
    header.offsets = np.floor(xyz.min(0))
    las = laspy.LasData(header)
    las.x, las.y, las.z = xyz[:, 0], xyz[:, 1], xyz[:, 2]
    c16 = np.asarray(rgb, np.uint16) * 257
    las.red, las.green, las.blue = c16[:, 0], c16[:, 1], c16[:, 2]
    if material is not None:
        las.classification = np.asarray(material, np.uint8)
    las.write(str(path))
    return path


def read_aerial_scan(path):
    """A coloured LAS / LAZ scan -> ``(xyz (N, 3) float64, rgb (N, 3) float64 in 0..1, classification (N,))``.

    Raises ``ValueError`` naming the file when it has no colour.
    """
    import laspy

    path = Path(path)
    if not path.is_file():
        raise ValueError(f"{path}: expected a coloured LAS / LAZ scan, found no such file")
    las = laspy.read(str(path))
    names = set(las.point_format.dimension_names)
    if not {"red", "green", "blue"} <= names:
        raise ValueError(f"{path}: expected a coloured scan (LAS point format 2, 3, 5, 7, 8 or 10), found point format {las.point_format.id} without RGB")
    xyz = np.column_stack([np.asarray(las.x), np.asarray(las.y), np.asarray(las.z)])
    rgb16 = np.column_stack([np.asarray(las.red), np.asarray(las.green), np.asarray(las.blue)]).astype(np.float64)
    scale = 65535.0 if rgb16.max() > 255 else 255.0
    return xyz, rgb16 / scale, np.asarray(las.classification, np.int64)


def aerial_scan_path(session_path) -> Path:
    """Where a simulated run's aerial scan lies: ``<data folder>/<session folder name>_aerial.laz``."""
    p = Path(session_path)
    return p.parent / f"{p.name}{AERIAL_SUFFIX}"
