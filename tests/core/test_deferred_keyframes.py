"""Deferred keyframes stay spread along the camera path when more are wanted than are kept."""

import numpy as np
import pytest

from nis_slam_core.deferred_keyframes import DeferredKeyframe, DeferredKeyframes, motion_distance
from nis_slam_core.geometry import so3_exp


def pose(x: float = 0.0, yaw: float = 0.0) -> np.ndarray:
    out = np.eye(4)
    out[:3, :3] = so3_exp(np.array([0.0, yaw, 0.0]))
    out[0, 3] = x
    return out


def keyframe(index: int, p: np.ndarray) -> DeferredKeyframe:
    return DeferredKeyframe(index, 1000 + index, np.zeros((2, 2, 3), np.uint8), np.ones((2, 2), np.float32), p)


def test_motion_distance_counts_translation_and_rotation_in_keyframe_spacings():
    assert motion_distance(pose(), pose(0.16), 0.08, 0.15) == pytest.approx(2.0)
    assert motion_distance(pose(), pose(0.0, 0.3), 0.08, 0.15) == pytest.approx(2.0)
    assert motion_distance(pose(0.08, 0.15), pose(0.08, 0.15), 0.08, 0.15) == pytest.approx(0.0, abs=1e-9)


@pytest.mark.parametrize("capacity", [4, 7])
def test_a_full_buffer_keeps_the_whole_path_evenly_instead_of_its_newest_stretch(capacity):
    buf = DeferredKeyframes(capacity, 0.08, 0.15)
    for i in range(40):  # a camera walking along x at a steady pace
        buf.add(keyframe(i, pose(0.1 * i)))
    kept = [k.index for k in buf.items]
    assert len(kept) == capacity and buf.dropped == 40 - capacity
    assert kept[0] == 0 and kept[-1] == 39  # both ends of the path
    gaps = np.diff(kept)
    assert gaps.max() <= 2 * 39 / (capacity - 1)  # no stretch left without a keyframe


def test_a_turn_in_place_is_motion_too():
    buf = DeferredKeyframes(3, 0.08, 0.15)
    for i in range(10):  # standing still for ten keyframes' time, then turning
        buf.add(keyframe(i, pose()))
    for i in range(10, 20):
        buf.add(keyframe(i, pose(0.0, 0.2 * (i - 9))))
    kept = [k.index for k in buf.items]
    assert kept[0] == 0 and kept[-1] == 19 and 10 <= kept[1] < 19  # the middle one is in the turn


def test_capacity_one_keeps_the_newest_and_take_all_empties():
    buf = DeferredKeyframes(1, 0.08, 0.15)
    for i in range(3):
        buf.add(keyframe(i, pose(0.1 * i)))
    assert [k.index for k in buf.items] == [2] and buf.dropped == 2
    assert [k.index for k in buf.take_all()] == [2] and not buf
    with pytest.raises(ValueError):
        DeferredKeyframes(0, 0.08, 0.15)


def test_pop_oldest_hands_them_out_in_the_order_they_were_wanted():
    buf = DeferredKeyframes(5, 0.08, 0.15)
    for i in range(3):
        buf.add(keyframe(i, pose(0.1 * i)))
    assert [buf.pop_oldest().index for _ in range(3)] == [0, 1, 2] and len(buf) == 0
    with pytest.raises(IndexError):
        buf.pop_oldest()
