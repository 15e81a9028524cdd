"""Evaluation of doc 001 image models on simulated runs: classes against the true class images,
the score against the ground reaction score of the run's own footholds.

``evaluate_terrain(models, sessions)`` returns per model the mean per-class accuracy (doc 001
Table I: the mean of the per-class accuracies), the per-class accuracies, the confusion matrix
``confusion[true, predicted]`` (pixel counts over every image, true classes of the simulator mapped
to the model's classes by name through :data:`~.dataset.TRUTH_TO_CLASS`; pixels of other materials
are not counted) and the score's error (RMSE, MAE and the eq. 2 NLL on the pixels of the run's
propagated footholds with a score: the weak score labels of the evaluation run, which the model
never saw).
"""

from __future__ import annotations

import time
from pathlib import Path

import numpy as np
import torch

from .dataset import TRUTH_TO_CLASS, load_session_images, prepare_weak_labels
from .train import gaussian_nll, mean_class_accuracy

__all__ = ["evaluate_terrain", "predict_images", "load_terrain_model", "EVAL_LABEL_DIR"]

EVAL_LABEL_DIR = Path("derived") / "terrain" / "eval_labels"


def load_terrain_model(path):
    """``(model, card)`` of a terrain checkpoint (eval mode, CPU)."""
    from terrainstudio.learn.checkpoint import load_checkpoint

    from . import networks  # noqa: F401  (registers the architecture)

    model, card = load_checkpoint(path, task="terrain")
    return model.to(memory_format=torch.channels_last), card  # ~10 % faster convolutions on the CPU


@torch.inference_mode()
def predict_images(model, rgb: np.ndarray, batch: int = 8) -> dict:
    """Run a terrain model on images.

    Args:
        rgb: ``(M, h, w, 3)`` uint8.

    Returns:
        ``{"cls": (M, h, w) int64 model class, "prob": (M, h, w) float32 probability of it,
        "score": (M, h, w) float32, "sigma": (M, h, w) float32}``.
    """
    outs = {"cls": [], "prob": [], "score": [], "sigma": []}
    for i in range(0, len(rgb), batch):
        # (B, h, w, 3) uint8 -> (B, 3, h, w) float, channels-last in memory (the layout of the model)
        x = torch.from_numpy(np.ascontiguousarray(rgb[i:i + batch])).permute(0, 3, 1, 2).float().div(255)
        x = x.contiguous(memory_format=torch.channels_last)
        o = model(x)
        p = torch.softmax(o["logits"], 1)
        conf, cls = p.max(1)
        outs["cls"].append(cls.numpy())
        outs["prob"].append(conf.numpy().astype(np.float32))
        outs["score"].append(o["score"].numpy().astype(np.float32))
        outs["sigma"].append(torch.exp(o["log_sigma"]).numpy().astype(np.float32))
    h, w = rgb.shape[1:3]
    return {k: (np.concatenate(v) if v else np.zeros((0, h, w))) for k, v in outs.items()}


def evaluate_terrain(models, sessions, progress=None) -> list[dict]:
    """Evaluate terrain checkpoints on simulated sessions (see the module docstring)."""
    loaded = [(str(m),) + tuple(load_terrain_model(m)) for m in models]
    results = {name: {"conf": None, "se": 0.0, "ae": 0.0, "nll": 0.0, "n": 0, "images": 0, "seconds": 0.0}
               for name, _, _ in loaded}
    names_by_model = {}
    for si, sess in enumerate(sessions):
        from terrainstudio.sessions import SessionReader

        reader = SessionReader(sess)
        if not reader.has_truth:
            raise ValueError(f"session {reader.name!r}: evaluation needs the simulator's true class images")
        if not (Path(sess) / EVAL_LABEL_DIR / "footholds.npz").exists():
            prepare_weak_labels(sess, label_dir=EVAL_LABEL_DIR)
        for name, model, card in loaded:
            ids = card.extra["class_ids"]
            cnames = card.extra["class_names"]
            size = tuple(card.extra["image_size"])
            names_by_model[name] = cnames
            d = load_session_images(sess, size=size, class_ids=ids, truth=True, label_dir=EVAL_LABEL_DIR)
            lut = np.full(256, -1, np.int64)
            for t_id, t_name in enumerate(d["truth_names"]):
                c = TRUTH_TO_CLASS.get(t_name)
                if c in cnames:
                    lut[t_id] = cnames.index(c)
            t0 = time.perf_counter()
            pred = predict_images(model, d["rgb"])
            r = results[name]
            r["seconds"] += time.perf_counter() - t0
            n = len(cnames)
            truth = lut[d["truth"]]
            ok = truth >= 0
            conf = np.bincount(truth[ok] * n + pred["cls"][ok], minlength=n * n).reshape(n, n)
            r["conf"] = conf if r["conf"] is None else r["conf"] + conf
            s = d["score"]
            good = np.isfinite(s)
            if good.any():
                e = pred["score"][good] - s[good]
                r["se"] += float((e * e).sum())
                r["ae"] += float(np.abs(e).sum())
                r["nll"] += float(gaussian_nll(torch.from_numpy(pred["score"][good]),
                                               torch.from_numpy(np.log(pred["sigma"][good])),
                                               torch.from_numpy(s[good].astype(np.float32)))) * int(good.sum())
                r["n"] += int(good.sum())
            r["images"] += len(d["rgb"])
        if progress:
            progress("evaluating", si + 1, len(sessions))
    out = []
    for name, _, card in loaded:
        r = results[name]
        mean, per = mean_class_accuracy(r["conf"])
        cn = names_by_model[name]
        out.append({
            "model": name, "name": card.name, "method": card.method, "classes": cn,
            "mean_class_accuracy": mean,
            "per_class_accuracy": {c: (float(a) if np.isfinite(a) else None) for c, a in zip(cn, per)},
            "confusion": r["conf"].tolist(), "pixels": int(r["conf"].sum()),
            "score": {"rmse": float(np.sqrt(r["se"] / r["n"])) if r["n"] else None,
                      "mae": r["ae"] / r["n"] if r["n"] else None,
                      "nll": r["nll"] / r["n"] if r["n"] else None, "pixels": r["n"]},
            "images": r["images"], "images_per_s": r["images"] / max(r["seconds"], 1e-9),
            "sessions": [str(s) for s in sessions],
        })
    return out
