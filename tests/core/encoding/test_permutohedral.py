"""Permutohedral-lattice encoding: lattice geometry, reference vs compiled kernels, gradients."""

import math

import pytest
import torch

from nis_slam_core.encoding import PermutohedralEncoding
from nis_slam_core.encoding._build import build
from nis_slam_core.encoding._kernels import load_extension, resolve_backend
from nis_slam_core.encoding.levels import hash_gather
from nis_slam_core.encoding.permutohedral import (
    lattice_scale_factors,
    lattice_simplex,
)

# Elevation e = M c of the scaled point c = x * level_scale + shift onto the plane sum(e) = 0
# (orthogonal columns of squared norms 2, 6, 12; level_scale holds the normalisation).
ELEVATE = torch.tensor(
    [[1.0, 1.0, 1.0], [-1.0, 1.0, 1.0], [0.0, -2.0, 1.0], [0.0, 0.0, -3.0]], dtype=torch.float64
)
COL_NORM2 = torch.tensor([2.0, 6.0, 12.0], dtype=torch.float64)


def to_world(v4: torch.Tensor, enc: PermutohedralEncoding, level: int) -> torch.Tensor:
    """Points e on the plane [..., 4] (lattice coordinates) -> world metres [..., 3]."""
    c = (v4 @ ELEVATE) / COL_NORM2
    return (c - enc.shift[level].double()) / enc.level_scale[level].double()


@pytest.fixture(scope="module")
def compiled():
    """Build the kernels if needed (idempotent, instant when up to date) and load them."""
    build()
    assert load_extension() is not None, "run python -m nis_slam_core.encoding._build"
    return "compiled"


def random_table(enc: PermutohedralEncoding, seed: int = 1) -> None:
    gen = torch.Generator().manual_seed(seed)
    with torch.no_grad():
        enc.table.copy_(torch.rand(enc.table.shape, generator=gen) * 2 - 1)


def boundary_points(enc: PermutohedralEncoding) -> torch.Tensor:
    """Points on simplex vertices, edges and faces of several levels (world metres), and on
    the coordinate axes and diagonal, where residual ties decide the simplex."""
    gen = torch.Generator().manual_seed(7)
    seeds = torch.rand(16, 3, generator=gen, dtype=torch.float64) * 2 - 1
    pts = []
    for level in (0, 7, enc.n_levels - 1):
        keys, _ = lattice_simplex(seeds, enc.level_scale.double(), enc.shift.double())
        v = keys[:, level].double()  # [N, 4, 3]
        v4 = torch.cat([v, -v.sum(-1, keepdim=True)], dim=-1)  # on the plane
        for combo in (v4[:, 0], (v4[:, 0] + v4[:, 1]) / 2, (v4[:, 1] + v4[:, 2] + v4[:, 3]) / 3):
            pts.append(to_world(combo, enc, level))
    t = torch.linspace(-1.5, 1.5, 31, dtype=torch.float64)
    z = torch.zeros_like(t)
    pts += [torch.stack([t, z, z], -1), torch.stack([z, t, z], -1), torch.stack([t, t, t], -1)]
    return torch.cat(pts).float()


def test_finest_level_vertex_spacing_is_the_finest_scale():
    enc = PermutohedralEncoding(finest_scale=0.02, backend="reference")
    x = torch.rand(200, 3, generator=torch.Generator().manual_seed(0), dtype=torch.float64)
    keys, _ = lattice_simplex(x, enc.level_scale.double(), enc.shift.double())
    level = enc.n_levels - 1
    v = keys[:, level].double()
    v4 = torch.cat([v, -v.sum(-1, keepdim=True)], dim=-1)
    world = to_world(v4, enc, level)
    d = torch.cdist(world, world)  # [N, 4, 4] edge lengths of each tetrahedron
    edges = d[:, torch.triu_indices(4, 4, 1)[0], torch.triu_indices(4, 4, 1)[1]]
    edges = edges.sort(-1).values
    # 4 edges of s = 2 cm and 2 opposite edges of 2 s / sqrt(3) = 2.31 cm.
    torch.testing.assert_close(edges[:, :4], torch.full_like(edges[:, :4], 0.02), rtol=1e-5, atol=0)
    torch.testing.assert_close(
        edges[:, 4:], torch.full_like(edges[:, 4:], 0.04 / math.sqrt(3.0)), rtol=1e-5, atol=0
    )
    # Volume 2 s^3 / (9 sqrt 3); every point within the longest edge of its vertices.
    volume = torch.linalg.det(world[:, 1:] - world[:, :1]).abs() / 6
    torch.testing.assert_close(volume, torch.full_like(volume, 2 * 0.02**3 / (9 * math.sqrt(3))))
    assert (world - x[:, None]).norm(dim=-1).max() <= 0.04 / math.sqrt(3) * (1 + 1e-9)
    assert enc.scales[-1] == pytest.approx(0.02) and enc.scales[0] == pytest.approx(1.0)
    ratios = torch.tensor(enc.scales[1:]) / torch.tensor(enc.scales[:-1])
    torch.testing.assert_close(ratios, torch.full_like(ratios, 0.02 ** (1 / 15)))


