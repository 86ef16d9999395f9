"""ApproximateTimeSync: matching within slop, drops by reason, bounded memory, camera info."""

from __future__ import annotations

import random
import subprocess
import sys
import tracemalloc
from pathlib import Path

import pytest

from nis_slam_ros.sync import DROP_REASONS, ApproximateTimeSync

MS = 1_000_000
T0 = 1_305_031_452_791_720_000  # a TUM-like epoch stamp, ns
REPO = Path(__file__).resolve().parents[2]


def _sync(**kwargs) -> ApproximateTimeSync:
    kwargs.setdefault("slop", 0.02)
    kwargs.setdefault("camera_info", "info")
    return ApproximateTimeSync(["color", "depth"], **kwargs)


def _feed(sync, events):
    out = []
    for topic, stamp in events:
        out += sync.add(topic, stamp, (topic, stamp))
    return out


def test_equal_stamps_match_as_soon_as_complete():
    sync = _sync()
    assert sync.add("info", T0, "K") == []
    assert sync.add("color", T0, "c0") == []
    frames = sync.add("depth", T0, "d0")
    assert len(frames) == 1
    f = frames[0]
    assert f.stamp_ns == T0 and f.messages == {"color": "c0", "depth": "d0"}
    assert f.camera_info == "K" and f.camera_info_stamp_ns == T0 and f.spread_ns == 0
    stats = sync.stats()
    assert stats["matched"] == 1 and sum(stats["dropped"].values()) == 0
    assert stats["queued"] == {"color": 0, "depth": 0}


def test_matching_within_slop_picks_the_closest_and_drops_the_rest():
    sync = _sync(slop=0.015)
    # Depth runs 7 ms behind colour at 30 Hz (period 33 ms), with one extra depth frame 3 ms
    # after a colour stamp that is closer than the lagging one.
    events = [("info", T0)]
    for i in range(5):
        c = T0 + i * 33 * MS
        events += [("color", c), ("depth", c + 7 * MS)]
    events.insert(4, ("depth", T0 + 33 * MS + 3 * MS))  # closer to colour 1 than +7 ms
    events.sort(key=lambda e: (e[1], e[0]))
    frames = _feed(sync, events)
    assert [f.stamp_ns for f in frames] == [T0 + i * 33 * MS for i in range(5)]
    offsets = [f.stamps_ns["depth"] - f.stamp_ns for f in frames]
    assert offsets == [7 * MS, 3 * MS, 7 * MS, 7 * MS, 7 * MS]
    stats = sync.stats()
    assert stats["dropped"]["no_match"] == 1  # the +7 ms depth of colour 1
    assert stats["dropped_by_topic"] == {"depth": {"no_match": 1}}
    assert stats["max_spread_ms"] == pytest.approx(7.0)


def test_outside_slop_is_no_match_on_either_side():
    sync = _sync(slop=0.01)
    sync.add("info", T0, "K")
    # colour 0 has no depth within 10 ms (depth at +25 ms is past the window): dropped.
    assert _feed(sync, [("color", T0), ("depth", T0 + 25 * MS)]) == []
    assert sync.stats()["dropped_by_topic"] == {"color": {"no_match": 1}}
    # colour at +24 ms matches the waiting depth (at or after it: nothing closer can come).
    frames = _feed(sync, [("color", T0 + 24 * MS)])
    assert [f.stamps_ns["depth"] for f in frames] == [T0 + 25 * MS]
    # A depth too old for every queued colour is dropped when the next colour is examined.
    frames = _feed(sync, [("depth", T0 + 40 * MS), ("color", T0 + 60 * MS),
                          ("depth", T0 + 61 * MS)])
    assert [f.stamp_ns for f in frames] == [T0 + 60 * MS]
    assert sync.stats()["dropped_by_topic"]["depth"] == {"no_match": 1}


