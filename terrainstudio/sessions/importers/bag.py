"""Import ROS1 ``.bag`` files, ROS2 bag folders (``.db3`` / ``.mcap`` storage) and bare ``.mcap`` /
``.db3`` files into sessions, with the ``rosbags`` library (no ROS installation).

Pipeline (docs/IMPORT.md):

1. *Topics* are taken from the config (or found by message type when not given).
2. *Pass 1* reads the small messages (odometry, IMU, tf, camera info, joint states) and makes the
   frame timeline: one frame per pose sample (odometry messages, or the samples of the tf chain
   ``map_frame -> base_frame``), optionally thinned to ``frame_rate_hz``. Roll and pitch come from the
   IMU orientation (rotated by the IMU mounting, from tf or ``imu_mount_rpy``) when the pose source
   is planar (wheel odometry) or when asked.
3. *Pass 2* streams clouds and images into the writer: each is attached to the nearest frame within
   a tolerance; cloud points are moved with the pose *interpolated* at the cloud's stamp and stored
   in base_link at their frame.
4. *Keyframe heightmaps* (doc 000 sec. IV-A) from all the scans: sparse input from the scans up to
   the keyframe, ground truth from all scans (``maps.py``).

The session is written through :class:`~terrainstudio.sessions.SessionWriter`, which writes into a
hidden temporary folder and renames it only after a successful validation: an error or Ctrl-C
anywhere leaves no half-written session.
"""

from __future__ import annotations

import dataclasses
import re
from collections import deque
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Callable

import numpy as np

from terrainstudio.core.rotations import matrix_to_rpy, rpy_to_matrix, wrap_angle

from .errors import ImporterError
from .geometry import (
    OPTICAL_FORWARD,
    interpolate_transforms,
    invert,
    nearest_index,
    pose_from_transform,
    quat_xyzw_to_matrix,
    register_depth,
    transform_from_pose,
    transform_from_xyz_quat,
)
from .clouds import range_filter
from .imu_mount import estimate_imu_mount
from .maps import MapConfig, ScanAccumulator, keyframe_maps, select_keyframes
from .rosmsg import (
    SUPPORTED_TYPES,
    compressed_depth_to_depth,
    compressed_to_rgb,
    depth_to_gray,
    image_to_depth,
    image_to_rgb,
    is_depth_message,
    pointcloud2_to_xyzi,
    stamp_ns,
    strip_frame,
)
from .tf import TfBuffer

__all__ = ["BagImportConfig", "import_bag", "inspect_bag", "open_bag", "bag_format"]

Progress = Callable[[str, int, int], None]

_OPTICAL_FORWARD = OPTICAL_FORWARD  # an optical frame (x right, y down, z forward) looking along base_link +x


@dataclass
class BagImportConfig:
    """What to read from a bag and how (also loadable from a ``topics.yaml``, see docs/IMPORT.md).

    Attributes:
        name: session name (default: the bag's file / folder name).
        robot: robot model name stored in the session (a shipped robot, ``list_robots()``);
            None = chosen from the topic names (``husky`` / ``jackal`` in a topic name: that
            robot, else ``tracked_flippers``), the choice recorded in ``source.robot``.
        cloud_topics, odom_topic, imu_topic, image_topics, camera_info_topics, joint_topic,
            gps_topic (``sensor_msgs/NavSatFix``): topics;
            empty / None = found by message type when ``auto_topics`` (one odometry, one IMU, one
            joint-state topic at most; all clouds and images).
        pose_source: ``"odom"``, ``"tf"``, ``"fused"`` (odometry translation + IMU heading,
            ``fusion.py``) or ``"auto"`` (fused when odometry and an IMU are present, else
            odometry, else tf).
        gps_tolerance_s: a frame's GPS signal is the fix nearest in time within this.
        gps_heading: pose source gps: ``"aligned"`` (the IMU heading turned by its mean
            difference to the GPS course while moving) or ``"imu"`` (as the IMU reports it).
        fusion_tau_s: time constant [s] pulling the integrated gyro heading to the IMU
            orientation's yaw (None: the gyro alone).
        map_frame, base_frame: the tf frames of the world and of the robot body.
        roll_pitch_from: ``"pose"``, ``"imu"`` or ``"auto"`` (IMU when the poses are planar).
        imu_mount_rpy: rotation of the IMU in base_link ``[roll, pitch, yaw]`` rad (``R_base_imu``);
            None = from tf (base_frame -> the IMU's frame_id), else per ``imu_mount``.
        imu_mount: ``"tf"`` (no rotation when neither the config nor tf gives one) or ``"auto"``
            (then estimated from gravity and the robot's accelerations, see ``imu_mount.py``).
        sensor_extrinsics: frame_id or topic -> ``[x, y, z, roll, pitch, yaw]`` of the sensor in
            base_link, for sensors tf does not connect.
        time_source: ``"header"`` (message stamps; bag time when a stamp is zero) or ``"bag"``.
        tolerance_s: nearest-in-time tolerance for IMU and joint samples.
        cloud_tolerance_s, image_tolerance_s: the same for clouds and images.
        frame_rate_hz: thin the frames to at most this rate (None = every pose sample).
        image_every: keep every n-th image of each camera.
        depth_tolerance_s: a colour image takes the depth image nearest in time within this.
        depth_pairs: depth topic -> colour topic it belongs to (``None``: a depth-only camera);
            by default a depth topic pairs with the colour topic of the same frame_id, else the
            only colour topic when there is one colour and one depth topic.
        map: keyframe heightmap settings.
    """

    name: str | None = None
    robot: str | None = None
    cloud_topics: list[str] = field(default_factory=list)
    odom_topic: str | None = None
    imu_topic: str | None = None
    image_topics: list[str] = field(default_factory=list)
    camera_info_topics: list[str] = field(default_factory=list)
    joint_topic: str | None = None
    gps_topic: str | None = None
    gps_tolerance_s: float = 1.0
    gps_heading: str = "aligned"
    auto_topics: bool = True
    pose_source: str = "auto"
    fusion_tau_s: float | None = 2.0
    map_frame: str = "odom"
    base_frame: str = "base_link"
    roll_pitch_from: str = "auto"
    imu_mount_rpy: list[float] | None = None
    imu_mount: str = "tf"
    sensor_extrinsics: dict[str, list[float]] = field(default_factory=dict)
    time_source: str = "header"
    tolerance_s: float = 0.05
    cloud_tolerance_s: float = 0.1
    image_tolerance_s: float = 0.1
    frame_rate_hz: float | None = None
    image_every: int = 1
    depth_tolerance_s: float = 0.05
    depth_pairs: dict[str, str | None] = field(default_factory=dict)
    map: MapConfig = field(default_factory=MapConfig)

    @classmethod
    def from_dict(cls, d: dict, where: str = "config") -> "BagImportConfig":
        """From a mapping like the YAML of docs/IMPORT.md (``topics:`` and ``map:`` sub-sections)."""
        if not isinstance(d, dict):
            raise ImporterError(f"{where}: expected a mapping of settings, found {type(d).__name__}")
        d = dict(d)
        topics = d.pop("topics", None) or {}
        if not isinstance(topics, dict):
            raise ImporterError(f"{where}: topics: expected a mapping role -> topic, found {type(topics).__name__}")
        alias = {"cloud": "cloud_topics", "clouds": "cloud_topics", "odom": "odom_topic", "imu": "imu_topic", "image": "image_topics", "images": "image_topics", "camera_info": "camera_info_topics", "joint": "joint_topic", "joints": "joint_topic", "gps": "gps_topic", "navsat": "gps_topic"}
        for k, v in topics.items():
            if k not in alias:
                raise ImporterError(f"{where}: topics.{k}: expected one of {sorted(alias)}, found an unknown role")
            d[alias[k]] = v
        mp = d.pop("map", None) or {}
        names = {f.name for f in dataclasses.fields(cls)}
        for k in d:
            if k not in names:
                raise ImporterError(f"{where}: {k}: expected one of {sorted(names - {'map'}) + ['topics', 'map']}, found an unknown key")
        for k in ("cloud_topics", "image_topics", "camera_info_topics"):
            if isinstance(d.get(k), str):
                d[k] = [d[k]]
        mnames = {f.name for f in dataclasses.fields(MapConfig)}
        for k in mp:
            if k not in mnames:
                raise ImporterError(f"{where}: map.{k}: expected one of {sorted(mnames - {'extra'})}, found an unknown key")
        if "shape" in mp:
            mp["shape"] = tuple(mp["shape"])
        return cls(**d, map=MapConfig(**mp))

    @classmethod
    def from_yaml(cls, path) -> "BagImportConfig":
        import yaml

        p = Path(path)
        if not p.is_file():
            raise ImporterError(f"{p}: expected a YAML topics config file, found no such file")
        try:
            d = yaml.safe_load(p.read_text()) or {}
        except yaml.YAMLError as exc:
            raise ImporterError(f"{p}: expected valid YAML, found a syntax error: {exc}") from None
        return cls.from_dict(d, str(p))

    def check(self) -> "BagImportConfig":
        for key, allowed in (("pose_source", ("auto", "odom", "tf", "fused", "gps")), ("roll_pitch_from", ("auto", "pose", "imu")), ("time_source", ("header", "bag")), ("imu_mount", ("tf", "auto")), ("gps_heading", ("aligned", "imu"))):
            if getattr(self, key) not in allowed:
                raise ImporterError(f"{key}: expected one of {allowed}, found {getattr(self, key)!r}")
        for key in ("tolerance_s", "cloud_tolerance_s", "image_tolerance_s", "depth_tolerance_s", "gps_tolerance_s"):
            if not (getattr(self, key) > 0):
                raise ImporterError(f"{key}: expected a positive number of seconds, found {getattr(self, key)}")
        if self.imu_mount_rpy is not None and len(self.imu_mount_rpy) != 3:
            raise ImporterError(f"imu_mount_rpy: expected [roll, pitch, yaw] in rad, found {self.imu_mount_rpy}")
        for k, v in self.sensor_extrinsics.items():
            if len(v) != 6:
                raise ImporterError(f"sensor_extrinsics.{k}: expected [x, y, z, roll, pitch, yaw], found {v}")
        if not isinstance(self.depth_pairs, dict) or not all(isinstance(k, str) and (v is None or isinstance(v, str)) for k, v in self.depth_pairs.items()):
            raise ImporterError(f"depth_pairs: expected a mapping depth topic -> colour topic (or null), found {self.depth_pairs!r}")
        if self.robot is not None:
            from terrainstudio.robots import list_robots

            if self.robot not in list_robots():
                raise ImporterError(f"robot: expected a shipped robot {list_robots()}, found {self.robot!r}")
        if int(self.image_every) < 1:
            raise ImporterError(f"image_every: expected an integer >= 1, found {self.image_every}")
        self.map.check()
        return self


