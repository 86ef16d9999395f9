"""Tracking against a frozen map: every mode recovers a displaced camera; the sine delta
schedule; lost frames (no depth, nothing of the map in view) are reported without NaNs."""

import math

import numpy as np
import pytest
import torch

from nis_slam_core.config import ConfigError, config_from_dict
from nis_slam_core.geometry import Intrinsics
from nis_slam_core.frames import FrameError
from nis_slam_core.mapping import KeyframeInput, Mapper
from nis_slam_core.tracking import Tracker, progressive_delta

CAM = Intrinsics(fx=50.0, fy=50.0, cx=31.5, cy=23.5, width=64, height=48)
ROOM = (np.array([-1.2, -1.0, -0.4]), np.array([1.2, 1.0, 2.4]))  # box corners, metres
BOXES = [(np.array([0.15, 0.3, 1.3]), np.array([0.65, 1.0, 1.8])),
         (np.array([-0.8, -0.4, 1.6]), np.array([-0.35, 0.1, 2.0]))]


def camera_pose(t, rot_deg) -> np.ndarray:
    """Camera-to-world [4,4] at position t (metres) with rotation exp(rot_deg in degrees)."""
    w = np.radians(np.asarray(rot_deg, dtype=np.float64))
    theta = np.linalg.norm(w)
    k = np.array([[0, -w[2], w[1]], [w[2], 0, -w[0]], [-w[1], w[0], 0]])
    rot = np.eye(3) if theta == 0 else np.eye(3) + np.sin(theta) / theta * k + (1 - np.cos(theta)) / theta**2 * k @ k
    pose = np.eye(4)
    pose[:3, :3], pose[:3, 3] = rot, t
    return pose


def room_frame(index: int, pose: np.ndarray) -> KeyframeInput:
    """Exact RGB-D view from ``pose`` inside a box room with two boxes on the floor (y down)."""
    v, u = np.mgrid[0:CAM.height, 0:CAM.width].astype(np.float64)
    dirs = np.stack([(u - CAM.cx) / CAM.fx, (v - CAM.cy) / CAM.fy, np.ones_like(u)], -1) @ pose[:3, :3].T
    o = pose[:3, 3]
    with np.errstate(divide="ignore", invalid="ignore"):
        depth = np.where(dirs > 0, (ROOM[1] - o) / dirs, (ROOM[0] - o) / dirs).min(-1)  # room walls
        for lo, hi in BOXES:
            t1, t2 = (lo - o) / dirs, (hi - o) / dirs
            near, far = np.minimum(t1, t2).max(-1), np.maximum(t1, t2).min(-1)
            depth = np.where((near <= far) & (near > 0), np.minimum(depth, near), depth)
    p = o + depth[..., None] * dirs
    color = np.stack([0.5 + 0.4 * np.sin(7 * p[..., 0] + 3 * p[..., 2]), 0.5 + 0.4 * np.cos(5 * p[..., 1] - 4 * p[..., 2]),
                      0.5 + 0.3 * np.sin(6 * p[..., 0] * p[..., 1])], -1)
    return KeyframeInput(index, (color * 255).astype(np.uint8), depth.astype(np.float32), pose)


def pose_error(a: np.ndarray, b: np.ndarray) -> tuple[float, float]:
    """(translation metres, rotation degrees) between two camera-to-world poses."""
    d = np.linalg.inv(a) @ b
    return float(np.linalg.norm(a[:3, 3] - b[:3, 3])), math.degrees(math.acos(np.clip((np.trace(d[:3, :3]) - 1) / 2, -1, 1)))


@pytest.fixture(scope="module")
def room_map():
    """(config, mapper) of the room mapped from three keyframes with known poses."""
    torch.manual_seed(0)
    cfg = config_from_dict({
        "encoding": {"log2_hashmap_size": 14},
        "mapping": {"rays": 512, "rays_per_keyframe": 1024, "first_frame_iterations": 150, "iterations": 30,
                    "optimize_poses": False},
        "tracking": {"rays": 512, "lr": 3e-3},
        "render": {"far": 4.0, "n_uniform": 16},
    })
    mapper = Mapper(cfg, CAM, n_classes=2, bounds=np.stack([ROOM[0] - 0.3, ROOM[1] + 0.3]))
    for i, pose in enumerate([camera_pose([0, 0, 0], [0, 0, 0]), camera_pose([0.1, 0.05, 0], [0, 8, 0]),
                              camera_pose([-0.1, -0.05, 0.1], [5, -8, 0])]):
        mapper.add_keyframe(room_frame(i, pose))
        mapper.optimize()
    return cfg, mapper


