"""The KKT-loss's torch reference is device-agnostic: every tensor it touches is on the heights'
device, nothing goes through numpy or the host, and it returns tensors.

No GPU is available to the test suite, so the check is made on the CPU under a guard: a
``torch.device("meta")`` default (a tensor made without an explicit device lands on "meta" and
mixing it with the CPU inputs fails) and a function mode that records the device of every tensor
of every torch call and refuses ``Tensor.numpy`` / ``Tensor.cpu``. A path that passes runs on CUDA
tensors unchanged (``kkt_loss(h.cuda(), poses.cuda(), robot)``).
"""

from __future__ import annotations

import numpy as np
import pytest
import torch
from torch.overrides import TorchFunctionMode
from torch.utils._pytree import tree_flatten

from terrainstudio.physics import _kernels, kkt_loss
from terrainstudio.robots import load_robot


class _DeviceGuard(TorchFunctionMode):
    """Records the devices of every tensor argument and result; host copies are errors."""

    def __init__(self):
        super().__init__()
        self.devices: set[str] = set()
        self.calls = 0

    def __torch_function__(self, func, types, args=(), kwargs=None):
        kwargs = kwargs or {}
        if func in (torch.Tensor.numpy, torch.Tensor.cpu):
            raise AssertionError(f"host copy on the torch reference's path: {func.__name__}")
        out = func(*args, **kwargs)
        self.calls += 1
        for t in tree_flatten((args, kwargs, out))[0]:
            if isinstance(t, torch.Tensor):
                self.devices.add(t.device.type)
        return out


def _case(robot, B=5, H=24, seed=2):
    rng = np.random.default_rng(seed)
    h = torch.as_tensor(rng.normal(0.0, 0.04, (B, H, H)))
    h[:, 3:6, 10:14] = float("nan")
    poses = torch.zeros(B, 6, dtype=torch.float64)
    poses[:, 2] = torch.as_tensor(rng.uniform(0.05, 0.12, B))
    poses[:, 3:5] = torch.as_tensor(rng.uniform(-0.15, 0.15, (B, 2)))
    poses[:, 5] = torch.as_tensor(rng.uniform(-np.pi, np.pi, B))
    return h, poses


@pytest.mark.parametrize("pose_grad", [False, True])
def test_torch_reference_stays_on_the_input_device(pose_grad):
    robot = load_robot("tracked_flippers")
    h, poses = _case(robot)
    hg = h.clone().requires_grad_(True)
    pg = poses.clone().requires_grad_(pose_grad)
    guard = _DeviceGuard()
    with torch.device("meta"), guard:
        res = kkt_loss(hg, pg, robot, backend="torch")
        loss = res.loss.sum()
    loss.backward()
    assert guard.calls > 50 and guard.devices == {"cpu"}, guard.devices
    for name in ("loss", "multipliers", "stationarity", "complementarity", "feasibility", "d", "b_norm2"):
        t = getattr(res, name)
        assert isinstance(t, torch.Tensor) and t.device.type == "cpu" and t.dtype == torch.float64, name
    assert torch.isfinite(hg.grad).all() and hg.grad.abs().sum() > 0
    if pose_grad:
        assert torch.isfinite(pg.grad).all()
    if _kernels.available():  # the same values as the compiled kernels
        hk = h.clone().requires_grad_(True)
        rk = kkt_loss(hk, poses, robot, backend="kernels")
        rk.loss.sum().backward()
        torch.testing.assert_close(res.loss.detach(), rk.loss, rtol=1e-10, atol=1e-10)
        torch.testing.assert_close(hg.grad, hk.grad, rtol=1e-9, atol=1e-10)


def test_auto_backend_takes_the_torch_reference_off_the_cpu():
    """``backend="auto"`` sends tensors on another device to the torch reference (the kernels are
    CPU-only); on "meta" the reference gets as far as its first data-dependent test."""
    robot = load_robot("kkt_reference")
    h = torch.zeros(1, 16, 16, device="meta")
    poses = torch.zeros(1, 6, device="meta")
    with pytest.raises(RuntimeError, match="meta"):  # past all argument checks: the reference itself ran
        kkt_loss(h, poses, robot, backend="auto")


@pytest.mark.skipif(not torch.cuda.is_available(), reason="no CUDA device here")
def test_torch_reference_on_cuda_equals_cpu():
    robot = load_robot("tracked_flippers")
    h, poses = _case(robot, B=64, H=64)
    hc = h.cuda().requires_grad_(True)
    rc = kkt_loss(hc, poses.cuda(), robot)
    rc.loss.sum().backward()
    hk = h.clone().requires_grad_(True)
    rk = kkt_loss(hk, poses, robot)
    rk.loss.sum().backward()
    assert rc.loss.device.type == "cuda" and hc.grad.device.type == "cuda"
    torch.testing.assert_close(rc.loss.cpu(), rk.loss.detach(), rtol=1e-9, atol=1e-9)
    torch.testing.assert_close(hc.grad.cpu(), hk.grad, rtol=1e-8, atol=1e-10)
