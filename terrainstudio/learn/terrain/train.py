"""Training of the doc 001 image model: the :class:`TerrainTask` of the learn trainer.

Losses (sec. II-C): cross-entropy on the pixels of propagated footholds only (unlabelled pixels
ignored; classes weighted by the inverse square root of their pixel counts, doc 001's remedy for
rare classes), the Gaussian negative log-likelihood of eq. 2 on the pixels with a ground reaction
score (``(m - m_gt)^2 / (2 sigma^2) + log sigma``, averaged), and Mean Teacher (sec. II-C, [23]):
a teacher network, the exponential moving average of the student's weights, sees the same image
under the same geometric augmentation but another colour jitter; the L2 distance between their
class probabilities and score means over *all* pixels trains the unlabelled regions.

``train_terrain(sessions, TerrainOptions(), TrainConfig(out_dir=...))`` writes one checkpoint.
"""

from __future__ import annotations

import copy
import dataclasses
from dataclasses import dataclass, field

import numpy as np
import torch
import torch.nn.functional as F

from . import networks
from .dataset import TerrainImageData, augment_pair

__all__ = ["TerrainOptions", "TerrainTask", "train_terrain", "terrain_losses", "gaussian_nll", "mean_class_accuracy"]


@dataclass
class TerrainOptions:
    """Task options (JSON in the model card's ``config``)."""

    class_ids: list[int] = field(default_factory=lambda: [1, 2, 3, 4, 5])
    class_names: list[str] = field(default_factory=lambda: ["asphalt", "path", "grass", "dirt", "sand"])
    image_size: tuple[int, int] = (160, 120)  # (width, height) the images are resized to
    train_size: tuple[int, int] = (96, 128)  # (h, w) of the augmented training views
    widths: list[int] = field(default_factory=lambda: [16, 32, 64])
    n_mid: int = 1
    dilations: list[int] = field(default_factory=lambda: [2, 4, 8, 16])
    mean_teacher: bool = True
    ema: float = 0.99
    consistency: float = 2.0  # weight of the Mean Teacher L2 term (ramped up over ramp_steps)
    ramp_steps: int = 100
    score_weight: float = 0.5
    every: int = 1  # use every n-th image (doc 001: every tenth of a 10 Hz stream)
    lighting_aug: bool = False  # also randomise the illumination (gain, tint, a shadow) per view
    val_sessions: list[str] | None = None
    label_version: dict | None = None  # {session: label-store version} the masks were made from

    def to_dict(self) -> dict:
        return dataclasses.asdict(self)


def gaussian_nll(mean: torch.Tensor, log_sigma: torch.Tensor, target: torch.Tensor) -> torch.Tensor:
    """Doc 001 eq. 2, averaged over the pixels with a finite target:
    ``mean((m - m_gt)^2 / (2 sigma^2) + log sigma)`` (0 when there is none)."""
    ok = torch.isfinite(target)
    if not bool(ok.any()):
        return mean.sum() * 0.0
    m, ls, t = mean[ok], log_sigma[ok], target[ok]
    return ((m - t) ** 2 / (2 * torch.exp(2 * ls)) + ls).mean()


def mean_class_accuracy(conf: np.ndarray) -> tuple[float, np.ndarray]:
    """Mean per-class accuracy of a confusion matrix ``conf[true, pred]`` (classes without pixels
    are left out of the mean); returns ``(mean, per-class (NaN where no pixel))``."""
    conf = np.asarray(conf, float)
    n = conf.sum(1)
    acc = np.where(n > 0, np.diag(conf) / np.maximum(n, 1), np.nan)
    return (float(np.nanmean(acc)) if np.isfinite(acc).any() else float("nan")), acc


def terrain_losses(out: dict, cls: torch.Tensor, score: torch.Tensor, weights: torch.Tensor | None,
                   teacher_out: dict | None = None, consistency: float = 0.0, score_weight: float = 0.5):
    """``(loss, metrics)``: class CE (ignore -1) + score NLL (eq. 2) + Mean Teacher consistency."""
    logits = out["logits"]
    if bool((cls >= 0).any()):
        ce = F.cross_entropy(logits, cls, weight=weights, ignore_index=-1)
    else:
        ce = logits.sum() * 0.0
    nll = gaussian_nll(out["score"], out["log_sigma"], score)
    loss = ce + score_weight * nll
    m = {"ce": float(ce.detach()), "nll": float(nll.detach())}
    if teacher_out is not None and consistency > 0:
        p_s = torch.softmax(logits, 1)
        p_t = torch.softmax(teacher_out["logits"], 1).detach()
        cons = ((p_s - p_t) ** 2).sum(1).mean() + ((out["score"] - teacher_out["score"].detach()) ** 2).mean()
        loss = loss + consistency * cons
        m["consistency"] = float(cons.detach())
    m["loss"] = float(loss.detach())
    return loss, m


