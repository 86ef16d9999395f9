"""Pictures of results: shaded mesh previews from any camera (no OpenGL needed).

A mesh is z-buffer rasterised (``eval.raster.render_depth``), shaded from the depth map's
normals, and coloured by splatting its visible vertex colours, so a person can look at a
reconstruction on a headless machine.
"""

from __future__ import annotations

import numpy as np
from scipy.ndimage import distance_transform_edt

from .eval.raster import render_depth
from .geometry import Intrinsics, backproject_pixels, look_at_pose
from .mesh import SemanticMesh


def overview_pose(mesh: SemanticMesh, up=(0.0, 0.0, 1.0), elevation: float = 0.8) -> np.ndarray:
    """A camera-to-world pose looking at the mesh's centre from outside its bounding box,
    raised along ``up`` by ``elevation`` times the box size."""
    lo, hi = mesh.vertices.min(0), mesh.vertices.max(0)
    centre, size = (lo + hi) / 2, float(np.linalg.norm(hi - lo))
    up = np.asarray(up, np.float64)
    side = np.cross(up, [1.0, 0.0, 0.0]) if abs(up[0]) < 0.9 else np.cross(up, [0.0, 1.0, 0.0])
    side /= np.linalg.norm(side)
    eye = centre + side * 0.55 * size + up * elevation * size * 0.5
    return look_at_pose(eye, centre, up)


def mesh_preview(mesh: SemanticMesh, pose: np.ndarray, camera: Intrinsics, colors: np.ndarray | None = None,
                 background: int = 255) -> np.ndarray:
    """[H,W,3] uint8 picture of ``mesh`` seen from ``pose`` (camera-to-world) with ``camera``.

    colors: per-vertex [N,3] uint8 (default: the mesh's own colours)."""
    h, w = camera.height, camera.width
    out = np.full((h, w, 3), background, np.uint8)
    if mesh.is_empty:
        return out
    depth = render_depth(mesh.vertices, mesh.faces, pose, camera).astype(np.float64)
    hit = np.isfinite(depth)
    if not hit.any():
        return out
    v, u = np.mgrid[0:h, 0:w].astype(np.float64)
    d = np.where(hit, depth, 0.0)
    pts = backproject_pixels(camera, u, v, d)
    n = np.cross(np.gradient(pts, axis=1), np.gradient(pts, axis=0))
    n /= np.maximum(np.linalg.norm(n, axis=-1, keepdims=True), 1e-12)
    view = pts / np.maximum(np.linalg.norm(pts, axis=-1, keepdims=True), 1e-12)
    shade = 0.35 + 0.65 * np.abs((n * view).sum(-1))
    # splat visible vertices' colours, then fill the gaps between them
    cols = np.asarray(mesh.colors if colors is None else colors, np.float64)
    pc = (mesh.vertices - pose[:3, 3]) @ pose[:3, :3]
    z = pc[:, 2]
    ok = z > 1e-3
    pu = np.round(camera.fx * pc[ok, 0] / z[ok] + camera.cx).astype(int)
    pv = np.round(camera.fy * pc[ok, 1] / z[ok] + camera.cy).astype(int)
    inside = (pu >= 0) & (pu < w) & (pv >= 0) & (pv < h)
    pu, pv, zc, cc = pu[inside], pv[inside], z[ok][inside], cols[ok][inside]
    visible = np.abs(zc - depth[pv, pu]) < 0.02 + 0.01 * zc
    canvas = np.zeros((h, w, 3), np.float64)
    weight = np.zeros((h, w), np.float64)
    np.add.at(canvas, (pv[visible], pu[visible]), cc[visible])
    np.add.at(weight, (pv[visible], pu[visible]), 1.0)
    if not (weight > 0).any():
        color = np.full((h, w, 3), 180.0)
    else:  # every pixel takes the colour of the nearest splatted vertex
        _, (iy, ix) = distance_transform_edt(weight == 0, return_indices=True)
        color = (canvas / np.maximum(weight, 1e-6)[..., None])[iy, ix]
    img = np.clip(color * shade[..., None], 0, 255)
    out[hit] = img[hit].astype(np.uint8)
    return out