def tracker_for(room_map, method: str) -> Tracker:
    cfg, mapper = room_map
    cfg = config_from_dict({"tracking": {"method": method}}, cfg)
    tracker = Tracker(cfg, CAM, n_classes=2)
    assert tracker.update_map(mapper.snapshot())
    return tracker


START = camera_pose([0.0, 0.0, 0.2], [0, 0, 0])
# 3 cm and 2.1 degrees away from START (mostly about the optical axis)
TARGET = START @ camera_pose([0.02, -0.02, 0.01], [0.5, -0.5, 2.0])


def test_sine_schedule_goes_from_max_to_min():
    assert progressive_delta(0, 40, 0.02, 0.005) == 0.02
    assert math.isclose(progressive_delta(40, 40, 0.02, 0.005), 0.005)
    vals = [progressive_delta(i, 40, 0.02, 0.005) for i in range(41)]
    assert all(a > b for a, b in zip(vals, vals[1:]))


@pytest.mark.parametrize("method", ["sdf", "sdf+render", "render"])
def test_recovers_a_known_perturbation(room_map, method):
    tracker = tracker_for(room_map, method)
    tracker.set_pose(START)  # no velocity prior: the search starts at START
    before = pose_error(START, TARGET)
    assert before[0] > 0.029 and before[1] > 2.0
    target = room_frame(1, TARGET)
    res = tracker.track(target.color, target.depth, confidence=np.ones((12, 16)))
    t_err, r_err = pose_error(res.pose, TARGET)
    assert res.ok and res.residual < 0.01
    # the paper's Adam-on-rendering mode ends within about half a degree on this 64x48 map, and
    # where exactly moves with float summation order (0.13 deg at 1 thread, 0.50 at 2)
    assert t_err < 0.01 and r_err < (0.7 if method == "render" else 0.3), (t_err, r_err)


@pytest.mark.parametrize("method", ["sdf", "sdf+render"])
def test_relocalises_after_a_20cm_jump(room_map, method):
    """A sudden 20 cm jump is far outside the local fits' reach (about one truncation, 5 cm):
    the search around the last good pose finds the camera; without it the frame is lost."""
    jumped = START @ camera_pose([0.12, -0.06, 0.15], [1.0, 2.0, -1.0])
    assert pose_error(START, jumped)[0] > 0.19
    f = room_frame(1, jumped)
    tracker = tracker_for(room_map, method)
    tracker.set_pose(START)
    tracker.set_pose(START)  # a (zero) velocity prior: the recovery from the last pose runs first
    res = tracker.track(f.color, f.depth)
    assert res.ok and res.relocalised
    t_err, r_err = pose_error(res.pose, jumped)
    assert t_err < 0.01 and r_err < 0.5, (t_err, r_err)
    assert tracker.prev2 is None  # no velocity across the jump
    cfg, _ = room_map
    off = Tracker(config_from_dict({"tracking": {"method": method, "relocalise_radius": 0.0,
                                                 "relocalise_features": False}}, cfg), CAM, 2)
    off.update_map(room_map[1].snapshot())
    off.set_pose(START)
    lost = off.track(f.color, f.depth)
    assert not lost.ok and not lost.relocalised



def test_point_to_plane_term_tracks_consecutive_frames(room_map):
    """With icp_weight the SDF fit also aligns to the last tracked frame's planes: the frame
    after START is found as exactly as with the map alone, and the reference is kept."""
    cfg, mapper = room_map
    errors = {}
    for weight in (0.0, 1.0):
        tracker = Tracker(config_from_dict({"tracking": {"method": "sdf", "icp_weight": weight}}, cfg), CAM, 2)
        tracker.update_map(mapper.snapshot())
        tracker.set_pose(START)
        first = room_frame(0, START)
        assert tracker.track(first.color, first.depth).ok  # tracked from START itself
        nxt = room_frame(1, TARGET)
        res = tracker.track(nxt.color, nxt.depth)
        assert res.ok
        errors[weight] = pose_error(res.pose, TARGET)
        assert (tracker.plane is not None) == (weight > 0)
    assert errors[1.0][0] < 0.01 and errors[1.0][1] < 0.3, errors

