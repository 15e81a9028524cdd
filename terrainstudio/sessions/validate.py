"""Validate a session folder against format v1: every file and field.

``validate_session(path)`` never raises: whatever is wrong (even a bug in the checker) comes back
as :class:`Problem` objects naming the file, the field, what was expected and what was found.

Checked:

* the folder and ``manifest.json`` (presence, JSON syntax, schema: every key, type and range;
  ``schema_version`` 1; camera intrinsics and rigid extrinsics; grids);
* the manifest's ``files`` registry: every listed file exists inside the session, has a readable
  ``.npy`` header and the listed dtype and shape; every array file on disk is listed; truth files
  (and only they) live below ``truth/`` and are marked ``truth``;
* every array against the format's dtype and shape (resolved from the manifest's counts);
* contents of the index arrays: strictly increasing timestamps that match ``time``, finite poses /
  odometry / IMU / velocity, flipper modes and truth classes within their name lists, keyframe /
  lidar / camera frame indices in range and ordered, lidar offsets consistent with the points;
* (``check_contents``) the big arrays in chunks without loading them whole: no infinite heights,
  finite lidar x, y, z, truth classes in range;
* (``check_images``) every image file: presence, PNG / JPEG header, size against the camera's
  width x height (the intrinsics' image size), RGB 8-bit, depth 16-bit single channel, truth masks
  8-bit single channel; with ``check_contents`` too, a sample of them **decoded** in full
  (:data:`DECODE_SAMPLE` per camera and kind: the first, the last and evenly spaced ones between),
  so a file with a valid header and a broken body is caught before the session is served (the
  server's catalogue and ``terrainstudio validate`` run this full check);
* no symbolic link anywhere in the session folder (manifest, arrays, images, ``derived/``) leads
  outside it; the manifest nests at most :data:`MAX_MANIFEST_DEPTH` levels; the robot name is a
  shipped robot (:func:`~terrainstudio.robots.list_robots`) or a ``.yaml`` file inside the session.
"""

from __future__ import annotations

import json
import math
import os
import re
import struct
from pathlib import Path

import numpy as np

from . import format as F
from .errors import Problem

__all__ = ["validate_session", "validate_cached", "session_stamp", "find_sessions", "is_session_dir", "sample_indices", "robot_file",
           "DECODE_SAMPLE", "MAX_MANIFEST_DEPTH"]

_INT = (int,)

#: images of each camera and kind (rgb, depth, truth masks) that ``check_images`` decodes in full:
#: the first, the last and evenly spaced ones between
DECODE_SAMPLE = 8
#: the deepest nesting of arrays / objects a manifest may have (v1 manifests nest 5 levels)
MAX_MANIFEST_DEPTH = 32
#: the largest manifest read (bytes)
MAX_MANIFEST_BYTES = 64 * 1024 * 1024
_JSON_STRING = re.compile(r'"(?:[^"\\]|\\.)*"')
_JSON_BRACKET = re.compile(r"[\[\]{}]")


def _json_depth(text: str) -> int:
    """The deepest nesting of ``[`` / ``{`` in JSON text (strings skipped), without recursion."""
    depth = deepest = 0
    for mt in _JSON_BRACKET.finditer(_JSON_STRING.sub("", text)):
        if mt.group() in "[{":
            depth += 1
            deepest = max(deepest, depth)
        else:
            depth -= 1
    return deepest


def sample_indices(n: int, k: int = DECODE_SAMPLE) -> list[int]:
    """The ``min(n, k)`` image indices the validator decodes: 0, n - 1 and evenly spaced between."""
    if n <= 0:
        return []
    return sorted({int(round(x)) for x in np.linspace(0, n - 1, min(n, k))})


def _is_int(v) -> bool:
    return isinstance(v, int) and not isinstance(v, bool)


def _d(v) -> dict:
    """``v`` if it is a dict, else ``{}`` (a manifest value of the wrong type is reported where it
    is checked; the rest of the checks go on without it)."""
    return v if isinstance(v, dict) else {}


def _l(v) -> list:
    return v if isinstance(v, list) else []


def _is_num(v) -> bool:
    return isinstance(v, (int, float)) and not isinstance(v, bool) and math.isfinite(v)


def _png_header(path: Path) -> tuple[int, int, int, int] | None:
    """``(width, height, bit_depth, colour_type)`` of a PNG from its IHDR chunk (None: not a PNG)."""
    with open(path, "rb") as f:
        head = f.read(29)
    if len(head) < 29 or head[:8] != b"\x89PNG\r\n\x1a\n" or head[12:16] != b"IHDR":
        return None
    w, h, bd, ct = struct.unpack(">IIBB", head[16:26])
    return w, h, bd, ct


_PNG_COLOUR = {0: "grey", 2: "RGB", 3: "palette", 4: "grey+alpha", 6: "RGBA"}


