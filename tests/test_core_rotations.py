"""Rotation conventions: R = Rz(yaw) Ry(pitch) Rx(roll); wxyz (viser) vs xyzw (rerun)."""

import numpy as np
import torch
from scipy.spatial.transform import Rotation

from terrainstudio.core import rotations as rot


def _random_rpy(n, seed=0):
    rng = np.random.default_rng(seed)
    return rng.uniform(-np.pi, np.pi, n), rng.uniform(-np.pi / 2 + 1e-3, np.pi / 2 - 1e-3, n), rng.uniform(-np.pi, np.pi, n)


def test_matrix_matches_scipy_intrinsic_zyx():
    r, p, y = _random_rpy(100)
    R = rot.rpy_to_matrix(r, p, y)
    ref = Rotation.from_euler("ZYX", np.stack([y, p, r], -1)).as_matrix()
    np.testing.assert_allclose(R, ref, atol=1e-12)


def test_elementary_rotations():
    # yaw 90 deg: x axis goes to y axis; pitch 90 deg: x axis goes to -z (nose down is +pitch)
    np.testing.assert_allclose(rot.rpy_to_matrix(0, 0, np.pi / 2) @ [1, 0, 0], [0, 1, 0], atol=1e-12)
    np.testing.assert_allclose(rot.rpy_to_matrix(0, np.pi / 2, 0) @ [1, 0, 0], [0, 0, -1], atol=1e-12)
    np.testing.assert_allclose(rot.rpy_to_matrix(np.pi / 2, 0, 0) @ [0, 1, 0], [0, 0, 1], atol=1e-12)


def test_matrix_to_rpy_round_trip():
    r, p, y = _random_rpy(100, 1)
    r2, p2, y2 = rot.matrix_to_rpy(rot.rpy_to_matrix(r, p, y))
    np.testing.assert_allclose(np.stack([r2, p2, y2]), np.stack([r, p, y]), atol=1e-9)


def test_quaternion_orders_match_scipy():
    r, p, y = _random_rpy(50, 2)
    q_xyzw = Rotation.from_euler("ZYX", np.stack([y, p, r], -1)).as_quat()  # scipy: xyzw
    ours = rot.rpy_to_quat_xyzw(r, p, y)
    sign = np.sign(np.sum(ours * q_xyzw, -1, keepdims=True))
    np.testing.assert_allclose(ours * sign, q_xyzw, atol=1e-12)
    wxyz = rot.rpy_to_quat_wxyz(r, p, y)
    np.testing.assert_allclose(rot.quat_wxyz_to_xyzw(wxyz), ours)
    np.testing.assert_allclose(rot.quat_xyzw_to_wxyz(ours), wxyz)
    np.testing.assert_allclose(rot.quat_wxyz_to_matrix(wxyz), rot.rpy_to_matrix(r, p, y), atol=1e-12)


def test_torch_matches_numpy_and_has_gradients():
    r, p, y = _random_rpy(20, 3)
    t = [torch.tensor(a, dtype=torch.float64, requires_grad=True) for a in (r, p, y)]
    R = rot.rpy_to_matrix_torch(*t)
    np.testing.assert_allclose(R.detach().numpy(), rot.rpy_to_matrix(r, p, y), atol=1e-12)
    assert torch.autograd.gradcheck(lambda a, b, c: rot.rpy_to_matrix_torch(a, b, c), [x[:3] for x in t])
