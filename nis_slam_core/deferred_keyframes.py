"""Keyframes the live schedule wanted while mapping was busy, kept spread along the path.

On the live schedule a keyframe is taken only when the mapper has absorbed the last one
(:class:`~nis_slam_core.frontend.KeyframePolicy`); one wanted meanwhile is deferred. While the
first map is being built (seconds on a loaded CPU) every wanted keyframe is deferred, and the
map covers only what the mapper later gets of them. :class:`DeferredKeyframes` holds a bounded
number and, when full, drops the one whose neighbours lie closest together in camera motion
(the most redundant), so the kept ones cover the whole path instead of only its newest stretch.
The front end hands them to the mapper one at a time whenever it has absorbed a keyframe and
none is wanted where the camera is, and all that are left when the input ends.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from .geometry import so3_log


@dataclass
class DeferredKeyframe:
    """A live keyframe the mapper could not take when it was wanted: color [H,W,3] uint8,
    depth [H,W] metres, pose [4,4] camera-to-world."""

    index: int
    stamp_ns: int
    color: np.ndarray
    depth: np.ndarray
    pose: np.ndarray


def motion_distance(a: np.ndarray, b: np.ndarray, translation: float, rotation: float) -> float:
    """How far apart two camera poses [4,4] are, in keyframe spacings: metres between the
    centres over ``translation`` plus radians between the orientations over ``rotation``."""
    rel = a[:3, :3].T @ b[:3, :3]
    return float(np.linalg.norm(a[:3, 3] - b[:3, 3]) / translation + np.linalg.norm(so3_log(rel)) / rotation)


class DeferredKeyframes:
    """At most ``capacity`` deferred keyframes in the order they were wanted.

    translation (metres), rotation (radians): the keyframe spacing that scales
    :func:`motion_distance`. When full, adding one drops the kept one (never the oldest or the
    new one) whose removal leaves the smallest motion gap between its neighbours; with
    ``capacity`` 1 the new one replaces the old. ``dropped`` counts those dropped."""

    def __init__(self, capacity: int, translation: float, rotation: float):
        if capacity < 1:
            raise ValueError(f"capacity must be at least 1, got {capacity}")
        self.capacity = capacity
        self.translation = translation
        self.rotation = rotation
        self.items: list[DeferredKeyframe] = []
        self.dropped = 0

    def __len__(self) -> int:
        return len(self.items)

    def __bool__(self) -> bool:
        return bool(self.items)

    def add(self, kf: DeferredKeyframe) -> None:
        """Keep ``kf``; if that makes one too many, drop the most redundant."""
        self.items.append(kf)
        if len(self.items) <= self.capacity:
            return
        self.dropped += 1
        if len(self.items) == 2:
            del self.items[0]
            return
        poses = [k.pose for k in self.items]
        gaps = [motion_distance(poses[i - 1], poses[i + 1], self.translation, self.rotation)
                for i in range(1, len(poses) - 1)]
        del self.items[1 + int(np.argmin(gaps))]

    def pop_oldest(self) -> DeferredKeyframe:
        """The oldest kept keyframe, forgotten here (IndexError when none)."""
        return self.items.pop(0)

    def take_all(self) -> list[DeferredKeyframe]:
        """Every kept keyframe, oldest first, forgotten here."""
        out, self.items = self.items, []
        return out
