"""ROS message -> numpy conversions (messages as deserialised by ``rosbags``; no ROS needed).

Each function takes the message object and names the topic in its errors.
"""

from __future__ import annotations

import numpy as np

from .errors import ImporterError

__all__ = [
    "stamp_ns",
    "pointcloud2_to_xyzi",
    "image_to_rgb",
    "image_to_depth",
    "compressed_to_rgb",
    "compressed_depth_to_depth",
    "is_depth_message",
    "depth_to_gray",
    "strip_frame",
    "SUPPORTED_TYPES",
]

# PointField datatypes -> numpy
_PF = {1: "i1", 2: "u1", 3: "i2", 4: "u2", 5: "i4", 6: "u4", 7: "f4", 8: "f8"}
_INTENSITY_NAMES = ("intensity", "i", "reflectivity", "signal")

# the message types the bag importer understands, by role
SUPPORTED_TYPES = {
    "cloud": ("sensor_msgs/msg/PointCloud2",),
    "odom": ("nav_msgs/msg/Odometry",),
    "imu": ("sensor_msgs/msg/Imu",),
    "tf": ("tf2_msgs/msg/TFMessage",),
    "image": ("sensor_msgs/msg/Image", "sensor_msgs/msg/CompressedImage"),
    "camera_info": ("sensor_msgs/msg/CameraInfo",),
    "joint": ("sensor_msgs/msg/JointState",),
    "gps": ("sensor_msgs/msg/NavSatFix",),
}


def strip_frame(name: str) -> str:
    """ROS1 frame ids may carry a leading '/'; tf2 does not."""
    return name[1:] if name.startswith("/") else name


def stamp_ns(stamp) -> int:
    """``builtin_interfaces/Time`` (sec, nanosec) -> int ns."""
    return int(stamp.sec) * 1_000_000_000 + int(stamp.nanosec)


def pointcloud2_to_xyzi(msg, topic: str) -> np.ndarray:
    """``sensor_msgs/PointCloud2`` -> ``(P, 4)`` float32 x, y, z, intensity (NaN if absent).

    Handles any field order and offsets, padding (``point_step``, ``row_step``), both byte orders
    and organised clouds; points with a non-finite x, y or z are dropped.
    """
    fields = {f.name: f for f in msg.fields}
    missing = [n for n in ("x", "y", "z") if n not in fields]
    if missing:
        raise ImporterError(
            f"{topic}: expected a PointCloud2 with fields x, y, z, found fields {sorted(fields)} (missing {missing})"
        )
    order = ">" if msg.is_bigendian else "<"
    names, formats, offsets = [], [], []
    iname = next((n for n in _INTENSITY_NAMES if n in fields), None)
    for n in ("x", "y", "z") + ((iname,) if iname else ()):
        f = fields[n]
        if f.datatype not in _PF:
            raise ImporterError(f"{topic}: field {n!r}: expected a PointField datatype 1..8, found {f.datatype}")
        names.append(n)
        formats.append(order + _PF[f.datatype])
        offsets.append(int(f.offset))
    step = int(msg.point_step)
    width, height = int(msg.width), int(msg.height)
    n = width * height
    if n == 0:
        return np.zeros((0, 4), np.float32)
    data = np.asarray(msg.data, np.uint8)
    row_step = int(msg.row_step) or width * step
    if max(offsets) + 1 > step or len(data) < (height - 1) * row_step + width * step:
        raise ImporterError(
            f"{topic}: expected {height} rows of {row_step} bytes (point_step {step}), found {len(data)} bytes of data"
        )
    if row_step != width * step:
        data = data[: height * row_step].reshape(height, row_step)[:, : width * step].reshape(-1)
    dt = np.dtype({"names": names, "formats": formats, "offsets": offsets, "itemsize": step})
    rec = np.frombuffer(data[: n * step].tobytes() if not data.flags.c_contiguous else data[: n * step], dt, n)
    out = np.empty((n, 4), np.float32)
    out[:, 0] = rec["x"]
    out[:, 1] = rec["y"]
    out[:, 2] = rec["z"]
    out[:, 3] = rec[iname] if iname else np.nan
    good = np.isfinite(out[:, :3]).all(1)
    return out[good] if not good.all() else out


def _image_array(msg, topic: str, dtype, channels: int) -> np.ndarray:
    h, w, step = int(msg.height), int(msg.width), int(msg.step)
    itemsize = np.dtype(dtype).itemsize
    row = w * channels * itemsize
    data = np.asarray(msg.data, np.uint8)
    if step < row or len(data) < h * step:
        raise ImporterError(f"{topic}: expected {h} rows of >= {row} bytes ({msg.encoding}, {w} px), found step {step} and {len(data)} bytes")
    a = data[: h * step].reshape(h, step)[:, :row]
    big = bool(getattr(msg, "is_bigendian", 0))
    dt = np.dtype(dtype).newbyteorder(">" if big else "<") if itemsize > 1 else np.dtype(dtype)
    arr = np.ascontiguousarray(a).view(dt).reshape(h, w, channels) if channels > 1 else np.ascontiguousarray(a).view(dt).reshape(h, w)
    return arr.astype(np.dtype(dtype).newbyteorder("="), copy=False)


