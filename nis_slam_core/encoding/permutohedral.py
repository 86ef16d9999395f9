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
L-1). Every level hashes into a table of T = 2^log2_hashmap_size entries, all levels stored
in one parameter ``table`` [L, T, F]; coarse levels with fewer vertices than T in a scene
simply leave entries unused (the encoding is unbounded, so no dense indexing). Each level has
a random offset ``shift`` [L, 3] (a seeded buffer, uniform in [-4, 4) in the units of c) so
that lattice vertices of different levels do not coincide.

Backends: the C++ kernels (``csrc/``, built ahead of time by ``python -m
nis_slam_core.encoding._build``) run float32 CPU inputs; everything else (CUDA or other
devices, float64) runs the pure-PyTorch reference, which is the specification: both make the
same discrete choices and agree to float rounding.
"""

from __future__ import annotations

import math

import torch
from torch import nn

from nis_slam_core.encoding._kernels import kernel_applies, load_extension, resolve_backend

_MAX_LOG2_TABLE = 24
_P1 = 2654435761
_P2 = 805459861


def level_scales(n_levels: int, finest_scale: float, coarsest_scale: float) -> list[float]:
    """Geometric sequence of per-level scales (metres), coarsest first."""
    if n_levels < 1:
        raise ValueError(f"n_levels must be >= 1, got {n_levels}")
    if not (0.0 < finest_scale <= coarsest_scale) or not math.isfinite(coarsest_scale):
        raise ValueError(
            f"need 0 < finest_scale <= coarsest_scale, got {finest_scale}, {coarsest_scale}"
        )
    if n_levels == 1:
        return [finest_scale]
    ratio = finest_scale / coarsest_scale
    return [coarsest_scale * ratio ** (i / (n_levels - 1)) for i in range(n_levels)]


def spatial_hash(keys: torch.Tensor, log2_size: int) -> torch.Tensor:
    """Instant-NGP spatial hash of integer keys [..., 3] (int64) into [0, 2^log2_size).

    Same as the C++ ``spatial_hash`` (XOR of key_i * prime_i modulo 2^32, then the low bits):
    only the low ``log2_size`` <= 24 bits matter, so products stay exact in int64.
    """
    mask = (1 << log2_size) - 1
    k = keys & mask
    h = (k[..., 0] ^ (k[..., 1] * (_P1 & mask))) ^ (k[..., 2] * (_P2 & mask))
    return h & mask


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


def permutohedral_reference(
    x: torch.Tensor, table: torch.Tensor, scale: torch.Tensor, shift: torch.Tensor
) -> torch.Tensor:
    """Pure-PyTorch encoding (any device/dtype; autograd to x and table). x [N,3] -> [N, L*F]."""
    n_levels, size, n_features = table.shape
    keys, weights = lattice_simplex(x, scale.to(x.dtype), shift.to(x.dtype))
    idx = spatial_hash(keys, size.bit_length() - 1)  # [N, L, 4]
    idx = idx + size * torch.arange(n_levels, device=x.device)[:, None]
    feats = table.reshape(n_levels * size, n_features).index_select(0, idx.reshape(-1))
    feats = feats.reshape(*idx.shape, n_features)
    out = (weights.to(table.dtype)[..., None] * feats).sum(-2)
    return out.reshape(x.shape[0], n_levels * n_features)


class _PermutohedralFunction(torch.autograd.Function):
    """Compiled forward; backward to the table (level-parallel scatter) and to the points."""

    @staticmethod
    def forward(ctx, x, table, scale, shift):
        ctx.save_for_backward(x, table, scale, shift)
        return load_extension().permutohedral_forward(x, table, scale, shift)

    @staticmethod
    def backward(ctx, grad_out):
        x, table, scale, shift = ctx.saved_tensors
        need_x, need_table = ctx.needs_input_grad[0], ctx.needs_input_grad[1]
        gx, gt = load_extension().permutohedral_backward(
            grad_out, x, table, scale, shift, need_x, need_table
        )
        return gx, gt, None, None


def check_points(x: torch.Tensor) -> None:
    """Raise ValueError unless x is a floating tensor of shape [..., 3]."""
    if not isinstance(x, torch.Tensor) or x.ndim < 1 or x.shape[-1] != 3:
        raise ValueError(f"expected points of shape [..., 3], got {getattr(x, 'shape', x)}")
    if not x.is_floating_point():
        raise ValueError(f"expected floating-point points, got {x.dtype}")


class PermutohedralEncoding(nn.Module):
    """Multi-resolution permutohedral-lattice hash encoding: [..., 3] metres -> [..., L*F].

    Args:
        n_levels: L, number of resolutions.
        n_features: F, features per level (the paper: 16 x 2 = 32 channels).
        log2_hashmap_size: table entries per level T = 2^this (1..24).
        finest_scale, coarsest_scale: nearest-neighbour vertex spacing (metres) of the finest
            and the coarsest level; see the module docstring for the lattice geometry.
        seed: seeds the table initialisation (uniform +-1e-4) and the level shifts.
        backend: "compiled" (C++/OpenMP CPU kernels), "reference" (pure PyTorch) or "auto"
            (compiled when built, else reference with a one-time warning). Inputs on other
            devices than the CPU or not float32 always use the reference.

    Attributes: ``out_dim`` = L*F; ``scales`` (metres per level, coarsest first); ``backend``
    (the resolved name). Parameter ``table`` [L, T, F]; buffer ``shift`` [L, 3] (saved in the
    state_dict, not trained).

    ``forward`` expects finite world coordinates with |x| / finest_scale < 10^7; a non-finite
    point yields a non-finite or meaningless row (never an error or out-of-range access):
    masking invalid points is the caller's job.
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
        table = (torch.rand(n_levels, 1 << log2_hashmap_size, n_features, generator=gen) * 2 - 1)
        self.table = nn.Parameter(table * 1e-4)
        self.register_buffer("shift", (torch.rand(n_levels, 3, generator=gen) * 2 - 1) * 4.0)
        self.register_buffer("lattice_scale", lattice_scale_factors(self.scales), persistent=False)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        """x: [..., 3] float (metres, world frame) -> features [..., L*F], level-major."""
        check_points(x)
        pts = x.reshape(-1, 3)
        if self.backend == "compiled" and kernel_applies(pts, self.table):
            out = _PermutohedralFunction.apply(
                pts.contiguous(), self.table, self.lattice_scale, self.shift
            )
        else:
            out = permutohedral_reference(pts, self.table, self.lattice_scale, self.shift)
        return out.reshape(*x.shape[:-1], self.out_dim)
