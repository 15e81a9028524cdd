"""Terrain characterisation features per position (doc 003 sec. III-A) from a coloured point cloud.

Columns (:data:`FEATURE_COLUMNS`, 23 in all), grouped into the feature sets of Table I:

* colour (``r_colour`` = 0.2 m sphere): ``RGB-P`` the point's r, g, b (0..1); ``Lab-P`` its CIE Lab
  (D65: L 0..100, a, b); ``RGB-M`` / ``Lab-M`` the channel means over the points within 0.2 m;
* geometry (``r_geom`` = 0.3 m sphere), in the frame of a **global ground plane** fitted to the
  whole cloud (least squares ``z = a x + b y + c``; heights are distances to it):

  - ``Height`` (4): the point's height ``h``, the mean, the standard deviation and the range
    (max - min) of the heights within 0.3 m;
  - ``Shape`` (4): from the eigenvalues ``l1 >= l2 >= l3`` of the covariance of the points within
    0.3 m (PCA): linearity ``(l1 - l2) / l1``, planarity ``(l2 - l3) / l1``, scattering
    ``l3 / l1`` and change of curvature ``l3 / (l1 + l2 + l3)``;
  - ``Ori`` (3): the unit normal ``(nx, ny, nz)`` of a plane fitted to the ``k = 5`` nearest
    neighbours within 0.3 m (the eigenvector of the smallest eigenvalue), turned to the side of
    the global plane's normal;
  - ``Set``: Height + Shape + Ori (the 11 of the 13 features of doc 003's ref. [24] that it uses).

Where a neighbourhood has too few points for a statistic (fewer than 3 for the shape, fewer than
3 of the 5 neighbours within 0.3 m for the normal), the value is 0 (shape) or the global normal
(orientation); the count is returned so that callers can drop such points.

Every neighbourhood comes from one compiled pass per query (numba, :mod:`._kernels`) over a 2D
cell list of ``r_geom`` cells: the moments of the ``r_geom`` sphere, the colour sums of the
``r_colour`` sphere, the height extremes and the ``k`` nearest neighbours, then closed-form 3 x 3
symmetric eigen-decompositions; a KD-tree (``scipy.spatial.cKDTree``) only finds a query's own
nearest point. (open3d's tensor NNS was 5-7x slower on this CPU for the same radius search, see
docs/COT.md.)
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

__all__ = [
    "COLOUR_SETS", "GEOM_SETS", "FEATURE_COLUMNS", "FeatureConfig", "feature_set_columns", "feature_set_names",
    "rgb_to_lab", "ground_plane", "compute_features",
]

FEATURE_COLUMNS: list[str] = (
    ["rgb_p_r", "rgb_p_g", "rgb_p_b", "lab_p_l", "lab_p_a", "lab_p_b",
     "rgb_m_r", "rgb_m_g", "rgb_m_b", "lab_m_l", "lab_m_a", "lab_m_b",
     "height", "height_mean", "height_std", "height_range",
     "linearity", "planarity", "scattering", "curvature",
     "normal_x", "normal_y", "normal_z"]
)
_COL = {c: i for i, c in enumerate(FEATURE_COLUMNS)}
#: The feature sets of Table I: ``(family, name, first column, end column)`` into FEATURE_COLUMNS.
_SETS = (
    ("colour", "RGB-P", 0, 3), ("colour", "Lab-P", 3, 6), ("colour", "RGB-M", 6, 9), ("colour", "Lab-M", 9, 12),
    ("geometry", "Height", 12, 16), ("geometry", "Shape", 16, 20), ("geometry", "Ori", 20, 23), ("geometry", "Set", 12, 23),
)


def _family(family: str) -> dict[str, list[str]]:
    return {"None": [], **{name: FEATURE_COLUMNS[a:b] for fam, name, a, b in _SETS if fam == family}}


COLOUR_SETS: dict[str, list[str]] = _family("colour")
GEOM_SETS: dict[str, list[str]] = _family("geometry")


def feature_set_names() -> list[tuple[str, str]]:
    """Every (colour, geometry) pair of Table I except (None, None): 24 feature sets."""
    return [(c, g) for c in COLOUR_SETS for g in GEOM_SETS if (c, g) != ("None", "None")]


def feature_set_columns(colour: str, geom: str) -> np.ndarray:
    """Column indices into :data:`FEATURE_COLUMNS` of one feature set."""
    if colour not in COLOUR_SETS or geom not in GEOM_SETS:
        raise ValueError(f"feature set: expected colour in {list(COLOUR_SETS)} and geometry in {list(GEOM_SETS)}, found {colour!r}, {geom!r}")
    return np.array([_COL[c] for c in COLOUR_SETS[colour] + GEOM_SETS[geom]], np.int64)


@dataclass(frozen=True)
class FeatureConfig:
    """Neighbourhoods of doc 003: colour means within 0.2 m, geometry within 0.3 m, k = 5 plane fit."""

    r_colour: float = 0.2
    r_geom: float = 0.3
    k_normal: int = 5


def rgb_to_lab(rgb: np.ndarray) -> np.ndarray:
    """sRGB in 0..1 ``(..., 3)`` -> CIE L*a*b* (D65 white) ``(..., 3)``."""
    c = np.asarray(rgb, np.float64)
    lin = np.where(c <= 0.04045, c / 12.92, ((c + 0.055) / 1.055) ** 2.4)
    M = np.array([[0.4124564, 0.3575761, 0.1804375], [0.2126729, 0.7151522, 0.0721750], [0.0193339, 0.1191920, 0.9503041]])
    xyz = lin @ M.T / np.array([0.95047, 1.0, 1.08883])
    d = 6.0 / 29.0
    f = np.where(xyz > d**3, np.cbrt(xyz), xyz / (3 * d * d) + 4.0 / 29.0)
    return np.stack([116.0 * f[..., 1] - 16.0, 500.0 * (f[..., 0] - f[..., 1]), 200.0 * (f[..., 1] - f[..., 2])], -1)


def ground_plane(points: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Least-squares global ground plane ``z = a x + b y + c`` of ``(N, 3)`` points.

    Returns:
        ``(origin (3,), unit normal (3,))`` with ``normal_z > 0``; the signed height of a point is
        ``(p - origin) . normal``.
    """
    p = np.asarray(points, np.float64)
    o = p.mean(0)
    q = p - o
    A = np.column_stack([q[:, 0], q[:, 1], np.ones(len(q))])
    (a, b, c), *_ = np.linalg.lstsq(A, q[:, 2], rcond=None)
    n = np.array([-a, -b, 1.0])
    n /= np.linalg.norm(n)
    return o + np.array([0.0, 0.0, c]), n


