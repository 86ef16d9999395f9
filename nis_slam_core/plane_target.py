"""Point-to-plane residuals against one depth frame (projective data association).

The SDF tracker's optional second term (``tracking.icp_weight``): world points of the current
frame are projected into a reference frame (the last well-tracked one), associated with the
pixel they land on, and measured along that pixel's surface normal, as in KinectFusion's ICP.
The map's SDF carries small offsets where it is coarse (2 cm lattice) or still learning; the
measured depth of the previous frame has none, and its pose error is held in check by the SDF
term, which ties every frame to the one map.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

import torch

from .encoding._kernels import BUILD_HINT, load_extension
from .geometry import Intrinsics, backproject_pixels


@dataclass
class PlaneMatch:
    """Associations of N query points: ok [N] (a usable reference pixel), and for those, in
    the order of ``ok``'s True entries, r [M] signed point-to-plane distances (metres) and n
    [M,3] the reference normals (world, unit)."""

    ok: np.ndarray
    r: np.ndarray
    n: np.ndarray


class PlaneTarget:
    """A depth frame [H,W] (metres, 0 = invalid) at camera-to-world ``pose`` [4,4] as a set of
    tangent planes. Normals come from central differences of the back-projected neighbours
    (+-1 pixel); pixels next to invalid depth or a jump of more than ``edge_jump`` (a fraction
    of the depth: occlusion edges) have none.

    ``compiled``: match with the C++ kernel (one call instead of some forty numpy operations
    per call: what frame-to-frame odometry's per-frame cost is made of); None = when the
    kernels are built, False = the numpy reference below, which the kernel follows."""

    edge_jump = 0.05

    def __init__(self, depth: np.ndarray, pose: np.ndarray, camera: Intrinsics, compiled: bool | None = None):
        self.depth = np.ascontiguousarray(depth, np.float64)
        self.pose = np.ascontiguousarray(pose, np.float64)
        self.w2c = np.linalg.inv(self.pose)
        self.camera = camera
        ext = None if compiled is False else load_extension()
        if compiled and ext is None:
            raise RuntimeError(f"compiled plane matching needs the built kernels: {BUILD_HINT}")
        self._kernel = None if ext is None else ext.plane_match
        if self._kernel is not None:
            self._kernel_args = (torch.from_numpy(self.depth), torch.from_numpy(self.pose),
                                 torch.from_numpy(self.w2c),
                                 torch.tensor([camera.fx, camera.fy, camera.cx, camera.cy], dtype=torch.float64))

    def kernel_args(self) -> tuple:
        """(depth, c2w, intr) as the compiled kernels take them (float64 tensors)."""
        return self._kernel_args[0], self._kernel_args[1], self._kernel_args[3]

    def _backproject(self, u: np.ndarray, v: np.ndarray, d: np.ndarray) -> np.ndarray:
        return backproject_pixels(self.camera, u, v, d)

    def match(self, q: np.ndarray, max_distance: float) -> PlaneMatch:
        """Associate world points q [N,3] (metres): projection into the reference camera,
        nearest pixel, its tangent plane. Pairs farther apart than ``max_distance`` metres (in
        3-D) are not matched."""
        if self._kernel is not None:
            ok, r, n = self._kernel(*self._kernel_args, torch.from_numpy(np.ascontiguousarray(q, np.float64)),
                                    float(max_distance), float(self.edge_jump))
            return PlaneMatch(ok.numpy(), r.numpy(), n.numpy())
        c = self.camera
        h, w = self.depth.shape
        p = q @ self.w2c[:3, :3].T + self.w2c[:3, 3]
        z = p[:, 2]
        zs = np.where(z > 1e-6, z, 1.0)
        u = np.round(c.fx * p[:, 0] / zs + c.cx)
        v = np.round(c.fy * p[:, 1] / zs + c.cy)
        ok = (z > 1e-6) & (u >= 1) & (u <= w - 2) & (v >= 1) & (v <= h - 2)  # NaN: False
        iu, iv = u[ok].astype(np.int64), v[ok].astype(np.int64)
        dep = self.depth
        d0 = dep[iv, iu]
        nb = np.stack([dep[iv, iu - 1], dep[iv, iu + 1], dep[iv - 1, iu], dep[iv + 1, iu]])
        good = (d0 > 0) & (nb > 0).all(0) & (np.abs(nb - d0) <= self.edge_jump * d0).all(0)
        uf, vf = iu.astype(np.float64), iv.astype(np.float64)
        x0 = self._backproject(uf, vf, d0)
        tu = self._backproject(uf + 1, vf, nb[1]) - self._backproject(uf - 1, vf, nb[0])
        tv = self._backproject(uf, vf + 1, nb[3]) - self._backproject(uf, vf - 1, nb[2])
        n = np.cross(tu, tv)
        norm = np.linalg.norm(n, axis=1)
        good &= norm > 1e-12
        n = n / np.maximum(norm, 1e-12)[:, None]
        n = np.where(((n * x0).sum(1) > 0)[:, None], -n, n)  # facing the reference camera
        xw = x0 @ self.pose[:3, :3].T + self.pose[:3, 3]
        nw = n @ self.pose[:3, :3].T
        diff = q[ok] - xw
        good &= np.linalg.norm(diff, axis=1) <= max_distance
        ok_all = np.zeros_like(ok)
        ok_all[np.flatnonzero(ok)[good]] = True
        return PlaneMatch(ok_all, (nw[good] * diff[good]).sum(1), nw[good])
