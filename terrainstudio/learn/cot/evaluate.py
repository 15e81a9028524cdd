"""Table I of doc 003 on held-out runs: the inference phase from the aerial scan.

For each held-out run (simulated evaluation seeds 0-9, never trained on) the robot is virtually
walked along its recorded path; at each stride the aerial scan's points within 0.2 m of the
stride's position are described (:func:`~.dataset.aerial_features_at`) and every learner
predicts the stride's CoT as the mean of its predictions over them. The error is
``|predicted - measured|`` per stride; Table I lists its mean and variance per (learner, feature
set) over all strides of all runs. As in doc 003 the incremental learners (IGMN, Hoeffding tree)
are further taught by the aerial features with the measured CoT after each prediction; the batch
learners (SVR, tree) only predict. Each run starts from the stored model.
"""

from __future__ import annotations

import copy
from pathlib import Path

import numpy as np

from .features import feature_set_columns
from .model import CotModel, load_cot_model
from .signal import cot_per_stride

__all__ = ["evaluate_cot", "format_table", "aerial_scan_for"]


def aerial_scan_for(session_path) -> Path:
    """The aerial scan of a run: ``<data folder>/<session>_aerial.laz`` (``ValueError`` if missing)."""
    from terrainstudio.sessions.simulate.aerial import aerial_scan_path

    p = aerial_scan_path(session_path)
    if not p.is_file():
        raise ValueError(f"session {Path(session_path).name}: expected its aerial scan {p} (terrainstudio simulate ... --aerial 0.1)")
    return p


def _evaluate_run(model: CotModel, reader, max_pairs: int, rng, learn: bool = True) -> dict:
    from scipy.spatial import cKDTree

    from terrainstudio.sessions.simulate.aerial import read_aerial_scan

    from .dataset import aerial_features_at

    sig = cot_per_stride(reader)
    xyz, rgb, _ = read_aerial_scan(aerial_scan_for(reader.path))
    valid = np.flatnonzero(sig.valid())
    A, F, cnt = aerial_features_at(xyz, rgb, sig.xyz[valid, :2], radius=0.2)
    A, F = A[cnt >= 5], F[cnt >= 5]
    tree = cKDTree(A[:, :2])
    cols = {k: feature_set_columns(k[1], k[2]) for k in model.learners}
    err: dict = {k: [] for k in model.learners}
    pred: dict = {k: [] for k in model.learners}
    used = []
    for s in valid:
        near = np.asarray(tree.query_ball_point(sig.xyz[s, :2], 0.2), np.int64)
        if len(near) == 0:
            continue
        if len(near) > max_pairs:
            near = np.sort(rng.choice(near, max_pairs, replace=False))
        y = float(sig.cot[s])
        used.append(s)
        for key, lr in model.learners.items():
            X = F[near][:, cols[key]]
            p = float(np.mean(lr.predict(X)))
            pred[key].append(p)
            err[key].append(abs(p - y))
            if learn and lr.incremental:
                lr.learn_many(X, np.full(len(X), y))
    return {"err": err, "pred": pred, "strides": np.asarray(used), "cot": sig.cot[np.asarray(used, np.int64)]}


