"""Semantic mesh extraction from any implicit map, culling, per-object splitting and PLY I/O.

The map is reached only through callables, so this works with any model:

* ``sdf_fn(points: torch [N,3] metres) -> torch [N]`` signed distance in metres, zero level set
  = surface, negative inside / behind the surface;
* ``color_fn(vertices: torch [N,3]) -> torch [N,3]`` RGB in 0..1;
* ``label_fn(vertices: torch [N,3]) -> torch [N,C]`` class logits/probabilities or ``[N]`` ids.

Cameras follow ``nis_slam_core.geometry``: OpenCV axes (x right, y down, z forward), poses
camera-to-world ``[4,4]``, pixel ``(row v, col u)`` centred at integer ``(u, v)``; intrinsics
are a ``geometry.Intrinsics`` or a ``[[fx,0,cx],[0,fy,cy],[0,0,1]]`` matrix plus the image size
``(H, W)``.
"""

from __future__ import annotations

import logging
import math
import os
import re
from collections.abc import Sequence
from dataclasses import dataclass, field

import numpy as np
import torch
from scipy.sparse import coo_matrix
from scipy.sparse.csgraph import connected_components
from skimage import measure

from nis_slam_core.geometry import Intrinsics
from nis_slam_core.sparse_volume import PointFilter, TensorFn, sample_sdf_volume

log = logging.getLogger(__name__)

UNKNOWN_LABEL = -1
"""Vertex label meaning "no class" (no ``label_fn`` given, or unlabelled in a file)."""

DEFAULT_VERTEX_COLOR = (128, 128, 128)
"""Vertex colour used when no ``color_fn`` is given."""


@dataclass
class SemanticMesh:
    """Triangle mesh with per-vertex colour and class id, in world metres.

    vertices: float32 [N,3]; faces: int64 [M,3] indices into vertices;
    colors: uint8 [N,3] (default grey); labels: int32 [N] class ids (default ``UNKNOWN_LABEL``);
    class_names: optional name per class id; class_colors: optional uint8 [C,3] palette.
    """

    vertices: np.ndarray
    faces: np.ndarray
    colors: np.ndarray | None = None
    labels: np.ndarray | None = None
    class_names: tuple[str, ...] | None = None
    class_colors: np.ndarray | None = None

    def __post_init__(self) -> None:
        self.vertices = np.ascontiguousarray(self.vertices, dtype=np.float32).reshape(-1, 3)
        self.faces = np.ascontiguousarray(self.faces, dtype=np.int64).reshape(-1, 3)
        n = len(self.vertices)
        if self.colors is None:
            self.colors = np.tile(np.array(DEFAULT_VERTEX_COLOR, np.uint8), (n, 1))
        if self.labels is None:
            self.labels = np.full(n, UNKNOWN_LABEL, np.int32)
        self.colors = np.ascontiguousarray(self.colors, dtype=np.uint8).reshape(-1, 3)
        self.labels = np.ascontiguousarray(self.labels, dtype=np.int32).reshape(-1)
        if len(self.colors) != n or len(self.labels) != n:
            raise ValueError(
                f"SemanticMesh: {n} vertices but {len(self.colors)} colours, {len(self.labels)} labels"
            )
        if len(self.faces) and (self.faces.min() < 0 or self.faces.max() >= n):
            raise ValueError("SemanticMesh: face index out of range")
        if self.class_names is not None:
            self.class_names = tuple(str(s) for s in self.class_names)
        if self.class_colors is not None:
            self.class_colors = np.ascontiguousarray(self.class_colors, dtype=np.uint8).reshape(-1, 3)

    @property
    def num_vertices(self) -> int:
        return len(self.vertices)

    @property
    def num_faces(self) -> int:
        return len(self.faces)

    @property
    def is_empty(self) -> bool:
        return self.num_faces == 0

    def submesh(self, face_mask: np.ndarray) -> SemanticMesh:
        """Mesh of the selected faces (bool [M] or indices), unreferenced vertices dropped."""
        faces = self.faces[face_mask]
        used = np.unique(faces)
        remap = np.full(self.num_vertices, -1, np.int64)
        remap[used] = np.arange(len(used))
        return SemanticMesh(
            self.vertices[used],
            remap[faces],
            self.colors[used],
            self.labels[used],
            self.class_names,
            self.class_colors,
        )


