"""Multi-resolution permutohedral-lattice ("tetrahedron") hash encoding of 3-D points.

The paper's representation (Sec. Tetrahedron-based Representation), as in PermutoSDF (Rosu &
Behnke 2023): per level, a point is scaled, elevated onto the plane sum(e) = 0 of R^4, where
the permutohedral lattice A*_3 tiles space with tetrahedra; the features of the 4 vertices of
the enclosing tetrahedron, looked up in a spatial hash table, are blended with the point's
barycentric weights.

Geometry of a level with scale ``s`` (metres). The point x is mapped to
``c_j = x_j sqrt(12) / (s sqrt((j+1)(j+2))) + shift_j`` and elevated by ``e = M c`` with
``M = [[1,1,1], [-1,1,1], [0,-2,1], [0,0,-3]]`` (Adams et al. 2010). M's columns are
orthogonal with norms sqrt(2), sqrt(6), sqrt(12), so x -> e is an isometry scaled by
``sqrt(12) / s`` onto the plane sum(e) = 0 (PermutoSDF's elevation with inverse std 1). The
lattice is {points of the plane whose coordinates are all congruent mod 4}; its shortest
vectors have length sqrt(12), so in metres:

- ``s`` is the nearest-neighbour vertex spacing. A*_3 is the body-centred cubic lattice with
  cube side ``2 s / sqrt(3) = 1.155 s`` and ``3 sqrt(3) / 4 / s^3 = 1.30 / s^3`` vertices per
  cubic metre.
- Each tetrahedron (a tetragonal disphenoid) has 4 edges of length ``s`` and 2 opposite edges
  of length ``2 s / sqrt(3) = 1.155 s`` and volume ``2 s^3 / (9 sqrt(3)) = 0.128 s^3``; a
  point's feature thus depends only on vertices within 1.155 s of it.

So the default finest scale 0.02 means neighbouring finest-level vertices 2.0 cm apart and
tetrahedron edges of 2.0 cm and 2.31 cm. (In PermutoSDF's own convention, where the scaled
point is x / sigma, the same lattice has sigma = s / sqrt(12) = 0.289 s.)

Levels are geometrically spaced from ``coarsest_scale`` (level 0) to ``finest_scale`` (level
L-1) and hash into one parameter ``table`` [R, F], sized per level as ``levels.py`` explains.
Each level has a random offset ``shift`` [L, 3] (a seeded buffer, uniform in [-4, 4) in the
units of c) so that lattice vertices of different levels do not coincide.

Backends: the C++ kernels (``csrc/``, built ahead of time by ``python -m
nis_slam_core.encoding._build``) run float32 CPU inputs; everything else (CUDA or other
devices, float64) runs the pure-PyTorch reference, which is the specification: both make the
same discrete choices and agree to float rounding.
"""

from __future__ import annotations

import math
from collections.abc import Sequence

import torch

from nis_slam_core.encoding.levels import MultiLevelHashEncoding


def lattice_scale_factors(scales: list[float]) -> torch.Tensor:
    """Per-level, per-axis multipliers [L, 3] (float32): metres -> orthonormal lattice units.

    Axis j gets sqrt(12) / (s * sqrt((j+1)(j+2))): the sqrt(12) / s sets the vertex spacing,
    the 1 / sqrt((j+1)(j+2)) normalises the columns of Adams' elevation matrix.
    """
    rows = [
        [math.sqrt(12.0) / (s * math.sqrt((j + 1) * (j + 2))) for j in range(3)] for s in scales
    ]
    return torch.tensor(rows, dtype=torch.float64).to(torch.float32)


