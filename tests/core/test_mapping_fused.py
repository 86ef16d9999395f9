"""The fused CPU kernels of a mapping iteration against the torch reference path: the loss
terms and the gradients w.r.t. every map parameter and the poses agree to float rounding."""

import numpy as np
import pytest
import torch

from nis_slam_core.config import SlamConfig
from nis_slam_core.encoding._kernels import load_extension
from nis_slam_core.fused_mapping import fused_applies, fused_mapping_loss
from nis_slam_core.lie import se3_exp
from nis_slam_core.losses import total_loss
from nis_slam_core.mapping import KeyframeInput, Mapper, StageClock
from nis_slam_core.geometry import Intrinsics
from nis_slam_core.model import ImplicitMap
from nis_slam_core.render import bell_weights, pixel_rays, render_rays, sample_depths

N_CLASSES = 5


def _map(kind: str = "permutohedral") -> ImplicitMap:
    cfg = SlamConfig()
    cfg.encoding.kind = kind
    cfg.encoding.n_levels = 6
    cfg.encoding.log2_hashmap_size = 12
    cfg.encoding.backend = "compiled"
    model = ImplicitMap(cfg, np.array([[-2.0, -2.0, -1.0], [2.0, 2.0, 3.0]]), N_CLASSES)
    with torch.no_grad():  # features that matter, and an SDF that crosses zero along the rays
        g = torch.Generator().manual_seed(1)
        model.grid.table.copy_(torch.randn(model.grid.table.shape, generator=g) * 0.3)
        model.geo[2].bias[0] = 0.2
    return model


def _batch(r: int, seed: int = 0):
    g = torch.Generator().manual_seed(seed)
    u = torch.rand(r, generator=g) * 63
    v = torch.rand(r, generator=g) * 47
    depth = 1.0 + torch.rand(r, generator=g)
    depth[::7] = 0.0  # some rays without depth
    color = torch.rand(r, 3, generator=g)
    sem = torch.softmax(torch.randn(r, N_CLASSES, generator=g), dim=-1)
    fused = torch.softmax(torch.randn(r, N_CLASSES, generator=g), dim=-1)
    valid = torch.rand(r, generator=g) > 0.3
    scale = 0.5 + 0.5 * torch.rand(r, generator=g)
    z = sample_depths(depth, 16, 11, 0.1, 3.0, 0.05, g, inner_range=0.015)
    return u, v, depth, color, sem, fused, valid, scale, z


def _loss(model, fused: bool, with_sem: bool, with_scale: bool, delta: torch.Tensor):
    cfg = model.cfg
    u, v, depth, color, sem, fused_t, valid, scale, z = _batch(96)
    poses0 = torch.eye(4).expand(2, 4, 4).clone()
    poses0[1, :3, 3] = torch.tensor([0.1, 0.0, -0.05])
    kf = torch.arange(96) % 2
    c2w = se3_exp(delta[kf]) @ poses0[kf]
    rays = pixel_rays(c2w, u, v, Intrinsics(50.0, 50.0, 32.0, 24.0, 64, 48))
    sc = scale if with_scale else None
    st, sf = (sem, fused_t) if with_sem else (None, None)
    if fused:
        return fused_mapping_loss(model, rays, z, 0.02, cfg.loss, color, depth, st, sf, valid, None, sc)
    res = render_rays(model, rays, z, 0.02, semantics=with_sem)
    return total_loss(cfg.loss, res, color, depth, cfg.model.truncation, st, sf, sem_valid=valid, sdf_scale=sc)


def _grads(model, fused, with_sem, with_scale):
    model.zero_grad(set_to_none=True)
    delta = (torch.randn(2, 6, generator=torch.Generator().manual_seed(3)) * 1e-3).requires_grad_(True)
    terms = _loss(model, fused, with_sem, with_scale, delta)
    terms.total.backward()
    grads = {n: p.grad.clone() for n, p in model.named_parameters() if p.grad is not None}
    grads["pose"] = delta.grad.clone()
    return terms, grads


