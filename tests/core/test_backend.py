"""The mapping back end's schedules without any middleware: exact keyframes mapped at once,
live keyframes waiting for their semantics, chunks of bundle adjustment, resting, finishing."""

import numpy as np
import pytest

from nis_slam_core.backend import Keyframe, MappingBackEnd, MappingDrop, View
from nis_slam_core.config import config_from_dict
from nis_slam_core.semantics2d import Semantics2D, semantic_size

from .corner_scene import CAM, look, render

TINY = {"encoding": {"log2_hashmap_size": 10, "n_levels": 4}, "mapping": {"rays": 64, "first_frame_iterations": 3,
                                                                           "iterations": 2}}


def cfg(schedule="exact", **live):
    return config_from_dict({**TINY, "schedule": schedule, "live": live})


def keyframe(index: int, tx: float = 0.0, arrived: float = 0.0, semantics: bool = False) -> Keyframe:
    pose = look(tx, 0.0, 0.0, 0.05, 0.03)
    color, depth = render(pose)
    return Keyframe(index, 1000 + index, color, depth, pose, labels(depth) if semantics else None, arrived)


def labels(depth: np.ndarray) -> Semantics2D:
    w, h = semantic_size(CAM, 4)
    return Semantics2D.from_labels(np.zeros((h, w), np.int64), 2)


def test_exact_maps_each_keyframe_at_once_and_refuses_stale_or_foreign_ones():
    back = MappingBackEnd(cfg(), version_floor=5)
    report = back.add_keyframe(keyframe(0), CAM, 2)
    assert [m.index for m in report.mapped] == [0] and back.has_map and back.mapper.version == 6
    report = back.add_keyframe(keyframe(3, 0.02, semantics=True), CAM, 2)
    assert report.mapped[0].semantics and report.mapped[0].loss is not None and back.mapper.version == 7
    with pytest.raises(MappingDrop) as drop:
        back.add_keyframe(keyframe(3), CAM, 2)
    assert drop.value.reason == "stale_keyframe"
    with pytest.raises(MappingDrop) as drop:
        back.add_keyframe(keyframe(4), CAM.resized(40, 30), 2)
    assert drop.value.reason == "camera_changed"
    assert set(back.keyframe_poses()) == {0, 3} and back.stamps == {0: 1000, 3: 1003}


def test_exact_views_are_fused_into_the_next_keyframe():
    back = MappingBackEnd(cfg())
    back.add_keyframe(keyframe(0, semantics=True), CAM, 2)
    kf = keyframe(2, 0.01, semantics=True)
    back.add_view(View(1, 1001, kf.depth, kf.pose, labels(kf.depth)))
    with pytest.raises(MappingDrop):
        back.add_view(View(2, 1002, kf.depth, kf.pose, None))  # exact views carry their semantics
    assert back.add_keyframe(kf, CAM, 2).mapped[0].fused


def test_live_keyframes_wait_for_their_semantics_then_map_in_chunks_and_rest():
    back = MappingBackEnd(cfg("live", semantic_wait=1.0, first_map_iterations=2, iterations_per_version=3,
                              idle_iterations=7, finish_iterations=4))
    assert not back.add_keyframe(keyframe(0, arrived=10.0), CAM, 2).changed  # queued, not mapped
    assert not back.step(10.5).changed and not back.has_map  # waiting for its segmentation
    assert back.add_semantics(1000, labels(None))
    report = back.step(10.6)
    assert [m.index for m in report.mapped] == [0] and report.mapped[0].semantics and report.iterations == 3
    assert back.step(10.7).iterations == 3 and back.step(10.8).iterations == 1  # 7 after the keyframe
    assert not back.busy and not back.step(10.9).changed  # resting
    back.add_keyframe(keyframe(5, 0.02, arrived=11.0), CAM, 2)
    assert not back.step(11.5).mapped  # no segmentation yet
    report = back.step(12.1)  # semantic_wait passed: mapped without
    assert report.mapped[0].index == 5 and not report.mapped[0].semantics
    assert not back.add_semantics(1005, labels(None))  # too late: counted by the caller
    back.add_keyframe(keyframe(9, 0.03, arrived=13.0), CAM, 2)
    version = back.mapper.version
    report = back.finish()  # input ended: the waiting keyframe is mapped, then finish_iterations
    assert [m.index for m in report.mapped] == [9] and report.iterations == 4 and back.mapper.version == version + 1


def test_live_views_join_their_semantics_by_stamp():
    back = MappingBackEnd(cfg("live"))
    kf = keyframe(0, arrived=0.0)
    with pytest.raises(MappingDrop):
        back.add_view(View(1, 1001, kf.depth, kf.pose, None, 0.0))  # before any map
    back.add_keyframe(kf, CAM, 2)
    back.step(5.0)
    back.add_view(View(1, 1001, kf.depth, kf.pose, None, 5.0))
    assert len(back.views) == 1
    assert back.add_semantics(1001, labels(None)) and not back.views and len(back.fusion.recent) == 1


def test_live_a_deferred_keyframe_leaves_the_buffered_views_to_the_newest_one():
    """A keyframe older than one mapped (deferred while mapping was busy) is mapped without the
    views buffered since the newest keyframe: they belong to the next keyframe at the frontier."""
    back = MappingBackEnd(cfg("live"))
    back.expect_semantics = False
    back.add_keyframe(keyframe(0), CAM, 2)
    back.add_keyframe(keyframe(8, 0.02), CAM, 2)
    back.step(0.0)
    view = keyframe(9, 0.02)
    back.add_view(View(9, 1009, view.depth, view.pose, labels(None), 0.0))
    back.add_keyframe(keyframe(4, 0.01, semantics=True), CAM, 2)  # deferred: older than 8
    report = back.step(0.1)
    assert [m.index for m in report.mapped] == [4] and not report.mapped[0].fused
    assert len(back.fusion.recent) == 1  # still waiting for the next keyframe
    back.add_keyframe(keyframe(12, 0.03, semantics=True), CAM, 2)
    assert back.step(0.2).mapped[0].fused and not back.fusion.recent


def test_live_a_burst_of_keyframes_waits_for_semantics_one_turn_at_a_time():
    """Keyframes that arrive together (deferred ones sent when the input ends) are segmented
    one after another: each waits ``semantic_wait`` from its turn, not from the burst."""
    back = MappingBackEnd(cfg("live", semantic_wait=1.0))
    back.add_keyframe(keyframe(0, arrived=0.0, semantics=True), CAM, 2)
    back.step(0.0)
    for index in (1, 2, 3):
        back.add_keyframe(keyframe(index, 0.01 * index, arrived=10.0), CAM, 2)
    assert not back.step(10.5).mapped
    report = back.step(11.0)  # the first of the burst waited its second: mapped without
    assert [m.index for m in report.mapped] == [1] and not report.mapped[0].semantics
    assert back.add_semantics(1002, labels(None))  # the next one's came in its turn
    report = back.step(11.5)
    assert [m.index for m in report.mapped] == [2] and report.mapped[0].semantics
    assert not back.step(12.0).mapped and [m.index for m in back.step(12.5).mapped] == [3]
