"""Undistorter: a distorted pinhole image of a known pattern comes back undistorted, colour
bilinear (fixed-point maps agree with float maps), depth by nearest pixel (no blended
values); a camera without distortion is refused."""

from __future__ import annotations

import cv2
import numpy as np
import pytest

from nis_slam_core.geometry import Intrinsics
from nis_slam_core.undistortion import Undistorter

# the fr2 camera of the TUM benchmark: strong radial distortion
CAMERA = Intrinsics(520.9, 521.0, 325.1, 249.7, 160, 120, (0.2312, -0.7849, -0.0033, -0.0001, 0.9172)).resized(160, 120)


def _distorted(undistorted: np.ndarray, camera: Intrinsics) -> np.ndarray:
    """What the distorted camera sees of an ideal pinhole image (inverse mapping)."""
    u, v = np.meshgrid(np.arange(camera.width, dtype=np.float64), np.arange(camera.height, dtype=np.float64))
    pts = np.stack([u.ravel(), v.ravel()], 1)[:, None, :]
    ideal = cv2.undistortPoints(pts, camera.K, np.asarray(camera.distortion), P=camera.K).reshape(
        camera.height, camera.width, 2).astype(np.float32)
    return cv2.remap(undistorted, ideal[..., 0], ideal[..., 1], cv2.INTER_LINEAR)


def test_undistortion_recovers_the_pinhole_image():
    u, v = np.meshgrid(np.arange(160), np.arange(120))
    smooth = np.stack([u * 1.5, v * 2.0, (u + v) * 0.7], -1).astype(np.uint8)  # a linear ramp
    raw = _distorted(smooth, CAMERA)
    und = Undistorter(CAMERA)
    back = und.color(raw).astype(np.float64)
    core = (slice(20, 100), slice(25, 135))  # away from the border the distortion leaves empty
    assert np.abs(back[core] - smooth[core]).mean() < 1.5
    assert np.abs(raw[core].astype(np.float64) - smooth[core]).mean() > 5.0  # the distortion was real
    assert und.intrinsics == CAMERA.undistorted() and not und.intrinsics.has_distortion
    float_maps = cv2.initUndistortRectifyMap(CAMERA.K, np.asarray(CAMERA.distortion), None, CAMERA.K, (160, 120),
                                             cv2.CV_32FC1)
    exact = cv2.remap(raw, *float_maps, cv2.INTER_LINEAR).astype(int)
    assert np.abs(exact[core] - und.color(raw)[core]).max() <= 2


def test_depth_is_resampled_by_nearest_pixel_only():
    rng = np.random.default_rng(0)
    depth = rng.choice([0.0, 1.0, 2.5], size=(120, 160)).astype(np.float32)
    color = np.zeros((120, 160, 3), np.uint8)
    _, out = Undistorter(CAMERA)(color, depth)
    assert out.dtype == np.float32 and set(np.unique(out)) <= {0.0, 1.0, 2.5}
    raw16 = (depth * 1000).astype(np.uint16)
    assert set(np.unique(Undistorter(CAMERA).depth(raw16))) <= {0, 1000, 2500}


def test_a_camera_without_distortion_is_refused():
    with pytest.raises(ValueError, match="distortion"):
        Undistorter(CAMERA.undistorted())
