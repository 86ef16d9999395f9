"""Depth rendering of a triangle mesh by z-buffer rasterisation (numpy, CPU).

Used to cull reconstructed geometry hidden behind the ground-truth surface. Camera
conventions as in ``nis_slam_core.mesh`` / ``nis_slam_core.geometry``: OpenCV axes,
camera-to-world pose, pixel centres at integer (u, v); intrinsics an ``Intrinsics`` or a 3x3
matrix with ``image_size`` (H, W).
"""

from __future__ import annotations

import numpy as np

from nis_slam_core.geometry import Intrinsics
from nis_slam_core.mesh import camera_matrices

_PIXEL_BUDGET = 1 << 21  # candidate pixels processed at once


def render_depth(vertices: np.ndarray, faces: np.ndarray, pose_c2w: np.ndarray,
                 intrinsics: Intrinsics | np.ndarray, image_size: tuple[int, int] | None = None,
                 *, near: float = 1e-3) -> np.ndarray:
    """float32 [H,W] depth (camera z, metres) of the nearest surface; ``inf`` where none.

    Perspective-correct depth interpolation; a pixel is covered when its centre is inside the
    projected triangle (edges inclusive). Triangles with any vertex closer than ``near`` are
    skipped (no near-plane clipping), which can only leave pixels farther or empty.
    """
    ks, (h, w) = camera_matrices(intrinsics, image_size, 1)
    k = ks[0]
    depth = np.full(h * w, np.inf, np.float64)
    verts = np.asarray(vertices, dtype=np.float64).reshape(-1, 3)
    faces = np.asarray(faces, dtype=np.int64).reshape(-1, 3)
    pose = np.asarray(pose_c2w, dtype=np.float64)
    if len(faces) == 0:
        return depth.reshape(h, w).astype(np.float32)
    pc = (verts - pose[:3, 3]) @ pose[:3, :3]
    z = pc[:, 2]
    zs = np.where(z > near, z, 1.0)
    u = k[0, 0] * pc[:, 0] / zs + k[0, 2]
    v = k[1, 1] * pc[:, 1] / zs + k[1, 2]
    fz = z[faces]
    ok = np.all(fz > near, axis=1)
    fu, fv = u[faces], v[faces]
    umin = np.maximum(np.ceil(fu.min(1)), 0)
    umax = np.minimum(np.floor(fu.max(1)), w - 1)
    vmin = np.maximum(np.ceil(fv.min(1)), 0)
    vmax = np.minimum(np.floor(fv.max(1)), h - 1)
    area2 = (fu[:, 1] - fu[:, 0]) * (fv[:, 2] - fv[:, 0]) - (fu[:, 2] - fu[:, 0]) * (fv[:, 1] - fv[:, 0])
    ok &= (umax >= umin) & (vmax >= vmin) & (np.abs(area2) > 1e-12)
    idx = np.nonzero(ok)[0]
    if len(idx) == 0:
        return depth.reshape(h, w).astype(np.float32)
    side = np.maximum(umax[idx] - umin[idx], vmax[idx] - vmin[idx]).astype(np.int64) + 1
    order = np.argsort(side, kind="stable")
    idx, side = idx[order], side[order]
    start = 0
    while start < len(idx):
        # Sorted by box side, so a run of triangles pads to the last one's side^2 pixels.
        stop = min(len(idx), start + max(1, _PIXEL_BUDGET // int(side[start]) ** 2))
        while stop - start > 1 and (stop - start) * int(side[stop - 1]) ** 2 > _PIXEL_BUDGET:
            stop = start + (stop - start) // 2
        _raster_chunk(depth, idx[start:stop], int(side[stop - 1]), umin, umax, vmin, vmax,
                      fu, fv, fz, area2, w)
        start = stop
    return depth.reshape(h, w).astype(np.float32)


def _raster_chunk(depth, tri, s, umin, umax, vmin, vmax, fu, fv, fz, area2, w) -> None:
    oy, ox = np.divmod(np.arange(s * s), s)
    px = umin[tri, None] + ox[None, :]
    py = vmin[tri, None] + oy[None, :]
    inside = (px <= umax[tri, None]) & (py <= vmax[tri, None])
    u0, u1, u2 = fu[tri, 0, None], fu[tri, 1, None], fu[tri, 2, None]
    v0, v1, v2 = fv[tri, 0, None], fv[tri, 1, None], fv[tri, 2, None]
    a = area2[tri, None]
    # Barycentric weights of the pixel centre (edge functions / signed doubled area).
    b0 = ((u1 - px) * (v2 - py) - (u2 - px) * (v1 - py)) / a
    b1 = ((u2 - px) * (v0 - py) - (u0 - px) * (v2 - py)) / a
    b2 = 1.0 - b0 - b1
    eps = -1e-9
    inside &= (b0 >= eps) & (b1 >= eps) & (b2 >= eps)
    inv_z = b0 / fz[tri, 0, None] + b1 / fz[tri, 1, None] + b2 / fz[tri, 2, None]
    flat = (py * w + px)[inside].astype(np.int64)
    np.minimum.at(depth, flat, 1.0 / inv_z[inside])