def compute_features(points, colours, queries=None, cfg: FeatureConfig | None = None, plane=None):
    """Features of doc 003 for every point of a coloured cloud, or at query positions.

    Args:
        points: ``(N, 3)`` map-frame positions (m).
        colours: ``(N, 3)`` RGB in 0..1 (or uint8 0..255).
        queries: ``(M, 3)`` positions to describe (None: every point of the cloud). A query's own
            colour (``RGB-P`` / ``Lab-P``) is that of its nearest cloud point.
        cfg: the neighbourhood radii and k.
        plane: ``(origin, normal)`` of the global ground plane (None: fitted to ``points``).

    Returns:
        ``(features (M, 23) float64 in the order of FEATURE_COLUMNS, counts (M,) int64)``: counts =
        points within ``r_geom`` (0 = nothing there: the features are not meaningful).

    Example:
        >>> F, n = compute_features(xyz, rgb)                     # every point
        >>> X = F[:, feature_set_columns("RGB-M", "Shape")]       # one feature set of Table I
    """
    from scipy.spatial import cKDTree

    from ._kernels import cell_list, neighbourhood_features

    cfg = cfg or FeatureConfig()
    if not (0 < cfg.r_colour <= cfg.r_geom):
        raise ValueError(f"radii: expected 0 < r_colour <= r_geom, found {cfg.r_colour}, {cfg.r_geom}")
    P = np.asarray(points, np.float64)
    C = np.asarray(colours)
    C = C.astype(np.float64) / 255.0 if C.dtype.kind in "ui" else np.asarray(C, np.float64)
    if P.ndim != 2 or P.shape[1] != 3 or C.shape != P.shape:
        raise ValueError(f"points / colours: expected (N, 3) each, found {P.shape} and {C.shape}")
    if len(P) == 0:
        raise ValueError("points: expected a non-empty cloud, found 0 points")
    origin, normal = plane if plane is not None else ground_plane(P)
    origin = np.asarray(origin, np.float64)
    normal = np.asarray(normal, np.float64)
    # centre on the plane origin: georeferenced coordinates keep their precision
    Pc = P - origin
    if queries is None:
        Qc = Pc
        own = np.arange(len(Pc), dtype=np.int64)
    else:
        Qc = np.asarray(queries, np.float64).reshape(-1, 3) - origin
        own = cKDTree(Pc).query(Qc, k=1)[1].astype(np.int64)
    lab = rgb_to_lab(C)
    H = Pc @ normal
    HQ = Qc @ normal
    order, starts, x0, y0, nx, ny = cell_list(Pc[:, :2], cfg.r_geom)
    rank = np.empty_like(order)
    rank[order] = np.arange(len(order))
    # queries in cell order too (memory locality); results scattered back
    qkey = np.floor((Qc[:, 0] - x0) / cfg.r_geom) * ny + np.floor((Qc[:, 1] - y0) / cfg.r_geom)
    qo = np.argsort(qkey, kind="stable")
    M = len(Qc)
    out_s = np.zeros((M, len(FEATURE_COLUMNS)))
    counts_s = np.zeros(M, np.int64)
    neighbourhood_features(np.ascontiguousarray(Pc[order]), np.ascontiguousarray(C[order]), np.ascontiguousarray(lab[order]),
                           np.ascontiguousarray(H[order]), np.ascontiguousarray(Qc[qo]), np.ascontiguousarray(HQ[qo]),
                           starts, x0, y0, nx, ny, float(cfg.r_geom),
                           float(cfg.r_colour), float(cfg.r_geom), int(cfg.k_normal), normal, rank[own[qo]], out_s, counts_s)
    out = np.empty_like(out_s)
    counts = np.empty_like(counts_s)
    out[qo] = out_s
    counts[qo] = counts_s
    return out, counts
