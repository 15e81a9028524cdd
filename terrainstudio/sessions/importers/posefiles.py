"""Standard trajectory files -> poses, for ``import clouds`` and ``import rgbd``.

Formats (``fmt="auto"`` tells them apart by their shape; docs/IMPORT.md):

* ``csv``: ``file,t,x,y,z,roll,pitch,yaw`` or ``file,t,x,y,z,qx,qy,qz,qw`` (``clouds.read_poses_csv``);
* ``tum``: ``t tx ty tz qx qy qz qw`` per line (TUM RGB-D benchmark; ``#`` comments);
* ``xyzq``: ``tx ty tz qx qy qz qw`` per line (no time; e.g. slambook's ``pose.txt``);
* ``kitti``: 12 numbers per line, the 3 x 4 ``[R | t]`` row by row (KITTI odometry ``poses.txt``);
* ``matrix_line``: 16 numbers per line, a 4 x 4 row by row;
* ``log``: Open3D ``trajectory.log``: a line of three integers (the frame ids) then 4 lines of 4;
* ``matrix_block``: 4 lines of 4 numbers per pose (blank lines between blocks optional);
* a **folder** of per-scan files (``--poses DIR``): ``<stem>.txt`` (or ``.pose`` / ``.csv``) beside
  each cloud / image of the same stem, each holding one pose in any one-pose format above.

Every pose is ``T_world_sensor``: the sensor (cloud / camera) frame in the file's world.
:func:`up_axis_rotation` turns a y-up (``"y"``) or y-down (``"-y"``, KITTI / Open3D camera worlds)
world into the session's z-up one.
"""

from __future__ import annotations

import re
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from .errors import ImporterError
from .geometry import transform_from_xyz_quat

__all__ = ["PoseFile", "pair_poses", "read_pose_file", "read_pose_folder", "up_axis_rotation", "natural_key", "POSE_FORMATS"]

POSE_FORMATS = ("auto", "csv", "tum", "xyzq", "kitti", "matrix_line", "log", "matrix_block")


@dataclass
class PoseFile:
    """Poses read from a trajectory file.

    Attributes:
        T: ``(N, 4, 4)`` ``T_world_sensor``.
        t_ns: ``(N,)`` int64 stamps, or None when the format has none.
        names: ``N`` file names the poses belong to (csv, a folder), or None (paired by order / time).
        fmt: the format read.
    """

    T: np.ndarray
    t_ns: np.ndarray | None
    names: list[str] | None
    fmt: str


def natural_key(name: str):
    """Sort key ordering ``2.png`` before ``10.png``."""
    return [int(p) if p.isdigit() else p for p in re.split(r"(\d+)", name)]


def up_axis_rotation(up: str) -> np.ndarray:
    """``(4, 4)`` rotation taking a world whose up axis is ``up`` (``z``, ``y``, ``-y``) to z up."""
    R = {"z": np.eye(3), "y": np.array([[1.0, 0, 0], [0, 0, -1], [0, 1, 0]]), "-y": np.array([[1.0, 0, 0], [0, 0, 1], [0, -1, 0]])}.get(up)
    if R is None:
        raise ImporterError(f"--up: expected z, y or -y, found {up!r}")
    T = np.eye(4)
    T[:3, :3] = R
    return T


def _rows(p: Path) -> list[tuple[int, list[float]]]:
    rows = []
    for lineno, line in enumerate(p.read_text().splitlines(), 1):
        s = line.strip()
        if not s or s.startswith("#"):
            continue
        try:
            rows.append((lineno, [float(v) for v in s.replace(",", " ").split()]))
        except ValueError:
            raise ImporterError(f"{p}: line {lineno}: expected numbers, found {s[:60]!r}") from None
    return rows


def _check_rigid(p: Path, T: np.ndarray, where: list[int]) -> np.ndarray:
    R = T[:, :3, :3]
    err = np.abs(R @ np.swapaxes(R, 1, 2) - np.eye(3)).max(axis=(1, 2))
    bad = np.flatnonzero((err > 1e-3) | (np.abs(np.linalg.det(R) - 1) > 1e-3))
    if len(bad):
        raise ImporterError(f"{p}: line {where[bad[0]]}: expected a rotation matrix (orthonormal, det 1), found one off by {err[bad[0]]:.3g}")
    if not np.allclose(T[:, 3], [0, 0, 0, 1], atol=1e-6):
        k = int(np.flatnonzero(~np.isclose(T[:, 3], [0, 0, 0, 1], atol=1e-6).all(1))[0])
        raise ImporterError(f"{p}: line {where[k]}: expected a last row 0 0 0 1, found {T[k, 3].tolist()}")
    return T