def test_points_5cm_apart_get_different_finest_vertices():
    enc = PermutohedralEncoding(backend="reference")
    gen = torch.Generator().manual_seed(3)
    x = torch.rand(500, 3, generator=gen) * 4 - 2
    direction = torch.nn.functional.normalize(torch.randn(500, 3, generator=gen), dim=-1)
    keys_a, _ = lattice_simplex(x, enc.level_scale, enc.shift)
    keys_b, _ = lattice_simplex(x + 0.05 * direction, enc.level_scale, enc.shift)
    fine_a, fine_b = keys_a[:, -1], keys_b[:, -1]  # [N, 4, 3]
    shared = (fine_a[:, :, None, :] == fine_b[:, None, :, :]).all(-1).any(-1).sum(-1)
    assert int(shared.max()) == 0  # no vertex in common at all
    # (A shared vertex would be within the longest edge, 2.31 cm, of both: impossible at 5 cm.)
    coarse_shared = (keys_a[:, 0][:, :, None] == keys_b[:, 0][:, None]).all(-1).any(-1).any(-1)
    assert coarse_shared.float().mean() > 0.95  # while the 1 m level keeps nearly all vertices


def test_simplex_contains_point_and_weights_are_barycentric():
    enc = PermutohedralEncoding(backend="reference")
    gen = torch.Generator().manual_seed(4)
    x = (torch.rand(300, 3, generator=gen, dtype=torch.float64) * 2 - 1) * 5
    scale, shift = enc.level_scale.double(), enc.shift.double()
    keys, w = lattice_simplex(x, scale, shift)
    torch.testing.assert_close(w.sum(-1), torch.ones_like(w[..., 0]))
    assert w.min() >= -1e-9 and w.max() <= 1 + 1e-9
    v4 = torch.cat([keys, -keys.sum(-1, keepdim=True)], dim=-1).double()  # [N, L, 4, 4]
    rem = v4 % 4
    assert torch.all(rem == rem[..., :1])  # every vertex is a lattice point
    torch.testing.assert_close(rem[..., 0], torch.arange(4.0, dtype=torch.float64).expand_as(w))
    elevated = (x[:, None, :] * scale + shift) @ ELEVATE.T  # [N, L, 4]
    torch.testing.assert_close(elevated.sum(-1), torch.zeros_like(w[..., 0]), rtol=0, atol=1e-9)
    torch.testing.assert_close((w[..., None] * v4).sum(-2), elevated, rtol=0, atol=1e-9)


