"""The SDF / free-space terms: the paper's projective distance and the tangent-plane one."""

import numpy as np
import torch

from nis_slam_core.config import LossConfig
from nis_slam_core.geometry import Intrinsics
from nis_slam_core.losses import distance_scale, sdf_losses, total_loss
from nis_slam_core.render import RenderResult

TR = 0.05


def _result(z: list[float], sdf: list[float]) -> RenderResult:
    z_t, s_t = torch.tensor([z]), torch.tensor([sdf])
    return RenderResult(rgb=None, depth=torch.zeros(1), sem_prob=None, z=z_t, sdf=s_t, weights=torch.zeros_like(z_t))


def test_projective_terms_are_the_papers():
    # D = 2 m; samples 10 cm and 6 cm in front (free space), 3 cm in front, at, 4 cm behind
    # (band), 8 cm behind (neither)
    res = _result([1.9, 1.94, 1.97, 2.0, 2.04, 2.08], [0.8, 1.0, 0.5, 0.1, -0.6, -1.0])
    l_sdf, l_fs = sdf_losses(res, torch.tensor([2.0]), TR)
    band = [(1.97 + 0.5 * TR - 2.0) ** 2, (2.0 + 0.1 * TR - 2.0) ** 2, (2.04 - 0.6 * TR - 2.0) ** 2]
    assert abs(float(l_sdf) - np.mean(band)) < 1e-9
    assert abs(float(l_fs) - np.mean([(0.8 - 1) ** 2, 0.0])) < 1e-7
    # a scale of 1 is the projective distance
    same = sdf_losses(res, torch.tensor([2.0]), TR, scale=torch.ones(1))
    assert torch.allclose(same[0], l_sdf) and torch.allclose(same[1], l_fs)
    # rays without depth carry no SDF / free-space term
    l_sdf0, l_fs0 = sdf_losses(res, torch.tensor([0.0]), TR)
    assert float(l_sdf0) == 0.0 and float(l_fs0) == 0.0


def test_tangent_plane_distance_moves_band_and_free_space():
    # at k = 0.5 (60 degrees incidence on the optical axis) the sample 8 cm in front along the
    # axis is 4 cm from the surface: inside the band with target 0.8, not free space
    res = _result([1.92, 1.8], [0.8, 1.0])
    l_sdf, l_fs = sdf_losses(res, torch.tensor([2.0]), TR, scale=torch.tensor([0.5]))
    assert abs(float(l_sdf)) < 1e-9  # sdf 0.8 = 4 cm / tr exactly
    assert abs(float(l_fs)) < 1e-9  # 20 cm * 0.5 = 10 cm: free space, sdf already 1
    l_sdf_p, l_fs_p = sdf_losses(res, torch.tensor([2.0]), TR)
    assert float(l_sdf_p) == 0.0 and abs(float(l_fs_p) - 0.02) < 1e-7  # projective: both free space


def test_total_loss_takes_the_scale():
    res = _result([1.92, 1.99], [0.8, 0.1])
    res.depth = torch.tensor([2.0])
    cfg = LossConfig()
    a = total_loss(cfg, res, torch.zeros(1, 3), torch.tensor([2.0]), TR, sdf_scale=torch.tensor([0.5]))
    b = total_loss(cfg, res, torch.zeros(1, 3), torch.tensor([2.0]), TR)
    assert float(a.sdf) < 1e-9 and float(b.sdf) > 0


def test_distance_scale_of_a_tilted_plane():
    fx = fy = 100.0
    cx, cy, w, h = 39.5, 29.5, 80, 60
    v, u = np.mgrid[0:h, 0:w].astype(np.float64)
    y = (v - cy) / fy
    n = np.array([0.0, -np.sin(1.2), -np.cos(1.2)])  # a floor-like plane 69 degrees from fronto-parallel
    depth = (-1.0 / (n[1] * y + n[2])).astype(np.float32)  # plane n . p = 1 seen by rays (x, y, 1)
    depth[depth <= 0] = 0
    depth[:, :5] = 0.0  # invalid columns
    depth[40:, 50:] *= 0.5  # an occlusion edge
    k = distance_scale(depth, Intrinsics(fx, fy, cx, cy, w, h), min_scale=0.2)
    expect = np.clip(np.abs(n[1] * y + n[2]), 0.2, None)
    inner = np.zeros((h, w), bool)
    inner[6:34, 12:44] = True
    assert np.abs(k[inner] - expect[inner]).max() < 5e-3
    assert np.all(k[:, :5] == 1.0)  # no normal: projective
    assert np.all(k[38:43, 50] == 1.0)  # across the edge: projective
    assert np.all(k >= 0.2)
    fronto = distance_scale(np.full((h, w), 2.0, np.float32), Intrinsics(fx, fy, cx, cy, w, h), 0.2)
    assert np.allclose(fronto, 1.0, atol=1e-5)
