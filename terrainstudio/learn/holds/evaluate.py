"""``evaluate holds``: doc 004 Table I (per terrain and per session) and Table II (per method) on
held-out sessions, with the per-class scores of :mod:`.metrics`.

Each model runs on the unaugmented patches with depth of every masked image of the sessions (the
simulator's true masks, or the painted ones); a terrain is the simulated world's name (else the
session's name). Table I: one row per terrain (and per session) for every model; Table II: one row
per model over all sessions.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np

from .dataset import load_hold_images
from .metrics import CLASSES, hold_scores
from .predict import load_hold_model, predict_patches

__all__ = ["evaluate_holds", "format_text", "model_dirs", "json_safe"]


def model_dirs(paths) -> list[Path]:
    """Checkpoint folders: each path is one (has card.json) or a folder of them (only hold models)."""
    from terrainstudio.core.folders import expand_folders

    from ..support.evaluate import _card_task

    return expand_folders(paths, "card.json", "hold checkpoint", keep=lambda q: _card_task(q) == "holds")


def evaluate_holds(models, sessions, threshold: float = 0.5, source: str = "truth", hold_store=None,
                   progress=None) -> dict:
    """Scores of every model on ``sessions``: ``{"models": [...], "table_ii": {model: scores},
    "table_i": {model: {terrain: scores}}, "sessions": {model: {session: scores}}, "data": {...}}``."""
    dirs = model_dirs(models)
    if not dirs:
        raise ValueError("models: expected at least one hold checkpoint, found none")
    loaded = [(d, *load_hold_model(d)) for d in dirs]
    data = load_hold_images([str(s) for s in sessions], source=source, hold_store=hold_store)
    terr = np.array([i["terrain"] for i in data.info])[data.image] if len(data) else np.zeros(0, str)
    sess = np.array([i["session"] for i in data.info])[data.image] if len(data) else np.zeros(0, str)
    res = {"models": [], "threshold": threshold, "table_ii": {}, "table_i": {}, "sessions": {},
           "data": {"patches": len(data), "images": len(data.info), "positive_rate": dict(zip(CLASSES, data.positive_rate())),
                    "terrains": {t: int((terr == t).sum()) for t in sorted(set(terr.tolist()))}}}
    for d, model, card in loaded:
        name = d.name
        if progress:
            progress(f"{name}: {len(data)} patches")
        prob, coords = predict_patches(model, card, data.images, data.side)

        def sc(sel):
            return hold_scores(prob[sel], coords[sel], data.labels[sel], data.targets[sel], data.sizes[sel], threshold)

        res["models"].append({"name": name, "path": str(d), "method": card.method, "version": card.weights_sha256[:12]})
        res["table_ii"][name] = sc(np.ones(len(data), bool))
        res["table_i"][name] = {t: sc(terr == t) for t in sorted(set(terr.tolist()))}
        res["sessions"][name] = {s: sc(sess == s) for s in sorted(set(sess.tolist()))}
    return res


def json_safe(x):
    """The result with every non-finite float replaced by None (strict JSON: a class without labelled
    positives has no regression error)."""
    if isinstance(x, dict):
        return {k: json_safe(v) for k, v in x.items()}
    if isinstance(x, (list, tuple)):
        return [json_safe(v) for v in x]
    if isinstance(x, float) and not np.isfinite(x):
        return None
    return x


def _pct(v):
    return f"{100 * v:6.2f}%"


def _row(label, s):
    f, h = s["foot"], s["hand"]
    reg = lambda v: "      —" if v is None or not np.isfinite(v) else f"{v:7.2f}"  # noqa: E731
    return (f"{label:<28}{_pct(f['error'])} {_pct(h['error'])} {reg(f['reg_px'])} {reg(h['reg_px'])}   "
            f"{f['precision']:.3f} {f['recall']:.3f} {f['f1']:.3f} {f['balanced_error']:.3f}   "
            f"{h['precision']:.3f} {h['recall']:.3f} {h['f1']:.3f} {h['balanced_error']:.3f}")


def format_text(res: dict) -> str:
    head = (f"{'':<28}{'Foot(c)':>7} {'Hand(c)':>7} {'Foot(r)':>7} {'Hand(r)':>7}   "
            f"{'foot P':>5} {'R':>5} {'F1':>5} {'BER':>5}   {'hand P':>5} {'R':>5} {'F1':>5} {'BER':>5}")
    d = res["data"]
    lines = [f"{d['patches']} patches with depth of {d['images']} images; positives foot "
             f"{100 * d['positive_rate']['foot']:.1f}%, hand {100 * d['positive_rate']['hand']:.1f}%; threshold "
             f"{res['threshold']}; c = classification error, r = regression error in patch px (60 x 60), "
             "P / R / F1 / BER = precision, recall, F1, balanced error", "",
             "Table I: per terrain (and session)", head]
    for m in res["models"]:
        n = m["name"]
        for t, s in res["table_i"][n].items():
            lines.append(_row(f"{n} | {t}", s))
        if len(res["sessions"][n]) > len(res["table_i"][n]):
            for t, s in res["sessions"][n].items():
                lines.append(_row(f"{n} | {t}", s))
    lines += ["", "Table II: per model", head]
    for m in res["models"]:
        lines.append(_row(f"{m['name']} ({m['method']})", res["table_ii"][m["name"]]))
    return "\n".join(lines) + "\n"
