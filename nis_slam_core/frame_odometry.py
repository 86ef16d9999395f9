"""Frame-to-frame odometry: point-to-plane ICP of a depth frame against the previous one.

The live schedule tracks frames before the first map is usable (and when the map cannot
place a frame) with this: the points of the new frame, back-projected from a sub-sample of
its valid depth pixels, are aligned to the tangent planes of the previous frame's depth
(:class:`~nis_slam_core.plane_target.PlaneTarget`, projective association) by Gauss-Newton
on the left SE(3) update, Huber-weighted, with 1/depth^2 weights as the map tracker uses.
The reference depth is edge-preserving smoothed first (a bilateral filter, as KinectFusion
does before it takes normals): the planes' normals come from +-1 pixel differences, which a
sensor's millimetre noise turns by degrees, and tilted planes bias the steps.
Drift accumulates, but for the seconds until a map exists it keeps a robot's pose current.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import numpy.ma  # noqa: F401 - np.median imports it on first use (tens of ms): not on a live frame

import cv2

import torch

from .encoding._kernels import BUILD_HINT, load_extension
from .geometry import Intrinsics, backproject_pixels
from .lie import se3_exp_np
from .plane_target import PlaneTarget


@dataclass
class OdometryResult:
    """pose: [4,4] camera-to-world; residual: median |point-to-plane| distance (metres) of the
    matched points; matched: fraction of the points with a plane partner."""

    pose: np.ndarray
    ok: bool
    residual: float
    matched: float


def sample_points(depth: np.ndarray, camera: Intrinsics, n: int, rng: np.random.Generator) -> np.ndarray:
    """Up to ``n`` valid pixels of depth [H,W] (metres, 0 = invalid) on a grid with a random
    offset, back-projected to camera coordinates [N,3] metres."""
    h, w = depth.shape
    stride = max(1, int(np.sqrt(h * w / (2 * max(n, 1)))))
    oy, ox = (int(o) for o in rng.integers(0, stride, 2))
    sub = depth[oy::stride, ox::stride]
    vv, uu = np.nonzero(sub > 0)
    if len(vv) > n:
        keep = rng.choice(len(vv), n, replace=False)
        vv, uu = vv[keep], uu[keep]
    z = sub[vv, uu].astype(np.float64)
    u, v = uu * stride + ox, vv * stride + oy
    return backproject_pixels(camera, u, v, z)


def smooth_depth(depth: np.ndarray, sigma: float, radius: int = 1, sigma_pixels: float = 1.0) -> np.ndarray:
    """Depth [H,W] (metres, 0 = invalid) with its inverse bilateral-filtered: each valid
    pixel's 1/depth becomes the mean over its (2 radius + 1)^2 neighbourhood weighted by a
    Gaussian of the pixel distance (``sigma_pixels``) and of the 1/depth difference (``sigma``,
    1/metres). In inverse depth a plane is affine in the pixel coordinates (a symmetric mean
    leaves it where it is) and a structured-light sensor's noise is about constant; a step of
    several sigma (an occlusion edge) stays. A small neighbourhood: wider ones round the
    creases between surfaces, which biases every alignment to them. Invalid pixels stay 0 (a
    neighbour's 0 is a step of 1/depth, no weight)."""
    d = np.ascontiguousarray(depth, np.float32)
    valid = d > 0
    inv = np.where(valid, 1.0 / np.where(valid, d, 1.0), 0.0).astype(np.float32)
    out = cv2.bilateralFilter(inv, 2 * radius + 1, float(sigma), float(sigma_pixels))
    return np.where(valid & (out > 0), 1.0 / np.maximum(out, 1e-6), 0.0).astype(depth.dtype, copy=False)


class FrameOdometry:
    """Aligns each frame to the one before it. ``max_distance``: metres between associated
    points; ``huber``: metres; a frame is ``ok`` when at least ``min_matched`` of its points
    found a plane and their median distance is under ``max_residual`` metres. ``smoothing``:
    1/metres, the range sigma of the bilateral filter over the reference's inverse depth (0 =
    none; see :func:`smooth_depth`).

    ``compiled``: run the Gauss-Newton loop (and the plane matching) in the C++ kernels,
    which hold no GIL while they work; None = when they are built, False = the numpy
    reference (:meth:`_gauss_newton`), which the kernel follows."""

    min_matched = 0.3
    max_residual = 0.02
    damping = 1e-3  # times the diagonal of the normal equations
    consistent_residual = 0.006  # metres: median point-to-plane distance of a pose that fits

    def __init__(self, camera: Intrinsics, points: int = 1024, iterations: int = 8, max_distance: float = 0.1,
                 huber: float = 0.01, seed: int = 0, compiled: bool | None = None, smoothing: float = 0.0):
        if points < 16 or iterations < 1 or max_distance <= 0 or huber <= 0 or not smoothing >= 0:
            raise ValueError(f"odometry: need points >= 16, iterations >= 1, max_distance > 0, huber > 0, "
                             f"smoothing >= 0; got {points}, {iterations}, {max_distance}, {huber}, {smoothing}")
        self.camera = camera
        self.smoothing = smoothing
        self.points = points
        self.iterations = iterations
        self.max_distance = max_distance
        self.huber = huber
        self.rng = np.random.default_rng(seed)
        self.reference: PlaneTarget | None = None
        self.compiled = compiled
        ext = None if compiled is False else load_extension()
        if compiled and ext is None:
            raise RuntimeError(f"compiled odometry needs the built kernels: {BUILD_HINT}")
        # the Gauss-Newton loop in one C++ call that leaves the GIL to the node's other threads
        self._kernel = None if ext is None else ext.odometry_align

    def set_reference(self, depth: np.ndarray, pose: np.ndarray) -> None:
        """The frame the next one is aligned to: depth [H,W] metres (sanitised) at pose [4,4]."""
        if self.smoothing > 0:
            depth = smooth_depth(depth, self.smoothing)
        self.reference = PlaneTarget(depth, pose, self.camera, self.compiled)

    def consistent(self, depth: np.ndarray, pose: np.ndarray) -> bool:
        """Whether a frame with depth [H,W] (metres, sanitised) at ``pose`` [4,4] fits the
        reference frame: most of a sub-sample of its points lie on the reference's planes
        (one association, no iterations: the cheap check before :meth:`align`). True without
        a reference."""
        if self.reference is None:
            return True
        pts = sample_points(depth, self.camera, max(16, self.points // 2), self.rng)
        if len(pts) < 16:
            return False
        m = self.reference.match(pts @ pose[:3, :3].T + pose[:3, 3], 0.5 * self.max_distance)
        return bool(m.ok.mean() >= self.min_matched and len(m.r)
                    and np.median(np.abs(m.r)) <= self.consistent_residual)

    def align(self, depth: np.ndarray, init: np.ndarray) -> OdometryResult:
        """Pose of a frame with depth [H,W] (metres, sanitised) starting from ``init`` [4,4]
        (the constant-velocity prediction). Without a reference frame: ``init``, not ok."""
        pose = np.array(init, dtype=np.float64)
        if self.reference is None:
            return OdometryResult(pose, False, np.inf, 0.0)
        pts = sample_points(depth, self.camera, self.points, self.rng)
        if len(pts) < 16:
            return OdometryResult(pose, False, np.inf, 0.0)
        if self._kernel is not None:
            pose = self._kernel(*self.reference.kernel_args(), torch.from_numpy(np.ascontiguousarray(pts)),
                                torch.from_numpy(pose),
                                self.iterations, self.max_distance, self.huber, self.damping,
                                PlaneTarget.edge_jump).numpy()
        else:
            pose = self._gauss_newton(pts, pose)
        q = pts @ pose[:3, :3].T + pose[:3, 3]
        m = self.reference.match(q, 0.5 * self.max_distance)
        matched = float(m.ok.mean())
        residual = float(np.median(np.abs(m.r))) if len(m.r) else np.inf
        ok = matched >= self.min_matched and residual <= self.max_residual
        return OdometryResult(pose, ok, residual, matched)

    def _gauss_newton(self, pts: np.ndarray, pose: np.ndarray) -> np.ndarray:
        """The alignment of camera points pts [N,3] from ``pose`` [4,4] (the numpy reference
        the compiled kernel follows): the pose after the iterations."""
        weight = 1.0 / pts[:, 2] ** 2
        k = self.huber
        distance = self.max_distance
        for i in range(self.iterations):
            q = pts @ pose[:3, :3].T + pose[:3, 3]
            m = self.reference.match(q, distance)
            if m.ok.sum() < 6:
                break
            qm, r, n = q[m.ok], m.r, m.n
            a = np.abs(r)
            w = weight[m.ok] * np.where(a <= k, 1.0, k / np.maximum(a, 1e-12))
            jac = np.concatenate([n, np.cross(qm, n)], axis=1)
            wjac = w[:, None] * jac
            hess = jac.T @ wjac
            g = wjac.T @ r
            diag = np.diagonal(hess)
            if not diag.max() > 0:
                break
            # Levenberg-style damping keeps directions the planes leave free (a wall alone
            # fixes three) where they are; a step is capped to the association radius
            step = -np.linalg.solve(hess + self.damping * np.diag(diag.clip(min=1e-6 * diag.max())), g)
            scale = max(np.linalg.norm(step[:3]) / (0.5 * self.max_distance), np.linalg.norm(step[3:]) / 0.1, 1.0)
            pose = se3_exp_np(step / scale) @ pose
            distance = max(0.5 * self.max_distance, distance * 0.8)  # tighter association as it converges
            if np.abs(step).max() < 1e-5:
                break
        return pose
