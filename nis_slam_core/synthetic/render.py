"""Ray-cast rendering of a synthetic :class:`~nis_slam_core.synthetic.layout.Scene`.

Rays are cast with Embree (``embreex``: as fast as Open3D's RaycastingScene, and faster than
trimesh's wrapper around the same library). Camera-frame ray directions have z = 1, so the hit distance *is* the depth along
the optical axis. Colour = texture albedo (world-fixed, mip-mapped) x view-independent
Lambertian shading from the scene's point lights plus ambient light, so a surface point has
the same colour in every view.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from nis_slam_core.datasets.synthetic import VOID_LABEL
from nis_slam_core.geometry import Intrinsics, ray_directions_grid
from nis_slam_core.synthetic.layout import Scene
from nis_slam_core.synthetic.textures import sample_texture

AMBIENT = 0.55
DIFFUSE = 0.75
LIGHT_FALLOFF = 4.0  # metres; intensity 1 / (1 + (d / falloff)^2)
MIN_GRAZING_COS = 0.2


def _embree():
    try:
        from embreex import rtcore_scene
        from embreex.mesh_construction import TriangleMesh
    except ImportError as e:  # pragma: no cover - depends on the environment
        raise ImportError(
            "the synthetic renderer needs the 'embreex' package (pip install embreex==4.4.0.post1)"
        ) from e
    return rtcore_scene, TriangleMesh


@dataclass
class RenderedView:
    """color: (H, W, 3) uint8 RGB; depth: (H, W) float64 metres (0 = no hit);
    labels: (H, W) uint8 class ids (``VOID_LABEL`` = no hit); face: (H, W) int64 index of the
    hit triangle in ``Scene.triangles()`` (-1 = none); cos: (H, W) |cos| of the incidence
    angle."""

    color: np.ndarray
    depth: np.ndarray
    labels: np.ndarray
    face: np.ndarray
    cos: np.ndarray


class Renderer:
    """Renders RGB, depth and labels of ``scene`` from camera-to-world poses."""

    def __init__(self, scene: Scene, intrinsics: Intrinsics) -> None:
        rtcore_scene, TriangleMesh = _embree()
        self.scene = scene
        self.intrinsics = intrinsics
        verts, faces, owner = scene.triangles()
        tri = verts[faces]
        self._embree = rtcore_scene.EmbreeScene()
        TriangleMesh(self._embree, np.ascontiguousarray(tri, dtype=np.float32))
        n = np.cross(tri[:, 1] - tri[:, 0], tri[:, 2] - tri[:, 0])
        self.face_normal = n / np.maximum(np.linalg.norm(n, axis=1, keepdims=True), 1e-30)
        self.face_part = owner
        parts = scene.parts
        self.face_class = np.array([p.class_id for p in parts], dtype=np.int64)[owner]
        tex_names = list(scene.textures)
        self.textures = [scene.textures[k] for k in tex_names]
        part_tex = np.array([tex_names.index(p.material.texture) for p in parts])
        self.face_tex = part_tex[owner]
        self.face_tint = np.array([p.material.tint for p in parts], dtype=np.float32)[owner]
        period = np.array([p.material.period for p in parts])[owner]
        texel = period / np.array([self.textures[k].size for k in part_tex])[owner]
        self.face_texel = texel.astype(np.float32)
        # planes n . x = c of the faces, for exact float64 hit distances
        self._plane = [np.ascontiguousarray(self.face_normal[:, i]) for i in range(3)]
        self._plane_c = np.einsum("fi,fi->f", self.face_normal, tri[:, 0])
        # Planar texture mapping per face: tile coords (u, v) = A @ x + b for world points x
        # on it, using the two object axes most parallel to the face.
        R = np.stack([p.frame[:3, :3] for p in parts])[owner]  # (F, 3, 3) object-to-world
        t = np.stack([p.frame[:3, 3] for p in parts])[owner]
        axis = np.argmax(np.abs(np.einsum("fji,fj->fi", R, self.face_normal)), axis=1)
        cols = np.array([[1, 2], [0, 2], [0, 1]])[axis]  # (F, 2) object axes for (u, v)
        A = (
            np.take_along_axis(R, cols[:, None, :], axis=2).transpose(0, 2, 1)
            / period[:, None, None]
        )
        offset = np.array([p.material.offset for p in parts])[owner]
        b = np.mod(offset - np.einsum("fij,fj->fi", A, t), 1.0)  # whole tiles dropped
        self._uv_coef = [
            np.ascontiguousarray(A[:, r, c], dtype=np.float32) for r in range(2) for c in range(3)
        ]
        self._uv_off = [np.ascontiguousarray(b[:, r], dtype=np.float32) for r in range(2)]
        dirs = ray_directions_grid(intrinsics).reshape(-1, 3)
        self._dcx, self._dcy = dirs[:, 0].copy(), dirs[:, 1].copy()
        self._inv_ray_len = 1.0 / np.linalg.norm(dirs, axis=1)
        self._origins = np.empty((len(dirs), 3), np.float32)
        self._dirs32 = np.empty((len(dirs), 3), np.float32)

    # ------------------------------------------------------------------ geometry
    def cast(self, origins: np.ndarray, dirs: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Cast rays (N, 3) world; returns the hit distance t (N,) float64 in units of the
        direction's length (exact ray-plane distance to the hit triangle; inf = miss) and
        the face index (N,) int64 (-1 = miss)."""
        origins = np.asarray(origins, dtype=np.float64)
        dirs = np.asarray(dirs, dtype=np.float64)
        face = self._first_hit(origins.astype(np.float32), dirs.astype(np.float32))
        t = np.full(len(face), np.inf)
        hit = face >= 0
        f = face[hit]
        n = self.face_normal[f]
        t[hit] = (self._plane_c[f] - (n * origins[hit]).sum(1)) / (n * dirs[hit]).sum(1)
        return t, face

    def _first_hit(self, origins32: np.ndarray, dirs32: np.ndarray) -> np.ndarray:
        """Index (N,) int64 of the first triangle each ray hits, -1 for none."""
        face = self._embree.run(np.ascontiguousarray(origins32), np.ascontiguousarray(dirs32))
        return face.astype(np.int64)

    # ------------------------------------------------------------------ appearance
    def surface_color(
        self, points: np.ndarray, face: np.ndarray, normals: np.ndarray, footprint: np.ndarray
    ) -> np.ndarray:
        """Shaded colour (N, 3) float32 in [0, 1] at world ``points`` (N, 3) on triangles
        ``face`` (N,), with unit ``normals`` (N, 3) facing the viewer; ``footprint`` (N,)
        metres is the surface size one sample covers (it picks the mip level)."""
        p = [np.ascontiguousarray(points[:, i], dtype=np.float32) for i in range(3)]
        n = [np.ascontiguousarray(normals[:, i], dtype=np.float32) for i in range(3)]
        return self._surface_color(p, face, n, np.asarray(footprint, np.float32))

    def _surface_color(self, p, face, n, footprint) -> np.ndarray:
        """:meth:`surface_color` on coordinate lists ``p`` and ``n`` (3 arrays (N,) each)."""
        c = [k[face] for k in self._uv_coef]
        u = c[0] * p[0] + c[1] * p[1] + c[2] * p[2] + self._uv_off[0][face]
        v = c[3] * p[0] + c[4] * p[1] + c[5] * p[2] + self._uv_off[1][face]
        lod = np.log2(np.maximum(footprint / self.face_texel[face], np.float32(1.0)))
        rgb = np.empty((len(face), 3), np.float32)
        tex = self.face_tex[face]
        for k in np.nonzero(np.bincount(tex, minlength=len(self.textures)))[0]:
            sel = np.nonzero(tex == k)[0]
            rgb[sel] = sample_texture(self.textures[k], u[sel], v[sel], lod[sel])
        rgb *= self.face_tint[face]
        rgb *= self._shading(p, n)[:, None]
        return np.clip(rgb, 0.0, 1.0, out=rgb)

    def _shading(self, p, n) -> np.ndarray:
        """View-independent Lambertian shading factor (N,) float32 at points ``p`` with unit
        normals ``n`` (3 arrays (N,) each)."""
        total = np.zeros(len(p[0]), np.float32)
        for light in self.scene.lights.astype(np.float32):
            d = [light[i] - p[i] for i in range(3)]
            dist2 = d[0] * d[0] + d[1] * d[1] + d[2] * d[2]
            ndotl = np.maximum(n[0] * d[0] + n[1] * d[1] + n[2] * d[2], 0.0)
            total += ndotl / (np.sqrt(dist2) * (1.0 + dist2 / LIGHT_FALLOFF**2) + 1e-6)
        return AMBIENT + DIFFUSE * total / np.float32(max(len(self.scene.lights), 1) ** 0.5)

    # ------------------------------------------------------------------ frames
    def render(self, c2w: np.ndarray) -> RenderedView:
        """Render the view of a camera with pose ``c2w`` (4, 4) camera-to-world."""
        k = self.intrinsics
        R, t = np.asarray(c2w[:3, :3], np.float64), np.asarray(c2w[:3, 3], np.float64)
        # world ray directions R @ (x, y, 1), per component (z = 1 in the camera frame, so
        # the hit distance is the depth)
        d = [R[i, 0] * self._dcx + R[i, 1] * self._dcy + R[i, 2] for i in range(3)]
        for i in range(3):
            self._dirs32[:, i] = d[i]
        self._origins[:] = t
        face = self._first_hit(self._origins, self._dirs32)
        hit = face >= 0
        all_hit = bool(hit.all())
        idx = slice(None) if all_hit else np.nonzero(hit)[0]
        f = face[idx]
        d = [di[idx] for di in d]
        n = [pl[f] for pl in self._plane]
        nd = n[0] * d[0] + n[1] * d[1] + n[2] * d[2]
        z = (self._plane_c[f] - (n[0] * t[0] + n[1] * t[1] + n[2] * t[2])) / nd  # float64
        cosang = nd * self._inv_ray_len[idx]
        flip = -np.sign(cosang).astype(np.float32)  # normals towards the camera
        n32 = [ni.astype(np.float32) * flip for ni in n]
        p32 = [(t[i] + d[i] * z).astype(np.float32) for i in range(3)]
        cos_abs = np.abs(cosang)
        footprint = (z / k.fx / np.maximum(cos_abs, MIN_GRAZING_COS)).astype(np.float32)
        rgb = self._surface_color(p32, f, n32, footprint)

        size = k.height * k.width
        shape = (k.height, k.width)
        color = np.zeros((size, 3), np.uint8)
        color[idx] = rgb * np.float32(255.0) + np.float32(0.5)
        labels = np.full(size, VOID_LABEL, np.uint8)
        labels[idx] = self.face_class[f]
        depth = np.zeros(size)
        depth[idx] = z
        cos_img = np.zeros(size)
        cos_img[idx] = cos_abs
        return RenderedView(
            color.reshape(*shape, 3),
            depth.reshape(shape),
            labels.reshape(shape),
            face.reshape(shape),
            cos_img.reshape(shape),
        )