@pytest.mark.parametrize("zero_shift", [False, True])
def test_compiled_matches_reference_values_and_gradients(compiled, zero_shift):
    enc = PermutohedralEncoding(backend=compiled)
    random_table(enc)
    if zero_shift:  # the origin is then a vertex of every level, the axes lie on faces
        enc.shift.zero_()
    gen = torch.Generator().manual_seed(5)
    x = torch.cat([(torch.rand(3000, 3, generator=gen) * 2 - 1) * 3, boundary_points(enc)])
    x.requires_grad_(True)
    out = enc(x)
    ref = enc.reference(x)
    assert out.is_contiguous() and out.shape == (x.shape[0], 32)
    torch.testing.assert_close(out, ref, rtol=1e-5, atol=1e-5)
    g = torch.randn(out.shape, generator=gen)
    gx, gt = torch.autograd.grad(out, (x, enc.table), g)
    rx, rt = torch.autograd.grad(ref, (x, enc.table), g)
    torch.testing.assert_close(gt, rt, rtol=1e-5, atol=1e-5)
    torch.testing.assert_close(gx, rx, rtol=1e-4, atol=1e-3 * rx.abs().max().item())
    # Position-only (tracking: frozen map) and table-only (mapping) backward passes.
    (gx_only,) = torch.autograd.grad(enc(x), (x,), g)
    torch.testing.assert_close(gx_only, rx, rtol=1e-4, atol=1e-3 * rx.abs().max().item())
    (gt_only,) = torch.autograd.grad(enc(x.detach()), (enc.table,), g)
    torch.testing.assert_close(gt_only, rt, rtol=1e-5, atol=1e-5)
    # Through a concatenation (as the decoders consume it): the kernel gets strided rows.
    cat = torch.cat([torch.sin(x), enc(x)], -1)
    cat_grads = torch.autograd.grad(cat.square().sum(), (x, enc.table))
    ref = enc.reference(x)
    cat = torch.cat([torch.sin(x), ref], -1)
    ref_grads = torch.autograd.grad(cat.square().sum(), (x, enc.table))
    torch.testing.assert_close(cat_grads[1], ref_grads[1], rtol=1e-5, atol=1e-5)
    scale = ref_grads[0].abs().max().item()
    torch.testing.assert_close(cat_grads[0], ref_grads[0], rtol=1e-4, atol=1e-3 * scale)


def test_compiled_is_deterministic_and_thread_count_independent(compiled):
    enc = PermutohedralEncoding(backend=compiled)
    random_table(enc)
    x = (torch.rand(4000, 3, generator=torch.Generator().manual_seed(6)) * 2 - 1).requires_grad_()
    results = []
    threads = torch.get_num_threads()
    try:
        for n in (1, 2, 2):
            torch.set_num_threads(n)
            out = enc(x)
            results.append((out.detach(), *torch.autograd.grad(out.square().sum(), (x, enc.table))))
    finally:
        torch.set_num_threads(threads)
    for a, b in zip(results[1], results[2]):
        assert torch.equal(a, b)  # same thread count: bitwise identical
    assert torch.equal(results[0][0], results[1][0]) and torch.equal(results[0][2], results[1][2])
    torch.testing.assert_close(results[0][1], results[1][1], rtol=1e-5, atol=1e-4)


def test_compiled_backward_over_several_point_blocks(compiled):
    """More points than one backward block (65536) and an empty batch."""
    enc = PermutohedralEncoding(n_levels=3, log2_hashmap_size=10, backend=compiled)
    random_table(enc)
    gen = torch.Generator().manual_seed(12)
    x = (torch.rand(65536 + 300, 3, generator=gen) * 2 - 1).requires_grad_()
    g = torch.randn(x.shape[0], enc.out_dim, generator=gen)
    gx, gt = torch.autograd.grad(enc(x), (x, enc.table), g)
    ref = enc.reference(x)
    rx, rt = torch.autograd.grad(ref, (x, enc.table), g)
    torch.testing.assert_close(gt, rt, rtol=1e-4, atol=1e-3)
    torch.testing.assert_close(gx, rx, rtol=1e-4, atol=1e-3 * rx.abs().max().item())
    empty = torch.zeros(0, 3, requires_grad=True)
    out = enc(empty)
    assert out.shape == (0, enc.out_dim)
    ge, gte = torch.autograd.grad(out.sum(), (empty, enc.table))
    assert ge.shape == (0, 3) and not gte.any()


def test_gradcheck_float64_reference():
    enc = PermutohedralEncoding(n_levels=4, log2_hashmap_size=4, finest_scale=0.05)
    x = (torch.rand(6, 3, generator=torch.Generator().manual_seed(8), dtype=torch.float64) - 0.5)
    table = (torch.rand(enc.table.shape, dtype=torch.float64) * 2 - 1).requires_grad_()
    scale, shift = enc.level_scale.double(), enc.shift.double()
    assert torch.autograd.gradcheck(
        lambda p, t: hash_gather(*lattice_simplex(p, scale, shift), t, enc.table_sizes),
        (x.requires_grad_(), table),
        eps=1e-7,
        atol=1e-5,
    )


