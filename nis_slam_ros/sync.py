"""Approximate-time synchronisation of RGB-D streams by header stamp, without message_filters.

Pure Python (no rclpy), deterministic: the output depends only on the order of ``add`` calls.
Stamps are integer nanoseconds (``conversions.stamp_to_ns(msg.header.stamp)``).

The first of ``topics`` is the reference (the colour image). For the oldest queued reference
message at stamp ``c``, every other topic contributes its queued message closest to ``c``
within ``slop``; that choice is made once the topic has a message at or after ``c`` (no later
one can be closer), so with equal stamps on all topics a set is emitted as soon as its last
message arrives. A reference message that cannot be matched any more (another topic moved
past ``c + slop``) and messages older than every reference still queued are dropped as
``no_match``. Matching is reference-driven and greedy (oldest reference first, no look-ahead
for a later reference that would be closer to the same partner): low latency, and optimal when
the topics run at the same rate, as registered RGB-D streams do.

The camera info is not waited for per frame: a set takes the info closest to ``c`` within
``slop``, else the newest info received (intrinsics rarely change; drivers that publish
CameraInfo once or at a low rate work too). Until the first info arrives, complete sets wait
in the queues; what the bounded queues evict meanwhile (and the partners left behind by an
evicted reference) is counted as ``missing_camera_info``.

Memory is bounded: at most ``queue_size`` messages per topic and ``camera_info_queue_size``
infos; overflow drops the oldest. Every drop is counted by reason and topic (``stats()``).
A stamp more than ``jump_back_reset`` seconds older than its topic's previous one (a bag
loop, a restarted driver) restarts that topic: its queue is dropped (``time_jump``) and the
stream goes on from the new stamp; smaller steps back are ``out_of_order``, equal stamps
``duplicate_stamp``. Every stamp at or before its predecessor is also counted per topic in
``stats()["backwards"]`` (a restart drops nothing when the queue is empty, so the drop counts
alone miss it): a stream that steps back is a second publisher on the topic or a replayed
bag, whose frames would otherwise mix into one trajectory.
"""

from __future__ import annotations

from collections import deque
from collections.abc import Sequence
from dataclasses import dataclass
from typing import Any

#: Every drop reason ``stats()`` reports.
DROP_REASONS = ("out_of_order", "duplicate_stamp", "no_match", "queue_overflow",
                "missing_camera_info", "time_jump")

_NS = 1_000_000_000


@dataclass(frozen=True)
class SyncedFrame:
    """One synchronised set: ``messages`` and ``stamps_ns`` per topic (reference first);
    ``camera_info`` and its stamp, or None when no camera info topic is configured."""

    stamp_ns: int
    messages: dict[str, Any]
    stamps_ns: dict[str, int]
    camera_info: Any = None
    camera_info_stamp_ns: int | None = None

    @property
    def spread_ns(self) -> int:
        """Largest minus smallest stamp of the synchronised messages (camera info excluded)."""
        return max(self.stamps_ns.values()) - min(self.stamps_ns.values())


