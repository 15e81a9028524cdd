"""Compile (or load from numba's cache) the physics kernels before they are first needed.

Lives apart from :mod:`._kernels` (which imports nothing of the package) because it drives the
public functions of :mod:`.kkt` and :mod:`.pose`, which import the kernels: no import circle.
``scripts/setup.sh`` runs it once (``python -m terrainstudio.physics.warmup``), so that the first
solve or loss in the app does not wait for the compiler (~1 minute on a fresh machine; ~1 s once
cached).
"""

from __future__ import annotations

import time

__all__ = ["warmup"]


def warmup() -> float:
    """Compile or load the kernels for the common argument types; seconds taken (0 without numba)."""
    import torch

    from terrainstudio.robots import load_robot

    from . import _kernels
    from .kkt import kkt_loss
    from .pose import solve_pose

    t0 = time.perf_counter()
    if not _kernels.available():
        return 0.0
    robot = load_robot("kkt_reference")
    poses = torch.tensor([[0.0, 0.0, 0.1, 0.0, 0.0, 0.0], [0.1, 0.0, 0.1, 0.05, 0.0, 0.3]])
    for dt in (torch.float32, torch.float64):
        maps = torch.zeros(2, 16, 16, dtype=dt)
        maps[1, 0, 0] = float("nan")
        for M in (1, 2):  # one shared map / one map per pose, fully known / with unknown cells
            solve_pose(maps[:M].numpy(), poses[:, 0].numpy(), poses[:, 1].numpy(), poses[:, 5].numpy(), robot, backend="kernels")
            for sparse in (False, True):
                h = maps[:M].clone().requires_grad_(True)
                kkt_loss(h, poses.to(dt), robot, backend="kernels", sparse_grad=sparse).loss.sum().backward()
    return time.perf_counter() - t0


if __name__ == "__main__":
    print(f"physics kernels compiled in {warmup():.0f} s")
