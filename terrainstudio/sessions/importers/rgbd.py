"""Import RGB-D image folders (colour + depth pairs) as a session of one camera, for painting holds
and predicting on real images (``terrainstudio import rgbd``, docs/IMPORT.md).

Pairs: by an association file (TUM ``associate.py`` output: ``t_rgb rgb/x.png t_depth depth/x.png``),
else TUM's ``rgb.txt`` / ``depth.txt`` associated by nearest time (within 0.02 s), else by name in
a colour folder (``rgb``, ``color``, ``colour``, ``image``) and a depth folder (``depth``); names
match with ``rgb`` / ``color`` / ``depth`` / ``image`` tokens removed (``rgb_00012.jpg`` <->
``depth_00012.png``).

Depth conventions (``depth_format``), all giving z-depth in metres, 0 = unknown:

* ``tum``: 16-bit PNG, value / 5000 (TUM RGB-D benchmark);
* ``mm``: 16-bit PNG / PGM in millimetres (Kinect / RealSense exports, slambook);
* ``sun``: SUN RGB-D's 16-bit PNG, the value's bits rotated right by 3 (``(v >> 3) | (v << 13)``),
  then millimetres (as SUN RGB-D's ``read3dPoints.m``);
* ``nyu_raw``: NYU Depth v2 raw PGM, byte-swapped (as the toolbox's ``swapbytes``), Kinect
  disparity units: ``351.3 / (1092.5 - d)``, ``d >= 2047`` unknown (``depth_rel2depth_abs.m``);
* ``scale``: 16-bit values times ``depth_scale`` metres.

Poses (optional): the trajectory files of ``posefiles.py`` (TUM ``groundtruth.txt`` pairs by the
colour image's time, within 0.02 s), camera optical frames ``T_world_camera``. The session's
base_link is the camera turned to x forward, z up (``T_base_camera`` = the optical-forward
rotation), so the frames' roll, pitch, yaw are the camera's; each image's **tilt** (elevation of
the optical axis above the horizontal, doc 004's side channel) is derived from its pose:
``asin(z_optical . up)``. Without poses, ``tilt_deg`` (one value for all images) or none.
"""

from __future__ import annotations

import json
import re
from pathlib import Path
from typing import Callable

import numpy as np

from .errors import ImporterError
from .geometry import OPTICAL_FORWARD, invert, pose_from_transform
from .posefiles import natural_key, pair_poses, up_axis_rotation

__all__ = ["import_rgbd", "decode_depth", "read_intrinsics", "DEPTH_FORMATS", "DEFAULT_INTRINSICS"]

DEPTH_FORMATS = ("auto", "tum", "mm", "sun", "nyu_raw", "scale")
IMAGE_SUFFIXES = (".png", ".jpg", ".jpeg", ".pgm", ".ppm", ".bmp", ".tif", ".tiff")
# published default intrinsics (fx, fy, cx, cy) used when a convention is named and none are given
DEFAULT_INTRINSICS = {
    "tum": (525.0, 525.0, 319.5, 239.5),  # TUM RGB-D "ROS default" for the Kinect (640 x 480)
    "nyu_raw": (518.857901, 519.469611, 325.582449, 253.736166),  # NYU Depth v2 toolbox camera_params.m (colour)
}
Progress = Callable[[str, int, int], None]


def decode_depth(raw: np.ndarray, fmt: str, depth_scale: float | None = None) -> np.ndarray:
    """A depth image as stored -> ``(h, w)`` float32 metres, NaN unknown (see the module docstring)."""
    a = np.asarray(raw)
    if a.ndim == 3:
        raise ImporterError(f"depth: expected a single-channel depth image, found {a.shape[2]} channels")
    if fmt == "nyu_raw":
        d = a.astype(np.uint16).byteswap().astype(np.float64)
        with np.errstate(divide="ignore"):
            m = 351.3 / (1092.5 - d)
        m[(d >= 2047) | (m <= 0) | ~np.isfinite(m)] = np.nan
        return np.minimum(m, 10.0).astype(np.float32)
    if fmt == "sun":
        v = a.astype(np.uint16)
        m = ((v >> 3) | (v << 13)).astype(np.float64) / 1000.0
    elif fmt in ("tum", "mm", "scale"):
        if a.dtype.kind == "f":
            m = a.astype(np.float64)  # already metres (a float image)
        else:
            scale = {"tum": 1 / 5000.0, "mm": 1e-3}.get(fmt, depth_scale)
            if scale is None or not scale > 0:
                raise ImporterError(f"--depth-scale: expected metres per depth unit (> 0) for depth format scale, found {depth_scale}")
            m = a.astype(np.float64) * scale
    else:
        raise ImporterError(f"--depth-format: expected one of {DEPTH_FORMATS}, found {fmt!r}")
    m[~(m > 0) | ~np.isfinite(m)] = np.nan
    return m.astype(np.float32)


