"""A 2-D occupancy grid for a planner from the implicit map (ROS-free).

The map frame is taken as REP 103's: z up, metres (give the first frame its real pose with
``initial_pose`` so the floor is z = 0). A robot of height ``max_height`` that steps over
anything below ``min_height`` collides with what the map's surface has between those two
heights; so each cell's column of that height band is what decides it:

* **observed**: some keyframe ray (the mapper's stored rays: pixel, depth, refined pose)
  passed through the column within the band, or ended in it. Cells no ray reached stay
  unknown (-1), as occupancy grids say "never observed";
* **occupied** (100): an observed column whose SDF, sampled on a lattice of ``spacing``
  (at most one cell, and at most half the SDF's truncation distance: a truncated SDF says
  nothing beyond it) through the cell and the band, comes within ``occupied_distance``
  (default 0.75 spacing) of a surface, or goes negative (behind one), anywhere in it, and
  that has a measured surface point (a ray end) in the band within one cell: the SDF alone
  also has small blobs in free space that rays crossed, where nothing was measured;
* **free** (0): an observed column that is not occupied.

The grid's cells are ``resolution`` m squares, row-major from ``origin`` (the corner of cell
[0, 0], metres): ``cells[row, col]`` covers x in ``origin[0] + col * resolution + [0, res)``
and y likewise with ``row``, as nav_msgs/OccupancyGrid lays its data.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np
import torch
from scipy import ndimage

from .geometry import backproject_pixels

UNKNOWN, FREE, OCCUPIED = -1, 0, 100


@dataclass
class OccupancyParams:
    """Height band (metres above the map's z = 0), cell size and the surface distance that
    makes a column occupied (0 = 0.75 of the sample spacing: the surface passes between
    the samples)."""

    resolution: float = 0.05
    min_height: float = 0.1
    max_height: float = 1.0
    occupied_distance: float = 0.0

    def __post_init__(self):
        if not (self.resolution > 0 and self.max_height > self.min_height and self.occupied_distance >= 0):
            raise ValueError(f"occupancy: need resolution > 0, max_height > min_height, occupied_distance >= 0; "
                             f"got {self.resolution}, {self.min_height} .. {self.max_height}, {self.occupied_distance}")

    def spacing(self, max_spacing: float | None) -> float:
        """SDF sample spacing (metres): the cell, divided evenly down to ``max_spacing``."""
        if max_spacing is None or max_spacing >= self.resolution:
            return self.resolution
        return self.resolution / math.ceil(self.resolution / max_spacing)

    def surface_distance(self, max_spacing: float | None) -> float:
        """Metres: how near a sample of the cell's lattice the surface must come to make the
        column occupied."""
        return self.occupied_distance or 0.75 * self.spacing(max_spacing)


@dataclass
class OccupancyGrid2D:
    """cells [rows, cols] int8 (-1 unknown, 0 free, 100 occupied); origin (x, y) metres of
    cell [0, 0]'s corner; resolution metres per cell."""

    cells: np.ndarray
    origin: tuple[float, float]
    resolution: float

    def centres(self) -> tuple[np.ndarray, np.ndarray]:
        """(x [cols], y [rows]) metres of the cell centres."""
        rows, cols = self.cells.shape
        res = self.resolution
        return (self.origin[0] + (np.arange(cols) + 0.5) * res, self.origin[1] + (np.arange(rows) + 0.5) * res)

    def counts(self) -> dict[str, int]:
        c = self.cells
        return {"unknown": int((c == UNKNOWN).sum()), "free": int((c == FREE).sum()),
                "occupied": int((c == OCCUPIED).sum())}


def grid_shape(lo: np.ndarray, hi: np.ndarray, resolution: float) -> tuple[tuple[float, float], tuple[int, int]]:
    """(origin (x, y), (rows, cols)) of the cell-aligned grid covering x/y box lo..hi [2]."""
    x0, y0 = (math.floor(lo[0] / resolution) * resolution, math.floor(lo[1] / resolution) * resolution)
    cols = max(1, int(math.ceil((hi[0] - x0) / resolution)))
    rows = max(1, int(math.ceil((hi[1] - y0) / resolution)))
    return (x0, y0), (rows, cols)


def observed_columns(centres: np.ndarray, ends: np.ndarray, params: OccupancyParams,
                     origin: tuple[float, float], shape: tuple[int, int]) -> np.ndarray:
    """[rows, cols] bool: the columns that rays from camera centres [N,3] to their surface
    points ends [N,3] (world metres) pass through, or end in, within the height band. Each
    ray is sampled at least every half cell."""
    res = params.resolution
    seen = np.zeros(shape, bool)
    if len(ends) == 0:
        return seen
    length = np.linalg.norm(ends - centres, axis=1)
    steps = int(np.ceil(length.max() / (0.5 * res))) + 1
    for chunk in range(0, len(ends), 4096):
        c, e = centres[chunk:chunk + 4096], ends[chunk:chunk + 4096]
        t = np.linspace(0.0, 1.0, steps)[None, :, None]
        pts = (c[:, None] + t * (e - c)[:, None]).reshape(-1, 3)  # every ray at the longest one's spacing
        band = (pts[:, 2] >= params.min_height) & (pts[:, 2] <= params.max_height)
        cols = np.floor((pts[band, 0] - origin[0]) / res).astype(int)
        rows = np.floor((pts[band, 1] - origin[1]) / res).astype(int)
        inside = (rows >= 0) & (rows < shape[0]) & (cols >= 0) & (cols < shape[1])
        seen[rows[inside], cols[inside]] = True
    return seen


def surface_hits(ends: np.ndarray, params: OccupancyParams, origin: tuple[float, float],
                 shape: tuple[int, int]) -> np.ndarray:
    """[rows, cols] int: how many ray end points (measured surface points [N,3], world
    metres) lie in each column within the height band."""
    res = params.resolution
    band = ends[(ends[:, 2] >= params.min_height) & (ends[:, 2] <= params.max_height)]
    cols = np.floor((band[:, 0] - origin[0]) / res).astype(int)
    rows = np.floor((band[:, 1] - origin[1]) / res).astype(int)
    inside = (rows >= 0) & (rows < shape[0]) & (cols >= 0) & (cols < shape[1])
    hits = np.zeros(shape, np.int64)
    np.add.at(hits, (rows[inside], cols[inside]), 1)
    return hits


def occupied_columns(sdf_metres, columns: np.ndarray, params: OccupancyParams,
                     origin: tuple[float, float], max_spacing: float | None = None) -> np.ndarray:
    """[K] bool for the (row, col) cells ``columns`` [K,2]: whether the SDF (``sdf_metres``:
    points [M,3] world metres -> [M] signed distance metres) comes within the surface
    distance of a surface, or below zero, anywhere on the cell's sample lattice in the band
    (spacing :meth:`OccupancyParams.spacing` of ``max_spacing``)."""
    res = params.resolution
    step = params.spacing(max_spacing)
    k = int(round(res / step))
    heights = np.arange(params.min_height, params.max_height + 1e-9, step)
    if heights[-1] < params.max_height - 1e-9:
        heights = np.append(heights, params.max_height)
    sub = (np.arange(k) + 0.5) * step  # sample offsets inside a cell
    threshold = params.surface_distance(max_spacing)
    out = np.zeros(len(columns), bool)
    per_column = k * k * len(heights)
    chunk = max(1, 400_000 // per_column)
    for s in range(0, len(columns), chunk):
        c = columns[s:s + chunk]
        x = (origin[0] + c[:, 1] * res)[:, None] + sub[None]  # [n, k]
        y = (origin[1] + c[:, 0] * res)[:, None] + sub[None]
        pts = np.stack(np.broadcast_arrays(x[:, :, None, None], y[:, None, :, None], heights[None, None, None]),
                       axis=-1).reshape(-1, 3)
        sdf = np.asarray(sdf_metres(pts)).reshape(len(c), -1)
        sdf = np.where(np.isfinite(sdf), sdf, np.inf)
        out[s:s + chunk] = sdf.min(axis=1) <= threshold
    return out


def occupancy_grid(sdf_metres, centres: np.ndarray, ends: np.ndarray, params: OccupancyParams,
                   bounds: np.ndarray | None = None, max_spacing: float | None = None) -> OccupancyGrid2D:
    """The grid of rays (camera centres [N,3] -> surface points [N,3], world metres) and an
    SDF (see :func:`occupied_columns`), over x/y of ``bounds`` [2,3] or of the rays."""
    if bounds is None:
        pts = np.concatenate([centres, ends]) if len(ends) else np.zeros((1, 3))
        lo, hi = pts.min(axis=0) - params.resolution, pts.max(axis=0) + params.resolution
    else:
        lo, hi = np.asarray(bounds, np.float64)
    origin, shape = grid_shape(lo[:2], hi[:2], params.resolution)
    seen = observed_columns(centres, ends, params, origin, shape)
    measured = ndimage.binary_dilation(surface_hits(ends, params, origin, shape) > 0, np.ones((3, 3), bool))
    cells = np.full(shape, UNKNOWN, np.int8)
    columns = np.argwhere(seen)
    if len(columns):
        near = occupied_columns(sdf_metres, columns, params, origin, max_spacing)
        occupied = near & measured[columns[:, 0], columns[:, 1]]
        cells[columns[:, 0], columns[:, 1]] = np.where(occupied, OCCUPIED, FREE)
    return OccupancyGrid2D(cells, origin, params.resolution)


def mapper_rays(mapper) -> tuple[np.ndarray, np.ndarray]:
    """(camera centres [N,3], surface points [N,3]) world metres of every ray the mapper
    stores (its keyframes' ray subsets at their refined poses)."""
    cam = mapper.camera
    poses = mapper.keyframe_poses()
    centres, ends = [], []
    for pose, u, v, d in zip(poses, mapper.db.u, mapper.db.v, mapper.db.depth):
        u, v, d = u.numpy().astype(np.float64), v.numpy().astype(np.float64), d.numpy().astype(np.float64)
        local = backproject_pixels(cam, u, v, d)
        ends.append(local @ pose[:3, :3].T + pose[:3, 3])
        centres.append(np.broadcast_to(pose[:3, 3], ends[-1].shape))
    if not ends:
        return np.zeros((0, 3)), np.zeros((0, 3))
    return np.concatenate(centres), np.concatenate(ends)


def model_sdf(model, truncation: float, batch: int = 65536):
    """points [M,3] world metres -> [M] SDF metres of an ImplicitMap (no gradient; NaN
    outside its box, so such points never count as a surface)."""
    lo, hi = model.bounds.cpu().numpy()
    device = model.bounds.device

    def sdf(points: np.ndarray) -> np.ndarray:
        out = np.full(len(points), np.nan)
        inside = ((points >= lo) & (points <= hi)).all(axis=1)
        idx = np.nonzero(inside)[0]
        with torch.no_grad():
            for s in range(0, len(idx), batch):
                part = idx[s:s + batch]
                q = torch.from_numpy(points[part].astype(np.float32)).to(device)
                out[part] = model.sdf(q).double().cpu().numpy() * truncation
        return out

    return sdf


def mapper_occupancy(mapper, params: OccupancyParams) -> OccupancyGrid2D:
    """The occupancy grid of a mapper's current map and rays (module docstring)."""
    if mapper.model is None:
        raise RuntimeError("no map yet: no keyframe was mapped")
    centres, ends = mapper_rays(mapper)
    trunc = mapper.cfg.model.truncation
    return occupancy_grid(model_sdf(mapper.model, trunc), centres, ends, params, max_spacing=0.5 * trunc)


def iou(pred: np.ndarray, truth: np.ndarray) -> float:
    """|pred & truth| / |pred | truth| of two bool masks (1.0 when both are empty)."""
    union = np.logical_or(pred, truth).sum()
    return float(np.logical_and(pred, truth).sum() / union) if union else 1.0


def surface_columns(vertices: np.ndarray, faces: np.ndarray, params: OccupancyParams,
                    origin: tuple[float, float], shape: tuple[int, int], margin: float = 0.0,
                    seed: int = 0) -> np.ndarray:
    """[rows, cols] bool: the columns in which a triangle mesh (vertices [V,3], faces [F,3],
    world metres) has surface within the height band, or within ``margin`` m of the column
    sideways (the grid's own rule: :meth:`OccupancyParams.surface_distance`, so that a wall
    lying on a cell boundary counts for the cells on both sides, as it does in the grid):
    the ground-truth obstacles of a known scene. The surface is sampled with a point every
    third of a cell on average."""
    import trimesh

    mesh = trimesh.Trimesh(np.asarray(vertices, np.float64), np.asarray(faces), process=False)
    z = mesh.vertices[mesh.faces][:, :, 2]
    keep = (z.max(axis=1) >= params.min_height) & (z.min(axis=1) <= params.max_height)
    occupied = np.zeros(shape, bool)
    if not keep.any():
        return occupied
    band = mesh.submesh([np.nonzero(keep)[0]], append=True)
    count = int(band.area / (params.resolution / 3) ** 2) + 1
    pts, _ = trimesh.sample.sample_surface(band, count, seed=seed)
    pts = pts[(pts[:, 2] >= params.min_height) & (pts[:, 2] <= params.max_height)]
    for dx in (-margin, 0.0, margin):
        for dy in (-margin, 0.0, margin):
            cols = np.floor((pts[:, 0] + dx - origin[0]) / params.resolution).astype(int)
            rows = np.floor((pts[:, 1] + dy - origin[1]) / params.resolution).astype(int)
            inside = (rows >= 0) & (rows < shape[0]) & (cols >= 0) & (cols < shape[1])
            occupied[rows[inside], cols[inside]] = True
    return occupied


@dataclass
class FloorPlanScore:
    """A grid against a ground-truth floor plan, over the cells the grid observed:
    IoU of the free cells, IoU of the occupied cells, and the share of the ground truth's
    cells (inside the room) that the grid observed."""

    free_iou: float
    occupied_iou: float
    coverage: float


def score_floor_plan(grid: OccupancyGrid2D, occupied_gt: np.ndarray, inside_gt: np.ndarray) -> FloorPlanScore:
    """``occupied_gt`` / ``inside_gt`` [rows, cols] bool on the grid's cells: the ground
    truth's obstacles and the room's floor area (free = inside and not occupied)."""
    known = grid.cells != UNKNOWN
    free_gt = inside_gt & ~occupied_gt
    return FloorPlanScore(
        free_iou=iou(grid.cells == FREE, free_gt & known),
        occupied_iou=iou(grid.cells == OCCUPIED, occupied_gt & known),
        coverage=float((known & (inside_gt | occupied_gt)).sum() / max(1, (inside_gt | occupied_gt).sum())))
