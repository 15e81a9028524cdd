"""Training data of the doc 001 image model: camera images with weak labels (propagated footholds).

For each session the labels come from the weak-label path a user takes: terrain transitions
(the label store's, or :func:`~terrainstudio.labels.propagate.transitions_at_truth` for simulated
training runs) propagated to footholds in every image (``derived/labels/masks``, doc 001 sec.
II-A / II-B1), and the ground reaction score of each stance (``derived/terrain/ground_reaction.npz``,
sec. II-B2) drawn into the pixels of its foothold through the propagation's foothold index masks.
Unlabelled pixels are 0 in the class mask and NaN in the score mask. The simulator's true class
images are never read here (only by :mod:`.evaluate`).

:func:`prepare_weak_labels` runs both steps on a session; :class:`TerrainImageData` holds a set of
sessions' images and masks in memory (small images: 160 x 120 at 1-2 Hz), and
:func:`augment_pair` makes the Mean Teacher's two views (doc 001 sec. III-B: the same flip,
rotation and crop for both, colour jitter drawn per view).
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

import numpy as np
import torch

__all__ = [
    "TRUTH_TO_CLASS",
    "prepare_weak_labels",
    "TerrainImageData",
    "load_session_images",
    "augment_pair",
    "foothold_scores",
]

#: Simulator material names -> doc 001 class names (the default vocabulary: gravel is "path").
TRUTH_TO_CLASS = {"asphalt": "asphalt", "gravel": "path", "grass": "grass", "dirt": "dirt", "sand": "sand"}

LABEL_DIR = Path("derived") / "labels"


def prepare_weak_labels(session, transitions=None, class_names: dict | None = None, radius: float = 0.1,
                        progress=False, label_dir: str | Path = LABEL_DIR) -> dict:
    """Propagate a session's transitions (with foothold index masks) and compute its ground
    reaction score; returns the propagation's report.

    Args:
        session: path of the session.
        transitions: the transitions; None = the simulator's true change times mapped to the
            default vocabulary through :data:`TRUTH_TO_CLASS` (what a user marking the classes at
            the borders would produce).
        class_names: id -> name of the transitions' classes (default: the default vocabulary).
        label_dir: where the masks go, relative to the session (evaluation uses its own folder so
            that a user's propagated labels stay as they are).
    """
    from terrainstudio.labels.propagate import DEFAULT_CLASS_NAMES, PropagationConfig, propagate, transitions_at_truth
    from terrainstudio.labels.store import Transition
    from terrainstudio.sessions import SessionReader

    from .ground_reaction import ground_reaction_score

    reader = SessionReader(session)
    names = dict(class_names or DEFAULT_CLASS_NAMES)
    if transitions is None:
        by_name = {v: k for k, v in names.items()}
        truth_names = reader.truth_class_names
        transitions = []
        for t in transitions_at_truth(reader):
            cls = TRUTH_TO_CLASS.get(truth_names[t.class_id])
            if cls is None:
                raise ValueError(f"session {reader.name}: truth class {truth_names[t.class_id]!r} has no doc 001 class")
            transitions.append(Transition(t.frame, t.t_ns, by_name[cls]))
    cfg = PropagationConfig(radius=radius, write_index_masks=True)
    res = propagate(reader, transitions, cfg, out_dir=Path(session) / label_dir, progress=progress, class_names=names)
    if reader.foot_force is not None:
        ground_reaction_score(reader)
    return {"report": res.report, "warnings": res.warnings, "n_footholds": len(res.footholds)}


def foothold_scores(session, label_dir: str | Path = LABEL_DIR) -> np.ndarray | None:
    """``(P,)`` ground reaction score of each foothold of ``derived/labels/footholds.npz`` (NaN
    where no scored stance of the same foot has its middle within 0.25 s), or None."""
    from .ground_reaction import load_ground_reaction

    p = Path(session) / label_dir / "footholds.npz"
    grs = load_ground_reaction(session)
    if not p.exists() or grs is None:
        return None
    fh = np.load(p)
    frame, src = np.asarray(fh["frame"], np.int64), np.asarray(fh["source"], np.int64)
    out = np.full(frame.shape, np.nan)
    rate = _rate(session)
    tol = int(round(0.25 * rate))
    for j in np.unique(src).tolist():
        sel = np.flatnonzero(src == j)
        st = np.flatnonzero((grs.foot == j) & np.isfinite(grs.score))
        if st.size == 0:
            continue
        mids = grs.mid[st]
        order = np.argsort(mids)
        mids, st = mids[order], st[order]
        k = np.clip(np.searchsorted(mids, frame[sel]), 1, max(mids.size - 1, 1))
        k0 = np.clip(k - 1, 0, mids.size - 1)
        k1 = np.clip(k, 0, mids.size - 1)
        near = np.where(np.abs(mids[k0] - frame[sel]) <= np.abs(mids[k1] - frame[sel]), k0, k1)
        ok = np.abs(mids[near] - frame[sel]) <= tol
        out[sel[ok]] = grs.score[st[near[ok]]]
    return out


def _rate(session) -> float:
    t = np.load(Path(session) / "frames" / "t_ns.npy", mmap_mode="r")
    return float((len(t) - 1) / max((t[-1] - t[0]) * 1e-9, 1e-9)) if len(t) > 1 else 1.0


def load_session_images(session, camera: str | None = None, size: tuple[int, int] | None = None,
                        class_ids: list[int] | None = None, labels: bool = True, truth: bool = False,
                        label_dir: str | Path = LABEL_DIR) -> dict:
    """Images (and masks) of one camera of a session, in memory.

    Args:
        size: ``(width, height)`` to resize to (None: as recorded).
        class_ids: label ids of the model's classes in order (model class k = ``class_ids[k]``);
            other ids become unlabelled.
        labels: read the weak labels (``derived/labels``): ``cls`` (M, h, w) int64 (-1 =
            unlabelled) and ``score`` (M, h, w) float32 (NaN = none).
        truth: read the simulator's true class images: ``truth`` (M, h, w) uint8 truth ids.

    Returns:
        ``{"rgb": (M, h, w, 3) uint8, "frames": (M,), "camera", ...}``.
    """
    import cv2

    from terrainstudio.sessions import SessionReader

    r = SessionReader(session)
    if not r.cameras:
        raise ValueError(f"session {r.name!r} has no camera images")
    cam = camera or r.cameras[0]
    frames = np.asarray(r.camera_frames(cam), np.int64)
    M = frames.size
    out: dict = {"camera": cam, "frames": frames, "name": r.name, "path": str(session)}

    def rs(a, interp):
        if size is None or (a.shape[1], a.shape[0]) == tuple(size):
            return a
        return cv2.resize(a, tuple(size), interpolation=interp)

    out["rgb"] = np.stack([rs(r.image(cam, m), cv2.INTER_AREA) for m in range(M)]) if M else np.zeros((0, 1, 1, 3), np.uint8)
    if labels:
        root = Path(session) / label_dir
        lut = np.full(65536, -1, np.int64)
        for k, cid in enumerate(class_ids or []):
            lut[cid] = k
        scores = foothold_scores(session, label_dir)
        cls, sc = [], []
        for m in range(M):
            p = root / "masks" / cam / f"{m:06d}.png"
            if not p.exists():
                raise ValueError(f"session {r.name!r}: no propagated label mask {p} (propagate the labels first)")
            cls.append(lut[rs(cv2.imread(str(p), cv2.IMREAD_UNCHANGED), cv2.INTER_NEAREST)])
            q = root / "footholds" / cam / f"{m:06d}.png"
            s = np.full(cls[-1].shape, np.nan, np.float32)
            if scores is not None and q.exists():
                idx = rs(cv2.imread(str(q), cv2.IMREAD_UNCHANGED), cv2.INTER_NEAREST).astype(np.int64)
                val = np.concatenate([[np.nan], scores]).astype(np.float32)
                s = val[np.clip(idx, 0, scores.size)]
            sc.append(s)
        out["cls"] = np.stack(cls) if cls else np.zeros((0,) + out["rgb"].shape[1:3], np.int64)
        out["score"] = np.stack(sc) if sc else np.zeros((0,) + out["rgb"].shape[1:3], np.float32)
    if truth:
        tt = [r.truth_image_class(cam, m) for m in range(M)]
        if any(t is None for t in tt):
            raise ValueError(f"session {r.name!r} has no true class images (not a simulated run)")
        out["truth"] = np.stack([rs(np.asarray(t), cv2.INTER_NEAREST) for t in tt])
        out["truth_names"] = r.truth_class_names
    return out


@dataclass
class TerrainImageData(torch.utils.data.Dataset):
    """Images with weak labels of several sessions (``__getitem__``: ``(rgb (3, h, w) float in
    [0, 1], cls (h, w) int64 with -1 = unlabelled, score (h, w) float32 with NaN = none)``)."""

    rgb: np.ndarray
    cls: np.ndarray
    score: np.ndarray
    sources: list

    @classmethod
    def from_sessions(cls, sessions, class_ids, size=(160, 120), every: int = 1, images=None) -> "TerrainImageData":
        rgb, c, s, src = [], [], [], []
        for i, p in enumerate(sessions):
            d = load_session_images(p, size=size, class_ids=class_ids)
            sel = np.arange(0, len(d["frames"]), every) if images is None else np.asarray(images[i])
            rgb.append(d["rgb"][sel])
            c.append(d["cls"][sel])
            s.append(d["score"][sel])
            src.append({"name": d["name"], "path": str(p), "images": int(len(sel))})
        return cls(np.concatenate(rgb), np.concatenate(c), np.concatenate(s), src)

    def __len__(self) -> int:
        return int(self.rgb.shape[0])

    def __getitem__(self, i):
        return (torch.from_numpy(self.rgb[i]).permute(2, 0, 1).float() / 255.0, torch.from_numpy(self.cls[i]),
                torch.from_numpy(self.score[i]))

    def class_pixels(self, n_classes: int) -> np.ndarray:
        c = self.cls[self.cls >= 0]
        return np.bincount(c, minlength=n_classes)[:n_classes]


def _affine(B: int, gen: torch.Generator, flip_p=0.5, rot_deg=5.0, scale=(0.6, 1.0)) -> torch.Tensor:
    """Per-sample affine grids' theta ``(B, 2, 3)``: flip, rotation, crop (doc 001 sec. III-B)."""
    u = torch.rand(B, 4, generator=gen)
    flip = torch.where(u[:, 0] < flip_p, -1.0, 1.0)
    a = torch.deg2rad((u[:, 1] * 2 - 1) * rot_deg)
    s = scale[0] + (scale[1] - scale[0]) * u[:, 2]
    # crop centre anywhere the crop fits
    cx = (u[:, 3] * 2 - 1) * (1 - s)
    cy = (torch.rand(B, generator=gen) * 2 - 1) * (1 - s)
    th = torch.zeros(B, 2, 3)
    th[:, 0, 0] = s * torch.cos(a) * flip
    th[:, 0, 1] = -s * torch.sin(a)
    th[:, 1, 0] = s * torch.sin(a) * flip
    th[:, 1, 1] = s * torch.cos(a)
    th[:, 0, 2] = cx
    th[:, 1, 2] = cy
    return th


def _jitter(x: torch.Tensor, gen: torch.Generator, b=0.2, c=0.2, s=0.2, h=0.03) -> torch.Tensor:
    """Colour jitter per sample: brightness, contrast, saturation, hue (a rotation about grey)."""
    B = x.shape[0]
    u = torch.rand(B, 4, generator=gen) * 2 - 1
    x = x * (1 + b * u[:, 0]).view(B, 1, 1, 1)
    m = x.mean(dim=(1, 2, 3), keepdim=True)
    x = (x - m) * (1 + c * u[:, 1]).view(B, 1, 1, 1) + m
    g = x.mean(dim=1, keepdim=True)
    x = (x - g) * (1 + s * u[:, 2]).view(B, 1, 1, 1) + g
    ang = (h * np.pi * 2) * u[:, 3]
    cos, sin = torch.cos(ang).view(B, 1, 1), torch.sin(ang).view(B, 1, 1)
    k = float(1 / np.sqrt(3))
    # Rodrigues rotation of the colour about the grey axis (1, 1, 1) / sqrt(3)
    Kx = torch.tensor([[0.0, -k, k], [k, 0.0, -k], [-k, k, 0.0]])
    R = torch.eye(3) * cos + Kx * sin + (1 - cos) * torch.full((3, 3), k * k)
    x = torch.einsum("bij,bjhw->bihw", R, x)
    return x.clamp(0, 1)


def _lighting(x: torch.Tensor, gen: torch.Generator) -> torch.Tensor:
    """Illumination randomisation per sample (optional, ``TerrainOptions.lighting_aug``): a light
    gain in [0.6, 1.15], per-channel gains in [0.85, 1.15] (tint) and, half of the time, a shadow:
    the image on one side of a random line darkened to 40-80 % with a soft edge."""
    B, _, H, W = x.shape
    u = torch.rand(B, 8, generator=gen)
    gain = (0.6 + 0.55 * u[:, 0]).view(B, 1, 1, 1)
    tint = (0.85 + 0.3 * u[:, 1:4]).view(B, 3, 1, 1)
    yy, xx = torch.meshgrid(torch.linspace(-1, 1, H), torch.linspace(-1, 1, W), indexing="ij")
    ang = (u[:, 4] * 2 * np.pi).view(B, 1, 1)
    off = (u[:, 5] * 1.6 - 0.8).view(B, 1, 1)
    side = torch.sigmoid(((torch.cos(ang) * xx + torch.sin(ang) * yy) - off) / 0.05)  # 1 on the shadow side
    depth = (0.2 + 0.4 * u[:, 6]).view(B, 1, 1) * (u[:, 7] < 0.5).float().view(B, 1, 1)
    shade = (1 - depth * side)[:, None]
    return (x * gain * tint * shade).clamp(0, 1)


def augment_pair(rgb: torch.Tensor, cls: torch.Tensor, score: torch.Tensor, gen: torch.Generator,
                 out_size: tuple[int, int] | None = None, jitter: bool = True, lighting: bool = False):
    """The Mean Teacher's two views of a batch: one geometric transform for both (flip, rotation in
    [-5, 5] deg, crop to a scale in [0.6, 1]), colour jitter drawn per view.

    Args:
        rgb: ``(B, 3, H, W)``; cls: ``(B, H, W)`` int64 (-1 unlabelled); score: ``(B, H, W)`` (NaN none).
        out_size: ``(h, w)`` of the views (default: the input's).

    Returns:
        ``(student_rgb, teacher_rgb, cls, score)`` on the transformed grid.
    """
    import torch.nn.functional as F

    B, _, H, W = rgb.shape
    h, w = out_size or (H, W)
    theta = _affine(B, gen)
    grid = F.affine_grid(theta, (B, 3, h, w), align_corners=False)
    img = F.grid_sample(rgb, grid, mode="bilinear", padding_mode="reflection", align_corners=False)
    lab = torch.stack([cls.float(), torch.nan_to_num(score, nan=1e6)], 1)
    lab = F.grid_sample(lab, grid, mode="nearest", padding_mode="zeros", align_corners=False)
    # samples that fell outside the image (zeros padding of both channels) become unlabelled
    c = lab[:, 0].round().long()
    inside = F.grid_sample(torch.ones(B, 1, H, W), grid, mode="nearest", padding_mode="zeros", align_corners=False)[:, 0] > 0.5
    c = torch.where(inside, c, torch.full_like(c, -1))
    s = torch.where(inside & (lab[:, 1] < 1e5), lab[:, 1], torch.full_like(lab[:, 1], float("nan")))
    if not jitter:
        return img, img.clone(), c, s
    if lighting:
        return _jitter(_lighting(img, gen), gen), _jitter(_lighting(img, gen), gen), c, s
    return _jitter(img, gen), _jitter(img, gen), c, s


