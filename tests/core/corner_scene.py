"""An analytic room corner for odometry and front-end tests: three orthogonal walls, so a
depth frame constrains all six pose directions (a single wall leaves three free)."""

import numpy as np

from nis_slam_core.geometry import Intrinsics

CAM = Intrinsics(fx=80.0, fy=80.0, cx=39.5, cy=29.5, width=80, height=60)
#: (normal n, offset c): the wall n . x = c (world metres), facing the origin
WALLS = ((np.array([1.0, 0.0, 0.0]), 0.9), (np.array([0.0, 1.0, 0.0]), 0.45), (np.array([0.0, 0.0, 1.0]), 2.0),
         (np.array([-1.0, 0.0, 0.0]), 1.2), (np.array([0.0, -1.0, 0.0]), 1.0))


def look(tx: float = 0.0, ty: float = 0.0, tz: float = 0.0, yaw: float = 0.0, pitch: float = 0.0) -> np.ndarray:
    """[4,4] camera-to-world at (tx, ty, tz) turned by yaw (about y) and pitch (about x), radians."""
    cy, sy, cp, sp = np.cos(yaw), np.sin(yaw), np.cos(pitch), np.sin(pitch)
    r = np.array([[cy, 0, sy], [0, 1, 0], [-sy, 0, cy]]) @ np.array([[1, 0, 0], [0, cp, -sp], [0, sp, cp]])
    pose = np.eye(4)
    pose[:3, :3], pose[:3, 3] = r, (tx, ty, tz)
    return pose


def render(pose: np.ndarray, camera: Intrinsics = CAM) -> tuple[np.ndarray, np.ndarray]:
    """(colour [H,W,3] uint8 with a texture on every wall, depth [H,W] metres along the
    optical axis) of the corner seen from ``pose``."""
    v, u = np.mgrid[0:camera.height, 0:camera.width].astype(np.float64)
    rays_c = np.stack([(u - camera.cx) / camera.fx, (v - camera.cy) / camera.fy, np.ones_like(u)], -1)
    rays_w = rays_c @ pose[:3, :3].T
    origin = pose[:3, 3]
    best = np.full(u.shape, np.inf)
    for n, c in WALLS:
        denom = rays_w @ n
        with np.errstate(divide="ignore", invalid="ignore"):
            t = (c - origin @ n) / denom
        t = np.where((denom > 1e-9) & (t > 0), t, np.inf)
        best = np.minimum(best, t)
    depth = np.where(np.isfinite(best), best, 0.0)  # t along rays with z_cam = 1: the depth itself
    hit = origin + rays_w * depth[..., None]
    tex = 0.5 + 0.25 * np.sin(9 * hit[..., 0]) * np.cos(7 * hit[..., 1]) + 0.2 * np.sin(5 * hit[..., 2])
    color = np.clip(np.stack([tex, 0.8 * tex + 0.1, 1.0 - tex], -1) * 255, 0, 255).astype(np.uint8)
    return color, depth.astype(np.float32)
