"""Doc 000 losses of the support-terrain networks (sec. III, IV-B).

* :func:`reconstruction_loss` ``L_r(h, h_hat) = || max{a (h - h_hat), h_hat - h} ||^2`` on the
  cells where the ground truth ``h`` is known, as a mean over those cells. ``a = 1``: plain L2;
  ``a < 1``: underestimated heights cost ``a^2`` times less; ``a = 0``: only overestimation costs
  (a quadratic upper bound).
* :func:`kkt_consistency_loss`: the KKT-loss of :func:`terrainstudio.physics.kkt_loss` (eq. 3, 4)
  of the predicted map for each ground-truth pose standing on it, divided by ``|b|^2`` (the loss
  of the robot floating freely: makes it dimensionless and the same scale for every robot), mean
  over the batch's real poses.
* :func:`method_loss`: the compound losses of the methods of Table I / II:
  ``r``: ``L_r``; ``r+kkt``: ``L_r + w_kkt L_kkt``; soft ``r+kkt``: ``L_r(h, h_r) +
  w_kkt L_kkt(phi, support) + w_l2 mean((support - h_r)^2)`` (sec. III-A2); ``r+p``:
  ``L_r + w_p L_p`` with the frozen pose regressor (:mod:`.pose_regressor`).

Example:
    >>> import torch
    >>> h = torch.tensor([[[0.0, 1.0]]]); pred = torch.tensor([[[0.5, 0.0]]])
    >>> float(reconstruction_loss(pred, h, a=0.5))   # (0.5^2 + (0.5 * 1)^2) / 2
    0.25
"""

from __future__ import annotations

from dataclasses import asdict, dataclass

import torch

__all__ = ["reconstruction_loss", "kkt_consistency_loss", "method_loss", "METHODS", "LossWeights"]

METHODS = ("r", "r+kkt", "r+p")


@dataclass
class LossWeights:
    """Weights of the compound losses (JSON in the model card)."""

    a: float = 1.0          # asymmetry of L_r (rigid: 1, doc 000 III-A1)
    kkt: float = 1.0        # w_kkt
    l2: float = 0.01        # soft: w_l2 of mean((support - h_r)^2)
    p: float = 1.0          # r+p: w_p
    C: float = 100.0        # KKT feasibility weight (doc 000: 100)

    def to_dict(self) -> dict:
        return asdict(self)


def reconstruction_loss(pred: torch.Tensor, target: torch.Tensor, a: float = 1.0) -> torch.Tensor:
    """``L_r`` (doc 000 sec. III): mean over known target cells of ``max{a (h - h_hat), h_hat - h}^2``.

    Args:
        pred: ``(B, H, W)`` predicted heights.
        target: ``(B, H, W)`` ground truth, NaN unknown.
        a: asymmetry in ``[0, 1]``.

    Returns:
        a scalar (0 with a zero gradient when no cell is known).
    """
    if pred.shape != target.shape:
        raise ValueError(f"pred: expected the target's shape {tuple(target.shape)}, found {tuple(pred.shape)}")
    if not 0.0 <= a <= 1.0:
        raise ValueError(f"a: expected an asymmetry in [0, 1], found {a!r}")
    known = torch.isfinite(target)
    t = torch.where(known, target, pred.detach())
    e = torch.maximum(a * (t - pred), pred - t)
    n = known.sum()
    return (e * e * known).sum() / n.clamp_min(1)


def kkt_consistency_loss(pred, batch: dict, robot, C: float = 100.0, threads: int | None = None) -> tuple[torch.Tensor, dict]:
    """Mean normalised KKT-loss of the predicted maps for the batch's ground-truth poses.

    Args:
        pred: ``(B, H, W)`` predicted maps (CPU; a copy is taken for other devices, gradients flow back).
        batch: a :func:`~.dataset.collate_support` batch (``poses (B, P, 6)``, ``joints (B, P, J)``,
            ``pose_mask (B, P)``, ``center (B, 2)``, ``resolution``).
        robot: the robot model.

    Returns:
        ``(loss, metrics)``; metrics ``kkt`` (the loss), ``kkt_feasibility``, ``kkt_poses``.
    """
    from terrainstudio.physics import kkt_loss

    mask = batch["pose_mask"].to(torch.bool).cpu()
    b_idx, p_idx = torch.nonzero(mask, as_tuple=True)
    if b_idx.numel() == 0:
        z = pred.sum() * 0.0
        return z, {"kkt": 0.0, "kkt_feasibility": 0.0, "kkt_poses": 0}
    h = pred.cpu() if pred.device.type != "cpu" else pred
    heights = h.index_select(0, b_idx)
    poses = batch["poses"].cpu()[b_idx, p_idx].to(h.dtype)
    joints = batch["joints"].cpu()[b_idx, p_idx]
    centers = batch["center"].cpu()[b_idx].to(h.dtype)
    res = kkt_loss(
        heights, poses, robot, resolution=float(batch["resolution"]), center=centers, C=C,
        joint_angles=joints.double().numpy() if joints.shape[1] else None, threads=threads,
    )
    scale = res.b_norm2.detach().clamp_min(1e-12)
    per = res.loss / scale
    loss = per.mean()
    if loss.device != pred.device:
        loss = loss.to(pred.device)
    return loss, {
        "kkt": float(loss.detach()),
        "kkt_feasibility": float((res.feasibility.detach() / scale).mean()),
        "kkt_poses": int(b_idx.numel()),
    }


def method_loss(method: str, soft: bool, model, batch: dict, robot, w: LossWeights, pose_regressor=None,
                threads: int | None = None) -> tuple[torch.Tensor, dict]:
    """The compound loss of ``method`` (``"r"``, ``"r+kkt"``, ``"r+p"``), rigid or ``soft``.

    Args:
        model: a :class:`~.networks.RigidTerrainNet` or (``soft``) :class:`~.networks.SoftTerrainNet`.
        batch: a collated batch on the model's device.
        pose_regressor: the frozen ``g_omega`` (``r+p`` only).

    Returns:
        ``(loss, metrics)``: ``rec`` (L_r), ``kkt`` / ``p`` when used, ``l2`` (soft), ``loss``.
    """
    if method not in METHODS:
        raise ValueError(f"method: expected one of {list(METHODS)}, found {method!r}")
    x, target = batch["input"], batch["target"]
    if soft:
        support, h_r = model(x, parts=True)  # through a DDP wrapper too
    else:
        support = h_r = model(x)
    rec = reconstruction_loss(h_r, target, w.a)
    loss = rec
    m = {"rec": float(rec.detach())}
    if soft:
        l2 = ((support - h_r) ** 2).mean()
        loss = loss + w.l2 * l2
        m["l2"] = float(l2.detach())
    if method == "r+kkt":
        k, km = kkt_consistency_loss(support, batch, robot, C=w.C, threads=threads)
        loss = loss + w.kkt * k
        m.update(km)
    elif method == "r+p":
        if pose_regressor is None:
            raise ValueError("method 'r+p' needs the frozen pose regressor g_omega")
        from .pose_regressor import pose_predicting_loss

        p, pm = pose_predicting_loss(pose_regressor, support, batch)
        loss = loss + w.p * p
        m.update(pm)
    m["loss"] = float(loss.detach())
    return loss, m
