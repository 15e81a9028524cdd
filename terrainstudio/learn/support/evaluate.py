"""Doc 000 Tables I and II for li and learned support models (``terrainstudio evaluate support``).

For every evaluated keyframe of every session, each method (the ``li`` baseline and every model)
predicts a support map; then

* **pose rows** (roll, pitch, z): the first-principle pose (:func:`terrainstudio.physics.solve_pose`)
  is solved on the predicted map for every frame in force at that keyframe, at the frame's true
  x, y, yaw (and joint angles) in the keyframe map's frame, and compared with the frame's true
  roll, pitch and z (``truth/frame_pose.npy`` where the session has it, else the recorded pose;
  :func:`terrainstudio.learn.metrics.poses_in_keyframe_frames`);
* **heightmap row**: the predicted map against the reference on the cells where the reference is
  known and below 0.3 m (doc 000 sec. IV-C); the reference is the dense ground truth on rigid
  runs (Table I) and the **true support layer** on flexible runs (Table II: doc 000 uses a
  hand-annotated support subset; the simulator stores the true one);
* blocks ``measured`` (frames whose input is known under every mass point of the robot at the
  true pose, keyframes all of whose frames are; :func:`terrainstudio.learn.metrics.footprint_measured`)
  and ``all``; RMS pooled over all sessions of a table.

A session is **flexible** (Table II) when it has a true support layer and the dense ground truth
lies more than :data:`FLEX_MARGIN` above it on at least :data:`FLEX_FRACTION` of the cells where
both are known and the support is below 0.3 m (vegetation measured above the support); every
simulated run stores a support layer, and on the rigid worlds the two differ only at obstacle
edges, where a DEM cell takes its highest return (3-6 % of the cells of the sample runs;
``outdoor_flexible``: 98 %). ``terrain="rigid"`` /
``"flexible"`` overrides the rule.

Example:
    >>> res = evaluate_support([], ["sample_data/indoor_obstacles"], keyframes=2)  # doctest: +SKIP
    >>> print(format_text(res))  # doctest: +SKIP
"""

from __future__ import annotations

from dataclasses import dataclass, field
from pathlib import Path
from typing import Callable

import numpy as np

from terrainstudio.learn.metrics import (
    BLOCKS,
    GT_HEIGHT_LIMIT,
    POSE_ROWS,
    TABLE_ROWS,
    error_table,
    heightmap_errors,
    measured_frames,
    measured_keyframes,
    poses_in_keyframe_frames,
)

__all__ = [
    "TASK",
    "FLEX_MARGIN",
    "FLEX_FRACTION",
    "MEASURED_RULE",
    "Column",
    "MissingInputs",
    "li_column",
    "oracle_columns",
    "model_column",
    "expand_models",
    "expand_sessions",
    "predict_support_maps",
    "select_keyframes",
    "terrain_kind",
    "evaluate_session",
    "evaluate_support",
    "format_text",
    "format_markdown",
]

TASK = "support"


class MissingInputs(ValueError):
    """A model needs input channels (visual features) that a session does not have."""

FLEX_MARGIN = 0.10
FLEX_FRACTION = 0.20
MEASURED_RULE = ("measured: frames whose keyframe input is known in every cell under the robot's mass points "
                 "at the frame's true pose; keyframes all of whose evaluated frames are measured")
TABLE_TITLES = {"rigid": "Table I: rigid terrain", "flexible": "Table II: flexible terrain"}
REFERENCES = {"rigid": "ground_truth", "flexible": "truth_support"}


@dataclass
class Column:
    """One method of the tables: a name and a map predictor ``predict(reader, kfs) -> (len(kfs), H, W)``."""

    name: str
    method: str  # "li", "r", "r+p", "r+kkt", ...
    soft: bool
    predict: Callable
    info: dict = field(default_factory=dict)
    robot: str | None = None  # the robot a model was trained for (None: any)


def li_column(max_hole_cells: int | None = None) -> Column:
    """The ``li`` baseline: unknown input cells filled by linear interpolation (doc 000 "li")."""
    from terrainstudio.core.gapfill import fill_linear

    def predict(reader, kfs):
        return np.stack([fill_linear(np.asarray(reader.input_heightmap(int(k)).elevation, np.float32), max_hole_cells)
                         for k in kfs]).astype(np.float32)

    return Column("li", "li", False, predict, {"title": "linear interpolation of the sparse input (doc 000 li)"})


