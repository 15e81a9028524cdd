"""Load robot mass-point models from YAML descriptions (package data in ``robots/data/``).

A description (schema_version 1, see docs/PHYSICS.md) lists joints, parts made of point
primitives, modes, and optionally legs (expanded into joints + parts). Each part's mass is split
equally among its points; the point spacing is a parameter (``load_robot(..., spacing=0.05)``).

Primitives (``shape:``):

* ``rect``: ``x: [x0, x1], y: [y0, y1], z: z`` a planar grid;
* ``line``: ``from: [x, y, z], to: [x, y, z]``;
* ``polyline_xz``: ``xz: [[x, z] | {arc: {center: [x, z], radius: r, from_deg: a, to_deg: b}}, ...]``
  a path in the x-z plane, replicated in rows across ``y: [y0, y1]``;
* ``points``: ``points: [[x, y, z], ...]`` explicit (no spacing).

Example:
    >>> robot = load_robot("kkt_reference")
    >>> robot.n_points
    63
"""

from __future__ import annotations

import math
from importlib import resources
from pathlib import Path

import numpy as np
import yaml

from .model import Joint, RobotModel

__all__ = ["load_robot", "list_robots", "RobotDescriptionError", "robot_description_path"]

_DATA = "terrainstudio.robots"


class RobotDescriptionError(ValueError):
    """A robot description file is malformed (message names the file, field, expected, found)."""


def list_robots() -> list[str]:
    """Names of the shipped robot descriptions (``tracked_flippers``, ``quadruped``, ...)."""
    d = resources.files(_DATA).joinpath("data")
    return sorted(p.name[:-5] for p in d.iterdir() if p.name.endswith(".yaml"))


def robot_description_path(name_or_path: str) -> Path:
    """The YAML file of a shipped robot name, or the given path if it is a file."""
    p = Path(name_or_path)
    if p.suffix in (".yaml", ".yml") or p.exists():
        if not p.is_file():
            raise ValueError(f"name_or_path: expected a robot name {list_robots()} or a YAML file, found missing file {str(p)!r}")
        return p
    f = resources.files(_DATA).joinpath("data", f"{name_or_path}.yaml")
    if not f.is_file():
        raise ValueError(f"name_or_path: expected a robot name from {list_robots()} or a YAML path, found {name_or_path!r}")
    return Path(str(f))


def load_robot(name_or_path: str, spacing: float | None = None, mode: str | int | None = None) -> RobotModel:
    """Load a robot model.

    Args:
        name_or_path: a shipped name (see :func:`list_robots`) or a path to a YAML description.
        spacing: point spacing in metres (default: the description's ``spacing``).
        mode: configuration mode (name or Table 2.1 number) that ``points`` is put in (default:
            the description's ``default_mode``, or zero angles).

    Returns:
        a :class:`RobotModel`.
    """
    path = robot_description_path(name_or_path)
    try:
        desc = yaml.safe_load(path.read_text())
    except yaml.YAMLError as e:
        raise RobotDescriptionError(f"{path}: expected valid YAML, found a parse error: {e}") from e
    return build_robot(desc, spacing=spacing, mode=mode, source=str(path))


# ---------------------------------------------------------------------- building
def _req(d: dict, key: str, where: str, source: str):
    if not isinstance(d, dict) or key not in d:
        found = sorted(d) if isinstance(d, dict) else type(d).__name__
        raise RobotDescriptionError(f"{source}: {where}.{key}: expected a value, found keys {found}")
    return d[key]


def _vec(v, n: int, where: str, source: str) -> np.ndarray:
    a = np.asarray(v, float)
    if a.shape != (n,) or not np.all(np.isfinite(a)):
        raise RobotDescriptionError(f"{source}: {where}: expected {n} finite numbers, found {v!r}")
    return a


def _count(length: float, spacing: float) -> int:
    """Number of samples on a segment of ``length`` (ends included, spacing <= ``spacing``)."""
    if length <= 1e-12:
        return 1
    return int(math.ceil(length / spacing - 1e-9)) + 1