# ---------------------------------------------------------------------- opening and inspecting
def bag_format(path: Path) -> str:
    """``"ros1"``, ``"ros2"`` (bag folder), ``"mcap"`` or ``"db3"`` (bare storage file)."""
    if path.is_dir():
        return "ros2"
    suf = path.suffix.lower()
    if suf == ".bag":
        return "ros1"
    if suf in (".mcap", ".db3"):
        return suf[1:]
    raise ImporterError(f"{path}: expected a ROS1 .bag file, a ROS2 bag folder or a .mcap / .db3 file, found suffix {path.suffix!r}")


def open_bag(path):
    """An opened ``rosbags.highlevel.AnyReader`` (use as a context manager's target; call ``close``).

    Raises:
        ImporterError: missing path, unknown suffix, or a recording rosbags cannot read
            (truncated, not indexed, corrupt).
    """
    from rosbags.highlevel import AnyReader
    from rosbags.typesys import Stores, get_typestore

    p = Path(path)
    if not p.exists():
        raise ImporterError(f"{p}: expected a ROS1 .bag, a ROS2 bag folder or a .mcap file, found no such path")
    fmt = bag_format(p)
    store = get_typestore(Stores.ROS1_NOETIC if fmt == "ros1" else Stores.ROS2_HUMBLE)
    try:
        reader = AnyReader([p], default_typestore=store)
        reader.open()
    except ImporterError:
        raise
    except Exception as exc:  # rosbags raises several reader errors (and struct / OS errors on bad files)
        raise ImporterError(f"{p}: expected a readable {fmt} recording, found {_damage(p, fmt, exc)}") from None
    return reader


def _damage(p: Path, fmt: str, exc: Exception) -> str:
    """What is wrong with a recording rosbags cannot read, and how to repair it."""
    text = f"{type(exc).__name__}: {exc}"
    low = str(exc).lower()
    mcap = fmt == "mcap" or (p.is_dir() and any(p.glob("*.mcap")))
    if fmt == "ros1" and any(k in low for k in ("index", "header could not be read", "not indexed", "chunk", "unexpected end")):
        return (f"a damaged ROS1 bag: its index (written when a recording stops) is missing or damaged, as when recording was cut short ({text}); "
                f"reindex it with `rosbag reindex {p.name}` (it keeps the original as {p.stem}.orig.bag) and import the reindexed bag")
    if mcap and any(k in low for k in ("magic", "summary", "footer", "truncat", "unexpected end", "eof")):
        where = f"`ros2 bag reindex {p}`" if p.is_dir() else f"`mcap recover {p.name} -o recovered.mcap`"
        return f"a truncated MCAP file: its summary / end magic is missing, as when recording was cut short ({text}); recover it with {where} and import the result"
    if p.is_dir() and not (p / "metadata.yaml").is_file():
        return f"a ROS2 bag folder without metadata.yaml ({text}); rebuild it with `ros2 bag reindex {p}`"
    if fmt in ("ros2", "db3") and any(k in low for k in ("database", "sqlite", "malformed", "disk image")):
        return f"a damaged sqlite3 storage file ({text}); if recording was cut short try `ros2 bag reindex {p}`"
    return f"an error: {text}" + ("; if the recording was cut short, reindex it (`rosbag reindex` for ROS1 bags, `ros2 bag reindex` for ROS2 folders)" if fmt in ("ros1", "ros2") else "")


def _iter_messages(reader, conns, path: Path):
    """``(connection, bag_time_ns, raw)`` with read errors (truncation) turned into ImporterError."""
    if not conns:  # rosbags reads *every* connection when given an empty list
        return
    try:
        yield from reader.messages(connections=conns)
    except ImporterError:
        raise
    except Exception as exc:
        raise ImporterError(f"{path}: expected complete messages, found a read error (a truncated or corrupt recording; reindexing may recover what was written: `rosbag reindex` for ROS1, `ros2 bag reindex` / `mcap recover` for ROS2 and MCAP): {type(exc).__name__}: {exc}") from None


def _deserialize(reader, raw, conn, path: Path):
    try:
        return reader.deserialize(raw, conn.msgtype)
    except Exception as exc:
        raise ImporterError(f"{path}: topic {conn.topic}: expected a decodable {conn.msgtype} message, found an error: {exc}") from None


def inspect_bag(path, progress: Progress | None = None) -> dict:
    """Topics, types, counts and rates of a recording, so that a user can write the config.

    Returns:
        ``{"path", "format", "start_ns", "end_ns", "duration_s", "messages", "topics": [{"topic",
        "type", "count", "rate_hz", "frame_id", "encoding", "role"}], "imu_mount_estimate"}``
        (``encoding``: of the first image of an Image / CompressedImage topic, e.g. ``16UC1`` for
        depth; ``imu_mount_estimate``: the IMU mounting estimated from gravity and the robot's
        accelerations (see ``imu_mount.py``; used by ``import bag --imu-mount auto``), or None) (``role``: which importer option takes
        the topic, or None for unsupported types).
    """
    p = Path(path)
    reader = open_bag(p)
    try:
        conns = list(reader.connections)
        total = sum(c.msgcount for c in conns)
        first: dict[str, int] = {}
        last: dict[str, int] = {}
        count: dict[str, int] = {}
        frame_id: dict[str, str | None] = {}
        encoding: dict[str, str | None] = {}
        imu_topics = [c.topic for c in conns if c.msgtype in SUPPORTED_TYPES["imu"]]
        odom_topics = [c.topic for c in conns if c.msgtype in SUPPORTED_TYPES["odom"]]
        mount_imu = imu_topics[0] if len(set(imu_topics)) == 1 else None
        mount_odom = odom_topics[0] if len(set(odom_topics)) == 1 else None
        st = _Pass1()  # IMU and odometry samples for the mounting estimate
        done = 0
        for conn, t, raw in _iter_messages(reader, conns, p):
            tp = conn.topic
            if tp in (mount_imu, mount_odom):
                try:
                    m = reader.deserialize(raw, conn.msgtype)
                    ts = stamp_ns(m.header.stamp) or int(t)
                    if tp == mount_imu:
                        st.imu_t.append(ts)
                        st.imu_acc.append(_xyz(m.linear_acceleration))
                        st.imu_gyro.append(_xyz(m.angular_velocity))
                        st.imu_frame = st.imu_frame or strip_frame(m.header.frame_id)
                    else:
                        tw = m.twist.twist
                        st.odom_t.append(ts)
                        st.odom_twist.append([float(tw.linear.x), float(tw.linear.y), float(tw.angular.z)])
                except Exception:  # inspect lists what it can
                    pass
            first.setdefault(tp, t)
            last[tp] = t
            count[tp] = count.get(tp, 0) + 1
            if tp not in frame_id:
                frame_id[tp] = None
                try:
                    msg = reader.deserialize(raw, conn.msgtype)
                    hdr = getattr(msg, "header", None)
                    frame_id[tp] = strip_frame(hdr.frame_id) if hdr is not None else None
                    enc = getattr(msg, "encoding", None) if conn.msgtype.endswith("/Image") else getattr(msg, "format", None) if conn.msgtype.endswith("CompressedImage") else None
                    encoding[tp] = str(enc) if enc is not None else None
                except Exception:  # unknown type: inspect still lists it
                    frame_id[tp] = None
            done += 1
            if progress is not None and done % 1000 == 0:
                progress("inspect", done, total)
        roles = {t: r for r, ts in SUPPORTED_TYPES.items() for t in ts}
        topics = []
        for tp, info in sorted(reader.topics.items()):
            n = count.get(tp, 0)
            dt = (last.get(tp, 0) - first.get(tp, 0)) * 1e-9
            topics.append({
                "topic": tp,
                "type": info.msgtype,
                "count": n,
                "rate_hz": (n - 1) / dt if n > 1 and dt > 0 else None,
                "frame_id": frame_id.get(tp),
                "encoding": encoding.get(tp),
                "role": roles.get(info.msgtype),
            })
        out = {
            "path": str(p),
            "format": bag_format(p),
            "start_ns": int(reader.start_time) if total else None,
            "end_ns": int(reader.end_time) if total else None,
            "duration_s": reader.duration * 1e-9 if total else 0.0,
            "messages": total,
            "topics": topics,
        }
        est = _imu_mount_estimate(st) if mount_imu else None
        out["imu_mount_estimate"] = None if est is None else {"imu_topic": mount_imu, "imu_frame": st.imu_frame, "odom_topic": mount_odom if st.odom_t else None, **est.as_dict()}
    finally:
        reader.close()
    return out


