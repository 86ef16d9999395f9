"""A bounded queue of keyframes and fusion views, keyframes first.

The segmentation and mapping nodes each queue what tracking sends: keyframes (mapped: their
loss is a hole in the map or its semantics) and fusion views (their semantics only refine
the next keyframe's). Both workers can fall behind, and keyframes can come in a burst (the
ones deferred while mapping was busy, sent when the input ends). So when the queue is full a
new item first displaces the oldest view; keyframes alone may fill up to a larger bound
before the oldest of them goes; a view that finds only keyframes is refused. Where every
item is a view (the segmentation node on the exact schedule) the oldest is dropped.
"""

from __future__ import annotations

from collections import deque
from dataclasses import dataclass
from typing import Generic, TypeVar

T = TypeVar("T")


@dataclass(frozen=True)
class Queued(Generic[T]):
    """One waiting item; ``keyframe``: it is mapped (not only fused)."""

    item: T
    keyframe: bool


class KeyframeFirstQueue(Generic[T]):
    """First in, first out; ``capacity`` items in all, or up to ``keyframe_capacity`` (at
    least ``capacity``) when all of them are keyframes."""

    def __init__(self, capacity: int, keyframe_capacity: int):
        if capacity < 1 or keyframe_capacity < capacity:
            raise ValueError(f"need 1 <= capacity <= keyframe_capacity, got {capacity}, {keyframe_capacity}")
        self.capacity = capacity
        self.keyframe_capacity = keyframe_capacity
        self.items: deque[Queued[T]] = deque()

    def __len__(self) -> int:
        return len(self.items)

    def push(self, item: T, keyframe: bool) -> Queued[T] | None:
        """Queue ``item``; returns the one dropped to make room (possibly ``item`` itself, a
        view refused by a queue of keyframes), None when nothing was dropped."""
        new = Queued(item, keyframe)
        if len(self.items) < self.capacity:
            self.items.append(new)
            return None
        view = next((q for q in self.items if not q.keyframe), None)
        if view is not None:
            self.items.remove(view)
            self.items.append(new)
            return view
        if not keyframe:
            return new
        self.items.append(new)
        return self.items.popleft() if len(self.items) > self.keyframe_capacity else None

    def pop(self) -> Queued[T]:
        """The oldest waiting item (IndexError when none)."""
        return self.items.popleft()

    def take_all(self) -> list[T]:
        """Every waiting item, oldest first; the queue is empty after."""
        out = [q.item for q in self.items]
        self.items.clear()
        return out