class _Checker:
    def __init__(self, root: Path, check_images: bool, check_contents: bool):
        self.root = root
        self.check_images = check_images
        self.check_contents = check_contents
        self.problems: list[Problem] = []
        self.m: dict = {}
        self.files: dict = {}
        self.present: dict[str, tuple] = {}  # rel -> (dtype, shape, offset) of arrays with a good header
        self.bad_cams: set[str] = set()  # cameras whose manifest entry is too broken to check further

    # ------------------------------------------------------------------ helpers
    def add(self, file: str, field: str, expected: str, found: str, message: str = "", severity: str = "error") -> None:
        self.problems.append(Problem(file, field, expected, found, message, severity))

    def need(self, obj: dict, key: str, kind, where: str, expected: str, file: str = F.MANIFEST) -> object:
        """Check ``obj[key]`` with predicate ``kind``; returns the value or None (after adding a problem)."""
        path = f"{where}.{key}" if where else key
        if not isinstance(obj, dict) or key not in obj:
            self.add(file, path, expected, "no such key", f"{file}: required key '{path}' is missing")
            return None
        v = obj[key]
        if not kind(v):
            self.add(file, path, expected, f"{type(v).__name__} {json.dumps(v)[:80]}", f"{file}: '{path}' should be {expected}")
            return None
        return v

    # ------------------------------------------------------------------ top
    def run(self) -> list[Problem]:
        root = self.root
        if not root.exists():
            self.add(".", "folder", "a session folder", "nothing at this path", f"{root}: no such folder")
            return self.problems
        if not root.is_dir():
            self.add(".", "folder", "a session folder", "a file", f"{root}: is a file, not a session folder")
            return self.problems
        if not self.links():
            return self.problems
        if not self.manifest():
            return self.problems
        self.registry()
        self.arrays()
        self.contents()
        if self.check_images:
            self.images()
        return self.problems

    # ------------------------------------------------------------------ links
    def links(self) -> bool:
        """No symbolic link in the folder leads outside it (False: the folder itself is one such)."""
        root = Path(os.path.realpath(self.root))
        bad: list[tuple[str, str]] = []
        for d, dirs, files in os.walk(self.root, followlinks=False):
            for name in dirs + files:
                p = os.path.join(d, name)
                if os.path.islink(p):
                    target = Path(os.path.realpath(p))
                    if not target.is_relative_to(root):
                        bad.append((os.path.relpath(p, self.root), os.readlink(p)))
            if len(bad) > 1000:
                break
        for rel, target in bad[:20]:
            self.add(rel, "symlink", "a file or link inside the session folder", f"a link to {target}", f"{rel} is a symbolic link that leads outside the session")
        if len(bad) > 20:
            self.add(".", "symlink", "no links leading outside the session", f"{len(bad)} such links", "")
        return True

    # ------------------------------------------------------------------ manifest
    def manifest(self) -> bool:
        p = self.root / F.MANIFEST
        if not p.is_file():
            self.add(F.MANIFEST, "file", "manifest.json in the session folder", "no such file", f"{self.root}: manifest.json is missing (not a session, or an unfinished write)")
            return False
        if not Path(os.path.realpath(p)).is_relative_to(Path(os.path.realpath(self.root))):
            return False  # reported by links()
        if p.stat().st_size > MAX_MANIFEST_BYTES:
            self.add(F.MANIFEST, "file", f"at most {MAX_MANIFEST_BYTES} bytes", f"{p.stat().st_size} bytes", "manifest.json is too large")
            return False
        try:
            text = p.read_text()
        except (OSError, UnicodeDecodeError) as exc:
            self.add(F.MANIFEST, "file", "a readable UTF-8 text file", str(exc))
            return False
        depth = _json_depth(text)
        if depth > MAX_MANIFEST_DEPTH:
            self.add(F.MANIFEST, "json", f"arrays / objects nested at most {MAX_MANIFEST_DEPTH} levels", f"{depth} levels", "manifest.json is nested too deeply")
            return False
        try:
            m = json.loads(text)
        except (RecursionError, ValueError) as exc:
            if not isinstance(exc, json.JSONDecodeError):
                self.add(F.MANIFEST, "json", "valid JSON", f"{type(exc).__name__}: {exc}"[:200], "manifest.json is not valid JSON")
                return False
            self.add(F.MANIFEST, "json", "valid JSON", f"syntax error at line {exc.lineno} column {exc.colno}: {exc.msg}", "manifest.json is not valid JSON")
            return False
        if not isinstance(m, dict):
            self.add(F.MANIFEST, "json", "a JSON object at the top level", type(m).__name__)
            return False
        self.m = m
        fmt = m.get("format")
        if fmt != F.FORMAT_NAME:
            self.add(F.MANIFEST, "format", repr(F.FORMAT_NAME), repr(fmt), "manifest.json does not declare the TerrainStudio session format")
        if "schema_version" not in m:
            self.add(F.MANIFEST, "schema_version", str(F.SCHEMA_VERSION), "no such key", "manifest.json has no schema_version")
            return False
        sv = m["schema_version"]
        if not _is_int(sv) or sv != F.SCHEMA_VERSION:
            self.add(F.MANIFEST, "schema_version", str(F.SCHEMA_VERSION), json.dumps(sv), f"unsupported schema_version {json.dumps(sv)}: this TerrainStudio reads version {F.SCHEMA_VERSION}")
            return False
        ok = True
        self.need(m, "name", lambda v: isinstance(v, str) and bool(v), "", "a non-empty string")
        self.need(m, "description", lambda v: isinstance(v, str), "", "a string")
        rob = self.need(m, "robot", lambda v: isinstance(v, dict), "", "an object {name, params}")
        if rob is not None:
            name = self.need(rob, "name", lambda v: isinstance(v, str) and bool(v), "robot", "a non-empty robot model name")
            if name is not None and robot_file(self.root, name) is None:
                from terrainstudio.robots import list_robots

                pathlike = any(c in name for c in "/\\") or name.startswith(".") or Path(name).suffix in (".yaml", ".yml")
                self.add(F.MANIFEST, "robot.name", f"a robot from {list_robots()} or a .yaml file inside the session", json.dumps(name)[:120],
                         "the manifest's robot is neither a shipped robot nor a description file in the session"
                         + ("" if pathlike else ": replay works, the robot's model (collisions, the pose solver) does not"),
                         "error" if pathlike else "warning")
            self.need(rob, "params", lambda v: isinstance(v, dict), "robot", "an object")
        self.need(m, "units", lambda v: isinstance(v, dict), "", "an object")
        self.need(m, "frames", lambda v: isinstance(v, dict), "", "an object")
        counts = self.need(m, "counts", lambda v: isinstance(v, dict), "", "an object")
        if counts is None:
            ok = False
        else:
            if self.need(counts, "frames", lambda v: _is_int(v) and v >= 1, "counts", "an integer >= 1") is None:
                ok = False
            for key in ("keyframes", "lidar_scans", "lidar_points"):
                if self.need(counts, key, lambda v: _is_int(v) and v >= 0, "counts", "an integer >= 0") is None:
                    ok = False
            if self.need(counts, "images", lambda v: isinstance(v, dict), "counts", "an object camera -> number of images") is None:
                ok = False
        tm = self.need(m, "time", lambda v: isinstance(v, dict), "", "an object {start_ns, end_ns, duration_s}")
        if tm is not None:
            self.need(tm, "start_ns", _is_int, "time", "an integer (ns)")
            self.need(tm, "end_ns", _is_int, "time", "an integer (ns)")
        ch = self.need(m, "channels", lambda v: isinstance(v, dict), "", "an object")
        str_list = lambda v: isinstance(v, list) and all(isinstance(s, str) for s in v)  # noqa: E731
        if ch is None:
            ok = False
        else:
            for key in ("joint_names", "flipper_mode_names", "foot_names"):
                if self.need(ch, key, str_list, "channels", "a list of strings") is None:
                    ok = False
        if "keyframes" not in m:
            self.add(F.MANIFEST, "keyframes", "an object (keyframe grid) or null", "no such key")
            ok = False
        elif m["keyframes"] is not None:
            if not self.grid(m["keyframes"], "keyframes", "base_link"):
                ok = False
            elif self.need(m["keyframes"], "feature_names", str_list, "keyframes", "a list of strings") is None:
                ok = False
        sensors = self.need(m, "sensors", lambda v: isinstance(v, dict), "", "an object {lidar, cameras}")
        if sensors is None:
            ok = False
        else:
            if "lidar" not in sensors:
                self.add(F.MANIFEST, "sensors.lidar", "an object or null", "no such key")
            elif sensors["lidar"] is not None and not isinstance(sensors["lidar"], dict):
                self.add(F.MANIFEST, "sensors.lidar", "an object or null", type(sensors["lidar"]).__name__)
            cams = self.need(sensors, "cameras", lambda v: isinstance(v, dict), "sensors", "an object name -> camera")
            if cams is None:
                ok = False
            else:
                for name, cam in cams.items():
                    if not self.camera(name, cam):
                        self.bad_cams.add(name)
        tr = self.need(m, "truth", lambda v: isinstance(v, dict), "", "an object")
        if tr is not None:
            self.need(tr, "class_names", str_list, "truth", "a list of strings")
            if tr.get("world") is not None and not self.grid(tr["world"], "truth.world", "map"):
                ok = False
            tcams = self.need(tr, "cameras", lambda v: isinstance(v, dict), "truth", "an object")
            for name, tc in (tcams or {}).items():
                if not isinstance(tc, dict) or not all(isinstance(tc.get(k, False), bool) for k in ("holds", "class")):
                    self.add(F.MANIFEST, f"truth.cameras.{name}"[:200], "an object {holds: bool, class: bool}", json.dumps(tc)[:80])
        files = self.need(m, "files", lambda v: isinstance(v, dict), "", "an object relative path -> {dtype, shape, truth}")
        if files is None:
            ok = False
        else:
            self.files = files
        return ok

    def grid(self, g, where: str, frame: str) -> bool:
        if not isinstance(g, dict):
            self.add(F.MANIFEST, where, "an object {shape, resolution, center, frame}", type(g).__name__)
            return False
        ok = self.need(g, "shape", lambda v: isinstance(v, list) and len(v) == 2 and all(_is_int(s) and s > 0 for s in v), where, "[H, W] positive integers") is not None
        ok &= self.need(g, "resolution", lambda v: _is_num(v) and v > 0, where, "a positive number of metres") is not None
        ok &= self.need(g, "center", lambda v: isinstance(v, list) and len(v) == 2 and all(_is_num(s) for s in v), where, "[cx, cy] finite numbers") is not None
        ok &= self.need(g, "frame", lambda v: v == frame, where, repr(frame)) is not None
        return ok

    def camera(self, name: str, cam) -> bool:
        where = f"sensors.cameras.{name}"
        if not isinstance(cam, dict):
            self.add(F.MANIFEST, where, "an object", type(cam).__name__)
            return False
        if not name or "/" in name or name.startswith("."):
            self.add(F.MANIFEST, where, "a plain camera name", repr(name))
            return False
        ok = True
        K = self.need(cam, "K", lambda v: isinstance(v, list) and len(v) == 3 and all(isinstance(r, list) and len(r) == 3 and all(_is_num(x) for x in r) for r in v), where, "a 3x3 list of finite numbers")
        w = self.need(cam, "width", lambda v: _is_int(v) and v > 0, where, "a positive integer (pixels)")
        h = self.need(cam, "height", lambda v: _is_int(v) and v > 0, where, "a positive integer (pixels)")
        if K is not None:
            Ka = np.asarray(K, float)
            if not (Ka[0, 0] > 0 and Ka[1, 1] > 0 and np.allclose(Ka[2], [0, 0, 1]) and Ka[1, 0] == 0 and Ka[2, 0] == 0):
                self.add(F.MANIFEST, f"{where}.K", "pinhole intrinsics [[fx,s,cx],[0,fy,cy],[0,0,1]] with fx, fy > 0", json.dumps(K))
                ok = False
            elif w is not None and h is not None and not (-0.5 <= Ka[0, 2] <= w - 0.5 and -0.5 <= Ka[1, 2] <= h - 0.5):
                self.add(F.MANIFEST, f"{where}.K", f"principal point inside the {w} x {h} image", f"cx={Ka[0, 2]}, cy={Ka[1, 2]}", "the intrinsics do not fit the image size")
                ok = False
        T = self.need(cam, "T_base_camera", lambda v: isinstance(v, list) and len(v) == 4 and all(isinstance(r, list) and len(r) == 4 and all(_is_num(x) for x in r) for r in v), where, "a 4x4 list of finite numbers")
        if T is not None and not _is_rigid(np.asarray(T, float)):
            self.add(F.MANIFEST, f"{where}.T_base_camera", "a rigid transform (orthonormal rotation, det +1, last row [0 0 0 1])", json.dumps(T)[:120])
        self.need(cam, "depth_scale", lambda v: _is_num(v) and v > 0, where, "a positive number (metres per depth unit)")
        self.need(cam, "rgb_format", lambda v: v in ("png", "jpg"), where, "'png' or 'jpg'")
        n = self.need(cam, "n_images", lambda v: _is_int(v) and v >= 0, where, "an integer >= 0")
        for key in ("depth", "tilt", "per_image_extrinsics"):
            self.need(cam, key, lambda v: isinstance(v, bool), where, "true or false")
        ci = _d(self.m.get("counts")).get("images")
        if isinstance(ci, dict) and n is not None and ci.get(name) != n:
            self.add(F.MANIFEST, f"counts.images.{name}", f"{n} (sensors.cameras.{name}.n_images)", json.dumps(ci.get(name)))
        return K is not None and w is not None and h is not None and n is not None

    def cams(self) -> dict:
        cams = _d(_d(self.m.get("sensors")).get("cameras"))
        return {n: c for n, c in cams.items() if n not in self.bad_cams}

    # ------------------------------------------------------------------ registry
    def registry(self) -> None:
        root = self.root.resolve()
        for rel, info in self.files.items():
            if not isinstance(info, dict) or not isinstance(info.get("dtype"), str) or not (isinstance(info.get("shape"), list) and all(_is_int(s) and s >= 0 for s in info["shape"])):
                self.add(F.MANIFEST, f"files.{rel}", "{dtype: str, shape: [ints], truth: bool}", json.dumps(info)[:100])
                continue
            p = (self.root / rel)
            if os.path.isabs(rel) or ".." in Path(rel).parts or not p.resolve().is_relative_to(root):
                self.add(F.MANIFEST, f"files.{rel}", "a path inside the session folder", rel, "a manifest file path escapes the session folder")
                continue
            is_truth = rel.startswith(F.TRUTH_DIR + "/")
            if bool(info.get("truth", False)) != is_truth:
                self.add(F.MANIFEST, f"files.{rel}.truth", str(is_truth).lower() + (" (it lies below truth/)" if is_truth else " (only files below truth/ are truth)"), json.dumps(info.get("truth")), "truth layers must be stored apart, below truth/, and marked truth")
            if not p.is_file():
                self.add(rel, "file", "the file listed in manifest.json files", "no such file", f"{rel} is listed in the manifest but missing")
                continue
            try:
                dtype, shape, fortran, offset = F.read_npy_header(p)
            except (OSError, ValueError) as exc:
                self.add(rel, "header", "a valid .npy header", str(exc).split(": ", 1)[-1], f"{rel} is not a readable .npy file")
                continue
            if dtype.hasobject:
                self.add(rel, "dtype", "a plain numeric dtype", str(dtype), "object arrays (pickles) are not allowed")
                continue
            if fortran:
                self.add(rel, "fortran_order", "C order", "Fortran order")
                continue
            need = offset + dtype.itemsize * int(np.prod(shape))
            size = p.stat().st_size
            if size < need:
                self.add(rel, "size", f"{need} bytes for shape {shape} {dtype}", f"{size} bytes", f"{rel} is truncated")
                continue
            if str(dtype) != info["dtype"] or list(shape) != info["shape"]:
                self.add(rel, "header", f"dtype {info['dtype']} shape {tuple(info['shape'])} (as listed in manifest.json)", f"dtype {dtype} shape {shape}")
            self.present[rel] = (dtype, shape, offset)
        # array files on disk that the manifest does not list
        for sub in ("frames", "keyframes", "lidar", F.TRUTH_DIR):
            d = self.root / sub
            if d.is_dir():
                for e in os.scandir(d):
                    rel = f"{sub}/{e.name}"
                    if e.name.endswith(".npy") and rel not in self.files:
                        self.add(F.MANIFEST, "files", f"an entry for {rel}", "none", f"{rel} exists but is not listed in the manifest", "warning")
        cams = _d(_d(self.m.get("sensors")).get("cameras"))
        d = self.root / "cameras"
        if d.is_dir():
            for e in os.scandir(d):
                if e.is_dir() and e.name not in cams:
                    self.add(F.MANIFEST, "sensors.cameras", f"an entry for camera folder cameras/{e.name}", "none", "", "warning")

    # ------------------------------------------------------------------ arrays
    def symbols(self) -> dict:
        m = self.m
        c = m.get("counts", {})
        ch = m.get("channels", {})
        sym = {"N": c.get("frames"), "K": c.get("keyframes"), "S": c.get("lidar_scans"), "P": c.get("lidar_points"), "J": len(ch.get("joint_names", [])), "F": len(ch.get("foot_names", []))}
        sym["S+1"] = None if sym["S"] is None else sym["S"] + 1
        kg = m.get("keyframes")
        if isinstance(kg, dict) and isinstance(kg.get("shape"), list) and len(kg["shape"]) == 2:
            sym["H"], sym["W"] = kg["shape"]
            sym["C"] = len(kg.get("feature_names", []))
        wg = _d(m.get("truth")).get("world")
        if isinstance(wg, dict) and isinstance(wg.get("shape"), list) and len(wg["shape"]) == 2:
            sym["HW"], sym["WW"] = wg["shape"]
        return sym

    def spec(self, spec: F.ArraySpec, sym: dict, required: bool, why: str = "") -> bool:
        """Check one array against the format; returns True when present and right."""
        rel = spec.path
        listed = rel in self.files
        if not listed:
            if required:
                on_disk = (self.root / rel).is_file()
                self.add(rel, "file", f"{rel} ({spec.description})" + (f", required {why}" if why else ", required"), "listed in the manifest but unreadable" if on_disk and False else ("a file not listed in manifest.json files" if on_disk else "no such file"), f"required array {rel} is missing")
            return False
        if rel not in self.present:
            return False  # already reported by the registry
        dtype, shape, _ = self.present[rel]
        want = tuple(sym.get(s) if isinstance(s, str) else s for s in spec.shape)
        if str(dtype) != spec.dtype:
            self.add(rel, "dtype", spec.dtype, str(dtype), f"{rel} ({spec.description}) has the wrong dtype")
            return False
        if None in want:
            return False
        if tuple(shape) != want:
            named = "(" + ", ".join(f"{s}={v}" if isinstance(s, str) else str(s) for s, v in zip(spec.shape, want)) + ")"
            self.add(rel, "shape", named, str(tuple(shape)), f"{rel} ({spec.description}) has the wrong shape")
            return False
        return True

    def arrays(self) -> None:
        sym = self.symbols()
        self.ok: dict[str, bool] = {}
        for key, spec in F.FRAME_ARRAYS.items():
            req = spec.required
            why = ""
            if key == "joints" and sym["J"]:
                req, why = True, "because channels.joint_names is not empty"
            if key == "flipper_mode" and self.m["channels"].get("flipper_mode_names"):
                req, why = True, "because channels.flipper_mode_names is not empty"
            self.ok[spec.path] = self.spec(spec, sym, req, why)
            if key == "joints" and spec.path in self.files and not sym["J"]:
                self.add(F.MANIFEST, "channels.joint_names", "one name per column of frames/joints.npy", "[]")
        if sym["F"] and not any(F.FRAME_ARRAYS[k].path in self.files for k in ("foot_force", "foot_contact", "foot_positions")):
            self.add(F.MANIFEST, "channels.foot_names", "foot arrays (frames/foot_*.npy) for the named feet", "none", "", "warning")
        K = sym["K"] or 0
        kg = self.m.get("keyframes")
        for key, spec in F.KEYFRAME_ARRAYS.items():
            req = K > 0 and (key != "features" or bool(sym.get("C")))
            if K > 0 and kg is None:
                self.add(F.MANIFEST, "keyframes", f"a keyframe grid for counts.keyframes={K}", "null")
                break
            if K == 0 and spec.path in self.files:
                self.add(F.MANIFEST, "counts.keyframes", f"> 0 since {spec.path} exists", "0")
            self.ok[spec.path] = self.spec(spec, sym, req, f"for counts.keyframes={K}")
        S = sym["S"] or 0
        for key, spec in F.LIDAR_ARRAYS.items():
            if S == 0 and spec.path in self.files:
                self.add(F.MANIFEST, "counts.lidar_scans", f"> 0 since {spec.path} exists", "0")
            self.ok[spec.path] = self.spec(spec, sym, S > 0, f"for counts.lidar_scans={S}")
        tr = _d(self.m.get("truth"))
        for key, spec in F.TRUTH_ARRAYS.items():
            if key.startswith("keyframes") and spec.path in self.files and K == 0:
                self.add(F.MANIFEST, "counts.keyframes", f"> 0 since {spec.path} exists", "0")
            if key.startswith("world") and spec.path in self.files and not tr.get("world"):
                self.add(F.MANIFEST, "truth.world", f"the world grid of {spec.path}", "null")
                continue
            self.ok[spec.path] = self.spec(spec, sym, False)
        for name, cam in self.cams().items():
            csym = dict(sym, M=cam.get("n_images"))
            specs = F.camera_array_specs(name)
            self.ok[specs["frame_index"].path] = self.spec(specs["frame_index"], csym, True, f"for camera {name}")
            self.ok[specs["tilt"].path] = self.spec(specs["tilt"], csym, bool(cam.get("tilt")), f"because sensors.cameras.{name}.tilt is true")
            self.ok[specs["T_base_camera"].path] = self.spec(specs["T_base_camera"], csym, bool(cam.get("per_image_extrinsics")), f"because sensors.cameras.{name}.per_image_extrinsics is true")

    # ------------------------------------------------------------------ contents
    def load(self, rel: str) -> np.ndarray | None:
        if not self.ok.get(rel):
            return None
        try:
            return np.load(self.root / rel, allow_pickle=False)
        except Exception as exc:  # noqa: BLE001 - reported, never raised
            self.add(rel, "data", "a readable array", f"{type(exc).__name__}: {exc}")
            return None

    def chunks(self, rel: str, rows: int = 8):
        """Yield ``(start, block)`` of the array in ``rel`` read with plain file reads (not mapped)."""
        dtype, shape, offset = self.present[rel]
        per = int(np.prod(shape[1:])) if len(shape) > 1 else 1
        with open(self.root / rel, "rb") as f:
            f.seek(offset)
            for s in range(0, shape[0], rows):
                n = min(rows, shape[0] - s)
                a = np.fromfile(f, dtype=dtype, count=n * per)
                yield s, a.reshape((n,) + tuple(shape[1:]))

    def contents(self) -> None:
        m = self.m
        N = m["counts"]["frames"]
        t = self.load(F.FRAME_ARRAYS["t_ns"].path)
        if t is not None and len(t):
            d = np.diff(t)
            if np.any(d <= 0):
                i = int(np.argmax(d <= 0))
                self.add(F.FRAME_ARRAYS["t_ns"].path, "values", "strictly increasing timestamps", f"t_ns[{i + 1}]={int(t[i + 1])} <= t_ns[{i}]={int(t[i])} ({int((d <= 0).sum())} such steps)", "timestamps are not monotonic")
            tm = _d(m.get("time"))
            if _is_int(tm.get("start_ns")) and _is_int(tm.get("end_ns")) and (tm["start_ns"] != int(t[0]) or tm["end_ns"] != int(t[-1])):
                self.add(F.MANIFEST, "time", f"start_ns={int(t[0])}, end_ns={int(t[-1])} (from frames/t_ns.npy)", f"start_ns={tm['start_ns']}, end_ns={tm['end_ns']}")
        for key, what in (("pose", "poses"), ("odom", "odometry poses"), ("imu", "IMU samples"), ("velocity", "velocities"), ("joints", "joint angles"), ("power", "power values"), ("foot_force", "foot forces"), ("foot_positions", "foot positions")):
            rel = F.FRAME_ARRAYS[key].path
            a = self.load(rel)
            if a is not None and a.size:
                bad = ~np.isfinite(a.reshape(len(a), -1)).all(1)
                if bad.any():
                    sev = "error" if key in ("pose", "odom") else "warning"
                    self.add(rel, "values", f"finite {what}", f"{int(bad.sum())} frames with NaN/inf, first at frame {int(np.argmax(bad))}", f"non-finite {what}", sev)
        fm = self.load(F.FRAME_ARRAYS["flipper_mode"].path)
        names = m["channels"].get("flipper_mode_names", [])
        if fm is not None and fm.size and (fm.min() < 0 or fm.max() >= len(names)):
            self.add(F.FRAME_ARRAYS["flipper_mode"].path, "values", f"indices in [0, {len(names)}) of channels.flipper_mode_names", f"range [{int(fm.min())}, {int(fm.max())}]")
        # keyframes
        kf = self.load(F.KEYFRAME_ARRAYS["frame_index"].path)
        if kf is not None:
            self.index(F.KEYFRAME_ARRAYS["frame_index"].path, kf, N, strict=True, what="keyframe frame numbers")
        lf = self.load(F.LIDAR_ARRAYS["frame_index"].path)
        if lf is not None:
            self.index(F.LIDAR_ARRAYS["frame_index"].path, lf, N, strict=True, what="lidar scan frame numbers")
        off = self.load(F.LIDAR_ARRAYS["offsets"].path)
        if off is not None and off.size:
            P = m["counts"]["lidar_points"]
            rel = F.LIDAR_ARRAYS["offsets"].path
            if int(off[0]) != 0:
                self.add(rel, "values", "offsets[0] = 0", f"offsets[0] = {int(off[0])}", "lidar offsets do not start at 0")
            if np.any(np.diff(off) < 0):
                i = int(np.argmax(np.diff(off) < 0))
                self.add(rel, "values", "non-decreasing offsets", f"offsets[{i + 1}]={int(off[i + 1])} < offsets[{i}]={int(off[i])}", "lidar offsets decrease")
            if int(off[-1]) != P:
                self.add(rel, "values", f"offsets[-1] = {P} (rows of lidar/points.npy)", f"offsets[-1] = {int(off[-1])}", "lidar offsets do not end at the number of points")
        for name in self.cams():
            specs = F.camera_array_specs(name)
            cf = self.load(specs["frame_index"].path)
            if cf is not None:
                self.index(specs["frame_index"].path, cf, N, strict=False, what=f"camera {name} frame numbers")
            tl = self.load(specs["tilt"].path)
            if tl is not None and tl.size and not (np.isfinite(tl).all() and np.abs(tl).max() <= math.pi / 2 + 1e-9):
                self.add(specs["tilt"].path, "values", "finite tilts in [-pi/2, pi/2] rad", f"range [{np.nanmin(tl):.3f}, {np.nanmax(tl):.3f}], {int((~np.isfinite(tl)).sum())} non-finite", "camera tilt out of range (degrees instead of radians?)")
            Tm = self.load(specs["T_base_camera"].path)
            if Tm is not None:
                bad = [i for i in range(len(Tm)) if not _is_rigid(Tm[i])]
                if bad:
                    self.add(specs["T_base_camera"].path, "values", "rigid transforms", f"{len(bad)} non-rigid, first at image {bad[0]}")
        tr = _d(m.get("truth"))
        ncls = len(_l(tr.get("class_names")))
        fc = self.load(F.TRUTH_ARRAYS["frame_class"].path)
        if fc is not None:
            self.classes(F.TRUTH_ARRAYS["frame_class"].path, fc, ncls)
        wc = self.load(F.TRUTH_ARRAYS["world_class"].path)
        if wc is not None:
            self.classes(F.TRUTH_ARRAYS["world_class"].path, wc, ncls)
        tp = self.load(F.TRUTH_ARRAYS["frame_pose"].path)
        if tp is not None and tp.size:
            bad = ~np.isfinite(tp.reshape(len(tp), -1)).all(1)
            if bad.any():
                self.add(F.TRUTH_ARRAYS["frame_pose"].path, "values", "finite true poses", f"{int(bad.sum())} frames with NaN/inf, first at frame {int(np.argmax(bad))}", "non-finite true poses")
        if self.check_contents:
            self.big_contents(ncls)

    def index(self, rel: str, a: np.ndarray, N: int, strict: bool, what: str) -> None:
        if not a.size:
            return
        if a.min() < 0 or a.max() >= N:
            self.add(rel, "values", f"{what} in [0, {N}) (counts.frames)", f"range [{int(a.min())}, {int(a.max())}]", f"{what} out of range")
        d = np.diff(a)
        if np.any(d <= 0 if strict else d < 0):
            i = int(np.argmax(d <= 0 if strict else d < 0))
            self.add(rel, "values", f"{'strictly increasing' if strict else 'non-decreasing'} {what}", f"[{i}]={int(a[i])}, [{i + 1}]={int(a[i + 1])}", f"{what} out of order")

    def classes(self, rel: str, a: np.ndarray, ncls: int) -> None:
        if not a.size:
            return
        lo, hi = int(a.min()), int(a.max())
        if lo < 0 or (ncls and hi >= ncls):
            self.add(rel, "values", f"class ids in [0, {ncls}) of truth.class_names" if ncls else "class ids >= 0", f"range [{lo}, {hi}]")

    def big_contents(self, ncls: int) -> None:
        for rel in (F.KEYFRAME_ARRAYS["sparse"].path, F.KEYFRAME_ARRAYS["ground_truth"].path, F.KEYFRAME_ARRAYS["features"].path, F.TRUTH_ARRAYS["keyframes_support"].path, F.TRUTH_ARRAYS["world_support"].path):
            if not self.ok.get(rel):
                continue
            n_inf = 0
            empty = []
            for s, block in self.chunks(rel):
                n_inf += int(np.isinf(block).sum())
                if rel.startswith("keyframes/") and block.ndim == 3:
                    empty += [s + i for i in np.flatnonzero(np.isnan(block).all((1, 2)))]
            if n_inf:
                self.add(rel, "values", "finite heights or NaN for unknown", f"{n_inf} infinite values", "heights must use NaN, never inf, for unknown cells")
            if empty and rel == F.KEYFRAME_ARRAYS["ground_truth"].path:
                self.add(rel, "values", "ground truth with known cells", f"{len(empty)} keyframes entirely unknown (first {empty[0]})", "", "warning")
        rel = F.TRUTH_ARRAYS["keyframes_class"].path
        if self.ok.get(rel):
            lo, hi = 0, 0
            for _, block in self.chunks(rel):
                if block.size:
                    lo, hi = min(lo, int(block.min())), max(hi, int(block.max()))
            if lo < 0 or (ncls and hi >= ncls):
                self.add(rel, "values", f"class ids in [0, {ncls}) of truth.class_names", f"range [{lo}, {hi}]")
        rel = F.LIDAR_ARRAYS["points"].path
        if self.ok.get(rel):
            bad = 0
            for _, block in self.chunks(rel, rows=1 << 18):
                bad += int((~np.isfinite(block[:, :3])).any(1).sum())
            if bad:
                self.add(rel, "values", "finite x, y, z for every point", f"{bad} points with NaN/inf coordinates")

    # ------------------------------------------------------------------ images
    def images(self) -> None:
        tcams = _d(_d(self.m.get("truth")).get("cameras"))
        for name, cam in self.cams().items():
            if not isinstance(cam, dict) or not _is_int(cam.get("n_images")) or not _is_int(cam.get("width")) or not _is_int(cam.get("height")):
                continue
            M, w, h = cam["n_images"], cam["width"], cam["height"]
            fmt = cam.get("rgb_format", "png")
            kinds = [("rgb", lambda m: F.image_path(name, m, fmt), "RGB", 8)]
            if cam.get("depth"):
                kinds.append(("depth", lambda m: F.depth_path(name, m), "grey", 16))
            tc = _d(tcams.get(name))
            if tc.get("holds"):
                kinds.append(("truth holds", lambda m: F.truth_holds_path(name, m), "grey", 8))
            if tc.get("class"):
                kinds.append(("truth class", lambda m: F.truth_class_path(name, m), "grey", 8))
            for kind, relf, colour, depth in kinds:
                folder = (self.root / relf(0)).parent
                have = set(os.listdir(folder)) if folder.is_dir() else set()
                # work in the files present (never in M: a manifest may claim 2^63 images)
                present = sorted({m for m in (_image_index(f) for f in have)
                                  if m is not None and m < M and os.path.basename(relf(m)) in have})
                n_missing = M - len(present)
                if n_missing > 0:
                    first = next((m for m, q in enumerate(present) if m != q), len(present))
                    self.add(relf(first), "file", f"{M} {kind} images {relf(0)} .. {relf(M - 1)}" if M > 1 else f"the {kind} image", f"{n_missing} missing (first: image {first})", f"camera {name}: {kind} images are missing")
                extra = len(have) - len(present)
                if extra > 0:
                    self.add(str(folder.relative_to(self.root)), "files", f"{M} {kind} images", f"{extra} extra files", "", "warning")
                have = {os.path.basename(relf(m)) for m in present}
                bad_size = []
                bad_type = []
                for m in present:
                    rel = relf(m)
                    p = self.root / rel
                    if rel.endswith(".png"):
                        hd = _png_header(p)
                        if hd is None:
                            bad_type.append((m, "not a PNG file"))
                            continue
                        iw, ih, bd, ct = hd
                        if _PNG_COLOUR.get(ct) != colour or bd != depth:
                            bad_type.append((m, f"{bd}-bit {_PNG_COLOUR.get(ct, ct)}"))
                    else:
                        try:
                            from PIL import Image

                            with Image.open(p) as im:
                                iw, ih = im.size
                                if im.mode != "RGB":
                                    bad_type.append((m, f"JPEG mode {im.mode}"))
                        except Exception as exc:  # noqa: BLE001
                            bad_type.append((m, f"not a readable JPEG ({exc})"))
                            continue
                    if (iw, ih) != (w, h):
                        bad_size.append((m, iw, ih))
                bad_m = {m for m, _ in bad_type}
                for m in (sample_indices(M) if self.check_contents else []):
                    if m in bad_m or os.path.basename(relf(m)) not in have:
                        continue
                    why = _decode_problem(self.root / relf(m))
                    if why is not None:
                        bad_type.append((m, why))
                if bad_size:
                    m0, iw, ih = bad_size[0]
                    self.add(relf(m0), "size", f"{w} x {h} (sensors.cameras.{name} width x height, as the intrinsics K)", f"{iw} x {ih} ({len(bad_size)} such images)", f"camera {name}: {kind} image size does not match the camera intrinsics")
                if bad_type:
                    m0, what = bad_type[0]
                    self.add(relf(m0), "pixel format", f"{depth}-bit {colour} PNG" if relf(m0).endswith(".png") else "RGB JPEG", f"{what} ({len(bad_type)} such images)", f"camera {name}: {kind} images have the wrong pixel format")