# ---------------------------------------------------------------------- topic resolution
@dataclass
class _Topics:
    cloud: list[str]
    odom: str | None
    imu: str | None
    image: list[str]
    camera_info: list[str]
    joint: str | None
    tf: list[str]
    tf_static: list[str]
    gps: str | None = None


def _resolve_topics(reader, cfg: BagImportConfig, path: Path) -> _Topics:
    types = {tp: info.msgtype for tp, info in reader.topics.items()}
    listing = ", ".join(f"{t} ({ty})" for t, ty in sorted(types.items())) or "none"

    def check(topic: str, role: str, option: str) -> str:
        if topic not in types:
            raise ImporterError(f"{path}: {option} {topic}: expected a topic of the recording, found no such topic (topics: {listing})")
        if types[topic] not in SUPPORTED_TYPES[role]:
            raise ImporterError(f"{path}: {option} {topic}: expected message type {' or '.join(SUPPORTED_TYPES[role])}, found {types[topic]}")
        return topic

    def auto(role: str) -> list[str]:
        return sorted(t for t, ty in types.items() if ty in SUPPORTED_TYPES[role] and t not in ("/tf", "/tf_static"))

    def single(given, role, option) -> str | None:
        if given:
            return check(given, role, option)
        if not cfg.auto_topics:
            return None
        cands = auto(role)
        if len(cands) > 1:
            raise ImporterError(f"{path}: {option}: expected one {SUPPORTED_TYPES[role][0]} topic to pick, found several {cands}; name one")
        return cands[0] if cands else None

    def many(given, role, option) -> list[str]:
        if given:
            return [check(t, role, option) for t in given]
        return auto(role) if cfg.auto_topics else []

    tf = [t for t, ty in types.items() if ty in SUPPORTED_TYPES["tf"] and t != "/tf_static"]
    tf_static = [t for t, ty in types.items() if ty in SUPPORTED_TYPES["tf"] and t == "/tf_static"]
    return _Topics(
        cloud=many(cfg.cloud_topics, "cloud", "--cloud-topic"),
        odom=single(cfg.odom_topic, "odom", "--odom-topic"),
        imu=single(cfg.imu_topic, "imu", "--imu-topic"),
        image=many(cfg.image_topics, "image", "--image-topic"),
        camera_info=many(cfg.camera_info_topics, "camera_info", "--camera-info-topic"),
        joint=single(cfg.joint_topic, "joint", "--joint-topic"),
        gps=single(cfg.gps_topic, "gps", "--gps-topic"),
        tf=tf,
        tf_static=tf_static,
    )


# ---------------------------------------------------------------------- pass 1
@dataclass
class _Pass1:
    odom_t: list = field(default_factory=list)
    odom_T: list = field(default_factory=list)
    odom_twist: list = field(default_factory=list)
    odom_frame: str | None = None
    odom_child: str | None = None
    imu_t: list = field(default_factory=list)
    imu_q: list = field(default_factory=list)
    imu_acc: list = field(default_factory=list)
    imu_gyro: list = field(default_factory=list)
    imu_has_orientation: bool = True
    imu_frame: str | None = None
    joint_t: list = field(default_factory=list)
    joint_rows: list = field(default_factory=list)
    camera_info: dict = field(default_factory=dict)
    tf: TfBuffer = field(default_factory=TfBuffer)
    mount: tuple | None = None  # (R_base_imu, how), decided once
    gps_t: list = field(default_factory=list)
    gps_fix: list = field(default_factory=list)  # (lat, lon, alt, status, cov_e, cov_n, cov_u)


def _msg_time(msg, bag_t: int, cfg: BagImportConfig) -> int:
    hdr = getattr(msg, "header", None)
    if cfg.time_source == "header" and hdr is not None:
        t = stamp_ns(hdr.stamp)
        if t > 0:
            return t
    return int(bag_t)


def _xyz(v) -> list[float]:
    return [float(v.x), float(v.y), float(v.z)]


def _quat(q) -> list[float]:
    return [float(q.x), float(q.y), float(q.z), float(q.w)]


def _pass1(reader, topics: _Topics, cfg: BagImportConfig, path: Path, progress: Progress | None) -> _Pass1:
    want = {t for t in (topics.odom, topics.imu, topics.joint, topics.gps) if t} | set(topics.camera_info) | set(topics.tf) | set(topics.tf_static)
    conns = [c for c in reader.connections if c.topic in want]
    total = sum(c.msgcount for c in conns)
    st = _Pass1()
    done = 0
    for conn, bag_t, raw in _iter_messages(reader, conns, path):
        msg = _deserialize(reader, raw, conn, path)
        tp = conn.topic
        if tp in topics.tf or tp in topics.tf_static:
            static = tp in topics.tf_static
            for tr in msg.transforms:
                T = transform_from_xyz_quat(_xyz(tr.transform.translation), _quat(tr.transform.rotation))
                st.tf.add(strip_frame(tr.header.frame_id), strip_frame(tr.child_frame_id), T, None if static else _msg_time(tr, bag_t, cfg))
        elif tp == topics.odom:
            t = _msg_time(msg, bag_t, cfg)
            st.odom_t.append(t)
            st.odom_T.append(transform_from_xyz_quat(_xyz(msg.pose.pose.position), _quat(msg.pose.pose.orientation)))
            tw = msg.twist.twist
            st.odom_twist.append([float(tw.linear.x), float(tw.linear.y), float(tw.angular.z)])
            st.odom_frame = st.odom_frame or strip_frame(msg.header.frame_id)
            st.odom_child = st.odom_child or strip_frame(msg.child_frame_id)
        elif tp == topics.imu:
            st.imu_t.append(_msg_time(msg, bag_t, cfg))
            st.imu_q.append(_quat(msg.orientation))
            st.imu_acc.append(_xyz(msg.linear_acceleration))
            st.imu_gyro.append(_xyz(msg.angular_velocity))
            cov = np.asarray(msg.orientation_covariance)
            if cov.size and cov[0] == -1:
                st.imu_has_orientation = False
            st.imu_frame = st.imu_frame or strip_frame(msg.header.frame_id)
        elif tp == topics.gps:
            cov = np.asarray(msg.position_covariance, float)
            known = int(msg.position_covariance_type) > 0 and cov.size == 9
            st.gps_t.append(_msg_time(msg, bag_t, cfg))
            st.gps_fix.append([float(msg.latitude), float(msg.longitude), float(msg.altitude), float(msg.status.status), float(np.sqrt(max(cov[0], 0.0))) if known else np.nan])
        elif tp == topics.joint:
            names = [str(n) for n in msg.name]
            st.joint_t.append(_msg_time(msg, bag_t, cfg))
            st.joint_rows.append(dict(zip(names, np.asarray(msg.position, float).tolist())))
        elif tp in topics.camera_info and tp not in st.camera_info:
            K = getattr(msg, "k", None)
            if K is None:
                K = getattr(msg, "K")
            st.camera_info[tp] = {"K": np.asarray(K, float).reshape(3, 3), "width": int(msg.width), "height": int(msg.height), "frame_id": strip_frame(msg.header.frame_id)}
        done += 1
        if progress is not None and done % 500 == 0:
            progress("pass 1: poses, IMU, tf", done, total)
    if progress is not None:
        progress("pass 1: poses, IMU, tf", total, total)
    return st