def read_intrinsics(path) -> tuple[float, float, float, float]:
    """``(fx, fy, cx, cy)`` from a text file (4 numbers, or a 3 x 3 matrix), a JSON file (``fx`` ...,
    ``K`` row-major, or Open3D's ``intrinsic_matrix`` column-major) or a ROS calibration YAML
    (``camera_matrix: data:``) / CameraInfo YAML (``K`` / ``k``)."""
    p = Path(path)
    if not p.is_file():
        raise ImporterError(f"{p}: expected an intrinsics file, found no such file")
    text = p.read_text()
    K = None
    if p.suffix.lower() == ".json":
        try:
            d = json.loads(text)
        except ValueError as exc:
            raise ImporterError(f"{p}: expected JSON intrinsics, found a syntax error: {exc}") from None
        if all(k in d for k in ("fx", "fy", "cx", "cy")):
            return float(d["fx"]), float(d["fy"]), float(d["cx"]), float(d["cy"])
        if "intrinsic_matrix" in d:  # Open3D PinholeCameraIntrinsic: column-major
            K = np.asarray(d["intrinsic_matrix"], float).reshape(3, 3).T
        elif "K" in d:
            K = np.asarray(d["K"], float).reshape(3, 3)
    elif p.suffix.lower() in (".yaml", ".yml"):
        import yaml

        d = yaml.safe_load(text) or {}
        cm = d.get("camera_matrix")
        vals = cm.get("data") if isinstance(cm, dict) else d.get("K", d.get("k"))
        if vals is not None:
            K = np.asarray(vals, float).reshape(3, 3)
    else:
        try:
            v = np.asarray(text.replace(",", " ").split(), float)
        except ValueError:
            raise ImporterError(f"{p}: expected 4 numbers (fx fy cx cy) or a 3 x 3 matrix, found text") from None
        if v.size == 4:
            return tuple(float(x) for x in v)  # type: ignore[return-value]
        if v.size == 9:
            K = v.reshape(3, 3)
        else:
            raise ImporterError(f"{p}: expected 4 numbers (fx fy cx cy) or a 3 x 3 matrix, found {v.size} numbers")
    if K is None:
        raise ImporterError(f"{p}: expected intrinsics (fx / fy / cx / cy, K, intrinsic_matrix or camera_matrix.data), found none of them")
    if not (K[0, 0] > 0 and K[1, 1] > 0 and np.allclose(K[2], [0, 0, 1])):
        raise ImporterError(f"{p}: expected a pinhole matrix [[fx, 0, cx], [0, fy, cy], [0, 0, 1]], found {K.tolist()}")
    return float(K[0, 0]), float(K[1, 1]), float(K[0, 2]), float(K[1, 2])


def _key(stem: str) -> str:
    return re.sub(r"(rgb|colou?r|image|img|depth)[_-]?", "", stem.lower()).strip("_-") or stem.lower()


def _listed(p: Path) -> list[tuple[float, str]]:
    """TUM ``rgb.txt`` / ``depth.txt``: ``(t, relative path)`` rows."""
    out = []
    for ln in p.read_text().splitlines():
        s = ln.split()
        if len(s) >= 2 and not ln.startswith("#"):
            try:
                out.append((float(s[0]), s[1]))
            except ValueError:
                continue
    return out