def read_pose_file(path, fmt: str = "auto") -> PoseFile:
    """Read a trajectory file (see the module docstring).

    Raises:
        ImporterError: naming the file and line: a wrong count of numbers, a non-rotation, an
            unknown format.
    """
    p = Path(path)
    if fmt not in POSE_FORMATS:
        raise ImporterError(f"--pose-format: expected one of {POSE_FORMATS}, found {fmt!r}")
    if not p.is_file():
        raise ImporterError(f"{p}: expected a pose file, found no such file")
    if fmt == "csv" or (fmt == "auto" and _looks_csv(p)):
        from .clouds import read_poses_csv
        from .geometry import transform_from_pose

        files, t, pose = read_poses_csv(p)
        return PoseFile(transform_from_pose(pose), t, files, "csv")
    rows = _rows(p)
    if not rows:
        raise ImporterError(f"{p}: expected poses, found none")
    widths = {len(r) for _, r in rows}
    if fmt == "auto":
        if widths == {8}:
            fmt = "tum"
        elif widths == {7}:
            fmt = "xyzq"
        elif widths == {12}:
            fmt = "kitti"
        elif widths == {16}:
            fmt = "matrix_line"
        elif widths == {3, 4} and len(rows[0][1]) == 3:
            fmt = "log"
        elif widths == {4}:
            fmt = "matrix_block"
        else:
            raise ImporterError(f"{p}: expected a pose file (8 numbers a line: TUM t tx ty tz qx qy qz qw; 7: tx ty tz qx qy qz qw; 12: KITTI 3 x 4; 16: a 4 x 4; "
                                f"Open3D trajectory.log; blocks of 4 x 4), found lines of {sorted(widths)} numbers")
    want = {"tum": 8, "xyzq": 7, "kitti": 12, "matrix_line": 16}.get(fmt)
    if want is not None:
        for lineno, r in rows:
            if len(r) != want:
                raise ImporterError(f"{p}: line {lineno}: expected {want} numbers ({fmt}), found {len(r)}")
        a = np.asarray([r for _, r in rows])
        where = [ln for ln, _ in rows]
        t = None
        if fmt in ("tum", "xyzq"):
            off = 1 if fmt == "tum" else 0
            q = a[:, off + 3: off + 7]
            n = np.linalg.norm(q, axis=1)
            if np.any(np.abs(n - 1) > 1e-2):
                k = int(np.argmax(np.abs(n - 1)))
                raise ImporterError(f"{p}: line {where[k]}: expected a unit quaternion qx qy qz qw, found norm {n[k]:.4g}")
            T = transform_from_xyz_quat(a[:, off: off + 3], q / n[:, None])
            if fmt == "tum":
                t = np.round(a[:, 0] * 1e9).astype(np.int64)
        else:
            T = np.tile(np.eye(4), (len(a), 1, 1))
            T[:, :3, :] = a[:, :12].reshape(-1, 3, 4)
            if fmt == "matrix_line":
                T = a.reshape(-1, 4, 4).copy()
            T = _check_rigid(p, T, where)
        return PoseFile(T, t, None, fmt)
    # blocks: log (a header of three integers, then 4 x 4) or bare 4 x 4
    mats, where = [], []
    k = 0
    while k < len(rows):
        if fmt == "log":
            lineno, head = rows[k]
            if len(head) != 3:
                raise ImporterError(f"{p}: line {lineno}: expected the three frame ids of an Open3D trajectory.log block, found {len(head)} numbers")
            k += 1
        block = rows[k: k + 4]
        if len(block) < 4 or any(len(r) != 4 for _, r in block):
            ln = block[0][0] if block else rows[-1][0]
            raise ImporterError(f"{p}: line {ln}: expected 4 lines of 4 numbers (a 4 x 4 pose), found {[len(r) for _, r in block]}")
        mats.append([r for _, r in block])
        where.append(block[0][0])
        k += 4
    T = _check_rigid(p, np.asarray(mats, float), where)
    return PoseFile(T, None, None, fmt)


def _looks_csv(p: Path) -> bool:
    with open(p, errors="replace") as f:
        for line in f:
            s = line.strip()
            if s and not s.startswith("#"):
                first = s.split(",")[0].strip()
                try:
                    float(first)
                    return False
                except ValueError:
                    return "," in s
    return False


