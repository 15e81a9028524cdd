"""Training of the doc 000 support-terrain networks: the :class:`SupportTask` of the learn trainer.

``train_support(sessions, SupportOptions(method="r+kkt"), TrainConfig(out_dir=...))`` trains one
model and writes its checkpoint (model.safetensors + card). Methods (Table I / II):

* ``r``: reconstruction loss only;
* ``r+kkt``: reconstruction + KKT pose-consistency loss (usually started from an ``r`` model with
  ``init``: doc 000's "pre-training procedure is the same");
* ``r+p``: reconstruction + pose-predicting loss through a frozen pose regressor ``g_omega``
  (``regressor``: a checkpoint of :mod:`.pose_regressor`);
* ``soft=True``: the soft-terrain network (visual features on by default); with ``init`` a rigid
  checkpoint initialises its rigid sub-network.

``max_pose_rate`` (deg/s) leaves the poses of frames that turn faster than that in roll or pitch
out of the training samples (:func:`.dataset.quasi_static_frames`: doc 000's model is a static
equilibrium, which a robot tipping over an edge is not); validation keeps every pose, so its
metrics compare across settings.

Validation (checkpoint selection on ``val_loss``, the method's own loss) also reports, on the
validation keyframes: ``hm_rms`` (cells with ground truth below 0.3 m), ``support_rms`` (against the
true support layer, simulated runs) and the RMS roll / pitch / z errors of the pose solved on the
predicted map (:func:`terrainstudio.physics.solve_pose`) against the poses of the samples, and
their sum ``val_pose`` (rad + rad + m; ``--select val_pose`` picks the checkpoint on it).
"""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
import torch

from ..trainer import BaseTrainTask
from . import networks
from .dataset import SupportDataset, collate_support
from .losses import METHODS, LossWeights, kkt_consistency_loss, method_loss

__all__ = ["SupportOptions", "SupportTask", "train_support", "split_keyframes"]

GT_LIMIT = 0.3


@dataclass
class SupportOptions:
    """Task options of a support-terrain model (JSON in the model card's ``config``)."""

    method: str = "r"
    soft: bool = False
    features: bool | None = None      # None: on for soft, off for rigid
    crop: int | None = 128
    val_crop: int | None = 128        # validation crops are centred on the keyframe
    max_poses: int = 32
    width: int = 12
    soft_width: int = 8
    envelopes: list[int] | None = None  # soft: lower-envelope windows (None: the network's default, 5)
    pose_source: str = "auto"
    weights: LossWeights = field(default_factory=LossWeights)
    init: str | None = None           # checkpoint to start from (r -> r+kkt, rigid -> soft)
    regressor: str | None = None      # r+p: the frozen g_omega checkpoint
    val_fraction: float = 0.15
    val_sessions: list[str] | None = None  # explicit validation sessions (else split_keyframes)
    val_poses: bool = True            # solve poses on the validation predictions
    max_pose_rate: float | None = None  # deg/s: training poses faster in roll / pitch are left out (None: all)
    kkt_threads: int | None = None

    def __post_init__(self):
        if self.method not in METHODS:
            raise ValueError(f"method: expected one of {list(METHODS)}, found {self.method!r}")
        if isinstance(self.weights, dict):
            self.weights = LossWeights(**self.weights)
        if self.features is None:
            self.features = bool(self.soft)

    def to_dict(self) -> dict:
        d = dataclasses.asdict(self)
        d["weights"] = self.weights.to_dict()
        return d