def _decode_problem(path: Path) -> str | None:
    """Why image ``path`` does not decode in full (None: it does), by PIL (strict) and OpenCV (what
    the reader uses)."""
    import cv2
    from PIL import Image

    try:
        with Image.open(path) as im:
            im.load()
    except Exception as exc:  # noqa: BLE001 - any decoder failure is the finding
        return f"an undecodable image body ({type(exc).__name__}: {str(exc)[:80]})"
    if cv2.imread(str(path), cv2.IMREAD_UNCHANGED) is None:
        return "an image body OpenCV cannot decode"
    return None


def _image_index(file_name: str) -> int | None:
    """The image index of an image file name (``000012.png`` -> 12), None for other names."""
    stem = file_name.split(".", 1)[0]
    return int(stem) if stem.isdigit() and len(stem) <= 12 else None


def _is_rigid(T: np.ndarray) -> bool:
    if T.shape != (4, 4) or not np.all(np.isfinite(T)):
        return False
    R = T[:3, :3]
    return bool(np.allclose(R @ R.T, np.eye(3), atol=1e-5) and abs(np.linalg.det(R) - 1) < 1e-5 and np.allclose(T[3], [0, 0, 0, 1]))


def robot_file(root, name: str) -> Path | None:
    """The description file ``load_robot`` gets for a manifest's robot ``name``: the shipped robot's, else
    the ``.yaml`` / ``.yml`` file of that relative path inside the session folder ``root`` (never a
    path resolved against the working directory, never one leaving the session); None: neither."""
    from terrainstudio.robots import list_robots

    if not isinstance(name, str) or not name:
        return None
    if name in list_robots():  # the package's file (a bare name could hit the working directory)
        from importlib import resources

        return Path(str(resources.files("terrainstudio.robots").joinpath("data", f"{name}.yaml")))
    if os.path.isabs(name) or "\\" in name or ".." in Path(name).parts or Path(name).suffix not in (".yaml", ".yml"):
        return None
    p = Path(root) / name
    try:
        inside = Path(os.path.realpath(p)).is_relative_to(Path(os.path.realpath(root)))
    except (OSError, ValueError):
        return None
    return p if inside and p.is_file() else None