@dataclass
class ObjectMesh:
    """One object: a connected piece of a single class. ``vertices``/``faces`` mirror ``mesh``."""

    class_id: int
    mesh: SemanticMesh = field(repr=False)

    @property
    def vertices(self) -> np.ndarray:
        return self.mesh.vertices

    @property
    def faces(self) -> np.ndarray:
        return self.mesh.faces


def empty_mesh(class_names: Sequence[str] | None = None, class_colors=None) -> SemanticMesh:
    """A mesh with no vertices and no faces."""
    return SemanticMesh(np.zeros((0, 3), np.float32), np.zeros((0, 3), np.int64),
                        class_names=class_names, class_colors=class_colors)


# --------------------------------------------------------------------------------------------
# Extraction
# --------------------------------------------------------------------------------------------


def grid_shape(bounds: np.ndarray, voxel_size: float | None = None,
               resolution: int | None = None) -> tuple[tuple[int, int, int], float]:
    """Sample counts per axis and spacing for a grid over ``bounds`` [2,3] metres.

    Exactly one of ``voxel_size`` (metres) or ``resolution`` (samples along the longest axis)
    is given. The grid starts at ``bounds[0]`` and covers ``bounds[1]`` (it may overshoot it by
    less than one voxel).
    """
    bounds = np.asarray(bounds, dtype=np.float64)
    if bounds.shape != (2, 3) or not np.all(np.isfinite(bounds)):
        raise ValueError(f"bounds must be a finite (2,3) array, got {bounds.shape}")
    extent = bounds[1] - bounds[0]
    if np.any(extent <= 0):
        raise ValueError(f"bounds must have max > min on every axis, got {bounds.tolist()}")
    if (voxel_size is None) == (resolution is None):
        raise ValueError("give exactly one of voxel_size or resolution")
    if resolution is not None:
        if int(resolution) < 2:
            raise ValueError("resolution must be >= 2")
        voxel_size = float(extent.max()) / (int(resolution) - 1)
    voxel_size = float(voxel_size)
    if not voxel_size > 0:
        raise ValueError("voxel_size must be > 0")
    shape = tuple(int(math.ceil(e / voxel_size - 1e-9)) + 1 for e in extent)
    return (max(shape[0], 2), max(shape[1], 2), max(shape[2], 2)), voxel_size