def _pairs(src: Path, colour_dir: str | None, depth_dir: str | None, associations, warnings: list) -> tuple[list[Path], list[Path], list[float] | None, str]:
    """``(colour paths, depth paths, colour times or None, how)``."""
    if associations is not None:
        a = Path(associations)
        if not a.is_file():
            raise ImporterError(f"{a}: expected an association file (t_rgb rgb.png t_depth depth.png a line), found no such file")
        rows = []
        for lineno, ln in enumerate(a.read_text().splitlines(), 1):
            s = ln.split()
            if not s or ln.lstrip().startswith("#"):
                continue
            if len(s) < 4:
                raise ImporterError(f"{a}: line {lineno}: expected 't_rgb rgb_file t_depth depth_file', found {len(s)} fields")
            try:
                rows.append((float(s[0]), s[1], s[3]))
            except ValueError:
                raise ImporterError(f"{a}: line {lineno}: expected a time first, found {s[0]!r}") from None
        if not rows:
            raise ImporterError(f"{a}: expected associations, found none")
        return [src / r[1] for r in rows], [src / r[2] for r in rows], [r[0] for r in rows], f"association file {a.name}"
    if (src / "rgb.txt").is_file() and (src / "depth.txt").is_file():
        rgb, dep = _listed(src / "rgb.txt"), _listed(src / "depth.txt")
        td = np.array([t for t, _ in dep])
        c, d, ts = [], [], []
        for t, f in rgb:
            j = int(np.abs(td - t).argmin())
            if abs(td[j] - t) <= 0.02:
                c.append(src / f)
                d.append(src / dep[j][1])
                ts.append(t)
        if len(c) < len(rgb):
            warnings.append(f"{len(rgb) - len(c)} of {len(rgb)} colour images without a depth image within 0.02 s (rgb.txt / depth.txt): not imported")
        return c, d, ts, "TUM rgb.txt / depth.txt, nearest time within 0.02 s"
    cdir = src / colour_dir if colour_dir else next((src / n for n in ("rgb", "color", "colour", "image", "images") if (src / n).is_dir()), None)
    ddir = src / depth_dir if depth_dir else (src / "depth" if (src / "depth").is_dir() else None)
    if cdir is None or ddir is None or not cdir.is_dir() or not ddir.is_dir():
        raise ImporterError(f"{src}: expected a colour folder (rgb / color / colour / image, or --colour-dir) and a depth folder (depth, or --depth-dir), "
                            f"an association file (--associations) or TUM rgb.txt + depth.txt, found {sorted(q.name for q in src.iterdir()) if src.is_dir() else 'no folder'}")
    cs = sorted((q for q in cdir.iterdir() if q.suffix.lower() in IMAGE_SUFFIXES), key=lambda q: natural_key(q.name))
    ds = {_key(q.stem): q for q in ddir.iterdir() if q.suffix.lower() in IMAGE_SUFFIXES}
    c = [q for q in cs if _key(q.stem) in ds]
    if not c:
        raise ImporterError(f"{src}: expected colour images in {cdir.name} with depth images of the same name in {ddir.name}, found no pair")
    if len(c) < len(cs):
        warnings.append(f"{len(cs) - len(c)} colour images without a depth image of the same name: not imported ({', '.join(q.name for q in cs if q not in c)[:120]})")
    return c, [ds[_key(q.stem)] for q in c], None, f"by name ({cdir.name} / {ddir.name})"