def lattice_simplex(
    x: torch.Tensor, scale: torch.Tensor, shift: torch.Tensor
) -> tuple[torch.Tensor, torch.Tensor]:
    """Enclosing lattice simplex of each point at each level.

    x: [N, 3] metres; scale, shift: [L, 3] (``lattice_scale_factors`` and the level offsets).
    Returns keys [N, L, 4, 3] int64 (first three coordinates of the 4 vertices on the A*_3
    lattice, the fourth being minus their sum) and barycentric weights [N, L, 4] (sum 1,
    differentiable in x). Every float operation mirrors ``csrc/permutohedral.cpp``.
    """
    cf = x[:, None, :] * scale + shift  # [N, L, 3]
    c0, c1, c2 = cf.unbind(-1)
    sm = c2 + c1
    el = torch.stack([sm + c0, sm - c0, c2 - 2.0 * c1, -3.0 * c2], dim=-1)  # [N, L, 4]

    # Nearest remainder-0 point (all coordinates multiples of 4), coordinate-wise, ties down:
    # 4 ceil(e/4 - 1/2) (the subtraction is exact wherever the result is close to a tie).
    with torch.no_grad():
        rem0 = torch.ceil(el * 0.25 - 0.5) * 4.0
        rem_sum = (rem0.sum(-1, keepdim=True) * 0.25).round().long()

        # rank[i] = number of coordinates with a larger residual (ties: lower index counts larger).
        d = el - rem0
        larger = d[..., None, :] > d[..., :, None]  # [.., i, j]: d_j > d_i
        larger_eq = d[..., None, :] >= d[..., :, None]
        upper = torch.ones(4, 4, dtype=torch.bool, device=x.device).triu(1)  # j > i
        rank = (larger & upper).sum(-1) + (larger_eq & upper.T).sum(-1)

        # Bring the rounded point back onto the plane.
        rank = rank + rem_sum
        low = rank < 0
        high = rank > 3
        rank = torch.where(low, rank + 4, torch.where(high, rank - 4, rank)) & 3
        rem0 = rem0 + 4.0 * low.to(rem0.dtype) - 4.0 * high.to(rem0.dtype)

    delta = (el - rem0) * 0.25
    b = torch.zeros(*delta.shape[:-1], 5, dtype=delta.dtype, device=delta.device)
    b = b.scatter_add(-1, 3 - rank, delta).scatter_add(-1, 4 - rank, -delta)
    weights = torch.cat([(b[..., 0] + (1.0 + b[..., 4]))[..., None], b[..., 1:4]], dim=-1)

    with torch.no_grad():
        k = torch.arange(4, device=x.device)
        base = rem0[..., None, :3].long() + k[:, None]  # [N, L, 4(k), 3]
        wrap = rank[..., None, :3] > (3 - k)[:, None]
        keys = base - 4 * wrap.long()
    return keys, weights


class PermutohedralEncoding(MultiLevelHashEncoding):
    """Multi-resolution permutohedral-lattice hash encoding: [..., 3] metres -> [..., L*F].

    Args:
        n_levels: L, number of resolutions.
        n_features: F, features per level (the paper: 16 x 2 = 32 channels).
        log2_hashmap_size: at most T = 2^this table rows per level (1..24).
        finest_scale, coarsest_scale: nearest-neighbour vertex spacing (metres) of the finest
            and the coarsest level; see the module docstring for the lattice geometry.
        seed: seeds the table initialisation (uniform +-1e-4) and the level shifts.
        backend: "compiled" (C++/OpenMP CPU kernels), "reference" (pure PyTorch) or "auto"
            (compiled when built, else reference with a one-time warning). Inputs on other
            devices than the CPU or not float32 always use the reference.
        extent: side lengths (metres) of the scene box, to size coarse levels' tables to the
            vertices they need (``levels.py``); None gives every level T rows.

    Attributes and buffers as :class:`~nis_slam_core.encoding.levels.MultiLevelHashEncoding`;
    the ``level_scale`` [L, 3] buffer maps metres to lattice units (``lattice_scale_factors``).

    ``forward`` expects finite world coordinates with |x| / finest_scale < 10^7; a non-finite
    point yields a non-finite or meaningless row (never an error or out-of-range access):
    masking invalid points is the caller's job.
    """

    kernel = "permutohedral"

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
        self.register_buffer("level_scale", lattice_scale_factors(self.scales), persistent=False)

    @staticmethod
    def level_vertices(scale: float, extent: tuple[float, float, float]) -> float:
        """Vertices of the simplices that points in a box touch: 1.30 / s^3 per m^3 over the box
        grown by sqrt(3) s per axis (fits brute-force counts within a few percent)."""
        return 3.0 * math.sqrt(3.0) / 4.0 / scale**3 * math.prod(e + math.sqrt(3.0) * scale for e in extent)

    def initial_shift(self, gen: torch.Generator) -> torch.Tensor:
        return (torch.rand(self.n_levels, 3, generator=gen) * 2 - 1) * 4.0

    def cell(self, x: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        return lattice_simplex(x, self.level_scale.to(x.dtype), self.shift.to(x.dtype))