def test_small_displacement_gives_small_change(compiled):
    enc = PermutohedralEncoding(backend=compiled)
    random_table(enc)
    gen = torch.Generator().manual_seed(9)
    x = torch.rand(2000, 3, generator=gen) * 2 - 1
    step = torch.nn.functional.normalize(torch.randn(2000, 3, generator=gen), dim=-1)
    near = (enc(x + 1e-4 * step) - enc(x)).abs().max()
    far = (enc(x + 5e-2 * step) - enc(x)).abs().amax(-1)
    assert near < 0.05  # |d feature / dx| <~ 2 sqrt(3) / 2 cm at the finest level: 0.02 per 0.1 mm
    assert far.min() > 0.1


def test_float64_meta_and_batched_inputs_use_the_reference(compiled):
    enc = PermutohedralEncoding(backend=compiled)
    random_table(enc)
    x = torch.rand(50, 3, generator=torch.Generator().manual_seed(10)) * 2 - 1
    expected = enc.reference(x)
    enc64 = PermutohedralEncoding(backend=compiled).double()
    enc64.load_state_dict(enc.state_dict())
    torch.testing.assert_close(enc64(x.double()).float(), expected, rtol=1e-5, atol=1e-5)
    torch.testing.assert_close(enc(x.reshape(5, 10, 3)).reshape(50, -1), expected)
    on_meta = PermutohedralEncoding(backend=compiled).to("meta")
    assert on_meta(torch.zeros(7, 3, device="meta")).shape == (7, enc.out_dim)


def test_non_finite_points_do_not_crash_or_leak(compiled):
    for backend in ("reference", compiled):
        enc = PermutohedralEncoding(backend=backend)
        random_table(enc)
        x = torch.rand(64, 3, generator=torch.Generator().manual_seed(11))
        bad = x.clone()
        bad[3] = float("nan")
        bad[5, 1] = float("inf")
        bad[6, 0] = -float("inf")
        out = enc(bad)
        good = [i for i in range(64) if i not in (3, 5, 6)]
        torch.testing.assert_close(out[good], enc(x)[good])


def test_parameters_buffers_and_seeding():
    enc = PermutohedralEncoding(n_levels=16, n_features=2, log2_hashmap_size=16, seed=0)
    assert enc.out_dim == 32
    assert [name for name, _ in enc.named_parameters()] == ["table"]
    assert enc.table.shape == (16 << 16, 2) and enc.table.dtype == torch.float32
    assert enc.table_sizes == [1 << 16] * 16 and enc.offsets.tolist() == [i << 16 for i in range(17)]
    assert enc.table.abs().max() <= 1e-4
    state = enc.state_dict()
    assert set(state) == {"table", "shift"} and state["shift"].shape == (16, 3)
    again = PermutohedralEncoding(seed=0, backend="reference")
    other = PermutohedralEncoding(seed=1, backend="reference")
    assert torch.equal(again.shift, enc.shift) and torch.equal(again.table, enc.table)
    assert not torch.equal(other.shift, enc.shift)
    torch.testing.assert_close(
        lattice_scale_factors([0.02])[0],
        torch.tensor([math.sqrt(12 / 2), math.sqrt(12 / 6), 1.0]) / 0.02,
    )


def test_bad_arguments_raise():
    with pytest.raises(ValueError):
        PermutohedralEncoding(log2_hashmap_size=30)
    with pytest.raises(ValueError):
        PermutohedralEncoding(finest_scale=2.0, coarsest_scale=1.0)
    with pytest.raises(ValueError):
        resolve_backend("cuda")
    enc = PermutohedralEncoding(backend="reference")
    with pytest.raises(ValueError):
        enc(torch.zeros(4, 2))
    with pytest.raises(ValueError):
        enc(torch.zeros(4, 3, dtype=torch.int64))
