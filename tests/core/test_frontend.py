"""The tracking front end's policies without any middleware: keyframe schedules, waiting for
the map, map versions and resets, refined keyframe poses, retraction, live odometry."""

import numpy as np
import pytest

from nis_slam_core.config import config_from_dict
from nis_slam_core.frontend import FrameDrop, KeyframeDecision, KeyframePolicy, TrackingFrontEnd, TrackingState
from nis_slam_core.mapping import KeyframeInput, Mapper

from .corner_scene import CAM, look, render

TINY = {"encoding": {"log2_hashmap_size": 10, "n_levels": 4}, "mapping": {"rays": 64, "first_frame_iterations": 2,
                                                                           "iterations": 1, "keyframe_every": 3}}


def cfg(schedule: str = "exact", **live):
    return config_from_dict({**TINY, "schedule": schedule, "live": live})


def frame(tx: float = 0.0):
    pose = look(tx, 0.0, 0.0, 0.05, 0.03)
    color, depth = render(pose)
    return color, depth, pose


def snapshot_with(c, index: int, pose: np.ndarray):
    """A real map of one keyframe, as the mapping side would publish it (version 1)."""
    mapper = Mapper(c, CAM, 2)
    color, depth, _ = frame()
    mapper.add_keyframe(KeyframeInput(index, color, depth, pose))
    return mapper


def test_exact_keyframes_every_k_frames_and_frames_wait_for_their_map():
    c = cfg()
    front = TrackingFrontEnd(c, CAM, 2, start_pose=look())
    color, depth, pose = frame()
    first = front.process(color, depth, 10, 0.0)
    assert first.keyframe and first.state is TrackingState.TRACKING and np.allclose(first.pose, look())
    assert front.waits_for_map(0.0)  # nothing to track against before the first map
    mapper = snapshot_with(c, first.index, first.pose)
    assert front.apply_map(mapper.snapshot())
    assert front.waits_for_map(0.0)  # the map is there, the poses saying it holds keyframe 0 are not
    refined = first.pose.copy()
    refined[0, 3] += 0.01
    front.apply_keyframe_poses(mapper.version, {0: refined})
    assert not front.waits_for_map(0.0) and not front.behind
    flags = [front.process(color, depth, 10 + i, 0.0, gt_pose=pose).keyframe for i in range(1, 7)]
    assert flags == [False, False, True, False, False, True]
    _, stamps, poses = front.trajectory()
    assert list(stamps) == list(range(10, 17)) and np.allclose(poses[0], refined)  # re-anchored
    assert not front.apply_map(mapper.snapshot())  # not newer: ignored


def test_exact_wait_gives_up_after_the_timeout_and_resumes_when_the_map_catches_up():
    c = cfg()
    front = TrackingFrontEnd(c, CAM, 2, map_wait_timeout=5.0)
    color, depth, pose = frame()
    front.process(color, depth, 0, 0.0)
    mapper = snapshot_with(c, 0, pose)
    front.apply_map(mapper.snapshot())
    front.apply_keyframe_poses(mapper.version, {0: pose})
    for i in range(1, 4):
        front.process(color, depth, i, 0.0, gt_pose=pose)  # frame 3 is keyframe 3
    assert front.waits_for_map(100.0) and front.waits_for_map(104.0)
    assert not front.waits_for_map(105.5) and front.map_stalled  # the mapping side is down: go on
    mapper.optimize(1)
    front.apply_map(mapper.snapshot())
    front.apply_keyframe_poses(mapper.version, {0: pose, 3: pose})
    assert not front.map_stalled and not front.behind


def test_reset_starts_a_new_map_at_the_current_pose_and_ignores_old_versions():
    c = cfg()
    front = TrackingFrontEnd(c, CAM, 2)
    color, depth, pose = frame()
    front.process(color, depth, 0, 0.0)
    mapper = snapshot_with(c, 0, pose)
    old = mapper.snapshot()
    moved = look(0.3)
    front.process(color, depth, 1, 0.0, gt_pose=moved)
    assert front.reset(old.version)
    assert not front.reset(old.version)  # once
    assert not front.apply_map(old)  # a version of the dropped map
    again = front.process(color, depth, 2, 0.0)
    assert again.keyframe and np.allclose(again.pose, moved)


def test_retracted_keyframe_is_retried_on_the_next_frame():
    front = TrackingFrontEnd(cfg(), CAM, 2)
    color, depth, _ = frame()
    first = front.process(color, depth, 0, 0.0)
    front.retract_keyframe(first.index)
    assert not front.keyframe_sent and len(front.path) == 0
    assert front.process(color, depth, 1, 0.0).keyframe
    with pytest.raises(ValueError):
        front.retract_keyframe(0)


def test_a_first_frame_without_depth_is_a_drop():
    front = TrackingFrontEnd(cfg(), CAM, 2)
    color, depth, _ = frame()
    with pytest.raises(FrameDrop) as drop:
        front.process(color, np.zeros_like(depth), 0, 0.0)
    assert drop.value.reason == "no_valid_depth" and not front.keyframe_sent