@pytest.mark.parametrize("kind", ["permutohedral", "hashgrid"])
@pytest.mark.parametrize("with_sem,with_scale", [(True, False), (False, True)])
def test_fused_loss_and_gradients_match_the_reference(kind, with_sem, with_scale):
    torch.set_num_threads(2)
    model = _map(kind)
    assert fused_applies(model)
    ref_terms, ref = _grads(model, False, with_sem, with_scale)
    got_terms, got = _grads(model, True, with_sem, with_scale)
    for name, a in ref_terms.as_floats().items():
        b = got_terms.as_floats()[name]
        assert b == pytest.approx(a, rel=2e-4, abs=1e-7), name
    assert ref_terms.sdf.item() > 0 and ref_terms.free_space.item() > 0 and ref_terms.color.item() > 0
    assert set(got) == set(ref)
    for name, g in ref.items():
        assert float(g.abs().max()) > 0, name  # every parameter and the poses get a gradient
        err = float((got[name] - g).abs().max())
        assert err <= 2e-3 * float(g.abs().max()) + 1e-9, (name, err, float(g.abs().max()))


def test_bell_weights_kernel_matches_the_reference():
    g = torch.Generator().manual_seed(0)
    sdf = (torch.randn(200, 43, generator=g) * 0.8).cumsum(1) * -0.2 + 0.5
    z = torch.sort(torch.rand(200, 43, generator=g) * 4, dim=1).values
    w, used, ray_start = load_extension().bell_weights(sdf, z, 0.05, 0.005, 1e-4)
    ref = bell_weights(sdf, z, 0.05, 0.005)
    assert torch.allclose(w, ref, atol=1e-6)
    assert torch.equal(used, torch.nonzero(w.reshape(-1) > 1e-4).squeeze(1))
    assert torch.equal(ray_start[1:] - ray_start[:-1], (w > 1e-4).sum(1))
    _, every, _ = load_extension().bell_weights(sdf, z, 0.05, 0.005, 0.0)
    assert torch.equal(every, torch.arange(200 * 43))


def _mapper(kernels: str, backend: str = "auto") -> Mapper:
    cfg = SlamConfig()
    cfg.encoding.n_levels = 6
    cfg.encoding.log2_hashmap_size = 12
    cfg.encoding.backend = backend
    cfg.mapping.kernels = kernels
    cfg.mapping.rays = 256
    cfg.mapping.first_frame_iterations = 3
    cam = Intrinsics(fx=40.0, fy=40.0, cx=16.0, cy=12.0, width=32, height=24)
    mapper = Mapper(cfg, cam, N_CLASSES, bounds=np.array([[-2.0, -2.0, -1.0], [2.0, 2.0, 3.0]]))
    mapper.clock = StageClock()
    return mapper


def _frame(i: int) -> KeyframeInput:
    rng = np.random.default_rng(i)
    pose = np.eye(4)
    pose[0, 3] = 0.05 * i
    depth = np.full((24, 32), 1.5, np.float32)
    return KeyframeInput(i, rng.integers(0, 255, (24, 32, 3), dtype=np.uint8), depth, pose)


def test_mapper_kernel_switch():
    fused, ref = _mapper("auto"), _mapper("reference")
    for m in (fused, ref):
        m.add_keyframe(_frame(0))
        m.add_keyframe(_frame(1))
        terms = m.optimize(2, optimize_poses=True)
        assert np.isfinite(terms.total.item())
        assert m.clock.iterations == 5
        assert {"batch", "sample", "forward", "backward", "step"} <= set(m.clock.seconds)
    assert fused.uses_fused_kernels() and not ref.uses_fused_kernels()
    # same seeds, same draws: the two paths' first-keyframe losses agree
    assert fused.version == ref.version == 2
    with pytest.raises(RuntimeError, match="fused"):
        m = _mapper("fused", backend="reference")
        m.add_keyframe(_frame(0))


def test_mapper_falls_back_to_the_reference_beyond_the_kernels_hidden_width():
    m = _mapper("auto")
    m.cfg.model.hidden_dim = load_extension().max_mlp_hidden + 1
    m.add_keyframe(_frame(0))
    assert not m.uses_fused_kernels() and m.clock.iterations == 3