def oracle_columns() -> list[Column]:
    """Reference columns: the pose solved on the dense ground truth and on the true support layer
    (where recorded; skipped elsewhere). They show how much of a pose error is the solver's and
    the simulator's own, not the map's."""

    def ground_truth(reader, kfs):
        return np.stack([reader.ground_truth_heightmap(int(k)).elevation for k in kfs]).astype(np.float32)

    def truth_support(reader, kfs):
        maps = [reader.truth_support_heightmap(int(k)) for k in kfs]
        if any(m is None for m in maps):
            raise MissingInputs(f"session {reader.name!r} has no true support layer")
        return np.stack([m.elevation for m in maps]).astype(np.float32)

    return [Column("ground_truth", "ground_truth", False, ground_truth, {"title": "the dense ground-truth map (oracle)"}),
            Column("truth_support", "truth_support", False, truth_support, {"title": "the true support layer (oracle)"})]


def _is_soft(card) -> bool:
    """A soft-terrain model: ``extra.kind == "soft"``, a ``soft`` option, or a soft architecture."""
    extra = card.extra or {}
    if extra.get("kind") in ("soft", "rigid"):
        return extra["kind"] == "soft"
    for d in (extra.get("options"), extra, card.config):
        if isinstance(d, dict) and "soft" in d:
            return bool(d["soft"])
    return "soft" in str(card.architecture.get("name", "")) or "soft" in str(card.method)


def predict_support_maps(model, card, reader, kfs, device: str = "cpu", batch_size: int = 4) -> np.ndarray:
    """``(len(kfs), H, W)`` float32 support maps of ``model`` on whole keyframe maps of ``reader``.

    The input channels are built by :class:`~terrainstudio.learn.support.dataset.SupportDataset`
    (uncropped, unflipped) and must be the card's ``input_channels``.
    """
    import torch

    from terrainstudio.learn.support.dataset import SupportDataset

    want = list(card.input_channels)
    feats = want[2:]
    if feats and list(reader.feature_names) != feats:
        raise MissingInputs(f"model {card.name!r} needs the visual feature channels {feats}; session {reader.name!r} has "
                            f"{list(reader.feature_names) or 'none'}")
    ds = SupportDataset([reader.path], crop=None, augment=False, features=bool(feats), max_poses=1,
                        keyframes={0: np.asarray(kfs, int)})
    if ds.input_channels != want:
        raise ValueError(f"model {card.name!r} expects the input channels {want}, the dataset gives {ds.input_channels}")
    out = []
    # channels-last convolutions are about 2x faster on the CPU (bench_learn: ~24 vs ~47 ms per
    # 256 x 256 keyframe on 2 cores); the result is the same network output
    model = model.to(memory_format=torch.channels_last)
    with torch.inference_mode():
        for s in range(0, len(ds), batch_size):
            x = torch.from_numpy(np.stack([ds[i]["input"] for i in range(s, min(s + batch_size, len(ds)))])).to(device)
            out.append(model(x.contiguous(memory_format=torch.channels_last)).float().cpu().numpy())
    return np.concatenate(out).astype(np.float32) if out else np.zeros((0,) + tuple(reader.keyframe_grid["shape"]), np.float32)


def model_column(path, device: str = "cpu", name: str | None = None) -> Column:
    """A checkpoint folder as a column (``ValueError`` naming the problem when it cannot be loaded)."""
    from terrainstudio.learn.checkpoint import load_checkpoint
    from terrainstudio.learn.support import networks  # noqa: F401  (registers the architectures)

    path = Path(path)
    model, card = load_checkpoint(path, task=TASK, map_location=device)
    info = {"path": str(path), "card_name": card.name, "method": card.method, "robot": card.robot,
            "architecture": card.architecture.get("name"), "input_channels": list(card.input_channels),
            "n_parameters": card.n_parameters, "data": [d.get("name") for d in card.data]}

    def predict(reader, kfs):
        return predict_support_maps(model, card, reader, kfs, device)

    method = " ".join(w for w in str(card.method).split() if w != "soft")  # "r+kkt soft" -> "r+kkt" (+ soft flag)
    return Column(name or path.name, method, _is_soft(card), predict, info, robot=card.robot)


