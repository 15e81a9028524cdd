"""Doc 002 Table 5.1 on held-out runs: RMS roll / pitch error (degrees) per method and distance.

For every prediction distance ``D`` (default 0..4 dm = 0..40 cm) the Alg. 2 samples of the runs
are pooled; each model's linear, PWC and GP regressors predict the attitude the robot will have
``D`` ahead, and the **physics** column is the first-principle pose solver (doc 000 eq. 1, 5;
:func:`terrainstudio.physics.solve_pose`) on the same DEM: the robot (in the desired flipper
angles of its mode at frame ``i``) rested at ``D`` ahead on a 26 x 8-cell (2.6 x 0.8 m: the robot
with its flippers) robot-centric DEM of frame ``i`` built from the same voxels and statistic
(mean + 2 std), gaps plane-filled where a plane fits (cells that stay unknown do not support).

Example:
    >>> res = evaluate_attitude(["models/attitude"], ["data/indoor_obstacles_s7"])   # doctest: +SKIP
    >>> print(format_table(res))                                                     # doctest: +SKIP
"""

from __future__ import annotations

from pathlib import Path

import numpy as np

from .dataset import AttitudeDataConfig, AttitudeSamples, attitude_samples, fill_plane_batch, robot_centric_moments, world_voxels
from .models import AttitudeModel
from .regression import rms

__all__ = ["evaluate_attitude", "format_table", "table_markdown", "physics_attitude", "PHYSICS_DEM_SHAPE", "find_models"]

PHYSICS_DEM_SHAPE = (26, 8)


def physics_attitude(reader, vox, s: AttitudeSamples, cfg: AttitudeDataConfig = AttitudeDataConfig(), modes=None) -> tuple[np.ndarray, np.ndarray]:
    """Roll and pitch ``(M,)`` rad of the pose solver at ``D`` ahead on the DEM of each sample's frame.

    Args:
        modes: ``(M,)`` Table 2.1 mode numbers to solve in (default: the samples' own modes).
    """
    from ...physics import solve_pose

    robot = reader.robot()
    M = len(s)
    if M == 0:
        return np.zeros(0), np.zeros(0)
    poses = np.asarray(reader.poses, np.float64)
    off = s.shift_dm * cfg.resolution
    cnt, mean, var = robot_centric_moments(vox, poses, s.frame, PHYSICS_DEM_SHAPE, np.full(M, off), cfg.resolution)
    elev = mean + 2.0 * np.sqrt(var)
    elev = fill_plane_batch(elev, cfg.fill_radius, fallback=False).astype(np.float32)
    mode = s.mode if modes is None else np.broadcast_to(np.asarray(modes), (M,))
    table = {int(m): robot.mode_angles(int(m)) for m in np.unique(mode)}
    joints = np.stack([table[int(m)] for m in mode])
    ok = np.isfinite(elev).reshape(M, -1).any(1)
    roll = np.full(M, np.nan)
    pitch = np.full(M, np.nan)
    if ok.any():
        sol = solve_pose(elev[ok], x=np.full(ok.sum(), off), y=np.zeros(ok.sum()), yaw=np.zeros(ok.sum()), robot=robot,
                         joint_angles=joints[ok], resolution=cfg.resolution, center=(off, 0.0))
        roll[ok], pitch[ok] = sol.roll, sol.pitch
    return roll, pitch


def find_models(paths) -> list[Path]:
    """Checkpoint folders: a path with a ``card.json`` is one; a folder (e.g. ``models/``) gives its
    attitude checkpoints."""
    from ..support.evaluate import expand_models

    return expand_models(paths, task="attitude")  # the loader reports a missing or foreign checkpoint


