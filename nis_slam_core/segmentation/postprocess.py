"""Network outputs -> per-pixel class probabilities, labels and confidence (numpy).

Two output conventions: Mask2Former's per-query class logits [Q, C+1] (last column = "no
object") with mask logits [Q, h, w], and plain per-pixel logits [C, H, W].
"""

from __future__ import annotations

import cv2
import numpy as np

from .errors import ModelOutputError

_CV_MAX_CHANNELS = 128  # cv2.resize (OpenCV 5) handles at most this many channels at once


def softmax(x: np.ndarray, axis: int) -> np.ndarray:
    """Numerically stable softmax, float32."""
    x = x.astype(np.float32, copy=False)
    e = np.exp(x - x.max(axis=axis, keepdims=True))
    return e / e.sum(axis=axis, keepdims=True)


def sigmoid(x: np.ndarray) -> np.ndarray:
    """Logistic function, float32, without overflow warnings."""
    return (1.0 / (1.0 + np.exp(-np.clip(x, -80.0, 80.0)))).astype(np.float32, copy=False)


def _normalise(scores: np.ndarray) -> np.ndarray:
    """[C, ...] non-negative scores -> probabilities over axis 0; all-zero pixels -> uniform."""
    total = scores.sum(axis=0, keepdims=True)
    uniform = np.float32(1.0 / scores.shape[0])
    tiny = np.float32(1e-12)
    return np.where(total > tiny, scores / np.maximum(total, tiny), uniform).astype(np.float32)


def mask2former_probabilities(class_logits: np.ndarray, mask_logits: np.ndarray) -> np.ndarray:
    """Mask2Former semantic inference: [Q, C+1] and [Q, h, w] logits -> [C, h, w] probabilities.

    p_c(x) = sum_q softmax(class_logits_q)[c] * sigmoid(mask_logits_q(x)), with the softmax over
    all C+1 columns and the no-object column dropped afterwards (as in Mask2Former), then
    normalised over c so each pixel sums to 1.
    """
    if class_logits.ndim != 2 or mask_logits.ndim != 3 or class_logits.shape[0] != mask_logits.shape[0]:
        raise ModelOutputError(
            f"Mask2Former outputs must be [Q, C+1] and [Q, h, w]; got {class_logits.shape} and {mask_logits.shape}"
        )
    if class_logits.shape[1] < 2:
        raise ModelOutputError(f"class logits {class_logits.shape} leave no class besides no-object")
    q, h, w = mask_logits.shape
    cls = softmax(class_logits, axis=1)[:, :-1]  # [Q, C]
    masks = sigmoid(mask_logits).reshape(q, h * w)  # [Q, hw]
    scores = (cls.T @ masks).reshape(-1, h, w)
    return _normalise(scores)


def logits_probabilities(logits: np.ndarray) -> np.ndarray:
    """Per-pixel logits [C, H, W] -> probabilities [C, H, W] (softmax over C)."""
    if logits.ndim != 3:
        raise ModelOutputError(f"per-pixel logits must be [C, H, W], got {logits.shape}")
    return softmax(logits, axis=0)


def map_classes(probabilities: np.ndarray, matrix: np.ndarray) -> np.ndarray:
    """[C_model, h, w] probabilities -> [C, h, w] by summing with a [C_model, C] 0/1 matrix."""
    c, h, w = probabilities.shape
    return (matrix.T @ probabilities.reshape(c, h * w)).reshape(-1, h, w).astype(np.float32)


def resize_probabilities(probabilities: np.ndarray, size: tuple[int, int]) -> np.ndarray:
    """[C, h, w] -> [H, W, C] float32 by bilinear interpolation (half-pixel centres).

    Interpolation is a convex combination, so each pixel still sums to 1.
    """
    hwc = np.ascontiguousarray(probabilities.transpose(1, 2, 0))
    height, width = size
    if hwc.shape[:2] == (height, width):
        return hwc
    chunks = [
        cv2.resize(
            np.ascontiguousarray(hwc[..., i : i + _CV_MAX_CHANNELS]), (width, height), interpolation=cv2.INTER_LINEAR
        )
        for i in range(0, hwc.shape[2], _CV_MAX_CHANNELS)
    ]
    chunks = [c[..., None] if c.ndim == 2 else c for c in chunks]  # cv2 drops a single channel
    return chunks[0] if len(chunks) == 1 else np.concatenate(chunks, axis=2)


def labels_and_confidence(probabilities: np.ndarray, size: tuple[int, int]) -> tuple[np.ndarray, np.ndarray]:
    """Argmax and max of the probabilities [C, h, w] resized bilinearly to ``size`` (H, W).

    -> labels [H, W] uint16, confidence [H, W] float32 in 0..1. One channel plane at a time
    (numpy's argmax over a short last axis is several times slower); ties go to the lower id.
    """
    c, h, w = probabilities.shape
    height, width = size

    def plane(i: int) -> np.ndarray:
        p = probabilities[i]
        if (h, w) == (height, width):
            return p
        return cv2.resize(np.ascontiguousarray(p), (width, height), interpolation=cv2.INTER_LINEAR)

    best = np.array(plane(0), dtype=np.float32, copy=True)
    labels = np.zeros((height, width), np.uint16)
    for i in range(1, c):
        p = plane(i)
        better = p > best
        np.copyto(best, p, where=better)
        np.putmask(labels, better, i)
    return labels, np.clip(best, 0.0, 1.0, out=best)
