"""Multi-resolution cube (trilinear) hash-grid encoding of 3-D points (Instant-NGP style).

The paper's ablation "cube instead of lattice": same interface and level layout as
:class:`~nis_slam_core.encoding.permutohedral.PermutohedralEncoding`, but each level is an
axis-aligned cubic grid whose 8 cell corners are blended trilinearly.

Geometry of a level with scale ``s`` (metres): the point is mapped to ``u = x / s + shift``,
so ``s`` is the cube edge, i.e. the spacing of neighbouring grid vertices along each axis
(1 / s^3 vertices per cubic metre; the lattice encoding with the same ``s`` has 1.30 / s^3).
``shift`` [L, 3] is a seeded per-level offset buffer in cell units (uniform in [0, 1)).
Every level hashes its corners into T = 2^log2_hashmap_size entries of the one parameter
``table`` [L, T, F] (unbounded grid, so no dense indexing of coarse levels).
"""

from __future__ import annotations

import torch
from torch import nn

from nis_slam_core.encoding._kernels import kernel_applies, load_extension, resolve_backend
from nis_slam_core.encoding.permutohedral import check_points, level_scales, spatial_hash

_MAX_LOG2_TABLE = 24


def grid_cell(
    x: torch.Tensor, scale: torch.Tensor, shift: torch.Tensor
) -> tuple[torch.Tensor, torch.Tensor]:
    """Enclosing grid cell of each point at each level.

    x: [N, 3] metres; scale: [L, 3] (1 / cell size per axis); shift: [L, 3] (cell units).
    Returns corner keys [N, L, 8, 3] int64 (corner k has offsets (k&1, k>>1&1, k>>2&1)) and
    trilinear weights [N, L, 8] (sum 1, differentiable in x). Mirrors ``csrc/hashgrid.cpp``.
    """
    u = x[:, None, :] * scale + shift  # [N, L, 3]
    base = torch.floor(u)
    t = u - base  # gradient flows through u only
    k = torch.arange(8, device=x.device)
    bits = torch.stack([k & 1, (k >> 1) & 1, (k >> 2) & 1], dim=-1)  # [8, 3]
    keys = base.detach().long()[..., None, :] + bits  # [N, L, 8, 3]
    bitf = bits.to(t.dtype)
    w3 = bitf * t[..., None, :] + (1 - bitf) * (1.0 - t[..., None, :])  # [N, L, 8, 3]
    weights = w3[..., 0] * w3[..., 1] * w3[..., 2]
    return keys, weights


def hashgrid_reference(
    x: torch.Tensor, table: torch.Tensor, scale: torch.Tensor, shift: torch.Tensor
) -> torch.Tensor:
    """Pure-PyTorch encoding (any device/dtype; autograd to x and table). x [N,3] -> [N, L*F]."""
    n_levels, size, n_features = table.shape
    keys, weights = grid_cell(x, scale.to(x.dtype), shift.to(x.dtype))
    idx = spatial_hash(keys, size.bit_length() - 1)  # [N, L, 8]
    idx = idx + size * torch.arange(n_levels, device=x.device)[:, None]
    feats = table.reshape(n_levels * size, n_features).index_select(0, idx.reshape(-1))
    feats = feats.reshape(*idx.shape, n_features)
    out = (weights.to(table.dtype)[..., None] * feats).sum(-2)
    return out.reshape(x.shape[0], n_levels * n_features)


class _HashGridFunction(torch.autograd.Function):
    """Compiled forward; backward to the table (level-parallel scatter) and to the points."""

    @staticmethod
    def forward(ctx, x, table, scale, shift):
        ctx.save_for_backward(x, table, scale, shift)
        return load_extension().hashgrid_forward(x, table, scale, shift)

    @staticmethod
    def backward(ctx, grad_out):
        x, table, scale, shift = ctx.saved_tensors
        need_x, need_table = ctx.needs_input_grad[0], ctx.needs_input_grad[1]
        gx, gt = load_extension().hashgrid_backward(
            grad_out, x, table, scale, shift, need_x, need_table
        )
        return gx, gt, None, None


class HashGridEncoding(nn.Module):
    """Multi-resolution cube hash-grid encoding: [..., 3] metres -> [..., L*F].

    Args as :class:`PermutohedralEncoding`, except that ``finest_scale`` / ``coarsest_scale``
    are the cube edge lengths (metres) of the finest / coarsest level.

    Attributes: ``out_dim`` = L*F; ``scales`` (metres per level, coarsest first); ``backend``
    (the resolved name). Parameter ``table`` [L, T, F] (uniform +-1e-4); buffer ``shift``
    [L, 3] (saved in the state_dict, not trained). Expects |x| / finest_scale < 10^7;
    non-finite input yields a non-finite or meaningless row for that point (never an error or
    out-of-range access): masking invalid points is the caller's job.
    """

    def __init__(
        self,
        n_levels: int = 16,
        n_features: int = 2,
        log2_hashmap_size: int = 16,
        finest_scale: float = 0.02,
        coarsest_scale: float = 1.0,
        seed: int = 0,
        backend: str = "auto",
    ) -> None:
        super().__init__()
        if not 1 <= log2_hashmap_size <= _MAX_LOG2_TABLE:
            raise ValueError(f"log2_hashmap_size must be in [1, 24], got {log2_hashmap_size}")
        if n_features < 1:
            raise ValueError(f"n_features must be >= 1, got {n_features}")
        self.scales = level_scales(n_levels, finest_scale, coarsest_scale)
        self.n_levels = n_levels
        self.n_features = n_features
        self.out_dim = n_levels * n_features
        self.backend = resolve_backend(backend)
        gen = torch.Generator().manual_seed(seed)
        table = torch.rand(n_levels, 1 << log2_hashmap_size, n_features, generator=gen) * 2 - 1
        self.table = nn.Parameter(table * 1e-4)
        self.register_buffer("shift", torch.rand(n_levels, 3, generator=gen))
        inv = torch.tensor([[1.0 / s] * 3 for s in self.scales], dtype=torch.float64)
        self.register_buffer("grid_scale", inv.to(torch.float32), persistent=False)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        """x: [..., 3] float (metres, world frame) -> features [..., L*F], level-major."""
        check_points(x)
        pts = x.reshape(-1, 3)
        if self.backend == "compiled" and kernel_applies(pts, self.table):
            out = _HashGridFunction.apply(pts.contiguous(), self.table, self.grid_scale, self.shift)
        else:
            out = hashgrid_reference(pts, self.table, self.grid_scale, self.shift)
        return out.reshape(*x.shape[:-1], self.out_dim)
