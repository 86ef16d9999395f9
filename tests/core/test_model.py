"""The implicit map: decoder sizes, stop-gradient, size budget, pickle-free snapshots."""

import numpy as np
import pytest
import torch

from nis_slam_core.config import SlamConfig, config_from_dict, config_to_dict
from nis_slam_core.model import ImplicitMap, class_probabilities, load_checkpoint, save_checkpoint

BOUNDS = np.array([[-3.5, -3.0, -1.5], [3.5, 3.0, 1.5]])  # a 7 x 6 x 3 m room


def _small_cfg() -> SlamConfig:
    return config_from_dict({"encoding": {"log2_hashmap_size": 12, "backend": "reference"}})


def test_shapes_and_paper_sizes():
    model = ImplicitMap(_small_cfg(), BOUNDS, n_classes=7)
    q = model.query(torch.rand(64, 3) * 2 - 1)
    assert q.sdf.shape == (64,) and q.rgb.shape == (64, 3) and q.sem_logits.shape == (64, 7)
    assert torch.all((q.rgb > 0) & (q.rgb < 1))
    assert model.geo[0].in_features == 80  # 48-d PE + 16 levels x 2 features
    assert model.geo[-1].out_features == 16  # SDF + 15-d latent
    assert model.color[0].in_features == 32 + 15 and model.semantic[0].in_features == 48 + 15


def test_semantic_loss_does_not_reach_geometry():
    model = ImplicitMap(_small_cfg(), BOUNDS, n_classes=4)
    model.query(torch.rand(128, 3)).sem_logits.sum().backward()
    assert all(p.grad is None or torch.count_nonzero(p.grad) == 0 for p in model.geo.parameters())
    assert all(p.grad is None or torch.count_nonzero(p.grad) == 0 for p in model.grid.parameters())
    assert any(p.grad is not None and torch.count_nonzero(p.grad) > 0 for p in model.semantic.parameters())
    # nor the sample positions, through which bundle adjustment would move the poses
    x = torch.rand(128, 3, requires_grad=True)
    model.query(x, color=False).sem_logits.sum().backward()
    assert x.grad is None or torch.count_nonzero(x.grad) == 0


def test_default_map_size_matches_the_paper():
    """The paper's layout, 16 levels x 2^16 entries x 2 float32 features = 8 MiB of lattice
    features plus the three small decoders: 8.03 MiB, the paper's 8.02 MB for its Replica maps.
    Scene-sized tables (the default) only shrink the coarse levels."""
    cfg = SlamConfig()
    cfg.encoding.table_sizing = "uniform"
    model = ImplicitMap(cfg, BOUNDS, n_classes=10)
    decoders = sum(p.numel() for m in (model.geo, model.color, model.semantic) for p in m.parameters())
    assert model.size_bytes() == (16 * 2**16 * 2 + decoders) * 4
    assert model.size_bytes() / 2**20 < 8.1
    scene = ImplicitMap(SlamConfig(), BOUNDS, n_classes=10)
    assert decoders * 4 < scene.size_bytes() < model.size_bytes()
    assert scene.grid.table_sizes[-1] == 2**16


def test_snapshot_round_trip_and_checkpoint(tmp_path):
    cfg = _small_cfg()
    a = ImplicitMap(cfg, BOUNDS, 5)
    with torch.no_grad():
        for p in a.parameters():
            p.add_(torch.randn_like(p) * 0.1)
    snap = a.snapshot(version=3)
    assert snap.data.dtype == np.float32 and snap.version == 3
    b = ImplicitMap(cfg, BOUNDS, 5)
    b.load_snapshot(snap)
    x = torch.rand(32, 3)
    assert torch.equal(a.query(x).sdf, b.query(x).sdf)
    path = tmp_path / "map.npz"
    save_checkpoint(path, a, snap_version=3)
    c, meta = load_checkpoint(path)
    assert meta["version"] == 3 and torch.equal(a.query(x).sem_logits, c.query(x).sem_logits)


def test_bad_snapshots_and_checkpoints(tmp_path):
    cfg = _small_cfg()
    a = ImplicitMap(cfg, BOUNDS, 5)
    snap = a.snapshot(1)
    snap.data = snap.data.copy()
    snap.data[0] = np.nan
    with pytest.raises(ValueError, match="non-finite"):
        a.load_snapshot(snap)
    with pytest.raises(ValueError, match="layout"):
        ImplicitMap(cfg, BOUNDS, 6).load_snapshot(a.snapshot(1))
    truncated = tmp_path / "truncated.npz"
    save_checkpoint(truncated, a, snap_version=1)
    truncated.write_bytes(truncated.read_bytes()[:200])
    with pytest.raises(ValueError, match="not a nis-slam map checkpoint"):
        load_checkpoint(truncated)
    bad = tmp_path / "bad.npz"
    bad.write_bytes(b"not a checkpoint")
    with pytest.raises(ValueError, match="not a nis-slam map checkpoint"):
        load_checkpoint(bad)
    with pytest.raises(FileNotFoundError):
        load_checkpoint(tmp_path / "missing.npz")
    with pytest.raises(ValueError, match="max > min"):
        ImplicitMap(cfg, BOUNDS[::-1], 5)


