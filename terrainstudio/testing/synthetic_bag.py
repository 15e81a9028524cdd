"""Write synthetic ROS1 / ROS2 / MCAP recordings with the ``rosbags`` writers, with known truth.

Used by the round-trip tests and the import benchmark. The robot drives a gentle curve over a
tilted plane ``z = slope * x``; a lidar (mounted by ``/tf_static``) sees the ground; an IMU is
mounted rotated (also in ``/tf_static``); a camera publishes ``Image`` + ``CameraInfo``, a second one
``CompressedImage`` (PNG, lossless); joint states are published for two flipper joints.

    >>> truth = write_synthetic_bag(tmp / "run.bag", "ros1")          # doctest: +SKIP
"""

from __future__ import annotations

from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from terrainstudio.core.rotations import rpy_to_matrix, rpy_to_quat_xyzw

from terrainstudio.sessions.importers.geometry import invert, transform_from_pose

__all__ = ["SyntheticBagTruth", "write_synthetic_bag", "T_BASE_LIDAR", "IMU_MOUNT_RPY"]

T_BASE_LIDAR = (0.2, 0.0, 0.5, 0.0, 0.0, 0.3)
CAMERA_POSE = (0.3, 0.0, 0.4, -np.pi / 2, 0.0, -np.pi / 2)  # optical frame looking along base_link x
DEPTH_CAMERA_POSE = (0.3, 0.05, 0.4, -np.pi / 2, 0.0, -np.pi / 2)  # "separate" depth camera: 5 cm left  # x, y, z, roll, pitch, yaw of the lidar in base_link
IMU_MOUNT_RPY = (np.pi / 2, 0.0, -np.pi / 2)  # like the Husky bag: +90 deg about x, -90 deg about z
T0_NS = 1_700_000_000_000_000_000


@dataclass
class SyntheticBagTruth:
    """What was written (frame = odometry message). The IMU's specific force includes the robot's
    forward and centripetal accelerations."""

    path: Path
    t_ns: np.ndarray  # (N,) odometry stamps
    poses: np.ndarray  # (N, 6)
    twist: np.ndarray  # (N, 3) vx, vy, wz
    imu_t: np.ndarray  # (M,)
    imu_base: np.ndarray  # (M, 6) acc + gyro in base_link
    cloud_t: np.ndarray  # (S,)
    clouds_sensor: list = field(default_factory=list)  # (P, 4) in the lidar frame
    image_t: np.ndarray = None
    images: list = field(default_factory=list)  # (h, w, 3) uint8 of camera "front"
    compressed: list = field(default_factory=list)  # of camera "rear"
    K: np.ndarray = None
    joint_t: np.ndarray = None
    joints: np.ndarray = None  # (N, 2)
    joint_names: tuple = ("flipper_front_left", "flipper_front_right")
    slope: float = 0.1
    depth_front: list = field(default_factory=list)  # (h, w) float32 true z-depth [m] of camera "front", NaN: no ground
    depth_written: list = field(default_factory=list)  # (h', w') float32 depth as published (the depth camera's)
    K_depth: np.ndarray = None
    odom_poses: np.ndarray = None  # (N, 6) what the odometry published (= poses unless odom_yaw_scale)
    gps_t: np.ndarray = None  # (G,) NavSatFix stamps
    gps_fix: np.ndarray = None  # (G, 3) lat, lon [deg], alt [m]


