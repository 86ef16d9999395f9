"""Cube hash-grid encoding: cell geometry, reference vs compiled kernels, gradients."""

import pytest
import torch

from nis_slam_core.encoding import HashGridEncoding
from nis_slam_core.encoding._build import build
from nis_slam_core.encoding._kernels import load_extension
from nis_slam_core.encoding.hashgrid import grid_cell
from nis_slam_core.encoding.levels import hash_gather


@pytest.fixture(scope="module")
def compiled():
    """Build the kernels if needed (idempotent, instant when up to date) and load them."""
    build()
    assert load_extension() is not None, "run python -m nis_slam_core.encoding._build"
    return "compiled"


def random_table(enc: HashGridEncoding, seed: int = 1) -> None:
    gen = torch.Generator().manual_seed(seed)
    with torch.no_grad():
        enc.table.copy_(torch.rand(enc.table.shape, generator=gen) * 2 - 1)


def test_cell_corners_and_trilinear_weights():
    enc = HashGridEncoding(finest_scale=0.02, backend="reference")
    gen = torch.Generator().manual_seed(0)
    x = (torch.rand(300, 3, generator=gen, dtype=torch.float64) - 0.5) * 6
    scale, shift = enc.level_scale.double(), enc.shift.double()
    keys, w = grid_cell(x, scale, shift)
    torch.testing.assert_close(w.sum(-1), torch.ones_like(w[..., 0]))
    assert w.min() >= 0
    u = x[:, None, :] * scale + shift
    torch.testing.assert_close((w[..., None] * keys.double()).sum(-2), u)  # reproduces u
    # Corner spacing in metres is the level's scale: 2 cm at the finest level.
    corners = (keys[:, -1].double() - shift[-1]) / scale[-1]
    step = torch.tensor([0.02, 0.0, 0.0], dtype=torch.float64).expand(300, 3)
    torch.testing.assert_close(corners[:, 1] - corners[:, 0], step)
    assert enc.scales[-1] == pytest.approx(0.02) and enc.scales[0] == pytest.approx(1.0)


@pytest.mark.parametrize("zero_shift", [False, True])
def test_compiled_matches_reference_values_and_gradients(compiled, zero_shift):
    enc = HashGridEncoding(backend=compiled)
    random_table(enc)
    if zero_shift:  # grid planes then pass through the origin: points on faces and corners
        enc.shift.zero_()
    gen = torch.Generator().manual_seed(5)
    t = torch.linspace(-1, 1, 41)
    z = torch.zeros_like(t)
    special = torch.cat([torch.stack([t, z, z], -1), torch.stack([t, t, t], -1), torch.zeros(1, 3)])
    x = torch.cat([(torch.rand(3000, 3, generator=gen) * 2 - 1) * 3, special]).requires_grad_()
    out = enc(x)
    ref = enc.reference(x)
    torch.testing.assert_close(out, ref, rtol=1e-5, atol=1e-5)
    g = torch.randn(out.shape, generator=gen)
    gx, gt = torch.autograd.grad(out, (x, enc.table), g)
    rx, rt = torch.autograd.grad(ref, (x, enc.table), g)
    torch.testing.assert_close(gt, rt, rtol=1e-5, atol=1e-5)
    torch.testing.assert_close(gx, rx, rtol=1e-4, atol=1e-3 * rx.abs().max().item())
    (gx_only,) = torch.autograd.grad(enc(x), (x,), g)
    torch.testing.assert_close(gx_only, rx, rtol=1e-4, atol=1e-3 * rx.abs().max().item())


def test_gradcheck_float64_reference():
    enc = HashGridEncoding(n_levels=4, log2_hashmap_size=4, finest_scale=0.05)
    x = torch.rand(6, 3, generator=torch.Generator().manual_seed(8), dtype=torch.float64) - 0.5
    table = (torch.rand(enc.table.shape, dtype=torch.float64) * 2 - 1).requires_grad_()
    scale, shift = enc.level_scale.double(), enc.shift.double()
    assert torch.autograd.gradcheck(
        lambda p, t: hash_gather(*grid_cell(p, scale, shift), t, enc.table_sizes),
        (x.requires_grad_(), table),
        eps=1e-7,
        atol=1e-5,
    )


def test_continuity_and_resolution(compiled):
    enc = HashGridEncoding(backend=compiled)
    random_table(enc)
    gen = torch.Generator().manual_seed(9)
    x = torch.rand(2000, 3, generator=gen) * 2 - 1
    step = torch.nn.functional.normalize(torch.randn(2000, 3, generator=gen), dim=-1)
    assert (enc(x + 1e-4 * step) - enc(x)).abs().max() < 0.05
    assert (enc(x + 5e-2 * step) - enc(x)).abs().amax(-1).min() > 0.1


def test_parameters_buffers_and_inputs(compiled):
    enc = HashGridEncoding(n_levels=8, n_features=4, log2_hashmap_size=12, backend=compiled)
    assert enc.out_dim == 32 and [n for n, _ in enc.named_parameters()] == ["table"]
    assert set(enc.state_dict()) == {"table", "shift"}
    random_table(enc)
    x = torch.rand(40, 3, generator=torch.Generator().manual_seed(2))
    expected = enc.reference(x)
    torch.testing.assert_close(enc(x), expected, rtol=1e-5, atol=1e-5)  # F = 4 kernel
    torch.testing.assert_close(enc(x.reshape(4, 10, 3)).reshape(40, -1), enc(x))
    torch.testing.assert_close(enc.double()(x.double()).float(), expected, rtol=1e-5, atol=1e-5)
    bad = x.clone()
    bad[0] = float("nan")
    torch.testing.assert_close(enc.float()(bad)[1:], expected[1:], rtol=1e-5, atol=1e-5)
    with pytest.raises(ValueError):
        enc(torch.zeros(3, 4))