def split_keyframes(sessions: list, val_fraction: float, gap: int = 1, seed: int = 0) -> tuple[dict, dict]:
    """Train / validation keyframes ``({session_index: positions}, ...)`` (learn.splits rules).

    Three or more sessions: whole sessions go to validation (:func:`~terrainstudio.learn.splits.split_by_session`
    of the last ``round(val_fraction * n)``, at least one). Fewer: time blocks of each session
    (:func:`~terrainstudio.learn.splits.split_by_time_blocks`, guard ``gap``); a session too short
    to split trains only.
    """
    from terrainstudio.learn.splits import split_by_session, split_by_time_blocks
    from terrainstudio.sessions import SessionReader

    n = len(sessions)
    counts = [len(SessionReader(p, validate=False).keyframe_indices) for p in sessions]
    if n >= 3:
        nv = max(1, int(round(val_fraction * n)))
        _, va = split_by_session(sessions, sessions[n - nv:])
        va = set(map(str, va))
        train = {i: np.arange(K) for i, K in enumerate(counts) if str(sessions[i]) not in va}
        val = {i: np.arange(K) for i, K in enumerate(counts) if str(sessions[i]) in va}
        return train, val
    train, val = {}, {}
    for i, K in enumerate(counts):
        try:
            train[i], val[i] = split_by_time_blocks(np.arange(K), val_fraction, block_len=max(2, min(8, K // 4)), gap=gap, seed=seed)
        except ValueError:
            train[i], val[i] = np.arange(K), np.zeros(0, np.int64)
    return train, val


class SupportTask(BaseTrainTask):
    """The doc 000 support-terrain :class:`~terrainstudio.learn.trainer.TrainTask`."""

    name = "support"

    def __init__(self, sessions, options: SupportOptions, seed: int = 0):
        self.sessions = [str(p) for p in sessions]
        self.opts = options
        self.seed = int(seed)
        o = options
        if o.val_sessions:
            tr_paths, va_paths = self.sessions, [str(p) for p in o.val_sessions]
            tr_kf = va_kf = None
        else:
            tr_kf, va_kf = split_keyframes(self.sessions, o.val_fraction)
            tr_paths = va_paths = self.sessions
        common = dict(features=o.features, max_poses=o.max_poses, pose_source=o.pose_source)
        self._train = SupportDataset(tr_paths, crop=o.crop, augment=True, keyframes=tr_kf, seed=self.seed,
                                     max_pose_rate=o.max_pose_rate, **common)
        self._val = SupportDataset(va_paths, crop=o.val_crop, augment=False, keyframes=va_kf, **common)
        if not self._val.items:
            self._val = None
        if len(self._train) == 0:
            raise ValueError("no training keyframes left after the validation split")
        self.robot_name = self._train.robot_name
        self.robot = self._train.sessions[0].reader.robot()
        self.input_channels = self._train.input_channels
        self._regressor = None
        if o.method == "r+p":
            if not o.regressor:
                raise ValueError("method 'r+p' needs regressor= (a pose-regressor checkpoint, see pose_regressor.py)")
            from .pose_regressor import load_regressor

            self._regressor = load_regressor(o.regressor, robot=self.robot_name)

    # ---------------------------------------------------------------- TrainTask
    def architecture(self) -> dict:
        o = self.opts
        C = len(self.input_channels)
        if o.soft:
            kw = {"in_channels": C, "width": o.width, "soft_width": o.soft_width}
            if o.envelopes:
                kw["envelopes"] = [int(k) for k in o.envelopes]
            return {"name": networks.SOFT_ARCH, "kwargs": kw}
        return {"name": networks.RIGID_ARCH, "kwargs": {"in_channels": C, "width": o.width}}

    def build_model(self) -> torch.nn.Module:
        from terrainstudio.learn.checkpoint import build_model, load_checkpoint

        torch.manual_seed(self.seed)
        model = build_model(self.architecture())
        if self.opts.init:
            src, card = load_checkpoint(self.opts.init, task="support", robot=self.robot_name)
            if card.input_channels != self.input_channels:
                raise ValueError(f"init {self.opts.init}: input channels {card.input_channels} differ from {self.input_channels}")
            state = src.state_dict()
            if self.opts.soft and card.architecture["name"] == networks.RIGID_ARCH:
                model.rigid.load_state_dict(state, strict=True)
            else:
                model.load_state_dict(state, strict=True)
        return model

    def collate(self, samples):
        return collate_support(samples)

    def set_epoch(self, epoch: int) -> None:
        self._train.set_epoch(epoch)

    def _to(self, batch, device):
        return {k: (v.to(device) if isinstance(v, torch.Tensor) else v) for k, v in batch.items()}

    def training_step(self, model, batch, device):
        b = self._to(batch, device)
        return method_loss(self.opts.method, self.opts.soft, model, b, self.robot, self.opts.weights,
                           self._regressor, threads=self.opts.kkt_threads)

    @torch.no_grad()
    def validate(self, model, dataset, device) -> dict:
        from terrainstudio.physics import solve_pose

        net = getattr(model, "module", model)
        was = net.training
        net.eval()
        o = self.opts
        sums: dict[str, float] = {}
        n_batches = 0
        hm_err, sup_err, pose_err = [], [], []
        loader = torch.utils.data.DataLoader(dataset, batch_size=8, shuffle=False, collate_fn=collate_support)
        for batch in loader:
            b = self._to(batch, device)
            _, m = method_loss(o.method, o.soft, net, b, self.robot, o.weights, self._regressor, threads=o.kkt_threads)
            pred = net(b["input"]).cpu()
            if o.method != "r+kkt":
                _, km = kkt_consistency_loss(pred, batch, self.robot, C=o.weights.C, threads=o.kkt_threads)
                m["kkt"] = km["kkt"]
            for k in ("loss", "rec", "kkt"):
                sums[k] = sums.get(k, 0.0) + float(m.get(k, 0.0))
            n_batches += 1
            t, s = batch["target"], batch["support"]
            hm_err.append((pred - t)[torch.isfinite(t) & (t < GT_LIMIT)].numpy())
            sup_err.append((pred - s)[torch.isfinite(s) & (s < GT_LIMIT)].numpy())
            if o.val_poses:
                bi, pi = torch.nonzero(batch["pose_mask"], as_tuple=True)
                if bi.numel():
                    P = batch["poses"][bi, pi].double().numpy()
                    J = batch["joints"][bi, pi].double().numpy()
                    sol = solve_pose(pred[bi], P[:, 0], P[:, 1], P[:, 5], self.robot,
                                     joint_angles=J if J.shape[1] else None, resolution=batch["resolution"],
                                     center=batch["center"][bi].double().numpy())
                    est = np.stack([np.asarray(sol.roll, float), np.asarray(sol.pitch, float), np.asarray(sol.z, float)], 1)
                    pose_err.append(est - P[:, [3, 4, 2]])
        net.train(was)
        out = {f"val_{k}": v / max(n_batches, 1) for k, v in sums.items()}
        out["val_loss"] = out.pop("val_loss", float("nan"))

        def _rms(chunks):
            a = np.concatenate(chunks) if chunks else np.zeros(0)
            return float(np.sqrt(np.mean(a * a))) if a.size else float("nan")

        out["val_hm_rms"] = _rms(hm_err)
        out["val_support_rms"] = _rms(sup_err)
        if pose_err:
            e = np.concatenate(pose_err)
            for c, k in enumerate(("roll", "pitch", "z")):
                out[f"val_{k}_rms"] = float(np.sqrt(np.mean(e[:, c] ** 2)))
            out["val_pose"] = out["val_roll_rms"] + out["val_pitch_rms"] + out["val_z_rms"]  # rad + rad + m
        return out

    def card_info(self) -> dict:
        from terrainstudio.learn.checkpoint import session_content_hash

        data = []
        for ds, split in ((self._train, "train"), (self._val, "val")):
            if ds is None:
                continue
            for s in ds.data_info():
                if s["keyframes"]:
                    data.append({"name": s["name"], "path": s["path"], "hash": session_content_hash(s["path"]),
                                 "split": split, "keyframes": s["keyframes"], "pose_source": s["pose_source"]})
        method = self.opts.method + (" soft" if self.opts.soft else "")
        return {
            "method": method,
            "robot": self.robot_name,
            "input_channels": list(self.input_channels),
            "data": data,
            "extra": {"options": self.opts.to_dict(), "doc": "000",
                      "pose_targets": "true (simulator) poses of the frames on each map where present, else recorded",
                      "kind": "soft" if self.opts.soft else "rigid"},
        }


def train_support(sessions, options: SupportOptions, config, on_progress=None, should_stop=None):
    """Train one support-terrain model; returns the trainer's ``TrainResult`` (``on_progress`` /
    ``should_stop``: see :func:`terrainstudio.learn.trainer.train`)."""
    from terrainstudio.learn.trainer import train

    task = SupportTask(sessions, options, seed=config.seed)
    return train(task, config, on_progress=on_progress, should_stop=should_stop)

