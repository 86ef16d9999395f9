"""Augmented reality: composite a virtual mesh into a real frame, occluded by the map.

Paper Sec. AR Application: with the camera pose from tracking and a dense depth map rendered
from the implicit map (holes filled, no sensor noise), a virtual object is drawn only where it
is nearer than the reconstructed scene. Here:

1. :func:`load_virtual_object` reads any mesh trimesh reads (PLY, OBJ, ...), with its vertex,
   face or texture colours, and places its bounding-box centre at a world point.
2. :func:`rasterize_object` z-buffers it in numpy (perspective-correct depth and vertex
   colour, Lambert shading from the face normals with a head light).
3. :func:`composite` renders the map's depth (``view_render``) only on the object's pixels and
   keeps the object where ``object depth < map depth`` (or where the map has no surface).

Cameras follow ``nis_slam_core.geometry``: OpenCV axes, camera-to-world poses, metres.
"""

from __future__ import annotations

from dataclasses import dataclass, replace
from pathlib import Path

import numpy as np

from .geometry import Intrinsics, ray_directions
from .model import ImplicitMap
from .view_render import ViewRenderOptions, render_pixels

DEFAULT_OBJECT_COLOR = (230, 120, 40)
"""RGB of a virtual object whose file carries no colours."""

_PIXEL_BUDGET = 1 << 21  # candidate (triangle, pixel) pairs rasterised at once


@dataclass
class VirtualObject:
    """A coloured triangle mesh in world metres: vertices float64 [N,3], faces int64 [M,3],
    colors uint8 [N,3] per vertex."""

    vertices: np.ndarray
    faces: np.ndarray
    colors: np.ndarray

    def __post_init__(self) -> None:
        self.vertices = np.asarray(self.vertices, np.float64).reshape(-1, 3)
        self.faces = np.asarray(self.faces, np.int64).reshape(-1, 3)
        self.colors = np.asarray(self.colors, np.uint8).reshape(-1, 3)
        n = len(self.vertices)
        if len(self.colors) != n:
            raise ValueError(f"VirtualObject: {n} vertices but {len(self.colors)} colours")
        if len(self.faces) == 0:
            raise ValueError("VirtualObject: the mesh has no faces")
        if self.faces.min() < 0 or self.faces.max() >= n:
            raise ValueError("VirtualObject: face index out of range")
        if not np.all(np.isfinite(self.vertices)):
            raise ValueError("VirtualObject: non-finite vertex coordinates")

    def placed(self, at, scale: float = 1.0) -> VirtualObject:
        """Copy scaled by ``scale`` about its bounding-box centre, which is moved to ``at``
        (world metres [3])."""
        at = np.asarray(at, np.float64).reshape(3)
        if not (np.all(np.isfinite(at)) and np.isfinite(scale) and scale > 0):
            raise ValueError(f"placement needs a finite position and a scale > 0, got {at.tolist()}, {scale}")
        centre = (self.vertices.min(0) + self.vertices.max(0)) / 2
        return VirtualObject((self.vertices - centre) * scale + at, self.faces, self.colors)


def load_virtual_object(path: str | Path, color: tuple[int, int, int] | None = None) -> VirtualObject:
    """Read a mesh file (any format trimesh reads; scenes are merged into one mesh).

    Vertex colours come from the file (face colours and textures are converted to vertex
    colours); a file without colours, or any file when ``color`` (RGB 0..255) is given, is
    drawn in one colour (``DEFAULT_OBJECT_COLOR`` by default).
    """
    import trimesh

    path = Path(path)
    if not path.is_file():
        raise FileNotFoundError(f"object mesh not found: {path}")
    try:
        mesh = trimesh.load(path, force="mesh", process=False)
    except Exception as exc:  # trimesh raises many types for unreadable files
        raise ValueError(f"{path}: cannot read the mesh ({exc})") from exc
    if not isinstance(mesh, trimesh.Trimesh) or len(mesh.faces) == 0:
        raise ValueError(f"{path}: no triangles in the file")
    n = len(mesh.vertices)
    rgb = None
    if color is None and mesh.visual.kind is not None:
        visual = mesh.visual.to_color() if mesh.visual.kind == "texture" else mesh.visual
        rgb = np.asarray(visual.vertex_colors)[:, :3]
    if rgb is None or len(rgb) != n:
        rgb = np.tile(np.asarray(color or DEFAULT_OBJECT_COLOR, np.uint8), (n, 1))
    return VirtualObject(np.asarray(mesh.vertices), np.asarray(mesh.faces), rgb)


