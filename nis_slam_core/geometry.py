"""Shared rigid-motion, quaternion and pinhole-camera helpers.

Conventions used across the project:

- Poses are 4x4 homogeneous **camera-to-world** matrices ``T_wc`` (float64 in numpy): a point
  ``p_c`` in camera coordinates maps to ``p_w = R @ p_c + t``.
- Quaternions are in **TUM order** ``(qx, qy, qz, qw)``, Hamilton convention, unit norm.
  :func:`rotmat_to_quat` returns the representative with ``qw >= 0``.
- ``omega`` (3,) is an axis-angle vector in radians (the SE(3) exponential for pose updates
  lives in :mod:`nis_slam_core.lie`).
- Cameras follow the **OpenCV** pinhole convention: x right, y down, z forward (optical axis);
  integer pixel coordinates ``(u, v)`` are pixel *centres*, ``u`` along the width (column),
  ``v`` along the height (row). The ray through pixel ``(u, v)`` is
  ``((u - cx) / fx, (v - cy) / fy, 1)``, so its z component is 1 and a depth value (metres
  along the optical axis, not along the ray) scales it to the 3-D point.

Functions marked *numpy or torch* return the same array type as their input (torch versions
are differentiable); the others take and return numpy arrays. Leading batch dimensions are
allowed everywhere (``...``).
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import TYPE_CHECKING, Sequence, Union

import numpy as np

if TYPE_CHECKING:  # torch is imported lazily so numpy-only users do not pay for it
    import torch

Array = Union[np.ndarray, "torch.Tensor"]

__all__ = [
    "Intrinsics",
    "quat_to_rotmat",
    "rotmat_to_quat",
    "so3_exp",
    "so3_log",
    "make_pose",
    "invert_pose",
    "transform_points",
    "tum_to_pose",
    "pose_to_tum",
    "is_rigid_transform",
    "rotation_angle",
    "look_at_pose",
    "pixel_grid",
    "ray_directions",
    "ray_directions_grid",
    "camera_rays_world",
    "backproject_pixels",
    "backproject_depth",
    "project_points",
]


def _is_torch(x: object) -> bool:
    return type(x).__module__.startswith("torch")


# --------------------------------------------------------------------------- camera model


@dataclass(frozen=True)
class Intrinsics:
    """Pinhole intrinsics of an image of ``width`` x ``height`` pixels (OpenCV convention).

    ``distortion`` holds OpenCV coefficients ``(k1, k2, p1, p2[, k3, ...])``; empty or all
    zero means the images are undistorted.
    """

    fx: float
    fy: float
    cx: float
    cy: float
    width: int
    height: int
    distortion: tuple[float, ...] = ()

    def __post_init__(self) -> None:
        for name in ("fx", "fy", "cx", "cy"):
            value = float(getattr(self, name))
            if not math.isfinite(value):
                raise ValueError(f"Intrinsics.{name} must be finite, got {value}")
            object.__setattr__(self, name, value)
        if self.fx <= 0 or self.fy <= 0:
            raise ValueError(f"focal lengths must be positive, got fx={self.fx} fy={self.fy}")
        if int(self.width) != self.width or int(self.height) != self.height:
            raise ValueError(f"image size must be integer, got {self.width}x{self.height}")
        if self.width <= 0 or self.height <= 0:
            raise ValueError(f"image size must be positive, got {self.width}x{self.height}")
        object.__setattr__(self, "width", int(self.width))
        object.__setattr__(self, "height", int(self.height))
        dist = tuple(float(d) for d in self.distortion)
        if not all(math.isfinite(d) for d in dist):
            raise ValueError(f"distortion coefficients must be finite, got {dist}")
        object.__setattr__(self, "distortion", dist)

    @property
    def K(self) -> np.ndarray:
        """3x3 float64 camera matrix."""
        return np.array(
            [[self.fx, 0.0, self.cx], [0.0, self.fy, self.cy], [0.0, 0.0, 1.0]], dtype=np.float64
        )

    @property
    def size(self) -> tuple[int, int]:
        """``(width, height)`` in pixels."""
        return self.width, self.height

    @property
    def has_distortion(self) -> bool:
        return any(d != 0.0 for d in self.distortion)

    @classmethod
    def from_matrix(
        cls, K: np.ndarray, width: int, height: int, distortion: Sequence[float] = ()
    ) -> "Intrinsics":
        """From a 3x3 (or the top-left 3x3 of a 4x4) camera matrix."""
        K = np.asarray(K, dtype=np.float64)
        if K.shape not in ((3, 3), (4, 4)):
            raise ValueError(f"camera matrix must be 3x3 or 4x4, got shape {K.shape}")
        return cls(K[0, 0], K[1, 1], K[0, 2], K[1, 2], width, height, tuple(distortion))

    def resized(self, width: int, height: int) -> "Intrinsics":
        """Intrinsics of the image resampled to ``width`` x ``height`` (pixel-centre aware:
        ``u' = (u + 0.5) * sx - 0.5``). Distortion coefficients are unchanged."""
        sx, sy = width / self.width, height / self.height
        return Intrinsics(
            self.fx * sx,
            self.fy * sy,
            (self.cx + 0.5) * sx - 0.5,
            (self.cy + 0.5) * sy - 0.5,
            width,
            height,
            self.distortion,
        )

    def undistorted(self) -> "Intrinsics":
        """The same camera with the distortion coefficients dropped."""
        return Intrinsics(self.fx, self.fy, self.cx, self.cy, self.width, self.height)


# --------------------------------------------------------------------------- rotations


def quat_to_rotmat(q: Array) -> Array:
    """Quaternion(s) ``(..., 4)`` in TUM order ``(qx, qy, qz, qw)`` -> rotation ``(..., 3, 3)``.

    The input is normalised first. numpy or torch. numpy raises ``ValueError`` on a zero or
    non-finite quaternion.
    """
    if _is_torch(q):
        import torch

        q = q / torch.linalg.norm(q, dim=-1, keepdim=True)
        x, y, z, w = q.unbind(-1)
        stack = torch.stack
    else:
        q = np.asarray(q, dtype=np.float64)
        if q.shape[-1:] != (4,):
            raise ValueError(f"quaternion must have shape (..., 4), got {q.shape}")
        norm = np.linalg.norm(q, axis=-1, keepdims=True)
        if not np.all(np.isfinite(norm)) or np.any(norm < 1e-12):
            raise ValueError("quaternion must be finite and non-zero")
        q = q / norm
        x, y, z, w = np.moveaxis(q, -1, 0)
        stack = np.stack
    rows = [
        stack([1 - 2 * (y * y + z * z), 2 * (x * y - z * w), 2 * (x * z + y * w)], -1),
        stack([2 * (x * y + z * w), 1 - 2 * (x * x + z * z), 2 * (y * z - x * w)], -1),
        stack([2 * (x * z - y * w), 2 * (y * z + x * w), 1 - 2 * (x * x + y * y)], -1),
    ]
    return stack(rows, -2)


def rotmat_to_quat(R: np.ndarray) -> np.ndarray:
    """Rotation(s) ``(..., 3, 3)`` -> unit quaternion(s) ``(..., 4)`` ``(qx, qy, qz, qw)``,
    ``qw >= 0``. Uses Shepperd's method (stable for every angle, including 180 degrees)."""
    R = np.asarray(R, dtype=np.float64)
    if R.shape[-2:] != (3, 3):
        raise ValueError(f"rotation must have shape (..., 3, 3), got {R.shape}")
    if R.shape == (3, 3):  # one rotation (every published pose): the same arithmetic on floats
        return _rotmat_to_quat_one(R)
    m = R.reshape(-1, 3, 3)
    m00, m11, m22 = m[:, 0, 0], m[:, 1, 1], m[:, 2, 2]
    trace = m00 + m11 + m22
    # Four candidate formulas; pick the one with the largest (well-conditioned) pivot.
    cand = np.empty((m.shape[0], 4, 4))
    cand[:, 0] = np.stack(
        [m[:, 2, 1] - m[:, 1, 2], m[:, 0, 2] - m[:, 2, 0], m[:, 1, 0] - m[:, 0, 1], 1 + trace], -1
    )
    cand[:, 1] = np.stack(
        [
            1 + m00 - m11 - m22,
            m[:, 0, 1] + m[:, 1, 0],
            m[:, 0, 2] + m[:, 2, 0],
            m[:, 2, 1] - m[:, 1, 2],
        ],
        -1,
    )
    cand[:, 2] = np.stack(
        [
            m[:, 0, 1] + m[:, 1, 0],
            1 - m00 + m11 - m22,
            m[:, 1, 2] + m[:, 2, 1],
            m[:, 0, 2] - m[:, 2, 0],
        ],
        -1,
    )
    cand[:, 3] = np.stack(
        [
            m[:, 0, 2] + m[:, 2, 0],
            m[:, 1, 2] + m[:, 2, 1],
            1 - m00 - m11 + m22,
            m[:, 1, 0] - m[:, 0, 1],
        ],
        -1,
    )
    pivot = np.argmax(np.stack([trace, m00, m11, m22], -1), axis=-1)
    q = cand[np.arange(m.shape[0]), pivot]
    q /= np.linalg.norm(q, axis=-1, keepdims=True)
    q *= np.where(q[:, 3:4] < 0, -1.0, 1.0)
    return q.reshape(R.shape[:-2] + (4,))


def _rotmat_to_quat_one(R: np.ndarray) -> np.ndarray:
    """:func:`rotmat_to_quat` of one [3,3] rotation with Python floats (no array temporaries)."""
    (m00, m01, m02), (m10, m11, m12), (m20, m21, m22) = R.tolist()
    trace = m00 + m11 + m22
    cands = ((m21 - m12, m02 - m20, m10 - m01, 1 + trace),
             (1 + m00 - m11 - m22, m01 + m10, m02 + m20, m21 - m12),
             (m01 + m10, 1 - m00 + m11 - m22, m12 + m21, m02 - m20),
             (m02 + m20, m12 + m21, 1 - m00 - m11 + m22, m10 - m01))
    pivots = (trace, m00, m11, m22)
    q = np.array(cands[pivots.index(max(pivots))])  # argmax: the first of equal maxima
    q /= np.linalg.norm(q)
    return -q if q[3] < 0 else q


def _skew(w: Array) -> Array:
    if _is_torch(w):
        import torch

        zero = torch.zeros_like(w[..., 0])
        stack = torch.stack
    else:
        zero = np.zeros_like(w[..., 0])
        stack = np.stack
    wx, wy, wz = w[..., 0], w[..., 1], w[..., 2]
    return stack(
        [stack([zero, -wz, wy], -1), stack([wz, zero, -wx], -1), stack([-wy, wx, zero], -1)], -2
    )


def _exp_coefficients(theta2: Array):
    """Series-safe ``A = sin t / t`` and ``B = (1 - cos t) / t^2`` of ``theta2 = t^2``."""
    small = 1e-8
    if _is_torch(theta2):
        import torch

        is_small = theta2 < small
        t2 = torch.where(is_small, torch.ones_like(theta2), theta2)
        t = torch.sqrt(t2)
        s, c = torch.sin(t), torch.cos(t)
        where = torch.where
    else:
        is_small = theta2 < small
        t2 = np.where(is_small, 1.0, theta2)
        t = np.sqrt(t2)
        s, c = np.sin(t), np.cos(t)
        where = np.where
    a = where(is_small, 1 - theta2 / 6 + theta2 * theta2 / 120, s / t)
    b = where(is_small, 0.5 - theta2 / 24 + theta2 * theta2 / 720, (1 - c) / t2)
    return a, b


def so3_exp(omega: Array) -> Array:
    """Axis-angle ``(..., 3)`` (radians) -> rotation ``(..., 3, 3)`` (Rodrigues). numpy or
    torch; smooth (and differentiable) at zero."""
    if not _is_torch(omega):
        omega = np.asarray(omega, dtype=np.float64)
    theta2 = (omega * omega).sum(-1)
    a, b = _exp_coefficients(theta2)
    K = _skew(omega)
    eye = _eye_like(omega, 3)
    return eye + a[..., None, None] * K + b[..., None, None] * (K @ K)


def so3_log(R: np.ndarray) -> np.ndarray:
    """Rotation ``(..., 3, 3)`` -> axis-angle ``(..., 3)`` with angle in ``[0, pi]``."""
    q = rotmat_to_quat(R)
    v, w = q[..., :3], q[..., 3]
    vn = np.linalg.norm(v, axis=-1)
    angle = 2.0 * np.arctan2(vn, w)
    # angle / sin(angle / 2) -> 2 as the angle goes to zero
    scale = np.where(vn < 1e-12, 2.0, angle / np.where(vn < 1e-12, 1.0, vn))
    return v * scale[..., None]


def body_twist(prev: np.ndarray, pose: np.ndarray, dt: float) -> tuple[np.ndarray, np.ndarray]:
    """(linear [3] m/s, angular [3] rad/s) in the moving frame's own axes, going from ``prev``
    to ``pose`` (both [4,4] in a fixed frame) in ``dt`` seconds."""
    delta = np.linalg.inv(prev) @ pose
    return delta[:3, 3] / dt, so3_log(delta[:3, :3]) / dt


def _eye_like(x: Array, n: int) -> Array:
    if _is_torch(x):
        import torch

        return torch.eye(n, dtype=x.dtype, device=x.device).expand(x.shape[:-1] + (n, n))
    return np.broadcast_to(np.eye(n, dtype=x.dtype), x.shape[:-1] + (n, n))


def rotation_angle(R: np.ndarray) -> np.ndarray:
    """Geodesic angle (radians, ``[0, pi]``) of rotation(s) ``(..., 3, 3)``."""
    q = rotmat_to_quat(R)
    return 2.0 * np.arctan2(np.linalg.norm(q[..., :3], axis=-1), np.abs(q[..., 3]))


# --------------------------------------------------------------------------- poses


def make_pose(R: Array, t: Array) -> Array:
    """Rotation ``(..., 3, 3)`` and translation ``(..., 3)`` -> 4x4 ``(..., 4, 4)``. numpy or
    torch."""
    if _is_torch(R):
        import torch

        top = torch.cat([R, t[..., :, None]], dim=-1)
        bottom = torch.zeros(top.shape[:-2] + (1, 4), dtype=R.dtype, device=R.device)
        bottom[..., 0, 3] = 1
        return torch.cat([top, bottom], dim=-2)
    R = np.asarray(R, dtype=np.float64)
    t = np.asarray(t, dtype=np.float64)
    T = np.zeros(np.broadcast_shapes(R.shape[:-2], t.shape[:-1]) + (4, 4))
    T[..., :3, :3] = R
    T[..., :3, 3] = t
    T[..., 3, 3] = 1.0
    return T


def invert_pose(T: Array) -> Array:
    """Inverse of rigid transform(s) ``(..., 4, 4)``: ``[R^T, -R^T t]``. numpy or torch."""
    R, t = T[..., :3, :3], T[..., :3, 3]
    Rt = R.transpose(-1, -2) if _is_torch(T) else np.swapaxes(R, -1, -2)
    return make_pose(Rt, -(Rt @ t[..., None])[..., 0])


def transform_points(T: Array, points: Array) -> Array:
    """Apply ``T`` (4, 4) to ``points`` (..., 3): ``R p + t``. numpy or torch."""
    R, t = T[..., :3, :3], T[..., :3, 3]
    Rt = R.transpose(-1, -2) if _is_torch(T) else R.T
    return points @ Rt + t


def tum_to_pose(tum: np.ndarray) -> np.ndarray:
    """TUM pose vector(s) ``(..., 7)`` = ``tx ty tz qx qy qz qw`` -> 4x4 ``(..., 4, 4)``."""
    tum = np.asarray(tum, dtype=np.float64)
    if tum.shape[-1:] != (7,):
        raise ValueError(f"TUM pose must have 7 values (tx ty tz qx qy qz qw), got {tum.shape}")
    if not np.all(np.isfinite(tum)):
        raise ValueError("TUM pose contains non-finite values")
    return make_pose(quat_to_rotmat(tum[..., 3:]), tum[..., :3])


def pose_to_tum(T: np.ndarray) -> np.ndarray:
    """4x4 pose(s) ``(..., 4, 4)`` -> TUM vector(s) ``(..., 7)`` ``tx ty tz qx qy qz qw``."""
    T = np.asarray(T, dtype=np.float64)
    return np.concatenate([T[..., :3, 3], rotmat_to_quat(T[..., :3, :3])], axis=-1)


def is_rigid_transform(T: np.ndarray, atol: float = 1e-4) -> bool:
    """True if ``T`` is a finite 4x4 with an orthonormal, right-handed rotation and a
    ``[0, 0, 0, 1]`` last row (each within ``atol``)."""
    T = np.asarray(T, dtype=np.float64)
    if T.shape != (4, 4) or not np.all(np.isfinite(T)):
        return False
    R = T[:3, :3]
    eye = np.eye(4)
    # np.allclose's test (|a - b| <= atol + 1e-5 |b|) without its per-call overhead: every
    # published pose passes through here
    return bool(
        (np.abs(R @ R.T - eye[:3, :3]) <= atol + 1e-5 * eye[:3, :3]).all()
        and abs(np.linalg.det(R) - 1.0) < atol
        and (np.abs(T[3] - eye[3]) <= atol + 1e-5 * eye[3]).all()
    )


def look_at_pose(
    eye: np.ndarray, target: np.ndarray, up: Sequence[float] = (0.0, 0.0, 1.0)
) -> np.ndarray:
    """Camera-to-world pose(s) of an OpenCV camera at ``eye`` (..., 3) looking at ``target``
    (..., 3), with image "up" (-y) as close as possible to world ``up``."""
    eye = np.asarray(eye, dtype=np.float64)
    target = np.asarray(target, dtype=np.float64)
    z = target - eye
    z = z / np.linalg.norm(z, axis=-1, keepdims=True)
    x = np.cross(z, np.asarray(up, dtype=np.float64))
    xn = np.linalg.norm(x, axis=-1, keepdims=True)
    if np.any(xn < 1e-9):
        raise ValueError("look_at_pose: viewing direction is parallel to the up vector")
    x = x / xn
    y = np.cross(z, x)
    return make_pose(np.stack([x, y, z], axis=-1), eye)


# --------------------------------------------------------------------------- pixels and rays


def pixel_grid(width: int, height: int) -> tuple[np.ndarray, np.ndarray]:
    """Pixel-centre coordinates ``(u, v)``, each (H, W) float64 (``u`` = column index)."""
    return np.meshgrid(np.arange(width, dtype=np.float64), np.arange(height, dtype=np.float64))


def ray_directions(intr: Intrinsics, u: Array, v: Array, normalize: bool = False) -> Array:
    """Camera-frame ray directions ``(..., 3)`` through pixels ``(u, v)`` (same shape).

    With ``normalize=False`` the z component is 1 (so ``depth * dir`` is the 3-D point);
    with ``normalize=True`` the rays are unit length. Distortion is ignored (undistort the
    image first). numpy or torch.
    """
    x = (u - intr.cx) / intr.fx
    y = (v - intr.cy) / intr.fy
    if _is_torch(u):
        import torch

        d = torch.stack([x, y, torch.ones_like(x)], dim=-1)
        return d / torch.linalg.norm(d, dim=-1, keepdim=True) if normalize else d
    d = np.stack([x, y, np.ones_like(x)], axis=-1)
    return d / np.linalg.norm(d, axis=-1, keepdims=True) if normalize else d


def ray_directions_grid(intr: Intrinsics, normalize: bool = False) -> np.ndarray:
    """Ray directions of every pixel, (H, W, 3) float64 camera frame (see
    :func:`ray_directions`)."""
    u, v = pixel_grid(intr.width, intr.height)
    return ray_directions(intr, u, v, normalize)


def camera_rays_world(c2w: Array, dirs_cam: Array) -> tuple[Array, Array]:
    """World-frame ray origins and directions, each (..., 3), for camera-frame directions
    ``dirs_cam`` (..., 3) of a camera with pose ``c2w`` (4, 4). Directions keep their length.
    numpy or torch."""
    R, t = c2w[:3, :3], c2w[:3, 3]
    dirs = dirs_cam @ (R.transpose(0, 1) if _is_torch(c2w) else R.T)
    if _is_torch(c2w):
        return t.expand(dirs.shape), dirs
    return np.broadcast_to(t, dirs.shape).copy(), dirs


def backproject_pixels(intr: Intrinsics, u: Array, v: Array, z: Array) -> Array:
    """Camera-frame points ``(..., 3)`` metres of pixels ``(u, v)`` at depth ``z`` (metres,
    all the same shape ``(...)``): ``z * ((u - cx) / fx, (v - cy) / fy, 1)``. numpy or torch."""
    return ray_directions(intr, u, v) * z[..., None]


def backproject_depth(depth: np.ndarray, intr: Intrinsics) -> np.ndarray:
    """Depth image (H, W) metres -> camera-frame points (H, W, 3); pixels with depth 0 give
    the origin (mask them with ``depth > 0``)."""
    depth = np.asarray(depth)
    if depth.shape != (intr.height, intr.width):
        raise ValueError(
            f"depth shape {depth.shape} does not match intrinsics {intr.height}x{intr.width}"
        )
    u, v = pixel_grid(intr.width, intr.height)
    return backproject_pixels(intr, u, v, depth)


def project_points(points_cam: Array, intr: Intrinsics) -> tuple[Array, Array]:
    """Camera-frame points (..., 3) -> pixel coordinates (..., 2) and depth z (...). Points
    with ``z <= 0`` get non-finite or meaningless pixels: mask them with ``z > 0``. numpy or
    torch."""
    z = points_cam[..., 2]
    if _is_torch(points_cam):
        import torch

        u = intr.fx * points_cam[..., 0] / z + intr.cx
        v = intr.fy * points_cam[..., 1] / z + intr.cy
        return torch.stack([u, v], dim=-1), z
    with np.errstate(divide="ignore", invalid="ignore"):
        u = intr.fx * points_cam[..., 0] / z + intr.cx
        v = intr.fy * points_cam[..., 1] / z + intr.cy
    return np.stack([u, v], axis=-1), z