def _sort_unique(t: np.ndarray, *arrays):
    order = np.argsort(t, kind="stable")
    t = t[order]
    keep = np.concatenate([[True], np.diff(t) > 0]) if len(t) else np.zeros(0, bool)
    return (t[keep],) + tuple(a[order][keep] for a in arrays)


def _thin(t: np.ndarray, rate_hz: float | None) -> np.ndarray:
    """Indices of frames at most ``rate_hz`` apart (vectorised greedy on a time grid)."""
    if rate_hz is None or len(t) == 0:
        return np.arange(len(t))
    period = int(round(1e9 / rate_hz))
    slot = (t - t[0]) // period
    return np.flatnonzero(np.concatenate([[True], slot[1:] != slot[:-1]]))


@dataclass
class _Frames:
    t: np.ndarray
    pose: np.ndarray
    T_world_base: np.ndarray
    odom: np.ndarray | None
    velocity: np.ndarray | None
    imu: np.ndarray | None
    joints: np.ndarray | None
    joint_names: list[str] | None
    notes: dict
    gps: np.ndarray | None = None
    georef: dict | None = None


def _imu_mount_estimate(st: _Pass1):
    """:func:`estimate_imu_mount` on the pass-1 IMU (and odometry twist) samples."""
    if not st.imu_t:
        return None
    it, ia, ig = _sort_unique(np.asarray(st.imu_t, np.int64), np.asarray(st.imu_acc, float), np.asarray(st.imu_gyro, float))
    ot = tw = None
    if st.odom_t:
        ot, tw = _sort_unique(np.asarray(st.odom_t, np.int64), np.asarray(st.odom_twist, float))
    return estimate_imu_mount(it, ia, ig, ot, tw)


def _imu_mount(st: _Pass1, cfg: BagImportConfig, notes: dict | None = None) -> tuple[np.ndarray, str]:
    if st.mount is None:
        st.mount = _find_imu_mount(st, cfg, notes)
    if notes is not None:
        notes["imu_mount"] = st.mount[1]
    return st.mount


def _find_imu_mount(st: _Pass1, cfg: BagImportConfig, notes: dict | None) -> tuple[np.ndarray, str]:
    if cfg.imu_mount_rpy is not None:
        return rpy_to_matrix(*cfg.imu_mount_rpy), "config imu_mount_rpy"
    if st.imu_frame and st.imu_frame != cfg.base_frame:
        T = st.tf.lookup(cfg.base_frame, st.imu_frame, [st.imu_t[0]] if st.imu_t else [0])
        if T is not None:
            return T[0, :3, :3], f"tf {cfg.base_frame} -> {st.imu_frame}"
    if st.imu_frame and st.imu_frame == cfg.base_frame:
        return np.eye(3), f"identity: the IMU's frame_id is the body frame {cfg.base_frame!r}" + (" (--imu-mount auto does not override it)" if cfg.imu_mount == "auto" else "")
    if cfg.imu_mount == "auto":
        est = _imu_mount_estimate(st)
        if est is not None:
            if notes is not None:
                notes["imu_mount_estimate"] = est.as_dict()
            return est.R, "estimated (--imu-mount auto): " + est.note
        return np.eye(3), "identity: --imu-mount auto found nothing to estimate from (no still start, no odometry)"
    return np.eye(3), "identity (IMU frame = base_link)"


def _imu_arrays(st: _Pass1):
    """Sorted IMU samples ``(t, q_xyzw, acc, gyro)`` of pass 1."""
    return _sort_unique(np.asarray(st.imu_t, np.int64), np.asarray(st.imu_q, float), np.asarray(st.imu_acc, float), np.asarray(st.imu_gyro, float))


def _fuse_with_imu(st: _Pass1, cfg: BagImportConfig, path: Path, t: np.ndarray, T: np.ndarray, notes: dict) -> tuple[np.ndarray, str]:
    """Odometry poses ``T: (N, 4, 4)`` at ``t`` re-rotated with the IMU heading (``fusion.py``).

    Falls back to the odometry (a warning) when the IMU's mounting is evidently wrong (gravity
    more than 30 deg off base_link's z) and the fused source was not asked for explicitly.
    """
    from .fusion import RATE_RMS_WARN_DEG_S, heading_rate_check, imu_heading

    it, iq, ia, ig = _imu_arrays(st)
    R_bi, _ = _imu_mount(st, cfg, notes)
    g_mean = np.mean(ia, 0) @ R_bi.T
    off = float(np.degrees(np.arccos(np.clip(g_mean[2] / max(np.linalg.norm(g_mean), 1e-9), -1, 1))))
    if off > 30.0:
        msg = (f"IMU: gravity is {off:.0f} deg off base_link's z axis in the IMU rotated by its mounting ({notes.get('imu_mount', 'identity')}): "
               "the mounting is wrong; give --imu-mount-rpy or --imu-mount auto")
        if cfg.pose_source == "fused":
            raise ImporterError(f"{path}: --pose-source fused: {msg}")
        notes["warnings"].append(msg + "; poses from the odometry alone (not fused)")
        notes["fusion"] = {"method": "none", "why": msg}
        return T, "odom"
    gyro = ig @ R_bi.T
    qn = np.linalg.norm(iq, axis=1)
    has_q = st.imu_has_orientation and bool(np.all(np.abs(qn - 1) < 1e-2))
    roll = pitch = yaw_imu = None
    if has_q:
        R_wb = quat_xyzw_to_matrix(iq / qn[:, None]) @ R_bi.T
        roll, pitch, yaw_imu = matrix_to_rpy(R_wb)
    tau = cfg.fusion_tau_s
    psi = imu_heading(it, gyro, yaw_imu, roll, pitch, tau_s=tau)
    odom_yaw = np.unwrap(np.arctan2(T[:, 1, 0], T[:, 0, 0]))
    lo, hi = max(int(it[0]), int(t[0])), min(int(it[-1]), int(t[-1]))
    inside = (t >= lo) & (t <= hi)
    if inside.sum() < 2:
        raise ImporterError(f"{path}: pose fusion: expected IMU samples during the odometry ({(t[0]) * 1e-9:.1f}-{t[-1] * 1e-9:.1f} s), found them at {it[0] * 1e-9:.1f}-{it[-1] * 1e-9:.1f} s")
    psi_t = np.interp(t, it, psi)  # clamped to the IMU's ends
    k0 = int(np.argmax(inside))
    fused_yaw = psi_t - psi_t[k0] + odom_yaw[k0]
    check = heading_rate_check(t[inside], odom_yaw[inside], fused_yaw[inside])
    from .fusion import fuse_odometry_heading

    T_f = fuse_odometry_heading(T, odom_yaw, fused_yaw)
    how = ("gyro integral pulled to the IMU orientation's yaw, tau " + f"{tau} s") if has_q and tau is not None else "gyro integral (no IMU orientation)" if not has_q else "gyro integral (fusion_tau_s null)"
    notes["pose_source"] = notes.get("pose_source", "") + f" fused with the IMU heading ({how})"
    notes["fusion"] = {
        "method": "complementary filter: heading from the IMU, translation increments from the odometry (fusion.py)",
        "heading": how,
        "heading_check": check.as_dict(),
        "warn_rate_rms_deg_s": RATE_RMS_WARN_DEG_S,
    }
    if check.disagree:
        notes["warnings"].append(check.message() + ": the odometry's heading is replaced by the IMU's (pose source fused)")
    return T_f, "fused"


def _gps_fixes(st: _Pass1, path: Path):
    """Valid fixes (status >= 0): ``(t, fix (M, 5), E, N, zone, north)``, or None without any."""
    if not st.gps_t:
        return None
    t, fix = _sort_unique(np.asarray(st.gps_t, np.int64), np.asarray(st.gps_fix, float))
    ok = (fix[:, 3] >= 0) & np.isfinite(fix[:, :3]).all(1)
    if not ok.any():
        return None
    from .georef import latlon_to_utm

    t, fix = t[ok], fix[ok]
    E, N, zone, north = latlon_to_utm(fix[:, 0], fix[:, 1])
    return t, fix, np.atleast_1d(E), np.atleast_1d(N), zone, north


def _georef_dict(fixes, origin: np.ndarray, T_utm_map: np.ndarray, how: str, rms: float | None) -> dict:
    from .georef import epsg_of

    _, fix, _, _, zone, north = fixes
    return {
        "crs": f"WGS84 / UTM zone {zone}{'N' if north else 'S'}", "epsg": epsg_of(zone, north), "zone": int(zone), "north": bool(north),
        "origin_utm": [float(v) for v in origin], "origin_latlon": [float(fix[0, 0]), float(fix[0, 1]), float(fix[0, 2])],
        "T_utm_map": np.asarray(T_utm_map, float).round(12).tolist(), "how": how, "fit_rms_m": None if rms is None else round(float(rms), 4),
        "n_fixes": int(len(fix)),
    }


