"""Multi-view semantic fusion: warping by depth and pose, softmax(confidence) weights, occlusion."""

import math

import numpy as np

from nis_slam_core.geometry import Intrinsics
from nis_slam_core.semantic_fusion import SemanticView, fuse_into

CAM = Intrinsics(fx=40.0, fy=40.0, cx=19.5, cy=14.5, width=40, height=30)
H, W, C = 30, 40, 3


def _plane_view(tx: float, conf: float, depth: float = 2.0) -> SemanticView:
    """A camera at (tx, 0, 0) facing a wall at z = 2 m whose class is 0 for x < 0, 1 for x >= 0."""
    v, u = np.mgrid[0:H, 0:W].astype(np.float64)
    x = tx + (u - CAM.cx) / CAM.fx * 2.0
    labels = (x >= 0).astype(int)
    pose = np.eye(4)
    pose[0, 3] = tx
    return SemanticView(pose, np.full((H, W), depth, np.float32), np.eye(C, dtype=np.float32)[labels],
                        np.full((H, W), conf, np.float32))


def test_warped_semantics_follow_the_geometry():
    kf = _plane_view(0.0, 1.0)
    other = _plane_view(0.3, 1.0)  # moved 30 cm right: same wall, labels shift in the image
    fused = fuse_into(kf, [other], CAM)
    seen = fused.sum(-1) > 0.5
    # the other camera does not see the keyframe's left part of the wall (x < -0.45 m)
    assert not seen[:, 0].any() and seen[:, -1].all()
    agree = fused[seen].argmax(-1) == kf.probs[seen].argmax(-1)
    assert agree.mean() > 0.97  # only the bilinear-blended boundary column may differ
    assert np.allclose(fused[seen].sum(-1), 1.0, atol=1e-5)


def test_softmax_confidence_weights():
    kf = _plane_view(0.0, 1.0)
    a = _plane_view(0.0, 1.0)
    b = _plane_view(0.0, 0.0)
    b.probs = np.roll(b.probs, 1, axis=-1)  # b disagrees everywhere
    fused = fuse_into(kf, [a, b], CAM)
    w_a = math.exp(1) / (math.exp(1) + math.exp(0))
    assert np.allclose(fused[5, 5, kf.probs[5, 5].argmax()], w_a, atol=1e-5)


def test_occluded_and_empty_views_are_skipped():
    kf = _plane_view(0.0, 1.0)
    occluder = _plane_view(0.0, 1.0, depth=1.0)  # sees something 1 m closer everywhere
    assert fuse_into(kf, [occluder], CAM) is None
    assert fuse_into(kf, [], CAM) is None
    kf.depth[:5] = 0.0  # pixels without depth get no fused target
    fused = fuse_into(kf, [_plane_view(0.0, 1.0)], CAM)
    assert np.all(fused[:5] == 0) and np.all(fused[5:].sum(-1) > 0.99)
