"""Photometric residuals against one reference frame (the SDF tracker's intensity term).

Where the camera sees one or two planes (a wall, a wall above the floor, a corridor), the
depth points' signed distances leave directions of the pose free: sliding along a plane,
turning about its normal. Texture pins them down. High-gradient pixels of the current frame
(with valid depth) are back-projected, moved to the world by the pose being fitted and
projected into a reference frame (the last well-tracked one); the residual is the reference
intensity there minus the pixel's own, as in Open3D's hybrid RGB-D odometry (Steinbruecker et
al. 2011, Kerl et al. 2013) but against the reference's gradient, so no current-frame image
derivative is resampled per iteration. Both images are blurred by the same Gaussian first,
which widens the basin to a few pixels (the constant-velocity prediction's typical error).

Intensities are grey levels in 0..1 (ITU-R 601 luma of the RGB image / 255).
"""

from __future__ import annotations

from dataclasses import dataclass

import cv2
import numpy as np

from .geometry import Intrinsics, backproject_pixels


def intensity(color: np.ndarray, blur_sigma: float) -> np.ndarray:
    """Grey image [H,W] float32 in 0..1 of an RGB uint8 image [H,W,3], blurred by a Gaussian
    of ``blur_sigma`` pixels (0: none)."""
    grey = cv2.cvtColor(np.ascontiguousarray(color), cv2.COLOR_RGB2GRAY).astype(np.float32) / 255.0
    if blur_sigma > 0:
        grey = cv2.GaussianBlur(grey, (0, 0), blur_sigma)
    return grey


def image_gradient(grey: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """(d/du, d/dv) [H,W] float32 of a grey image, intensity per pixel (3x3 Sobel / 8)."""
    gx = cv2.Sobel(grey, cv2.CV_32F, 1, 0, ksize=3, scale=0.125)
    gy = cv2.Sobel(grey, cv2.CV_32F, 0, 1, ksize=3, scale=0.125)
    return gx, gy


@dataclass
class PhotoPoints:
    """The current frame's textured pixels: cam [M,3] (camera coordinates, metres, from the
    measured depth) and value [M] (their blurred intensity, 0..1)."""

    cam: np.ndarray
    value: np.ndarray

    def __len__(self) -> int:
        return len(self.value)


def select_pixels(grey: np.ndarray, gradient: tuple[np.ndarray, np.ndarray], depth: np.ndarray,
                  camera: Intrinsics, n: int, min_gradient: float) -> PhotoPoints:
    """Up to ``n`` textured pixels of grey [H,W] (blurred, 0..1; ``gradient`` its
    :func:`image_gradient`) with valid depth [H,W] (metres, 0 = invalid): the image is cut
    into square cells (about 2n of them), each cell gives its pixel of largest gradient magnitude if that is at least ``min_gradient``
    (intensity per pixel), and the n strongest of those are kept. Deterministic; spread
    over the image, so one bright edge cannot take them all."""
    h, w = grey.shape
    gx, gy = gradient
    mag = cv2.magnitude(gx, gy)
    mag[depth <= 0] = 0.0
    mag[:1], mag[-1:], mag[:, :1], mag[:, -1:] = 0, 0, 0, 0  # the Sobel border is made up
    s = max(2, int(np.sqrt(h * w / (2 * max(n, 1)))))
    hc, wc = h // s, w // s
    cells = mag[: hc * s, : wc * s].reshape(hc, s, wc, s).transpose(0, 2, 1, 3).reshape(hc, wc, s * s)
    arg = cells.argmax(axis=2)
    best = np.take_along_axis(cells, arg[..., None], axis=2)[..., 0]
    cy, cx = np.nonzero(best >= min_gradient)
    strength = best[cy, cx]
    if len(strength) > n:
        keep = np.argpartition(-strength, n - 1)[:n]
        cy, cx = cy[keep], cx[keep]
    a = arg[cy, cx]
    v, u = cy * s + a // s, cx * s + a % s
    z = depth[v, u].astype(np.float64)
    cam = backproject_pixels(camera, u, v, z)
    return PhotoPoints(cam, grey[v, u].astype(np.float64))


@dataclass
class PhotoMatch:
    """Residuals of N query points: ok [N] (seen by the reference, not occluded there), and for
    those, in the order of ``ok``'s True entries, r [M] (reference minus current intensity) and
    n [M,3] = d r / d q (world, intensity per metre)."""

    ok: np.ndarray
    r: np.ndarray
    n: np.ndarray


class PhotometricTarget:
    """A reference frame: blurred intensity [H,W] (0..1, see :func:`intensity`) and its
    :func:`image_gradient`, its depth
    [H,W] (metres, 0 = invalid: for the occlusion test) and camera-to-world ``pose`` [4,4]."""

    occlusion = 0.05  # a point farther than this fraction of its depth from the reference surface is hidden there

    def __init__(self, grey: np.ndarray, gradient: tuple[np.ndarray, np.ndarray], depth: np.ndarray,
                 pose: np.ndarray, camera: Intrinsics):
        gx, gy = gradient
        self.stack = np.ascontiguousarray(np.stack([grey, gx, gy], axis=-1), dtype=np.float32)  # one remap samples all three
        self.depth = np.asarray(depth, np.float32)
        self.pose = np.asarray(pose, np.float64)
        self.w2c = np.linalg.inv(self.pose)
        self.camera = camera

    def match(self, q: np.ndarray, value: np.ndarray) -> PhotoMatch:
        """Residuals of world points q [N,3] (metres) whose current intensity is value [N]:
        projection into the reference camera, bilinear intensity and gradient there."""
        c = self.camera
        h, w = self.depth.shape
        p = q @ self.w2c[:3, :3].T + self.w2c[:3, 3]
        z = p[:, 2]
        zs = np.where(z > 1e-6, z, 1.0)
        u = c.fx * p[:, 0] / zs + c.cx
        v = c.fy * p[:, 1] / zs + c.cy
        ok = (z > 1e-6) & (u >= 1) & (u <= w - 2) & (v >= 1) & (v <= h - 2)  # NaN: False
        iu, iv = np.rint(u[ok]).astype(np.int64), np.rint(v[ok]).astype(np.int64)
        d_ref = self.depth[iv, iu]
        ok[np.flatnonzero(ok)] = (d_ref > 0) & (np.abs(d_ref - z[ok]) <= self.occlusion * z[ok])
        uo, vo, po = u[ok], v[ok], p[ok]
        if not len(uo):
            return PhotoMatch(ok, np.zeros(0), np.zeros((0, 3)))
        sample = cv2.remap(self.stack, uo.astype(np.float32)[None], vo.astype(np.float32)[None], cv2.INTER_LINEAR,
                           borderMode=cv2.BORDER_REPLICATE).reshape(-1, 3).astype(np.float64)
        r = sample[:, 0] - value[ok]
        gx, gy, zo = sample[:, 1], sample[:, 2], po[:, 2]
        # d r / d p (reference camera coordinates): gradient times the projection's Jacobian
        drdp = np.stack([gx * c.fx / zo, gy * c.fy / zo, -(gx * c.fx * po[:, 0] + gy * c.fy * po[:, 1]) / (zo * zo)], axis=1)
        return PhotoMatch(ok, r, drdp @ self.w2c[:3, :3])  # d p / d q = R_ref^T
