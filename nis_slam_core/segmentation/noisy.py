"""A noisy 2-D segmenter made from ground-truth labels, for semantic experiments without a network.

Real segmenters err in three ways that multi-view fusion and a 3-D field can or cannot undo,
and each is a knob here (``NoiseConfig``):

- boundary errors: in a band of ``boundary_width`` pixels around label edges, blobs of pixels
  take a neighbour's class (fixable: another view sees the edge elsewhere);
- per-view class confusions: in each view, each class present is, with probability
  ``confusion``, taken for another class over its whole area (fixable: the next view is likely
  right);
- random blobs: ``blob_fraction`` of the image in blobs of a random class.

Confidence is ``confidence`` on untouched pixels, ``edge_confidence`` in the boundary band and
on changed pixels; probabilities put the confidence on the chosen label and spread the rest
evenly. The noise of frame ``i`` depends only on (seed, i): reruns give the same input.
"""

from __future__ import annotations

from dataclasses import dataclass

import cv2
import numpy as np

from .result import SegmentationResult


@dataclass(frozen=True)
class NoiseConfig:
    """How wrong the noisy segmenter is (see the module docstring); widths in pixels of the
    image the labels come at, probabilities and fractions in 0..1."""

    boundary_width: int = 4
    boundary_flip: float = 0.5
    confusion: float = 0.15
    blob_fraction: float = 0.03
    blob_size: int = 16  # pixels: feature size of the random blob pattern
    confidence: float = 0.9
    edge_confidence: float = 0.4
    seed: int = 0

    def __post_init__(self) -> None:
        for name in ("boundary_flip", "confusion", "blob_fraction", "confidence", "edge_confidence"):
            v = getattr(self, name)
            if not 0.0 <= v <= 1.0:
                raise ValueError(f"NoiseConfig.{name} must be in [0, 1], got {v}")
        if self.boundary_width < 0 or self.blob_size < 1:
            raise ValueError("NoiseConfig: boundary_width must be >= 0 and blob_size >= 1")


def _blobs(rng: np.random.Generator, shape: tuple[int, int], size: int) -> np.ndarray:
    """A smooth random field [H, W] in 0..1 with features about ``size`` pixels wide."""
    h, w = shape
    coarse = rng.random((max(2, h // size + 2), max(2, w // size + 2))).astype(np.float32)
    field = cv2.resize(coarse, (w, h), interpolation=cv2.INTER_CUBIC)
    return (field - field.min()) / max(float(field.max() - field.min()), 1e-6)


class NoisySegmenter:
    """``segment(labels_gt, index)`` -> :class:`SegmentationResult` with the configured noise.

    labels_gt: [H, W] ints, classes 0..n_classes-1 (others, e.g. a void 255, stay as they are
    with confidence 0 and all-zero probabilities)."""

    def __init__(self, n_classes: int, noise: NoiseConfig = NoiseConfig(), probabilities_downsample: int = 1):
        if n_classes < 2:
            raise ValueError(f"a noisy segmenter needs at least 2 classes, got {n_classes}")
        if probabilities_downsample < 1:
            raise ValueError(f"probabilities_downsample must be >= 1, got {probabilities_downsample}")
        self.n_classes = n_classes
        self.noise = noise
        self.downsample = probabilities_downsample

    def segment(self, labels_gt: np.ndarray, index: int) -> SegmentationResult:
        gt = np.asarray(labels_gt)
        if gt.ndim != 2:
            raise ValueError(f"labels must be [H, W], got shape {gt.shape}")
        cfg, c = self.noise, self.n_classes
        rng = np.random.default_rng([cfg.seed, int(index)])
        valid = (gt >= 0) & (gt < c)
        labels = np.where(valid, gt, 0).astype(np.int64)
        changed = np.zeros(gt.shape, bool)

        # per-view class confusions: a present class read as another one over its whole area
        present = np.unique(labels[valid])
        swap = np.arange(c)
        for k in present:
            if rng.random() < cfg.confusion:
                swap[k] = (k + rng.integers(1, c)) % c
        confused = swap[labels] != labels
        labels, changed = swap[labels], changed | confused

        # boundary errors: blobs of the edge band take the class of a neighbour
        band = np.zeros(gt.shape, bool)
        if cfg.boundary_width > 0:
            kernel = np.ones((2 * cfg.boundary_width + 1,) * 2, np.uint8)
            lab16 = labels.astype(np.uint16)
            band = (cv2.dilate(lab16, kernel) != lab16) | (cv2.erode(lab16, kernel) != lab16)
            band &= valid
            dy, dx = rng.integers(-cfg.boundary_width, cfg.boundary_width + 1, size=2)
            neighbour = np.roll(labels, (int(dy), int(dx)), axis=(0, 1))
            flip = band & (_blobs(rng, gt.shape, max(2, cfg.boundary_width)) < cfg.boundary_flip)
            flip &= neighbour != labels
            labels, changed = np.where(flip, neighbour, labels), changed | flip

        # random blobs of a random class
        if cfg.blob_fraction > 0:
            field = _blobs(rng, gt.shape, cfg.blob_size)
            blob = valid & (field > np.quantile(field, 1.0 - cfg.blob_fraction))
            labels, changed = np.where(blob, int(rng.integers(0, c)), labels), changed | blob

        conf = np.where(band | changed, cfg.edge_confidence, cfg.confidence).astype(np.float32)
        conf = np.where(valid, conf, 0.0).astype(np.float32)
        labels = np.where(valid, labels, gt).astype(np.uint16)
        return SegmentationResult(labels, conf, self._probabilities(labels, conf, valid))

    def _probabilities(self, labels: np.ndarray, conf: np.ndarray, valid: np.ndarray) -> np.ndarray:
        """[H/d, W/d, C]: ``conf`` on the label, the rest spread evenly; area-averaged to 1/d."""
        c = self.n_classes
        rest = ((1.0 - conf) / (c - 1))[..., None]
        probs = np.repeat(rest, c, axis=-1)
        idx = np.where(valid, labels, 0).astype(np.int64)
        np.put_along_axis(probs, idx[..., None], conf[..., None], axis=-1)
        probs[~valid] = 0.0
        if self.downsample > 1:
            h, w = labels.shape
            size = (max(1, w // self.downsample), max(1, h // self.downsample))
            probs = cv2.resize(probs, size, interpolation=cv2.INTER_AREA).reshape(size[1], size[0], c)
        return probs.astype(np.float32)