def _stamp(store, t_ns: int):
    return store.types["builtin_interfaces/msg/Time"](sec=int(t_ns // 1_000_000_000), nanosec=int(t_ns % 1_000_000_000))


def _header(store, t_ns: int, frame: str, ros1: bool):
    H = store.types["std_msgs/msg/Header"]
    return H(seq=0, stamp=_stamp(store, t_ns), frame_id=frame) if ros1 else H(stamp=_stamp(store, t_ns), frame_id=frame)


def _vec(store, v):
    return store.types["geometry_msgs/msg/Vector3"](x=float(v[0]), y=float(v[1]), z=float(v[2]))


def _quat(store, q):
    return store.types["geometry_msgs/msg/Quaternion"](x=float(q[0]), y=float(q[1]), z=float(q[2]), w=float(q[3]))


def _tf_stamped(store, t_ns, parent, child, pose, ros1):
    T = store.types
    q = rpy_to_quat_xyzw(pose[3], pose[4], pose[5])
    return T["geometry_msgs/msg/TransformStamped"](
        header=_header(store, t_ns, parent, ros1),
        child_frame_id=child,
        transform=T["geometry_msgs/msg/Transform"](translation=_vec(store, pose[:3]), rotation=_quat(store, q)),
    )


def _cloud_msg(store, t_ns, frame, pts: np.ndarray, ros1: bool, fields=("x", "y", "z", "intensity")):
    T = store.types
    PF = T["sensor_msgs/msg/PointField"]
    # x, y, z, intensity float32 with 4 bytes of padding: point_step 20 (exercises offsets)
    flds = [PF(name=n, offset=4 * i, datatype=7, count=1) for i, n in enumerate(fields)]
    rec = np.zeros(len(pts), np.dtype({"names": ["a", "b", "c", "d"], "formats": ["<f4"] * 4, "offsets": [0, 4, 8, 12], "itemsize": 20}))
    rec["a"], rec["b"], rec["c"], rec["d"] = pts[:, 0], pts[:, 1], pts[:, 2], pts[:, 3]
    data = np.frombuffer(rec.tobytes(), np.uint8)
    return T["sensor_msgs/msg/PointCloud2"](
        header=_header(store, t_ns, frame, ros1), height=1, width=len(pts), fields=flds, is_bigendian=False,
        point_step=20, row_step=20 * len(pts), data=data, is_dense=True,
    )


def _ground_depth(T_wc: np.ndarray, K: np.ndarray, size: tuple[int, int], slope: float, max_depth: float = 20.0) -> np.ndarray:
    """``(h, w)`` float32 z-depth of the plane ``z = slope x`` seen by a pinhole camera at ``T_wc``
    (optical frame -> world); NaN where the ray misses it (sky) or beyond ``max_depth``."""
    h, w = size
    v, u = np.mgrid[0:h, 0:w].astype(np.float64)
    d_c = np.stack([(u - K[0, 2]) / K[0, 0], (v - K[1, 2]) / K[1, 1], np.ones_like(u)], -1)
    d_w = d_c @ T_wc[:3, :3].T
    nrm = np.array([-slope, 0.0, 1.0])
    o = T_wc[:3, 3]
    with np.errstate(divide="ignore", invalid="ignore"):
        s = -(nrm @ o) / (d_w @ nrm)
    s[~(s > 0) | (s > max_depth)] = np.nan  # along d_c, whose optical z is 1: s is the z-depth
    return s.astype(np.float32)


def _camera_info(store, t_ns: int, frame: str, K: np.ndarray, size: tuple[int, int], ros1: bool):
    """A pinhole ``CameraInfo`` (no distortion) of intrinsics ``K`` for an image of ``size`` (h, w)."""
    T = store.types
    h, w = size
    kw = dict(header=_header(store, t_ns, frame, ros1), height=h, width=w, distortion_model="plumb_bob", binning_x=0, binning_y=0,
              roi=T["sensor_msgs/msg/RegionOfInterest"](x_offset=0, y_offset=0, height=0, width=0, do_rectify=False))
    mats = {"D": np.zeros(5), "K": K.reshape(-1), "R": np.eye(3).reshape(-1), "P": np.c_[K, np.zeros(3)].reshape(-1)}
    kw.update({(k if ros1 else k.lower()): v for k, v in mats.items()})  # ROS1 names D K R P, ROS2 d k r p
    return T["sensor_msgs/msg/CameraInfo"](**kw)


def _depth_msg(store, t_ns: int, frame: str, depth: np.ndarray, kind: str, ros1: bool):
    """A depth image message: Image 16UC1 (mm) / 32FC1 (m), or a compressedDepth CompressedImage."""
    import cv2

    T = store.types
    h, w = depth.shape
    hdr = _header(store, t_ns, frame, ros1)
    if kind == "16UC1":
        mm = np.where(np.isfinite(depth), np.round(np.nan_to_num(depth) * 1000), 0).astype("<u2")
        return T["sensor_msgs/msg/Image"](header=hdr, height=h, width=w, encoding="16UC1", is_bigendian=0, step=2 * w, data=np.frombuffer(mm.tobytes(), np.uint8).copy())
    if kind == "32FC1":
        f = depth.astype("<f4")
        return T["sensor_msgs/msg/Image"](header=hdr, height=h, width=w, encoding="32FC1", is_bigendian=0, step=4 * w, data=np.frombuffer(f.tobytes(), np.uint8).copy())
    if kind == "compressed16":
        mm = np.where(np.isfinite(depth), np.round(np.nan_to_num(depth) * 1000), 0).astype(np.uint16)
        head = np.array([0], "<i4").tobytes() + np.array([0.0, 0.0], "<f4").tobytes()
        ok, buf = cv2.imencode(".png", mm)
        return T["sensor_msgs/msg/CompressedImage"](header=hdr, format="16UC1; compressedDepth png", data=np.frombuffer(head + buf.tobytes(), np.uint8).copy())
    if kind == "compressed32":
        # compressed_depth_image_transport's inverse-depth quantisation (depth_max 10 m, quantisation 100)
        qa = np.float32(100.0 * (100.0 + 1.0))
        qb = np.float32(1.0 - qa / 10.0)
        with np.errstate(invalid="ignore", divide="ignore"):
            q = np.where(np.isfinite(depth) & (depth < 10.0), qa / depth + qb, 0)
        head = np.array([0], "<i4").tobytes() + np.array([qa, qb], "<f4").tobytes()
        ok, buf = cv2.imencode(".png", q.astype(np.uint16))
        return T["sensor_msgs/msg/CompressedImage"](header=hdr, format="32FC1; compressedDepth png", data=np.frombuffer(head + buf.tobytes(), np.uint8).copy())
    raise ValueError(f"depth: expected 16UC1, 32FC1, compressed16 or compressed32, found {kind!r}")


def write_synthetic_bag(
    path,
    fmt: str = "ros1",
    duration_s: float = 4.0,
    odom_hz: float = 20.0,
    imu_hz: float = 50.0,
    cloud_hz: float = 10.0,
    image_hz: float = 5.0,
    cloud_points: int = 2000,
    image_size: tuple[int, int] = (48, 64),
    bad_cloud_fields: bool = False,
    pose_via_tf: bool = False,
    seed: int = 0,
    bumps: float = 0.0,
    depth: str | None = None,
    depth_camera: str = "aligned",
    imu_mount_rpy: tuple | None = None,
    imu_in_tf: bool = True,
    static_s: float = 0.0,
    slope: float = 0.1,
    odom_yaw_scale: float = 1.0,
    imu_frame: str = "imu_link",
    gps_hz: float = 0.0,
    gps_origin: tuple = (50.0770, 14.4378, 250.0),
    gps_map_yaw: float = 0.0,
    zero_points: int = 0,
    gyro_bias: float = 0.0,
    gyro_noise: float = 0.0,
    imu_orientation: bool = True,
) -> SyntheticBagTruth:
    """Write a recording and return what went in.

    Args:
        path: ``.bag`` (fmt ``ros1``), or a folder to create (fmt ``ros2`` = sqlite3 storage,
            ``mcap`` = ROS2 bag folder with MCAP storage).
        bad_cloud_fields: name the cloud fields a, b, c, d (no x / y / z) for the bad-input test.
        pose_via_tf: publish the poses as ``/tf`` odom -> base_link instead of an odometry topic.
        depth: publish depth images with the front camera: ``"16UC1"`` (mm), ``"32FC1"`` (m),
            ``"compressed16"`` / ``"compressed32"`` (compressed_depth_image_transport PNG).
        depth_camera: ``"aligned"`` (``/front/depth/image_raw``, the colour camera's frame and
            size) or ``"separate"`` (``/depth_cam/image_raw``, its own frame 5 cm to the left,
            other intrinsics, its own CameraInfo): the ground plane as seen by that camera.
        imu_mount_rpy: the IMU's mounting (default :data:`IMU_MOUNT_RPY`).
        imu_in_tf: publish the IMU mounting in /tf_static (else the IMU frame is unknown).
        static_s: the robot stands still this long, then speeds up to 1 m/s over 2 s (0: it
            drives at 1 m/s from the start); it turns at 0.1 rad/s per m/s.
        slope: of the ground plane ``z = slope * x``.
        odom_yaw_scale: wheel odometry that slips: its yaw rate is this times the true one, its
            heading and planar path (roll = pitch = 0) integrated from it (the truth, the IMU and
            the lidar stay consistent); ``truth.odom_poses`` holds what it published.
        imu_frame: the IMU messages' frame_id (``"base_link"``: an IMU that claims the body frame).
        gyro_bias, gyro_noise: a constant bias and white noise (std) [rad/s] on the published gyro
            (``truth.imu_base`` keeps the true rates).
        imu_orientation: publish the IMU orientation (else ``orientation_covariance[0] = -1``).
        zero_points: this many (0, 0, 0) points (a driver's padding for missing returns) end each cloud.
        gps_hz: publish ``sensor_msgs/NavSatFix`` on ``/fix`` at this rate (0: none): the true
            position, the odom frame turned by ``gps_map_yaw`` into east-north-up, starting at
            ``gps_origin`` (lat, lon [deg], alt [m]); ``truth.gps_t`` / ``truth.gps_fix`` hold them.
        bumps: amplitude [m] of bumps ``bumps * sin(2 x) * cos(1.5 y)`` added to the plane the lidar
            sees (the robot still drives on the plane), for map-building tests on rough ground.
    """
    import cv2
    from rosbags.typesys import Stores, get_typestore

    ros1 = fmt == "ros1"
    store = get_typestore(Stores.ROS1_NOETIC if ros1 else Stores.ROS2_HUMBLE)
    if "tf2_msgs/msg/TFMessage" not in store.types:  # the ROS1 store lacks tf2_msgs
        from rosbags.typesys import get_types_from_msg

        store.register(get_types_from_msg("geometry_msgs/TransformStamped[] transforms", "tf2_msgs/msg/TFMessage"))
    T = store.types
    rng = np.random.default_rng(seed)
    p = Path(path)
    n = int(round(duration_s * odom_hz))
    t = T0_NS + np.round(np.arange(n) / odom_hz * 1e9).astype(np.int64)
    s = (t - T0_NS) * 1e-9
    speed_of = lambda s_: np.clip((s_ - static_s) / 2.0, 0.0, 1.0) if static_s > 0 else np.ones_like(s_)  # noqa: E731
    accel_of = lambda s_: np.where((s_ > static_s) & (s_ < static_s + 2.0), 0.5, 0.0) if static_s > 0 else np.zeros_like(s_)  # noqa: E731
    speed = speed_of(s)
    yaw = np.cumsum(np.r_[0.0, np.diff(s)] * 0.1 * speed) if static_s > 0 else 0.1 * s  # turning while moving

    def _path(heading):  # midpoint steps: exact on arcs of constant speed and turn rate
        mid = lambda a: np.r_[a[0], 0.5 * (a[1:] + a[:-1])]  # noqa: E731
        step = np.r_[0.0, np.diff(s)] * mid(speed)
        return np.cumsum(step * np.cos(mid(heading))), np.cumsum(step * np.sin(mid(heading)))

    x, y = _path(yaw)
    # robot on the plane z = slope x: pitch from the slope along the heading, roll across it
    pitch = -np.arctan(slope * np.cos(yaw))
    roll = np.arctan(slope * np.sin(yaw) * np.cos(pitch))
    poses = np.column_stack([x, y, slope * x + 0.3, roll, pitch, yaw])
    twist = np.column_stack([speed, np.zeros(n), 0.1 * speed])
    odom_poses = poses
    if odom_yaw_scale != 1.0:
        yaw_o = odom_yaw_scale * yaw
        odom_poses = np.column_stack([*_path(yaw_o), poses[:, 2], np.zeros(n), np.zeros(n), yaw_o])
        twist = twist * [1.0, 1.0, odom_yaw_scale]
    T_wb = transform_from_pose(poses)
    T_bl = transform_from_pose(np.asarray(T_BASE_LIDAR))
    mount = tuple(IMU_MOUNT_RPY if imu_mount_rpy is None else imu_mount_rpy)
    R_bi = rpy_to_matrix(*mount)

    truth = SyntheticBagTruth(path=p, t_ns=t, poses=poses, twist=twist, imu_t=np.zeros(0), imu_base=np.zeros((0, 6)), cloud_t=np.zeros(0), slope=slope, odom_poses=odom_poses)
    msgs: list[tuple[int, str, object]] = []
    # static tf
    tf_static = T["tf2_msgs/msg/TFMessage"](transforms=[
        _tf_stamped(store, int(t[0]), "base_link", "lidar", np.asarray(T_BASE_LIDAR), ros1),
        _tf_stamped(store, int(t[0]), "base_link", "camera_optical", np.array(CAMERA_POSE), ros1),
        _tf_stamped(store, int(t[0]), "base_link", "depth_optical", np.array(DEPTH_CAMERA_POSE), ros1),
    ] + ([_tf_stamped(store, int(t[0]), "base_link", "imu_link", np.r_[0.0, 0.0, 0.1, mount], ros1)] if imu_in_tf else []))
    msgs.append((int(t[0]), "/tf_static", tf_static))
    cov = np.zeros(36)
    for k in range(n):
        if pose_via_tf:
            msgs.append((int(t[k]), "/tf", T["tf2_msgs/msg/TFMessage"](transforms=[_tf_stamped(store, int(t[k]), "odom", "base_link", poses[k], ros1)])))
        else:
            op = odom_poses[k]
            q = rpy_to_quat_xyzw(*op[3:])
            od = T["nav_msgs/msg/Odometry"](
                header=_header(store, int(t[k]), "odom", ros1), child_frame_id="base_link",
                pose=T["geometry_msgs/msg/PoseWithCovariance"](pose=T["geometry_msgs/msg/Pose"](position=T["geometry_msgs/msg/Point"](x=op[0], y=op[1], z=op[2]), orientation=_quat(store, q)), covariance=cov),
                twist=T["geometry_msgs/msg/TwistWithCovariance"](twist=T["geometry_msgs/msg/Twist"](linear=_vec(store, [twist[k, 0], twist[k, 1], 0.0]), angular=_vec(store, [0.0, 0.0, twist[k, 2]])), covariance=cov),
            )
            msgs.append((int(t[k]), "/odom", od))
    # IMU (in its rotated frame): gravity reaction + a small angular rate, orientation = world attitude
    m = int(round(duration_s * imu_hz))
    ti = T0_NS + np.round(np.arange(m) / imu_hz * 1e9).astype(np.int64)
    from terrainstudio.sessions.importers.geometry import interpolate_transforms

    Twi = interpolate_transforms(t, T_wb, ti)
    imu_base = np.zeros((m, 6))
    imu_rng = np.random.default_rng(seed + 1)  # its own stream: the other data stay as without noise
    si = (ti - T0_NS) * 1e-9
    v_i, a_i = speed_of(si), accel_of(si)
    for j in range(m):
        Rwb = Twi[j, :3, :3]
        # specific force: gravity reaction + forward acceleration + centripetal (v * wz)
        acc_b = Rwb.T @ np.array([0.0, 0.0, 9.81]) + np.array([a_i[j], v_i[j] * 0.1 * v_i[j], 0.0])
        gyr_b = np.array([0.0, 0.0, 0.1 * v_i[j]])
        imu_base[j] = np.r_[acc_b, gyr_b]
        Rwi = Rwb @ R_bi
        from terrainstudio.sessions.importers.geometry import _matrix_to_wxyz

        qw = _matrix_to_wxyz(Rwi)
        im = T["sensor_msgs/msg/Imu"](
            header=_header(store, int(ti[j]), imu_frame, ros1),
            orientation=_quat(store, [qw[1], qw[2], qw[3], qw[0]] if imu_orientation else [0.0, 0.0, 0.0, 0.0]),
            orientation_covariance=np.zeros(9) if imu_orientation else np.r_[-1.0, np.zeros(8)],
            angular_velocity=_vec(store, R_bi.T @ (gyr_b + gyro_bias + gyro_noise * imu_rng.standard_normal(3))), angular_velocity_covariance=np.zeros(9),
            linear_acceleration=_vec(store, R_bi.T @ acc_b), linear_acceleration_covariance=np.zeros(9),
        )
        msgs.append((int(ti[j]), "/imu/data", im))
    truth.imu_t, truth.imu_base = ti, imu_base
    # clouds at odometry stamps (every odom_hz / cloud_hz-th), ground points around the robot
    step = max(1, int(round(odom_hz / cloud_hz)))
    cloud_idx = np.arange(0, n, step)
    truth.cloud_t = t[cloud_idx]
    for k in cloud_idx:
        r = rng.uniform(1.0, 8.0, cloud_points)
        a = rng.uniform(-np.pi, np.pi, cloud_points)
        gx = poses[k, 0] + r * np.cos(a)
        gy = poses[k, 1] + r * np.sin(a)
        pw = np.column_stack([gx, gy, slope * gx + bumps * np.sin(2 * gx) * np.cos(1.5 * gy)])
        T_lw = invert(T_wb[k] @ T_bl)
        ps = pw @ T_lw[:3, :3].T + T_lw[:3, 3]
        pts = np.column_stack([ps, rng.uniform(0, 100, cloud_points)]).astype(np.float32)
        if zero_points:
            pts = np.vstack([pts, np.zeros((zero_points, 4), np.float32)])
        truth.clouds_sensor.append(pts)
        fields = ("a", "b", "c", "d") if bad_cloud_fields else ("x", "y", "z", "intensity")
        msgs.append((int(t[k]), "/lidar/points", _cloud_msg(store, int(t[k]), "lidar", pts, ros1, fields)))
    # cameras at odometry stamps
    h, w = image_size
    K = np.array([[50.0, 0, w / 2], [0, 50.0, h / 2], [0, 0, 1]])
    truth.K = K
    istep = max(1, int(round(odom_hz / image_hz)))
    img_idx = np.arange(0, n, istep)
    truth.image_t = t[img_idx]
    K_d = np.array([[42.0, 0, w / 2 - 1.5], [0, 42.0, h / 2 + 1.0], [0, 0, 1]])
    truth.K_depth = K_d
    depth_topic = "/front/depth/image_raw" if depth_camera == "aligned" else "/depth_cam/image_raw"
    if depth is not None and depth.startswith("compressed"):
        depth_topic += "/compressedDepth"
    for k in img_idx:
        if depth is not None:
            truth.depth_front.append(_ground_depth(T_wb[k] @ transform_from_pose(np.array(CAMERA_POSE)), K, (h, w), slope))
            sep = depth_camera != "aligned"
            d = _ground_depth(T_wb[k] @ transform_from_pose(np.array(DEPTH_CAMERA_POSE)), K_d, (h, w), slope) if sep else truth.depth_front[-1]
            truth.depth_written.append(d)
            frame = "depth_optical" if sep else "camera_optical"
            msgs.append((int(t[k]) + 1_000_000, depth_topic, _depth_msg(store, int(t[k]) + 1_000_000, frame, d, depth, ros1)))
            if sep:
                msgs.append((int(t[k]), "/depth_cam/camera_info", _camera_info(store, int(t[k]), "depth_optical", K_d, (h, w), ros1)))
        rgb = rng.integers(0, 256, (h, w, 3), dtype=np.uint8)
        truth.images.append(rgb)
        im = T["sensor_msgs/msg/Image"](header=_header(store, int(t[k]), "camera_optical", ros1), height=h, width=w, encoding="rgb8", is_bigendian=0, step=3 * w, data=rgb.reshape(-1).copy())
        msgs.append((int(t[k]), "/front/image_raw", im))
        msgs.append((int(t[k]), "/front/camera_info", _camera_info(store, int(t[k]), "camera_optical", K, (h, w), ros1)))
        rgb2 = rng.integers(0, 256, (h, w, 3), dtype=np.uint8)
        truth.compressed.append(rgb2)
        ok, buf = cv2.imencode(".png", rgb2[..., ::-1])
        msgs.append((int(t[k]), "/rear/image_raw/compressed", T["sensor_msgs/msg/CompressedImage"](header=_header(store, int(t[k]), "camera_optical", ros1), format="png", data=buf.reshape(-1))))
    if gps_hz > 0:  # GNSS fixes of the true position (east-north-up = the odom frame turned by gps_map_yaw)
        from terrainstudio.sessions.importers.georef import latlon_to_utm, utm_to_latlon

        tg = T0_NS + np.round(np.arange(int(duration_s * gps_hz)) / gps_hz * 1e9).astype(np.int64)
        P = interpolate_transforms(t, T_wb, tg)[:, :3, 3]
        c, s_ = np.cos(gps_map_yaw), np.sin(gps_map_yaw)
        e0, n0, zone, north = latlon_to_utm(gps_origin[0], gps_origin[1])
        lat, lon = utm_to_latlon(e0 + c * P[:, 0] - s_ * P[:, 1], n0 + s_ * P[:, 0] + c * P[:, 1], zone, north)
        alt = gps_origin[2] + P[:, 2] - P[0, 2]
        truth.gps_t, truth.gps_fix = tg, np.column_stack([lat, lon, alt])
        for k in range(len(tg)):
            fx = T["sensor_msgs/msg/NavSatFix"](header=_header(store, int(tg[k]), "gps", ros1), status=T["sensor_msgs/msg/NavSatStatus"](status=0, service=1),
                                                latitude=float(lat[k]), longitude=float(lon[k]), altitude=float(alt[k]),
                                                position_covariance=np.array([0.0004, 0, 0, 0, 0.0004, 0, 0, 0, 0.0016]), position_covariance_type=2)
            msgs.append((int(tg[k]), "/fix", fx))
    # joints
    truth.joint_t = t
    truth.joints = np.column_stack([0.1 * np.sin(s), -0.2 * np.cos(s)])
    for k in range(n):
        js = T["sensor_msgs/msg/JointState"](header=_header(store, int(t[k]), "", ros1), name=list(truth.joint_names), position=truth.joints[k], velocity=np.zeros(0), effort=np.zeros(0))
        msgs.append((int(t[k]), "/joint_states", js))

    msgs.sort(key=lambda m_: m_[0])
    types = {"/tf_static": "tf2_msgs/msg/TFMessage", "/tf": "tf2_msgs/msg/TFMessage", "/odom": "nav_msgs/msg/Odometry", "/imu/data": "sensor_msgs/msg/Imu",
             "/lidar/points": "sensor_msgs/msg/PointCloud2", "/front/image_raw": "sensor_msgs/msg/Image", "/front/camera_info": "sensor_msgs/msg/CameraInfo",
             "/rear/image_raw/compressed": "sensor_msgs/msg/CompressedImage", "/joint_states": "sensor_msgs/msg/JointState",
             "/depth_cam/camera_info": "sensor_msgs/msg/CameraInfo", "/fix": "sensor_msgs/msg/NavSatFix"}
    if depth is not None:
        types[depth_topic] = "sensor_msgs/msg/CompressedImage" if depth.startswith("compressed") else "sensor_msgs/msg/Image"
    used = sorted({m_[1] for m_ in msgs})
    if ros1:
        from rosbags.rosbag1 import Writer

        with Writer(p) as wr:
            conns = {tp: wr.add_connection(tp, types[tp], typestore=store) for tp in used}
            for tt, tp, msg in msgs:
                wr.write(conns[tp], tt, store.serialize_ros1(msg, types[tp]))
    else:
        from rosbags.rosbag2 import StoragePlugin, Writer

        plugin = StoragePlugin.MCAP if fmt == "mcap" else StoragePlugin.SQLITE3
        with Writer(p, version=9, storage_plugin=plugin) as wr:
            conns = {tp: wr.add_connection(tp, types[tp], typestore=store) for tp in used}
            for tt, tp, msg in msgs:
                wr.write(conns[tp], tt, store.serialize_cdr(msg, types[tp]))
    return truth