def test_sdf_tracking_is_deterministic(room_map):
    poses = []
    for _ in range(2):
        tracker = tracker_for(room_map, "sdf")
        tracker.set_pose(START)
        target = room_frame(1, TARGET)
        poses.append(tracker.track(target.color, target.depth).pose)
    assert np.array_equal(poses[0], poses[1])


@pytest.mark.parametrize("threads", [1, 0])
def test_tracks_on_its_own_torch_threads_and_restores_the_process_ones(room_map, threads):
    cfg, mapper = room_map
    tracker = Tracker(config_from_dict({"tracking": {"threads": threads}}, cfg), CAM, n_classes=2)
    tracker.update_map(mapper.snapshot())
    seen = []
    fit = tracker.model.sdf_and_gradient
    tracker.model.sdf_and_gradient = lambda *a: seen.append(torch.get_num_threads()) or fit(*a)
    tracker.set_pose(START)
    before = torch.get_num_threads()
    torch.set_num_threads(2)
    try:
        target = room_frame(1, TARGET)
        assert tracker.track(target.color, target.depth).ok
        assert seen and set(seen) == {threads or 2}
        assert torch.get_num_threads() == 2
    finally:
        torch.set_num_threads(before)


@pytest.mark.parametrize("method", ["sdf", "sdf+render", "render"])
def test_bad_frames_are_reported(room_map, method):
    tracker = tracker_for(room_map, method)
    f = room_frame(0, START)
    assert np.allclose(tracker.track(f.color, f.depth).pose, np.eye(4))  # the first frame is fixed
    res = tracker.track(f.color, np.zeros_like(f.depth))  # no valid depth
    assert not res.ok and res.valid_pixels == 0
    with pytest.raises(FrameError, match="does not match"):
        tracker.track(f.color[:10], f.depth[:10])


@pytest.mark.parametrize("method", ["sdf", "sdf+render"])
def test_frame_outside_the_map_is_lost_without_nans(room_map, method):
    tracker = tracker_for(room_map, method)
    far = camera_pose([20.0, 0.0, 0.0], [0, 0, 0])  # every back-projected point is outside the map box
    tracker.set_pose(far)
    tracker.set_pose(far)  # a velocity prior exists, so the recovery path runs too
    f = room_frame(1, START)
    res = tracker.track(f.color, f.depth)
    assert not res.ok and not res.recovered
    assert np.all(np.isfinite(res.pose)) and math.isfinite(res.residual)
    assert res.residual == pytest.approx(room_map[0].model.truncation)  # no point on the surface
    assert tracker.prev2 is None  # the motion model was reset


def test_final_dense_step_averages_depth_noise(room_map):
    """One Gauss-Newton step on a denser point draw after the sparse Levenberg-Marquardt
    (tracking.final_points / final_iterations) averages noisy depth: smaller pose errors."""
    cfg, mapper = room_map
    rng = np.random.default_rng(0)
    target = room_frame(1, TARGET)
    errors = {0: [], 1: []}
    for trial in range(6):
        depth = target.depth + rng.normal(0.0, 0.005, target.depth.shape).astype(np.float32)
        for final in errors:
            c = config_from_dict({"seed": trial, "tracking": {"sdf_points": 256, "final_points": 2048,
                                                              "final_iterations": final}}, cfg)
            tracker = Tracker(c, CAM, n_classes=2)
            tracker.update_map(mapper.snapshot())
            tracker.set_pose(START)
            errors[final].append(pose_error(tracker.track(target.color, depth).pose, TARGET)[0])
    without, with_final = float(np.mean(errors[0])), float(np.mean(errors[1]))
    assert with_final < 0.8 * without, (without, with_final)  # measured 2.9 vs 4.2 mm


def test_tracking_config_is_checked(room_map):
    cfg, _ = room_map
    with pytest.raises(ConfigError, match="method"):
        config_from_dict({"tracking": {"method": "icp"}}, cfg)
    with pytest.raises(ValueError, match="sdf_points"):
        Tracker(config_from_dict({"tracking": {"sdf_points": 4}}, cfg), CAM, n_classes=2)
    with pytest.raises(ValueError, match="final_points"):
        Tracker(config_from_dict({"tracking": {"final_points": 8, "final_iterations": 1}}, cfg), CAM, n_classes=2)
    with pytest.raises(ValueError, match="threads"):
        Tracker(config_from_dict({"tracking": {"threads": -1}}, cfg), CAM, n_classes=2)
    with pytest.raises(ValueError, match="relocalise_step"):
        Tracker(config_from_dict({"tracking": {"relocalise_step": 0.0}}, cfg), CAM, n_classes=2)


