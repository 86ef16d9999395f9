"""Multi-resolution cube (trilinear) hash-grid encoding of 3-D points (Instant-NGP style).

The paper's ablation "cube instead of lattice": same interface and level layout as
:class:`~nis_slam_core.encoding.permutohedral.PermutohedralEncoding`, but each level is an
axis-aligned cubic grid whose 8 cell corners are blended trilinearly.

Geometry of a level with scale ``s`` (metres): the point is mapped to ``u = x / s + shift``,
so ``s`` is the cube edge, i.e. the spacing of neighbouring grid vertices along each axis
(1 / s^3 vertices per cubic metre; the lattice encoding with the same ``s`` has 1.30 / s^3).
``shift`` [L, 3] is a seeded per-level offset buffer in cell units (uniform in [0, 1)).
Every level hashes its corners into its rows of the one parameter ``table`` [R, F], sized per
level as ``levels.py`` explains (unbounded grid, so no dense indexing of coarse levels).
"""

from __future__ import annotations

import math
from collections.abc import Sequence

import torch

from nis_slam_core.encoding.levels import MultiLevelHashEncoding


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


class HashGridEncoding(MultiLevelHashEncoding):
    """Multi-resolution cube hash-grid encoding: [..., 3] metres -> [..., L*F].

    Args as :class:`~nis_slam_core.encoding.permutohedral.PermutohedralEncoding`, except that
    ``finest_scale`` / ``coarsest_scale`` are the cube edge lengths (metres) of the finest /
    coarsest level. Attributes and buffers as
    :class:`~nis_slam_core.encoding.levels.MultiLevelHashEncoding`; ``level_scale`` [L, 3]
    holds 1 / cube edge. Expects |x| / finest_scale < 10^7; non-finite input yields a
    non-finite or meaningless row for that point (never an error or out-of-range access):
    masking invalid points is the caller's job.
    """

    kernel = "hashgrid"

    def __init__(
        self,
        n_levels: int = 16,
        n_features: int = 2,
        log2_hashmap_size: int = 16,
        finest_scale: float = 0.02,
        coarsest_scale: float = 1.0,
        seed: int = 0,
        backend: str = "auto",
        extent: Sequence[float] | None = None,
    ) -> None:
        super().__init__(n_levels, n_features, log2_hashmap_size, finest_scale, coarsest_scale,
                         seed, backend, extent)
        inv = torch.tensor([[1.0 / s] * 3 for s in self.scales], dtype=torch.float64)
        self.register_buffer("level_scale", inv.to(torch.float32), persistent=False)

    @staticmethod
    def level_vertices(scale: float, extent: tuple[float, float, float]) -> float:
        """Grid vertices of the cells a box touches: prod(e / s + 2)."""
        return math.prod(e / scale + 2.0 for e in extent)

    def initial_shift(self, gen: torch.Generator) -> torch.Tensor:
        return torch.rand(self.n_levels, 3, generator=gen)

    def cell(self, x: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        return grid_cell(x, self.level_scale.to(x.dtype), self.shift.to(x.dtype))
