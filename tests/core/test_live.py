"""The live schedule in one process (LiveSlam + replay): every frame is accounted for, frames
tracking cannot keep up with are skipped, mapping runs beside tracking and finishes the map."""

import numpy as np

from nis_slam_core.config import config_from_dict
from nis_slam_core.live import LiveSlam, replay

from .corner_scene import CAM, look, render

CFG = {"schedule": "live", "tracking": {"relocalise_radius": 0.0}, "encoding": {"log2_hashmap_size": 12, "n_levels": 8},
       "mapping": {"rays": 256, "first_frame_iterations": 50},
       "live": {"first_map_iterations": 40, "iterations_per_version": 5, "idle_iterations": 20, "finish_iterations": 5,
                "keyframe_translation": 0.02, "min_keyframe_interval": 0.0}}


def frames(n: int, fps: float):
    for i in range(n):
        color, depth = render(look(0.004 * i, 0.0, 0.0, 0.05, 0.03))
        yield i, i / fps, color, depth


def test_every_frame_is_tracked_or_skipped_and_the_map_is_finished():
    slam = LiveSlam(config_from_dict(CFG), CAM, 2, initial_pose=look(0.0, 0.0, 0.0, 0.05, 0.03))
    replay(slam, iter(list(frames(24, 30.0))), rate=0.5)
    slam.finish()
    st = slam.stats
    assert st.offered == 24 and len(slam.published) + st.skipped + st.dropped == 24
    assert len(slam.published) >= 4  # tracked while mapping runs beside it (one process: they share the GIL)
    assert len(st.latencies) == len(slam.published) and max(st.latencies) < 1.0
    assert st.keyframes >= 2 and st.map_versions >= 1 and slam.backend.has_map
    ids, poses = slam.trajectory()
    assert ids == [i for i, _, _ in slam.published]
    # of 9 cm travelled, in a toy-sized map; map vs odometry frames vary with thread timing (0-3 cm seen)
    assert abs(poses[-1][0, 3] - 0.004 * ids[-1]) < 0.04
    assert set(slam.backend.keyframe_poses()) <= set(ids)


def test_frames_faster_than_tracking_are_skipped_not_queued():
    cfg = config_from_dict(CFG)
    cfg.live.max_frame_age = 0.0  # the newest frame only: odometry on these small frames takes ~1 ms
    slam = LiveSlam(cfg, CAM, 2, initial_pose=look(0.0, 0.0, 0.0, 0.05, 0.03))
    replay(slam, iter(list(frames(40, 30.0))), rate=200.0)  # 6 kHz: tracking cannot keep up
    slam.finish()
    assert slam.stats.skipped > 0 and slam.stats.offered == 40
    published = [i for i, _, _ in slam.published]
    assert published == sorted(published)
    # every frame is posed or counted as skipped (frame 0 too: under load frame 1 can arrive
    # before tracking takes frame 0, and the newer one wins)
    assert len(published) + slam.stats.skipped + slam.stats.dropped == 40
    assert np.all(np.array(slam.stats.latencies) < 1.0)  # nothing waited in a queue