def read_pose_folder(folder, stems: list[str]) -> tuple[dict[str, np.ndarray], list[str]]:
    """Per-scan pose files of a folder: ``({stem: T (4, 4)}, stems without one)``."""
    d = Path(folder)
    out: dict[str, np.ndarray] = {}
    missing = []
    for s in stems:
        f = next((d / f"{s}{suf}" for suf in (".txt", ".pose", ".csv") if (d / f"{s}{suf}").is_file()), None)
        if f is None:
            missing.append(s)
            continue
        pf = read_pose_file(f)
        if len(pf.T) != 1:
            raise ImporterError(f"{f}: expected one pose (a per-scan pose file), found {len(pf.T)}")
        out[s] = pf.T[0]
    return out, missing


def pair_poses(src: Path, poses, paths: list[Path], fmt: str, period_s: float, warnings: list) -> tuple[list[Path], np.ndarray, np.ndarray, bool]:
    """Data files (clouds, colour images) of ``src`` with their poses: ``(paths, t_ns (N,), T (N, 4, 4), T_is_base)`` (the CSV holds
    base_link poses; the trajectory formats the sensor's)."""
    pp = Path(poses)
    if pp.is_dir():
        Ts, missing = read_pose_folder(pp, [fp.stem for fp in paths])
        if not Ts:
            raise ImporterError(f"{pp}: expected per-scan pose files <stem>.txt for the clouds of {src} ({paths[0].stem}.txt, ...), found none")
        if missing:
            warnings.append(f"{len(missing)} file(s) without a pose file in {pp} not imported: {', '.join(missing[:5])}{' ...' if len(missing) > 5 else ''}")
        kept = [fp for fp in paths if fp.stem in Ts]
        return kept, np.round(np.arange(len(kept)) * period_s * 1e9).astype(np.int64), np.stack([Ts[fp.stem] for fp in kept]), False
    pf = read_pose_file(pp, fmt)
    if pf.names is not None:  # csv: one row per file
        base = src if src.is_dir() else src.parent
        kept = [base / f for f in pf.names]
        for fp in kept:
            if not fp.is_file():
                raise ImporterError(f"{pp}: file {fp.name}: expected a data file in {base}, found no such file")
        listed = {fp.name for fp in kept}
        unposed = [fp.name for fp in paths if fp.name not in listed]
        if unposed:
            warnings.append(f"{len(unposed)} file(s) of {src.name} without a pose in {pp.name} not imported: {', '.join(unposed[:5])}{' ...' if len(unposed) > 5 else ''}")
        return kept, pf.t_ns, pf.T, True
    if pf.t_ns is not None and len(paths) != len(pf.T):  # TUM: pair by the time in the file names
        try:
            stamps = np.array([float(fp.stem) for fp in paths])
        except ValueError:
            raise ImporterError(f"{pp}: expected {len(paths)} poses for the {len(paths)} clouds of {src} (or clouds named by their time), found {len(pf.T)}") from None
        idx = np.abs(pf.t_ns[None, :] * 1e-9 - stamps[:, None]).argmin(1)
        ok = np.abs(pf.t_ns[idx] * 1e-9 - stamps) <= 0.02
        if not ok.all():
            warnings.append(f"{int((~ok).sum())} file(s) with no pose within 0.02 s in {pp.name} not imported")
        return [fp for fp, o in zip(paths, ok) if o], pf.t_ns[idx[ok]], pf.T[idx[ok]], False
    numbered = all(fp.stem.isdigit() for fp in paths)
    if len(paths) < len(pf.T) and numbered:  # e.g. images 1..3 of a 5-pose file: file n takes pose n
        first = 1 if min(int(fp.stem) for fp in paths) >= 1 else 0
        idx = np.array([int(fp.stem) - first for fp in paths])
        if idx.max() < len(pf.T):
            warnings.append(f"{len(pf.T)} poses in {pp.name} for {len(paths)} files: file n takes pose line n ({'1' if first else '0'}-based, by the file numbers)")
            t = pf.t_ns[idx] if pf.t_ns is not None else np.round(idx * period_s * 1e9).astype(np.int64)
            return paths, t, pf.T[idx], False
    if len(paths) != len(pf.T):
        raise ImporterError(f"{pp}: expected one pose per cloud file ({len(paths)} in {src}, in name order), found {len(pf.T)} poses ({pf.fmt})")
    t = pf.t_ns if pf.t_ns is not None else np.round(np.arange(len(paths)) * period_s * 1e9).astype(np.int64)
    return paths, t, pf.T, False