def test_live_keyframes_by_need_at_the_rate_mapping_absorbs():
    c = cfg("live", keyframe_translation=0.1, keyframe_rotation=1.0, keyframe_interval=2.0,
            min_keyframe_interval=0.25, max_pending_keyframes=1)
    policy = KeyframePolicy(c)
    none, key, defer = KeyframeDecision.NONE, KeyframeDecision.KEYFRAME, KeyframeDecision.DEFER
    assert policy.decide(True, True, look(), 0.0, 0) is key
    policy.added(look(), 0.0)
    assert policy.decide(True, False, look(0.05), 0.5, 0) is none  # moved too little
    assert policy.decide(True, False, look(0.2), 0.1, 0) is none  # too soon
    assert policy.decide(False, False, look(0.2), 0.5, 0) is none  # not tracked
    assert policy.decide(True, False, look(0.2), 0.5, 0) is key  # moved enough
    assert policy.decide(True, False, look(0.01), 2.5, 0) is key  # and at least every keyframe_interval
    # mapping has not absorbed the last keyframe: wanted frames are deferred, spaced like keyframes
    assert policy.decide(True, False, look(0.2), 0.5, 1) is defer
    policy.added(look(0.2), 0.5, deferred=True)
    assert policy.decide(True, False, look(0.25), 0.8, 1) is none
    assert policy.decide(True, False, look(0.22), 0.6, 0) is key  # absorbs again: a keyframe where the camera is


def test_live_deferred_keyframes_are_kept_for_the_end():
    front = TrackingFrontEnd(cfg("live", keyframe_translation=0.005, min_keyframe_interval=0.0,
                                 max_deferred_keyframes=2), CAM, 2, start_pose=look(0.0, 0.0, 0.0, 0.05, 0.03))
    decisions = []
    for i, tx in enumerate((0.0, 0.01, 0.02, 0.03, 0.04)):
        color, depth, _ = frame(tx)
        f = front.process(color, depth, 100 + i, 0.1 * i)
        decisions.append(f.keyframe)
        assert f.backlog is None and not f.fusion_view  # no map yet: nothing to send, nothing to fuse into
    assert decisions == [True, False, False, False, False]  # no map yet: the first is unconfirmed
    deferred = front.flush_deferred()
    assert [d.index for d in deferred] == [1, 4] and front.deferred_dropped == 2  # the path's two ends
    assert [d.stamp_ns for d in deferred] == [101, 104] and not front.deferred


def test_live_deferred_keyframes_go_to_mapping_when_it_has_room_and_the_camera_needs_none():
    c = cfg("live", keyframe_translation=0.005, min_keyframe_interval=0.0, max_deferred_keyframes=4,
            fusion_stride=1)
    front = TrackingFrontEnd(c, CAM, 2, start_pose=look(0.0, 0.0, 0.0, 0.05, 0.03))
    step = iter(range(100))

    def process(tx: float):
        i = next(step)
        color, depth, pose = frame(tx)
        return front.process(color, depth, 100 + i, 0.01 * i, gt_pose=pose)  # the policies, not the tracker

    first = process(0.0)
    for tx in (0.01, 0.02, 0.03):
        assert process(tx).backlog is None  # deferred: the first map is not there
    assert len(front.deferred) == 3
    mapper = snapshot_with(c, 0, first.pose)
    front.apply_map(mapper.snapshot())
    front.apply_keyframe_poses(mapper.version, {0: first.pose})
    frontier = process(0.03)
    assert frontier.keyframe and frontier.backlog is None  # the map is wanted where the camera is first
    assert process(0.03).backlog is None  # mapping has not absorbed that one yet
    color, depth, _ = frame(0.03)
    mapper.add_keyframe(KeyframeInput(frontier.index, color, depth, frontier.pose))
    mapper.optimize(1, optimize_poses=False)  # a new map version
    front.apply_map(mapper.snapshot())
    front.apply_keyframe_poses(mapper.version, {0: first.pose, frontier.index: frontier.pose})
    assert not front.behind
    sent = process(0.03)
    assert sent.tracked and not sent.keyframe and sent.fusion_view
    assert sent.backlog is not None and (sent.backlog.index, sent.backlog.stamp_ns) == (1, 101)  # the oldest
    assert front.behind and process(0.03).backlog is None  # one at a time, like keyframes
    mapper.add_keyframe(KeyframeInput(1, color, depth, sent.backlog.pose))
    mapper.optimize(1, optimize_poses=False)
    front.apply_map(mapper.snapshot())  # the map that holds it
    front.apply_keyframe_poses(mapper.version, {0: first.pose, frontier.index: frontier.pose, 1: sent.backlog.pose})
    assert not front.behind and len(front.deferred) == 2


