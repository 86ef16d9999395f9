"""Per-level table sizing shared by both hash encodings, and the kernels on uneven layouts."""

import pytest
import torch

from nis_slam_core.config import config_from_dict
from nis_slam_core.encoding import HashGridEncoding, PermutohedralEncoding
from nis_slam_core.encoding._build import build
from nis_slam_core.encoding._kernels import load_extension
from nis_slam_core.encoding.levels import TABLE_HEADROOM, table_sizes
from nis_slam_core.model import ImplicitMap

ROOM = (8.0, 7.0, 4.0)  # a 7 x 6 x 3 m room with 0.5 m margins


@pytest.fixture(scope="module")
def compiled():
    build()
    assert load_extension() is not None, "run python -m nis_slam_core.encoding._build"
    return "compiled"


def test_table_sizes_round_up_and_cap():
    assert table_sizes(None, 3, 10) == [1024] * 3
    assert table_sizes([0.0, 1.0, 100.0, 1e9], 4, 12) == [1, 4, 512, 4096]
    with pytest.raises(ValueError):
        table_sizes(None, 2, 25)


@pytest.mark.parametrize("cls", [PermutohedralEncoding, HashGridEncoding])
def test_scene_sized_levels_have_room_for_their_vertices(cls):
    enc = cls(extent=ROOM, backend="reference")
    uniform = cls(backend="reference")
    assert enc.table_sizes[-1] == 1 << 16 and enc.table_sizes[0] <= 1 << 12
    assert enc.table_sizes == sorted(enc.table_sizes)
    for s, rows in zip(enc.scales, enc.table_sizes):
        assert rows == 1 << 16 or rows >= TABLE_HEADROOM * cls.level_vertices(s, ROOM)
    assert enc.table.shape == (sum(enc.table_sizes), 2) and enc.offsets[-1] == enc.table.shape[0]
    assert enc.table.numel() < 0.85 * uniform.table.numel()
    with pytest.raises(ValueError):
        cls(extent=(1.0, -2.0, 3.0))


def test_lattice_vertex_count_matches_a_brute_force_count():
    """level_vertices (1.30 / s^3 per m^3) against the distinct vertices of dense samples."""
    enc = PermutohedralEncoding(n_levels=1, finest_scale=0.25, coarsest_scale=0.25, backend="reference")
    box = (1.0, 2.0, 1.5)
    g = torch.Generator().manual_seed(3)
    x = torch.rand(400_000, 3, generator=g, dtype=torch.float64) * torch.tensor(box, dtype=torch.float64)
    keys, _ = enc.cell(x)
    found = torch.unique(keys.reshape(-1, 3), dim=0).shape[0]
    expected = PermutohedralEncoding.level_vertices(0.25, box)
    assert 0.9 * expected < found < 1.1 * expected


@pytest.mark.parametrize("cls", [PermutohedralEncoding, HashGridEncoding])
def test_compiled_equals_reference_on_an_uneven_layout(cls, compiled):
    enc = cls(n_levels=6, log2_hashmap_size=12, finest_scale=0.05, extent=(2.0, 1.0, 1.0), backend=compiled)
    assert len(set(enc.table_sizes)) > 2
    with torch.no_grad():
        enc.table.copy_(torch.rand(enc.table.shape, generator=torch.Generator().manual_seed(1)) * 2 - 1)
    x = (torch.rand(3000, 3, generator=torch.Generator().manual_seed(2)) * 2.4 - 0.2).requires_grad_()
    g = torch.randn(3000, enc.out_dim, generator=torch.Generator().manual_seed(3))
    out, ref = enc(x), enc.reference(x)
    torch.testing.assert_close(out, ref, rtol=1e-5, atol=1e-6)
    gx, gt = torch.autograd.grad(out, (x, enc.table), g)
    rx, rt = torch.autograd.grad(ref, (x, enc.table), g)
    torch.testing.assert_close(gt, rt, rtol=1e-5, atol=1e-5)
    torch.testing.assert_close(gx, rx, rtol=1e-4, atol=1e-3 * rx.abs().max().item())


def test_kernels_refuse_a_bad_layout(compiled):
    enc = PermutohedralEncoding(n_levels=2, log2_hashmap_size=4, backend=compiled)
    x = torch.zeros(4, 3)
    ext = load_extension()
    for offsets in (torch.tensor([0, 16, 31]), torch.tensor([0, 12, 32]), torch.tensor([0, 16])):
        with pytest.raises(RuntimeError):
            ext.permutohedral_forward(x, enc.table.detach(), offsets, enc.level_scale, enc.shift)


def test_paper_map_of_a_room_fits_8_mb():
    """The paper's default map (16 levels x 2 features, 2^16 entries) of a 7 x 6 x 3 m room:
    at most 8 MB of parameters with scene sizing; 8.4 MB with the uniform layout."""
    bounds = torch.tensor([[0.0, 0.0, 0.0], ROOM])
    scene = ImplicitMap(config_from_dict({"encoding": {"backend": "reference"}}), bounds, 11)
    uniform = ImplicitMap(config_from_dict({"encoding": {"backend": "reference", "table_sizing": "uniform"}}), bounds, 11)
    assert scene.size_bytes() <= 8_000_000 < uniform.size_bytes()