def _gps_poses(st: _Pass1, topics: _Topics, cfg: BagImportConfig, path: Path, notes: dict) -> tuple[np.ndarray, np.ndarray]:
    """Poses from GPS positions (UTM relative to the first fix) and the IMU's attitude / heading."""
    fixes = _gps_fixes(st, path)
    if fixes is None:
        raise ImporterError(f"{path}: --pose-source gps: expected sensor_msgs/msg/NavSatFix fixes (status >= 0), found {'no NavSatFix topic' if topics.gps is None else 'none with a fix on ' + topics.gps}")
    if not st.imu_t or not st.imu_has_orientation:
        raise ImporterError(f"{path}: --pose-source gps: expected an IMU with orientations for the heading, found {'no IMU topic' if not st.imu_t else 'no orientation (orientation_covariance[0] = -1)'}")
    gt, fix, E, N, zone, north = fixes
    origin = np.array([E[0], N[0], fix[0, 2]])
    base = np.asarray(st.odom_t if st.odom_t else st.imu_t, np.int64)
    t = np.unique(base[(base >= gt[0]) & (base <= gt[-1])])
    if len(t) < 2:
        raise ImporterError(f"{path}: --pose-source gps: expected odometry or IMU samples during the GPS fixes, found {len(t)}")
    pos = np.column_stack([np.interp(t, gt, E - origin[0]), np.interp(t, gt, N - origin[1]), np.interp(t, gt, fix[:, 2] - origin[2])])
    it, iq, _, _ = _imu_arrays(st)
    R_bi, _ = _imu_mount(st, cfg, notes)
    idx = nearest_index(it, t, None)
    R_wb = quat_xyzw_to_matrix(iq[idx]) @ R_bi.T
    T = np.tile(np.eye(4), (len(t), 1, 1))
    T[:, :3, :3] = R_wb
    T[:, :3, 3] = pos
    # the IMU heading (REP 145: orientation in ENU) against the GPS course where the robot moves
    d = np.diff(np.column_stack([E, N]), axis=0)
    dt = np.diff(gt) * 1e-9
    moving = np.linalg.norm(d, axis=1) / np.maximum(dt, 1e-9) > 0.3
    check = None
    if moving.sum() >= 3:
        tm = (gt[1:] + gt[:-1])[moving] // 2
        course = np.arctan2(d[moving, 1], d[moving, 0])
        Ri = quat_xyzw_to_matrix(iq[nearest_index(it, tm, None)]) @ R_bi.T
        diff = np.angle(np.exp(1j * (np.arctan2(Ri[:, 1, 0], Ri[:, 0, 0]) - course)))
        med = float(np.angle(np.mean(np.exp(1j * diff))))  # circular mean
        check = float(np.degrees(med))
        if cfg.gps_heading == "aligned":
            c, s_ = np.cos(-med), np.sin(-med)
            Rz = np.array([[c, -s_, 0.0], [s_, c, 0.0], [0.0, 0.0, 1.0]])
            T[:, :3, :3] = Rz @ T[:, :3, :3]
        if abs(check) > 15.0:
            fix_how = f"turned by {-check:+.0f} deg onto the GPS course (gps_heading aligned)" if cfg.gps_heading == "aligned" else "kept (gps_heading imu): the positions are right, the heading is not"
            notes["warnings"].append(f"GPS: the IMU heading differs from the GPS course by {check:+.0f} deg (mean over {int(moving.sum())} moving fixes): "
                                     f"an IMU whose yaw is not east-referenced (REP 145); heading {fix_how}")
    notes["pose_source"] = f"GPS {topics.gps} (UTM zone {zone}{'N' if north else 'S'}, relative to the first fix) + IMU {topics.imu} attitude and heading"
    notes["gps_heading_vs_course_deg"] = None if check is None else round(check, 2)
    notes["georeference"] = _georef_dict(fixes, origin, np.eye(4), "the map frame is UTM (east, north, up) relative to the first fix", None)
    return t, T


def _gps_signal(st: _Pass1, cfg: BagImportConfig, path: Path, t: np.ndarray, T: np.ndarray, notes: dict):
    """``(gps (N, 6), georeference)`` at the frames, or ``(None, None)`` without fixes."""
    fixes = _gps_fixes(st, path)
    if fixes is None:
        if st.gps_t:
            notes["warnings"].append("GPS: no NavSatFix with a fix (status >= 0): no GPS signal, no georeference")
        return None, None
    gt, fix, E, N, zone, north = fixes
    idx = nearest_index(gt, t, int(cfg.gps_tolerance_s * 1e9))
    ok = idx >= 0
    sig = np.full((len(t), 6), np.nan)
    sig[ok, :5] = fix[idx[ok]]
    sig[ok, 5] = (gt[idx[ok]] - t[ok]) * 1e-9
    georef = notes.pop("georeference", None)
    if georef is None:  # tie the pose frame to UTM: the rigid fit of the path onto the fixes
        from .georef import fit_planar_rigid

        origin = np.array([E[0], N[0], fix[0, 2]])
        inside = (gt >= t[0]) & (gt <= t[-1])
        if inside.sum() < 2:
            notes["warnings"].append("GPS: no fix during the poses: no georeference")
            return sig, None
        P = interpolate_transforms(t, T, gt[inside])[:, :3, 3]
        U = np.column_stack([E[inside] - origin[0], N[inside] - origin[1], fix[inside, 2] - origin[2]])
        Tu = np.eye(4)
        if np.ptp(P[:, :2], axis=0).max() >= 5.0:
            th, tr, rms = fit_planar_rigid(P[:, :2], U[:, :2])
            c, s_ = np.cos(th), np.sin(th)
            Tu[:2, :2] = [[c, -s_], [s_, c]]
            Tu[:2, 3] = tr
            how = f"yaw {np.degrees(th):.2f} deg and offset fitted from {int(inside.sum())} fixes to the path (2-D rigid)"
        else:
            Tu[:2, 3] = (U[:, :2] - P[:, :2]).mean(0)
            rms = float(np.sqrt(np.mean(np.sum((P[:, :2] + Tu[:2, 3] - U[:, :2]) ** 2, 1))))
            how = "offset only: the path spans less than 5 m, the yaw between map and UTM is unknown"
            notes["warnings"].append("GPS: " + how)
        Tu[2, 3] = float(np.mean(U[:, 2] - P[:, 2]))
        georef = _georef_dict(fixes, origin, Tu, how, rms)
    notes["gps"] = f"nearest fix within {cfg.gps_tolerance_s} s ({int(ok.sum())} of {len(t)} frames)"
    return sig, georef


