"""Ray generation, depth-guided sampling and the Gaussian bell weights."""

import torch

from nis_slam_core.geometry import Intrinsics
from nis_slam_core.render import bell_weights, pixel_rays, sample_depths


def _pose(yaw: float, t) -> torch.Tensor:
    c, s = torch.cos(torch.tensor(yaw)), torch.sin(torch.tensor(yaw))
    p = torch.eye(4)
    p[:3, :3] = torch.tensor([[c, 0, s], [0, 1, 0], [-s, 0, c]])
    p[:3, 3] = torch.tensor(t)
    return p


def test_pixel_rays_project_back():
    fx, fy, cx, cy = 500.0, 480.0, 320.0, 240.0
    c2w = _pose(0.3, [1.0, -2.0, 0.5])
    u = torch.tensor([0.0, 320.0, 639.0])
    v = torch.tensor([0.0, 240.0, 479.0])
    rays = pixel_rays(c2w, u, v, Intrinsics(fx, fy, cx, cy, 640, 480))
    z = torch.tensor([0.7, 1.5, 3.0])
    world = rays.origins + z[:, None] * rays.directions
    cam = (world - c2w[:3, 3]) @ c2w[:3, :3]
    assert torch.allclose(cam[:, 2], z, atol=1e-5)
    assert torch.allclose(fx * cam[:, 0] / cam[:, 2] + cx, u, atol=1e-3)
    assert torch.allclose(fy * cam[:, 1] / cam[:, 2] + cy, v, atol=1e-3)
    # per-ray poses give the same rays
    batched = pixel_rays(c2w.expand(3, 4, 4), u, v, Intrinsics(fx, fy, cx, cy, 640, 480))
    assert torch.allclose(batched.directions, rays.directions) and torch.allclose(batched.origins, rays.origins)


def test_sample_depths_guided_by_depth():
    g = torch.Generator().manual_seed(0)
    depth = torch.tensor([1.0, 2.5, 0.0])
    z = sample_depths(depth, 16, 8, near=0.1, far=4.0, surface_range=0.05, generator=g)
    assert z.shape == (3, 24)
    assert torch.all(z[:, 1:] >= z[:, :-1])
    assert torch.all((z >= 0.1) & (z <= 4.05))
    for i, d in enumerate([1.0, 2.5]):
        assert ((z[i] - d).abs() <= 0.05).sum() >= 8  # the M_f near-surface samples
    # stratified: one uniform sample per bin
    zu = sample_depths(depth, 16, 0, 0.1, 4.0, 0.05, generator=g)
    bins = ((zu - 0.1) / (3.9 / 16)).floor()
    assert torch.equal(bins, torch.arange(16.0).expand(3, -1))



def test_sample_depths_inner_range_splits_the_surface_samples():
    g = torch.Generator().manual_seed(0)
    depth = torch.full((2000,), 2.0)
    z = sample_depths(depth, 0, 8, near=0.1, far=4.0, surface_range=0.05, generator=g, inner_range=0.01)
    off = (z - 2.0).abs()
    assert torch.all(off <= 0.05)
    # half of the 8 samples per ray within +- 1 cm, the other half spread over +- 5 cm
    # (of which a fifth land within 1 cm too)
    inner = (off <= 0.01).sum(1).float()
    assert torch.all(inner >= 4)
    assert abs(float(inner.mean()) - (4 + 4 * 0.2)) < 0.1
    assert float(off.max()) > 0.045

def test_bell_weights_render_the_first_surface():
    tr, delta = 0.05, 0.01
    z = torch.linspace(0.5, 3.0, 400)[None]
    wall = 1.2
    sdf = ((wall - z) / tr).clamp(-1, 1)  # truncated SDF of a wall at 1.2 m
    w = bell_weights(sdf, z, tr, delta)
    assert torch.allclose(w.sum(), torch.tensor(1.0), atol=1e-5)
    assert abs(float((w * z).sum()) - wall) < 1e-3
    # a second wall behind the first (sdf positive again after 2.0 m) gets no weight
    sdf2 = torch.where(z > 2.0, ((2.5 - z) / tr).clamp(-1, 1), sdf)
    w2 = bell_weights(sdf2, z, tr, delta)
    assert float(w2[z > 2.0].sum()) == 0.0
    assert abs(float((w2 * z).sum()) - wall) < 1e-3
    # a wider bell still centres on the surface (the coarse stage of progressive tracking)
    w3 = bell_weights(sdf, z, tr, 0.04)
    assert abs(float((w3 * z).sum()) - wall) < 5e-3


def test_semantic_rendering_does_not_move_the_geometry():
    from nis_slam_core.config import config_from_dict
    from nis_slam_core.model import ImplicitMap
    from nis_slam_core.render import Rays, render_rays

    cfg = config_from_dict({"encoding": {"log2_hashmap_size": 10}})
    model = ImplicitMap(cfg, [[-2, -2, -2], [2, 2, 2]], n_classes=3)
    rays = Rays(torch.zeros(8, 3), torch.tensor([[0.0, 0.0, 1.0]]).expand(8, 3))
    z = sample_depths(torch.full((8,), 1.0), 8, 4, 0.1, 3.0, 0.05, generator=torch.Generator().manual_seed(0))
    res = render_rays(model, rays, z, delta=0.02)
    res.sem_prob.log().sum().backward()
    for part in (model.geo, model.grid):
        assert all(p.grad is None or torch.count_nonzero(p.grad) == 0 for p in part.parameters())
    assert any(p.grad is not None and torch.count_nonzero(p.grad) > 0 for p in model.semantic.parameters())


def test_sample_depths_uniform_to_depth_stops_behind_the_band():
    g = torch.Generator().manual_seed(0)
    depth = torch.tensor([1.0, 2.5, 0.0, 0.05])
    z = sample_depths(depth, 16, 8, near=0.1, far=4.0, surface_range=0.05, generator=g, uniform_to_depth=True)
    assert z.shape == (4, 24) and torch.all(z[:, 1:] >= z[:, :-1])
    assert torch.all(z[:2] <= depth[:2, None] + 0.05)  # nothing behind the band
    assert float(z[1].min()) < 0.3  # the stratified samples still start at near
    assert float(z[2].max()) > 3.5  # no depth: [near, far] as before
    assert torch.all(z[3] <= 0.1 + 1e-6)  # a depth in front of near: the span collapses onto near
    # stratified over [near, depth + range]: one sample per bin
    zu = sample_depths(depth[:2], 16, 0, 0.1, 4.0, 0.05, generator=g, uniform_to_depth=True)
    span = (depth[:2] + 0.05 - 0.1)[:, None]
    bins = ((zu - 0.1) / (span / 16)).floor()
    assert torch.equal(bins, torch.arange(16.0).expand(2, -1))