class TerrainTask:
    """Doc 001's terrain segmentation + ground reaction score :class:`~terrainstudio.learn.trainer.TrainTask`."""

    name = "terrain"

    def __init__(self, sessions, options: TerrainOptions, seed: int = 0):
        o = options
        self.opts = o
        self.seed = int(seed)
        self.sessions = [str(p) for p in sessions]
        val = [str(p) for p in (o.val_sessions or [])]
        train = [p for p in self.sessions if p not in val]
        if not train:
            raise ValueError("no training sessions (every session is a validation session)")
        self._train = TerrainImageData.from_sessions(train, o.class_ids, tuple(o.image_size), o.every)
        self._val = TerrainImageData.from_sessions(val, o.class_ids, tuple(o.image_size)) if val else None
        n = len(o.class_ids)
        pix = self._train.class_pixels(n).astype(float)
        if not pix.any():
            raise ValueError("the training images have no labelled pixel (propagate the transitions first)")
        w = np.where(pix > 0, 1.0 / np.sqrt(np.maximum(pix, 1.0)), 0.0)
        self.class_weights = torch.tensor(w / w[pix > 0].mean(), dtype=torch.float32)
        self.class_pixels = pix.astype(int).tolist()
        self._gen = torch.Generator().manual_seed(self.seed)
        self._teacher = None
        self._step = 0

    def architecture(self) -> dict:
        o = self.opts
        return {"name": networks.ARCH, "kwargs": {"n_classes": len(o.class_ids), "widths": list(o.widths),
                                                   "n_mid": o.n_mid, "dilations": list(o.dilations)}}

    def build_model(self):
        from terrainstudio.learn.checkpoint import build_model

        torch.manual_seed(self.seed)
        return build_model(self.architecture())

    def train_dataset(self):
        return self._train

    def val_dataset(self):
        return self._val

    def collate(self, samples):
        rgb, cls, score = zip(*samples)
        return torch.stack(rgb), torch.stack(cls), torch.stack(score)

    def set_epoch(self, epoch: int) -> None:
        return None

    def _update_teacher(self, model) -> torch.nn.Module:
        net = getattr(model, "module", model)
        if self._teacher is None:
            self._teacher = copy.deepcopy(net)
            for p in self._teacher.parameters():
                p.requires_grad_(False)
        else:
            a = self.opts.ema
            with torch.no_grad():
                for pt, ps in zip(self._teacher.parameters(), net.parameters()):
                    pt.mul_(a).add_(ps.detach(), alpha=1 - a)
                for bt, bs in zip(self._teacher.buffers(), net.buffers()):
                    bt.copy_(bs)
        return self._teacher

    def training_step(self, model, batch, device):
        o = self.opts
        rgb, cls, score = batch
        s_img, t_img, c, s = augment_pair(rgb, cls, score, self._gen, tuple(o.train_size), lighting=o.lighting_aug)
        s_img, c, s = s_img.to(device), c.to(device), s.to(device)
        out = model(s_img)
        t_out = None
        ramp = 0.0
        if o.mean_teacher:
            teacher = self._update_teacher(model)
            teacher.train()
            with torch.no_grad():
                t_out = teacher(t_img.to(device))
            ramp = o.consistency * min(1.0, self._step / max(o.ramp_steps, 1))
        self._step += 1
        return terrain_losses(out, c, s, self.class_weights.to(device), t_out, ramp, o.score_weight)

    @torch.no_grad()
    def validate(self, model, dataset, device) -> dict:
        net = getattr(model, "module", model)
        was = net.training
        net.eval()
        n = len(self.opts.class_ids)
        conf = np.zeros((n, n), np.int64)
        nll, cnt, se = 0.0, 0, 0.0
        for i in range(0, len(dataset), 16):
            rgb = torch.from_numpy(dataset.rgb[i:i + 16]).permute(0, 3, 1, 2).float().div(255).to(device)
            out = net(rgb)
            pred = out["logits"].argmax(1).cpu().numpy()
            c = dataset.cls[i:i + 16]
            ok = c >= 0
            conf += np.bincount(c[ok] * n + pred[ok], minlength=n * n).reshape(n, n)
            s = torch.from_numpy(dataset.score[i:i + 16])
            k = int(torch.isfinite(s).sum())
            if k:
                nll += float(gaussian_nll(out["score"].cpu(), out["log_sigma"].cpu(), s)) * k
                d = (out["score"].cpu() - s)[torch.isfinite(s)]
                se += float((d * d).sum())
                cnt += k
        net.train(was)
        mean_acc, per = mean_class_accuracy(conf)
        res = {"val_mean_acc": mean_acc, "val_score_nll": nll / cnt if cnt else float("nan"),
               "val_score_rmse": float(np.sqrt(se / cnt)) if cnt else float("nan")}
        for name, a in zip(self.opts.class_names, per):
            res[f"val_acc_{name}"] = float(a) if np.isfinite(a) else float("nan")
        res["val_loss"] = 1.0 - mean_acc if np.isfinite(mean_acc) else float("nan")
        return res

    def card_info(self) -> dict:
        from terrainstudio.learn.checkpoint import session_content_hash

        data = []
        for ds, split in ((self._train, "train"), (self._val, "val")):
            for s in (ds.sources if ds is not None else []):
                data.append({"name": s["name"], "path": s["path"], "hash": session_content_hash(s["path"]),
                             "split": split, "images": s["images"]})
        return {
            "method": "erfnet_skip+mt" if self.opts.mean_teacher else "erfnet_skip",
            "robot": "",
            "input_channels": ["r", "g", "b"],
            "data": data,
            "options": self.opts.to_dict(),
            "extra": {"doc": "001", "class_ids": list(self.opts.class_ids), "class_names": list(self.opts.class_names),
                      "image_size": list(self.opts.image_size), "class_pixels": self.class_pixels,
                      "labels": "propagated foothold labels (weak); score: ground reaction score per foothold",
                      "label_version": self.opts.label_version},
        }


def train_terrain(sessions, options: TerrainOptions, config, on_progress=None, should_stop=None):
    """Train one terrain model; returns the trainer's ``TrainResult``."""
    from terrainstudio.learn.trainer import train

    task = TerrainTask(sessions, options, seed=config.seed)
    return train(task, config, on_progress=on_progress, should_stop=should_stop)
