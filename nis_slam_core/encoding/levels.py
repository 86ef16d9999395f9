"""What the two multi-resolution hash encodings share: level scales, per-level table sizing,
the spatial hash, the reference gather and the compiled autograd Function.

Table layout: one parameter ``table`` [R, F] holding the levels one after another, level l
owning ``table_sizes[l]`` rows (a power of two each) from ``offsets[l]``. Without a scene box
every level gets T = 2^log2_hashmap_size rows. With one (``extent``, the box's side lengths in
metres), a level gets the next power of two above 4x the number of its lattice vertices inside
the box, at most T: coarse levels then stop wasting memory on entries no point reaches (the
encoding is unbounded, so the hash, not dense indexing, still addresses them), while fine
levels keep T. In a 7 x 6 x 3 m room with 0.5 m margins this takes the default map from
8.39 MB to 6.78 MB of encoding parameters (whole map: 6.81 MB).
"""

from __future__ import annotations

import math
from collections.abc import Sequence

import torch
from torch import nn

from nis_slam_core.encoding._kernels import kernel_applies, load_extension, resolve_backend

MAX_LOG2_TABLE = 24
TABLE_HEADROOM = 4.0  # rows per lattice vertex a scene-sized level gets (before rounding up)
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


def table_sizes(vertex_counts: Sequence[float] | None, n_levels: int, log2_max: int) -> list[int]:
    """Rows per level: 2^log2_max each without counts, else the next power of two at or above
    TABLE_HEADROOM x each level's vertex count, capped at 2^log2_max."""
    if not 1 <= log2_max <= MAX_LOG2_TABLE:
        raise ValueError(f"log2_hashmap_size must be in [1, {MAX_LOG2_TABLE}], got {log2_max}")
    if vertex_counts is None:
        return [1 << log2_max] * n_levels
    return [1 << min(log2_max, max(0, math.ceil(math.log2(max(1.0, TABLE_HEADROOM * n)))))
            for n in vertex_counts]


def check_extent(extent: Sequence[float] | None) -> tuple[float, float, float] | None:
    """The scene box's side lengths (metres), validated: three finite positive numbers."""
    if extent is None:
        return None
    e = tuple(float(v) for v in extent)
    if len(e) != 3 or not all(math.isfinite(v) and v > 0 for v in e):
        raise ValueError(f"extent must be three finite positive side lengths in metres, got {extent}")
    return e


def spatial_hash(keys: torch.Tensor, log2_sizes: Sequence[int]) -> torch.Tensor:
    """Instant-NGP spatial hash of integer keys [N, L, K, 3] (int64) into [0, 2^log2_sizes[l]).

    Same as the C++ ``spatial_hash`` (XOR of key_i * prime_i modulo 2^32, then the low bits):
    only the low log2 size <= 24 bits matter, so products stay exact in int64.
    """
    mask = torch.tensor([(1 << b) - 1 for b in log2_sizes], dtype=torch.int64, device=keys.device)
    mask = mask[:, None]  # [L, 1], against [N, L, K]
    k0, k1, k2 = (keys[..., j] & mask for j in range(3))
    return ((k0 ^ (k1 * (_P1 & mask))) ^ (k2 * (_P2 & mask))) & mask


def hash_gather(keys: torch.Tensor, weights: torch.Tensor, table: torch.Tensor,
                sizes: Sequence[int]) -> torch.Tensor:
    """Reference blend of the hashed vertex features: keys [N, L, K, 3], weights [N, L, K],
    table [R, F] laid out by ``sizes`` -> [N, L*F] (autograd to weights and table)."""
    n_levels, n_features = len(sizes), table.shape[1]
    idx = spatial_hash(keys, [s.bit_length() - 1 for s in sizes])  # [N, L, K]
    starts = torch.tensor([0, *sizes[:-1]], dtype=torch.int64, device=keys.device).cumsum(0)
    idx = idx + starts[:, None]
    feats = table.index_select(0, idx.reshape(-1)).reshape(*idx.shape, n_features)
    out = (weights.to(table.dtype)[..., None] * feats).sum(-2)
    return out.reshape(keys.shape[0], n_levels * n_features)


