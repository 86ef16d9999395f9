"""Tracking against a frozen map: recovers a displaced camera, sine delta schedule, lost frames."""

import math

import numpy as np
import pytest
import torch

from nis_slam_core.config import config_from_dict
from nis_slam_core.mapping import FrameError, Mapper
from nis_slam_core.tracking import Tracker, progressive_delta


def test_sine_schedule_goes_from_max_to_min():
    assert progressive_delta(0, 40, 0.02, 0.005) == 0.02
    assert math.isclose(progressive_delta(40, 40, 0.02, 0.005), 0.005)
    vals = [progressive_delta(i, 40, 0.02, 0.005) for i in range(41)]
    assert all(a > b for a, b in zip(vals, vals[1:]))


@pytest.fixture(scope="module")
def wall_map(wall):
    """A map of the analytic wall built from three keyframes with known poses."""
    CAM, make_wall_frame = wall
    torch.manual_seed(0)
    cfg = config_from_dict({
        "encoding": {"log2_hashmap_size": 14},
        "mapping": {"rays": 512, "rays_per_keyframe": 1024, "first_frame_iterations": 200, "iterations": 40,
                    "optimize_poses": False, "map_half_extent": 3.0},
        "tracking": {"iterations": 40, "rays": 512, "lr": 3e-3},
        "render": {"far": 3.0},
    })
    mapper = Mapper(cfg, CAM, n_classes=2)
    for i, tx in enumerate([0.0, 0.15, -0.15]):
        mapper.add_keyframe(make_wall_frame(i, tx))
        mapper.optimize()
    return cfg, CAM, make_wall_frame, mapper


def test_tracks_a_displaced_frame(wall_map):
    cfg, cam, make, mapper = wall_map
    tracker = Tracker(cfg, cam, n_classes=2)
    assert tracker.update_map(mapper.snapshot())
    assert not tracker.update_map(mapper.snapshot())  # same version: nothing to load
    first = make(0, 0.0)
    assert np.allclose(tracker.track(first.color, first.depth).pose, np.eye(4))
    target = make(1, 0.04)  # the camera really moved 4 cm along x
    res = tracker.track(target.color, target.depth, confidence=np.ones((12, 16)))
    assert res.ok and res.residual < 0.01
    err = np.linalg.norm(res.pose[:3, 3] - target.pose[:3, 3])
    assert err < 0.015, err


def test_bad_frames_are_reported(wall_map):
    cfg, cam, make, mapper = wall_map
    tracker = Tracker(cfg, cam, n_classes=2)
    tracker.update_map(mapper.snapshot())
    f = make(0, 0.0)
    tracker.track(f.color, f.depth)
    empty = np.zeros_like(f.depth)
    res = tracker.track(f.color, empty)
    assert not res.ok and res.valid_pixels == 0
    with pytest.raises(FrameError, match="does not match"):
        tracker.track(f.color[:10], f.depth[:10])
