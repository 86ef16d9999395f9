import numpy as np
import pytest

from nis_slam_core.frame_odometry import FrameOdometry, smooth_depth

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


def test_smoothing_keeps_planes_and_edges_and_removes_noise():
    depth = render(look(0.0, 0.0, 0.0, 0.05, 0.03))[1]
    depth[20:30, 30:40] = 1.0  # a box in front of the walls: a step of about a metre
    depth[0, 0] = 0.0  # an invalid pixel
    smooth = smooth_depth(depth, 0.005)
    assert smooth[0, 0] == 0.0 and np.all(smooth[depth > 0] > 0)
    diff = np.abs(smooth - depth)[2:-2, 2:-2]
    assert np.percentile(diff, 95) < 5e-4  # planes (affine in 1/depth) stay; the creases round
    assert np.abs(smooth[20:30, 30:40] - 1.0).max() < 1e-6  # the box's edges stay sharp
    noisy = depth + np.random.default_rng(0).normal(0.0, 0.004, depth.shape) * (depth > 0)
    err_raw = np.abs(noisy - depth)[2:-2, 2:-2].mean()
    err_smooth = np.abs(smooth_depth(noisy, 0.005) - depth)[2:-2, 2:-2].mean()
    assert err_smooth < 0.6 * err_raw


def test_smoothing_the_reference_drifts_less_on_noisy_depth():
    """24 frames chained frame to frame with Kinect-like noise (1 mm x depth^2): normals from
    the raw reference tilt by degrees and each step takes some of that along; over four
    seeded noise draws the smoothed reference ends closer to the camera."""
    poses = [look(0.004 * i, -0.002 * i, 0.003 * i, 0.05 + 0.002 * i, 0.03) for i in range(25)]
    clean = [render(p)[1] for p in poses]
    ends = {0.0: [], 0.005: []}
    for seed in range(4):
        rng = np.random.default_rng(seed)
        depths = [d + rng.normal(0.0, 0.001, d.shape) * d ** 2 for d in clean]
        for smoothing, errors in ends.items():
            odo = FrameOdometry(CAM, points=1500, iterations=10, seed=0, smoothing=smoothing)
            est = poses[0]
            odo.set_reference(depths[0], est)
            for d in depths[1:]:
                est = odo.align(d, est).pose
                odo.set_reference(d, est)
            errors.append(np.linalg.norm(est[:3, 3] - poses[-1][:3, 3]))
    assert np.mean(ends[0.005]) < 0.8 * np.mean(ends[0.0])
