"""A procedural session for the rerun tests and benchmark, written with the real ``SessionWriter``.

It has everything a recording can show: a trajectory on a smooth hilly terrain with varying
flipper angles, odometry with drift, power and velocity, keyframe maps (sparse input with NaN
holes, ground truth, truth support, truth class), one camera (JPEG RGB, depth, truth class and
hold masks), per-frame truth classes and a world truth map. Everything is computed in closed form
(vectorised), so a 10,000-frame session is quick to write.

Example:
    >>> from terrainstudio.testing.rerun_testdata import write_rerun_test_session  # doctest: +SKIP
    >>> path = write_rerun_test_session(tmp_path, n_frames=60, keyframe_every=10)  # doctest: +SKIP
"""

from __future__ import annotations

from pathlib import Path

import numpy as np

__all__ = ["write_rerun_test_session", "terrain_height"]


def terrain_height(x: np.ndarray, y: np.ndarray) -> np.ndarray:
    """A smooth world terrain ``h(x, y)`` in metres (any matching shapes)."""
    return 0.4 * np.sin(0.3 * x) * np.cos(0.2 * y) + 0.05 * x


def write_rerun_test_session(
    out_dir: str | Path,
    name: str = "rerun_test",
    n_frames: int = 60,
    keyframe_every: int = 10,
    image_every: int = 5,
    map_shape: tuple[int, int] = (64, 64),
    map_resolution: float = 0.1,
    image_size: tuple[int, int] = (64, 48),
    rgb_format: str = "jpg",
    dt: float = 0.1,
    seed: int = 0,
    tilting_camera: bool = False,
) -> Path:
    """Write the session and return its folder."""
    from terrainstudio.core import Heightmap
    from terrainstudio.sessions.writer import SessionWriter

    rng = np.random.default_rng(seed)
    N = int(n_frames)
    t = np.arange(N) * dt
    t_ns = (np.arange(N, dtype=np.int64) * int(round(dt * 1e9))) + 1_700_000_000_000_000_000
    speed = 0.5 + 0.1 * np.sin(0.05 * np.arange(N))
    yaw = 0.3 * np.sin(0.01 * np.arange(N))
    x = np.cumsum(speed * np.cos(yaw) * dt)
    y = np.cumsum(speed * np.sin(yaw) * dt)
    z = terrain_height(x, y) + 0.2
    roll = 0.05 * np.sin(0.07 * np.arange(N))
    pitch = 0.08 * np.cos(0.05 * np.arange(N))
    pose = np.column_stack([x, y, z, roll, pitch, yaw])
    odom = pose.copy()
    odom[:, 0] += 0.01 * t
    odom[:, 1] -= 0.005 * t
    joints = np.column_stack([0.3 * np.sin(0.02 * np.arange(N) + p) for p in range(4)])
    joints[: N // 3] = 0.0  # a stretch with fixed flippers
    velocity = np.column_stack([speed, np.zeros(N), np.gradient(yaw, t) if N > 1 else np.zeros(N)])
    power = 80.0 + 20.0 * np.sin(0.03 * np.arange(N)) + rng.normal(0, 1.0, N)
    classes = ((np.arange(N) // max(N // 4, 1)) % 3 + 1).astype(np.int16)  # 1, 2, 3 (concrete, wood, metal)
    from terrainstudio.sessions.simulate.materials import MATERIAL_NAMES

    H, W = map_shape
    ii = np.arange(H)
    jj = np.arange(W)
    lx = (ii - (H - 1) / 2.0) * map_resolution
    ly = (jj - (W - 1) / 2.0) * map_resolution
    LX, LY = np.meshgrid(lx, ly, indexing="ij")

    with SessionWriter(out_dir, name, robot="tracked_flippers", description="rerun test session", overwrite=True) as w:
        w.set_frames(
            t_ns, pose, odom=odom, joints=joints, joint_names=["flipper_front_left", "flipper_front_right", "flipper_rear_left", "flipper_rear_right"],
            velocity=velocity, power=power,
        )
        for k in range(0, N, keyframe_every):
            c, s = np.cos(yaw[k]), np.sin(yaw[k])
            wx = x[k] + c * LX - s * LY
            wy = y[k] + s * LX + c * LY
            gt = (terrain_height(wx, wy) - z[k]).astype(np.float32)
            sparse = gt.copy()
            sparse[rng.random(gt.shape) < 0.5] = np.nan
            support = gt - 0.02
            tc = np.where(LX > 0, classes[k], 6).astype(np.int16)
            w.add_keyframe(
                k,
                Heightmap({"elevation": sparse}, map_resolution, (0.0, 0.0), "base_link"),
                Heightmap({"elevation": gt}, map_resolution, (0.0, 0.0), "base_link"),
                truth_support=Heightmap({"elevation": support.astype(np.float32)}, map_resolution, (0.0, 0.0), "base_link"),
                truth_class=tc,
            )
        iw, ih = image_size
        K = np.array([[50.0, 0, iw / 2], [0, 50.0, ih / 2], [0, 0, 1]])
        T = np.eye(4)
        T[:3, :3] = np.array([[0, 0, 1], [-1, 0, 0], [0, -1, 0]], float)  # optical -> base_link: looking forward
        T[:3, 3] = [0.3, 0.0, 0.4]
        w.add_camera("front", K, iw, ih, T, depth_scale=0.001, rgb_format=rgb_format)
        uu, vv = np.meshgrid(np.arange(iw), np.arange(ih))
        for k in range(0, N, image_every):
            rgb = np.stack([(uu * 4 + k) % 256, (vv * 5) % 256, np.full_like(uu, (k * 7) % 256)], -1).astype(np.uint8)
            depth = (1.0 + 0.05 * vv + 0.01 * k).astype(np.float32)
            depth[:2, :2] = np.nan
            holds = ((uu // 16) % 4).astype(np.uint8)
            tcls = np.where(vv > ih // 2, classes[k], 6).astype(np.uint8)
            extra = {}
            if tilting_camera:  # doc 004: a camera tilting about its x axis, one transform per image
                a = 0.02 * k
                Rx = np.array([[1, 0, 0], [0, np.cos(a), -np.sin(a)], [0, np.sin(a), np.cos(a)]])
                Tk = T.copy()
                Tk[:3, :3] = T[:3, :3] @ Rx
                extra = {"T_base_camera": Tk, "tilt": float(a)}
            w.add_image("front", k, rgb, depth=depth, truth_holds=holds, truth_class=tcls, **extra)
        w.set_frame_truth_class(classes, MATERIAL_NAMES)
        gx = np.arange(-2.0, float(x.max()) + 14.0, 0.2)
        gy = np.arange(-14.0, 14.0, 0.2)
        GX, GY = np.meshgrid(gx, gy, indexing="ij")
        wsup = terrain_height(GX, GY).astype(np.float32)
        center = (float(gx.mean()), float(gy.mean()))
        wcls = np.where(GY > 0, 6, 4).astype(np.int16)
        w.set_world_truth(Heightmap({"elevation": wsup}, 0.2, center, "map"), wcls, MATERIAL_NAMES)
    return Path(out_dir) / name