def test_waits_while_a_closer_message_may_still_arrive():
    sync = _sync(slop=0.02)
    sync.add("info", T0, "K")
    assert _feed(sync, [("color", T0), ("depth", T0 - 15 * MS)]) == []  # all depth older
    frames = _feed(sync, [("depth", T0 - 2 * MS)])  # still older: keep waiting
    assert frames == []
    frames = _feed(sync, [("depth", T0 + 30 * MS)])  # past c: decide on the closest (-2 ms)
    assert [f.stamps_ns["depth"] - T0 for f in frames] == [-2 * MS]
    assert sync.stats()["dropped"]["no_match"] == 1  # the -15 ms depth


def test_out_of_order_and_duplicate_stamps_are_dropped_and_counted():
    sync = _sync(jump_back_reset=1.0)
    sync.add("info", T0, "K")
    frames = _feed(sync, [
        ("color", T0), ("color", T0),  # duplicate
        ("depth", T0),
        ("color", T0 + 66 * MS), ("color", T0 + 33 * MS),  # out of order (33 ms back)
        ("depth", T0 + 33 * MS), ("depth", T0 + 66 * MS), ("depth", T0 + 66 * MS),
        ("info", T0),  # duplicate camera info stamp
    ])
    assert [f.stamp_ns for f in frames] == [T0, T0 + 66 * MS]
    stats = sync.stats()
    assert stats["dropped_by_topic"] == {
        "color": {"duplicate_stamp": 1, "out_of_order": 1},
        "depth": {"duplicate_stamp": 1, "no_match": 1},
        "info": {"duplicate_stamp": 1},
    }
    assert stats["received"] == {"color": 4, "depth": 4, "info": 2}
    assert stats["resets"] == 0


def test_bounded_memory_under_a_burst():
    sync = _sync(queue_size=8, slop=0.0005)
    sync.add("info", T0, "K")
    payload = bytes(1000)
    tracemalloc.start()
    try:
        for i in range(5000):  # colour only: nothing can ever match
            assert sync.add("color", T0 + i * MS, payload + bytes(i % 7)) == []
        current, _ = tracemalloc.get_traced_memory()
    finally:
        tracemalloc.stop()
    stats = sync.stats()
    assert stats["queued"]["color"] == 8
    assert stats["dropped_by_topic"] == {"color": {"queue_overflow": 5000 - 8}}
    assert current < 200_000  # 8 queued ~1 kB payloads, not 5000
    # The queue still holds the newest messages: a depth frame matches the newest colour and
    # the older colours (more than the slop before it) are dropped as unmatchable.
    frames = sync.add("depth", T0 + 4999 * MS, "d")
    assert [f.stamp_ns for f in frames] == [T0 + 4999 * MS]
    assert sync.stats()["dropped_by_topic"]["color"]["no_match"] == 7


def test_missing_camera_info_holds_sets_then_counts_what_overflows():
    sync = _sync(queue_size=4)
    frames = _feed(sync, [(t, T0 + i * 33 * MS) for i in range(10) for t in ("color", "depth")])
    assert frames == []
    stats = sync.stats()
    assert stats["dropped"]["missing_camera_info"] == 2 * (10 - 4)  # colour and depth each
    assert stats["dropped"]["queue_overflow"] == 0
    # The first camera info releases the four waiting sets at once (closest info within slop
    # for the first, the newest one for the others).
    frames = sync.add("info", T0 + 6 * 33 * MS, "K")
    assert [f.stamp_ns for f in frames] == [T0 + i * 33 * MS for i in range(6, 10)]
    assert all(f.camera_info == "K" for f in frames)
    assert sync.stats()["queued"] == {"color": 0, "depth": 0}


def test_camera_info_closest_within_slop_else_newest():
    sync = _sync(slop=0.005)
    _feed(sync, [("info", T0 - 100 * MS), ("info", T0 + 2 * MS), ("info", T0 + 4 * MS)])
    frames = sync.add("color", T0, "c") + sync.add("depth", T0, "d")
    assert [f.camera_info_stamp_ns for f in frames] == [T0 + 2 * MS]
    frames = sync.add("color", T0 + 500 * MS, "c") + sync.add("depth", T0 + 500 * MS, "d")
    assert [f.camera_info_stamp_ns for f in frames] == [T0 + 4 * MS]


