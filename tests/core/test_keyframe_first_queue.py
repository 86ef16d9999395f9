"""A full queue keeps keyframes before fusion views."""

import pytest

from nis_slam_core.keyframe_first_queue import KeyframeFirstQueue


def drain(q: KeyframeFirstQueue) -> list:
    return [q.pop().item for _ in range(len(q))]


def test_views_alone_keep_the_newest():
    q = KeyframeFirstQueue(2, 5)
    dropped = [q.push(f"v{i}", False) for i in range(4)]
    assert [d.item if d else None for d in dropped] == [None, None, "v0", "v1"]
    assert drain(q) == ["v2", "v3"]


def test_a_new_image_displaces_the_oldest_view_first():
    q = KeyframeFirstQueue(2, 5)
    q.push("v0", False)
    q.push("k1", True)
    assert q.push("k2", True).item == "v0"
    assert q.push("v3", False).item == "v3"  # only keyframes queued: the view is refused
    assert drain(q) == ["k1", "k2"]


def test_a_burst_of_keyframes_fills_the_larger_bound_then_the_oldest_goes():
    q = KeyframeFirstQueue(2, 4)
    dropped = [q.push(f"k{i}", True) for i in range(6)]
    assert [d.item for d in dropped if d] == ["k0", "k1"]
    assert drain(q) == ["k2", "k3", "k4", "k5"]
    with pytest.raises(IndexError):
        q.pop()


def test_bounds_are_checked():
    with pytest.raises(ValueError):
        KeyframeFirstQueue(0, 3)
    with pytest.raises(ValueError):
        KeyframeFirstQueue(3, 2)


def test_take_all_empties_the_queue_oldest_first():
    q = KeyframeFirstQueue(3, 3)
    for item, kf in (("k0", True), ("v1", False), ("k2", True)):
        q.push(item, kf)
    assert q.take_all() == ["k0", "v1", "k2"] and len(q) == 0
