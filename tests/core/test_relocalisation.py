"""ORB + PnP re-localisation on a rendered synthetic room: a frame tens of centimetres from
the reference is located close enough for the SDF fit (whose reach is about 5 cm)."""

import numpy as np
import pytest

from nis_slam_core.datasets import open_sequence
from nis_slam_core.frames import sanitize_depth
from nis_slam_core.relocalisation import FeatureRelocaliser
from nis_slam_core.synthetic import generate_scene


@pytest.fixture(scope="module")
def room(tmp_path_factory):
    root = tmp_path_factory.mktemp("reloc")
    generate_scene(root / "room", seed=3, n_frames=24, width=160, height=120, fps=10.0)  # far-apart frames
    return open_sequence(root / "room")


def test_locates_a_frame_far_from_the_reference(room):
    reloc = FeatureRelocaliser(room.intrinsics)
    assert reloc.locate(room[5].color) is None  # nothing remembered yet
    ref = room[0]
    reloc.remember(ref.color, sanitize_depth(ref.depth, 8.0), room.poses_gt[0])
    moves = [np.linalg.norm(room.poses_gt[k][:3, 3] - room.poses_gt[0][:3, 3]) for k in range(len(room))]
    k = next(i for i, m in enumerate(moves) if m >= 0.2)
    pose, inliers = reloc.locate(room[k].color)
    gt = room.poses_gt[k]
    d = np.linalg.inv(gt) @ pose
    angle = np.degrees(np.arccos(np.clip((np.trace(d[:3, :3]) - 1) / 2, -1, 1)))
    assert inliers >= 15
    assert np.linalg.norm(pose[:3, 3] - gt[:3, 3]) < 0.04 and angle < 2.0, (moves[k], pose, gt)


def test_featureless_frames_give_none(room):
    reloc = FeatureRelocaliser(room.intrinsics)
    flat = np.full((120, 160, 3), 128, np.uint8)
    reloc.remember(flat, np.ones((120, 160), np.float32), np.eye(4))
    assert reloc.locate(room[0].color) is None
    reloc.remember(room[0].color, sanitize_depth(room[0].depth, 8.0), room.poses_gt[0])
    assert reloc.locate(flat) is None
