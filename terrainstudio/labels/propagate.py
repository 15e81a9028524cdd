"""Propagate terrain transitions to frames, footholds, camera images and the map (doc 001 sec. II).

Pipeline (each step a pure, vectorised function; :func:`propagate` runs them on a session):

1. **per-frame class** from the transitions (:func:`~terrainstudio.labels.transitions.frame_classes`);
2. **footholds** (:func:`footholds_for_session`): legged runs — one foothold per stance phase of
   each foot (``foot_contact`` runs), at the foot position in the middle of the stance; tracked
   runs — the track contact points of the robot model at its pose (the lowest points of the
   model's contact parts in base_link), de-duplicated on a grid of ``spacing`` metres, keeping for
   each cell the observation nearest to the robot's base (where the per-frame class is most
   likely the class of the ground under that point). Each foothold gets the class of its frame;
3. **projection** (doc 001 eq. 1): the centre ``p_c`` and two circumference points
   ``p_1 = p_c + r e_x``, ``p_2 = p_c + r e_y`` of a circle of radius ``r`` in the ground plane
   (``e_x``, ``e_y`` the robot's body axes at that frame) are mapped into every image by
   ``x = K T_CW p`` (:func:`project_points`), vectorised over footholds x images. A foothold is
   visible in an image when all three points lie in front of the camera (``z > min_depth``), the
   centre is at most ``max_depth`` away, the centre pixel is inside the image, and it is not
   occluded: the depth image at the centre pixel is unknown or ``z <= d + occlusion_tol + occlusion_rel d``;
4. **ellipse** (:func:`ellipse_from_points`): ``x_1 - x_c`` and ``x_2 - x_c`` are conjugate
   semi-diameters of the image ellipse; its semi-axes and orientation are the singular values /
   left singular vectors of ``[x_1 - x_c, x_2 - x_c]`` (batched 2x2 SVD). Ellipses are drawn far
   to near into the image's sparse label mask (``0`` = unlabelled, else the class id);
5. **map** (:func:`rasterise_footprints`): the cells of a world grid whose centres lie within ``r``
   (or the cell containing the foothold) get the foothold's class.
"""

from __future__ import annotations

import sys
import time
from concurrent.futures import ThreadPoolExecutor
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from terrainstudio.core.heightmap import Heightmap
from terrainstudio.core.rotations import rpy_to_matrix

from .store import LabelError, Transition
from .transitions import frame_classes

__all__ = [
    "PropagationConfig",
    "Footholds",
    "ImageLabelStats",
    "PropagationResult",
    "pose_matrices",
    "camera_from_world",
    "circle_points",
    "project_points",
    "visible",
    "ellipse_from_points",
    "draw_ellipses",
    "stance_footholds",
    "track_contact_footholds",
    "footholds_for_session",
    "nearest_pass_frames",
    "border_distance",
    "robot_joint_angles",
    "rasterise_footprints",
    "label_map_grid",
    "propagate",
    "transitions_at_truth",
    "contact_plane_axes",
    "ellipse_from_circle",
    "short_interval_warnings",
    "foothold_selection",
    "MASK_DIR",
    "INDEX_DIR",
    "DEFAULT_CANOPY_M",
    "DROP_REASONS",
]

MASK_DIR = "masks"
INDEX_DIR = "footholds"

#: Vegetation height (m) a camera sees above the ground, per class name (see PropagationConfig).
DEFAULT_CANOPY_M = {"grass": 0.35, "bushes": 0.5, "vegetation": 0.35, "moss": 0.1}

#: Why a foothold got no label in any image (keys of PropagationResult.report's per-class rows).
DROP_REASONS = ("unlabelled", "border_margin", "out_of_view", "unknown_depth", "occluded")


@dataclass
class PropagationConfig:
    """Settings of :func:`propagate`.

    Attributes:
        radius: foothold circle radius in metres (doc 001: a circle around each contact point).
        min_depth: points closer than this (camera z, m) are behind / too near the camera.
        max_depth: footholds farther than this (camera z, m) are not drawn (doc 001 clips depth at 7 m).
        occlusion_tol, occlusion_rel: a foothold at camera depth ``z`` is occluded where the depth
            image holds ``d`` with ``z > d + occlusion_tol + occlusion_rel * d`` **and** the surface
            seen at its pixel lies higher than ``height_tol + canopy`` above the foothold's ground
            plane (the point at depth ``d`` on the ray to the foothold is ``(1 - d / z) H`` above
            the plane, ``H`` the camera's height above it). ``canopy_m`` maps class *names* to the
            height of the vegetation a camera sees on top of the ground (grass: the depth camera
            sees the grass tops, the foothold lies on the ground below them), so soft terrain
            is not mistaken for an occluder; pose noise moves the seen point by centimetres in
            height where it moves it by decimetres in depth at grazing angles.
        unknown_depth_visible: treat a foothold whose centre pixel has no depth (0 / NaN) as
            visible (default False: unknown depth, e.g. beyond the sensor's range, is not seen).
        clear_unknown_depth: leave mask pixels without depth unlabelled (ellipses spilling into
            the sky / out of range) in images that have depth.
        ground_plane: ``"contacts"`` puts the circle in the plane of the recent contact points
            (doc 001: "an estimate of the ground plane based on the recent contact points"; a
            least-squares plane through the foothold and the ``plane_window - 1`` footholds before
            it in time), ``"body"`` in the robot's body x-y plane.
        exact_ellipse: draw the exact perspective image of the circle (the conic ``H^-T C H^-1``
            of the plane-to-image homography) instead of the first-order ellipse of the conjugate
            semi-diameters ``x_1 - x_c``, ``x_2 - x_c`` (too small up close).
        short_interval_m: labelled intervals with less travel than this get a warning (with the
            default border margin of 0.5 m they give no foothold at all).
        write_index_masks: also write ``footholds/<camera>/<m:06d>.png`` (16-bit: 0 = none, else
            1 + the index of the foothold in ``footholds.npz``), so that any per-foothold value
            (the ground reaction score) reaches the pixels its ellipse covers.
        use_depth: False skips the occlusion test (doc 001 neglects occlusions).
        track_tol: tracked robots: contact-part points within this height (m, base_link) of the
            lowest one touch the ground.
        spacing: tracked robots: de-duplication grid (m); ``None`` = ``radius``.
        map_resolution: cell size of the world label map (m).
        map_margin: metres added around the footholds' extent for the world label map.
        class_from: ``"contact"`` (class of the foothold's contact frame, doc 001) or
            ``"nearest_pass"`` (class of the frame at which the base passed nearest, default).
        pass_max_dist: ``nearest_pass``: footholds farther (m) from every labelled base position
            fall back to unlabelled.
        border_margin: leave footholds unlabelled whose frame lies within this travelled distance
            (m) of a class change: doc 001 notes the ambiguity of labels at terrain transitions
            (human transition times are noisy, the feet straddle the border).
        cameras: cameras to label (None = all).
        batch_images: images projected per batch (memory ~ batch x footholds x 24 bytes).
        write_masks: write PNG masks under ``out_dir/masks/<camera>/<m:06d>.png``.
        io_threads: threads decoding depth PNGs (one batch ahead) and writing mask PNGs.
    """

    radius: float = 0.1
    min_depth: float = 0.05
    max_depth: float = 10.0
    occlusion_tol: float = 0.1
    occlusion_rel: float = 0.03
    height_tol: float = 0.06
    canopy_m: dict = field(default_factory=lambda: dict(DEFAULT_CANOPY_M))
    unknown_depth_visible: bool = False
    clear_unknown_depth: bool = True
    ground_plane: str = "contacts"
    plane_window: int = 8
    exact_ellipse: bool = True
    short_interval_m: float = 1.0
    write_index_masks: bool = False
    use_depth: bool = True
    track_tol: float = 0.03
    spacing: float | None = None
    map_resolution: float = 0.1
    map_margin: float = 1.0
    class_from: str = "nearest_pass"
    pass_max_dist: float = 1.5
    border_margin: float = 0.5
    cameras: list[str] | None = None
    batch_images: int = 32
    write_masks: bool = True
    io_threads: int = 4

    def __post_init__(self) -> None:
        for name in ("radius", "max_depth", "map_resolution", "batch_images"):
            v = getattr(self, name)
            if not (np.isfinite(v) and v > 0):
                raise ValueError(f"PropagationConfig.{name}: expected a positive number, found {v}")
        if not 0 <= self.min_depth < self.max_depth:
            raise ValueError(
                f"PropagationConfig.min_depth: expected 0 <= min_depth < max_depth={self.max_depth}, found {self.min_depth}"
            )