def _xz_path(items, where: str, source: str) -> np.ndarray:
    pts = []
    for k, it in enumerate(items):
        if isinstance(it, dict) and "arc" in it:
            a = it["arc"]
            c = _vec(_req(a, "center", f"{where}[{k}].arc", source), 2, f"{where}[{k}].arc.center", source)
            r = float(_req(a, "radius", f"{where}[{k}].arc", source))
            a0, a1 = math.radians(float(a["from_deg"])), math.radians(float(a["to_deg"]))
            n = max(2, int(math.ceil(abs(a1 - a0) / math.radians(10.0))) + 1)
            t = np.linspace(a0, a1, n)
            pts.extend(np.stack([c[0] + r * np.cos(t), c[1] + r * np.sin(t)], -1))
        else:
            pts.append(_vec(it, 2, f"{where}[{k}]", source))
    P = np.asarray(pts, float)
    if len(P) < 1:
        raise RobotDescriptionError(f"{source}: {where}: expected at least one [x, z] vertex, found none")
    return P


def _resample_polyline(P: np.ndarray, spacing: float) -> np.ndarray:
    """Points every <= ``spacing`` along a polyline ``(V, D)`` (ends included)."""
    if len(P) == 1:
        return P.copy()
    seg = np.linalg.norm(np.diff(P, axis=0), axis=1)
    cum = np.concatenate([[0.0], np.cumsum(seg)])
    L = cum[-1]
    n = _count(L, spacing)
    s = np.linspace(0.0, L, n)
    return np.stack([np.interp(s, cum, P[:, d]) for d in range(P.shape[1])], -1)


def _span(v, spacing: float) -> np.ndarray:
    a, b = float(v[0]), float(v[1])
    return np.linspace(a, b, _count(abs(b - a), spacing))


def _part_points(part: dict, spacing: float, where: str, source: str) -> np.ndarray:
    shape = _req(part, "shape", where, source)
    if shape == "rect":
        xs = _span(_vec(_req(part, "x", where, source), 2, f"{where}.x", source), spacing)
        ys = _span(_vec(_req(part, "y", where, source), 2, f"{where}.y", source), spacing)
        z = float(_req(part, "z", where, source))
        X, Y = np.meshgrid(xs, ys, indexing="ij")
        return np.stack([X.ravel(), Y.ravel(), np.full(X.size, z)], -1)
    if shape == "line":
        a = _vec(_req(part, "from", where, source), 3, f"{where}.from", source)
        b = _vec(_req(part, "to", where, source), 3, f"{where}.to", source)
        return _resample_polyline(np.stack([a, b]), spacing)
    if shape == "polyline_xz":
        xz = _resample_polyline(_xz_path(_req(part, "xz", where, source), f"{where}.xz", source), spacing)
        ys = _span(_vec(_req(part, "y", where, source), 2, f"{where}.y", source), spacing)
        X = np.repeat(xz[None, :, 0], len(ys), 0)
        Z = np.repeat(xz[None, :, 1], len(ys), 0)
        Y = np.repeat(ys[:, None], len(xz), 1)
        return np.stack([X.ravel(), Y.ravel(), Z.ravel()], -1)
    if shape == "points":
        P = np.asarray(_req(part, "points", where, source), float)
        if P.ndim != 2 or P.shape[1] != 3 or len(P) == 0:
            raise RobotDescriptionError(f"{source}: {where}.points: expected a non-empty list of [x, y, z], found shape {P.shape}")
        return P
    raise RobotDescriptionError(f"{source}: {where}.shape: expected rect | line | polyline_xz | points, found {shape!r}")


