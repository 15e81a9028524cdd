"""What the 3D view shows at one frame, as plain arrays (no viser): maps placed in the world, mesh
geometry with holes, robot points at a pose with collision / contact flags, click-ray picking.

Placement: a robot-centric keyframe map (``frame="base_link"``) lives in the gravity- and
yaw-aligned frame of base_link at its keyframe; its world placement is the translation
``(x, y, z)`` of that keyframe's ground-truth pose and the rotation ``Rz(yaw)``. A world map
(``frame="map"``) is placed at the identity. A height ``h`` of cell ``(i, j)`` is the point
``T_world_map @ (x_ij, y_ij, h)``; because the rotation is about z only, its world z is
``h + z_kf``.

Example:
    >>> import numpy as np
    >>> from terrainstudio.core import Heightmap
    >>> pm = PlacedMap("ground_truth", "ground truth", Heightmap.zeros((4, 4), 0.5, frame="base_link"),
    ...                np.array([1.0, 2.0, 3.0]), 0.0)
    >>> float(pm.sample_world(np.array([[1.0, 2.0]]))[0])
    3.0
"""

from __future__ import annotations

from dataclasses import dataclass, field
from functools import lru_cache

import numpy as np

from terrainstudio.core import HEIGHT_LAYERS, Heightmap, rpy_to_matrix
from terrainstudio.core.heightmap import CATEGORICAL_LAYERS
from terrainstudio.core import relative_pose  # noqa: F401  re-exported: tests/test_server_viewer.py imports it from here
from terrainstudio.core import sample_bilinear_np as sample_bilinear_points  # the one numpy rule (also re-exported)

__all__ = [
    "PlacedMap",
    "FrameMaps",
    "grid_faces",
    "heightmap_mesh",
    "robot_points_world",
    "clearance_flags",
    "intersect_ray_mesh",
    "relative_pose",
    "sample_bilinear_points",
    "MAP_TITLES",
]

MAP_TITLES = {
    "input": "sparse input",
    "ground_truth": "ground truth",
    "truth_support": "true support (sim)",
}


@lru_cache(maxsize=4)
def grid_faces(H: int, W: int) -> np.ndarray:
    """All ``2 (H-1)(W-1)`` triangles ``(F, 3)`` uint32 of an ``H x W`` vertex grid (row-major ``i*W+j``),
    two per quad: ``(a, b, d)`` and ``(a, d, c)`` with ``a=(i,j)``, ``b=(i+1,j)``, ``c=(i,j+1)``, ``d=(i+1,j+1)``.
    Counter-clockwise seen from +z for the x-along-axis-0, y-along-axis-1 grid."""
    idx = np.arange(H * W, dtype=np.uint32).reshape(H, W)
    a, b, c, d = idx[:-1, :-1].ravel(), idx[1:, :-1].ravel(), idx[:-1, 1:].ravel(), idx[1:, 1:].ravel()
    f = np.empty((2 * a.size, 3), np.uint32)
    f[0::2] = np.stack([a, b, d], -1)
    f[1::2] = np.stack([a, d, c], -1)
    f.setflags(write=False)
    return f


