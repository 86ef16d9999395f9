import numpy as np
import pytest

from nis_slam_core.frame_odometry import FrameOdometry

from .corner_scene import CAM, look, render


def _error(a: np.ndarray, b: np.ndarray) -> tuple[float, float]:
    """(translation metres, rotation radians) between two poses."""
    d = np.linalg.inv(a) @ b
    return float(np.linalg.norm(d[:3, 3])), float(np.arccos(np.clip((np.trace(d[:3, :3]) - 1) / 2, -1, 1)))


BOTH = pytest.mark.parametrize("compiled", [False, True], ids=["reference", "compiled"])


@BOTH
def test_recovers_a_small_motion_in_a_corner(compiled):
    odo = FrameOdometry(CAM, points=800, iterations=10, seed=0, compiled=compiled)
    p0, p1 = look(0.0, 0.0, 0.0, 0.05, 0.03), look(0.02, -0.01, 0.015, 0.065, 0.035)
    odo.set_reference(render(p0)[1], p0)
    res = odo.align(render(p1)[1], p0)  # from the old pose: 2.7 cm, 0.9 deg away
    t, r = _error(res.pose, p1)
    assert res.ok and res.matched > 0.9
    assert t < 2e-3 and r < np.radians(0.1)
    assert _error(p0, p1)[0] > 10 * t  # it moved: the estimate is not the start


def test_no_reference_or_no_depth_is_not_ok():
    odo = FrameOdometry(CAM)
    depth = render(look())[1]
    assert not odo.align(depth, np.eye(4)).ok  # nothing to align to yet
    odo.set_reference(depth, np.eye(4))
    res = odo.align(np.zeros_like(depth), np.eye(4))
    assert not res.ok and np.allclose(res.pose, np.eye(4))


def test_bad_settings_are_refused():
    with pytest.raises(ValueError, match="points"):
        FrameOdometry(CAM, points=4)


def test_the_compiled_alignment_is_the_reference():
    """Same points, same start: the C++ loop and the numpy one end at the same pose (to
    rounding: the 6x6 solve differs), over a motion that takes every iteration."""
    p0, p1 = look(0.0, 0.0, 0.0, 0.05, 0.03), look(0.03, -0.02, 0.02, 0.08, 0.01)
    depth0, depth1 = render(p0)[1], render(p1)[1]
    poses = []
    for compiled in (False, True):
        odo = FrameOdometry(CAM, points=600, iterations=6, seed=3, compiled=compiled)
        odo.set_reference(depth0, p0)
        res = odo.align(depth1, p0)
        poses.append(res.pose)
        assert res.ok
    np.testing.assert_allclose(poses[1], poses[0], atol=1e-9)
    assert _error(poses[0], p0)[0] > 0.02  # it moved