class _HashFunction(torch.autograd.Function):
    """Compiled forward; backward to the table (level-parallel scatter) and to the points."""

    @staticmethod
    def forward(ctx, x, table, offsets, scale, shift, kernel):
        ctx.save_for_backward(x, table, offsets, scale, shift)
        ctx.kernel = kernel
        return getattr(load_extension(), f"{kernel}_forward")(x, table, offsets, scale, shift)

    @staticmethod
    def backward(ctx, grad_out):
        x, table, offsets, scale, shift = ctx.saved_tensors
        need_x, need_table = ctx.needs_input_grad[0], ctx.needs_input_grad[1]
        gx, gt = getattr(load_extension(), f"{ctx.kernel}_backward")(
            grad_out, x, table, offsets, scale, shift, need_x, need_table
        )
        return gx, gt, None, None, None, None


def check_points(x: torch.Tensor) -> None:
    """Raise ValueError unless x is a floating tensor of shape [..., 3]."""
    if not isinstance(x, torch.Tensor) or x.ndim < 1 or x.shape[-1] != 3:
        raise ValueError(f"expected points of shape [..., 3], got {getattr(x, 'shape', x)}")
    if not x.is_floating_point():
        raise ValueError(f"expected floating-point points, got {x.dtype}")


class MultiLevelHashEncoding(nn.Module):
    """Base of the lattice and cube encodings: [..., 3] metres -> [..., L*F].

    Subclasses set ``kernel`` (the C++ kernel pair's name), implement ``cell`` (vertex keys
    [N, L, K, 3] and differentiable weights [N, L, K] of points [N, 3]) and
    ``level_vertices`` (lattice vertices of one level in a box), and register the per-level
    ``level_scale`` [L, 3] buffer the kernels take.

    Attributes: ``out_dim`` = L*F; ``scales`` (metres per level, coarsest first);
    ``table_sizes`` (rows per level); ``backend`` (the resolved name). Parameter ``table``
    [R, F] (uniform +-1e-4); buffers ``shift`` [L, 3] (seeded, saved in the state_dict, not
    trained) and ``offsets`` [L+1] int64 (derived, not saved).
    """

    kernel: str

    def __init__(self, n_levels: int, n_features: int, log2_hashmap_size: int,
                 finest_scale: float, coarsest_scale: float, seed: int, backend: str,
                 extent: Sequence[float] | None) -> None:
        super().__init__()
        if n_features < 1:
            raise ValueError(f"n_features must be >= 1, got {n_features}")
        self.scales = level_scales(n_levels, finest_scale, coarsest_scale)
        box = check_extent(extent)
        counts = None if box is None else [self.level_vertices(s, box) for s in self.scales]
        self.table_sizes = table_sizes(counts, n_levels, log2_hashmap_size)
        self.n_levels = n_levels
        self.n_features = n_features
        self.out_dim = n_levels * n_features
        self.backend = resolve_backend(backend)
        gen = torch.Generator().manual_seed(seed)
        table = torch.rand(sum(self.table_sizes), n_features, generator=gen) * 2 - 1
        self.table = nn.Parameter(table * 1e-4)
        self.register_buffer("shift", self.initial_shift(gen))
        offsets = torch.tensor([0, *self.table_sizes], dtype=torch.int64).cumsum(0)
        self.register_buffer("offsets", offsets, persistent=False)

    @staticmethod
    def level_vertices(scale: float, extent: tuple[float, float, float]) -> float:
        raise NotImplementedError

    def initial_shift(self, gen: torch.Generator) -> torch.Tensor:
        raise NotImplementedError

    def cell(self, x: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        raise NotImplementedError

    def reference(self, x: torch.Tensor) -> torch.Tensor:
        """The pure-PyTorch encoding of points [N, 3] -> [N, L*F] (the specification)."""
        keys, weights = self.cell(x)
        return hash_gather(keys, weights, self.table, self.table_sizes)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        """x: [..., 3] float (metres, world frame) -> features [..., L*F], level-major."""
        check_points(x)
        pts = x.reshape(-1, 3)
        if self.backend == "compiled" and kernel_applies(pts, self.table):
            out = _HashFunction.apply(pts.contiguous(), self.table, self.offsets,
                                      self.level_scale, self.shift, self.kernel)
        else:
            out = self.reference(pts)
        return out.reshape(*x.shape[:-1], self.out_dim)