def heightmap_mesh(hm: Heightmap, values: np.ndarray | None = None) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Triangle mesh of a map in its own frame, unknown cells left out (holes stay visible).

    Args:
        hm: the map (its geometry gives the cell centres).
        values: ``(H, W)`` heights; default ``hm.elevation``.

    Returns:
        ``vertices (H*W, 3)`` float32 (NaN heights replaced by 0; no kept face uses them),
        ``faces (F, 3)`` uint32 (only triangles whose three corners are known),
        ``known (H*W,)`` bool.
    """
    z = np.asarray(hm.elevation if values is None else values, np.float32)
    H, W = z.shape
    X, Y = hm.cell_centers()
    known = np.isfinite(z).ravel()
    v = np.empty((H * W, 3), np.float32)
    v[:, 0] = X.ravel()
    v[:, 1] = Y.ravel()
    v[:, 2] = np.where(known, z.ravel(), 0.0)
    f = grid_faces(H, W)
    keep = known[f].all(axis=1)
    return v, f[keep], known


@dataclass
class PlacedMap:
    """A map and its world placement (translation ``position (3,)`` and heading ``yaw``)."""

    name: str
    title: str
    hm: Heightmap
    position: np.ndarray
    yaw: float
    meta: dict = field(default_factory=dict)

    @property
    def rotation(self) -> np.ndarray:
        return rpy_to_matrix(0.0, 0.0, self.yaw)

    def world_to_local(self, pts) -> np.ndarray:
        """World points ``(*S, 3)`` (or ``(*S, 2)``) into the map's frame."""
        pts = np.asarray(pts, float)
        d = pts - self.position[: pts.shape[-1]]
        R = self.rotation[: pts.shape[-1], : pts.shape[-1]]
        return d @ R  # R^T d for row vectors

    def local_to_world(self, pts) -> np.ndarray:
        pts = np.asarray(pts, float)
        R = self.rotation[: pts.shape[-1], : pts.shape[-1]]
        return pts @ R.T + self.position[: pts.shape[-1]]

    def sample_world(self, xy, layer: str = "elevation") -> np.ndarray:
        """World z of the map surface at world points ``xy: (*S, 2)`` (bilinear, NaN-aware; NaN
        outside / unknown)."""
        local = self.world_to_local(np.asarray(xy, float)[..., :2])
        h = sample_bilinear_points(self.hm.layers[layer], self.hm.world_to_uv(local))
        return h + self.position[2] if layer in HEIGHT_LAYERS else h

    def cell(self, x: float, y: float) -> dict:
        """The cell under world ``(x, y)``: index, its centre (world), every layer's value."""
        local = self.world_to_local(np.array([[x, y]]))
        i, j, inside = self.hm.world_to_cell(local)
        out = {"map": self.name, "title": self.title, "inside": bool(inside[0])}
        if not inside[0]:
            return out
        i, j = int(i[0]), int(j[0])
        centre = self.local_to_world(self.hm.cell_to_world(np.array([i]), np.array([j])))[0]
        layers = {}
        for name, arr in self.hm.layers.items():
            v = float(arr[i, j])
            if not np.isfinite(v):
                layers[name] = None
            elif name in HEIGHT_LAYERS:
                layers[name] = v + float(self.position[2])
            else:
                layers[name] = v
        out.update({"i": i, "j": j, "cell_center": [float(centre[0]), float(centre[1])], "layers": layers,
                    "units": {name: layer_unit(name) for name in layers},
                    "height_reference_z": float(self.position[2])})
        return out


def layer_unit(name: str) -> str:
    """The unit a heightmap layer's values are in, as the cell report shows it: ``"m"`` for heights
    (world z) and height spreads, ``"m²"`` for variances, ``"points"`` for counts, ``"class id"`` for
    categorical layers, ``"0/1"`` for masks, ``"1"`` for other dimensionless ratios."""
    n = name.lower()
    if n in CATEGORICAL_LAYERS and n != "count":
        return "class id"
    if n == "count" or n.endswith("_count") or n.startswith("n_"):
        return "points"
    if "var" in n and "std" not in n:
        return "m²"
    if n in HEIGHT_LAYERS or any(w in n for w in ("height", "elev", "std", "sigma", "uncert", "error", "rms", "depth",
                                                   "clearance", "step", "roughness")) or n.endswith("_z"):
        return "m"
    if any(w in n for w in ("mask", "measured", "valid", "known", "occupied")):
        return "0/1"
    if "slope" in n or "incline" in n:
        return "rad"
    return "1"


def robot_points_world(points_body, pose) -> np.ndarray:
    """Mass points ``(N, 3)`` (base_link) at pose ``(6,)`` ``[x, y, z, roll, pitch, yaw]`` -> world ``(N, 3)``."""
    pose = np.asarray(pose, float)
    R = rpy_to_matrix(pose[3], pose[4], pose[5])
    return np.asarray(points_body, float) @ R.T + pose[:3]