def _expand_legs(legs: dict, source: str) -> tuple[list[dict], list[dict], list[str]]:
    """Expand a ``legs:`` section into joint dicts, part dicts and foot names.

    ``kind: mammal`` (quadruped, doc 001): joints ``<leg>_HAA`` (about x at the hip),
    ``<leg>_HFE`` and ``<leg>_KFE`` (about y); at zero angles the leg hangs straight down.
    ``kind: insect`` (hexapod, doc 003): ``<leg>_coxa`` (about z), ``<leg>_femur`` and
    ``<leg>_tibia`` (horizontal, perpendicular to the leg; positive lifts); at zero angles the leg
    points straight out at ``yaw_deg``.
    """
    kind = _req(legs, "kind", "legs", source)
    seg = _req(legs, "segments", "legs", source)
    items = _req(legs, "items", "legs", source)
    leg_mass = float(_req(legs, "leg_mass", "legs", source))
    foot_mass = float(_req(legs, "foot_mass", "legs", source))
    joints: list[dict] = []
    parts: list[dict] = []
    feet: list[str] = []
    for k, it in enumerate(items):
        name = _req(it, "name", f"legs.items[{k}]", source)
        hip = _vec(_req(it, "hip", f"legs.items[{k}]", source), 3, f"legs.items[{k}].hip", source)
        if kind == "mammal":
            side = float(np.sign(hip[1]) or 1.0)
            off, l1, l2 = float(seg["hip_offset"]), float(seg["thigh"]), float(seg["shank"])
            hfe = hip + [0.0, side * off, 0.0]
            knee = hfe + [0.0, 0.0, -l1]
            foot = knee + [0.0, 0.0, -l2]
            names = [f"{name}_HAA", f"{name}_HFE", f"{name}_KFE"]
            joints += [
                {"name": names[0], "parent": None, "pivot": hip.tolist(), "axis": [1, 0, 0]},
                {"name": names[1], "parent": names[0], "pivot": hfe.tolist(), "axis": [0, 1, 0]},
                {"name": names[2], "parent": names[1], "pivot": knee.tolist(), "axis": [0, 1, 0]},
            ]
            segs = [(names[1], hfe, knee), (names[2], knee, foot)]
        elif kind == "insect":
            yaw = math.radians(float(_req(it, "yaw_deg", f"legs.items[{k}]", source)))
            d = np.array([math.cos(yaw), math.sin(yaw), 0.0])
            lift_axis = np.cross(d, [0.0, 0.0, 1.0])  # rotation about it by +a lifts the leg
            l0, l1, l2 = float(seg["coxa"]), float(seg["femur"]), float(seg["tibia"])
            p1 = hip + l0 * d
            p2 = p1 + l1 * d
            foot = p2 + l2 * d
            names = [f"{name}_coxa", f"{name}_femur", f"{name}_tibia"]
            joints += [
                {"name": names[0], "parent": None, "pivot": hip.tolist(), "axis": [0, 0, 1]},
                {"name": names[1], "parent": names[0], "pivot": p1.tolist(), "axis": lift_axis.tolist()},
                {"name": names[2], "parent": names[1], "pivot": p2.tolist(), "axis": lift_axis.tolist()},
            ]
            segs = [(names[1], p1, p2), (names[2], p2, foot)]
        else:
            raise RobotDescriptionError(f"{source}: legs.kind: expected mammal | insect, found {kind!r}")
        parts.append({"name": f"leg_{name}", "mass": leg_mass, "shape": "_segments", "segments": segs})
        parts.append({"name": f"foot_{name}", "mass": foot_mass, "shape": "points", "points": [foot.tolist()], "joint": names[-1]})
        feet.append(name)
    return joints, parts, feet