def test_a_map_with_another_box_replaces_the_trackers_model(room_map):
    """After a mapping reset the map box (and so the level tables) may change: the tracker
    builds a new model for it instead of failing on the layout."""
    cfg, mapper = room_map
    tracker = tracker_for(room_map, "render")
    other = Mapper(cfg, CAM, n_classes=2, bounds=np.stack([ROOM[0] - 1.0, ROOM[1] + 1.0]))
    other.add_keyframe(room_frame(0, camera_pose([0, 0, 0], [0, 0, 0])))
    snap = other.snapshot()
    snap.version = mapper.version + 10
    assert tracker.update_map(snap)
    np.testing.assert_array_equal(tracker.model.bounds.numpy(), snap.bounds.astype(np.float32))


def test_reports_the_information_of_a_well_constrained_view(room_map):
    tracker = tracker_for(room_map, "sdf")
    tracker.set_pose(START)
    target = room_frame(1, TARGET)
    res = tracker.track(target.color, target.depth)
    info = res.information
    assert res.ok and info.shape == (6, 6) and np.allclose(info, info.T)
    assert np.linalg.eigvalsh(info).min() > 0  # units 1/m^2 (translation), 1/rad^2 (rotation): large
    assert not res.degenerate and not res.geometry_degenerate and res.weak_directions.shape == (0, 6)


# facing the far wall (z = 2.4) from 0.4 m, with neither box in view: one plane
WALL = camera_pose([0.0, -0.6, 2.0], [0, 0, 0])


def wall_tracker(room_map, **tracking) -> Tracker:
    """An "sdf" tracker of the room map, a direction weak below 0.015 per depth point. This
    small map's wall, seen from 0.4 m, is less flat than a well-mapped one: its slides keep
    0.15 (the room's weakest direction, from 1-2.4 m: 0.023); the turn about its normal,
    0.008, is what it leaves weak."""
    cfg, mapper = room_map
    cfg = config_from_dict({"tracking": {"method": "sdf", "degenerate_information": 0.015, **tracking}}, cfg)
    tracker = Tracker(cfg, CAM, n_classes=2)
    assert tracker.update_map(mapper.snapshot())
    return tracker


def textured_frame(index: int, pose: np.ndarray) -> KeyframeInput:
    """:func:`room_frame` with a finer world-fixed texture (a few pixels per period at 0.4 m)."""
    f = room_frame(index, pose)
    v, u = np.mgrid[0:CAM.height, 0:CAM.width].astype(np.float64)
    cam = np.stack([(u - CAM.cx) / CAM.fx, (v - CAM.cy) / CAM.fy, np.ones_like(u)], -1) * f.depth[..., None]
    p = cam @ pose[:3, :3].T + pose[:3, 3]
    grey = 0.5 + 0.3 * np.sin(40 * p[..., 0]) * np.cos(33 * p[..., 1]) + 0.15 * np.sin(29 * p[..., 0] - 21 * p[..., 1])
    return KeyframeInput(index, np.repeat((grey * 255)[..., None], 3, -1).astype(np.uint8), f.depth, pose)


def test_a_view_of_one_wall_is_reported_degenerate(room_map):
    tracker = wall_tracker(room_map)
    tracker.set_pose(START)
    frame = room_frame(1, TARGET)
    res = tracker.track(frame.color, frame.depth)
    assert res.ok and not res.degenerate and not res.geometry_degenerate  # the room with its boxes
    tracker = wall_tracker(room_map)
    tracker.set_pose(WALL)
    frame = room_frame(1, WALL)
    res = tracker.track(frame.color, frame.depth)
    assert res.ok and res.degenerate and res.geometry_degenerate
    assert res.weak_directions.shape == (1, 6)  # the turn about the wall's normal (world z)
    assert np.linalg.norm(res.weak_directions[0, :3]) < 0.1 and abs(res.weak_directions[0, 5]) > 0.95