def evaluate_attitude(models, sessions, shifts=(0, 1, 2, 3, 4), physics: bool = True,
                      cfg: AttitudeDataConfig | None = None, progress=None, common_frames: bool = False) -> dict:
    """Table 5.1 as a dict (RMS in degrees), pooled over ``sessions``.

    Each distance pools its own Alg. 2 samples (doc 002: fewer at longer distances, and not the same
    frames). With ``common_frames`` every distance is scored on the same frames: those of each run
    that have a sample at every distance in ``shifts`` (so the rows differ only by the distance).

    Returns:
        ``{"sessions": [...], "models": [...], "columns": [...], "rows": [{"distance_cm", "n",
        "pitch": {column: deg}, "roll": {column: deg}}]}``; columns ``<model>/<method>`` and
        ``physics``.
    """
    from ...sessions.reader import SessionReader
    from .dataset import check_attitude_robot

    loaded = [(p.name, AttitudeModel.load(p)) for p in find_models(models)]
    if not loaded and not physics:
        raise ValueError("nothing to evaluate: no model and no physics column")
    cfg = cfg or (loaded[0][1].data_config if loaded else AttitudeDataConfig())
    readers = []
    for p in sessions:
        r = SessionReader(p)
        check_attitude_robot(r)
        readers.append((r, world_voxels(r, cfg)))
    if not readers:
        raise ValueError("no session to evaluate on")
    columns = [f"{name}/{m}" for name, mdl in loaded for m in mdl.methods] + (["physics"] if physics else [])
    keep_frames = None
    if common_frames:  # per run, the frames with a sample at every distance
        keep_frames = []
        for r, vox in readers:
            common = None
            for D in shifts:
                f = attitude_samples(r, int(D), cfg, vox=vox).frame
                common = f if common is None else np.intersect1d(common, f)
            keep_frames.append(common)
    rows = []
    for D in shifts:
        pred = {c: {"roll": [], "pitch": []} for c in columns}
        truth = {"roll": [], "pitch": []}
        n = 0
        for k, (r, vox) in enumerate(readers):
            s = attitude_samples(r, int(D), cfg, vox=vox)
            if keep_frames is not None:
                s = s.take(np.flatnonzero(np.isin(s.frame, keep_frames[k])))
            n += len(s)
            truth["roll"].append(s.roll)
            truth["pitch"].append(s.pitch)
            for name, mdl in loaded:
                out = mdl.predict_samples(s)
                for m in mdl.methods:
                    for a in ("roll", "pitch"):
                        pred[f"{name}/{m}"][a].append(out[m][a])
            if physics:
                pr, pp = physics_attitude(r, vox, s, cfg)
                pred["physics"]["roll"].append(pr)
                pred["physics"]["pitch"].append(pp)
        row = {"distance_cm": int(D) * 10, "n": int(n), "pitch": {}, "roll": {}}
        for a in ("roll", "pitch"):
            t = np.concatenate(truth[a])
            for c in columns:
                p = np.concatenate(pred[c][a])
                ok = np.isfinite(p)
                row[a][c] = float(np.degrees(rms(p[ok], t[ok]))) if ok.any() else None
        rows.append(row)
        if progress:
            progress(f"D = {int(D) * 10} cm: {n} samples")
    return {"sessions": [r.name for r, _ in readers], "models": [n for n, _ in loaded], "columns": columns, "rows": rows,
            "common_frames": bool(common_frames)}


def format_table(res: dict) -> str:
    """Table 5.1 as text: one line per distance, pitch then roll columns."""
    cols = res["columns"]
    short = [c.split("/", 1)[1] if "/" in c and len(res["models"]) == 1 else c for c in cols]
    w = max([8] + [len(c) + 1 for c in short])
    head1 = f"{'':>14} {'':>6} " + f"{'pitch RMS error [deg]':<{w * len(cols)}} | roll RMS error [deg]"
    head2 = f"{'distance [cm]':>14} {'n':>6} " + "".join(f"{c:>{w}}" for c in short) + " | " + "".join(f"{c:>{w}}" for c in short)
    lines = [f"doc 002 Table 5.1 on {', '.join(res['sessions'])}"
             + (" (the same frames at every distance)" if res.get("common_frames") else ""), head1, head2]

    def f(v):
        return f"{'-':>{w}}" if v is None else f"{v:>{w}.2f}"

    for row in res["rows"]:
        lines.append(f"{row['distance_cm']:>14} {row['n']:>6} " + "".join(f(row["pitch"][c]) for c in cols) + " | "
                     + "".join(f(row["roll"][c]) for c in cols))
    return "\n".join(lines) + "\n"


def table_markdown(res: dict) -> str:
    """Table 5.1 as a Markdown table (the model card's README): pitch then roll, one row per distance,
    each method's margin to linear on pitch (negative: below linear)."""
    cols = res["columns"]
    short = [c.split("/", 1)[1] if "/" in c else c for c in cols]
    lin = next((c for c in cols if c.endswith("/linear")), None)
    others = [c for c in cols if c != lin and c != "physics"] if lin else []
    head = (["distance [cm]", "n"] + [f"pitch {c}" for c in short] + [f"roll {c}" for c in short]
            + [f"pitch {c.split('/', 1)[1]} - linear" for c in others])
    f = lambda v: "-" if v is None else f"{v:.2f}"  # noqa: E731
    lines = ["| " + " | ".join(head) + " |", "|" + "---|" * len(head)]
    for row in res["rows"]:
        cells = [str(row["distance_cm"]), str(row["n"])] + [f(row["pitch"][c]) for c in cols] + [f(row["roll"][c]) for c in cols]
        cells += [f(None if row["pitch"][c] is None or row["pitch"][lin] is None else row["pitch"][c] - row["pitch"][lin]) for c in others]
        lines.append("| " + " | ".join(cells) + " |")
    scope = " Every distance on the same frames (those with a sample at every distance)." if res.get("common_frames") else ""
    return f"Held-out runs: {', '.join(res['sessions'])}. RMS error in degrees (eq. 3.22).{scope}\n\n" + "\n".join(lines) + "\n"