@dataclass
class Footholds:
    """Foothold circles in the world (``P`` footholds).

    Attributes:
        center: ``(P, 3)`` world (map) positions of the contact points.
        axis_x, axis_y: ``(P, 3)`` unit vectors spanning the ground plane at each foothold.
        frame: ``(P,)`` int64 frame each foothold was observed at.
        class_id: ``(P,)`` uint8 class (> 0).
        source: ``(P,)`` int16 foot index (legged) or contact-point index (tracked).
    """

    center: np.ndarray
    axis_x: np.ndarray
    axis_y: np.ndarray
    frame: np.ndarray
    class_id: np.ndarray
    source: np.ndarray

    def __len__(self) -> int:
        return int(self.center.shape[0])

    def select(self, keep: np.ndarray) -> "Footholds":
        return Footholds(self.center[keep], self.axis_x[keep], self.axis_y[keep], self.frame[keep],
                         self.class_id[keep], self.source[keep])


@dataclass(frozen=True)
class ImageLabelStats:
    """Per-image result: labelled pixels, and (when truth exists) how many agree with it."""

    camera: str
    index: int
    frame: int
    n_footholds: int
    n_labelled: int
    n_agree: int | None
    class_pixels: dict | None = None


@dataclass
class PropagationResult:
    """What :func:`propagate` produced.

    Attributes:
        frame_class: ``(N,)`` uint8 per-frame class.
        footholds: the labelled :class:`Footholds`.
        images: per-image stats.
        label_map: world :class:`Heightmap` with layer ``label`` (uint8, 0 = unlabelled).
        out_dir: where files were written (None: nothing written).
        seconds: wall time.
        report: per class id (str) ``{"name", "footholds", "kept", "unlabelled", "border_margin",
            "out_of_view", "unknown_depth", "occluded", "pairs_in_view", "pairs_drawn",
            "pairs_occluded", "pairs_unknown_depth", "pixels"}``: every foothold of the run is
            either kept (drawn in at least one image) or counted under the first reason that
            dropped it (``unlabelled``: no labelled frame / base pass near it; ``border_margin``;
            ``out_of_view``: in no image's view; ``unknown_depth`` / ``occluded``: in view, but
            never with known depth / never unoccluded). ``pairs_*`` count (foothold, image) pairs.
        warnings: human-readable warnings (short intervals, classes without any label).
    """

    frame_class: np.ndarray
    footholds: Footholds
    images: list[ImageLabelStats] = field(default_factory=list)
    label_map: Heightmap | None = None
    out_dir: Path | None = None
    seconds: float = 0.0
    report: dict = field(default_factory=dict)
    warnings: list[str] = field(default_factory=list)

    def pixel_accuracy(self, camera: str | None = None) -> float | None:
        """Fraction of labelled pixels that agree with the truth class (None without truth)."""
        rows = [s for s in self.images if s.n_agree is not None and (camera is None or s.camera == camera)]
        if not rows:
            return None
        lab = sum(s.n_labelled for s in rows)
        return float(sum(s.n_agree for s in rows) / lab) if lab else None

    def labelled_fraction(self) -> float:
        """Mean fraction of pixels labelled per image (doc 001: 0.1 % .. 10.9 %)."""
        return float(np.mean([s.n_labelled for s in self.images])) if self.images else 0.0


# ---------------------------------------------------------------- geometry (pure, vectorised)
def pose_matrices(poses: np.ndarray) -> np.ndarray:
    """``T_world_base`` of poses.

    Args:
        poses: ``(B, 6)`` x, y, z, roll, pitch, yaw.

    Returns:
        ``(B, 4, 4)`` float64.
    """
    poses = np.asarray(poses, float)
    if poses.ndim != 2 or poses.shape[1] != 6:
        raise ValueError(f"poses: expected shape (B, 6), found {poses.shape}")
    T = np.zeros((poses.shape[0], 4, 4))
    T[:, :3, :3] = rpy_to_matrix(poses[:, 3], poses[:, 4], poses[:, 5])
    T[:, :3, 3] = poses[:, :3]
    T[:, 3, 3] = 1.0
    return T


def camera_from_world(poses: np.ndarray, T_base_camera: np.ndarray) -> np.ndarray:
    """``T_CW`` = (T_world_base T_base_camera)^-1 for each image.

    Args:
        poses: ``(B, 6)`` robot poses at the images' frames.
        T_base_camera: ``(4, 4)`` or ``(B, 4, 4)`` camera-to-base_link transforms.

    Returns:
        ``(B, 4, 4)``: maps world points into the camera's optical frame.
    """
    T_wc = pose_matrices(poses) @ np.asarray(T_base_camera, float)
    R, t = T_wc[:, :3, :3], T_wc[:, :3, 3]
    out = np.zeros_like(T_wc)
    Rt = np.swapaxes(R, 1, 2)
    out[:, :3, :3] = Rt
    out[:, :3, 3] = -np.einsum("bij,bj->bi", Rt, t)
    out[:, 3, 3] = 1.0
    return out


def circle_points(center: np.ndarray, axis_x: np.ndarray, axis_y: np.ndarray, radius: float) -> np.ndarray:
    """Centre and two circumference points of each foothold circle (doc 001 eq. 1's ``p_c, p_1, p_2``).

    Args:
        center, axis_x, axis_y: ``(P, 3)``.

    Returns:
        ``(P, 3, 3)``: ``[:, 0]`` centre, ``[:, 1] = c + r axis_x``, ``[:, 2] = c + r axis_y``.
    """
    c = np.asarray(center, float)
    return np.stack([c, c + radius * np.asarray(axis_x, float), c + radius * np.asarray(axis_y, float)], 1)