def _make_frames(st: _Pass1, topics: _Topics, cfg: BagImportConfig, path: Path) -> _Frames:
    notes: dict[str, Any] = {"warnings": []}
    source = cfg.pose_source
    if source == "auto":
        source = "fused" if st.odom_t and st.imu_t else "odom" if st.odom_t else "tf"
        notes["pose_source_choice"] = f"auto: {source} (" + ("odometry and IMU present" if source == "fused" else "odometry, no IMU" if source == "odom" else "no odometry topic") + ")"
    else:
        notes["pose_source_choice"] = f"{source} (asked)"
    if source == "fused" and not st.imu_t:
        raise ImporterError(f"{path}: --pose-source fused: expected sensor_msgs/msg/Imu messages, found {'no IMU topic' if topics.imu is None else 'no messages on ' + topics.imu}")
    if source == "gps":
        t, T = _gps_poses(st, topics, cfg, path, notes)
        velocity = T_odom = None
    elif source in ("odom", "fused"):
        if not st.odom_t:
            raise ImporterError(f"{path}: --odom-topic: expected nav_msgs/msg/Odometry messages for the poses, found {'no odometry topic' if topics.odom is None else 'no messages on ' + topics.odom}")
        t, T, tw = _sort_unique(np.asarray(st.odom_t, np.int64), np.stack(st.odom_T), np.asarray(st.odom_twist))
        child = st.odom_child or cfg.base_frame
        if child != cfg.base_frame:  # odometry of another body frame: move it to base_link
            Tcb = st.tf.lookup(child, cfg.base_frame, t)
            if Tcb is not None:
                T = T @ Tcb
                notes["odom_child_to_base"] = f"tf {child} -> {cfg.base_frame}"
        notes["pose_source"] = f"odometry {topics.odom} ({st.odom_frame} -> {child})"
        velocity = tw
        T_odom = T
        if source == "fused":
            T, source = _fuse_with_imu(st, cfg, path, t, T, notes)
    else:
        if not topics.tf:
            if cfg.pose_source == "tf":
                has = f"; it has odometry on {topics.odom}: use --pose-source odom (or fused / auto)" if topics.odom else ""
                raise ImporterError(f"{path}: --pose-source tf: expected /tf messages (a chain {cfg.map_frame} -> {cfg.base_frame}), found no /tf topic in the recording{has}")
            raise ImporterError(f"{path}: poses: expected an odometry topic (nav_msgs/msg/Odometry) or /tf messages, found neither")
        if st.tf.path(cfg.map_frame, cfg.base_frame) is None:
            raise ImporterError(f"{path}: poses from tf: expected a tf chain {cfg.map_frame} -> {cfg.base_frame}, found frames {sorted(st.tf.frames)} (set map_frame / base_frame)")
        t = st.tf.dynamic_times(cfg.map_frame, cfg.base_frame)
        if len(t) == 0:
            raise ImporterError(f"{path}: poses from tf: expected time-stamped /tf between {cfg.map_frame} and {cfg.base_frame}, found only static transforms")
        T = st.tf.lookup(cfg.map_frame, cfg.base_frame, t)
        notes["pose_source"] = f"tf {cfg.map_frame} -> {cfg.base_frame}"
        velocity = T_odom = None
    keep = _thin(t, cfg.frame_rate_hz)
    t, T = t[keep], T[keep]
    if velocity is not None:
        velocity = velocity[keep]
    pose = pose_from_transform(T)
    pose[:, 5] = wrap_angle(np.unwrap(pose[:, 5]))
    odom = None
    if T_odom is not None:  # the odometry channel: the odometry's own poses (before any fusion)
        odom = pose_from_transform(T_odom[keep])
        odom[:, 5] = wrap_angle(np.unwrap(odom[:, 5]))
    notes["pose_source_used"] = source

    imu = None
    if st.imu_t:
        it, iq, ia, ig = _imu_arrays(st)
        R_bi, _ = _imu_mount(st, cfg, notes)
        idx = nearest_index(it, t, int(cfg.tolerance_s * 1e9))
        ok = idx >= 0
        imu = np.full((len(t), 6), np.nan)
        imu[ok, :3] = ia[idx[ok]] @ R_bi.T
        imu[ok, 3:] = ig[idx[ok]] @ R_bi.T
        notes["imu_frames_without_sample"] = int((~ok).sum())
        planar = bool(np.all(np.abs(pose[:, 3:5]) < 1e-9))
        use_imu = cfg.roll_pitch_from == "imu" or (cfg.roll_pitch_from == "auto" and planar and st.imu_has_orientation)
        if use_imu:
            if not st.imu_has_orientation:
                raise ImporterError(f"{path}: roll_pitch_from imu: expected IMU orientations on {topics.imu}, found orientation_covariance[0] = -1 (no orientation)")
            R_wi = quat_xyzw_to_matrix(iq[idx[ok]])
            R_wb = R_wi @ R_bi.T
            r, p, _ = matrix_to_rpy(R_wb)
            pose[ok, 3] = r
            pose[ok, 4] = p
            R = rpy_to_matrix(pose[:, 3], pose[:, 4], pose[:, 5])
            T = T.copy()
            T[:, :3, :3] = R
            notes["roll_pitch"] = f"IMU orientation ({topics.imu}), nearest within {cfg.tolerance_s} s"
        else:
            notes["roll_pitch"] = "pose source"
    joints = names = None
    if st.joint_t:
        names = sorted({n for row in st.joint_rows for n in row})
        jt = np.asarray(st.joint_t, np.int64)
        J = np.array([[row.get(n, np.nan) for n in names] for row in st.joint_rows], float)
        jt, J = _sort_unique(jt, J)
        idx = nearest_index(jt, t, int(cfg.tolerance_s * 1e9))
        joints = np.where((idx >= 0)[:, None], J[np.maximum(idx, 0)], np.nan)
    gps, georef = _gps_signal(st, cfg, path, t, T, notes)
    return _Frames(t, pose, T, odom, velocity, imu, joints, names, notes, gps, georef)


# ---------------------------------------------------------------------- pass 2
def _camera_name(topic: str) -> str:
    parts = [p for p in topic.strip("/").split("/") if p]
    while len(parts) > 1 and parts[-1] in ("compressed", "compressedDepth", "image_raw", "image_color", "image_rect", "image_rect_color", "image_rect_raw", "image", "raw"):
        parts.pop()
    name = re.sub(r"[^A-Za-z0-9_-]+", "_", "_".join(parts)) or "camera"
    return name.lstrip(".") or "camera"


def _sensor_T(frame_id: str, topic: str, t_ns: int, st: _Pass1, cfg: BagImportConfig) -> np.ndarray | None:
    for key in (topic, frame_id):
        if key in cfg.sensor_extrinsics:
            return transform_from_pose(np.asarray(cfg.sensor_extrinsics[key], float))
    if frame_id == cfg.base_frame or not frame_id:
        return np.eye(4)
    T = st.tf.lookup(cfg.base_frame, frame_id, [t_ns])
    return None if T is None else T[0]


def _image_ns(image_topic: str) -> str:
    ns = image_topic.rstrip("/").rsplit("/", 1)[0]
    if image_topic.endswith(("/compressed", "/compressedDepth")):
        ns = ns.rsplit("/", 1)[0]
    return ns


def _camera_info_for(image_topic: str, infos: dict, strict: bool = False) -> dict | None:
    """The CameraInfo of an image topic's namespace (else the only one there is, unless ``strict``)."""
    ns = _image_ns(image_topic)
    for tp, info in infos.items():
        if tp.rsplit("/", 1)[0] == ns:
            return info
    return next(iter(infos.values())) if len(infos) == 1 and not strict else None


def _intrinsics(tp: str, size: tuple[int, int], infos: dict) -> tuple[np.ndarray, str | None]:
    """``K`` of a camera from its CameraInfo (same size), else nominal ``fx = fy = max(w, h)`` and a warning."""
    h, wd = size
    info = _camera_info_for(tp, infos)
    if info is not None and (info["width"], info["height"]) == (wd, h):
        return info["K"], None
    return np.array([[max(wd, h), 0, wd / 2], [0, max(wd, h), h / 2], [0, 0, 1.0]]), f"{tp}: no matching CameraInfo ({wd}x{h}): nominal intrinsics fx = fy = {max(wd, h)} px"


# ---------------------------------------------------------------------- depth images
_MAX_DEPTH_M = 65.535  # the session's 16-bit millimetre PNG


def _decode_depth(msg, msgtype: str, tp: str) -> np.ndarray:
    return compressed_depth_to_depth(msg, tp) if msgtype.endswith("CompressedImage") else image_to_depth(msg, tp)


@dataclass
class _DepthPair:
    colour: str | None  # the colour topic it is attached to; None: a depth-only camera
    gray_max: float | None = None  # depth-only camera: depth shown as black (fixed at the first image)


@dataclass
class _ImagePlan:
    """Which image topics are depth, which colour topic each depth topic belongs to, and how."""

    depth: dict = field(default_factory=dict)  # depth topic -> _DepthPair
    colour_depth: dict = field(default_factory=dict)  # colour topic -> depth topic
    colour_mode: dict = field(default_factory=dict)  # colour topic -> "aligned" | "registered"
    converter: dict = field(default_factory=dict)  # colour topic -> depth image -> depth in the colour camera
    K: dict = field(default_factory=dict)  # topic -> (3, 3) intrinsics decided up front


def _peek(reader, conn, path: Path):
    """The first message of a connection, deserialised (None when it has none)."""
    it = _iter_messages(reader, [conn], path)
    try:
        for c, _, raw in it:
            return _deserialize(reader, raw, c, path)
    finally:
        it.close()
    return None


