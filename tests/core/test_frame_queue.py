"""FrameQueue: frames wait in order, each at most max_age seconds; the newest always stays."""

import pytest

from nis_slam_core.frame_queue import FrameQueue


def test_a_slow_step_is_caught_up_in_order():
    q = FrameQueue(0.1)
    for i in range(3):  # 30 Hz frames while tracking was busy for ~70 ms
        assert q.put(i, i / 30) == []
    taken = []
    for now in (0.07, 0.09, 0.11):
        waiting, skipped = q.take(now)
        assert skipped == []
        taken.append(waiting.item)
    assert taken == [0, 1, 2]
    assert q.take(0.2) == (None, [])


def test_frames_older_than_max_age_are_skipped_but_the_newest_stays():
    q = FrameQueue(0.1)
    for i in range(10):  # tracking stalled for 0.3 s
        skipped = q.put(i, i / 30)
        assert [w.item for w in skipped] == ([i - 4] if i >= 4 else [])  # 4 frames = 0.133 s > 0.1 s
    assert len(q) == 4
    waiting, skipped = q.take(5.0)  # much later: only the newest is still worth a pose
    assert waiting.item == 9 and [w.item for w in skipped] == [6, 7, 8]
    assert waiting.arrived == pytest.approx(9 / 30)


def test_max_age_zero_keeps_the_newest_only():
    q = FrameQueue(0.0)
    q.put("a", 1.0)
    assert [w.item for w in q.put("b", 1.033)] == ["a"]
    waiting, skipped = q.take(1.05)
    assert waiting.item == "b" and skipped == []


def test_a_negative_age_is_refused():
    with pytest.raises(ValueError, match="max_age"):
        FrameQueue(-0.1)
    with pytest.raises(ValueError, match="max_age"):
        FrameQueue(float("nan"))
