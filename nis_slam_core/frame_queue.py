"""The frames a live tracker has not got to yet: a short, age-bounded queue.

A camera does not wait for tracking. Keeping only the newest frame skips one every time a
step runs a little long (a map update applied, a keyframe sent, the CPU shared with mapping),
although the tracker, on average faster than the camera, would catch up a frame later. So
frames wait in arrival order, but only as long as a pose for them is still worth having: a
frame that has waited more than ``max_age`` seconds is skipped, unless it is the newest one.
``max_age`` = 0 keeps the newest frame only. Both the tracking node and
:func:`nis_slam_core.live.replay` hold their frames in one.
"""

from __future__ import annotations

from collections import deque
from dataclasses import dataclass
from typing import Generic, TypeVar

T = TypeVar("T")


@dataclass(frozen=True)
class Waiting(Generic[T]):
    """One queued frame and when it arrived (s, a monotonic clock)."""

    arrived: float
    item: T


class FrameQueue(Generic[T]):
    """Frames in arrival order, each kept at most ``max_age`` s (the newest always).

    Not thread-safe: the caller holds its own lock. ``put`` and ``take`` return the frames
    they skipped, oldest first, for the caller to count."""

    def __init__(self, max_age: float):
        if not max_age >= 0:
            raise ValueError(f"max_age must be >= 0 s, got {max_age}")
        self.max_age = float(max_age)
        self._waiting: deque[Waiting[T]] = deque()

    def __len__(self) -> int:
        return len(self._waiting)

    def put(self, item: T, arrived: float) -> list[Waiting[T]]:
        """Queue ``item`` (arrived at ``arrived`` s); the frames it makes too old are skipped."""
        self._waiting.append(Waiting(arrived, item))
        return self._expire(arrived)

    def take(self, now: float) -> tuple[Waiting[T] | None, list[Waiting[T]]]:
        """The oldest frame still young enough at ``now`` (None when nothing waits) and the
        frames skipped on the way to it."""
        skipped = self._expire(now)
        return (self._waiting.popleft() if self._waiting else None), skipped

    def _expire(self, now: float) -> list[Waiting[T]]:
        skipped = []
        while len(self._waiting) > 1 and now - self._waiting[0].arrived > self.max_age:
            skipped.append(self._waiting.popleft())
        return skipped