def _eval_chunked(fn: TensorFn, points: np.ndarray | None, chunk: int, device: torch.device,
                  *, grid: tuple[np.ndarray, tuple[int, int, int], float] | None = None) -> np.ndarray:
    """Evaluate ``fn`` on points (float32 [N,3]) or on grid samples, chunk by chunk, no grad."""
    if grid is not None:
        origin, shape, voxel = grid
        total = shape[0] * shape[1] * shape[2]
        origin_t = torch.as_tensor(origin, dtype=torch.float32, device=device)
    else:
        total = len(points)
    result: np.ndarray | None = None
    with torch.no_grad():
        for start in range(0, total, chunk):
            stop = min(start + chunk, total)
            if grid is not None:
                flat = torch.arange(start, stop, device=device)
                k = flat % shape[2]
                j = (flat // shape[2]) % shape[1]
                i = flat // (shape[1] * shape[2])
                pts = origin_t + torch.stack([i, j, k], dim=1).to(torch.float32) * voxel
            else:
                pts = torch.as_tensor(points[start:stop], dtype=torch.float32, device=device)
            out = fn(pts)
            if not isinstance(out, torch.Tensor):
                out = torch.as_tensor(np.asarray(out))
            if out.shape[0] != stop - start:
                raise ValueError(
                    f"callable returned {tuple(out.shape)} for {stop - start} points"
                )
            out_np = out.detach().to("cpu").numpy()
            if result is None:  # allocated once, so peak memory is the output plus one chunk
                result = np.empty((total,) + out_np.shape[1:], out_np.dtype)
            elif out_np.shape[1:] != result.shape[1:]:
                raise ValueError(f"callable returned shape {out_np.shape[1:]} per point after "
                                 f"{result.shape[1:]}")
            result[start:stop] = out_np
    return np.zeros((0,), np.float32) if result is None else result


def extract_mesh(
    sdf_fn: TensorFn,
    bounds: np.ndarray,
    *,
    voxel_size: float | None = None,
    resolution: int | None = None,
    color_fn: TensorFn | None = None,
    label_fn: TensorFn | None = None,
    chunk: int = 65536,
    level: float = 0.0,
    device: str | torch.device = "cpu",
    class_names: Sequence[str] | None = None,
    class_colors: np.ndarray | None = None,
    band: float | None = None,
    keep: PointFilter | None = None,
) -> SemanticMesh:
    """Marching cubes on ``sdf_fn`` sampled over ``bounds`` [2,3] metres.

    ``band``: an ``sdf_fn`` value at least this far from ``level`` means the surface is more
    than sqrt(3) voxels away; ``keep``: points [N,3] -> bool [N], where faces matter (e.g.
    what some camera sees; faces far from it are left out, so cull the result to the same).
    With either, the SDF is evaluated only where a face can be and matters
    (:func:`~nis_slam_core.sparse_volume.sample_sdf_volume`); without, at every grid point.

    The SDF is evaluated in chunks of ``chunk`` points under ``torch.no_grad`` (the grid points
    are generated per chunk, so memory is the float32 volume plus one chunk). Non-finite SDF
    values are treated as far outside (set to the largest finite magnitude) and their count is
    logged. A volume with no crossing of ``level`` gives an empty mesh and a log line, not an
    exception. Faces are wound counter-clockwise seen from the positive (outside) side.
    Vertices are float32 world metres; colours from ``color_fn`` (0..1, clamped, non-finite ->
    0); labels are the argmax of ``label_fn``'s [N,C] output or its [N] ids.
    """
    if chunk < 1:
        raise ValueError("chunk must be >= 1")
    device = torch.device(device)
    bounds = np.asarray(bounds, dtype=np.float64)
    shape, voxel = grid_shape(bounds, voxel_size, resolution)

    def evaluate(fn: TensorFn, points: np.ndarray | None, grid=None) -> np.ndarray:
        return _eval_chunked(fn, points, chunk, device, grid=grid)

    sampled = sample_sdf_volume(sdf_fn, bounds[0], shape, voxel, evaluate, band=band, keep=keep, level=level)
    volume = sampled.volume
    log.debug("extract_mesh: SDF at %d of %d grid points", sampled.evaluated, volume.size)
    bad = ~np.isfinite(volume)
    num_bad = int(bad.sum())
    if num_bad:
        finite = volume[~bad]
        far = float(np.abs(finite).max()) if finite.size else 1.0
        volume[bad] = max(far, voxel) + abs(level)
        log.warning("extract_mesh: %d of %d SDF values were non-finite; treated as outside",
                    num_bad, volume.size)
    if not (volume.min() < level < volume.max()):
        log.warning("extract_mesh: SDF has no crossing of level %.4g in bounds %s "
                    "(range %.4g..%.4g); returning an empty mesh",
                    level, bounds.tolist(), float(volume.min()), float(volume.max()))
        return empty_mesh(class_names, class_colors)
    verts, faces, _, _ = measure.marching_cubes(
        volume, level=level, spacing=(voxel, voxel, voxel), allow_degenerate=False, mask=sampled.mask
    )
    verts = (verts + bounds[0]).astype(np.float32)
    colors = labels = None
    if color_fn is not None:
        rgb = _eval_chunked(color_fn, verts, chunk, device).astype(np.float32)
        if rgb.shape != (len(verts), 3):
            raise ValueError(f"color_fn must return [N,3], got {rgb.shape}")
        non_finite = ~np.isfinite(rgb)
        if non_finite.any():
            log.warning("extract_mesh: %d non-finite colour values set to 0",
                        int(non_finite.sum()))
            rgb[non_finite] = 0.0
        colors = np.round(np.clip(rgb, 0.0, 1.0) * 255.0).astype(np.uint8)
    if label_fn is not None:
        out = _eval_chunked(label_fn, verts, chunk, device)
        if out.ndim == 2:
            labels = np.argmax(out, axis=1)
            bad_rows = ~np.all(np.isfinite(out), axis=1)
            if bad_rows.any():
                log.warning("extract_mesh: %d vertices with non-finite class scores "
                            "labelled %d", int(bad_rows.sum()), UNKNOWN_LABEL)
                labels[bad_rows] = UNKNOWN_LABEL
        elif out.ndim == 1:
            if np.issubdtype(out.dtype, np.floating):
                raise ValueError("label_fn returning [N] must give integer class ids")
            labels = out
        else:
            raise ValueError(f"label_fn must return [N,C] or [N], got {out.shape}")
    return SemanticMesh(verts, faces.astype(np.int64), colors, labels, class_names, class_colors)


# --------------------------------------------------------------------------------------------
# Semantic colouring and objects
# --------------------------------------------------------------------------------------------


def default_palette(num_classes: int) -> np.ndarray:
    """Deterministic, distinct uint8 [C,3] colours: the PASCAL VOC bit-interleaved colormap
    from its entry 1 on, so no class is black (black is left for unknown)."""
    palette = np.zeros((num_classes, 3), np.uint8)
    for c in range(num_classes):
        r = g = b = 0
        cid = c + 1
        for shift in range(7, -1, -1):
            r |= (cid & 1) << shift
            g |= ((cid >> 1) & 1) << shift
            b |= ((cid >> 2) & 1) << shift
            cid >>= 3
        palette[c] = (r, g, b)
    return palette


def semantic_colored(mesh: SemanticMesh, palette: np.ndarray | None = None,
                     unknown_color: tuple[int, int, int] = (0, 0, 0)) -> SemanticMesh:
    """Copy of ``mesh`` coloured by class: ``palette`` [C,3] uint8, else ``mesh.class_colors``,
    else ``default_palette``. Labels outside the palette (and ``UNKNOWN_LABEL``) get
    ``unknown_color``."""
    if palette is None:
        palette = mesh.class_colors
    if palette is None:
        top = int(mesh.labels.max()) + 1 if mesh.num_vertices else 0
        palette = default_palette(max(top, 1))
    palette = np.asarray(palette, dtype=np.uint8).reshape(-1, 3)
    labels = mesh.labels
    known = (labels >= 0) & (labels < len(palette))
    colors = np.tile(np.asarray(unknown_color, np.uint8), (mesh.num_vertices, 1))
    colors[known] = palette[labels[known]]
    return SemanticMesh(mesh.vertices.copy(), mesh.faces.copy(), colors, mesh.labels.copy(),
                        mesh.class_names, mesh.class_colors)


def face_label_components(faces: np.ndarray, face_labels: np.ndarray) -> np.ndarray:
    """Component id per face (int64 [M]): faces are joined when they share a vertex index and
    have the same label. Connectivity is by shared vertex *indices* (merge duplicated vertices
    first for meshes that do not share them)."""
    faces = np.asarray(faces, dtype=np.int64).reshape(-1, 3)
    face_labels = np.asarray(face_labels).reshape(-1)
    m = len(faces)
    if len(face_labels) != m:
        raise ValueError(f"{m} faces but {len(face_labels)} face labels")
    if m == 0:
        return np.zeros(0, np.int64)
    # Bipartite graph: face nodes [0, m) and one node per (vertex, label) pair.
    _, label_idx = np.unique(face_labels, return_inverse=True)
    keys = faces * (label_idx.max() + 1) + label_idx[:, None]
    _, key_idx = np.unique(keys.reshape(-1), return_inverse=True)
    rows = np.repeat(np.arange(m), 3)
    cols = m + key_idx
    n_nodes = m + int(key_idx.max()) + 1
    graph = coo_matrix((np.ones(len(rows), np.int8), (rows, cols)), shape=(n_nodes, n_nodes))
    _, comp = connected_components(graph, directed=False)
    _, face_comp = np.unique(comp[:m], return_inverse=True)
    return face_comp.astype(np.int64)


def split_objects(mesh: SemanticMesh, min_faces: int = 50,
                  ignore_labels: Sequence[int] = (UNKNOWN_LABEL,)) -> list[ObjectMesh]:
    """Per-object meshes: connected components of faces whose three vertices share one class.

    Faces with mixed vertex classes, classes in ``ignore_labels`` and components with fewer
    than ``min_faces`` faces are dropped. Sorted by class id, then by size (largest first).
    """
    if mesh.is_empty:
        return []
    vl = mesh.labels[mesh.faces]
    uniform = (vl[:, 0] == vl[:, 1]) & (vl[:, 1] == vl[:, 2]) & ~np.isin(vl[:, 0], ignore_labels)
    idx = np.nonzero(uniform)[0]
    if len(idx) == 0:
        return []
    comp = face_label_components(mesh.faces[idx], vl[idx, 0])
    counts = np.bincount(comp)
    objects = []
    for c in np.nonzero(counts >= min_faces)[0]:
        sel = idx[comp == c]
        objects.append(ObjectMesh(int(vl[sel[0], 0]), mesh.submesh(sel)))
    objects.sort(key=lambda o: (o.class_id, -o.mesh.num_faces))
    return objects


# --------------------------------------------------------------------------------------------
# Visibility culling
# --------------------------------------------------------------------------------------------


def camera_matrices(intrinsics: Intrinsics | Sequence[Intrinsics] | np.ndarray,
                    image_size: tuple[int, int] | None, num_cameras: int
                    ) -> tuple[np.ndarray, tuple[int, int]]:
    """Per-camera 3x3 matrices [K,3,3] and the image size (H, W).

    ``intrinsics`` is an ``Intrinsics`` (or one per camera, all of one image size; lens
    distortion is ignored), with ``image_size`` omitted or equal to its (height, width); or a
    (3,3) / (K,3,3) array, with ``image_size`` = (H, W) required.
    """
    if isinstance(intrinsics, Intrinsics):
        intrinsics = [intrinsics]
    if isinstance(intrinsics, (list, tuple)) and intrinsics and isinstance(intrinsics[0], Intrinsics):
        sizes = {(i.height, i.width) for i in intrinsics}
        if len(sizes) != 1:
            raise ValueError(f"cameras of different image sizes {sorted(sizes)}")
        size = sizes.pop()
        if image_size is not None and tuple(int(x) for x in image_size) != size:
            raise ValueError(f"image_size {tuple(image_size)} != intrinsics (H, W) {size}")
        ks = np.stack([i.K for i in intrinsics])
    else:
        if image_size is None:
            raise ValueError("image_size (H, W) is required with an intrinsics matrix")
        size = (int(image_size[0]), int(image_size[1]))
        ks = np.asarray(intrinsics, dtype=np.float64)
    if ks.shape in ((3, 3), (1, 3, 3)):
        ks = np.broadcast_to(ks.reshape(3, 3), (num_cameras, 3, 3))
    if ks.shape != (num_cameras, 3, 3):
        raise ValueError(f"intrinsics must be (3,3) or ({num_cameras},3,3), got {ks.shape}")
    if size[0] < 1 or size[1] < 1:
        raise ValueError(f"image size must be positive, got {size}")
    return ks, size


def visible_mask(
    points: np.ndarray,
    poses_c2w: np.ndarray,
    intrinsics: Intrinsics | Sequence[Intrinsics] | np.ndarray,
    image_size: tuple[int, int] | None = None,
    *,
    depth_maps: Sequence[np.ndarray] | np.ndarray | None = None,
    depth_margin: float = 0.05,
    min_depth: float = 1e-3,
    max_depth: float = math.inf,
) -> np.ndarray:
    """bool [N]: the point is seen by at least one camera.

    Cameras: poses_c2w [K,4,4] and intrinsics as in ``camera_matrices``. A camera sees a point
    when its camera-frame depth z is in ``[min_depth, max_depth]``, it projects inside the
    image (H, W) (pixel centres at integers, so ``-0.5 <= u < W-0.5``) and, if ``depth_maps``
    ([K,H,W] metres) are given, it is not more than ``depth_margin`` behind the depth at its
    nearest pixel: ``z <= D + depth_margin``.
    Depth pixels that are NaN or <= 0 are "no measurement" and see nothing; ``+inf`` means
    "nothing there" (rendered background) and sees everything along the ray.
    """
    pts = np.asarray(points, dtype=np.float64).reshape(-1, 3)
    poses = np.asarray(poses_c2w, dtype=np.float64).reshape(-1, 4, 4)
    k = len(poses)
    ks, (h, w) = camera_matrices(intrinsics, image_size, k)
    if depth_maps is not None and len(depth_maps) != k:
        raise ValueError(f"{k} poses but {len(depth_maps)} depth maps")
    if not np.all(np.isfinite(poses)):
        raise ValueError("poses_c2w contain non-finite values")
    seen = np.zeros(len(pts), bool)
    for i in range(k):
        todo = np.nonzero(~seen)[0]
        if len(todo) == 0:
            break
        rot, t = poses[i, :3, :3], poses[i, :3, 3]
        pc = (pts[todo] - t) @ rot  # R^T (p - t), row vectors
        z = pc[:, 2]
        ok = (z >= min_depth) & (z <= max_depth)
        zs = np.where(ok, z, 1.0)
        u = ks[i, 0, 0] * pc[:, 0] / zs + ks[i, 0, 2]
        v = ks[i, 1, 1] * pc[:, 1] / zs + ks[i, 1, 2]
        ok &= (u >= -0.5) & (u < w - 0.5) & (v >= -0.5) & (v < h - 0.5)
        if depth_maps is not None:
            depth = np.asarray(depth_maps[i])
            if depth.shape != (h, w):
                raise ValueError(f"depth map {i} has shape {depth.shape}, expected {(h, w)}")
            col = np.clip(np.floor(u + 0.5).astype(np.int64), 0, w - 1)
            row = np.clip(np.floor(v + 0.5).astype(np.int64), 0, h - 1)
            d = depth[row, col].astype(np.float64)
            ok &= (d > 0) & (z <= d + depth_margin)  # NaN, 0, <0: no measurement
        seen[todo[ok]] = True
    return seen


def cull_mesh(
    mesh: SemanticMesh,
    poses_c2w: np.ndarray,
    intrinsics: Intrinsics | Sequence[Intrinsics] | np.ndarray,
    image_size: tuple[int, int] | None = None,
    *,
    depth_maps: Sequence[np.ndarray] | np.ndarray | None = None,
    depth_margin: float = 0.05,
    min_depth: float = 1e-3,
    max_depth: float = math.inf,
) -> SemanticMesh:
    """Keep only faces whose three vertices are all seen by some camera (``visible_mask``);
    unreferenced vertices are dropped (NICE-SLAM's culling rule)."""
    if mesh.is_empty:
        return mesh
    seen = visible_mask(mesh.vertices, poses_c2w, intrinsics, image_size,
                        depth_maps=depth_maps, depth_margin=depth_margin,
                        min_depth=min_depth, max_depth=max_depth)
    return mesh.submesh(seen[mesh.faces].all(axis=1))


# --------------------------------------------------------------------------------------------
# PLY
# --------------------------------------------------------------------------------------------

_PLY_TYPES = {
    "char": "i1", "int8": "i1", "uchar": "u1", "uint8": "u1",
    "short": "i2", "int16": "i2", "ushort": "u2", "uint16": "u2",
    "int": "i4", "int32": "i4", "uint": "u4", "uint32": "u4",
    "float": "f4", "float32": "f4", "double": "f8", "float64": "f8",
}
_SAFE_NAME = re.compile(r"^[^\r\n]*$")


def write_ply(path: str | os.PathLike, mesh: SemanticMesh) -> None:
    """Binary little-endian PLY: vertex x y z (float), red green blue (uchar), label (int);
    face vertex_indices (list uchar int). Class names/colours go in ``comment`` lines
    (``comment class <id> <r> <g> <b> <name>``)."""
    n, m = mesh.num_vertices, mesh.num_faces
    header = ["ply", "format binary_little_endian 1.0", "comment nis_slam semantic mesh"]
    names = mesh.class_names or ()
    colors = mesh.class_colors if mesh.class_colors is not None else np.zeros((0, 3), np.uint8)
    for c in range(max(len(names), len(colors))):
        name = names[c] if c < len(names) else ""
        if not _SAFE_NAME.match(name):
            raise ValueError(f"class name {name!r} contains a line break")
        rgb = colors[c] if c < len(colors) else (0, 0, 0)
        header.append(f"comment class {c} {int(rgb[0])} {int(rgb[1])} {int(rgb[2])} {name}".rstrip())
    header.append(f"comment class_info names={len(names)} colors={len(colors)}")
    header += [
        f"element vertex {n}",
        "property float x", "property float y", "property float z",
        "property uchar red", "property uchar green", "property uchar blue",
        "property int label",
        f"element face {m}",
        "property list uchar int vertex_indices",
        "end_header",
    ]
    vdt = np.dtype([("x", "<f4"), ("y", "<f4"), ("z", "<f4"), ("red", "u1"), ("green", "u1"),
                    ("blue", "u1"), ("label", "<i4")])
    vert = np.empty(n, vdt)
    vert["x"], vert["y"], vert["z"] = mesh.vertices.T
    vert["red"], vert["green"], vert["blue"] = mesh.colors.T
    vert["label"] = mesh.labels
    fdt = np.dtype([("n", "u1"), ("idx", "<i4", (3,))])
    face = np.empty(m, fdt)
    face["n"] = 3
    if m and mesh.faces.max() > np.iinfo(np.int32).max:
        raise ValueError("too many vertices for int32 PLY face indices")
    face["idx"] = mesh.faces
    with open(path, "wb") as f:
        f.write(("\n".join(header) + "\n").encode("utf-8"))
        f.write(vert.tobytes())
        f.write(face.tobytes())


def _parse_ply_header(f) -> tuple[str, list[tuple[str, int, list]], list[str]]:
    first = f.readline()
    if first.strip() != b"ply":
        raise ValueError("not a PLY file")
    fmt = None
    elements: list[tuple[str, int, list]] = []
    comments: list[str] = []
    while True:
        line = f.readline()
        if not line:
            raise ValueError("PLY header has no end_header")
        parts = line.decode("ascii", errors="replace").strip().split()
        if not parts:
            continue
        key = parts[0]
        if key == "end_header":
            break
        try:
            if key == "format":
                fmt = parts[1]
            elif key == "comment":
                comments.append(line.decode("utf-8", errors="replace").rstrip("\r\n")[len("comment "):])
            elif key == "element":
                elements.append((parts[1], int(parts[2]), []))
            elif key == "property":
                if not elements:
                    raise ValueError("PLY property before any element")
                if parts[1] == "list":
                    elements[-1][2].append((parts[4], "list", _PLY_TYPES[parts[2]], _PLY_TYPES[parts[3]]))
                else:
                    elements[-1][2].append((parts[2], "scalar", _PLY_TYPES[parts[1]], None))
        except (IndexError, KeyError, ValueError) as exc:
            raise ValueError(f"malformed PLY header line {line!r}: {exc}") from None
    if fmt is None:
        raise ValueError("PLY header has no format line")
    return fmt, elements, comments


def read_ply(path: str | os.PathLike) -> SemanticMesh:
    """Read a binary (little or big endian) triangle PLY, e.g. one written by ``write_ply``.

    Uses x y z; red green blue and label when present (else defaults); triangle faces only
    (``vertex_indices`` or ``vertex_index``). Class names/colours are restored from the
    comments ``write_ply`` writes.
    """
    with open(path, "rb") as f:
        fmt, elements, comments = _parse_ply_header(f)
        if fmt == "binary_little_endian":
            order = "<"
        elif fmt == "binary_big_endian":
            order = ">"
        else:
            raise ValueError(f"unsupported PLY format {fmt!r} (binary only)")
        data = f.read()
    offset = 0
    vertex = face = None
    for name, count, props in elements:
        if any(kind == "list" for _, kind, _, _ in props):
            if name != "face":
                raise ValueError(f"unsupported list property in element {name!r}")
            fields = []
            for pname, kind, t, it in props:
                if kind == "list":
                    fields += [(pname + "__n", order + t), (pname, order + it, (3,))]
                else:
                    fields.append((pname, order + t))
        else:
            fields = [(pname, order + t) for pname, _, t, _ in props]
        dt = np.dtype(fields)
        if offset + dt.itemsize * count > len(data):
            raise ValueError(f"PLY file truncated in element {name!r}")
        arr = np.frombuffer(data, dtype=dt, count=count, offset=offset)
        offset += dt.itemsize * count
        if name == "vertex":
            vertex = arr
        elif name == "face":
            face = arr
    if vertex is None:
        raise ValueError("PLY has no vertex element")
    names = vertex.dtype.names
    for axis in ("x", "y", "z"):
        if axis not in names:
            raise ValueError(f"PLY vertex has no {axis!r} property")
    verts = np.stack([vertex["x"], vertex["y"], vertex["z"]], axis=1).astype(np.float32)
    colors = None
    if all(c in names for c in ("red", "green", "blue")):
        colors = np.stack([vertex["red"], vertex["green"], vertex["blue"]], axis=1)
    labels = vertex["label"].astype(np.int32) if "label" in names else None
    faces = np.zeros((0, 3), np.int64)
    if face is not None and len(face):
        key = next((k for k in ("vertex_indices", "vertex_index") if k in face.dtype.names), None)
        if key is None:
            raise ValueError("PLY face element has no vertex_indices list")
        if np.any(face[key + "__n"] != 3):
            raise ValueError("PLY has non-triangle faces (only triangles are supported)")
        faces = face[key].astype(np.int64)
    class_names, class_colors = _classes_from_comments(comments)
    return SemanticMesh(verts, faces, colors, labels, class_names, class_colors)


def _classes_from_comments(comments: list[str]) -> tuple[tuple[str, ...] | None, np.ndarray | None]:
    entries: dict[int, tuple[tuple[int, int, int], str]] = {}
    n_names = n_colors = 0
    for c in comments:
        parts = c.split(" ", 5)
        if len(parts) >= 5 and parts[0] == "class" and parts[1].isdigit():
            rgb = (int(parts[2]), int(parts[3]), int(parts[4]))
            entries[int(parts[1])] = (rgb, parts[5] if len(parts) > 5 else "")
        elif c.startswith("class_info "):
            kv = dict(p.split("=", 1) for p in c.split()[1:] if "=" in p)
            n_names, n_colors = int(kv.get("names", 0)), int(kv.get("colors", 0))
    names = tuple(entries[i][1] if i in entries else "" for i in range(n_names)) or None
    colors = (np.array([entries[i][0] if i in entries else (0, 0, 0) for i in range(n_colors)],
                       np.uint8) if n_colors else None)
    return names, colors