_RGB_ENCODINGS = {
    "rgb8": (np.uint8, 3, (0, 1, 2)),
    "bgr8": (np.uint8, 3, (2, 1, 0)),
    "8UC3": (np.uint8, 3, (2, 1, 0)),
    "rgba8": (np.uint8, 4, (0, 1, 2)),
    "bgra8": (np.uint8, 4, (2, 1, 0)),
    "8UC4": (np.uint8, 4, (2, 1, 0)),
    "mono8": (np.uint8, 1, None),
    "8UC1": (np.uint8, 1, None),
    "mono16": (np.uint16, 1, None),
}
DEPTH_ENCODINGS = ("16UC1", "32FC1")  # REP 118: uint16 millimetres, float32 metres (z along the optical axis)


def image_to_rgb(msg, topic: str) -> np.ndarray:
    """``sensor_msgs/Image`` -> ``(h, w, 3)`` uint8 RGB (mono images are replicated)."""
    enc = str(msg.encoding)
    if enc not in _RGB_ENCODINGS:
        raise ImporterError(f"{topic}: expected an image encoding among {sorted(_RGB_ENCODINGS)}, found {enc!r}")
    dtype, ch, order = _RGB_ENCODINGS[enc]
    a = _image_array(msg, topic, dtype, ch)
    if ch == 1:
        if dtype == np.uint16:
            a = (a >> 8).astype(np.uint8)
        return np.repeat(a[..., None], 3, axis=2)
    return np.ascontiguousarray(a[..., list(order)])


def image_to_depth(msg, topic: str) -> np.ndarray:
    """Depth ``sensor_msgs/Image`` (16UC1 mm or 32FC1 m) -> ``(h, w)`` float32 m, NaN unknown."""
    enc = str(msg.encoding)
    if enc == "16UC1":
        d = _image_array(msg, topic, np.uint16, 1).astype(np.float32) * np.float32(0.001)
    elif enc == "32FC1":
        d = _image_array(msg, topic, np.float32, 1).astype(np.float32)
    else:
        raise ImporterError(f"{topic}: expected a depth encoding among {DEPTH_ENCODINGS}, found {enc!r}")
    d[~(np.isfinite(d) & (d > 0))] = np.nan
    return d


def compressed_to_rgb(msg, topic: str) -> np.ndarray:
    """``sensor_msgs/CompressedImage`` (jpeg / png) -> ``(h, w, 3)`` uint8 RGB."""
    import cv2

    buf = np.asarray(msg.data, np.uint8)
    img = cv2.imdecode(buf, cv2.IMREAD_COLOR)
    if img is None:
        raise ImporterError(f"{topic}: expected JPEG or PNG data in a CompressedImage (format {msg.format!r}), found {len(buf)} undecodable bytes")
    return np.ascontiguousarray(img[..., ::-1])


def is_depth_message(msg, msgtype: str) -> bool:
    """A depth image: ``Image`` with encoding 16UC1 / 32FC1, or a ``CompressedImage`` of the
    compressed_depth_image_transport (format ``"<enc>; compressedDepth[ png|rvl]"``)."""
    if msgtype.endswith("CompressedImage"):
        return "compresseddepth" in str(msg.format).lower()
    return str(msg.encoding) in DEPTH_ENCODINGS


def compressed_depth_to_depth(msg, topic: str) -> np.ndarray:
    """compressed_depth_image_transport ``CompressedImage`` -> ``(h, w)`` float32 m, NaN unknown.

    The data is a 12-byte header (int32 format, float32 ``depthQuantA``, ``depthQuantB``) and a PNG:
    for ``16UC1`` the millimetres themselves; for ``32FC1`` a quantised inverse depth ``q``
    (``depth = A / (q - B)``, ``q = 0`` unknown). The ``rvl`` codec is not supported.
    """
    import cv2

    fmt = str(msg.format)
    enc = fmt.split(";", 1)[0].strip()
    codec = fmt.split(";", 1)[1].strip().lower() if ";" in fmt else "compresseddepth png"
    if "rvl" in codec:
        raise ImporterError(f"{topic}: expected compressedDepth png data, found format {fmt!r} (the rvl codec is not supported)")
    if enc not in DEPTH_ENCODINGS:
        raise ImporterError(f"{topic}: expected a compressedDepth encoding among {DEPTH_ENCODINGS}, found format {fmt!r}")
    buf = np.asarray(msg.data, np.uint8)
    if len(buf) <= 12:
        raise ImporterError(f"{topic}: expected a 12-byte compressedDepth header and PNG data, found {len(buf)} bytes")
    qa, qb = np.frombuffer(buf[4:12].tobytes(), "<f4")
    img = cv2.imdecode(buf[12:], cv2.IMREAD_UNCHANGED)
    if img is None or img.ndim != 2 or img.dtype != np.uint16:
        raise ImporterError(f"{topic}: expected a 16-bit single-channel PNG after the compressedDepth header, found {'undecodable data' if img is None else f'{img.dtype} {img.shape}'}")
    if enc == "16UC1":
        d = img.astype(np.float32) * np.float32(0.001)
    else:
        q = img.astype(np.float32)
        with np.errstate(divide="ignore", invalid="ignore"):
            d = np.float32(qa) / (q - np.float32(qb))
        d[img == 0] = np.nan
    d[~(np.isfinite(d) & (d > 0))] = np.nan
    return d


def depth_to_gray(depth: np.ndarray, max_depth: float) -> np.ndarray:
    """``(h, w)`` metres -> ``(h, w, 3)`` uint8 grey (near bright, ``max_depth`` and unknown black),
    the picture of a depth-only camera."""
    v = np.clip(1.0 - np.nan_to_num(depth, nan=max_depth) / max_depth, 0.0, 1.0)
    g = np.round(v * 255).astype(np.uint8)
    return np.repeat(g[..., None], 3, axis=2)
