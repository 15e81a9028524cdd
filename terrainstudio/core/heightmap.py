"""The one map type of TerrainStudio: a regular grid with named layers and a single geometry.

Geometry (also in docs/CONVENTIONS.md, and tested in tests/test_core_heightmap.py):

* a layer is a 2-D array ``layer[i, j]``: axis 0 (``i``, "rows") runs along **x**, axis 1 (``j``)
  along **y** of the map's frame (``x`` forward / east, ``y`` left / north, z up);
* ``center = (cx, cy)`` is the geometric centre of the map in its frame; the centre of cell
  ``(i, j)`` is ``x = cx + (i - (H - 1) / 2) * res``, ``y = cy + (j - (W - 1) / 2) * res``;
  so for the default robot-centric map (256 x 256, 0.1 m, centre (0, 0)) base_link lies on the
  corner shared by cells 127 and 128, and the map spans [-12.8, 12.8) m on both axes;
* a cell covers ``[x_c - res / 2, x_c + res / 2)``;
* heights are float32 metres, **NaN means unknown** (never 0).

Layers by convention: ``elevation`` (required), ``variance``, ``count``, ``support`` (rigid support
height), ``label`` (terrain class id, 0 = unlabelled), and DEM statistics ``max``, ``mean``,
``upper`` (mean + 2 * variance, doc 002). Layers in :data:`HEIGHT_LAYERS` are heights and are
shifted when the map is re-referenced to a new z; layers in :data:`CATEGORICAL_LAYERS` are sampled
by nearest cell.

Example:
    >>> import numpy as np
    >>> hm = Heightmap.zeros((4, 4), resolution=0.5)
    >>> hm.cell_to_world(np.array([0]), np.array([3]))
    array([[-0.75,  0.75]])
    >>> hm.world_to_cell(np.array([[-0.75, 0.75]]))
    (array([0]), array([3]), array([ True]))
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from . import grid
from .rotations import rpy_to_matrix

__all__ = ["Heightmap", "HEIGHT_LAYERS", "CATEGORICAL_LAYERS", "ROBOT_CENTRIC_SHAPE", "ROBOT_CENTRIC_RESOLUTION"]

HEIGHT_LAYERS = frozenset({"elevation", "support", "max", "mean", "upper", "min", "ground_truth", "prediction"})
CATEGORICAL_LAYERS = frozenset({"label", "count", "class", "material"})
ROBOT_CENTRIC_SHAPE = (256, 256)
ROBOT_CENTRIC_RESOLUTION = 0.1


@dataclass
class Heightmap:
    """A grid with named layers.

    Attributes:
        layers: name -> ``(H, W)`` array; all layers share one shape. ``elevation`` is required.
        resolution: cell size in metres.
        center: ``(cx, cy)`` of the map centre in ``frame``.
        frame: the frame the grid lives in (``"map"`` for world maps, ``"base_link"`` for
            robot-centric maps: origin at base_link at time t, yaw-aligned, gravity-aligned).
    """

    layers: dict[str, np.ndarray]
    resolution: float
    center: tuple[float, float] = (0.0, 0.0)
    frame: str = "map"
    meta: dict = field(default_factory=dict)

    def __post_init__(self) -> None:
        if "elevation" not in self.layers:
            raise ValueError(f"layers: expected an 'elevation' layer, found {sorted(self.layers)}")
        if not (np.isfinite(self.resolution) and self.resolution > 0):
            raise ValueError(f"resolution: expected a positive number of metres, found {self.resolution}")
        shape = None
        for name, arr in list(self.layers.items()):
            arr = np.asarray(arr)
            if arr.ndim != 2:
                raise ValueError(f"layers[{name!r}]: expected a 2-D array (H, W), found shape {arr.shape}")
            if shape is None:
                shape = arr.shape
            elif arr.shape != shape:
                raise ValueError(f"layers[{name!r}]: expected shape {shape} like the other layers, found {arr.shape}")
            if name not in CATEGORICAL_LAYERS and arr.dtype != np.float32:
                arr = arr.astype(np.float32)
            self.layers[name] = arr
        self.center = (float(self.center[0]), float(self.center[1]))
        self.resolution = float(self.resolution)

    # ------------------------------------------------------------------ construction
    @classmethod
    def zeros(cls, shape: tuple[int, int], resolution: float, center=(0.0, 0.0), frame: str = "map") -> "Heightmap":
        """A flat map at height 0 (every cell known)."""
        return cls({"elevation": np.zeros(shape, np.float32)}, resolution, center, frame)

    @classmethod
    def unknown(cls, shape: tuple[int, int], resolution: float, center=(0.0, 0.0), frame: str = "map") -> "Heightmap":
        """A map whose every cell is unknown (NaN)."""
        return cls({"elevation": np.full(shape, np.nan, np.float32)}, resolution, center, frame)

    @classmethod
    def from_function(cls, fn, shape, resolution, center=(0.0, 0.0), frame: str = "map") -> "Heightmap":
        """Sample ``fn(X, Y) -> Z`` (vectorised) at the cell centres."""
        hm = cls.zeros(shape, resolution, center, frame)
        X, Y = hm.cell_centers()
        hm.layers["elevation"] = np.asarray(fn(X, Y), np.float32)
        return hm

    # ------------------------------------------------------------------ geometry
    @property
    def shape(self) -> tuple[int, int]:
        return tuple(self.layers["elevation"].shape)  # type: ignore[return-value]

    @property
    def elevation(self) -> np.ndarray:
        return self.layers["elevation"]

    @property
    def extent(self) -> tuple[float, float, float, float]:
        """``(x_min, x_max, y_min, y_max)`` of the cell edges."""
        H, W = self.shape
        hx, hy = H * self.resolution / 2, W * self.resolution / 2
        return (self.center[0] - hx, self.center[0] + hx, self.center[1] - hy, self.center[1] + hy)

    def cell_to_world(self, i, j) -> np.ndarray:
        """Centres of cells ``(i, j)`` (arrays of one shape ``S``) as ``(*S, 2)`` metric (x, y)."""
        return grid.cell_to_world(i, j, self.shape, self.resolution, self.center)

    def world_to_uv(self, xy) -> np.ndarray:
        """Continuous indices ``(*S, 2)`` of points ``xy: (*S, 2)`` (cell centres at integers)."""
        return grid.world_to_uv_np(xy, self.shape, self.resolution, self.center)

    def world_to_cell(self, xy) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """Cell indices ``(i, j)`` containing points ``xy: (*S, 2)``, and an inside-the-map mask."""
        return grid.uv_to_cell(self.world_to_uv(xy), self.shape)

    def cell_centers(self) -> tuple[np.ndarray, np.ndarray]:
        """``X, Y`` of shape ``(H, W)``: the metric centre of every cell (``X[i, j]``, ``Y[i, j]``)."""
        H, W = self.shape
        return np.meshgrid(grid.axis_centers(H, self.resolution, self.center[0]), grid.axis_centers(W, self.resolution, self.center[1]), indexing="ij")

    # ------------------------------------------------------------------ sampling
    def sample(self, xy, layer: str = "elevation", mode: str = "bilinear") -> np.ndarray:
        """Sample ``layer`` at points ``xy: (*S, 2)``; NaN outside the map or where unknown.

        ``mode`` is ``"bilinear"`` (NaN-aware: unknown corners are left out and the known corners'
        weights renormalised: :func:`terrainstudio.core.grid.sample_bilinear_np`, the same rule as
        the batched differentiable torch :func:`terrainstudio.core.sampling.sample_bilinear`) or
        ``"nearest"``. Pure numpy, float64, O(points).
        """
        if mode not in ("bilinear", "nearest"):
            raise ValueError(f"mode: expected 'bilinear' or 'nearest', found {mode!r}")
        corners = grid.BilinearCorners(self.world_to_uv(xy), self.shape)
        if mode == "nearest":
            return corners.nearest(self.layers[layer]).astype(np.float64)
        return corners.bilinear(self.layers[layer])

    def known_fraction(self, layer: str = "elevation") -> float:
        """Fraction of cells whose ``layer`` value is known (finite)."""
        return float(np.isfinite(self.layers[layer]).mean())

    def copy(self) -> "Heightmap":
        return Heightmap({k: v.copy() for k, v in self.layers.items()}, self.resolution, self.center, self.frame, dict(self.meta))

    def to_torch(self, layer: str = "elevation", dtype=None) -> "torch.Tensor":  # noqa: F821
        """``(H, W)`` tensor of a layer (float32 unless ``dtype`` is given)."""
        import torch

        return torch.as_tensor(self.layers[layer], dtype=dtype or torch.float32)

    # ------------------------------------------------------------------ robot-centric crop
    def crop_robot_centric(
        self,
        x: float,
        y: float,
        z: float,
        yaw: float,
        shape: tuple[int, int] = ROBOT_CENTRIC_SHAPE,
        resolution: float = ROBOT_CENTRIC_RESOLUTION,
        layers: list[str] | None = None,
    ) -> "Heightmap":
        """Robot-centric map at a pose: origin at base_link ``(x, y, z)``, yaw-aligned, gravity-aligned.

        The output's cell ``(i, j)`` centre ``p = (px, py)`` (base_link frame, centre (0, 0)) is taken
        from the world at ``Rz(yaw) p + (x, y)``; height layers are re-referenced to ``z`` (a height
        of 0 in the crop is the height of base_link). Float layers are sampled bilinearly
        (NaN-aware), categorical layers by nearest cell.

        Returns:
            a :class:`Heightmap` with ``frame="base_link"`` and ``center=(0, 0)``.
        """
        corners = grid.BilinearCorners(self.world_to_uv(grid.robot_centric_xy(x, y, yaw, shape, resolution)), self.shape)
        new_layers = {}
        for name in layers or list(self.layers):
            if name in CATEGORICAL_LAYERS:
                arr = self.layers[name]
                vals = corners.nearest(arr, np.nan if np.issubdtype(arr.dtype, np.floating) else 0)
                new_layers[name] = vals.astype(arr.dtype)
                continue
            vals = corners.bilinear(self.layers[name])
            if name in HEIGHT_LAYERS:
                vals = vals - z
            new_layers[name] = vals.astype(np.float32)
        if "elevation" not in new_layers:
            new_layers["elevation"] = (corners.bilinear(self.elevation) - z).astype(np.float32)
        meta = {"pose_xyz_yaw": [float(x), float(y), float(z), float(yaw)]}
        return Heightmap(new_layers, resolution, (0.0, 0.0), "base_link", meta)

    def points(self, layer: str = "elevation") -> np.ndarray:
        """Known cells as a point set ``(K, 3)``: cell centre x, y and the layer's value."""
        X, Y = self.cell_centers()
        Z = self.layers[layer]
        m = np.isfinite(Z)
        return np.stack([X[m], Y[m], Z[m]], -1)

    def transform_points(self, points_world, x: float, y: float, z: float, yaw: float) -> np.ndarray:
        """World points ``(N, 3)`` into the gravity-aligned, yaw-aligned frame at ``(x, y, z, yaw)``."""
        p = np.asarray(points_world, float) - np.array([x, y, z])
        R = rpy_to_matrix(0.0, 0.0, yaw)
        return p @ R  # R^T p for row vectors
