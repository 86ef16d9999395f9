"""An SDF volume for marching cubes, evaluated only where a surface can be and matters.

A room's mesh box at 2 cm holds millions of grid points, each a full lattice and decoder
query of the map, most of them in free space or in space no keyframe saw (whose faces culling
removes anyway). :func:`sample_sdf_volume` works on
blocks of 2x2x2 cells:

- ``keep`` (which points matter, e.g. those some keyframe sees) is asked on every fourth grid
  point; a block is kept when a kept point lies on the corners of its 4x4x4 neighbourhood
  block or of the ones next to it (a margin of at least four voxels);
- the SDF is evaluated on the corners of the kept blocks (every second grid point);
- a kept block can only hold a crossing of ``level`` where its corners differ in sign or one
  is within ``band`` of the level (a point of the block is at most sqrt(3) voxels from a
  corner): only those blocks get the SDF at all their 27 points. The other kept blocks get
  the trilinear interpolation of their corners (same sign: no crossing);
- marching cubes runs only on the cells of kept blocks (``mask``).

Every cell marched in a block that could hold a crossing sees exactly the values a dense
evaluation gives.
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass

import numpy as np
import torch

TensorFn = Callable[[torch.Tensor], torch.Tensor]
EvalFn = Callable[..., np.ndarray]
PointFilter = Callable[[np.ndarray], np.ndarray]


@dataclass
class SampledVolume:
    """volume: float32 [X,Y,Z] SDF samples; mask: bool [X,Y,Z], the grid points of the cells
    to march (None: all); evaluated: grid points the SDF was computed at."""

    volume: np.ndarray
    mask: np.ndarray | None
    evaluated: int


def _corners(a: np.ndarray) -> list[np.ndarray]:
    """The eight corner views of every block of a point lattice ``a`` [cx,cy,cz]: each
    [cx-1, cy-1, cz-1]."""
    x, y, z = (n - 1 for n in a.shape)
    return [a[i:i + x, j:j + y, k:k + z] for i in (0, 1) for j in (0, 1) for k in (0, 1)]


def _dilate(blocks: np.ndarray) -> np.ndarray:
    """``blocks`` (bool [bx,by,bz]) grown by one block along every axis and diagonal."""
    out = blocks.copy()
    for axis in range(3):
        grown = out.copy()
        lo = [slice(None)] * 3
        hi = [slice(None)] * 3
        lo[axis], hi[axis] = slice(0, -1), slice(1, None)
        grown[tuple(lo)] |= out[tuple(hi)]
        grown[tuple(hi)] |= out[tuple(lo)]
        out = grown
    return out


def _upsample(coarse: np.ndarray) -> np.ndarray:
    """Trilinear x2 upsampling of ``coarse`` [cx,cy,cz] to [2cx-1, 2cy-1, 2cz-1]; coarse
    samples land on the even indices."""
    out = coarse.astype(np.float32)
    for axis in range(3):
        n = out.shape[axis]
        shape = list(out.shape)
        shape[axis] = 2 * n - 1
        up = np.empty(shape, np.float32)
        even = [slice(None)] * 3
        odd = [slice(None)] * 3
        lo = [slice(None)] * 3
        hi = [slice(None)] * 3
        even[axis], odd[axis], lo[axis], hi[axis] = slice(0, None, 2), slice(1, None, 2), slice(0, n - 1), slice(1, n)
        up[tuple(even)] = out
        up[tuple(odd)] = 0.5 * (out[tuple(lo)] + out[tuple(hi)])
        out = up
    return out


def _block_points(blocks: np.ndarray) -> np.ndarray:
    """bool [2bx+1, 2by+1, 2bz+1]: the grid points of the blocks ``blocks`` [bx,by,bz] marks."""
    bx, by, bz = blocks.shape
    out = np.zeros((2 * bx + 1, 2 * by + 1, 2 * bz + 1), bool)
    for a in range(3):
        for b in range(3):
            for c in range(3):
                out[a:a + 2 * bx:2, b:b + 2 * by:2, c:c + 2 * bz:2] |= blocks
    return out


def _kept_blocks(keep: PointFilter, origin: np.ndarray, block_shape: tuple[int, int, int],
                 voxel: float) -> np.ndarray:
    """bool ``block_shape``: the 2x2x2-cell blocks near a point ``keep`` accepts, asked on
    every fourth grid point (see the module docstring)."""
    shape4 = tuple((2 * n + 4) // 4 + 1 for n in block_shape)  # covers the blocks' 2n cells
    idx = np.stack(np.meshgrid(*[np.arange(n) for n in shape4], indexing="ij"), axis=-1).reshape(-1, 3)
    points = origin + idx.astype(np.float64) * (4.0 * voxel)
    seen = np.asarray(keep(points), bool).reshape(shape4)
    near = _dilate(np.logical_or.reduce(_corners(seen)))
    i, j, k = (np.arange(n) // 2 for n in block_shape)
    return near[np.ix_(i, j, k)]


def sample_sdf_volume(sdf_fn: TensorFn, origin: np.ndarray, shape: tuple[int, int, int], voxel: float,
                      evaluate: EvalFn, *, band: float | None = None, keep: PointFilter | None = None,
                      level: float = 0.0) -> SampledVolume:
    """``sdf_fn`` on the grid ``origin`` [3] + index * ``voxel`` (metres) of ``shape``.

    ``evaluate(fn, points, grid=(origin, shape, voxel))`` runs ``fn`` chunk-wise on explicit
    points (float32 [N,3]) or on a grid (``nis_slam_core.mesh._eval_chunked``). ``band``: an
    ``sdf_fn`` value at least this far from ``level`` means the surface is more than sqrt(3)
    voxels away (None: every kept block is evaluated in full). ``keep``: points [N,3] float64
    -> bool [N], where faces matter (None: everywhere). Neither: a dense evaluation."""
    origin = np.asarray(origin, np.float64)
    if (band is None and keep is None) or min(shape) < 3:
        flat = evaluate(sdf_fn, None, grid=(origin.astype(np.float32), shape, voxel))
        return SampledVolume(_as_volume(flat, shape), None, int(np.prod(shape)))
    coarse_shape = tuple((n + 2) // 2 for n in shape)  # the even grid indices (one beyond an even end)
    block_shape = tuple(n - 1 for n in coarse_shape)
    kept = np.ones(block_shape, bool) if keep is None else _kept_blocks(keep, origin, block_shape, voxel)
    fill = level + (1.0 if band is None else max(1.0, 2.0 * band))  # outside, far: no crossing
    corner_mask = np.logical_or.reduce([np.pad(kept, [(a, 1 - a), (b, 1 - b), (c, 1 - c)])
                                        for a in (0, 1) for b in (0, 1) for c in (0, 1)])
    coarse = np.full(coarse_shape, fill, np.float32)
    cidx = np.nonzero(corner_mask)
    evaluated = int(cidx[0].size)
    if evaluated:
        points = _grid_points(origin, 2 * np.stack(cidx, axis=1), voxel)
        coarse[cidx] = _as_volume(evaluate(sdf_fn, points), (evaluated,))
    active = kept.copy()
    if band is not None:
        c = _corners(coarse - np.float32(level))
        lo, hi = np.minimum.reduce(c), np.maximum.reduce(c)
        near = np.minimum.reduce([np.abs(x) for x in c])
        # a NaN corner compares False everywhere: its block is evaluated
        active &= ~((lo > 0) | (hi < 0)) | (near < band) | ~np.isfinite(near)
    volume = _upsample(coarse)
    todo = _block_points(active)
    todo[::2, ::2, ::2] = False  # the corners are exact already
    mask = _block_points(kept)
    volume[~mask] = fill
    crop = tuple(slice(0, n) for n in shape)
    volume, todo, mask = np.ascontiguousarray(volume[crop]), todo[crop], np.ascontiguousarray(mask[crop])
    idx = np.nonzero(todo)
    if idx[0].size:
        points = _grid_points(origin, np.stack(idx, axis=1), voxel)
        volume[idx] = _as_volume(evaluate(sdf_fn, points), (idx[0].size,))
        evaluated += int(idx[0].size)
    return SampledVolume(volume, mask, evaluated)


def _grid_points(origin: np.ndarray, idx: np.ndarray, voxel: float) -> np.ndarray:
    """float32 [N,3] positions of grid indices ``idx`` [N,3], rounded as the dense grid
    evaluation rounds them (float32 origin + index * voxel), so both give the same values."""
    return origin.astype(np.float32) + idx.astype(np.float32) * np.float32(voxel)


def _as_volume(values: np.ndarray, shape: tuple[int, ...]) -> np.ndarray:
    """``values`` ([N] or [N,1]) as float32 of ``shape``; ValueError for anything else."""
    if values.ndim == 2 and values.shape[1] == 1:
        values = values[:, 0]
    if values.ndim != 1:
        raise ValueError(f"sdf_fn must return [N] values, got shape {values.shape}")
    return values.astype(np.float32, copy=False).reshape(shape)
