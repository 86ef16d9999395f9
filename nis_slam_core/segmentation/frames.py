"""Labelled RGB frames from the project's synthetic scenes, for training and evaluation."""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path

import cv2
import numpy as np

from nis_slam_core.datasets import SyntheticSequence

from .metrics import confusion_matrix, scores
from .onnx_segmenter import OnnxSegmenter

VOID = 255


@dataclass(frozen=True)
class LabelledFrames:
    """images [N, H, W, 3] uint8 RGB, labels [N, H, W] uint8 (VOID = 255), class names."""

    images: np.ndarray
    labels: np.ndarray
    class_names: tuple[str, ...]


def load_scene_frames(
    scene_dirs: Sequence[str | Path], every: int = 1, size: tuple[int, int] | None = None
) -> LabelledFrames:
    """Every ``every``-th frame of each scene folder, optionally resized to ``size`` = (H, W)
    (bilinear for colour, nearest for labels). All scenes must share one class list."""
    images, labels = [], []
    names: tuple[str, ...] | None = None
    for d in scene_dirs:
        seq = SyntheticSequence(d)
        if names is None:
            names = seq.class_names
        elif seq.class_names != names:
            raise ValueError(f"{d}: classes {seq.class_names} differ from {names}")
        for i in range(0, len(seq), every):
            f = seq[i]
            img, lab = f.color, np.where((f.labels_gt >= 0) & (f.labels_gt < 255), f.labels_gt, VOID).astype(np.uint8)
            if size is not None and img.shape[:2] != size:
                img = cv2.resize(img, (size[1], size[0]), interpolation=cv2.INTER_LINEAR)
                lab = cv2.resize(lab, (size[1], size[0]), interpolation=cv2.INTER_NEAREST)
            images.append(img)
            labels.append(lab)
    if names is None or not images:
        raise ValueError(f"no frames in {list(scene_dirs)}")
    return LabelledFrames(np.stack(images), np.stack(labels), names)


def evaluate(segmenter: OnnxSegmenter, frames: LabelledFrames) -> dict:
    """Pixel accuracy, mIoU and per-class IoU of ``segmenter`` on ``frames`` (VOID ignored)."""
    n = len(frames.class_names)
    cm = np.zeros((n, n + 1), np.int64)
    for img, lab in zip(frames.images, frames.labels):
        cm += confusion_matrix(lab, segmenter.segment(img).labels, n, ignore=VOID)
    out = scores(cm, frames.class_names)
    out["frames"] = int(len(frames.images))
    return out
