"""Undistortion of registered colour + depth image pairs (pinhole with OpenCV distortion
coefficients), done once per camera: the maps are built at construction, every frame is
one remap each.

The dataset readers and the tracking node use it, so an offline run and a live camera see
the same undistorted pixels.
"""

from __future__ import annotations

import cv2
import numpy as np

from .geometry import Intrinsics


class Undistorter:
    """Undistorts the frames of one camera (``camera.distortion`` non-empty).

    Colour is resampled bilinearly through fixed-point maps (1/32 pixel: faster than float
    maps, well under the images' own quantisation); depth through the float maps with the
    nearest pixel, so no depth is blended across an object's edge."""

    def __init__(self, camera: Intrinsics):
        if not camera.has_distortion:
            raise ValueError(f"{camera}: no distortion coefficients to undo")
        self.camera = camera
        #: the camera of the undistorted images (same matrix, no distortion)
        self.intrinsics = camera.undistorted()
        mx, my = cv2.initUndistortRectifyMap(camera.K, np.asarray(camera.distortion, np.float64), None, camera.K,
                                             (camera.width, camera.height), cv2.CV_32FC1)
        self._depth_maps = (mx, my)
        self._color_maps = cv2.convertMaps(mx, my, cv2.CV_16SC2)

    def color(self, image: np.ndarray) -> np.ndarray:
        """[H,W,3] (or [H,W]) image of the distorted camera -> the undistorted one."""
        return cv2.remap(image, *self._color_maps, cv2.INTER_LINEAR)

    def depth(self, image: np.ndarray) -> np.ndarray:
        """[H,W] depth (any dtype; metres or raw units) -> the undistorted one (nearest)."""
        return cv2.remap(image, *self._depth_maps, cv2.INTER_NEAREST)

    def __call__(self, color: np.ndarray, depth: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Both images of a registered pair."""
        return self.color(color), self.depth(depth)
