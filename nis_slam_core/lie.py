"""SE(3): the exponential map used for pose updates in tracking and BA (torch, and numpy for
one twist).

A twist ``xi = [rho, phi]`` [...,6] has translation part rho (metres) and rotation part phi
(axis-angle, radians). Pose updates are applied on the left: ``T_new = exp(xi) @ T``.
"""

from __future__ import annotations

import math

import numpy as np
import torch


def skew(w: torch.Tensor) -> torch.Tensor:
    """[...,3] -> [...,3,3] cross-product matrices."""
    z = torch.zeros_like(w[..., 0])
    return torch.stack(
        [z, -w[..., 2], w[..., 1], w[..., 2], z, -w[..., 0], -w[..., 1], w[..., 0], z], dim=-1
    ).reshape(*w.shape[:-1], 3, 3)


def se3_exp(xi: torch.Tensor) -> torch.Tensor:
    """Exponential map [...,6] -> [...,4,4], differentiable, exact near zero (Taylor terms)."""
    rho, phi = xi[..., :3], xi[..., 3:]
    theta2 = (phi * phi).sum(dim=-1, keepdim=True)[..., None]  # [...,1,1]
    small = theta2 < 1e-8
    theta2_safe = torch.where(small, torch.ones_like(theta2), theta2)
    theta = theta2_safe.sqrt()
    a = torch.where(small, 1 - theta2 / 6, torch.sin(theta) / theta)
    b = torch.where(small, 0.5 - theta2 / 24, (1 - torch.cos(theta)) / theta2_safe)
    c = torch.where(small, 1.0 / 6 - theta2 / 120, (theta - torch.sin(theta)) / (theta2_safe * theta))
    k = skew(phi)
    k2 = k @ k
    eye = torch.eye(3, dtype=xi.dtype, device=xi.device).expand_as(k)
    rot = eye + a * k + b * k2
    v = eye + b * k + c * k2
    t = (v @ rho[..., None])[..., 0]
    top = torch.cat([rot, t[..., None]], dim=-1)
    bottom = torch.zeros(*xi.shape[:-1], 1, 4, dtype=xi.dtype, device=xi.device)
    bottom[..., 0, 3] = 1.0
    return torch.cat([top, bottom], dim=-2)


def se3_exp_np(xi: np.ndarray) -> np.ndarray:
    """:func:`se3_exp` of one twist [6] in float64 numpy, [4,4]: the tracker's
    Levenberg-Marquardt pose updates, where the torch version's ~30 tiny ops cost more than
    the 6x6 solve and the fit's bookkeeping together."""
    xi = np.asarray(xi, dtype=np.float64)
    rho, phi = xi[:3], xi[3:]
    theta2 = float(phi @ phi)
    if theta2 < 1e-8:
        a, b, c = 1 - theta2 / 6, 0.5 - theta2 / 24, 1.0 / 6 - theta2 / 120
    else:
        theta = math.sqrt(theta2)
        a, b, c = math.sin(theta) / theta, (1 - math.cos(theta)) / theta2, (theta - math.sin(theta)) / (theta2 * theta)
    k = np.array([[0.0, -phi[2], phi[1]], [phi[2], 0.0, -phi[0]], [-phi[1], phi[0], 0.0]])
    k2 = k @ k
    out = np.eye(4)
    out[:3, :3] += a * k + b * k2
    out[:3, 3] = (np.eye(3) + b * k + c * k2) @ rho
    return out
