"""Feature-based re-localisation: the camera pose of a frame from ORB matches to a reference
RGB-D frame with a known pose (PnP + RANSAC), independent of how far the camera moved.

The SDF tracker converges only within about one truncation of the truth; after a gap in the
input or a sudden jump the camera can be tens of centimetres and degrees away. Matching the
frame's ORB features to the last well-tracked frame (whose depth gives each match a 3-D world
point) yields a pose from which the SDF fit converges again (ORB-SLAM / RTAB-Map do the same
with their keyframes' features).
"""

from __future__ import annotations

from dataclasses import dataclass

import cv2
import numpy as np

from .geometry import Intrinsics, backproject_pixels


@dataclass
class Reference:
    """A well-tracked frame: ORB keypoints' pixel positions [K,2], their world points [K,3]
    (metres, from the depth), and descriptors [K,32] uint8."""

    pixels: np.ndarray
    points: np.ndarray
    descriptors: np.ndarray


class FeatureRelocaliser:
    """PnP re-localisation against the last remembered frame.

    ``features``: ORB keypoints per frame; ``min_inliers``: RANSAC inliers a pose needs;
    ``reprojection_px``: the RANSAC threshold at 640 px image width (scaled with the width).
    ORB's patch (31 px at 640 wide, at least 15) shrinks with the image, and its FAST
    threshold is low (10), so small frames still give a few hundred keypoints."""

    def __init__(self, camera: Intrinsics, features: int = 1000, min_inliers: int = 15, reprojection_px: float = 3.0):
        self.camera = camera
        patch = int(np.clip(round(31 * camera.width / 640), 15, 31))
        self.orb = cv2.ORB_create(nfeatures=features, edgeThreshold=patch, patchSize=patch, fastThreshold=10)
        self.matcher = cv2.BFMatcher(cv2.NORM_HAMMING, crossCheck=True)
        self.min_inliers = min_inliers
        self.threshold = reprojection_px * camera.width / 640.0
        self.reference: Reference | None = None
        self._pending: tuple[np.ndarray, np.ndarray, np.ndarray] | None = None

    def _detect(self, color: np.ndarray) -> tuple[np.ndarray, np.ndarray | None]:
        gray = cv2.cvtColor(np.ascontiguousarray(color), cv2.COLOR_RGB2GRAY)
        keypoints, descriptors = self.orb.detectAndCompute(gray, None)
        return np.array([k.pt for k in keypoints], np.float64).reshape(-1, 2), descriptors

    def remember(self, color: np.ndarray, depth: np.ndarray, pose: np.ndarray) -> None:
        """Keep a well-tracked frame (colour [H,W,3] uint8, sanitised depth [H,W] metres, pose
        [4,4] camera-to-world) as the reference. Features are only computed when needed."""
        self._pending = (color, depth, np.asarray(pose, np.float64))

    def _reference(self) -> Reference | None:
        if self._pending is not None:
            color, depth, pose = self._pending
            self._pending = None
            pixels, desc = self._detect(color)
            self.reference = None
            if desc is not None and len(pixels):
                u, v = pixels[:, 0], pixels[:, 1]
                z = depth[np.clip(np.round(v).astype(int), 0, depth.shape[0] - 1),
                          np.clip(np.round(u).astype(int), 0, depth.shape[1] - 1)]
                ok = z > 0
                pc = backproject_pixels(self.camera, u, v, z)[ok]
                self.reference = Reference(pixels[ok], pc @ pose[:3, :3].T + pose[:3, 3], desc[ok])
        return self.reference

    def locate(self, color: np.ndarray) -> tuple[np.ndarray, int] | None:
        """(camera-to-world pose [4,4], RANSAC inliers) of a frame from its matches to the
        reference, or None (no reference, too few matches or inliers)."""
        ref = self._reference()
        if ref is None or len(ref.points) < self.min_inliers:
            return None
        pixels, desc = self._detect(color)
        if desc is None or len(pixels) < self.min_inliers:
            return None
        matches = self.matcher.match(desc, ref.descriptors)
        if len(matches) < self.min_inliers:
            return None
        obj = np.array([ref.points[m.trainIdx] for m in matches], np.float64)
        img = np.array([pixels[m.queryIdx] for m in matches], np.float64)
        ok, rvec, tvec, inliers = cv2.solvePnPRansac(obj, img, self.camera.K, None, iterationsCount=200,
                                                     reprojectionError=self.threshold, confidence=0.999,
                                                     flags=cv2.SOLVEPNP_EPNP)
        if not ok or inliers is None or len(inliers) < self.min_inliers:
            return None
        w2c = np.eye(4)
        w2c[:3, :3], w2c[:3, 3] = cv2.Rodrigues(rvec)[0], tvec.reshape(3)
        return np.linalg.inv(w2c), len(inliers)