def clearance_flags(points_world, pm: PlacedMap, tol: float = 0.03) -> dict:
    """Signed clearance of world points above a map and the doc 000 Fig. 2 classification.

    Returns a dict with ``clearance (N,)`` (``z_i - h(x_i, y_i)``, NaN over unknown cells),
    ``collision (N,)`` (clearance < -tol: the point is inside the terrain), ``contact (N,)``
    (|clearance| <= tol: a supporting contact).
    """
    p = np.asarray(points_world, float)
    h = pm.sample_world(p[:, :2])
    c = p[:, 2] - h
    with np.errstate(invalid="ignore"):
        return {"clearance": c, "collision": c < -tol, "contact": np.abs(c) <= tol}


def intersect_ray_mesh(vertices: np.ndarray, faces: np.ndarray, origin, direction) -> float | None:
    """Distance along a ray to the first triangle it hits (open3d RaycastingScene), or None.

    Args:
        vertices: ``(V, 3)``, faces: ``(F, 3)`` of the mesh, in the ray's frame.
        origin, direction: ``(3,)`` (direction need not be unit; the result is in its units).
    """
    import open3d as o3d

    if len(faces) == 0:
        return None
    scene = o3d.t.geometry.RaycastingScene()
    scene.add_triangles(
        o3d.core.Tensor(np.ascontiguousarray(vertices, np.float32)),
        o3d.core.Tensor(np.ascontiguousarray(faces, np.uint32)),
    )
    d = np.asarray(direction, np.float64)
    n = float(np.linalg.norm(d))
    if n == 0:
        raise ValueError("direction: expected a non-zero vector, found zeros")
    ray = np.concatenate([np.asarray(origin, np.float32), (d / n).astype(np.float32)])[None]
    t = float(scene.cast_rays(o3d.core.Tensor(ray))["t_hit"].numpy()[0])
    return t / n if np.isfinite(t) else None


@dataclass
class FrameMaps:
    """The maps in force at a frame: the keyframe's input, ground truth, true support (simulated runs)
    and every cached prediction, each placed in the world."""

    frame: int
    keyframe: int | None  # None: no keyframe at or before the frame (or a session without keyframes)
    keyframe_frame: int | None
    keyframe_pose: np.ndarray | None
    maps: dict[str, PlacedMap]

    @classmethod
    def load(cls, reader, frame: int, predictions: bool = False) -> "FrameMaps":
        """The maps in force at ``frame``; none (``keyframe`` None) before the first keyframe or in
        a session without keyframes (an import without point clouds)."""
        kf = int(reader.keyframe_for_frame(int(frame)))
        if kf < 0:
            return cls(int(frame), None, None, None, {})
        kf_frame = int(np.asarray(reader.keyframe_indices)[kf])
        pose_kf = np.asarray(reader.poses[kf_frame], float)
        maps: dict[str, PlacedMap] = {}

        def place(name: str, hm: Heightmap | None, title: str | None = None) -> None:
            if hm is None:
                return
            if hm.frame == "map":
                pos, yaw = np.zeros(3), 0.0
            else:
                pos, yaw = pose_kf[:3].copy(), float(pose_kf[5])
            maps[name] = PlacedMap(name, title or MAP_TITLES.get(name, name), hm, pos, yaw)

        place("input", reader.input_heightmap(kf))
        place("ground_truth", reader.ground_truth_heightmap(kf))
        try:
            place("truth_support", reader.truth_support_heightmap(kf))
        except Exception:  # optional layer of simulated runs
            pass
        if predictions:
            from terrainstudio.infer.jobs import cached_maps

            for method, hm in cached_maps(reader, kf).items():
                place(f"predicted:{method}", hm, f"predicted ({method})")
        return cls(int(frame), kf, kf_frame, pose_kf, maps)

    def cell_report(self, x: float, y: float) -> dict:
        """Every map's cell under world ``(x, y)`` with every layer's value (heights as world z)."""
        return {
            "x": float(x),
            "y": float(y),
            "frame": self.frame,
            "keyframe": self.keyframe,
            "maps": {name: pm.cell(x, y) for name, pm in self.maps.items()},
        }