def build_robot(desc: dict, spacing: float | None = None, mode=None, source: str = "<dict>") -> RobotModel:
    """Build a :class:`RobotModel` from a parsed description (see :func:`load_robot`)."""
    if not isinstance(desc, dict):
        raise RobotDescriptionError(f"{source}: expected a mapping at the top level, found {type(desc).__name__}")
    ver = desc.get("schema_version", 1)
    if ver != 1:
        raise RobotDescriptionError(f"{source}: schema_version: expected 1, found {ver!r}")
    name = str(_req(desc, "name", "", source))
    sp = float(spacing if spacing is not None else desc.get("spacing", 0.1))
    if not (np.isfinite(sp) and 0.005 <= sp <= 1.0):
        raise ValueError(f"spacing: expected metres in [0.005, 1.0], found {spacing!r}")

    joint_dicts = list(desc.get("joints") or [])
    part_dicts = list(desc.get("parts") or [])
    foot_names: list[str] = []
    if desc.get("legs"):
        jl, pl, foot_names = _expand_legs(desc["legs"], source)
        joint_dicts += jl
        part_dicts += pl

    joints: list[Joint] = []
    jindex: dict[str, int] = {}
    for k, jd in enumerate(joint_dicts):
        jn = str(_req(jd, "name", f"joints[{k}]", source))
        parent = jd.get("parent")
        if parent is not None and parent not in jindex:
            raise RobotDescriptionError(f"{source}: joints[{k}].parent: expected an earlier joint from {sorted(jindex)}, found {parent!r}")
        axis = _vec(_req(jd, "axis", f"joints[{k}]", source), 3, f"joints[{k}].axis", source)
        if np.linalg.norm(axis) < 1e-9:
            raise RobotDescriptionError(f"{source}: joints[{k}].axis: expected a non-zero vector, found {axis.tolist()}")
        lim = jd.get("limits_deg", [-180.0, 180.0])
        joints.append(
            Joint(
                jn,
                -1 if parent is None else jindex[parent],
                _vec(_req(jd, "pivot", f"joints[{k}]", source), 3, f"joints[{k}].pivot", source),
                axis / np.linalg.norm(axis),
                (math.radians(float(lim[0])), math.radians(float(lim[1]))),
            )
        )
        jindex[jn] = k

    pts, masses, pj = [], [], []
    parts: dict[str, np.ndarray] = {}
    start = 0
    for k, pd in enumerate(part_dicts):
        where = f"parts[{k}]"
        pn = str(_req(pd, "name", where, source))
        mass = float(_req(pd, "mass", where, source))
        if not (np.isfinite(mass) and mass > 0):
            raise RobotDescriptionError(f"{source}: {where}.mass: expected a positive number of kg, found {mass!r}")
        if pd.get("shape") == "_segments":  # expanded leg segments, each on its own joint
            P_list, J_list = [], []
            for jn, a, b in pd["segments"]:
                P = _resample_polyline(np.stack([a, b]), sp)[1:]  # the first end is the joint itself
                P_list.append(P)
                J_list.append(np.full(len(P), jindex[jn]))
            P = np.concatenate(P_list)
            J = np.concatenate(J_list)
        else:
            P = _part_points(pd, sp, where, source)
            jn = pd.get("joint")
            if jn is not None and jn not in jindex:
                raise RobotDescriptionError(f"{source}: {where}.joint: expected one of {sorted(jindex)}, found {jn!r}")
            J = np.full(len(P), -1 if jn is None else jindex[jn])
        if pn in parts:
            raise RobotDescriptionError(f"{source}: {where}.name: expected a unique part name, found duplicate {pn!r}")
        pts.append(P)
        masses.append(np.full(len(P), mass / len(P)))
        pj.append(J)
        parts[pn] = np.arange(start, start + len(P))
        start += len(P)
    if not pts:
        raise RobotDescriptionError(f"{source}: parts: expected at least one part, found none")
    points0 = np.concatenate(pts)
    m = np.concatenate(masses)
    point_joint = np.concatenate(pj).astype(np.int64)

    modes: dict[str, dict[str, float]] = {}
    mode_numbers: dict[int, str] = {}
    mode_meta: dict[str, dict] = {}
    for k, md in enumerate(desc.get("modes") or []):
        mn = str(_req(md, "name", f"modes[{k}]", source))
        ang = _req(md, "angles_deg", f"modes[{k}]", source)
        for jn in ang:
            if jn not in jindex:
                raise RobotDescriptionError(f"{source}: modes[{k}].angles_deg: expected joint names {sorted(jindex)}, found {jn!r}")
        modes[mn] = {jn: math.radians(float(v)) for jn, v in ang.items()}
        if "number" in md:
            mode_numbers[int(md["number"])] = mn
        mode_meta[mn] = {kk: vv for kk, vv in md.items() if kk not in ("name", "angles_deg")}

    contact_parts = list(desc.get("contact_parts") or [])
    if desc.get("legs") and not contact_parts:
        contact_parts = [f"foot_{f}" for f in foot_names]
    meta = {k: v for k, v in desc.items() if k not in ("joints", "parts", "legs", "modes", "contact_parts")}
    meta["mode_info"] = mode_meta
    meta["source_file"] = source

    robot = RobotModel(
        name=name,
        points=points0,
        masses=m,
        parts=parts,
        joint_names=[j.name for j in joints],
        modes=modes,
        contact_parts=contact_parts,
        length=0.0,
        width=0.0,
        height=0.0,
        total_mass=float(m.sum()),
        foot_names=foot_names,
        joints=joints,
        point_joint=point_joint,
        points_zero=points0.copy(),
        spacing=sp,
        mode_numbers=mode_numbers,
        foot_point_indices=np.array([int(parts[f"foot_{f}"][0]) for f in foot_names], np.int64),
        meta=meta,
    )
    default = mode if mode is not None else desc.get("default_mode")
    if default is not None:
        robot.default_mode = robot.resolve_mode(default)
        robot.points = robot.points_at(None)
    ext = robot.points.max(0) - robot.points.min(0)
    robot.length, robot.width, robot.height = (float(e) for e in ext)
    robot.foot_positions_nominal = robot.points[robot.foot_point_indices].copy() if foot_names else np.zeros((0, 3))
    return robot