def evaluate_cot(model_paths, sessions, max_pairs: int = 10, seed: int = 0, progress=None) -> dict:
    """Table I for every model on the held-out runs (JSON-able)."""
    from terrainstudio.sessions import SessionReader

    out = {"models": [], "sessions": [str(s) for s in sessions]}
    readers = [SessionReader(s) for s in sessions]
    for r in readers:
        cot_per_stride(r)  # a clear error first for a run without power / velocity
        aerial_scan_for(r.path)
    for mp in model_paths:
        base = load_cot_model(mp)
        errs: dict = {k: [] for k in base.learners}
        for i, r in enumerate(readers):
            if progress:
                progress(f"{Path(mp).name}: {r.name} ({i + 1}/{len(readers)})")
            m = CotModel({k: copy.deepcopy(v) for k, v in base.learners.items()}, base.info)
            res = _evaluate_run(m, r, max_pairs, np.random.default_rng([seed, i]))
            for k, e in res["err"].items():
                errs[k].extend(e)
        rows = []
        for (kind, colour, geom), e in errs.items():
            e = np.asarray(e)
            rows.append({"key": [kind, colour, geom], "learner": kind, "colour": colour, "geometry": geom,
                         "mean": float(e.mean()) if len(e) else float("nan"), "var": float(e.var()) if len(e) else float("nan"),
                         "n": int(len(e))})
        rows.sort(key=lambda r: (r["learner"], r["mean"]))
        best = {}
        for r in rows:
            if r["learner"] not in best or r["mean"] < best[r["learner"]]["mean"]:
                best[r["learner"]] = r
        inc = min((best[k]["mean"] for k in ("igmn", "hoeffding") if k in best), default=float("nan"))
        bat = min((best[k]["mean"] for k in ("svr", "tree") if k in best), default=float("nan"))
        out["models"].append({"model": str(mp), "rows": rows,
                              "best": {k: {"colour": v["colour"], "geometry": v["geometry"], "mean": v["mean"]} for k, v in best.items()},
                              "incremental_vs_batch": {"best_incremental": inc, "best_batch": bat, "ratio": inc / bat if bat else float("nan"),
                                                       "within_20_percent": bool(inc <= 1.2 * bat)}})
    return out


def format_table(res: dict) -> str:
    """Table I as text: one block per model (learner, colour, geometry, mean and variance of |error| x 100)."""
    lines = []
    for m in res["models"]:
        lines.append(f"Table I: {m['model']} on {len(res['sessions'])} held-out runs (|CoT error| x 100; mean, variance of x 100 values)")
        lines.append(f"{'learner':<10} {'colour':<6} {'geometry':<8} {'mean':>7} {'var':>8} {'strides':>8}")
        for r in m["rows"]:
            lines.append(f"{r['learner']:<10} {r['colour']:<6} {r['geometry']:<8} {100 * r['mean']:7.2f} {1e4 * r['var']:8.1f} {r['n']:8d}")
        b = m["best"]
        lines.append("best: " + ", ".join(f"{k} {v['colour']}/{v['geometry']} {100 * v['mean']:.2f}" for k, v in sorted(b.items())))
        ivb = m["incremental_vs_batch"]
        lines.append(f"best incremental / best batch = {ivb['ratio']:.3f} ({'within' if ivb['within_20_percent'] else 'NOT within'} 20 %)")
        lines.append("")
    return "\n".join(lines)


def record_table(model_path, model_result: dict, sessions: list[str]) -> None:
    """Store a model's held-out Table I in its card (``metrics`` and ``extra['table']``), weights untouched."""
    from terrainstudio.learn.checkpoint import read_card, write_card

    card = read_card(model_path)
    card.extra["table"] = model_result["rows"]
    card.extra["held_out_sessions"] = [Path(s).name for s in sessions]
    card.metrics = {"best": model_result["best"], "incremental_vs_batch": model_result["incremental_vs_batch"]}
    write_card(model_path, card)
    readme = Path(model_path) / "README.md"
    readme.write_text(readme.read_text() + table_markdown(card.extra["table"], card.extra["held_out_sessions"], card.metrics))


def table_markdown(rows: list[dict], sessions: list[str], metrics: dict) -> str:
    """Table I as a markdown section (for the model's README)."""
    out = [f"\n## Table I (doc 003) on {len(sessions)} held-out runs ({', '.join(sessions)})\n",
           "Inference phase from the aerial scan; |predicted - measured CoT| per stride, mean and variance (x 100, x 10^4).\n",
           "| learner | colour | geometry | mean x 100 | var x 10^4 | strides |", "|---|---|---|---|---|---|"]
    for r in sorted(rows, key=lambda r: (r["learner"], r["mean"])):
        out.append(f"| {r['learner']} | {r['colour']} | {r['geometry']} | {100 * r['mean']:.2f} | {1e4 * r['var']:.1f} | {r['n']} |")
    ivb = metrics.get("incremental_vs_batch", {})
    if ivb:
        out.append(f"\nBest incremental / best batch: {ivb['best_incremental']:.4f} / {ivb['best_batch']:.4f} = {ivb['ratio']:.3f}"
                   f" ({'within' if ivb['within_20_percent'] else 'not within'} 20 %).")
    return "\n".join(out) + "\n"