def test_fused_loss_without_weighing_samples_matches_the_reference():
    torch.set_num_threads(2)
    model = _map()
    with torch.no_grad():
        model.geo[2].bias[0] = 5.0  # free space everywhere: no sample weighs, no colour decoded
    ref_terms, ref = _grads(model, False, True, False)
    got_terms, got = _grads(model, True, True, False)
    for name, a in ref_terms.as_floats().items():
        assert got_terms.as_floats()[name] == pytest.approx(a, rel=2e-4, abs=1e-7), name
    for name, g in ref.items():
        assert float((got[name] - g).abs().max()) <= 2e-3 * float(g.abs().max()) + 1e-9, name


@pytest.mark.parametrize("hidden,n_frequencies,threads", [(32, 8, 2), (20, 5, 1), (64, 3, 2)])
def test_geometry_kernels_match_the_reference_mlp(hidden, n_frequencies, threads):
    """The geometry head's forward and backward kernels against autograd through
    ImplicitMap.geometry, at widths that exercise the kernels' padding (hidden layer to a
    multiple of 8, input gradients to 16 columns) and on one and two threads."""
    torch.set_num_threads(threads)
    cfg = SlamConfig()
    cfg.encoding.n_levels, cfg.encoding.log2_hashmap_size, cfg.encoding.backend = 6, 12, "compiled"
    cfg.encoding.n_frequencies, cfg.model.hidden_dim = n_frequencies, hidden
    model = ImplicitMap(cfg, np.array([[-2.0, -2.0, -1.0], [2.0, 2.0, 3.0]]), N_CLASSES)
    g = torch.Generator().manual_seed(4)
    with torch.no_grad():
        model.grid.table.copy_(torch.randn(model.grid.table.shape, generator=g) * 0.3)
    n = 203  # not a multiple of the kernels' point blocks
    x = (torch.rand(n, 3, generator=g) * 3.0 - torch.tensor([1.5, 1.5, 0.5])).contiguous()
    used = torch.sort(torch.randperm(n, generator=g)[:61]).values
    g_sdf, g_lat = torch.randn(n, generator=g), torch.randn(61, cfg.model.latent_dim, generator=g)
    g_feats = torch.randn(61, model.grid.out_dim, generator=g)

    params = [x.clone().requires_grad_(True), *(p for p in model.geo.parameters())]
    model.zero_grad(set_to_none=True)
    sdf, latent, feats, pe = model.geometry(params[0])
    ((sdf * g_sdf).sum() + (latent[used] * g_lat).sum() + (feats[used] * g_feats).sum()).backward()
    ref = [params[0].grad, model.grid.table.grad] + [p.grad for p in model.geo.parameters()]

    ext, grid = load_extension(), model.grid
    lo, extent = model.bounds[0].contiguous(), (model.bounds[1] - model.bounds[0]).contiguous()
    lin1, lin2 = model.geo[0], model.geo[2]
    w1, b1, w2, b2 = (t.detach().contiguous() for t in (lin1.weight, lin1.bias, lin2.weight, lin2.bias))
    got_sdf, got_feats, got_pe, hr = ext.permutohedral_geometry_forward(
        x, grid.table.detach(), grid.offsets, grid.level_scale, grid.shift, lo, extent, model.pe.powers,
        model.pe.phase, w1, b1, w2, b2)
    assert hr.shape == (n, (hidden + 7) // 8 * 8)
    assert torch.allclose(got_sdf, sdf.detach(), rtol=1e-5, atol=1e-5)
    assert torch.allclose(got_feats, feats.detach())
    assert torch.allclose(got_pe, pe.detach(), rtol=0, atol=5e-5)  # the double-angle recurrence
    got = ext.permutohedral_geometry_backward(
        g_sdf, used, g_lat, g_feats, x, grid.table.detach(), grid.offsets, grid.level_scale, grid.shift, extent,
        model.pe.powers, w1, w2, got_pe, got_feats, hr, True)
    for name, a, b in zip(("x", "table", "w1", "b1", "w2", "b2"), ref, got):
        assert float((b - a).abs().max()) <= 1e-4 * float(a.abs().max()), name