@dataclass
class ObjectRaster:
    """The object seen by one camera: depth float32 [H,W] metres (inf = not covered), color
    uint8 [H,W,3] shaded (0 where not covered)."""

    depth: np.ndarray
    color: np.ndarray

    @property
    def mask(self) -> np.ndarray:
        """bool [H,W]: pixels the object covers."""
        return np.isfinite(self.depth)


def rasterize_object(obj: VirtualObject, pose: np.ndarray, camera: Intrinsics, near: float = 1e-3,
                     ambient: float = 0.35) -> ObjectRaster:
    """Z-buffer rasterisation of ``obj`` at ``pose`` [4,4] camera-to-world.

    A pixel is covered when its centre lies inside a projected triangle (edges inclusive);
    depth (camera z) and vertex colours are interpolated perspective-correctly. Triangles with
    a vertex nearer than ``near`` are skipped (no near-plane clipping). Shading is
    ``ambient + (1 - ambient) * |cos|`` of the face normal and the viewing ray.
    """
    h, w = camera.height, camera.width
    pose = np.asarray(pose, np.float64)
    pc = (obj.vertices - pose[:3, 3]) @ pose[:3, :3]
    z = pc[:, 2]
    zs = np.where(z > near, z, 1.0)
    u = camera.fx * pc[:, 0] / zs + camera.cx
    v = camera.fy * pc[:, 1] / zs + camera.cy
    faces = obj.faces
    fu, fv, fz = u[faces], v[faces], z[faces]
    umin = np.maximum(np.ceil(fu.min(1)), 0)
    umax = np.minimum(np.floor(fu.max(1)), w - 1)
    vmin = np.maximum(np.ceil(fv.min(1)), 0)
    vmax = np.minimum(np.floor(fv.max(1)), h - 1)
    area2 = (fu[:, 1] - fu[:, 0]) * (fv[:, 2] - fv[:, 0]) - (fu[:, 2] - fu[:, 0]) * (fv[:, 1] - fv[:, 0])
    ok = np.all(fz > near, axis=1) & (umax >= umin) & (vmax >= vmin) & (np.abs(area2) > 1e-12)
    depth = np.full(h * w, np.inf)
    face_of = np.full(h * w, -1, np.int64)
    bary = np.zeros((h * w, 3))
    tri = np.nonzero(ok)[0]
    if len(tri):
        side = (np.maximum(umax[tri] - umin[tri], vmax[tri] - vmin[tri]) + 1).astype(np.int64)
        order = np.argsort(side, kind="stable")
        tri, side = tri[order], side[order]
        start = 0
        while start < len(tri):
            stop = min(len(tri), start + max(1, _PIXEL_BUDGET // int(side[start]) ** 2))
            while stop - start > 1 and (stop - start) * int(side[stop - 1]) ** 2 > _PIXEL_BUDGET:
                stop = start + (stop - start) // 2
            _raster_chunk(tri[start:stop], int(side[stop - 1]), umin, umax, vmin, vmax,
                          fu, fv, fz, area2, w, depth, face_of, bary)
            start = stop
    covered = face_of >= 0
    color = np.zeros((h * w, 3))
    if covered.any():
        f = faces[face_of[covered]]
        color[covered] = np.einsum("pk,pkc->pc", bary[covered], obj.colors[f].astype(np.float64))
        tri_v = obj.vertices[faces[face_of[covered]]]
        normal = np.cross(tri_v[:, 1] - tri_v[:, 0], tri_v[:, 2] - tri_v[:, 0])
        normal /= np.maximum(np.linalg.norm(normal, axis=1, keepdims=True), 1e-12)
        pix = np.nonzero(covered)[0]
        ray = ray_directions(camera, pix % w, pix // w) @ pose[:3, :3].T
        ray /= np.linalg.norm(ray, axis=1, keepdims=True)
        shade = ambient + (1.0 - ambient) * np.abs((normal * ray).sum(1))
        color[covered] *= shade[:, None]
    return ObjectRaster(depth.reshape(h, w).astype(np.float32),
                        np.clip(np.round(color), 0, 255).astype(np.uint8).reshape(h, w, 3))


def _raster_chunk(tri, s, umin, umax, vmin, vmax, fu, fv, fz, area2, w, depth, face_of, bary) -> None:
    """Rasterise triangles ``tri`` (bounding boxes at most s x s pixels) into the z-buffer."""
    oy, ox = np.divmod(np.arange(s * s), s)
    px = umin[tri, None] + ox[None, :]
    py = vmin[tri, None] + oy[None, :]
    inside = (px <= umax[tri, None]) & (py <= vmax[tri, None])
    u0, u1, u2 = fu[tri, 0, None], fu[tri, 1, None], fu[tri, 2, None]
    v0, v1, v2 = fv[tri, 0, None], fv[tri, 1, None], fv[tri, 2, None]
    a = area2[tri, None]
    b0 = ((u1 - px) * (v2 - py) - (u2 - px) * (v1 - py)) / a
    b1 = ((u2 - px) * (v0 - py) - (u0 - px) * (v2 - py)) / a
    b2 = 1.0 - b0 - b1
    eps = -1e-9
    inside &= (b0 >= eps) & (b1 >= eps) & (b2 >= eps)
    rows, cols = np.nonzero(inside)
    if len(rows) == 0:
        return
    # perspective-correct: screen barycentrics / vertex depth, renormalised
    pw = np.stack([b0[rows, cols], b1[rows, cols], b2[rows, cols]], 1) / fz[tri[rows]]
    inv_z = pw.sum(1)
    zc = 1.0 / inv_z
    flat = (py[rows, cols] * w + px[rows, cols]).astype(np.int64)
    order = np.lexsort((zc, flat))  # per pixel, nearest candidate first
    flat, zc, pw, inv_z, face = flat[order], zc[order], pw[order], inv_z[order], tri[rows[order]]
    first = np.ones(len(flat), bool)
    first[1:] = flat[1:] != flat[:-1]
    flat, zc, pw, inv_z, face = flat[first], zc[first], pw[first], inv_z[first], face[first]
    nearer = zc < depth[flat]
    flat = flat[nearer]
    depth[flat] = zc[nearer]
    face_of[flat] = face[nearer]
    bary[flat] = pw[nearer] / inv_z[nearer, None]


@dataclass
class ARComposite:
    """image uint8 [H,W,3]: the frame with the object drawn where visible; visible bool [H,W]:
    object pixels shown; hidden bool [H,W]: object pixels occluded by the map; map_depth
    float32 [H,W]: rendered map depth on the object's pixels (0 = no surface; 0 elsewhere)."""

    image: np.ndarray
    visible: np.ndarray
    hidden: np.ndarray
    map_depth: np.ndarray

    def as_report(self) -> dict[str, int]:
        return {"object_pixels": int(self.visible.sum() + self.hidden.sum()),
                "visible_pixels": int(self.visible.sum()), "hidden_pixels": int(self.hidden.sum())}


def composite(model: ImplicitMap, pose: np.ndarray, camera: Intrinsics, background: np.ndarray,
              objects: list[VirtualObject], opts: ViewRenderOptions = ViewRenderOptions(),
              margin: float = 0.0) -> ARComposite:
    """Draw ``objects`` into ``background`` (uint8 [H,W,3], the frame seen from ``pose`` [4,4]
    with ``camera``), each pixel only where the nearest object surface is nearer than the map's
    rendered depth minus ``margin`` (metres) or the map has no surface there. The map is
    rendered (depth only) on the object pixels alone."""
    h, w = camera.height, camera.width
    background = np.asarray(background)
    if background.shape != (h, w, 3) or background.dtype != np.uint8:
        raise ValueError(f"background must be uint8 [{h},{w},3], got {background.dtype} {background.shape}")
    if not objects:
        raise ValueError("composite needs at least one virtual object")
    rasters = [rasterize_object(o, pose, camera) for o in objects]
    depth = np.stack([r.depth for r in rasters])
    nearest = np.argmin(depth, axis=0)
    obj_depth = np.take_along_axis(depth, nearest[None], 0)[0]
    obj_color = np.take_along_axis(np.stack([r.color for r in rasters]), nearest[None, ..., None], 0)[0]
    mask = np.isfinite(obj_depth)
    rows, cols = np.nonzero(mask)
    depth_opts = replace(opts, color=False, semantics=False, prepass=1)
    px = render_pixels(model, pose, camera, cols, rows, depth_opts)
    map_depth = np.zeros((h, w), np.float32)
    map_depth[rows, cols] = np.where(px.hit, px.depth, 0.0)
    show = np.zeros((h, w), bool)
    show[rows, cols] = ~px.hit | (obj_depth[rows, cols] < px.depth - margin)
    image = background.copy()
    image[show] = obj_color[show]
    return ARComposite(image=image, visible=show, hidden=mask & ~show, map_depth=map_depth)
