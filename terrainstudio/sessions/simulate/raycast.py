"""Ray casting against a world with open3d: the ground heightfield mesh plus extra meshes.

The ground mesh has one vertex per cell centre of the world grid at the *visible* surface height
(layer ``surface``: support + vegetation, or the water level) and two triangles per quad of
neighbouring cell centres; each triangle carries the material and hold class of its first corner's
cell. open3d wants float32 vertices and uint32 triangles; rays are ``(N, 6)`` float32
``[ox, oy, oz, dx, dy, dz]`` and ``t_hit`` is measured in units of the direction's length (so a
unit direction gives the range, a direction with z-component 1 in the camera frame gives z-depth).
"""

from __future__ import annotations

import numpy as np

from .worlds import World

__all__ = ["WorldScene", "heightfield_mesh"]


def heightfield_mesh(X: np.ndarray, Y: np.ndarray, Z: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Triangle mesh through grid points.

    Args:
        X, Y, Z: ``(H, W)`` vertex coordinates.

    Returns:
        ``vertices (H*W, 3) float32``, ``triangles (2 (H-1)(W-1), 3) uint32`` with upward normals
        (for x along axis 0 and y along axis 1), ordered: all "lower" triangles of quads first, then
        all "upper" ones, each in quad order ``q = i * (W - 1) + j``.
    """
    H, W = Z.shape
    v = np.stack([X, Y, Z], -1).reshape(-1, 3).astype(np.float32)
    idx = np.arange(H * W, dtype=np.int64).reshape(H, W)
    a, b, c, d = idx[:-1, :-1], idx[1:, :-1], idx[1:, 1:], idx[:-1, 1:]
    t1 = np.stack([a, b, c], -1).reshape(-1, 3)
    t2 = np.stack([a, c, d], -1).reshape(-1, 3)
    return v, np.concatenate([t1, t2]).astype(np.uint32)


class WorldScene:
    """An open3d :class:`RaycastingScene` of a world, with per-triangle materials and hold classes.

    Example:
        >>> from terrainstudio.sessions.simulate.worlds import make_world
        >>> scene = WorldScene(make_world("climbing_wall"))
        >>> hit = scene.cast(np.array([[0.0, 0.0, 1.0]]), np.array([[0.0, 0.0, -1.0]]))
        >>> bool(abs(hit["t"][0] - 1.0) < 0.02)
        True
    """

    def __init__(self, world: World, n_threads: int = 0) -> None:
        import open3d as o3d

        self.n_threads = int(n_threads)
        self.scene = o3d.t.geometry.RaycastingScene()
        g = world.grid
        X, Y = g.cell_centers()
        v, t = heightfield_mesh(X, Y, g.layers["surface"])
        H, W = g.shape
        mat = g.layers["material"][:-1, :-1].reshape(-1)
        hold = g.layers["hold"][:-1, :-1].reshape(-1)
        materials = [np.concatenate([mat, mat]).astype(np.int16)]
        holds = [np.concatenate([hold, hold]).astype(np.uint8)]
        colors = [np.full((len(materials[0]), 3), np.nan, np.float32)]
        ids = [self.scene.add_triangles(o3d.core.Tensor(v), o3d.core.Tensor(t))]
        for part in world.extra:
            ids.append(self.scene.add_triangles(o3d.core.Tensor(part.vertices.astype(np.float32)), o3d.core.Tensor(part.triangles.astype(np.uint32))))
            materials.append(part.material.astype(np.int16))
            holds.append(part.hold.astype(np.uint8))
            colors.append(np.full((len(part.material), 3), np.nan, np.float32) if part.color is None else part.color.astype(np.float32))
        if ids != list(range(len(ids))):  # open3d numbers geometries 0, 1, 2... in order of addition
            raise RuntimeError(f"open3d geometry ids: expected {list(range(len(ids)))}, found {ids}")
        offs = np.cumsum([0] + [len(m) for m in materials])
        self._offsets = offs[:-1]
        self._material = np.concatenate(materials)
        self._hold = np.concatenate(holds)
        self._color = np.concatenate(colors)

    def cast(self, origins: np.ndarray, directions: np.ndarray) -> dict[str, np.ndarray]:
        """Cast rays.

        Args:
            origins: ``(N, 3)`` world coordinates.
            directions: ``(N, 3)`` (any length; ``t`` is in units of it).

        Returns:
            dict with ``t (N,)`` float64 (``inf`` where nothing is hit), ``material (N,)`` int16
            (0 where nothing is hit), ``hold (N,)`` uint8, ``normal (N, 3)`` float32, ``color (N, 3)``
            float32 per-triangle colour override (NaN = use the material's).
        """
        o, d = np.asarray(origins, np.float32), np.asarray(directions, np.float32)
        if o.ndim != 2 or o.shape[1] != 3 or d.shape != o.shape:
            raise ValueError(f"origins/directions: expected (N, 3) each, found {np.shape(origins)} and {np.shape(directions)}")
        out = self.cast_rays(np.concatenate([o, d], -1))
        out["t"] = out["t"].astype(np.float64)
        return out

    def cast_rays(self, rays: np.ndarray) -> dict[str, np.ndarray]:
        """Cast ``rays: (N, 6)`` float32 ``[ox, oy, oz, dx, dy, dz]`` in one open3d call.

        Returns:
            like :meth:`cast` but ``t (N,)`` float32.
        """
        import open3d as o3d

        rays = np.ascontiguousarray(rays, np.float32)
        if rays.ndim != 2 or rays.shape[1] != 6:
            raise ValueError(f"rays: expected (N, 6) float32, found {rays.shape}")
        out = self.scene.cast_rays(o3d.core.Tensor(rays), nthreads=self.n_threads)
        t = out["t_hit"].numpy()
        hit = np.isfinite(t)
        gid = out["geometry_ids"].numpy()
        pid = out["primitive_ids"].numpy()
        flat = np.where(hit, self._offsets[np.minimum(gid, len(self._offsets) - 1)] + pid, 0)
        material = np.where(hit, self._material[flat], 0).astype(np.int16)
        hold = np.where(hit, self._hold[flat], 0).astype(np.uint8)
        color = self._color[flat]
        color[~hit] = np.nan
        return {"t": t, "material": material, "hold": hold, "normal": out["primitive_normals"].numpy(), "color": color}
