"""2-D semantics of one frame (probabilities and confidence at the semantic resolution) and
the fusion views made from them: what the segmenter produces and the mapper consumes."""

from __future__ import annotations

from dataclasses import dataclass

import cv2
import numpy as np

from .geometry import Intrinsics
from .semantic_fusion import SemanticView


@dataclass
class Semantics2D:
    """2-D segmentation of one frame at any resolution: probs [h,w,C], confidence [h,w]."""

    probs: np.ndarray
    confidence: np.ndarray

    @classmethod
    def from_labels(cls, labels: np.ndarray, n_classes: int, confidence: np.ndarray | None = None) -> "Semantics2D":
        """One-hot probabilities from a label map [h,w]; labels outside 0..C-1 get all zeros."""
        lab = np.asarray(labels).astype(np.int64)
        ok = (lab >= 0) & (lab < n_classes)
        probs = np.zeros(lab.shape + (n_classes,), np.float32)
        probs[ok, lab[ok]] = 1.0
        conf = np.ones(lab.shape, np.float32) if confidence is None else np.asarray(confidence, np.float32)
        return cls(probs, np.where(ok, conf, 0.0).astype(np.float32))


def semantic_size(camera: Intrinsics, downsample: int) -> tuple[int, int]:
    """(w, h) of the semantic maps: 1/downsample of the image resolution (at least 1x1)."""
    return max(1, camera.width // downsample), max(1, camera.height // downsample)


def resize_semantics(sem: Semantics2D, size: tuple[int, int]) -> Semantics2D:
    """Semantics resampled to ``size`` = (w, h) (area-averaged, renormalised); probabilities
    and confidence each only where not at that size already."""
    w, h = size
    probs, conf = sem.probs, sem.confidence
    if probs.shape[:2] != (h, w):
        probs = cv2.resize(probs, (w, h), interpolation=cv2.INTER_AREA).reshape(h, w, -1)
        probs = probs / np.maximum(probs.sum(-1, keepdims=True), 1e-6)
    if conf.shape != (h, w):
        conf = cv2.resize(conf, (w, h), interpolation=cv2.INTER_AREA)
    if probs is sem.probs and conf is sem.confidence:
        return sem
    return Semantics2D(probs.astype(np.float32, copy=False), conf.astype(np.float32, copy=False))


def semantic_view(pose: np.ndarray, depth: np.ndarray, sem: Semantics2D) -> SemanticView:
    """A fusion view: ``depth`` [H,W] metres nearest-resampled to the semantics' resolution."""
    h, w = sem.probs.shape[:2]
    small = depth if depth.shape == (h, w) else cv2.resize(depth, (w, h), interpolation=cv2.INTER_NEAREST)
    return SemanticView(np.asarray(pose, np.float64), small, sem.probs, sem.confidence)
