"""The pose regressor ``g_omega`` of doc 000 sec. III-C and the pose-predicting loss of ``r+p``.

``g_omega`` maps the terrain under the robot to its resting pose: a ``G x G`` patch of the support
map sampled (bilinear, differentiable) on a grid in the robot's yaw-aligned frame at ``(x, y,
yaw)``, heights relative to the patch mean, plus the joint angles -> ``(roll, pitch, dz)`` with
``z = mean(patch) + dz``.

Training data (eq. 6), made by :func:`regressor_samples`: for training keyframes (crops along the
path), the map predicted by a pretrained support network ``h_theta`` (doc 000: "given a
pretrained reconstruction network ... we first reconstruct each dense heightmap"), and

* the real poses standing on it (the true poses of the frames, as in the support dataset), and
* synthetic poses: random ``(x, y, yaw)`` near the path, resting pose (roll, pitch, z) solved on
  the predicted map by the first-principle model (eq. 5, :func:`terrainstudio.physics.solve_pose`).

:func:`pose_predicting_loss` (eq. 7, 8) samples the patches from the predicted support at the real
poses of a batch and compares ``g_omega``'s poses with them (``g_omega`` frozen; gradient to the
heights only). Registered architecture: ``"pose_regressor_v1"``; checkpoints of task
``"pose_regressor"``.
"""

from __future__ import annotations

from dataclasses import asdict, dataclass
from pathlib import Path

import numpy as np
import torch
from torch import nn

from ..trainer import BaseTrainTask

__all__ = ["PoseRegressor", "sample_patches", "pose_predicting_loss", "load_regressor", "RegressorOptions",
           "RegressorTask", "regressor_samples", "train_regressor", "REGRESSOR_ARCH"]

REGRESSOR_ARCH = "pose_regressor_v1"
TASK = "pose_regressor"


def sample_patches(heights: torch.Tensor, map_index: torch.Tensor, poses: torch.Tensor, resolution: float,
                   centers: torch.Tensor, size: int = 16, spacing: float = 0.1) -> torch.Tensor:
    """``(M, size, size)`` heights under each pose, on a grid in the pose's yaw-aligned frame.

    Args:
        heights: ``(B, H, W)`` maps (axis 0 = x); differentiable.
        map_index: ``(M,)`` which map each pose stands on.
        poses: ``(M, >=6)`` ``[x, y, z, roll, pitch, yaw]`` in the maps' frame (x, y, yaw used).
        resolution: cell size (m); centers: ``(B, 2)`` map centres.
        size, spacing: patch cells and their spacing (m); patch row ``a`` runs along the robot's x.

    Bilinear (:func:`terrainstudio.core.sampling.sample_bilinear`, the project's one map geometry),
    points outside the map clamped to its border cells.
    """
    from terrainstudio.core.sampling import sample_bilinear, world_to_uv

    B, H, W = heights.shape
    dt = heights.dtype
    off = (torch.arange(size, dtype=dt, device=heights.device) - (size - 1) / 2) * spacing
    a, b = torch.meshgrid(off, off, indexing="ij")  # a along the robot's x, b along its y
    a, b = a.reshape(1, -1), b.reshape(1, -1)
    x, y, yaw = poses[:, 0:1].to(dt), poses[:, 1:2].to(dt), poses[:, 5:6].to(dt)
    c, s = torch.cos(yaw), torch.sin(yaw)
    xy = torch.stack([x + c * a - s * b, y + s * a + c * b], -1)  # (M, G*G, 2)
    uv = world_to_uv(xy, resolution, (H, W), centers.to(dt)[map_index][:, None, :])
    uv = torch.stack([uv[..., 0].clamp(0, H - 1), uv[..., 1].clamp(0, W - 1)], -1)
    return sample_bilinear(heights, uv, map_index).reshape(-1, size, size)


