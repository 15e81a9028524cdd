"""Hold-prediction metrics: doc 004 Tables I / II plus the per-class scores of issue 15 item 8.

Per class (foot, hand), with a patch predicted positive when ``p >= threshold``:

* ``error`` (Table "c"): ``(FP + FN) / N``;
* ``precision = TP / (TP + FP)``, ``recall = TP / (TP + FN)``, ``f1 = 2 P R / (P + R)`` (0 when
  undefined), ``balanced_error = (FN / (TP + FN) + FP / (FP + TN)) / 2`` (0.5 for a constant answer);
* ``reg_px`` (Table "r"): mean Euclidean distance between the predicted and the labelled hold position
  over the patches labelled positive, in pixels of the 60 x 60 patch (doc 004's range [0, 85 px]);
  ``reg_image_px`` the same in image pixels (times the patch side / 60).
"""

from __future__ import annotations

import numpy as np

__all__ = ["class_scores", "hold_scores", "CLASSES"]

CLASSES = ("foot", "hand")


def class_scores(prob: np.ndarray, label: np.ndarray, threshold: float = 0.5) -> dict:
    """prob, label: (N,) -> counts and scores of one class."""
    pred = np.asarray(prob) >= threshold
    lab = np.asarray(label).astype(bool)
    tp = int(np.sum(pred & lab))
    fp = int(np.sum(pred & ~lab))
    fn = int(np.sum(~pred & lab))
    tn = int(np.sum(~pred & ~lab))
    n = tp + fp + fn + tn
    prec = tp / (tp + fp) if tp + fp else 0.0
    rec = tp / (tp + fn) if tp + fn else 0.0
    f1 = 2 * prec * rec / (prec + rec) if prec + rec else 0.0
    fnr = fn / (tp + fn) if tp + fn else 0.0
    fpr = fp / (fp + tn) if fp + tn else 0.0
    return {"n": n, "positives": tp + fn, "tp": tp, "fp": fp, "fn": fn, "tn": tn,
            "error": (fp + fn) / n if n else float("nan"), "precision": prec, "recall": rec, "f1": f1,
            "balanced_error": 0.5 * (fnr + fpr)}


def hold_scores(prob: np.ndarray, coords: np.ndarray, labels: np.ndarray, targets: np.ndarray,
                sizes: np.ndarray, threshold: float = 0.5, patch: int = 60) -> dict:
    """prob: (N, 2) p_f, p_h; coords, targets: (N, 4) (x_f, y_f, x_h, y_h) in [0, 1]; labels: (N, 2);
    sizes: (N,) patch sides (px). Returns ``{"foot": {...}, "hand": {...}}``."""
    out = {}
    for k, name in enumerate(CLASSES):
        s = class_scores(prob[:, k], labels[:, k], threshold)
        pos = np.asarray(labels[:, k]).astype(bool)
        d = coords[pos, 2 * k:2 * k + 2] - targets[pos, 2 * k:2 * k + 2]
        dist = np.sqrt((d * d).sum(1))
        s["reg_px"] = float(dist.mean() * patch) if pos.any() else float("nan")
        s["reg_image_px"] = float((dist * sizes[pos]).mean()) if pos.any() else float("nan")
        out[name] = s
    return out