def project_points(points_world: np.ndarray, T_cw: np.ndarray, K: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Pinhole projection ``x = K T_CW p`` of world points into a batch of images.

    Args:
        points_world: ``(P, 3)`` or ``(P, S, 3)``.
        T_cw: ``(B, 4, 4)`` world -> camera optical frame.
        K: ``(3, 3)`` intrinsics.

    Returns:
        ``uv (B, P[, S], 2)`` pixel coordinates (x right, y down; NaN-free but meaningless where
        ``z <= 0``) and ``z (B, P[, S])`` camera depth.
    """
    p = np.asarray(points_world, np.float64)
    T = np.asarray(T_cw, np.float64)
    K = np.asarray(K, np.float64)
    flat = p.reshape(-1, 3)
    # camera-frame points of every (image, point) pair with one batched matmul: (B, n, 3)
    cam = np.matmul(flat[None], np.swapaxes(T[:, :3, :3], 1, 2)) + T[:, None, :3, 3]
    z = cam[..., 2]
    xh = cam @ K.T
    w = xh[..., 2]
    safe = np.where(np.abs(w) > 1e-12, w, 1e-12)
    uv = xh[..., :2] / safe[..., None]
    shape = (T.shape[0],) + p.shape[:-1]
    return uv.reshape(shape + (2,)), z.reshape(shape)


def visible(
    uv: np.ndarray,
    z: np.ndarray,
    width: int,
    height: int,
    cfg: PropagationConfig,
    depth: np.ndarray | None = None,
) -> np.ndarray:
    """Visibility of foothold circles in a batch of images.

    Args:
        uv: ``(B, P, S, 2)`` projected circle points (``S = 3``, centre first).
        z: ``(B, P, S)`` camera depths.
        width, height: image size (pixels).
        depth: ``(B, h, w)`` float metres (NaN / 0 = unknown) or None (no occlusion test).

    Returns:
        ``(B, P)`` bool.
    """
    zc = z[..., 0]
    u, v = uv[..., 0, 0], uv[..., 0, 1]
    ok = np.all(z > max(cfg.min_depth, 1e-9), axis=-1) & (zc <= cfg.max_depth)
    ok &= (u >= -0.5) & (u < width - 0.5) & (v >= -0.5) & (v < height - 0.5)
    if depth is not None and cfg.use_depth:
        b, p = np.nonzero(ok)
        keep = _not_occluded(uv[b, p, 0], zc[b, p], depth, b, width, height, cfg)
        ok[b[~keep], p[~keep]] = False
    return ok


def ellipse_from_points(uv: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Image ellipse from the projected centre and two circumference points.

    ``a = x_1 - x_c`` and ``b = x_2 - x_c`` are conjugate semi-diameters: the ellipse is
    ``x_c + [a b] (cos t, sin t)``; with ``[a b] = U diag(s) V^T`` its semi-axes are ``s`` along
    the columns of ``U``.

    Args:
        uv: ``(..., 3, 2)`` centre, point 1, point 2 (pixels).

    Returns:
        ``center (..., 2)``, ``axes (..., 2)`` semi-axis lengths (major first, pixels),
        ``angle (...)`` degrees of the major axis from the image x axis (towards +y, cv2 convention).
    """
    uv = np.asarray(uv, np.float64)
    c = uv[..., 0, :]
    M = np.stack([uv[..., 1, :] - c, uv[..., 2, :] - c], -1)  # (..., 2, 2), columns a, b
    U, s, _ = np.linalg.svd(M)
    angle = np.degrees(np.arctan2(U[..., 1, 0], U[..., 0, 0]))
    return c, s, angle


def ellipse_from_circle(
    center_cam: np.ndarray, axis_x_cam: np.ndarray, axis_y_cam: np.ndarray, radius: float | np.ndarray, K: np.ndarray
) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """Exact perspective image of a circle in 3D: the ellipse ``H^-T diag(1, 1, -1) H^-1``.

    The circle ``X(t) = c + r (cos t e_x + sin t e_y)`` (camera frame) is the image of the unit
    circle of its plane under the homography ``H = K [r e_x, r e_y, c]``; its image is the conic
    ``C = H^-T diag(1, 1, -1) H^-1``. With ``C = [[M, b], [b^T, f]]`` the ellipse centre is
    ``x_0 = -M^-1 b`` (not the projected circle centre), and ``(x - x_0)^T M (x - x_0) = k`` with
    ``k = x_0^T M x_0 - f``: semi-axes ``sqrt(k / lambda_i)`` along the eigenvectors of ``M``.
    Valid (an ellipse) when the whole circle lies in front of the camera.

    Args:
        center_cam, axis_x_cam, axis_y_cam: ``(E, 3)`` circle centre and orthonormal in-plane axes
            in the camera's optical frame; radius: scalar or ``(E,)`` metres; K: ``(3, 3)``.

    Returns:
        ``center (E, 2)``, ``axes (E, 2)`` semi-axes (major first, pixels), ``angle (E,)`` degrees
        of the major axis (cv2 convention), ``ok (E,)`` the circle lies in front of the camera
        (``min_t z(t) > 0``) and the conic is a real ellipse.
    """
    c = np.asarray(center_cam, np.float64)
    ex = np.asarray(axis_x_cam, np.float64)
    ey = np.asarray(axis_y_cam, np.float64)
    r = np.broadcast_to(np.asarray(radius, np.float64), c.shape[:1])
    E = c.shape[0]
    zmin = c[:, 2] - r * np.hypot(ex[:, 2], ey[:, 2])
    Hm = np.einsum("ij,ejk->eik", np.asarray(K, np.float64), np.stack([r[:, None] * ex, r[:, None] * ey, c], -1))
    det = np.linalg.det(Hm)
    good = (zmin > 1e-9) & (np.abs(det) > 1e-12)
    Hs = np.where(good[:, None, None], Hm, np.eye(3)[None])
    Hi = np.linalg.inv(Hs)
    C = np.einsum("eji,jk,ekl->eil", Hi, np.diag([1.0, 1.0, -1.0]), Hi)
    M = C[:, :2, :2]
    b = C[:, :2, 2]
    f = C[:, 2, 2]
    x0 = -np.linalg.solve(M, b[..., None])[..., 0]
    k = np.einsum("ei,eij,ej->e", x0, M, x0) - f
    lam, vec = np.linalg.eigh(M)  # ascending: the smaller eigenvalue is the major axis
    with np.errstate(divide="ignore", invalid="ignore"):
        q = k[:, None] / lam
    good &= np.all(q > 0, axis=1)
    axes = np.sqrt(np.where(good[:, None], q, 0.0))  # column 0 = smaller lambda = major axis
    angle = np.degrees(np.arctan2(vec[:, 1, 0], vec[:, 0, 0]))
    center = np.where(good[:, None], x0, np.nan)
    return center, axes, angle, good.reshape(E)


def contact_plane_axes(
    center: np.ndarray, frame: np.ndarray, heading: np.ndarray, window: int = 8, max_tilt_deg: float = 35.0
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Ground-plane axes at each foothold from the recent contacts (doc 001 sec. II-A).

    A least-squares plane (the eigenvector of the smallest eigenvalue of the scatter) through each
    foothold and the ``window - 1`` footholds before it in time (all feet / contact points; the
    first ones use the first ``window``). ``axis_x`` is the heading projected onto the plane,
    ``axis_y = normal x axis_x``. Where the contacts are (nearly) collinear or the plane tilts
    more than ``max_tilt_deg`` the plane of the heading and the world's horizontal is used instead
    (``normal`` then is the heading's normal).

    Args:
        center: ``(P, 3)`` world positions; frame: ``(P,)`` their frames (time order);
        heading: ``(P, 3)`` the robot's body x axis at each foothold.

    Returns:
        ``axis_x, axis_y, normal`` each ``(P, 3)`` unit vectors (normal pointing up).
    """
    c = np.asarray(center, np.float64)
    P = c.shape[0]
    hx = np.asarray(heading, np.float64)
    if P == 0:
        e = np.zeros((0, 3))
        return e, e, e
    order = np.argsort(np.asarray(frame), kind="stable")
    cs = c[order]
    w = int(max(3, min(window, P)))
    S1 = np.concatenate([np.zeros((1, 3)), np.cumsum(cs, 0)])
    S2 = np.concatenate([np.zeros((1, 3, 3)), np.cumsum(cs[:, :, None] * cs[:, None, :], 0)])
    hi = np.maximum(np.arange(1, P + 1), w)  # window [hi - w, hi) ends at (or after) the foothold
    hi = np.minimum(hi, P)
    lo = hi - min(w, P)
    n = (hi - lo).astype(np.float64)
    mean = (S1[hi] - S1[lo]) / n[:, None]
    cov = (S2[hi] - S2[lo]) / n[:, None, None] - mean[:, :, None] * mean[:, None, :]
    lam, vec = np.linalg.eigh(cov)
    normal_s = vec[:, :, 0]
    normal_s *= np.where(normal_s[:, 2:3] < 0, -1.0, 1.0)
    # planarity: the middle eigenvalue must show spread in two directions (>= 5 cm std)
    ok = (lam[:, 1] > 0.05**2) & (normal_s[:, 2] > np.cos(np.radians(max_tilt_deg)))
    normal = np.empty_like(c)
    normal[order] = normal_s
    okp = np.empty(P, bool)
    okp[order] = ok
    # fallback: the horizontal plane tilted along the heading
    hxn = hx / np.maximum(np.linalg.norm(hx, axis=1, keepdims=True), 1e-12)
    side = np.cross(np.array([0.0, 0.0, 1.0]), hxn)
    side /= np.maximum(np.linalg.norm(side, axis=1, keepdims=True), 1e-12)
    fb = np.cross(hxn, side)
    normal = np.where(okp[:, None], normal, fb)
    ax = hxn - np.sum(hxn * normal, 1, keepdims=True) * normal
    ax /= np.maximum(np.linalg.norm(ax, axis=1, keepdims=True), 1e-12)
    ay = np.cross(normal, ax)
    return ax, ay, normal


def draw_ellipses(
    mask: np.ndarray,
    center: np.ndarray,
    axes: np.ndarray,
    angle: np.ndarray,
    class_id: np.ndarray,
    depth: np.ndarray | None = None,
) -> np.ndarray:
    """Draw filled ellipses into a class mask, far to near (nearer footholds win).

    Args:
        mask: ``(h, w)`` uint8, modified in place and returned.
        center, axes: ``(E, 2)`` pixels; angle, class_id, depth: ``(E,)``.
    """
    import cv2

    if len(center) == 0:
        return mask
    order = np.argsort(-np.asarray(depth)) if depth is not None else np.arange(len(center))
    shift = 4
    scale = 1 << shift
    cx = np.rint(center[order] * scale).astype(np.int64)
    ax = np.maximum(np.rint(axes[order] * scale), scale // 2).astype(np.int64)
    ang = np.asarray(angle)[order].astype(float)
    cls = np.asarray(class_id)[order].astype(int)
    ellipse = cv2.ellipse
    # one cv2 call per visible foothold: rasterisation is cv2's job, geometry is vectorised above
    for (x, y), (a, b), t, k in zip(cx.tolist(), ax.tolist(), ang.tolist(), cls.tolist()):
        ellipse(mask, (x, y), (a, b), t, 0, 360, k, -1, cv2.LINE_8, shift)
    return mask


# ---------------------------------------------------------------- footholds
def _body_axes(poses: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    R = rpy_to_matrix(poses[:, 3], poses[:, 4], poses[:, 5])
    return R[:, :, 0], R[:, :, 1]


def stance_footholds(foot_contact: np.ndarray, foot_positions: np.ndarray, poses: np.ndarray,
                     frame_class: np.ndarray) -> Footholds:
    """One foothold per stance phase of each foot (legged runs).

    Args:
        foot_contact: ``(N, F)`` bool.
        foot_positions: ``(N, F, 3)`` world positions.
        poses: ``(N, 6)``.
        frame_class: ``(N,)`` class per frame (0 = unlabelled; those footholds are dropped).
    """
    c = np.asarray(foot_contact, bool)
    N, F = c.shape
    if foot_positions.shape != (N, F, 3):
        raise ValueError(f"foot_positions: expected shape {(N, F, 3)}, found {foot_positions.shape}")
    pad = np.zeros((F, N + 2), np.int8)
    pad[:, 1:-1] = c.T
    d = np.diff(pad, axis=1)  # (F, N+1): +1 at a stance start, -1 after its end
    fs, start = np.nonzero(d == 1)
    fe, end = np.nonzero(d == -1)  # end is exclusive; np.nonzero orders by foot then frame
    assert np.array_equal(fs, fe)
    mid = (start + end - 1) // 2
    pos = np.asarray(foot_positions, float)[mid, fs]
    ax, ay = _body_axes(np.asarray(poses, float)[mid])
    cls = np.asarray(frame_class)[mid]
    keep = (cls > 0) & np.all(np.isfinite(pos), axis=1)
    return Footholds(pos, ax, ay, mid.astype(np.int64), cls.astype(np.uint8), fs.astype(np.int16)).select(keep)


def track_contact_footholds(robot, poses: np.ndarray, joints: np.ndarray | None, frame_class: np.ndarray,
                            cfg: PropagationConfig, chunk: int = 1024) -> Footholds:
    """Track contact points of a robot model at its poses (tracked runs), de-duplicated on a grid.

    Args:
        robot: a :class:`~terrainstudio.robots.RobotModel`.
        poses: ``(N, 6)``; joints: ``(N, J)`` or None; frame_class: ``(N,)``.
    """
    idx = np.asarray(robot.contact_point_indices(), np.int64)
    if idx.size == 0:
        raise LabelError(f"robot {robot.name!r}: expected contact parts with points, found none")
    poses = np.asarray(poses, float)
    N = poses.shape[0]
    labelled = np.flatnonzero(np.asarray(frame_class) > 0)
    spacing = cfg.spacing or cfg.radius
    cells, prio, centers, frames, src = [], [], [], [], []
    for s in range(0, labelled.size, chunk):
        fr = labelled[s:s + chunk]
        if joints is not None and np.asarray(joints).shape[1] > 0:
            pts = np.asarray(robot.points_at(np.asarray(joints)[fr]), float)[:, idx]  # (b, C, 3)
        else:
            pts = np.broadcast_to(np.asarray(robot.points, float)[idx], (fr.size, idx.size, 3))
        low = pts[..., 2] <= pts[..., 2].min(axis=1, keepdims=True) + cfg.track_tol  # (b, C)
        T = pose_matrices(poses[fr])
        world = np.einsum("bij,bcj->bci", T[:, :3, :3], pts) + T[:, None, :3, 3]
        b, cidx = np.nonzero(low)
        w = world[b, cidx]
        cells.append(np.floor(w[:, :2] / spacing).astype(np.int64))
        prio.append(np.hypot(pts[b, cidx, 0], pts[b, cidx, 1]))
        centers.append(w)
        frames.append(fr[b])
        src.append(idx[cidx])
    if not centers:
        e3 = np.zeros((0, 3))
        return Footholds(e3, e3, e3, np.zeros(0, np.int64), np.zeros(0, np.uint8), np.zeros(0, np.int16))
    cells_a, prio_a = np.concatenate(cells), np.concatenate(prio)
    center_a, frame_a, src_a = np.concatenate(centers), np.concatenate(frames), np.concatenate(src)
    order = np.lexsort((prio_a, cells_a[:, 1], cells_a[:, 0]))  # per cell, nearest to the base first
    cs = cells_a[order]
    first = np.ones(order.size, bool)
    first[1:] = np.any(cs[1:] != cs[:-1], axis=1)
    keep = order[first]
    fr = frame_a[keep]
    ax, ay = _body_axes(poses[fr])
    cls = np.asarray(frame_class)[fr].astype(np.uint8)
    return Footholds(center_a[keep], ax, ay, fr.astype(np.int64), cls, src_a[keep].astype(np.int16))


def robot_joint_angles(reader, robot) -> np.ndarray | None:
    """``(N, J)`` joint angles in the robot model's joint order: recorded joints matched by name
    (missing ones take the default), else the recorded flipper modes, else None (default pose)."""
    J = robot.n_joints
    if J == 0:
        return None
    N = int(reader.n_frames)
    if reader.joints is not None:
        rec = np.asarray(reader.joints, float)
        names = list(reader.joint_names or [])
        out = np.broadcast_to(robot.default_angles(), (N, J)).copy()
        for j, name in enumerate(robot.joint_names):
            if name in names:
                out[:, j] = rec[:, names.index(name)]
        return out
    if reader.flipper_mode is not None:
        modes = np.asarray(reader.flipper_mode, np.int64)
        names = list(reader.flipper_mode_names or [])
        uniq = np.unique(modes)
        table = {}
        for u in uniq.tolist():
            spec = names[u] if 0 <= u < len(names) and names[u] in robot.modes else u
            table[u] = robot.mode_angles(spec)
        return np.stack([table[u] for u in uniq.tolist()])[np.searchsorted(uniq, modes)]
    return None


def nearest_pass_frames(points_xy: np.ndarray, base_xy: np.ndarray, candidates: np.ndarray, max_dist: float) -> np.ndarray:
    """For each point, the candidate frame at which the robot's base passed nearest to it.

    Args:
        points_xy: ``(P, 2)`` world xy; base_xy: ``(N, 2)`` base positions per frame.
        candidates: ``(C,)`` frame indices to choose from (e.g. the labelled frames).
        max_dist: metres; points farther than this from every candidate get -1.

    Returns:
        ``(P,)`` int64 frame index or -1.
    """
    from scipy.spatial import cKDTree

    cand = np.asarray(candidates, np.int64)
    out = np.full(len(points_xy), -1, np.int64)
    if cand.size == 0 or len(points_xy) == 0:
        return out
    d, i = cKDTree(np.asarray(base_xy, float)[cand]).query(np.asarray(points_xy, float), k=1)
    ok = d <= max_dist
    out[ok] = cand[i[ok]]
    return out


def footholds_for_session(reader, frame_class: np.ndarray, cfg: PropagationConfig) -> Footholds:
    """Footholds of a session: feet stance phases when it records ``foot_contact`` and
    ``foot_positions``, else the track contact points of its robot model at its poses.

    The class of a foothold is the class of its contact frame (``cfg.class_from = "contact"``,
    doc 001), or of the frame at which the robot's base passed nearest to it
    (``"nearest_pass"``, default): a transition is marked when the *robot* crosses the terrain
    border, so the feet ahead of / behind the base would otherwise carry the previous / next class
    for half a body length around every border. The circle axes lie in the plane of the recent
    contacts (``cfg.ground_plane``). Only the labelled footholds outside the border margin are
    returned (:func:`foothold_selection` gives all of them with the reason of each drop).
    """
    feet, reason = foothold_selection(reader, frame_class, cfg)
    return feet.select(reason == 0)


def foothold_selection(reader, frame_class: np.ndarray, cfg: PropagationConfig) -> tuple[Footholds, np.ndarray]:
    """Every foothold of a session with its class and why it is not labelled.

    Returns:
        ``(footholds, reason)``: ``reason (P,)`` int8, 0 = labelled, 1 = unlabelled (no labelled
        frame, or no labelled base pass within ``pass_max_dist``: class 0), 2 = within the border
        margin (class kept, for the report).
    """
    poses = np.asarray(reader.poses, float)
    fc, fp = reader.foot_contact, reader.foot_positions
    ones = np.ones_like(np.asarray(frame_class, np.uint8))
    if cfg.class_from not in ("contact", "nearest_pass"):
        raise ValueError(f"PropagationConfig.class_from: expected 'contact' or 'nearest_pass', found {cfg.class_from!r}")
    if cfg.ground_plane not in ("contacts", "body"):
        raise ValueError(f"PropagationConfig.ground_plane: expected 'contacts' or 'body', found {cfg.ground_plane!r}")
    if fc is not None and fp is not None:
        feet = stance_footholds(np.asarray(fc), np.asarray(fp), poses, ones)
    else:
        robot = reader.robot()
        feet = track_contact_footholds(robot, poses, robot_joint_angles(reader, robot), ones, cfg)
    if cfg.ground_plane == "contacts":
        feet.axis_x, feet.axis_y, _ = contact_plane_axes(feet.center, feet.frame, feet.axis_x, cfg.plane_window)
    if cfg.class_from == "contact":
        fr = feet.frame.copy()
    else:
        labelled = np.flatnonzero(np.asarray(frame_class) > 0)
        fr = nearest_pass_frames(feet.center[:, :2], poses[:, :2], labelled, cfg.pass_max_dist)
    feet.class_id = np.where(fr >= 0, np.asarray(frame_class)[np.maximum(fr, 0)], 0).astype(np.uint8)
    reason = np.where(feet.class_id > 0, 0, 1).astype(np.int8)
    if cfg.border_margin > 0:
        near = border_distance(fr, poses[:, :3], frame_class) < cfg.border_margin
        reason[(reason == 0) & near] = 2
    return feet, reason


def short_interval_warnings(frame_class: np.ndarray, positions: np.ndarray, min_travel_m: float,
                            border_margin: float, class_names: dict | None = None) -> list[str]:
    """Warnings for labelled intervals with less base travel than ``min_travel_m``.

    Args:
        frame_class: ``(N,)`` per-frame class; positions: ``(N, 3)`` base positions.
    """
    fc = np.asarray(frame_class)
    if fc.size == 0:
        return []
    s = np.concatenate([[0.0], np.cumsum(np.linalg.norm(np.diff(np.asarray(positions, float), axis=0), axis=1))])
    change = np.flatnonzero(fc[1:] != fc[:-1]) + 1
    starts = np.concatenate([[0], change])
    ends = np.concatenate([change, [fc.size]])  # exclusive
    out = []
    for a, b in zip(starts.tolist(), ends.tolist()):
        k = int(fc[a])
        if k == 0:
            continue
        travel = float(s[b - 1] - s[a])
        if travel < min_travel_m:
            name = (class_names or {}).get(k, f"class {k}")
            what = ("no foothold of it can be labelled" if travel < 2 * border_margin
                    else "few footholds of it can be labelled")
            out.append(f"interval frames {a}-{b - 1} ({name}) covers {travel:.2f} m of travel, less than "
                       f"{min_travel_m:g} m: with a border margin of {border_margin:g} m {what}")
    return out


def border_distance(frames: np.ndarray, positions: np.ndarray, frame_class: np.ndarray) -> np.ndarray:
    """Travelled distance (m, along the base trajectory) from each frame to the nearest class change.

    Args:
        frames: ``(P,)`` frame indices (-1 = none: distance 0).
        positions: ``(N, 3)`` base positions.
        frame_class: ``(N,)`` per-frame class.

    Returns:
        ``(P,)`` metres (``inf`` when the run has no class change).
    """
    fc = np.asarray(frame_class)
    s = np.concatenate([[0.0], np.cumsum(np.linalg.norm(np.diff(np.asarray(positions, float), axis=0), axis=1))])
    change = np.flatnonzero(fc[1:] != fc[:-1]) + 1  # first frame of each new class (incl. the first label)
    f = np.asarray(frames, np.int64)
    out = np.full(f.shape, np.inf)
    if change.size:
        sc = s[change]
        sf = s[np.maximum(f, 0)]
        i = np.clip(np.searchsorted(sc, sf), 1, sc.size) - 1
        d = np.abs(sf - sc[i])
        j = np.minimum(i + 1, sc.size - 1)
        out = np.minimum(d, np.abs(sf - sc[j]))
    out[f < 0] = 0.0
    return out


# ---------------------------------------------------------------- map
def label_map_grid(centers_xy: np.ndarray, resolution: float, margin: float) -> Heightmap:
    """An empty world grid (``elevation`` NaN, ``label`` 0) covering points plus a margin."""
    xy = np.asarray(centers_xy, float).reshape(-1, 2)
    if xy.size == 0:
        lo, hi = np.zeros(2), np.zeros(2)
    else:
        lo, hi = xy.min(0), xy.max(0)
    lo, hi = lo - margin, hi + margin
    shape = tuple(int(v) for v in np.maximum(np.ceil((hi - lo) / resolution), 1))
    center = (lo + np.array(shape) * resolution / 2)
    hm = Heightmap.unknown(shape, resolution, (float(center[0]), float(center[1])), "map")
    hm.layers["label"] = np.zeros(shape, np.uint8)
    return hm


def rasterise_footprints(hm: Heightmap, centers_xy: np.ndarray, class_id: np.ndarray, radius: float,
                         order: np.ndarray | None = None) -> Heightmap:
    """Give the cells under each footprint (centre within ``radius``, or containing the foothold)
    the foothold's class; later footholds (in ``order``) overwrite earlier ones.

    Args:
        hm: the grid; its ``label`` layer (uint8) is modified in place.
        centers_xy: ``(P, 2)`` world positions; class_id: ``(P,)``.
    """
    lab = hm.layers.setdefault("label", np.zeros(hm.shape, np.uint8))
    xy = np.asarray(centers_xy, float).reshape(-1, 2)
    cls = np.asarray(class_id)
    if order is not None:
        xy, cls = xy[order], cls[order]
    if xy.shape[0] == 0:
        return hm
    H, W = hm.shape
    res = hm.resolution
    u = hm.world_to_uv(xy)  # (P, 2) continuous indices, cell centres on integers
    n = int(np.ceil(radius / res)) + 1
    off = np.arange(-n, n + 1)
    oi, oj = np.meshgrid(off, off, indexing="ij")
    base = np.floor(u + 0.5).astype(np.int64)  # containing cell
    ci = base[:, 0, None] + oi.ravel()[None]  # (P, O)
    cj = base[:, 1, None] + oj.ravel()[None]
    d2 = ((ci - u[:, 0, None]) ** 2 + (cj - u[:, 1, None]) ** 2) * res * res
    inside = (d2 <= radius * radius) | ((oi.ravel() == 0) & (oj.ravel() == 0))[None]
    inside &= (ci >= 0) & (ci < H) & (cj >= 0) & (cj < W)
    p, o = np.nonzero(inside)  # row-major: footholds in order, so later ones are written last
    lab[ci[p, o], cj[p, o]] = cls[p]
    return hm


# ---------------------------------------------------------------- session driver
def transitions_at_truth(reader) -> list[Transition]:
    """Transitions placed at the simulator's true change times (from ``frame_truth_class``),
    in the truth's class ids."""
    from .transitions import transitions_from_frame_classes

    truth = reader.frame_truth_class()
    if truth is None:
        raise LabelError(f"session {reader.name!r}: expected truth/frame_class (a simulated run), found none")
    truth = np.asarray(truth, np.int64)
    first = np.flatnonzero(truth > 0)
    if first.size:
        truth = truth.copy()
        # carry the last known class over unknown frames so the transitions leave no gap
        idx = np.where(truth > 0, np.arange(truth.size), 0)
        np.maximum.accumulate(idx, out=idx)
        truth[first[0]:] = truth[idx[first[0]:]]
    return transitions_from_frame_classes(truth, np.asarray(reader.timestamps))


def _progress_bar(total: int, enabled: bool):
    if not enabled:
        return None
    try:
        from tqdm import tqdm

        return tqdm(total=total, desc="propagating labels", unit="img", file=sys.stderr, leave=False)
    except ImportError:  # pragma: no cover
        return None


def _camera_T(reader, camera: str, cam) -> np.ndarray:
    """Per-image ``(M, 4, 4)`` T_base_camera when the session records them, else the camera's ``(4, 4)``."""
    from terrainstudio.sessions import format as F

    p = Path(reader.path) / F.camera_array_specs(camera)["T_base_camera"].path
    if p.exists():
        return np.load(p, mmap_mode="r")
    return np.asarray(cam.T_base_camera, float)


#: The default vocabulary's names (labels/migrations.py), used when propagate() gets no class names.
DEFAULT_CLASS_NAMES = {1: "asphalt", 2: "path", 3: "grass", 4: "dirt", 5: "sand"}


def propagate(
    reader,
    transitions: Sequence[Transition],
    cfg: PropagationConfig | None = None,
    out_dir: str | Path | None = None,
    progress: bool | Callable[[float, str], None] = True,
    compare_truth: bool = False,
    class_lut: np.ndarray | None = None,
    footholds: Footholds | None = None,
    class_names: dict | Sequence[str] | None = None,
) -> PropagationResult:
    """Propagate transitions over a session: per-frame classes, image masks, world label map.

    Args:
        reader: a :class:`~terrainstudio.sessions.SessionReader`.
        transitions: the session's transitions (class ids of the vocabulary, or of the truth).
        out_dir: write ``frame_class.npy``, ``footholds.npz``, ``label_map.npz``,
            ``masks/<camera>/<m:06d>.png`` and ``report.json`` there (None: nothing written).
        progress: True = tqdm bar on stderr; a callable gets ``(fraction, message)``.
        compare_truth: count per image how many labelled pixels agree with ``truth_image_class``.
        class_lut: ``(256,)`` map from label ids to truth ids for the comparison (identity if None).
        footholds: use these instead of :func:`footholds_for_session` (tests, custom contacts).
        class_names: id -> name of the transitions' classes (a dict, or a list indexed by id such
            as ``reader.truth_class_names`` for truth transitions); names select the vegetation
            heights of ``cfg.canopy_m``. Default: the default vocabulary (1 asphalt .. 5 sand).
    """
    t0 = time.perf_counter()
    cfg = cfg or PropagationConfig()
    N = int(reader.n_frames)
    fc = frame_classes(transitions, N)
    if class_names is None:
        names = dict(DEFAULT_CLASS_NAMES)
    elif isinstance(class_names, dict):
        names = {int(k): str(v) for k, v in class_names.items()}
    else:
        names = {i: str(v) for i, v in enumerate(class_names)}
    canopy = np.zeros(256)
    for k, v in names.items():
        if 0 <= k < 256:
            canopy[k] = float(cfg.canopy_m.get(v, 0.0))
    poses = np.asarray(reader.poses, float)
    if footholds is not None:
        feet, feet_all, reason = footholds, footholds, np.zeros(len(footholds), np.int8)
    else:
        feet_all, reason = foothold_selection(reader, fc, cfg)
        feet = feet_all.select(reason == 0)
    if cfg.write_index_masks and len(feet) > 65535:
        raise ValueError(f"write_index_masks: at most 65,535 footholds fit a 16-bit index mask, found {len(feet)}")
    out = Path(out_dir) if out_dir is not None else None
    if out is not None:
        out.mkdir(parents=True, exist_ok=True)
        np.save(out / "frame_class.npy", fc)
        np.savez(out / "footholds.npz", center=feet.center, frame=feet.frame, class_id=feet.class_id, source=feet.source)

    cams = [c for c in reader.cameras if cfg.cameras is None or c in cfg.cameras]
    if cfg.cameras is not None:
        missing = sorted(set(cfg.cameras) - set(reader.cameras))
        if missing:
            raise ValueError(f"cameras: expected names among {reader.cameras}, found {missing}")
    per_cam = [(c, np.asarray(reader.camera_frames(c), np.int64)) for c in cams]
    total = int(sum(f.size for _, f in per_cam))
    bar = _progress_bar(total, progress is True)
    cb = progress if callable(progress) else None
    lut = np.arange(256, dtype=np.uint8) if class_lut is None else np.asarray(class_lut, np.uint8)
    stats: list[ImageLabelStats] = []
    counts = {k: np.zeros(len(feet), np.int64) for k in ("in_view", "drawn", "occluded", "unknown_depth")}
    pool = ThreadPoolExecutor(max_workers=max(1, cfg.io_threads), thread_name_prefix="labels-io")
    writes: list = []
    try:
        _propagate_cameras(reader, cfg, per_cam, feet, poses, out, pool, writes, stats, bar, cb, total,
                           compare_truth, lut, canopy, counts)
        for f in writes:
            if not f.result():
                raise OSError("mask PNG could not be written (cv2.imwrite returned False)")
    finally:
        pool.shutdown(wait=True)
    if bar is not None:
        bar.close()
    hm = label_map_grid(feet.center[:, :2], cfg.map_resolution, cfg.map_margin)
    rasterise_footprints(hm, feet.center[:, :2], feet.class_id, cfg.radius)
    report = _report(feet_all, reason, feet, counts, stats, names, bool(per_cam))
    warnings = short_interval_warnings(fc, poses[:, :3], cfg.short_interval_m, cfg.border_margin, names)
    for k, row in report.items():
        if row["footholds"] and not row["kept"] and per_cam:
            why = max(DROP_REASONS, key=lambda r: row[r])
            warnings.append(f"class {row['name']}: none of its {row['footholds']} footholds was labelled in an image "
                            f"(most dropped: {why}, {row[why]})")
    if out is not None:
        import json

        np.savez(out / "label_map.npz", label=hm.layers["label"], resolution=hm.resolution, center=np.array(hm.center))
        (out / "report.json").write_text(json.dumps({"classes": report, "warnings": warnings}, indent=1))
    return PropagationResult(fc, feet, stats, hm, out, time.perf_counter() - t0, report, warnings)


def _report(feet_all, reason, feet, counts, stats, names, has_images) -> dict:
    """Per-class foothold report (see :class:`PropagationResult`)."""
    rows: dict[str, dict] = {}
    cls_all = np.asarray(feet_all.class_id, np.int64)
    kept_cls = np.asarray(feet.class_id, np.int64)
    for k in sorted(set(cls_all.tolist()) | set(kept_cls.tolist())):
        sel_all = cls_all == k
        sel = kept_cls == k
        drawn = counts["drawn"][sel] > 0
        in_view = counts["in_view"][sel] > 0
        only_unknown = in_view & ~drawn & (counts["unknown_depth"][sel] >= counts["in_view"][sel])
        rows[str(k)] = {
            "name": names.get(k, "unlabelled" if k == 0 else f"class {k}"),
            "footholds": int(sel_all.sum()) if k != 0 else int(sel_all.sum()),
            "kept": int(drawn.sum()) if has_images else int(sel.sum()),
            "unlabelled": int((sel_all & (reason == 1)).sum()),
            "border_margin": int((sel_all & (reason == 2)).sum()),
            "out_of_view": int((~in_view).sum()) if has_images else 0,
            "unknown_depth": int(only_unknown.sum()),
            "occluded": int((in_view & ~drawn & ~only_unknown).sum()),
            "pairs_in_view": int(counts["in_view"][sel].sum()),
            "pairs_drawn": int(counts["drawn"][sel].sum()),
            "pairs_occluded": int(counts["occluded"][sel].sum()),
            "pairs_unknown_depth": int(counts["unknown_depth"][sel].sum()),
        }
    pix: dict[int, int] = {}
    for st in stats:
        for k, v in (st.class_pixels or {}).items():
            pix[k] = pix.get(k, 0) + v
    for k, row in rows.items():
        row["pixels"] = int(pix.get(int(k), 0))
    return rows


def _propagate_cameras(reader, cfg, per_cam, feet, poses, out, pool, writes, stats, bar, cb, total,
                       compare_truth, lut, canopy, counts) -> None:
    """The per-camera, per-batch loop of :func:`propagate` (projection vectorised per batch)."""
    import cv2

    done = 0
    pts = circle_points(feet.center, feet.axis_x, feet.axis_y, cfg.radius)  # (P, 3, 3)
    normal = np.cross(feet.axis_x, feet.axis_y)
    foot_canopy = canopy[np.asarray(feet.class_id, np.int64)]
    for cam_name, frames in per_cam:
        cam = reader.camera(cam_name)
        K, w, h = np.asarray(cam.K, float), int(cam.width), int(cam.height)
        T_bc = _camera_T(reader, cam_name, cam)
        if out is not None and cfg.write_masks:
            (out / MASK_DIR / cam_name).mkdir(parents=True, exist_ok=True)
        if out is not None and cfg.write_index_masks:
            (out / INDEX_DIR / cam_name).mkdir(parents=True, exist_ok=True)
        want_depth = cfg.use_depth and bool(getattr(cam, "has_depth", True))
        depth_next = _submit_depth(pool, reader, cam_name, np.arange(min(cfg.batch_images, frames.size))) if want_depth else None
        for s in range(0, frames.size, cfg.batch_images):
            ms = np.arange(s, min(s + cfg.batch_images, frames.size))
            T_cw = camera_from_world(poses[frames[ms]], T_bc[ms] if T_bc.ndim == 3 else T_bc)
            # centres of all footholds in all images of the batch first; circumference points only
            # for the candidates (cheap pre-filter, same result)
            uv_c, z_c = project_points(pts[:, 0], T_cw, K)  # (B, P, 2), (B, P)
            cand = (z_c > cfg.min_depth) & (z_c <= cfg.max_depth)
            cand &= (uv_c[..., 0] >= -0.5) & (uv_c[..., 0] < w - 0.5) & (uv_c[..., 1] >= -0.5) & (uv_c[..., 1] < h - 0.5)
            depth = _collect_depth(depth_next, h, w) if depth_next is not None else None
            # prefetch the next batch's depth images (PNG decoding releases the GIL)
            nxt = np.arange(s + cfg.batch_images, min(s + 2 * cfg.batch_images, frames.size))
            depth_next = _submit_depth(pool, reader, cam_name, nxt) if (want_depth and nxt.size) else None
            b_idx, p_idx = np.nonzero(cand)
            uv3, z3 = _project_pairs(pts, T_cw, K, b_idx, p_idx)  # (E, 3, 2), (E, 3)
            if cfg.exact_ellipse:
                R = T_cw[b_idx, :3, :3]
                cc = _cam_points(T_cw, feet.center, b_idx, p_idx)
                ex = np.einsum("eij,ej->ei", R, feet.axis_x[p_idx])
                ey = np.einsum("eij,ej->ei", R, feet.axis_y[p_idx])
                center, axes, angle, front = ellipse_from_circle(cc, ex, ey, cfg.radius, K)
                front &= cc[:, 2] - cfg.radius * np.hypot(ex[:, 2], ey[:, 2]) > cfg.min_depth  # whole circle in front
                vis = front & visible(uv3[None], z3[None], w, h, cfg)[0]
            else:
                vis = visible(uv3[None], z3[None], w, h, cfg)[0]
                center, axes, angle = ellipse_from_points(uv3)
            np.add.at(counts["in_view"], p_idx[vis], 1)
            if depth is not None and cfg.use_depth and vis.any():
                e = np.flatnonzero(vis)
                n_cam = np.einsum("eij,ej->ei", T_cw[b_idx[e], :3, :3], normal[p_idx[e]])
                free, known = _occlusion_test(uv3[e, 0], z3[e, 0], depth, b_idx[e], w, h, cfg,
                                              cam_points=_cam_points(T_cw, feet.center, b_idx[e], p_idx[e]),
                                              normal_cam=n_cam, canopy=foot_canopy[p_idx[e]])
                np.add.at(counts["unknown_depth"], p_idx[e[~known]], 1)
                np.add.at(counts["occluded"], p_idx[e[known & ~free]], 1)
                ok = np.where(known, free, cfg.unknown_depth_visible)
                vis[e[~ok]] = False
            np.add.at(counts["drawn"], p_idx[vis], 1)
            b_idx, p_idx, z3 = b_idx[vis], p_idx[vis], z3[vis]
            center, axes, angle = center[vis], axes[vis], angle[vis]
            for bi, m in enumerate(ms.tolist()):
                sel = b_idx == bi
                mask = np.zeros((h, w), np.uint8)
                draw_ellipses(mask, center[sel], axes[sel], angle[sel], feet.class_id[p_idx[sel]], z3[sel, 0])
                unknown = None
                if depth is not None and cfg.clear_unknown_depth:
                    dm = depth[bi]
                    unknown = ~(np.isfinite(dm) & (dm > 0))
                    mask[unknown] = 0
                if out is not None and cfg.write_index_masks:
                    imask = np.zeros((h, w), np.uint16)
                    draw_ellipses(imask, center[sel], axes[sel], angle[sel], p_idx[sel] + 1, z3[sel, 0])
                    if unknown is not None:
                        imask[unknown] = 0
                    writes.append(pool.submit(cv2.imwrite, str(out / INDEX_DIR / cam_name / f"{m:06d}.png"), imask,
                                              [cv2.IMWRITE_PNG_COMPRESSION, 1]))
                n_lab = int(np.count_nonzero(mask))
                n_agree = None
                if compare_truth:
                    truth = reader.truth_image_class(cam_name, m)
                    if truth is not None:
                        lm = lut[mask]
                        n_agree = int(np.count_nonzero((mask > 0) & (lm == np.asarray(truth))))
                if out is not None and cfg.write_masks:
                    while len(writes) > 4 * cfg.batch_images:  # bound the masks waiting to be written
                        if not writes.pop(0).result():
                            raise OSError("mask PNG could not be written (cv2.imwrite returned False)")
                    writes.append(pool.submit(cv2.imwrite, str(out / MASK_DIR / cam_name / f"{m:06d}.png"), mask,
                                              [cv2.IMWRITE_PNG_COMPRESSION, 1]))
                hist = np.bincount(mask.ravel(), minlength=256) if n_lab else None
                cp = {int(k): int(hist[k]) for k in np.flatnonzero(hist[1:]) + 1} if hist is not None else {}
                stats.append(ImageLabelStats(cam_name, m, int(frames[m]), int(sel.sum()), n_lab, n_agree, cp))
            done += ms.size
            if bar is not None:
                bar.update(ms.size)
            if cb is not None:
                cb(done / max(total, 1), f"{cam_name}: {done}/{total} images")


def _cam_points(T_cw: np.ndarray, center: np.ndarray, b_idx: np.ndarray, p_idx: np.ndarray) -> np.ndarray:
    return np.einsum("eij,ej->ei", T_cw[b_idx, :3, :3], center[p_idx]) + T_cw[b_idx, :3, 3]


def _project_pairs(pts: np.ndarray, T_cw: np.ndarray, K: np.ndarray, b_idx: np.ndarray, p_idx: np.ndarray):
    """Project circle points of (image, foothold) pairs: ``pts (P, 3, 3)``, pairs ``(E,)`` -> ``uv (E, 3, 2)``, ``z (E, 3)``."""
    R = T_cw[b_idx, :3, :3]  # (E, 3, 3)
    t = T_cw[b_idx, :3, 3]
    cam = np.einsum("eij,esj->esi", R, pts[p_idx]) + t[:, None, :]
    xh = np.einsum("ij,esj->esi", K, cam)
    z = cam[..., 2]
    uv = xh[..., :2] / np.where(np.abs(xh[..., 2:3]) > 1e-12, xh[..., 2:3], 1e-12)
    return uv, z


def _occlusion_test(uv_c: np.ndarray, z_c: np.ndarray, depth: np.ndarray, b_idx: np.ndarray, w: int, h: int,
                    cfg: PropagationConfig, cam_points: np.ndarray | None = None, normal_cam: np.ndarray | None = None,
                    canopy: np.ndarray | None = None) -> tuple[np.ndarray, np.ndarray]:
    """``(free, known)`` per pair: the depth at the foothold's pixel is known, and does not occlude it.

    Not occluded when ``z <= d + occlusion_tol + occlusion_rel d`` (depth rule) or, given the
    foothold's camera-frame position ``cam_points`` and ground normal ``normal_cam``, when the
    surface seen at depth ``d`` lies at most ``height_tol + canopy`` above the ground plane
    (height rule: ``(1 - d / z) H`` with ``H = -n . p`` the camera's height above the plane).
    """
    ui = np.clip(np.floor(uv_c[:, 0] + 0.5).astype(np.int64), 0, w - 1)  # pixel i is centred on i
    vi = np.clip(np.floor(uv_c[:, 1] + 0.5).astype(np.int64), 0, h - 1)
    d = depth[b_idx, vi, ui].astype(np.float64)
    known = np.isfinite(d) & (d > 0)
    dd = np.where(known, d, 0.0)
    free = z_c <= dd + cfg.occlusion_tol + cfg.occlusion_rel * dd
    if cam_points is not None and normal_cam is not None:
        H = np.maximum(-np.sum(normal_cam * cam_points, axis=1), 0.0)  # camera height above the plane
        seen_height = (1.0 - dd / np.maximum(z_c, 1e-9)) * H
        allow = cfg.height_tol + (np.zeros_like(z_c) if canopy is None else np.asarray(canopy, float))
        free |= seen_height <= allow
    return free, known


def _not_occluded(uv_c: np.ndarray, z_c: np.ndarray, depth: np.ndarray, b_idx: np.ndarray, w: int, h: int,
                  cfg: PropagationConfig) -> np.ndarray:
    """Depth rule only (no ground plane known): see :func:`_occlusion_test`."""
    free, known = _occlusion_test(uv_c, z_c, depth, b_idx, w, h, cfg)
    return np.where(known, free, cfg.unknown_depth_visible)


def _read_depth(reader, camera: str, m: int) -> np.ndarray | None:
    try:
        return reader.depth(camera, m)
    except (FileNotFoundError, KeyError, LookupError):
        return None


def _submit_depth(pool, reader, camera: str, ms: np.ndarray) -> list:
    return [pool.submit(_read_depth, reader, camera, m) for m in ms.tolist()]


def _collect_depth(futures: list, h: int, w: int) -> np.ndarray | None:
    """Stack prefetched depth images ``(B, h, w)`` float32 (NaN where unknown); None without depth."""
    maps = [f.result() for f in futures]
    if all(d is None for d in maps):
        return None
    out = np.empty((len(maps), h, w), np.float32)
    for i, d in enumerate(maps):
        out[i] = np.nan if d is None else d
    return out