def expand_models(paths, task: str | None = None) -> list[Path]:
    """Checkpoint folders from ``paths``: a folder with a ``card.json`` is one, another folder
    contributes its sub-folders that have one (e.g. ``models/``; with ``task`` only that task's);
    a missing path is passed on (the loader reports it)."""
    from terrainstudio.core.folders import expand_folders

    keep = None if task is None else (lambda q: _card_task(q) == task)
    return expand_folders(paths, "card.json", "checkpoint" if task is None else f"{task} checkpoint", keep=keep, missing_ok=True)


def _card_task(folder: Path) -> str | None:
    """The ``task`` of a checkpoint folder's card (None when it is unreadable)."""
    import json

    try:
        return json.loads((Path(folder) / "card.json").read_text()).get("task")
    except (OSError, ValueError, AttributeError):
        return None


def expand_sessions(paths) -> list[Path]:
    """Session folders from ``paths``: a folder with a ``manifest.json`` is one, another folder
    contributes its sub-folders that have one."""
    from terrainstudio.core.folders import expand_folders

    return expand_folders(paths, "manifest.json", "session")


def select_keyframes(K: int, keyframes="all") -> np.ndarray:
    """Keyframe positions to evaluate: all, or ``N`` evenly spaced ones (first and last included)."""
    if keyframes in (None, "all"):
        return np.arange(K)
    n = int(keyframes)
    if n <= 0:
        raise ValueError(f"keyframes: expected 'all' or a positive number, found {keyframes!r}")
    return np.unique(np.linspace(0, K - 1, min(n, K)).round().astype(int))


def terrain_kind(reader, kfs) -> tuple[str, float | None]:
    """``("rigid" | "flexible", fraction)``: see the module doc (fraction None without a support layer)."""
    if reader.truth_support_heightmap(int(kfs[0])) is None:
        return "rigid", None
    n = m = 0
    for k in kfs:
        gt = np.asarray(reader.ground_truth_heightmap(int(k)).elevation, float)
        sup = np.asarray(reader.truth_support_heightmap(int(k)).elevation, float)
        with np.errstate(invalid="ignore"):
            ok = np.isfinite(gt) & np.isfinite(sup) & (sup < GT_HEIGHT_LIMIT)
            n += int(ok.sum())
            m += int((ok & (gt - sup > FLEX_MARGIN)).sum())
    frac = m / n if n else 0.0
    return ("flexible" if frac >= FLEX_FRACTION else "rigid"), frac


def _reference_maps(reader, kfs, kind: str) -> np.ndarray:
    if kind == "flexible":
        maps = [reader.truth_support_heightmap(int(k)) for k in kfs]
        if any(m is None for m in maps):
            raise ValueError(f"session {reader.name!r}: terrain 'flexible' needs a true support layer (truth/keyframes_support.npy)")
    else:
        maps = [reader.ground_truth_heightmap(int(k)) for k in kfs]
    return np.stack([m.elevation for m in maps]).astype(np.float32)


def _solve(maps_k: np.ndarray, rel: np.ndarray, joints, robot, hm, tol: float) -> tuple[np.ndarray, np.ndarray]:
    """``(q (F, 3) [roll, pitch, z] with NaN rows where no pose exists, converged (F,))`` on one map."""
    from terrainstudio.physics import solve_pose

    def one(sl):
        sol = solve_pose(maps_k[None], rel[sl, 0], rel[sl, 1], rel[sl, 5], robot,
                         joint_angles=None if joints is None else joints[sl],
                         resolution=hm.resolution, center=hm.center, tol=tol)
        return np.stack([np.asarray(sol.roll, float), np.asarray(sol.pitch, float), np.asarray(sol.z, float)], -1), np.asarray(sol.converged, bool)

    F = len(rel)
    try:
        return one(slice(0, F))
    except ValueError:  # a pose with no known cell under the robot (e.g. li outside the convex hull)
        q = np.full((F, 3), np.nan)
        conv = np.zeros(F, bool)
        for f in range(F):
            try:
                q[f], conv[f] = (a[0] for a in one(slice(f, f + 1)))
            except ValueError:
                pass
        return q, conv