def test_layout_follows_the_box_and_building_leaves_the_rng_alone():
    cfg = _small_cfg()
    a = ImplicitMap(cfg, BOUNDS, 5)
    assert a.layout_matches(a.snapshot(1))
    bigger = ImplicitMap(cfg, BOUNDS * 3, 5)
    assert not bigger.layout_matches(a.snapshot(1)) and not ImplicitMap(cfg, BOUNDS, 6).layout_matches(a.snapshot(1))
    torch.manual_seed(123)
    expected = torch.rand(3)
    torch.manual_seed(123)
    ImplicitMap(cfg, BOUNDS, 5)
    assert torch.equal(torch.rand(3), expected)


@pytest.mark.parametrize("kind", ["permutohedral", "hashgrid"])
def test_compiled_sdf_gradient_matches_autograd_through_the_reference(kind):
    """The tracker's one-call SDF and position gradient (C++ encoding + PE + MLP) equals
    autograd through the pure-PyTorch map, for points inside and outside the box."""
    def make(backend):
        cfg = config_from_dict({"encoding": {"kind": kind, "log2_hashmap_size": 12, "backend": backend}})
        return ImplicitMap(cfg, BOUNDS, n_classes=3).requires_grad_(False)

    compiled, reference = make("compiled"), make("reference")
    with torch.no_grad():
        compiled.grid.table.normal_(0.0, 0.3, generator=torch.Generator().manual_seed(1))
    reference.load_state_dict(compiled.state_dict())
    x = torch.rand(700, 3, generator=torch.Generator().manual_seed(2)) * 9 - 4.5  # some outside the box
    sdf, grad = compiled.sdf_and_gradient(x)
    ref_sdf, ref_grad = reference.sdf_and_gradient(x)
    xr = x.clone().requires_grad_(True)
    (auto,) = torch.autograd.grad(reference.sdf(xr).sum(), xr)
    assert sdf.shape == (700,) and grad.shape == (700, 3)
    assert torch.equal(ref_grad, auto)
    assert torch.allclose(sdf, ref_sdf, atol=1e-5) and torch.allclose(grad, ref_grad, rtol=1e-4, atol=1e-4)
    assert float(grad.norm(dim=1).median()) > 1.0  # a rough random field: the gradient is not ~0


@pytest.mark.parametrize("backend", ["compiled", "reference"])
def test_sdf_without_gradient_is_the_sdf(backend):
    cfg = config_from_dict({"encoding": {"log2_hashmap_size": 12, "backend": backend}})
    model = ImplicitMap(cfg, BOUNDS, n_classes=3).requires_grad_(False)
    x = torch.rand(300, 3, generator=torch.Generator().manual_seed(3)) * 6 - 3
    sdf, grad = model.sdf_and_gradient(x, gradient=False)
    assert grad is None and torch.allclose(sdf, model.sdf(x), atol=1e-6)


def _rewrite_meta(src, dst, **changes):
    """A copy of checkpoint ``src`` at ``dst`` with metadata entries replaced."""
    import io
    import json

    with np.load(src) as z:
        data, bounds, meta = z["data"], z["bounds"], json.loads(z["meta"].tobytes().decode())
    meta.update(changes)
    buf = io.BytesIO()
    np.savez(buf, data=data, bounds=bounds, meta=np.frombuffer(json.dumps(meta).encode(), np.uint8))
    dst.write_bytes(buf.getvalue())
    return dst


def test_sizes_declared_by_a_checkpoint_are_capped_before_allocation(tmp_path):
    """A map.npz declaring 1e8 classes or a 2^40 hash table is refused with a clear error
    instead of allocating gigabytes."""
    a = ImplicitMap(_small_cfg(), BOUNDS, 5)
    good = tmp_path / "map.npz"
    save_checkpoint(good, a, snap_version=1)
    assert not list(tmp_path.glob(".*partial*"))  # written atomically, no temporary left
    with pytest.raises(ValueError, match=r"n_classes must be an integer in 1\.\.1024, got 100000000"):
        load_checkpoint(_rewrite_meta(good, tmp_path / "classes.npz", n_classes=100000000))
    with pytest.raises(ValueError, match=r"n_classes .* got 100000000\.0"):
        load_checkpoint(_rewrite_meta(good, tmp_path / "float.npz", n_classes=1e8))
    cfg = config_to_dict(_small_cfg())
    cfg["encoding"]["log2_hashmap_size"] = 40
    with pytest.raises(ValueError, match=r"bad checkpoint metadata .*log2_hashmap_size"):
        load_checkpoint(_rewrite_meta(good, tmp_path / "table.npz", config=cfg))
    with pytest.raises(ValueError, match="declared parameter shapes"):
        load_checkpoint(_rewrite_meta(good, tmp_path / "shapes.npz", shapes=[[10**6, 10**6]] * 3))


@pytest.mark.parametrize("n_classes", [1, 10, 16, 40])
def test_class_probabilities_are_the_softmax_with_its_gradient(n_classes):
    """Padded (under 16 classes) or not, the probabilities and their gradient are softmax's."""
    g = torch.Generator().manual_seed(n_classes)
    logits = (torch.randn(300, n_classes, generator=g) * 4).requires_grad_(True)
    weights = torch.randn(300, n_classes, generator=g)
    got = class_probabilities(logits)
    (grad_got,) = torch.autograd.grad((got * weights).sum(), logits)
    want = torch.softmax(logits, dim=-1)
    (grad_want,) = torch.autograd.grad((want * weights).sum(), logits)
    assert got.shape == (300, n_classes)
    assert torch.allclose(got, want, atol=1e-6) and torch.allclose(got.sum(-1), torch.ones(300))
    assert torch.allclose(grad_got, grad_want, atol=1e-6) and torch.isfinite(grad_got).all()