@pytest.mark.parametrize("weight", [0.0, 0.05])
def test_texture_pins_a_slide_along_a_wall(room_map, weight):
    """Two views of one wall 2 cm apart along it: depth alone cannot tell them apart, the
    photometric term against the first view can (and the pose leans on texture: the depth
    terms alone are degenerate, the whole system is not)."""
    tracker = wall_tracker(room_map, photometric_weight=weight)
    tracker.set_pose(WALL)
    first = textured_frame(1, WALL)
    assert tracker.track(first.color, first.depth).ok
    slid = WALL @ camera_pose([0.02, 0.0, 0.0], [0, 0, 0])
    frame = textured_frame(2, slid)
    res = tracker.track(frame.color, frame.depth)
    err = pose_error(res.pose, slid)[0]
    assert res.ok and res.geometry_degenerate
    if weight == 0:
        assert err > 0.01 and res.degenerate
    else:
        assert err < 0.006 and not res.degenerate, (err, res.weak_directions)


def test_a_remembered_first_frame_is_the_photometric_reference(room_map):
    """The first frame's pose is fixed, not tracked: remember_reference makes it the reference
    of the terms against the last well-tracked frame, so texture pins the very next frame."""
    slid = WALL @ camera_pose([0.02, 0.0, 0.0], [0, 0, 0])
    frame = textured_frame(2, slid)
    errors = {}
    for remember in (False, True):
        tracker = wall_tracker(room_map, photometric_weight=0.05)
        first = textured_frame(1, WALL)
        if remember:
            tracker.remember_reference(first.color, first.depth, WALL)
        tracker.set_pose(WALL)
        res = tracker.track(frame.color, frame.depth)
        assert res.ok and res.geometry_degenerate
        errors[remember] = pose_error(res.pose, slid)[0]
    assert errors[False] > 0.01 and errors[True] < 0.006, errors
    with pytest.raises(FrameError):
        tracker.remember_reference(first.color[:-1], first.depth[:-1], WALL)


def track_from(room_map, first, start: np.ndarray, frame, **tracking):
    """The result of tracking ``frame`` with ``wall_tracker``'s settings plus ``tracking``,
    from ``first`` remembered as the reference frame at ``start`` [4,4]."""
    tracker = wall_tracker(room_map, **tracking)
    tracker.remember_reference(first.color, first.depth, start)
    tracker.set_pose(start)
    return tracker.track(frame.color, frame.depth)


def test_the_photometric_term_is_used_only_where_the_depth_is_anisotropic(room_map):
    """In the room with its boxes the depth pins every direction (this small map's spread at
    START: 0.10): the photometric term stays out (the pose is the depth-only one, bit for bit)
    unless degenerate_spread admits every frame."""
    first, frame = textured_frame(1, START), textured_frame(2, TARGET)
    poses = {}
    for weight, spread in ((0.0, 0.05), (0.05, 0.05), (0.05, 1.0)):
        res = track_from(room_map, first, START, frame, photometric_weight=weight, degenerate_spread=spread)
        assert res.ok and not res.degenerate
        poses[weight, spread] = res.pose
    assert np.array_equal(poses[0.0, 0.05], poses[0.05, 0.05])
    assert not np.array_equal(poses[0.0, 0.05], poses[0.05, 1.0])


def test_the_photometric_term_stays_out_where_the_depth_leaves_nothing_weak(room_map):
    """The wall view is anisotropic, but with degenerate_information 0 the depth terms leave
    no direction weak: the photometric term stays out (the pose is the depth-only one, bit
    for bit), as it does on real views whose colour is not registered to the depth."""
    slid = WALL @ camera_pose([0.02, 0.0, 0.0], [0, 0, 0])
    first, frame = textured_frame(1, WALL), textured_frame(2, slid)
    poses = {}
    for weight, information in ((0.0, 0.0), (0.05, 0.0), (0.05, 0.015)):
        res = track_from(room_map, first, WALL, frame, photometric_weight=weight, degenerate_information=information)
        assert res.ok and res.geometry_degenerate == (information > 0)
        poses[weight, information] = res.pose
    assert np.array_equal(poses[0.0, 0.0], poses[0.05, 0.0])
    assert pose_error(poses[0.05, 0.015], slid)[0] < pose_error(poses[0.0, 0.0], slid)[0]
