"""Recycled zeroed gradient buffers (physics/_buffers.py): reuse only when free, always zero."""

from __future__ import annotations

import gc

import numpy as np
import pytest
import torch

from terrainstudio.physics import _buffers, kkt_loss
from terrainstudio.robots import load_robot

pytestmark = pytest.mark.skipif(not _buffers._ENABLED, reason="recycled buffers need Linux madvise")

SHAPE = (4, 1 << 20)  # 16 MB of float32: pooled


def _ptr(a) -> int:
    return a.__array_interface__["data"][0]


@pytest.fixture(autouse=True)
def empty_pool():
    gc.collect()
    _buffers.release()
    yield
    gc.collect()
    _buffers.release()


def test_a_free_buffer_is_reused_and_zero_whatever_was_written():
    a = _buffers.zeros(SHAPE, np.float32)
    assert a.shape == SHAPE and a.dtype == np.float32 and a.flags.c_contiguous and not a.any()
    p = _ptr(a)
    a[:] = 7.0  # a dense foreign write over every page
    t = torch.from_numpy(a).view(-1)[123:]  # tensors and views made from it keep it busy
    del a
    b = _buffers.zeros(SHAPE, np.float32)
    assert _ptr(b) != p  # still referenced by the tensor: not handed out again
    assert float(t[0]) == 7.0  # and the holder's data is untouched
    del t
    c = _buffers.zeros(SHAPE, np.float32)
    assert _ptr(c) == p  # free again: it comes back
    assert not c.any()  # and reads as zero after the earlier writes
    c.view(np.uint8)[::4096] = 1  # one byte on every page, as another dtype
    del c
    d = _buffers.zeros((SHAPE[0], SHAPE[1] // 2), np.float64)  # same size, another dtype
    assert _ptr(d) == p and not d.any()
    del b, d


def test_small_buffers_and_a_full_pool_fall_back_to_numpy():
    small = _buffers.zeros((16, 16), np.float32)
    assert not small.any()
    held = [_buffers.zeros((4, (1 << 20) + k * 1024), np.float32) for k in range(_buffers.MAX_BUFFERS)]
    assert len(_buffers._pool) == _buffers.MAX_BUFFERS
    extra = _buffers.zeros(SHAPE, np.float32)  # every pooled buffer busy: a plain array
    assert not extra.any() and all(_ptr(extra) != _ptr(h) for h in held)
    assert len(_buffers._pool) == _buffers.MAX_BUFFERS
    del held[0]
    again = _buffers.zeros(SHAPE, np.float32)  # a free one of another size makes room
    assert not again.any() and len(_buffers._pool) == _buffers.MAX_BUFFERS
    del held, again, extra
    assert _buffers.release() == _buffers.MAX_BUFFERS and not _buffers._pool


def test_kkt_gradients_through_recycled_buffers_stay_right():
    """Successive backward passes: a kept .grad is never overwritten, every gradient is right."""
    robot = load_robot("kkt_reference")
    rng = np.random.default_rng(3)
    B, H = 64, 256  # a (64, 256, 256) float32 gradient: 16 MB, pooled
    base = torch.as_tensor(rng.normal(0, 0.02, (B, H, H)), dtype=torch.float32)
    poses = torch.zeros(B, 6)
    poses[:, 2] = torch.as_tensor(rng.uniform(0.0, 0.1, B), dtype=torch.float32)
    kept = []
    for step in range(3):
        for be in ("kernels", "torch"):
            h = (base + 0.01 * step).requires_grad_(True)
            kkt_loss(h, poses, robot, backend=be).loss.sum().backward()
            ref = (base + 0.01 * step).double().requires_grad_(True)
            kkt_loss(ref, poses.double().requires_grad_(True), robot).loss.sum().backward()  # plain autograd
            torch.testing.assert_close(h.grad.double(), ref.grad, rtol=1e-4, atol=1e-4 * float(ref.grad.abs().max()))
            kept.append((h.grad, ref.grad))
            h.grad.mul_(2.0)  # the user works on the gradient in place
    ptrs = {g.data_ptr() for g, _ in kept}
    assert len(ptrs) == len(kept)  # all kept: never handed out twice
    for g, r in kept:
        torch.testing.assert_close(g.double(), 2.0 * r, rtol=1e-4, atol=2e-4 * float(r.abs().max()))
    del kept, g, r, h
    gc.collect()
    hh = base.clone().requires_grad_(True)
    kkt_loss(hh, poses, robot).loss.sum().backward()
    assert hh.grad.data_ptr() in {e.arr.__array_interface__["data"][0] for e in _buffers._pool}  # recycled now
