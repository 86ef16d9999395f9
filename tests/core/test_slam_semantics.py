"""The SLAM loop's semantic helpers: resampling to the semantic resolution, fusion weights."""

import math

import numpy as np

from nis_slam_core.config import SemanticConfig
from nis_slam_core.geometry import Intrinsics
from nis_slam_core.backend import FusionBuffer
from nis_slam_core.semantics2d import Semantics2D, resize_semantics

CAM = Intrinsics(fx=40.0, fy=40.0, cx=19.5, cy=14.5, width=40, height=30)


def test_resize_semantics_resamples_confidence_even_when_probs_are_at_size():
    probs = np.full((15, 20, 3), 1 / 3, np.float32)  # already at the semantic size (a segmenter's output)
    conf = np.zeros((30, 40), np.float32)
    conf[:, 20:] = 1.0  # full resolution
    out = resize_semantics(Semantics2D(probs, conf), (20, 15))
    assert out.probs is probs and out.confidence.shape == (15, 20)
    assert np.allclose(out.confidence[:, :10], 0.0) and np.allclose(out.confidence[:, 10:], 1.0)
    same = Semantics2D(probs, np.ones((15, 20), np.float32))
    assert resize_semantics(same, (20, 15)) is same


def _wall(cls: int, conf: float) -> Semantics2D:
    return Semantics2D(np.eye(2, dtype=np.float32)[np.full((30, 40), cls)], np.full((30, 40), conf, np.float32))


def test_fusion_weights_confidence_or_uniform():
    depth = np.full((30, 40), 2.0, np.float32)
    results = {}
    for weights in ("confidence", "uniform"):
        buf = FusionBuffer(CAM, SemanticConfig(n_classes=2, fusion_weights=weights))
        buf.add(np.eye(4), depth, _wall(0, 1.0))  # two views of the same wall that disagree
        buf.add(np.eye(4), depth, _wall(1, 0.0))
        results[weights] = buf.fuse(np.eye(4), depth, _wall(0, 1.0))[15, 20]
    w = math.exp(1) / (math.exp(1) + 1)  # softmax over the confidences (1, 0)
    assert np.allclose(results["confidence"], [w, 1 - w], atol=1e-5)
    assert np.allclose(results["uniform"], [0.5, 0.5], atol=1e-5)
    off = FusionBuffer(CAM, SemanticConfig(n_classes=2, fusion=False))
    off.add(np.eye(4), depth, _wall(0, 1.0))
    assert off.fuse(np.eye(4), depth, _wall(0, 1.0)) is None