def import_rgbd(
    folder,
    out_dir,
    colour_dir: str | None = None,
    depth_dir: str | None = None,
    associations=None,
    depth_format: str = "auto",
    depth_scale: float | None = None,
    intrinsics=None,
    fx: float | None = None,
    fy: float | None = None,
    cx: float | None = None,
    cy: float | None = None,
    poses=None,
    pose_format: str = "auto",
    up: str = "z",
    tilt_deg: float | None = None,
    every: int = 1,
    frame_period_s: float = 0.1,
    name: str | None = None,
    robot: str = "tracked_flippers",
    camera: str = "rgbd",
    overwrite: bool = False,
    progress: Progress | None = None,
) -> Path:
    """Import an RGB-D folder into ``<out_dir>/<name>`` (see the module docstring).

    Intrinsics: ``intrinsics`` (a file, :func:`read_intrinsics`), else ``fx, fy, cx, cy`` (``fy``
    defaults to ``fx``, ``cx, cy`` to the image centre), else the named convention's published
    defaults (:data:`DEFAULT_INTRINSICS`, a warning), else an error.

    Returns:
        the session folder: one camera ``camera`` with colour, depth and (with poses or
        ``tilt_deg``) tilt per image; one frame per image pair.
    """
    import cv2

    from terrainstudio.sessions import SessionWriter

    src = Path(folder)
    if not src.is_dir():
        raise ImporterError(f"{src}: expected an RGB-D folder, found {'a file' if src.exists() else 'no such path'}")
    if depth_format not in DEPTH_FORMATS:
        raise ImporterError(f"--depth-format: expected one of {DEPTH_FORMATS}, found {depth_format!r}")
    if int(every) < 1:
        raise ImporterError(f"--every: expected an integer >= 1, found {every}")
    warnings: list[str] = []
    colour, depth, times, how = _pairs(src, colour_dir, depth_dir, associations, warnings)
    fmt = depth_format
    if fmt == "auto":
        tum = (src / "rgb.txt").is_file() or "association" in how
        fmt = "scale" if depth_scale is not None else "tum" if tum else "mm"
        warnings.append(f"depth format auto: {fmt} ({'TUM layout' if tum else '--depth-scale' if depth_scale is not None else 'millimetres assumed'}); name it with --depth-format")
    sel = np.arange(0, len(colour), int(every))
    colour, depth = [colour[i] for i in sel], [depth[i] for i in sel]
    times = [times[i] for i in sel] if times is not None else None
    for q in colour[:1] + depth[:1]:
        if not q.is_file():
            raise ImporterError(f"{q}: expected an image file, found no such file")

    # poses: camera optical frames in the file's world
    T_wc = None
    if poses is not None:
        kept, t_p, T_in, is_base = pair_poses(src, poses, colour, pose_format, frame_period_s, warnings) if not _tum_timed(poses, pose_format, times) else _pair_by_time(poses, pose_format, colour, times, warnings)
        keep = {q: i for i, q in enumerate(kept)}
        idx = [i for i, q in enumerate(colour) if q in keep]
        colour, depth = [colour[i] for i in idx], [depth[i] for i in idx]
        times = [times[i] for i in idx] if times is not None else None
        T_in = np.asarray(T_in)[[keep[q] for q in colour]]
        T_wc = up_axis_rotation(up) @ T_in
        if is_base:  # a CSV holds base_link poses: the camera looks forward from it
            T_wc = T_wc @ OPTICAL_FORWARD
    if not colour:
        raise ImporterError(f"{src}: expected colour + depth pairs with poses, found none")
    t = (np.round(np.asarray(times) * 1e9).astype(np.int64) if times is not None else np.round(np.arange(len(colour)) * frame_period_s * 1e9).astype(np.int64))
    if np.any(np.diff(t) <= 0):
        raise ImporterError(f"{src}: expected increasing image times, found a repeated or decreasing one")
    if T_wc is not None:
        T_wb = T_wc @ invert(OPTICAL_FORWARD)
        pose = pose_from_transform(T_wb)
        tilt = np.arcsin(np.clip(T_wc[:, 2, 2], -1.0, 1.0))  # the optical axis' elevation
    else:
        pose = np.zeros((len(colour), 6))
        tilt = None
        if tilt_deg is not None:
            pose[:, 4] = -np.radians(tilt_deg)  # base_link pitched: a camera looking down has a negative tilt
            tilt = np.full(len(colour), np.radians(tilt_deg))

    first = cv2.imread(str(colour[0]), cv2.IMREAD_COLOR)
    if first is None:
        raise ImporterError(f"{colour[0]}: expected a readable colour image, found none that OpenCV could decode")
    h, w = first.shape[:2]
    if intrinsics is not None:
        fx_, fy_, cx_, cy_ = read_intrinsics(intrinsics)
        k_how = f"file {Path(intrinsics).name}"
    elif fx is not None:
        fx_, fy_, cx_, cy_ = float(fx), float(fy if fy is not None else fx), float(cx if cx is not None else (w - 1) / 2), float(cy if cy is not None else (h - 1) / 2)
        k_how = "flags"
    elif fmt in DEFAULT_INTRINSICS:
        fx_, fy_, cx_, cy_ = DEFAULT_INTRINSICS[fmt]
        k_how = f"{fmt} defaults"
        warnings.append(f"intrinsics: the {fmt} defaults fx {fx_}, fy {fy_}, cx {cx_}, cy {cy_} (give --intrinsics or --fx ... for your camera)")
    else:
        raise ImporterError("intrinsics: expected --intrinsics FILE or --fx [--fy --cx --cy], found neither (no published defaults for depth format " + repr(fmt) + ")")
    K = np.array([[fx_, 0.0, cx_], [0.0, fy_, cy_], [0.0, 0.0, 1.0]])
    session_name = name or src.name
    counts = {"images": 0, "depth_known_fraction": 0.0, "depth_beyond_max": 0}
    with SessionWriter(out_dir, session_name, robot=robot, description=f"RGB-D images from {src.name}", overwrite=overwrite) as wr:
        wr.set_frames(t, pose)
        wr.add_camera(camera, K, w, h, OPTICAL_FORWARD)
        known = 0.0
        for k, (cp, dp) in enumerate(zip(colour, depth)):
            bgr = cv2.imread(str(cp), cv2.IMREAD_COLOR)
            raw = cv2.imread(str(dp), cv2.IMREAD_UNCHANGED)
            if bgr is None or raw is None:
                raise ImporterError(f"{cp if bgr is None else dp}: expected a readable image, found none that OpenCV could decode")
            if bgr.shape[:2] != (h, w) or raw.shape[:2] != (h, w):
                bad = cp if bgr.shape[:2] != (h, w) else dp
                raise ImporterError(f"{bad}: expected {w}x{h} like {colour[0].name}, found {(bgr if bad == cp else raw).shape[1]}x{(bgr if bad == cp else raw).shape[0]}")
            if raw.ndim == 3:
                raise ImporterError(f"{dp}: expected a single-channel depth image, found {raw.shape[2]} channels (is it a colour image?)")
            d = decode_depth(raw, fmt, depth_scale)
            far = d > 65.535
            if far.any():
                counts["depth_beyond_max"] += int(far.sum())
                d[far] = np.nan
            known += float(np.isfinite(d).mean())
            wr.add_image(camera, k, bgr[..., ::-1], depth=d, tilt=None if tilt is None else float(tilt[k]))
            if progress is not None:
                progress("images", k + 1, len(colour))
        counts["images"] = len(colour)
        counts["depth_known_fraction"] = round(known / len(colour), 4)
        wr.manifest["source"] = {
            "importer": "rgbd",
            "path": str(src),
            "pairs": how,
            "depth_format": fmt,
            "depth_scale": depth_scale,
            "intrinsics": {"fx": fx_, "fy": fy_, "cx": cx_, "cy": cy_, "from": k_how},
            "poses": str(poses) if poses is not None else None,
            "up": up,
            "tilt": "from the camera poses (optical axis elevation)" if T_wc is not None else (f"{tilt_deg} deg (given)" if tilt_deg is not None else None),
            "files": [[c.name, d.name] for c, d in zip(colour, depth)],
            "counts": counts,
            "warnings": warnings,
        }
    return wr.path


def _tum_timed(poses, pose_format: str, times) -> bool:
    """Pair TUM poses by the colour images' times (when the images have times)."""
    if times is None or Path(poses).is_dir():
        return False
    from .posefiles import read_pose_file

    return read_pose_file(poses, pose_format).fmt == "tum"


def _pair_by_time(poses, pose_format: str, colour: list[Path], times: list[float], warnings: list):
    """TUM ``groundtruth.txt`` against the colour images' times: the nearest pose within 0.02 s."""
    from .posefiles import read_pose_file

    pf = read_pose_file(poses, pose_format)
    tp = pf.t_ns * 1e-9
    ti = np.asarray(times)
    j = np.abs(tp[None, :] - ti[:, None]).argmin(1)
    ok = np.abs(tp[j] - ti) <= 0.02
    if not ok.all():
        warnings.append(f"{int((~ok).sum())} of {len(colour)} images without a pose within 0.02 s in {Path(poses).name}: not imported")
    return [c for c, o in zip(colour, ok) if o], np.round(ti[ok] * 1e9).astype(np.int64), pf.T[j[ok]], False
