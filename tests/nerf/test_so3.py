"""SO(3)/SE(3) maps against scipy, including the hard cases near 0 and near pi."""

from __future__ import annotations

import math

import numpy as np
import torch
from scipy.spatial.transform import Rotation

from cloudstudio.nerf.so3 import PoseRefinement, se3_exp, so3_exp, so3_log, so3xr3_exp


def _rotvecs() -> np.ndarray:
    rng = np.random.default_rng(0)
    axes = rng.normal(size=(40, 3))
    axes /= np.linalg.norm(axes, axis=1, keepdims=True)
    angles = np.concatenate([[0.0, 1e-12, 1e-8, 1e-5, 9.9e-4, 1e-3, 0.1, 1.0, 2.0, 3.0],
                             [math.pi - 1e-3, math.pi - 1e-6, math.pi - 1e-9, math.pi], rng.uniform(0, math.pi, 26)])
    return axes * angles[:, None]


def test_exp_matches_scipy() -> None:
    w = _rotvecs()
    got = so3_exp(torch.from_numpy(w)).numpy()
    np.testing.assert_allclose(got, Rotation.from_rotvec(w).as_matrix(), atol=1e-12)


def test_log_matches_scipy_and_inverts_exp() -> None:
    w = _rotvecs()
    mats = Rotation.from_rotvec(w).as_matrix()
    got = so3_log(torch.from_numpy(mats)).numpy()
    # compare as rotations (at angle pi, w and -w are the same rotation)
    np.testing.assert_allclose(Rotation.from_rotvec(got).as_matrix(), mats, atol=1e-9)
    not_pi = np.linalg.norm(w, axis=1) < math.pi - 1e-3
    np.testing.assert_allclose(got[not_pi], w[not_pi], atol=1e-9)
    assert np.all(np.linalg.norm(got, axis=1) <= math.pi + 1e-12)


def test_log_near_pi_axis_and_angle() -> None:
    # 180 degrees about (0, 0.6, 0.8): R = 2 n n^T - I, log = +-pi n
    n = np.array([0.0, 0.6, 0.8])
    r = 2 * np.outer(n, n) - np.eye(3)
    w = so3_log(torch.from_numpy(r)).numpy()
    assert abs(np.linalg.norm(w) - math.pi) < 1e-12
    np.testing.assert_allclose(np.abs(w / math.pi), n, atol=1e-12)


def test_gradients_finite_at_zero_and_near_pi() -> None:
    w = torch.zeros(1, 3, dtype=torch.float64, requires_grad=True)
    (g,) = torch.autograd.grad(so3_exp(w).sum(), w)
    # d/dw of sum(I + hat(w)) is 0 (hat entries cancel): finite, exactly zero
    assert torch.isfinite(g).all() and torch.allclose(g, torch.zeros_like(g))
    w = torch.tensor([[0.0, 0.0, math.pi - 1e-7]], dtype=torch.float64, requires_grad=True)
    (g,) = torch.autograd.grad(so3_log(so3_exp(w)).sum(), w)
    assert torch.isfinite(g).all()


def test_se3_and_so3xr3_exp() -> None:
    tangent = torch.tensor([[1.0, 2.0, 3.0, 0.0, 0.0, math.pi / 2]], dtype=torch.float64)
    m = so3xr3_exp(tangent)[0]
    np.testing.assert_allclose(m[:, 3].numpy(), [1.0, 2.0, 3.0])  # translation untouched
    np.testing.assert_allclose(m[:, :3].numpy(), Rotation.from_rotvec([0, 0, math.pi / 2]).as_matrix(), atol=1e-12)
    # SE3: rotation about z by pi/2 with rho = (1, 0, 0): V rho = (sin t / t, (1 - cos t) / t, 0) = (2/pi, 2/pi, 0)
    m = se3_exp(torch.tensor([[1.0, 0.0, 0.0, 0.0, 0.0, math.pi / 2]], dtype=torch.float64))[0]
    np.testing.assert_allclose(m[:, 3].numpy(), [2 / math.pi, 2 / math.pi, 0.0], atol=1e-12)
    small = se3_exp(torch.tensor([[1.0, 0.0, 0.0, 0.0, 0.0, 1e-9]], dtype=torch.float64))[0]
    np.testing.assert_allclose(small[:, 3].numpy(), [1.0, 1e-9 / 2, 0.0], atol=1e-15)


def test_pose_refinement_starts_at_identity_and_moves_rays() -> None:
    pr = PoseRefinement(3, "SO3xR3")
    o, d = torch.zeros(2, 3), torch.tensor([[0.0, 0.0, 1.0], [1.0, 0.0, 0.0]])
    cams = torch.tensor([0, 2])
    o2, d2 = pr.apply_to_rays(o, d, cams)
    torch.testing.assert_close(o2, o)
    torch.testing.assert_close(d2, d)
    reg = pr.regularizer()
    (g,) = torch.autograd.grad(reg + d2.sum() + o2.sum(), pr.pose_adjustment)
    assert torch.isfinite(g).all() and reg.item() == 0.0
    with torch.no_grad():
        pr.pose_adjustment[2] = torch.tensor([0.1, 0.0, 0.0, 0.0, 0.0, math.pi / 2])
    o3, d3 = pr.apply_to_rays(o, d, cams)
    torch.testing.assert_close(o3[1], torch.tensor([0.1, 0.0, 0.0]))
    torch.testing.assert_close(d3[1], torch.tensor([0.0, 1.0, 0.0]))  # x rotated 90 deg about z
    # regulariser: mean over 3 cameras of |t| = 0.1/3 times 1e-2, |w| = (pi/2)/3 times 1e-3
    torch.testing.assert_close(pr.regularizer(), torch.tensor(0.1 / 3 * 1e-2 + math.pi / 6 * 1e-3))
