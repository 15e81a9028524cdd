"""Doc 001 layers of the 3D view and of rerun recordings: the sec. III-E cost grid and a planned path.

* :func:`cost_grid_points`: the observed cells of a :class:`~terrainstudio.learn.terrain.costmap.CostGrid`
  as coloured points (green cheap .. red costly, the planning cost), at each cell's height;
* :func:`show_terrain_layers` adds / replaces ``/terrain/costgrid`` and ``/terrain/path`` in a
  viser scene (a tab's ``client.scene``) and returns the handles;
* :func:`log_terrain_rerun` logs the same grid (``terrain/costgrid`` points and a ``terrain/cost``
  image) and the path (``terrain/path`` line strip) to a rerun recording stream.
"""

from __future__ import annotations

import numpy as np

__all__ = ["cost_colors", "cost_grid_points", "show_terrain_layers", "clear_terrain_layers", "log_terrain_rerun",
           "path_segments"]


def cost_colors(cost: np.ndarray) -> np.ndarray:
    """``(..., 3)`` uint8: green (cheapest) through yellow to red (costliest) over the cost's range."""
    c = np.asarray(cost, float)
    lo, hi = np.nanmin(c), np.nanmax(c)
    t = np.nan_to_num(np.clip((c - lo) / max(hi - lo, 1e-9), 0, 1), nan=0.5)  # NaN (unobserved): the middle
    r = np.clip(2 * t, 0, 1)
    g = np.clip(2 * (1 - t), 0, 1)
    return (np.stack([r, g, 0.15 * np.ones_like(t)], -1) * 255).astype(np.uint8)


def cost_grid_points(grid, cost: np.ndarray, max_points: int = 200_000) -> tuple[np.ndarray, np.ndarray]:
    """``(points (n, 3) float32, colors (n, 3) uint8)`` of the observed cells (decimated to at most
    ``max_points``), lifted 2 cm above the cell height."""
    obs = np.isfinite(grid.mean) & np.isfinite(grid.height)
    ij = np.argwhere(obs)
    if len(ij) > max_points:
        ij = ij[:: int(np.ceil(len(ij) / max_points))]
    xy = grid.center_of(ij)
    z = grid.height[ij[:, 0], ij[:, 1]] + 0.02
    pts = np.column_stack([xy, z]).astype(np.float32)
    col = cost_colors(cost)[ij[:, 0], ij[:, 1]]
    return pts, col


def path_segments(path: list | np.ndarray, lift: float = 0.08) -> np.ndarray:
    """``(n - 1, 2, 3)`` float32 line segments of a path (lifted above the ground)."""
    p = np.asarray(path, np.float32).reshape(-1, 3).copy()
    p[:, 2] += lift
    if len(p) < 2:
        return np.zeros((0, 2, 3), np.float32)
    return np.stack([p[:-1], p[1:]], 1)


def clear_terrain_layers(handles: dict) -> None:
    for h in list(handles.values()):
        try:
            h.remove()
        except Exception:  # already gone with the client
            pass
    handles.clear()


def show_terrain_layers(scene, handles: dict, grid=None, cost=None, path=None, ends=None) -> dict:
    """Add / replace the cost grid and the path in a viser scene; ``handles`` keeps them per tab.

    Returns a summary ``{"costgrid": n points | None, "path": n points | None}``.
    """
    out = {"costgrid": None, "path": None}
    if grid is not None:
        if "costgrid" in handles:
            handles.pop("costgrid").remove()
        pts, col = cost_grid_points(grid, cost)
        handles["costgrid"] = scene.add_point_cloud("/terrain/costgrid", pts, col, point_size=grid.resolution * 0.9,
                                                    point_shape="square")
        out["costgrid"] = int(len(pts))
    if path is not None:
        for k in ("path", "path_start", "path_goal"):
            if k in handles:
                handles.pop(k).remove()
        segs = path_segments(path)
        handles["path"] = scene.add_line_segments("/terrain/path", segs, (40, 120, 255), thickness=0.08)
        p = np.asarray(path, float)
        handles["path_start"] = scene.add_icosphere("/terrain/path_start", radius=0.15, color=(40, 220, 255),
                                                    position=tuple(p[0] + [0, 0, 0.1]))
        handles["path_goal"] = scene.add_icosphere("/terrain/path_goal", radius=0.15, color=(255, 60, 200),
                                                   position=tuple(p[-1] + [0, 0, 0.1]))
        out["path"] = int(len(p))
    return out


def log_terrain_rerun(rec, grid, cost, path=None, entity: str = "terrain") -> None:
    """Log the cost grid (points + a colour image, axis 0 = x drawn as rows) and a path to a rerun
    ``RecordingStream`` (static: the grid is the run's end state)."""
    import rerun as rr

    pts, col = cost_grid_points(grid, cost)
    rr.log(f"{entity}/costgrid", rr.Points3D(pts, colors=col, radii=grid.resolution / 2), static=True, recording=rec)
    img = cost_colors(np.where(np.isfinite(grid.mean), cost, np.nan))
    img[~np.isfinite(grid.mean)] = 40
    rr.log(f"{entity}/cost", rr.Image(img), static=True, recording=rec)
    if path is not None:
        p = np.asarray(path, np.float32).copy()
        p[:, 2] += 0.08
        rr.log(f"{entity}/path", rr.LineStrips3D([p], colors=[(40, 120, 255)], radii=0.04), static=True, recording=rec)