def _plan_images(reader, topics: "_Topics", cfg: BagImportConfig, path: Path, st: "_Pass1", warnings: list) -> _ImagePlan:
    """Look at the first message of every image topic and pair depth topics with colour ones.

    A depth topic belongs to the colour topic named in ``depth_pairs``, else to the colour topic
    with the same frame_id (among several: the one of the same size, then the one under the same
    first namespace component), else to the only colour topic when the recording has one colour
    and one depth topic. It is *aligned* when it has the
    colour camera's frame and size (used pixel for pixel), else *registered*: re-projected into the
    colour camera with its own CameraInfo and the tf between the two optical frames. A depth topic
    without a colour partner (or that cannot be registered) becomes a depth-only camera.
    """
    plan = _ImagePlan()
    info: dict[str, dict] = {}
    for conn in reader.connections:
        if conn.topic not in topics.image or conn.topic in info:
            continue
        msg = _peek(reader, conn, path)
        if msg is None:
            continue
        depth = is_depth_message(msg, conn.msgtype)
        if depth:
            size = _decode_depth(msg, conn.msgtype, conn.topic).shape
        elif conn.msgtype.endswith("CompressedImage"):
            size = compressed_to_rgb(msg, conn.topic).shape[:2]
        else:
            size = (int(msg.height), int(msg.width))
        info[conn.topic] = {"depth": depth, "frame_id": strip_frame(msg.header.frame_id), "size": tuple(size), "t": _msg_time(msg, 0, cfg)}
    colour = [tp for tp in topics.image if tp in info and not info[tp]["depth"]]
    depth_topics = [tp for tp in topics.image if tp in info and info[tp]["depth"]]
    for tp in cfg.depth_pairs:
        if tp not in depth_topics:
            raise ImporterError(f"{path}: depth_pairs.{tp}: expected a depth image topic among {depth_topics}, found {'a colour topic' if tp in colour else 'no such image topic'}")
    for d in depth_topics:
        di = info[d]
        if d in cfg.depth_pairs:
            c = cfg.depth_pairs[d]
            if c is not None and c not in colour:
                raise ImporterError(f"{path}: depth_pairs.{d}: expected a colour image topic among {colour}, found {c!r}")
        else:
            same = [c for c in colour if info[c]["frame_id"] and info[c]["frame_id"] == di["frame_id"]]
            if len(same) > 1:
                same = [c for c in same if info[c]["size"] == di["size"]] or same
            if len(same) > 1:  # e.g. /front/image_raw for /front/depth/image_raw
                root = d.strip("/").split("/")[0]
                same = [c for c in same if c.strip("/").split("/")[0] == root] or same
            if len(same) > 1:
                raise ImporterError(f"{path}: {d}: expected one colour topic with frame_id {di['frame_id']!r} to attach the depth to, found {same}; name it in depth_pairs")
            c = same[0] if same else (colour[0] if len(colour) == 1 and len(depth_topics) == 1 else None)
        if c is not None and c in plan.colour_depth:
            raise ImporterError(f"{path}: {d}: expected one depth topic per colour topic, found {plan.colour_depth[c]} and {d} both for {c}; set depth_pairs")
        if c is None:
            plan.depth[d] = _DepthPair(None)
            warnings.append(f"{d}: depth images without a colour camera: imported as camera {_camera_name(d)!r} (grey picture of the depth)")
            continue
        ci = info[c]
        K_c, how = _intrinsics(c, ci["size"], st.camera_info)
        if ci["frame_id"] == di["frame_id"] and ci["size"] == di["size"]:
            plan.depth[d], plan.colour_depth[c], plan.colour_mode[c] = _DepthPair(c), d, "aligned"
            plan.converter[c] = lambda depth: depth
            continue
        # registration: the depth camera's own intrinsics and the transform between the cameras
        dinfo = _camera_info_for(d, st.camera_info, strict=True)
        T_bc = _sensor_T(ci["frame_id"], c, ci["t"], st, cfg)
        T_bd = _sensor_T(di["frame_id"], d, di["t"], st, cfg)
        why = None
        if how is not None:
            why = f"no CameraInfo for {c}"
        elif dinfo is None or (dinfo["width"], dinfo["height"]) != (di["size"][1], di["size"][0]):
            why = f"no CameraInfo of {di['size'][1]}x{di['size'][0]} in the namespace of {d}"
        elif T_bc is None or T_bd is None:
            why = f"no transform between {ci['frame_id']!r} and {di['frame_id']!r}"
        if why is not None:
            plan.depth[d] = _DepthPair(None)
            warnings.append(f"{d}: depth cannot be registered to {c} ({why}): imported as camera {_camera_name(d)!r}")
            continue
        T_cd = invert(T_bc) @ T_bd
        K_d = dinfo["K"]
        plan.depth[d], plan.colour_depth[c], plan.colour_mode[c] = _DepthPair(c), d, "registered"
        plan.K[c] = K_c
        plan.converter[c] = lambda depth, K_d=K_d, K_c=K_c, T_cd=T_cd, size=ci["size"]: register_depth(depth, K_d, K_c, T_cd, size)
    return plan


class _DepthMatcher:
    """Pairs a colour stream with the depth image nearest in time (within ``tol_ns``) while both
    stream by: a colour image waits until a depth image stamped at or after it has arrived (no
    nearer one can follow, stamps being in order per topic), or until the stream is ``_WAIT_NS``
    past it. Depth images are kept only as long as a coming colour image may still want them.
    """

    _WAIT_NS = 1_000_000_000

    def __init__(self, tol_ns: int, convert) -> None:
        self.tol = int(tol_ns)
        self.convert = convert
        self.depths: deque = deque()  # (t, depth)
        self.pending: deque = deque()  # (k, t, frame_id, rgb)
        self.last_depth_t: int | None = None
        self.last_colour_t: int | None = None
        self.now = -(1 << 62)
        self.matched = 0
        self.unmatched = 0

    def add_colour(self, k: int, t: int, frame_id: str, rgb: np.ndarray) -> list:
        self.pending.append((k, t, frame_id, rgb))
        self.last_colour_t = t
        self.now = max(self.now, t)
        return self._resolve(False)

    def add_depth(self, t: int, depth: np.ndarray) -> list:
        self.depths.append((t, depth))
        self.last_depth_t = t if self.last_depth_t is None else max(self.last_depth_t, t)
        self.now = max(self.now, t)
        out = self._resolve(False)
        # drop depth images no coming colour image can use (those come at or after last_colour_t)
        keep_from = max(self.last_colour_t if self.last_colour_t is not None else self.now - self._WAIT_NS, self.now - self._WAIT_NS) - self.tol
        if self.pending:
            keep_from = min(keep_from, self.pending[0][1] - self.tol)
        while self.depths and self.depths[0][0] < keep_from:
            self.depths.popleft()
        return out

    def flush(self) -> list:
        return self._resolve(True)

    def _resolve(self, final: bool) -> list:
        out = []
        while self.pending:
            k, t, frame_id, rgb = self.pending[0]
            ready = self.last_depth_t is not None and self.last_depth_t >= t
            if not (final or ready or self.now - t > self.tol + self._WAIT_NS):
                break
            best, best_dt = None, self.tol + 1
            for td, depth in self.depths:
                dt = abs(td - t)
                if dt < best_dt:
                    best, best_dt = depth, dt
            self.pending.popleft()
            if best is None:
                self.unmatched += 1
                out.append((k, t, frame_id, rgb, None))
            else:
                self.matched += 1
                out.append((k, t, frame_id, rgb, self.convert(best)))
        return out


def import_bag(path, out_dir, config: BagImportConfig | None = None, progress: Progress | None = None, overwrite: bool = False) -> Path:
    """Import a ROS1 / ROS2 / MCAP recording into ``<out_dir>/<name>`` (see the module docstring).

    Args:
        path: ``.bag`` file, ROS2 bag folder, or ``.mcap`` / ``.db3`` file.
        out_dir: folder for the session.
        config: what to read (default: topics found by type).
        progress: ``callable(stage, done, total)``.
        overwrite: replace an existing session of that name.

    Returns:
        the session folder.

    Raises:
        ImporterError: unreadable / truncated recording, missing topic, wrong message type, no
            poses, a cloud without x / y / z, ... (no session is left behind).
    """
    from terrainstudio.sessions import SessionWriter

    cfg = (config or BagImportConfig()).check()
    p = Path(path)
    reader = open_bag(p)
    try:
        topics = _resolve_topics(reader, cfg, p)
        st = _pass1(reader, topics, cfg, p, progress)
        fr = _make_frames(st, topics, cfg, p)
        name = cfg.name or (p.name if p.is_dir() else p.stem)
        warnings: list[str] = fr.notes.pop("warnings")
        robot, robot_how = _choose_robot(reader, cfg, fr, warnings)
        with SessionWriter(out_dir, name, robot=robot, description=f"imported from {p.name}", overwrite=overwrite) as w:
            w.set_frames(fr.t, fr.pose, odom=fr.odom, imu=fr.imu, joints=fr.joints, joint_names=fr.joint_names, velocity=fr.velocity, gps=fr.gps)
            acc, counts = _pass2(reader, topics, cfg, p, st, fr, w, warnings, progress)
            if acc.n_scans:
                kfs = select_keyframes(fr.t, fr.pose, cfg.map)
                if progress is not None:
                    progress("keyframe heightmaps", 0, len(kfs))  # the world DEMs are built first
                for k, sparse, gt in keyframe_maps(acc, fr.t, fr.pose, kfs, cfg.map, progress=(lambda n: progress("keyframe heightmaps", n, len(kfs))) if progress else None):
                    w.add_keyframe(k, sparse, gt)
                counts["keyframes"] = int(len(kfs))
            w.manifest["source"] = {
                "importer": "bag",
                "path": str(p),
                "format": bag_format(p),
                "topics": dataclasses.asdict(topics),
                "robot": {"name": robot, "choice": robot_how},
                "georeference": fr.georef,
                "pose_source": {"asked": cfg.pose_source, "used": fr.notes["pose_source_used"], "choice": fr.notes["pose_source_choice"], "fusion": fr.notes.get("fusion")},
                "alignment": {
                    "frames": "one per pose sample" + (f", thinned to {cfg.frame_rate_hz} Hz" if cfg.frame_rate_hz else ""),
                    "imu_joints": f"nearest sample within {cfg.tolerance_s} s (NaN beyond)",
                    "clouds": f"nearest frame within {cfg.cloud_tolerance_s} s; points moved with the pose interpolated at the cloud stamp",
                    "images": f"nearest frame within {cfg.image_tolerance_s} s",
                    "depth": f"each colour image takes the depth image nearest in time within {cfg.depth_tolerance_s} s (NaN depth when none); aligned = same frame and size, registered = re-projected with the depth CameraInfo and tf",
                    "time_source": cfg.time_source,
                    **fr.notes,
                },
                "map": {k: v for k, v in dataclasses.asdict(cfg.map).items() if k != "extra"},
                "counts": counts,
                "warnings": warnings,
            }
    finally:
        reader.close()
    return w.path