def validate_session(path, check_images: bool = True, check_contents: bool = True) -> list[Problem]:
    """All problems of the session folder ``path`` (empty list: valid). Never raises.

    Args:
        check_images: check every image file's header (presence, size vs intrinsics, pixel format).
        check_contents: scan the big arrays (keyframe stacks, lidar points) in chunks.
    """
    root = Path(path)
    checker = _Checker(root, check_images, check_contents)
    try:
        return checker.run()
    except Exception as exc:  # noqa: BLE001 - the validator reports, never raises
        return checker.problems + [Problem(".", "validator", "a session the validator can check", f"{type(exc).__name__}: {exc}", "the validator stopped on an unexpected fault")]


def is_session_dir(path: Path) -> bool:
    """True when ``path`` looks like a session folder (has a manifest, or session sub-folders)."""
    path = Path(path)
    return path.is_dir() and ((path / F.MANIFEST).is_file() or (path / "frames").is_dir())


def session_stamp(path) -> str:
    """A content stamp of session folder ``path``: a hash of every file's relative path, size and
    modification time (``derived/`` left out: the app writes there). Equal stamps: nothing the
    validator checks changed (rewriting a file in place within the same nanosecond aside)."""
    import hashlib

    parts: list[str] = []

    def walk(d: str, rel: str) -> None:
        try:
            entries = sorted(os.scandir(d), key=lambda e: e.name)
        except OSError as exc:
            parts.append(f"{rel}!{type(exc).__name__}")
            return
        for e in entries:
            r = rel + e.name
            if not rel and e.name == F.DERIVED_DIR:
                continue
            try:
                st = e.stat(follow_symlinks=False)
            except OSError:
                continue
            parts.append(f"{r}\0{st.st_size}\0{st.st_mtime_ns}\0{st.st_mode}")
            if e.is_dir(follow_symlinks=False):
                walk(e.path, r + "/")

    walk(str(path), "")
    return hashlib.sha1("\n".join(parts).encode("utf-8", "surrogateescape")).hexdigest()