def evaluate_session(path, columns: list[Column], keyframes="all", tol: float = 1e-3, terrain: str = "auto",
                     progress: Callable[[str], None] | None = None) -> dict:
    """Errors of every column on one session (raw, for pooling) and the session's own table.

    Returns:
        ``{"name", "path", "terrain", "flexible_fraction", "reference", "pose_source", "keyframes",
        "n_frames", "n_measured_frames", "n_measured_keyframes", "converged": {column: fraction},
        "failed": {column: poses without a solution}, "skipped": {column: why it could not run},
        "blocks", "counts", "_pose_errors",
        "_map_errors"}`` (the ``_`` entries hold the arrays pooled by :func:`evaluate_support`).
    """
    from terrainstudio.core.rotations import wrap_angle
    from terrainstudio.sessions import SessionReader

    if terrain not in ("auto", "rigid", "flexible"):
        raise ValueError(f"terrain: expected 'auto', 'rigid' or 'flexible', found {terrain!r}")
    path = Path(path)
    try:
        reader = SessionReader(path, validate=False)
    except Exception as e:
        raise ValueError(f"{path}: not a readable session ({e})") from None
    K = len(reader.keyframe_indices)
    if K == 0:
        raise ValueError(f"session {reader.name!r} ({path}) has no keyframes: no maps to evaluate")
    for c in columns:
        if c.robot is not None and c.robot != reader.robot_name:
            raise ValueError(f"model {c.name!r} was trained for robot {c.robot!r}; session {reader.name!r} is a {reader.robot_name!r} run")
    kfs = select_keyframes(K, keyframes)
    rel, kf_of, pose_src = poses_in_keyframe_frames(reader, truth=True)
    frames = np.nonzero(np.isin(kf_of, kfs))[0]
    robot = reader.robot()
    joints = None if reader.joints is None else np.asarray(reader.joints, float)
    frame_meas = measured_frames(reader, frames, truth=True, robot=robot)
    kf_meas = measured_keyframes(frame_meas, kf_of, frames, K)[kfs]
    if terrain == "auto":
        kind, frac = terrain_kind(reader, kfs)
    else:
        kind, frac = terrain, None
    ref = _reference_maps(reader, kfs, kind)
    gt = rel[:, [3, 4, 2]]
    pose_errors, map_errors, converged, failed, skipped = {}, {}, {}, {}, {}
    for col in columns:
        if progress:
            progress(f"{reader.name}: {col.name} on {len(kfs)} keyframes")
        try:
            maps = np.asarray(col.predict(reader, kfs), np.float32)
        except MissingInputs as e:  # e.g. a soft model (visual features) on a run without features
            skipped[col.name] = str(e)
            continue
        if maps.shape != ref.shape:
            raise ValueError(f"{col.name}: expected maps of shape {ref.shape}, found {maps.shape}")
        map_errors[col.name] = {"err": [heightmap_errors(maps[n : n + 1], ref[n : n + 1])[0] for n in range(len(kfs))],
                                "measured": kf_meas}
        errs, meas, conv = [], [], []
        for n, k in enumerate(kfs):
            f = frames[kf_of[frames] == k]
            if not len(f):
                continue
            q, c = _solve(maps[n], rel[f], None if joints is None else joints[f], robot, reader.input_heightmap(int(k)), tol)
            e = q - gt[f]
            e[:, :2] = wrap_angle(e[:, :2])
            ok = np.isfinite(q).all(1)
            errs.append(e[ok])
            meas.append(frame_meas[f][ok])
            conv.append(c[ok])
        err = np.concatenate(errs) if errs else np.zeros((0, 3))
        pose_errors[col.name] = {"err": err, "measured": np.concatenate(meas) if meas else np.zeros(0, bool)}
        n_ok = len(err)
        converged[col.name] = float(np.concatenate(conv).mean()) if n_ok else None
        failed[col.name] = int(len(frames) - n_ok)
    names = [c.name for c in columns]
    blocks, counts = error_table(names, pose_errors, map_errors)
    return {
        "name": reader.name, "path": str(path), "robot": reader.robot_name, "terrain": kind,
        "flexible_fraction": frac, "reference": REFERENCES[kind], "pose_source": pose_src,
        "keyframes": kfs.tolist(), "n_frames": int(len(frames)), "n_measured_frames": int(frame_meas[frames].sum()),
        "n_measured_keyframes": int(kf_meas.sum()), "converged": converged, "failed": failed, "skipped": skipped,
        "blocks": blocks, "counts": counts, "_pose_errors": pose_errors, "_map_errors": map_errors,
    }


