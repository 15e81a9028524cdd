"""Simulated sensors: a rotating 2D lidar, a pinhole RGB-D camera and an IMU.

All are vectorised over rays / pixels / frames and deterministic given a ``numpy`` Generator.

Rotating 2D lidar (a SICK LMS-151 on a roll axis, doc 002): a planar scanner whose scan plane
contains the base_link x axis and rotates about it at ``rotation_hz``. Beam ``theta`` of a line at
roll ``phi`` points along ``d = cos(theta) x + sin(theta) (0, -sin(phi), cos(phi))``, so the lines
sweep the ground on both sides and in front of the robot. Lines are emitted at ``line_rate_hz``;
each frame gets the lines that fall into its time interval and casts them from the frame's pose.
Per-material returns (:mod:`.materials`): rigid = exact + range noise, canopy = from inside the
vegetation (0.1-0.5 m above the support), absorbing = mostly dropped, the rest very noisy.

Pinhole RGB-D camera: pixel ``(u, v)`` (OpenCV convention, centre of pixel 0 at 0) looks along
``K^-1 [u, v, 1]`` in the optical frame (x right, y down, z forward); with that z = 1 direction
open3d's ``t_hit`` *is* the z-depth. Depth is kept where the range lies in ``[min_range,
max_range]`` (else NaN), with depth-dependent noise; absorbing materials drop depth pixels.
RGB is the material colour with a procedural texture and Lambert shading.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from terrainstudio.core import rigid_transform, rpy_to_matrix

from .materials import MATERIALS
from .raycast import WorldScene
from .worlds import World

__all__ = ["LidarConfig", "CameraConfig", "ImuConfig", "simulate_lidar", "render_camera", "simulate_imu",
           "render_cameras", "surface_color", "camera_intrinsics", "lidar_directions"]

_CANOPY = np.array([m.lidar == "canopy" for m in MATERIALS])
_NOISE = np.array([m.noise_m for m in MATERIALS])
_DROPOUT = np.array([m.dropout for m in MATERIALS])
_INTENSITY = np.array([m.intensity for m in MATERIALS])
_COLOR = np.array([m.color for m in MATERIALS], np.float64)
_TEXTURE = np.array([m.texture for m in MATERIALS])
_CANOPY_MIN = np.array([m.canopy_min for m in MATERIALS])
_DEPTH_DROP = np.array([0.7 if m.lidar == "absorbing" else 0.0 for m in MATERIALS])


@dataclass
class LidarConfig:
    """Rotating 2D lidar (defaults: SICK LMS-151, 0.5 deg beams, 270 deg field of view)."""

    beams: int = 541  # beams per scan line
    fov_deg: float = 270.0  # field of view of one line [deg]
    line_rate_hz: float = 40.0  # scan lines per second
    rotation_hz: float = 0.5  # turns of the rotating mount per second
    min_range: float = 0.3  # closer returns are dropped [m]
    max_range: float = 30.0  # no return beyond [m]
    xyz: tuple[float, float, float] = (0.0, 0.0, 0.45)  # sensor origin in base_link [m]

    def __post_init__(self) -> None:
        if self.beams < 2 or self.line_rate_hz <= 0 or not (0 < self.min_range < self.max_range):
            raise ValueError(f"LidarConfig: expected beams >= 2, line_rate_hz > 0, 0 < min_range < max_range, found {self}")


@dataclass
class CameraConfig:
    """Pinhole RGB-D camera on the robot (Orbbec Astra-like depth range 0.4-8 m, doc 004)."""

    width: int = 320  # image width [px]
    height: int = 240  # image height [px]
    fov_deg: float = 70.0  # horizontal field of view [deg]
    rate_hz: float = 1.0  # images per second
    xyz: tuple[float, float, float] = (0.25, 0.0, 0.4)  # optical centre in base_link [m]
    pitch_deg: float = 15.0  # downward pitch at tilt 0 [deg]
    min_range: float = 0.4  # depth below this is unknown (0) [m]
    max_range: float = 8.0  # depth beyond this is unknown (0) [m]
    tilt_range_deg: tuple[float, float] | None = None  # (min, max) extra tilt swept over time (doc 004); None: fixed
    tilt_period_s: float = 8.0  # period of the tilt sweep [s]

    def T_base_camera(self) -> np.ndarray:
        """``(4, 4)`` optical-frame-to-base_link transform at tilt 0 (camera pitched down by ``pitch_deg``)."""
        # optical axes in a forward-looking body frame: z_opt = x_body, x_opt = -y_body, y_opt = -z_body
        R_body_opt = np.array([[0.0, 0.0, 1.0], [-1.0, 0.0, 0.0], [0.0, -1.0, 0.0]])
        return rigid_transform(rpy_to_matrix(0.0, np.radians(self.pitch_deg), 0.0) @ R_body_opt, self.xyz)


@dataclass
class ImuConfig:
    """IMU noise (Xsens MTi-G-like): white noise and constant biases."""

    accel_noise: float = 0.05  # white noise std per sample [m/s^2]
    gyro_noise: float = 0.005  # white noise std per sample [rad/s]
    accel_bias: float = 0.02  # std of the constant per-axis bias drawn per run [m/s^2]
    gyro_bias: float = 0.002  # std of the constant per-axis bias drawn per run [rad/s]


def camera_intrinsics(cfg: CameraConfig) -> np.ndarray:
    """``(3, 3)`` K for the configured horizontal field of view (square pixels)."""
    f = (cfg.width / 2) / np.tan(np.radians(cfg.fov_deg) / 2)
    return np.array([[f, 0.0, (cfg.width - 1) / 2], [0.0, f, (cfg.height - 1) / 2], [0.0, 0.0, 1.0]])


def _appearance(app: dict, scene, p: np.ndarray, seen: np.ndarray, albedo: np.ndarray, shade: np.ndarray, L: np.ndarray):
    """A world's own look (held-out variants, the hold worlds' gym light): worn albedo patches, cast
    and cloud shadows, a diffuse share of the light, light gain / tint."""
    xy = p[:, :2]
    if app.get("worn"):
        # patches of worn, dusty surface (0.6 m and 2.5 m scales), blended towards a grey-brown
        n = 0.5 * _hash01(np.floor(xy / 0.6) @ np.eye(2, 3), (12.9898, 78.233, 0.0)) + \
            0.5 * _hash01(np.floor(xy / 2.5) @ np.eye(2, 3), (39.346, 11.135, 0.0))
        w = np.clip(float(app["worn"]) * (2.0 * n - 0.3), 0, 0.85)[:, None]
        albedo = (1 - w) * albedo + w * np.array([0.52, 0.48, 0.42])
    if app.get("shadows"):
        idx = np.flatnonzero(seen)
        rays = np.empty((idx.size, 6), np.float32)
        rays[:, :3] = p[idx] + 0.03 * L
        rays[:, 3:] = L
        blocked = np.zeros(len(p), bool)
        if idx.size:
            blocked[idx] = np.isfinite(scene.cast_rays(rays)["t"])
        cloud = np.sin(xy[:, 0] * 0.35 + 1.3) * np.sin(xy[:, 1] * 0.28 - 0.4) + 0.5 * np.sin(xy[:, 0] * 0.9 + xy[:, 1] * 0.7)
        dark = blocked | (cloud > 0.55)
        shade = np.where(dark, 0.35 + 0.25 * (shade - 0.35), shade)
    if app.get("diffuse"):  # many lamps (a gym): that fraction of the light comes evenly from all sides
        f = float(app["diffuse"])
        shade = 0.35 + (1 - f) * (shade - 0.35) + f * 0.65 * 0.8  # the even part: as lit at |n . L| = 0.8
    shade = shade * float(app.get("gain", 1.0))
    tint = np.asarray(app.get("tint", (1.0, 1.0, 1.0)), float)
    return np.clip(albedo * tint, 0, 1), shade


def _hash01(p: np.ndarray, k: tuple[float, float, float]) -> np.ndarray:
    s = np.sin(p @ np.asarray(k)) * 43758.5453
    return s - np.floor(s)


def surface_color(points: np.ndarray, material: np.ndarray, override: np.ndarray | None = None) -> np.ndarray:
    """Albedo ``(N, 3)`` in 0..1 of world points ``(N, 3)`` on materials ``(N,)``: base colour x texture.

    ``override``: ``(N, 3)`` per-hit colours (NaN = use the material's), e.g. one colour per hold.
    """
    fine = _hash01(np.floor(points / 0.02), (12.9898, 78.233, 37.719))
    coarse = _hash01(np.floor(points / 0.15), (39.346, 11.135, 83.155))
    tex = (0.6 * fine + 0.4 * coarse) - 0.5
    base = _COLOR[material] / 255.0
    if override is not None:
        base = np.where(np.isfinite(override), override, base)
    col = base * (1.0 + 2.0 * _TEXTURE[material] * tex)[:, None]
    return np.clip(col, 0.0, 1.0)


def lidar_directions(cfg: LidarConfig, line_times: np.ndarray) -> np.ndarray:
    """Beam directions ``(L, beams, 3)`` in base_link of lines emitted at ``line_times (L,)`` seconds."""
    theta = np.radians(np.linspace(-cfg.fov_deg / 2, cfg.fov_deg / 2, cfg.beams))
    phi = 2 * np.pi * cfg.rotation_hz * np.asarray(line_times, float)
    ct, st = np.cos(theta)[None, :], np.sin(theta)[None, :]
    sp, cp = np.sin(phi)[:, None], np.cos(phi)[:, None]
    return np.stack([np.broadcast_to(ct, (len(phi), cfg.beams)), -sp * st, cp * st], -1)


def simulate_lidar(
    scene: WorldScene,
    world: World,
    cfg: LidarConfig,
    t_s: np.ndarray,
    pose: np.ndarray,
    rng: np.random.Generator,
) -> tuple[list[np.ndarray], np.ndarray]:
    """Lidar scans of a whole run, one ray cast for all frames.

    Args:
        t_s: ``(N,)`` frame times in seconds (frame k covers ``[t_k, t_{k+1})``).
        pose: ``(N, 6)`` true poses ``x, y, z, roll, pitch, yaw``.

    Returns:
        ``scans``: N arrays ``(P_k, 4)`` float32 ``[x, y, z, intensity]`` in base_link of frame k;
        ``world_points``: ``(sum P_k, 7)`` float64 ``[x, y, z, frame, r, g, b]`` true world positions
        of the returns, their frame index and the albedo of the surface hit.
    """
    N = len(t_s)
    dt = np.diff(t_s).mean() if N > 1 else 0.1
    line_t = np.arange(0.0, t_s[-1] + dt, 1.0 / cfg.line_rate_hz)
    frame_of_line = np.clip(np.searchsorted(t_s, line_t, side="right") - 1, 0, N - 1)
    dirs_b = lidar_directions(cfg, line_t)  # (L, B, 3)
    R = rpy_to_matrix(pose[:, 3], pose[:, 4], pose[:, 5])  # (N, 3, 3)
    Rl = R[frame_of_line]  # (L, 3, 3)
    dirs_w = np.einsum("lij,lbj->lbi", Rl, dirs_b).reshape(-1, 3)
    origin = pose[frame_of_line, :3] + Rl @ np.asarray(cfg.xyz)  # (L, 3)
    origins = np.repeat(origin, cfg.beams, axis=0)
    ray_frame = np.repeat(frame_of_line, cfg.beams)
    hit = scene.cast(origins, dirs_w)
    t = hit["t"]
    mat = hit["material"].astype(np.int64)
    M = len(t)
    ok = np.isfinite(t)
    # per-material behaviour
    t_noisy = t + rng.normal(0.0, 1.0, M) * _NOISE[mat]
    ok &= rng.random(M) >= _DROPOUT[mat]
    ok &= (t_noisy >= cfg.min_range) & (t_noisy <= cfg.max_range)
    p = origins + dirs_w * np.where(ok, t_noisy, 0.0)[:, None]
    # canopy: the return comes from inside the vegetation, between canopy_min and the canopy top
    canopy_hit = ok & _CANOPY[mat]
    if canopy_hit.any():
        i, j, inside = world.grid.world_to_cell(p[canopy_hit, :2])
        H, W = world.grid.shape
        can = world.grid.layers["canopy"][np.clip(i, 0, H - 1), np.clip(j, 0, W - 1)]
        cmin = _CANOPY_MIN[mat[canopy_hit]]
        depth_in = rng.random(int(canopy_hit.sum())) * np.clip(can - cmin, 0.0, None) * 0.6
        p[canopy_hit, 2] -= depth_in
    normal = hit["normal"].astype(np.float64)
    cosi = np.abs(np.einsum("ij,ij->i", normal, dirs_w))
    intensity = np.clip(_INTENSITY[mat] * (0.5 + 0.5 * cosi) + rng.normal(0, 0.02, M), 0.0, 1.0)
    keep = np.flatnonzero(ok)
    fr = ray_frame[keep]
    pw = p[keep]
    # into base_link of each frame: p_b = R^T (p_w - x)
    pb = np.einsum("nji,nj->ni", R[fr], pw - pose[fr, :3])
    rows = np.concatenate([pb, intensity[keep, None]], -1).astype(np.float32)
    counts = np.bincount(fr, minlength=N)
    scans = np.split(rows, np.cumsum(counts)[:-1])
    color = surface_color(pw, mat[keep], hit["color"][keep])
    world_points = np.concatenate([pw, fr[:, None].astype(np.float64), color], -1)
    return scans, world_points


def render_camera(
    scene: WorldScene,
    cfg: CameraConfig,
    T_world_camera: np.ndarray,
    rng: np.random.Generator,
    light_dir=(0.4, 0.3, 0.85),
) -> dict[str, np.ndarray]:
    """Render one RGB-D image (:func:`render_cameras` with one pose).

    Args:
        T_world_camera: ``(4, 4)`` optical frame -> world.

    Returns:
        dict with ``rgb (h, w, 3) uint8``, ``depth (h, w) float32`` metres (NaN = unknown),
        ``material (h, w) uint8`` and ``hold (h, w) uint8`` (truth per pixel).
    """
    out = render_cameras(scene, cfg, np.asarray(T_world_camera, float)[None], rng, light_dir)
    return {k: v[0] for k, v in out.items()}


def render_cameras(
    scene: WorldScene,
    cfg: CameraConfig,
    T_world_cameras: np.ndarray,
    rng: np.random.Generator,
    light_dir=(0.4, 0.3, 0.85),
    max_rays: int = 640_000,
    appearance: dict | None = None,
) -> dict[str, np.ndarray]:
    """Render M RGB-D images, ray-cast together (one ``cast_rays`` call per chunk of images).

    ``appearance`` (a world's, optional; see :func:`_appearance`): ``light_dir`` (a low sun),
    ``gain`` (overall brightness), ``shadows`` (cast shadows: a second ray from each hit towards
    the light, plus drifting cloud shadows), ``worn`` (0..1: albedo blended with a worn, dusty
    tone in patches), ``diffuse`` (0..1: the share of the light that comes evenly from all sides,
    a gym's many lamps: the shading of the relief shrinks by 1 - share), ``tint`` (RGB multipliers
    of the light).

    The pixel rays ``K^-1 [u, v, 1]`` are computed once; each chunk of about ``max_rays`` rays
    (whole images) is cast in one call and shaded with array operations only. Random draws happen
    chunk by chunk in image order, so the output depends only on the inputs and ``rng``.

    Args:
        T_world_cameras: ``(M, 4, 4)`` optical frame -> world per image.

    Returns:
        dict with ``rgb (M, h, w, 3) uint8``, ``depth (M, h, w) float32`` metres (NaN = unknown),
        ``material (M, h, w) uint8`` and ``hold (M, h, w) uint8`` (truth per pixel).
    """
    T = np.asarray(T_world_cameras, np.float64)
    if T.ndim != 3 or T.shape[1:] != (4, 4):
        raise ValueError(f"T_world_cameras: expected (M, 4, 4), found {T.shape}")
    K = camera_intrinsics(cfg)
    h, w = cfg.height, cfg.width
    P = h * w
    M = len(T)
    uu, vv = np.meshgrid(np.arange(w, dtype=np.float64), np.arange(h, dtype=np.float64))
    d_cam = np.stack([(uu - K[0, 2]) / K[0, 0], (vv - K[1, 2]) / K[1, 1], np.ones_like(uu)], -1).reshape(-1, 3)
    d_norm = np.linalg.norm(d_cam, axis=1).astype(np.float32)  # range = z-depth * |d|
    app = dict(appearance or {})
    L = np.asarray(app.get("light_dir", light_dir), float)
    L = L / np.linalg.norm(L)
    sky = np.array([0.62, 0.75, 0.9])
    out = {
        "rgb": np.empty((M, h, w, 3), np.uint8),
        "depth": np.empty((M, h, w), np.float32),
        "material": np.empty((M, h, w), np.uint8),
        "hold": np.empty((M, h, w), np.uint8),
    }
    d_cam32 = d_cam.astype(np.float32)
    L32 = L.astype(np.float32)
    per = max(1, int(max_rays) // P)
    for a in range(0, M, per):  # chunks of whole images, one ray cast each (bounded memory)
        b = min(a + per, M)
        B = b - a
        rays = np.empty((B, P, 6), np.float32)
        for m in range(B):  # per image (not per pixel): one (P, 3) x (3, 3) product
            rays[m, :, :3] = T[a + m, :3, 3]
            np.matmul(d_cam32, T[a + m, :3, :3].T.astype(np.float32), out=rays[m, :, 3:])
        hit = scene.cast_rays(rays.reshape(-1, 6))
        for m in range(B):  # shading per image: cache-sized arrays
            sl = slice(m * P, (m + 1) * P)
            z = hit["t"][sl]  # z-depth (float32), since d_cam has z = 1
            mat = hit["material"][sl].astype(np.int64)
            seen = np.isfinite(z)
            zf = np.where(seen, z, np.float32(0.0))
            rng_m = zf * d_norm
            valid = seen & (rng_m >= cfg.min_range) & (rng_m <= cfg.max_range)
            depth = zf + rng.standard_normal(P, dtype=np.float32) * (0.0012 + 0.0019 * np.clip(zf - 0.4, 0, None) ** 2)
            valid &= rng.random(P, dtype=np.float32) >= _DEPTH_DROP[mat]
            out["depth"][a + m] = np.where(valid, depth, np.float32(np.nan)).reshape(h, w)
            p = T[a + m, :3, 3] + rays[m, :, 3:] * zf[:, None].astype(np.float64)
            albedo = surface_color(p, mat, hit["color"][sl])
            shade = 0.35 + 0.65 * np.clip(np.abs(hit["normal"][sl] @ L32), 0, 1)
            if app:
                albedo, shade = _appearance(app, scene, p, seen, albedo, shade, L32)
            rgb = np.where(seen[:, None], albedo * shade[:, None], sky)
            rgb += rng.standard_normal(rgb.shape, dtype=np.float32) * np.float32(0.01)
            out["rgb"][a + m] = (np.clip(rgb, 0, 1) * 255 + 0.5).astype(np.uint8).reshape(h, w, 3)
            out["material"][a + m] = np.where(seen, mat, 0).astype(np.uint8).reshape(h, w)
            out["hold"][a + m] = hit["hold"][sl].reshape(h, w)
    return out


def simulate_imu(t_s: np.ndarray, pose: np.ndarray, cfg: ImuConfig, rng: np.random.Generator) -> np.ndarray:
    """IMU readings ``(N, 6)`` ``[ax, ay, az, wx, wy, wz]`` in base_link from true poses ``(N, 6)``.

    The accelerometer measures the specific force ``R^T (a + g e_z)`` (9.81 m/s^2 up at rest);
    the gyro the body rate from ``R_k^T R_{k+1}``; both with a constant bias and white noise.
    """
    N = len(t_s)
    R = rpy_to_matrix(pose[:, 3], pose[:, 4], pose[:, 5])
    if N < 3:
        acc = np.zeros((N, 3))
        omega = np.zeros((N, 3))
    else:
        pos = pose[:, :3]
        vel = np.gradient(pos, t_s, axis=0)
        acc = np.gradient(vel, t_s, axis=0)
        dR = np.einsum("nji,njk->nik", R[:-1], R[1:])  # R_k^T R_{k+1}
        dt = np.diff(t_s)[:, None]
        w = np.stack([dR[:, 2, 1] - dR[:, 1, 2], dR[:, 0, 2] - dR[:, 2, 0], dR[:, 1, 0] - dR[:, 0, 1]], -1) / (2 * dt)
        omega = np.concatenate([w, w[-1:]], 0)
    f_world = acc + np.array([0.0, 0.0, 9.81])
    f_body = np.einsum("nji,nj->ni", R, f_world)
    a_b = rng.normal(0, cfg.accel_bias, 3)
    g_b = rng.normal(0, cfg.gyro_bias, 3)
    f_body = f_body + a_b + rng.normal(0, cfg.accel_noise, (N, 3))
    omega = omega + g_b + rng.normal(0, cfg.gyro_noise, (N, 3))
    return np.concatenate([f_body, omega], -1)