class ApproximateTimeSync:
    """Approximate-time synchroniser of ``topics`` (reference first) plus an optional camera
    info topic. ``slop`` and ``jump_back_reset`` in seconds (``jump_back_reset=None``: never
    restart a topic, every step back is ``out_of_order``)."""

    def __init__(self, topics: Sequence[str], slop: float = 0.02, queue_size: int = 10,
                 camera_info: str | None = None, camera_info_queue_size: int = 4,
                 jump_back_reset: float | None = 0.1) -> None:
        topics = list(topics)
        if not topics or len(set(topics)) != len(topics):
            raise ValueError(f"topics must be distinct and non-empty, got {topics}")
        if camera_info is not None and camera_info in topics:
            raise ValueError(f"camera info topic {camera_info!r} is also a synchronised topic")
        if not slop >= 0:
            raise ValueError(f"slop must be >= 0 s, got {slop}")
        if queue_size < 1 or camera_info_queue_size < 1:
            raise ValueError("queue sizes must be >= 1")
        if jump_back_reset is not None and not jump_back_reset > 0:
            raise ValueError(f"jump_back_reset must be > 0 s or None, got {jump_back_reset}")
        self.topics = topics
        self.camera_info_topic = camera_info
        self.slop_ns = round(slop * _NS)
        self.queue_size = int(queue_size)
        self.jump_back_ns = None if jump_back_reset is None else round(jump_back_reset * _NS)
        inputs = topics + ([camera_info] if camera_info is not None else [])
        self._queues: dict[str, deque[tuple[int, Any]]] = {t: deque() for t in topics}
        self._infos: deque[tuple[int, Any]] = deque(maxlen=int(camera_info_queue_size))
        self._last: dict[str, int | None] = dict.fromkeys(inputs)
        self._received = dict.fromkeys(inputs, 0)
        self._backwards = dict.fromkeys(inputs, 0)
        self._dropped = {t: dict.fromkeys(DROP_REASONS, 0) for t in inputs}
        self._matched = 0
        self._resets = 0
        self._max_spread_ns = 0
        self._waiting_for_info = False

    # ------------------------------------------------------------------ input
    def add(self, topic: str, stamp_ns: int, msg: Any) -> list[SyncedFrame]:
        """Offer one message; returns the sets it completed (oldest first, often empty)."""
        if topic not in self._last:
            raise KeyError(f"topic {topic!r} is not synchronised here")
        stamp_ns = int(stamp_ns)
        self._received[topic] += 1
        last = self._last[topic]
        if last is not None and stamp_ns <= last:
            self._backwards[topic] += 1
            if stamp_ns == last:
                self._drop(topic, "duplicate_stamp")
                return []
            if self.jump_back_ns is None or last - stamp_ns <= self.jump_back_ns:
                self._drop(topic, "out_of_order")
                return []
            self._restart(topic)
        self._last[topic] = stamp_ns
        if topic == self.camera_info_topic:
            self._infos.append((stamp_ns, msg))
        else:
            queue = self._queues[topic]
            queue.append((stamp_ns, msg))
            if len(queue) > self.queue_size:
                queue.popleft()
                self._drop(topic, "missing_camera_info" if self._waiting_for_info
                           else "queue_overflow")
        return self._match()

    def reset(self) -> None:
        """Forget every queued message and previous stamp (e.g. on a clock jump); queued
        messages are counted as ``time_jump`` drops."""
        for topic in self._last:
            self._restart(topic)

    # ------------------------------------------------------------------ matching
    def _match(self) -> list[SyncedFrame]:
        out = []
        ref_topic = self.topics[0]
        ref = self._queues[ref_topic]
        while ref:
            c = ref[0][0]
            lo, hi = c - self.slop_ns, c + self.slop_ns
            chosen: dict[str, int] = {}
            unmatchable = undecided = False
            for topic in self.topics[1:]:
                queue = self._queues[topic]
                while queue and queue[0][0] < lo:  # too old for every queued reference
                    queue.popleft()
                    self._drop(topic, "missing_camera_info" if self._waiting_for_info
                               else "no_match")
                if not queue:
                    undecided = True
                elif queue[0][0] > hi:
                    unmatchable = True
                elif queue[-1][0] < c:
                    undecided = True  # a closer message may still arrive
                else:
                    chosen[topic] = _closest(queue, c, hi)
            if unmatchable:
                ref.popleft()
                self._drop(ref_topic, "no_match")
                continue
            if undecided:
                break
            info = None
            if self.camera_info_topic is not None:
                if not self._infos:
                    self._waiting_for_info = True
                    break
                info = self._infos[_closest_or_newest(self._infos, c, lo, hi)]
            self._waiting_for_info = False
            out.append(self._emit(chosen, info))
        return out

    def _emit(self, chosen: dict[str, int], info: tuple[int, Any] | None) -> SyncedFrame:
        ref_topic = self.topics[0]
        stamp, msg = self._queues[ref_topic].popleft()
        messages, stamps = {ref_topic: msg}, {ref_topic: stamp}
        for topic, index in chosen.items():
            queue = self._queues[topic]
            for _ in range(index):
                queue.popleft()
                self._drop(topic, "no_match")
            stamps[topic], messages[topic] = queue.popleft()
        frame = SyncedFrame(stamp, messages, stamps,
                            None if info is None else info[1],
                            None if info is None else info[0])
        self._matched += 1
        self._max_spread_ns = max(self._max_spread_ns, frame.spread_ns)
        return frame

    # ------------------------------------------------------------------ bookkeeping
    def _drop(self, topic: str, reason: str, count: int = 1) -> None:
        self._dropped[topic][reason] += count

    def _restart(self, topic: str) -> None:
        """Forget ``topic``'s queue (dropped as ``time_jump``) and previous stamp."""
        queue = self._infos if topic == self.camera_info_topic else self._queues[topic]
        if topic != self.camera_info_topic:
            self._drop(topic, "time_jump", len(queue))
        queue.clear()
        self._last[topic] = None
        self._resets += 1

    def stats(self) -> dict:
        """Counters for a periodic log line: messages received and queued per topic, sets
        matched, drops by reason (total and per topic, non-zero only), topic restarts, stamps at
        or before their predecessor per topic (``backwards``), the largest stamp spread of a
        matched set (ms)."""
        totals = {r: sum(d[r] for d in self._dropped.values()) for r in DROP_REASONS}
        return {
            "received": dict(self._received),
            "matched": self._matched,
            "dropped": totals,
            "dropped_by_topic": {t: {r: n for r, n in d.items() if n}
                                 for t, d in self._dropped.items() if any(d.values())},
            "queued": {t: len(q) for t, q in self._queues.items()},
            "resets": self._resets,
            "backwards": dict(self._backwards),
            "max_spread_ms": self._max_spread_ns / 1e6,
        }


def _closest(queue: deque[tuple[int, Any]], c: int, hi: int) -> int:
    """Index of the message closest to ``c`` among the sorted ``queue``'s stamps <= ``hi``
    (the earlier one on a tie); the queue's first stamp is within the window."""
    best, best_dt = 0, abs(queue[0][0] - c)
    for i, (stamp, _) in enumerate(queue):
        if stamp > hi:
            break
        if abs(stamp - c) < best_dt:
            best, best_dt = i, abs(stamp - c)
    return best


def _closest_or_newest(infos: deque[tuple[int, Any]], c: int, lo: int, hi: int) -> int:
    """Index of the info closest to ``c`` within [lo, hi], else of the newest one."""
    inside = [i for i, (stamp, _) in enumerate(infos) if lo <= stamp <= hi]
    if not inside:
        return len(infos) - 1
    return min(inside, key=lambda i: abs(infos[i][0] - c))