def validate_cached(path, cache: dict | None = None, **validate_kw) -> list[Problem]:
    """:func:`validate_session`, reusing the problems in ``cache`` (``{(path, options): (stamp,
    problems)}``, updated) while the folder's :func:`session_stamp` is unchanged."""
    if cache is None:
        return validate_session(path, **validate_kw)
    key = (str(path), tuple(sorted(validate_kw.items())))
    stamp = session_stamp(path)
    hit = cache.get(key)
    if hit is not None and hit[0] == stamp:
        return hit[1]
    probs = validate_session(path, **validate_kw)
    cache[key] = (stamp, probs)
    return probs


def find_sessions(data_dir, max_depth: int = 3, cache: dict | None = None,
                  **validate_kw) -> tuple[list[Path], list[tuple[Path, list[Problem]]]]:
    """Sessions below ``data_dir`` (or ``data_dir`` itself if it is one), validated.

    Hidden folders (temporary writer folders ``.<name>.tmp-*``) and ``derived/`` are skipped. A
    symbolic link that leads outside ``data_dir`` is listed as invalid (never followed), so one bad
    entry never hides the good sessions. ``cache`` (a dict kept by the caller): see
    :func:`validate_cached`.

    Returns:
        ``(valid, invalid)``: sorted valid session paths, and ``(path, problems)`` for the others.
    """
    root = Path(data_dir)
    valid: list[Path] = []
    invalid: list[tuple[Path, list[Problem]]] = []
    if not root.is_dir():
        return valid, [(root, [Problem(".", "folder", "a data folder of sessions", "nothing at this path" if not root.exists() else "a file")])]
    real_root = Path(os.path.realpath(root))

    def visit(d: Path, depth: int) -> None:
        if is_session_dir(d):
            probs = validate_cached(d, cache, **validate_kw)
            if any(p.severity == "error" for p in probs):
                invalid.append((d, probs))
            else:
                valid.append(d)
            return
        if depth >= max_depth:
            return
        try:
            entries = sorted(os.scandir(d), key=lambda e: e.name)
        except OSError:
            return
        for e in entries:
            if e.name.startswith(".") or e.name == F.DERIVED_DIR:
                continue
            if e.is_symlink():
                try:
                    target = Path(os.path.realpath(e.path))
                    inside = target.is_relative_to(real_root)
                except (OSError, ValueError):
                    inside = False
                if not inside:
                    if os.path.isdir(e.path):
                        invalid.append((Path(e.path), [Problem(".", "symlink", "a folder inside the data folder",
                                                               f"a link to {os.readlink(e.path)}",
                                                               f"{e.name} is a symbolic link that leads outside the data folder")]))
                    continue
            try:
                is_dir = e.is_dir()
            except OSError:
                continue
            if is_dir:
                visit(Path(e.path), depth + 1)

    visit(root, 0)
    return valid, invalid