def test_without_camera_info_topic_sets_have_none():
    sync = ApproximateTimeSync(["color", "depth", "segmentation"], slop=0.01)
    frames = _feed(sync, [("color", T0), ("segmentation", T0), ("depth", T0 + MS)])
    assert len(frames) == 1 and frames[0].camera_info is None
    assert set(frames[0].messages) == {"color", "depth", "segmentation"}
    with pytest.raises(KeyError):
        sync.add("info", T0, "K")


def test_a_bag_loop_restarts_each_topic():
    sync = _sync(jump_back_reset=0.1)
    stamps = [T0 + i * 33 * MS for i in range(9)]  # 0.26 s, longer than the reset threshold
    events = [(t, s) for _ in range(2) for s in stamps for t in ("color", "depth", "info")]
    frames = _feed(sync, events)
    assert [f.stamp_ns for f in frames] == stamps + stamps
    stats = sync.stats()
    assert stats["resets"] == 3 and sum(stats["dropped"].values()) == 0
    with pytest.raises(ValueError):
        ApproximateTimeSync(["a", "a"])


def test_reset_drops_queued_messages_as_time_jump():
    sync = _sync()
    _feed(sync, [("color", T0), ("color", T0 + MS)])
    sync.reset()
    assert sync.stats()["dropped_by_topic"] == {"color": {"time_jump": 2}}
    sync.add("info", T0, "K")
    assert len(_feed(sync, [("color", T0), ("depth", T0)])) == 1


def test_random_streams_are_deterministic_and_every_message_accounted_for():
    def run(seed):
        rng = random.Random(seed)
        sync = _sync(slop=0.01, queue_size=5)
        events = []
        for i in range(300):
            base = T0 + i * 33 * MS
            for topic in ("color", "depth", "info"):
                if rng.random() < 0.9:
                    events.append((base + rng.randint(-8, 8) * MS, rng.random(), topic))
        events.sort()  # arrival order: by stamp plus jitter
        for i in range(0, len(events) - 1, 17):  # some swapped arrivals -> out of order
            events[i], events[i + 1] = events[i + 1], events[i]
        frames = _feed(sync, [(t, s) for s, _, t in events])
        return frames, sync.stats()

    frames_a, stats_a = run(7)
    frames_b, stats_b = run(7)
    assert [f.stamps_ns for f in frames_a] == [f.stamps_ns for f in frames_b]
    assert stats_a == stats_b
    assert stats_a["matched"] > 150 and stats_a["max_spread_ms"] <= 10.0
    assert set(stats_a["dropped"]) == set(DROP_REASONS)
    for topic in ("color", "depth"):
        dropped = sum(stats_a["dropped_by_topic"].get(topic, {}).values())
        assert stats_a["received"][topic] == (stats_a["matched"] + dropped
                                              + stats_a["queued"][topic])
    for f in frames_a:
        assert abs(f.stamps_ns["depth"] - f.stamp_ns) <= 10 * MS


def test_sync_module_does_not_import_rclpy():
    code = ("import sys; sys.path.insert(0, %r); import nis_slam_ros.sync; "
            "assert 'rclpy' not in sys.modules" % str(REPO))
    result = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True,
                            timeout=60)
    assert result.returncode == 0, result.stderr


def test_stamps_going_backwards_are_counted_even_when_nothing_is_dropped():
    """A second stream on the same topics (stamps jumping back by seconds, queues empty):
    the restarts drop nothing, but every step back is counted per topic."""
    sync = ApproximateTimeSync(["color", "depth"], slop=0.01, queue_size=4)
    for k, t in enumerate([10.0, 10.1, 2.0, 10.2, 2.1]):  # two interleaved scenes
        stamp = int(t * 1e9)
        sync.add("color", stamp, k)
        sync.add("depth", stamp, k)
    stats = sync.stats()
    assert stats["backwards"] == {"color": 2, "depth": 2}
    assert stats["resets"] == 4 and stats["dropped"]["time_jump"] == 0