def test_live_tracks_frame_to_frame_before_the_first_map_and_never_waits():
    front = TrackingFrontEnd(cfg("live", keyframe_translation=0.5, keyframe_interval=100.0), CAM, 2,
                             start_pose=look(0.0, 0.0, 0.0, 0.05, 0.03))
    states = []
    for i, tx in enumerate((0.0, 0.01, 0.02, 0.03)):
        color, depth, _ = frame(tx)
        states.append(front.process(color, depth, i, 0.1 * i).state)
        assert not front.waits_for_map(0.1 * i)
    assert states[1:] == [TrackingState.ODOMETRY] * 3
    _, _, poses = front.trajectory()
    assert abs(poses[-1][0, 3] - 0.03) < 3e-3  # frame-to-frame odometry followed the camera


@pytest.mark.parametrize("coverage", [0.9, 1.0])
def test_live_tracks_against_the_map_only_where_its_keyframes_saw_the_view(coverage):
    """A camera moving sideways from the map's one keyframe: its view leaves the keyframe's
    at one side of the image. Needing 90 % of the view seen, the map tracks every frame;
    needing all of it, the frames after the first (predicted to stay where the keyframe was)
    go frame to frame, and still follow the camera."""
    # a map fine enough to track the first frame to about a millimetre: where the next frame
    # is predicted, and so which way the gate goes, follows from that pose
    c = config_from_dict({**TINY, "schedule": "live", "encoding": {"log2_hashmap_size": 12, "n_levels": 8},
                          "mapping": {**TINY["mapping"], "rays": 256, "first_frame_iterations": 60},
                          "live": {"map_coverage": coverage, "keyframe_translation": 1.0,
                                   "keyframe_interval": 100.0}})
    start = look(0.0, 0.0, 0.0, 0.05, 0.03)
    front = TrackingFrontEnd(c, CAM, 2, start_pose=start)
    assert front.process(*render(start), 0, 0.0).keyframe
    mapper = snapshot_with(c, 0, start)
    front.apply_map(mapper.snapshot())
    front.apply_keyframe_poses(mapper.version, {0: start})
    states, x = [], []
    for i in range(1, 5):
        out = front.process(*render(look(0.01 * i, 0.0, 0.0, 0.05, 0.03)), i, 0.1 * i)
        states.append(out.state)
        x.append(out.pose[0, 3])
    later = TrackingState.TRACKING if coverage < 1 else TrackingState.ODOMETRY
    assert states == [TrackingState.TRACKING] + [later] * 3
    assert abs(x[-1] - x[0] - 0.03) < 5e-3  # the 3 cm from the first of them to the last


@pytest.mark.parametrize("schedule", ["exact", "live"])
def test_a_front_end_started_mid_run_joins_the_running_map(schedule):
    """A restarted tracking node: its first frame is not a new map at start_pose but a frame
    of the running map, tracked from join_pose, its keyframes numbered after the newest mapped
    one (the mapper refuses older numbers)."""
    c = config_from_dict({**TINY, "schedule": schedule, "mapping": {**TINY["mapping"], "rays": 256,
                                                                     "first_frame_iterations": 40}})
    color, depth, kf_pose = frame()
    mapper = snapshot_with(c, 6, kf_pose)  # the running map's newest keyframe is frame 6
    here = look(0.004, 0.0, 0.0, 0.05, 0.03)
    front = TrackingFrontEnd(c, CAM, 2, start_pose=look(1.0), join_pose=here)
    front.apply_map(mapper.snapshot())
    front.apply_keyframe_poses(mapper.version, {6: kf_pose})
    out = front.process(*render(here), 100, 0.0)
    assert out.index == 8 and 6 in front.path.keyframes and front.last_kf == (8 if out.keyframe else 6)
    assert out.keyframe == (schedule == "live")  # live: by need (the first frame after the join); exact: every k
    assert out.state is not TrackingState.LOST and np.abs(out.pose[:3, 3] - here[:3, 3]).max() < 0.03  # start_pose: 1 m
    assert front.join_pose is None  # used once
    later = [front.process(*render(here), 100 + i, float(i)) for i in range(1, 5)]
    assert all(f.index > 6 for f in later)


def test_warm_up_runs_the_live_front_end_on_the_shipped_config():
    """The tracking node warms up before it subscribes; it must work for the shipped live
    config (odometry, keyframe policy, undistortion) and leave nothing behind."""
    from pathlib import Path

    import yaml

    from nis_slam_core.frontend import warm_up_tracking

    root = Path(__file__).resolve().parents[2]
    params = yaml.safe_load((root / "launch_scripts" / "params.yaml").read_text())
    c = config_from_dict(params["/**"]["ros__parameters"]["slam"])
    assert c.schedule == "live"
    warm_up_tracking(c)
    front = TrackingFrontEnd(c, CAM, 2, start_pose=look())
    color, depth, _ = frame()
    assert front.process(color, depth, 0, 0.0).keyframe  # a new front end starts its own map