def _pool(columns: list[str], runs: list[dict]) -> tuple[dict, dict]:
    """Pooled blocks of the runs (a column counts only the runs it ran on)."""
    pose, maps = {}, {}
    for c in columns:
        ran = [r for r in runs if c in r["_pose_errors"]]
        if not ran:
            continue
        pose[c] = {"err": np.concatenate([r["_pose_errors"][c]["err"] for r in ran]),
                   "measured": np.concatenate([r["_pose_errors"][c]["measured"] for r in ran])}
        maps[c] = {"err": [e for r in ran for e in r["_map_errors"][c]["err"]],
                   "measured": np.concatenate([r["_map_errors"][c]["measured"] for r in ran])}
    return error_table(columns, pose, maps)


def evaluate_support(model_dirs, sessions, *, keyframes="all", include_li: bool = True, tol: float = 1e-3,
                     terrain: str = "auto", device: str = "cpu", oracles: bool = False,
                     progress: Callable[[str], None] | None = None) -> dict:
    """Tables I (rigid runs) and II (flexible runs) of li and every model on the sessions.

    Args:
        model_dirs: checkpoint folders (or folders of them, e.g. ``models/``); may be empty.
        sessions: session folders (or folders of them).
        keyframes: ``"all"`` or ``N`` evenly spaced keyframes per session.
        include_li: add the li baseline column (first); oracles: add the columns of
            :func:`oracle_columns` (last).
        tol: the pose solver's tolerance; terrain: ``"auto"`` (the module doc's rule), ``"rigid"``
            or ``"flexible"`` for every session; device: where the networks run.

    Returns:
        ``{"columns": [...], "methods": {column: {"method", "soft", ...}}, "tables": {"rigid" |
        "flexible": {"title", "reference", "sessions", "blocks", "counts", "n_frames",
        "n_measured_frames", "n_keyframes", "n_measured_keyframes"} | None}, "sessions": [...],
        "units", "gt_height_limit", "measured_rule"}`` (JSON-serialisable; RMS in rad and m).

    Raises:
        ValueError: a checkpoint that cannot be loaded or is of another robot, a session that
            cannot be read or has no keyframes, no sessions at all.
    """
    session_paths = expand_sessions(sessions)
    if not session_paths:
        raise ValueError("sessions: expected at least one session folder")
    columns = [li_column()] if include_li else []
    names = {c.name for c in columns}
    for p in expand_models(model_dirs, task="support"):  # models/ holds other tasks' checkpoints too
        col = model_column(p, device)
        base, i = col.name, 2
        while col.name in names:
            col.name = f"{base}_{i}"
            i += 1
        names.add(col.name)
        columns.append(col)
    if oracles:
        columns += [c for c in oracle_columns() if c.name not in names]
    if not columns:
        raise ValueError("expected at least one method (li or a model)")
    runs = [evaluate_session(p, columns, keyframes, tol, terrain, progress) for p in session_paths]
    cols = [c.name for c in columns]
    tables = {}
    for kind in ("rigid", "flexible"):
        rs = [r for r in runs if r["terrain"] == kind]
        if not rs:
            tables[kind] = None
            continue
        blocks, counts = _pool(cols, rs)
        tables[kind] = {
            "title": TABLE_TITLES[kind], "reference": REFERENCES[kind], "sessions": [r["name"] for r in rs],
            "blocks": blocks, "counts": counts,
            "n_frames": sum(r["n_frames"] for r in rs), "n_measured_frames": sum(r["n_measured_frames"] for r in rs),
            "n_keyframes": sum(len(r["keyframes"]) for r in rs), "n_measured_keyframes": sum(r["n_measured_keyframes"] for r in rs),
        }
    return {
        "columns": cols,
        "methods": {c.name: {**c.info, "method": c.method, "soft": c.soft} for c in columns},
        "tables": tables,
        "sessions": [{k: v for k, v in r.items() if not k.startswith("_")} for r in runs],
        "units": {"roll": "rad", "pitch": "rad", "z": "m", "heightmap": "m"},
        "gt_height_limit": GT_HEIGHT_LIMIT,
        "measured_rule": MEASURED_RULE,
        "keyframes": keyframes,
    }


