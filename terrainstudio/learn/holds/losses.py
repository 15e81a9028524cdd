"""Doc 004 eq. 1, the multi-task loss, with optional class weights (issue 15 item 8).

``L = Lcls(p_f, p*_f) + Lcls(p_h, p*_h) + λ [p*_f Lreg((x_f, y_f), t*_f) + p*_h Lreg((x_h, y_h), t*_h)]``

``Lcls`` is the negative log likelihood of the two classes (``-log p`` for a positive, ``-log(1 - p)``
for a negative, ``p = sigmoid(l)``), ``Lreg`` the smooth L1 loss of Fast R-CNN summed over x and y
(``0.5 d²`` for ``|d| < 1``, else ``|d| - 0.5``), active only on positives; averaged over the batch.
``pos_weight`` ``(2,)`` multiplies the NLL of positive foot / hand labels (1, 1: eq. 1 as written).
"""

from __future__ import annotations

import torch
import torch.nn.functional as F

__all__ = ["multitask_loss"]


def multitask_loss(out: torch.Tensor, labels: torch.Tensor, targets: torch.Tensor, lam: float = 1.0,
                   pos_weight: torch.Tensor | None = None) -> tuple[torch.Tensor, dict[str, float]]:
    """out: (B, 6) network outputs (l_f, l_h, x_f, y_f, x_h, y_h); labels: (B, 2) p*_f, p*_h in {0, 1};
    targets: (B, 4) t*_f, t*_h in [0, 1]. Returns (loss, {"cls", "reg"})."""
    labels = labels.to(out.dtype)
    w = None
    if pos_weight is not None:
        w = torch.where(labels > 0.5, pos_weight.to(out.dtype)[None, :], torch.ones_like(labels))
    cls = F.binary_cross_entropy_with_logits(out[:, :2], labels, weight=w, reduction="none").sum(1)
    d = (out[:, 2:] - targets.to(out.dtype)).abs()
    sl1 = torch.where(d < 1.0, 0.5 * d * d, d - 0.5)
    reg = labels[:, 0] * sl1[:, 0:2].sum(1) + labels[:, 1] * sl1[:, 2:4].sum(1)
    loss = (cls + lam * reg).mean()
    return loss, {"cls": float(cls.mean().detach()), "reg": float(reg.mean().detach())}