def _choose_robot(reader, cfg: BagImportConfig, fr: _Frames, warnings: list) -> tuple[str, str]:
    """The session's robot: ``cfg.robot``, else the first of husky / jackal named in a topic, else
    tracked_flippers; a warning when the recorded joint states are not the robot's joints."""
    from terrainstudio.robots import load_robot

    if cfg.robot is not None:
        name, how = cfg.robot, "--robot"
    else:
        topics = " ".join(reader.topics).lower()
        name = next((n for n in ("husky", "jackal") if n in topics), "tracked_flippers")
        how = f"from the topic names ({name!r} in a topic)" if name != "tracked_flippers" else "default (no robot named in the topics; give --robot)"
    if fr.joint_names:
        own = set(load_robot(name).joint_names)
        other = [n for n in fr.joint_names if n not in own]
        if other:
            warnings.append(f"joint states {other} are not joints of robot {name!r} ({sorted(own) or 'none'}): stored, not used to place its mass points")
    return name, how


def _pass2(reader, topics: _Topics, cfg: BagImportConfig, path: Path, st: _Pass1, fr: _Frames, w, warnings: list, progress: Progress | None):
    want = set(topics.cloud) | set(topics.image)
    conns = [c for c in reader.connections if c.topic in want]
    total = sum(c.msgcount for c in conns)
    acc = ScanAccumulator(fr.pose[0, :3])
    T_wb = fr.T_world_base
    tol_c = int(cfg.cloud_tolerance_s * 1e9)
    tol_i = int(cfg.image_tolerance_s * 1e9)
    pending: dict[str, Any] = {"k": None, "chunks": []}
    counts = {"clouds": 0, "clouds_skipped": 0, "points": 0, "points_at_origin_dropped": 0, "points_dropped_by_range": 0, "images": {}, "images_skipped": 0}
    cams: dict[str, dict] = {}
    seen_per_topic: dict[str, int] = {}

    def flush():
        if pending["k"] is not None and pending["chunks"]:
            pts = np.concatenate(pending["chunks"])
            w.add_lidar_scan(pending["k"], pts)
        pending["k"], pending["chunks"] = None, []

    plan = _plan_images(reader, topics, cfg, path, st, warnings)
    matchers = {c: _DepthMatcher(int(cfg.depth_tolerance_s * 1e9), plan.converter[c]) for c in plan.colour_depth}
    counts["depth"] = {}

    def write_image(tp: str, k: int, t: int, frame_id: str, rgb: np.ndarray, depth: np.ndarray | None) -> None:
        if tp not in cams:
            name = _camera_name(tp)
            if any(c.get("name") == name for c in cams.values()):
                name = f"{name}_{len(cams)}"
            h, wd = rgb.shape[:2]
            K = plan.K.get(tp)
            if K is None:
                K, how = _intrinsics(tp, (h, wd), st.camera_info)
                if how:
                    warnings.append(how)
            T_bc = _sensor_T(frame_id, tp, t, st, cfg)
            if T_bc is None or (frame_id == cfg.base_frame and tp not in cfg.sensor_extrinsics):
                T_bc = _OPTICAL_FORWARD
                warnings.append(f"{tp}: no transform {cfg.base_frame} -> {frame_id}: camera assumed at base_link looking forward")
            w.add_camera(name, K, wd, h, T_bc)
            cams[tp] = {"name": name, "size": (h, wd), "depth": tp in matchers or tp in plan.depth}
        cam = cams[tp]
        if rgb.shape[:2] != cam["size"]:
            raise ImporterError(f"{path}: {tp}: expected images of {cam['size'][1]}x{cam['size'][0]} like the first, found {rgb.shape[1]}x{rgb.shape[0]}")
        if cam["depth"]:
            if depth is None:
                depth = np.full(cam["size"], np.nan, np.float32)
            elif depth.shape != cam["size"]:
                src = plan.colour_depth.get(tp, tp)
                raise ImporterError(f"{path}: {src}: expected depth images of {cam['size'][1]}x{cam['size'][0]} like camera {cam['name']}, found {depth.shape[1]}x{depth.shape[0]}")
            far = depth > _MAX_DEPTH_M
            if far.any():
                depth = np.where(far, np.nan, depth)
                counts["depth_beyond_max"] = counts.get("depth_beyond_max", 0) + int(far.sum())
        w.add_image(cam["name"], k, rgb, depth=depth if cam["depth"] else None)
        counts["images"][cam["name"]] = counts["images"].get(cam["name"], 0) + 1

    done = 0
    for conn, bag_t, raw in _iter_messages(reader, conns, path):
        tp = conn.topic
        msg = _deserialize(reader, raw, conn, path)
        t = _msg_time(msg, bag_t, cfg)
        frame_id = strip_frame(msg.header.frame_id)
        if tp in topics.cloud:
            pts = pointcloud2_to_xyzi(msg, tp)
            k = int(nearest_index(fr.t, [t], tol_c)[0])
            T_bs = _sensor_T(frame_id, tp, t, st, cfg)
            if T_bs is None:
                raise ImporterError(f"{path}: {tp}: expected a transform {cfg.base_frame} -> {frame_id} (tf or sensor_extrinsics), found none")
            if k < 0:
                counts["clouds_skipped"] += 1
            else:
                pts = range_filter(pts, cfg.map, counts)
                p_base = pts[:, :3].astype(np.float64) @ T_bs[:3, :3].T + T_bs[:3, 3]
                Tw = interpolate_transforms(fr.t, T_wb, [t])[0]
                p_world = p_base @ Tw[:3, :3].T + Tw[:3, 3]
                acc.add(t, p_world, robot_z=float(Tw[2, 3]))
                Tk_inv = invert(T_wb[k])
                p_k = p_world @ Tk_inv[:3, :3].T + Tk_inv[:3, 3]
                out = np.empty((len(pts), 4), np.float32)
                out[:, :3] = p_k
                out[:, 3] = pts[:, 3]
                if pending["k"] is not None and k != pending["k"]:
                    flush()
                pending["k"] = k
                pending["chunks"].append(out)
                counts["clouds"] += 1
                counts["points"] += int(len(out))
        elif tp in plan.depth:
            pair = plan.depth[tp]
            depth = _decode_depth(msg, conn.msgtype, tp)
            if pair.colour is not None:
                for item in matchers[pair.colour].add_depth(t, depth):
                    write_image(pair.colour, *item)
            else:  # a depth-only camera
                n_seen = seen_per_topic.get(tp, 0)
                seen_per_topic[tp] = n_seen + 1
                if n_seen % int(cfg.image_every) == 0:
                    k = int(nearest_index(fr.t, [t], tol_i)[0])
                    if k < 0:
                        counts["images_skipped"] += 1
                    else:
                        if pair.gray_max is None:
                            finite = depth[np.isfinite(depth)]
                            pair.gray_max = float(np.percentile(finite, 99)) if finite.size else 10.0
                        write_image(tp, k, t, frame_id, depth_to_gray(depth, pair.gray_max), depth)
        else:
            n_seen = seen_per_topic.get(tp, 0)
            seen_per_topic[tp] = n_seen + 1
            if n_seen % int(cfg.image_every) == 0:
                k = int(nearest_index(fr.t, [t], tol_i)[0])
                rgb = compressed_to_rgb(msg, tp) if conn.msgtype.endswith("CompressedImage") else image_to_rgb(msg, tp)
                if k < 0:
                    counts["images_skipped"] += 1
                elif tp in matchers:
                    for item in matchers[tp].add_colour(k, t, frame_id, rgb):
                        write_image(tp, *item)
                else:
                    write_image(tp, k, t, frame_id, rgb, None)
        done += 1
        if progress is not None and done % 50 == 0:
            progress("pass 2: clouds, images", done, total)
    flush()
    for tp, m in matchers.items():
        for item in m.flush():
            write_image(tp, *item)
        cam = cams.get(tp)
        if cam is not None:
            counts["depth"][cam["name"]] = {"matched": m.matched, "without_depth": m.unmatched, "mode": plan.colour_mode[tp], "depth_topic": plan.colour_depth[tp]}
    if progress is not None:
        progress("pass 2: clouds, images", total, total)
    return acc, counts