# ---------------------------------------------------------------------------------------- output
_LABELS = {"roll": "roll [deg]", "pitch": "pitch [deg]", "z": "z [m]", "heightmap": "heightmap [m]"}


def _cell(row: str, v) -> str:
    if v is None:
        return "-"
    return f"{np.degrees(v):.2f}" if row in ("roll", "pitch") else f"{v:.3f}"


def _grid(res: dict) -> tuple[list[str], list[list[str]], list[str]]:
    """Header, rows ``[block, error, values...]`` and notes of the side-by-side table."""
    kinds = [k for k in ("rigid", "flexible") if res["tables"].get(k)]
    cols = res["columns"]
    header = ["block", "error"] + [f"{'I' if k == 'rigid' else 'II'}: {c}" for k in kinds for c in cols]
    rows = []
    for b in BLOCKS:
        for n, row in enumerate(TABLE_ROWS):
            rows.append([b if n == 0 else "", _LABELS[row]] + [_cell(row, res["tables"][k]["blocks"][b][row][c]) for k in kinds for c in cols])
        for what in ("frames", "keyframes"):
            rows.append(["", what] + [str(res["tables"][k]["counts"][b][c].get(what, "-")) for k in kinds for c in cols])
    notes = []
    for k in kinds:
        t = res["tables"][k]
        ref = "the true support layer" if t["reference"] == "truth_support" else "the dense ground truth"
        notes.append(f"{'I' if k == 'rigid' else 'II'} = {t['title']} ({len(t['sessions'])} run(s): {', '.join(t['sessions'])}; "
                     f"heightmap vs {ref} on cells below {res['gt_height_limit']} m; measured {t['n_measured_frames']}/"
                     f"{t['n_frames']} frames, {t['n_measured_keyframes']}/{t['n_keyframes']} keyframes)")
    for r in res["sessions"]:
        for c, why in r.get("skipped", {}).items():
            notes.append(f"{c} not evaluated on {r['name']}: {why}")
    methods = res["methods"]
    notes.append("methods: " + ", ".join(f"{c} = {methods[c]['method']}{' (soft)' if methods[c]['soft'] else ''}" for c in cols))
    notes.append(res["measured_rule"] + "; pose = solve_pose on each map vs the true pose")
    return header, rows, notes


def format_text(res: dict) -> str:
    """Tables I and II side by side as plain text (roll, pitch in degrees)."""
    header, rows, notes = _grid(res)
    if len(header) == 2:
        return "no table: no session evaluated\n"
    w = [max(len(r[i]) for r in [header] + rows) for i in range(len(header))]
    fmt = lambda r: "  ".join(s.ljust(w[i]) if i < 2 else s.rjust(w[i]) for i, s in enumerate(r)).rstrip()  # noqa: E731
    lines = [fmt(header)] + [fmt(r) for r in rows]
    return "\n".join(lines + [""] + notes) + "\n"


def format_markdown(res: dict) -> str:
    """Tables I and II side by side as a markdown table (what the README quotes)."""
    header, rows, notes = _grid(res)
    if len(header) == 2:
        return "no table: no session evaluated\n"
    out = ["| " + " | ".join(header) + " |", "|" + "|".join(["---", "---"] + ["---:"] * (len(header) - 2)) + "|"]
    out += ["| " + " | ".join(f"**{c}**" if i == 0 and c else c for i, c in enumerate(r)) + " |" for r in rows]
    return "\n".join(out + [""] + [f"* {n}" for n in notes]) + "\n"
