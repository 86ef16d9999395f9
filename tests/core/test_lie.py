"""SE(3) exponential: a valid rigid transform, exact at zero, matches the matrix exponential."""

import numpy as np
import torch

from nis_slam_core.lie import se3_exp, se3_exp_np, skew


def _hat(xi):
    m = torch.zeros(4, 4, dtype=xi.dtype)
    m[:3, :3] = skew(xi[3:])
    m[:3, 3] = xi[:3]
    return m


def test_matches_matrix_exponential():
    g = torch.Generator().manual_seed(0)
    for scale in (1e-6, 1e-2, 0.5, 2.0):
        xi = torch.randn(6, generator=g, dtype=torch.float64) * scale
        assert torch.allclose(se3_exp(xi), torch.linalg.matrix_exp(_hat(xi)), atol=1e-10)


def test_rotation_is_orthonormal_and_batched():
    xi = torch.randn(5, 6, generator=torch.Generator().manual_seed(1), dtype=torch.float64)
    t = se3_exp(xi)
    r = t[:, :3, :3]
    assert t.shape == (5, 4, 4)
    assert torch.allclose(r @ r.transpose(1, 2), torch.eye(3, dtype=torch.float64).expand(5, 3, 3), atol=1e-12)
    assert torch.allclose(torch.linalg.det(r), torch.ones(5, dtype=torch.float64))


def test_gradient_finite_at_zero():
    xi = torch.zeros(6, dtype=torch.float64, requires_grad=True)
    se3_exp(xi)[:3, :].sum().backward()
    assert torch.all(torch.isfinite(xi.grad))
    assert torch.autograd.gradcheck(se3_exp, (torch.full((6,), 1e-5, dtype=torch.float64, requires_grad=True),))


def test_numpy_version_matches_the_torch_one():
    g = torch.Generator().manual_seed(2)
    for scale in (0.0, 1e-7, 1e-3, 0.3, 2.5):  # both branches of the small-angle switch
        xi = torch.randn(6, generator=g, dtype=torch.float64) * scale
        assert np.allclose(se3_exp_np(xi.numpy()), se3_exp(xi).numpy(), atol=1e-14, rtol=0)