class PoseRegressor(nn.Module):
    """``g_omega``: ``(patch (M, G, G), joints (M, J)) -> (M, 3)`` ``[roll, pitch, z]``."""

    def __init__(self, size: int = 16, n_joints: int = 4, width: int = 16, spacing: float = 0.1):
        super().__init__()
        self.size, self.n_joints, self.spacing = int(size), int(n_joints), float(spacing)
        w = int(width)
        self.conv = nn.Sequential(
            nn.Conv2d(1, w, 3, padding=1), nn.LeakyReLU(0.1), nn.MaxPool2d(2),
            nn.Conv2d(w, 2 * w, 3, padding=1), nn.LeakyReLU(0.1), nn.MaxPool2d(2),
            nn.Conv2d(2 * w, 2 * w, 3, padding=1), nn.LeakyReLU(0.1),
        )
        n = 2 * w * (self.size // 4) ** 2
        self.mlp = nn.Sequential(nn.Linear(n + self.n_joints, 64), nn.LeakyReLU(0.1), nn.Linear(64, 3))

    def forward(self, patch: torch.Tensor, joints: torch.Tensor) -> torch.Tensor:
        mean = patch.mean((1, 2))
        f = self.conv((patch - mean[:, None, None])[:, None]).flatten(1)
        out = self.mlp(torch.cat([f, joints.to(f.dtype)], 1))
        return torch.stack([out[:, 0], out[:, 1], mean + out[:, 2]], 1)


def _register() -> None:
    from terrainstudio.learn.checkpoint import register_architecture

    register_architecture(REGRESSOR_ARCH, PoseRegressor)


_register()


def load_regressor(path, robot: str | None = None) -> PoseRegressor:
    """A frozen ``g_omega`` from its checkpoint (eval mode, no gradient to its weights)."""
    from terrainstudio.learn.checkpoint import load_checkpoint

    model, _ = load_checkpoint(path, task=TASK, robot=robot)
    for p in model.parameters():
        p.requires_grad_(False)
    return model.eval()


def pose_predicting_loss(regressor: PoseRegressor, support: torch.Tensor, batch: dict) -> tuple[torch.Tensor, dict]:
    """``L_p`` (eq. 7, 8): mean over the batch's real poses of ``|g_omega(h_hat) - (roll, pitch, z)|^2``."""
    bi, pi = torch.nonzero(batch["pose_mask"], as_tuple=True)
    if bi.numel() == 0:
        return support.sum() * 0.0, {"p": 0.0}
    P = batch["poses"][bi, pi]
    patches = sample_patches(support, bi, P, float(batch["resolution"]), batch["center"], regressor.size, regressor.spacing)
    est = regressor(patches, batch["joints"][bi, pi])
    err = est - P[:, [3, 4, 2]].to(est.dtype)
    loss = (err * err).sum(1).mean()
    return loss, {"p": float(loss.detach())}


# ------------------------------------------------------------------------------------ training


@dataclass
class RegressorOptions:
    maps: str | None = None        # support checkpoint whose predictions are the terrains (None: push-pull fill of the ground truth)
    random_per_map: int = 16       # synthetic poses per map (eq. 5)
    size: int = 16
    width: int = 16
    crop: int = 64
    val_fraction: float = 0.15
    passes: int = 2                # crops per training keyframe (random positions along the path)


def regressor_samples(sessions, opts: RegressorOptions, keyframes: dict | None, seed: int, augment: bool = True) -> dict:
    """``{"patch" (M, G, G), "joints" (M, J), "pose" (M, 3)}`` tensors for ``g_omega`` (see the module doc)."""
    from terrainstudio.physics import solve_pose

    from .dataset import SupportDataset, collate_support
    from .networks import push_pull_fill

    model = None
    feats = False
    if opts.maps:
        from terrainstudio.learn.checkpoint import load_checkpoint

        from . import networks  # noqa: F401

        model, card = load_checkpoint(opts.maps, task="support")
        feats = len(card.input_channels) > 2
    ds = SupportDataset(sessions, crop=opts.crop, augment=augment, features=feats, keyframes=keyframes, seed=seed)
    robot = ds.sessions[0].reader.robot()
    rng = np.random.default_rng(seed)
    out = {"patch": [], "joints": [], "pose": []}
    for rep in range(opts.passes if augment else 1):
        ds.set_epoch(rep)
        for s0 in range(0, len(ds), 8):
            batch = collate_support([ds[i] for i in range(s0, min(s0 + 8, len(ds)))])
            with torch.no_grad():
                if model is not None:
                    maps = model(batch["input"])
                else:
                    t = batch["target"]
                    known = torch.isfinite(t)
                    maps = push_pull_fill(torch.nan_to_num(t, nan=0.0), known.float())
            Bn = maps.shape[0]
            bi, pi = torch.nonzero(batch["pose_mask"], as_tuple=True)
            real = batch["poses"][bi, pi].double().numpy()
            rj = batch["joints"][bi, pi].double().numpy()
            # synthetic poses: around the real ones (or the crop centre), random heading
            n = opts.random_per_map
            mi = np.repeat(np.arange(Bn), n)
            base = np.zeros((Bn * n, 6))
            jn = np.zeros((Bn * n, rj.shape[1]))
            for b in range(Bn):
                own = np.nonzero(bi.numpy() == b)[0]
                if own.size:
                    pick = rng.choice(own, n)
                    base[b * n:(b + 1) * n] = real[pick]
                    jn[b * n:(b + 1) * n] = rj[pick]
                else:
                    base[b * n:(b + 1) * n, :2] = batch["center"][b].numpy()
            base[:, :2] += rng.normal(0, 1.0, (Bn * n, 2))
            half = (opts.crop / 2 - 8) * float(batch["resolution"])
            base[:, :2] = np.clip(base[:, :2], batch["center"].numpy()[mi] - half, batch["center"].numpy()[mi] + half)
            base[:, 5] = rng.uniform(-np.pi, np.pi, Bn * n)
            sol = solve_pose(maps[mi], base[:, 0], base[:, 1], base[:, 5], robot, joint_angles=jn if jn.shape[1] else None,
                             resolution=float(batch["resolution"]), center=batch["center"].numpy()[mi])
            ok = np.asarray(sol.converged, bool)
            syn = np.stack([np.asarray(sol.roll, float), np.asarray(sol.pitch, float), np.asarray(sol.z, float)], 1)
            poses = np.concatenate([real, base[ok]])
            labels = np.concatenate([real[:, [3, 4, 2]], syn[ok]])
            joints = np.concatenate([rj, jn[ok]])
            idx = torch.from_numpy(np.concatenate([bi.numpy(), mi[ok]]))
            P = torch.from_numpy(poses).float()
            patch = sample_patches(maps, idx, P, float(batch["resolution"]), batch["center"], opts.size)
            out["patch"].append(patch)
            out["joints"].append(torch.from_numpy(joints).float())
            out["pose"].append(torch.from_numpy(labels).float())
    return {k: torch.cat(v) for k, v in out.items()}


class _TensorDataset(torch.utils.data.Dataset):
    def __init__(self, d: dict):
        self.d = d

    def __len__(self):
        return len(self.d["pose"])

    def __getitem__(self, i):
        return {k: v[i] for k, v in self.d.items()}


class RegressorTask(BaseTrainTask):
    """``g_omega`` for the learn trainer (L2 on roll, pitch, z; validation on held-out keyframes)."""

    name = TASK

    def __init__(self, sessions, opts: RegressorOptions, seed: int = 0):
        from .train import split_keyframes

        self.sessions = [str(p) for p in sessions]
        self.opts = opts
        self.seed = seed
        tr, va = split_keyframes(self.sessions, opts.val_fraction)
        self._train = _TensorDataset(regressor_samples(self.sessions, opts, tr, seed, augment=True))
        va_d = regressor_samples(self.sessions, opts, va, seed + 1, augment=False) if any(len(v) for v in va.values()) else None
        self._val = _TensorDataset(va_d) if va_d is not None and len(va_d["pose"]) else None
        from terrainstudio.sessions import SessionReader

        r = SessionReader(self.sessions[0], validate=False)
        self.robot_name = r.robot_name
        self.n_joints = 0 if r.joints is None else int(np.asarray(r.joints).shape[1])

    def architecture(self) -> dict:
        return {"name": REGRESSOR_ARCH, "kwargs": {"size": self.opts.size, "n_joints": self.n_joints, "width": self.opts.width}}

    def collate(self, samples):
        return {k: torch.stack([s[k] for s in samples]) for k in samples[0]}

    def training_step(self, model, batch, device):
        est = model(batch["patch"].to(device), batch["joints"].to(device))
        err = est - batch["pose"].to(device)
        loss = (err * err).sum(1).mean()
        return loss, {"loss": float(loss.detach())}

    @torch.no_grad()
    def validate(self, model, dataset, device) -> dict:
        d = dataset.d
        est = model(d["patch"].to(device), d["joints"].to(device)).cpu()
        err = est - d["pose"]
        out = {"val_loss": float((err * err).sum(1).mean())}
        for c, k in enumerate(("roll", "pitch", "z")):
            out[f"val_{k}_rms"] = float(err[:, c].square().mean().sqrt())
        return out

    def card_info(self) -> dict:
        from terrainstudio.learn.checkpoint import session_content_hash

        return {"method": "g_omega", "robot": self.robot_name, "input_channels": ["support_patch", "joints"],
                "data": [{"name": Path(p).name, "path": p, "hash": session_content_hash(p)} for p in self.sessions],
                "extra": {"options": asdict(self.opts), "doc": "000 sec. III-C", "samples": len(self._train)}}


def train_regressor(sessions, opts: RegressorOptions, config):
    """Train ``g_omega`` and write its checkpoint; returns the trainer's ``TrainResult``."""
    from terrainstudio.learn.trainer import train

    return train(RegressorTask(sessions, opts, seed=config.seed), config)
