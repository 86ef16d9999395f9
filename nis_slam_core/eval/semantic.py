"""Semantic segmentation metrics from label maps: confusion matrix, accuracies, IoUs.

The four figures of the paper (after Haghighi et al. / Semantic-NeRF): total pixel accuracy,
mean class accuracy, mIoU and frequency-weighted IoU.

Rules:

* Pixels whose ground truth is an ignore label are not counted at all.
* A pixel with valid ground truth whose *prediction* is an ignore label ("no prediction") is
  counted as wrong: it is in its ground-truth class's totals but in no predicted class.
* A ground-truth or predicted label that is neither an ignore label nor in ``[0, C)`` is an
  error (``ValueError``), never silently dropped.
* Per-class accuracy is undefined (NaN) for classes absent from the ground truth, and is
  excluded from the mean class accuracy. Per-class IoU is undefined (NaN) for classes absent
  from both ground truth and prediction, and is excluded from mIoU; a class predicted but absent
  from the ground truth has IoU 0 and counts. fwIoU weights IoU by ground-truth frequency.
"""

from __future__ import annotations

from collections.abc import Iterable, Sequence
from dataclasses import dataclass

import numpy as np


def _as_numpy(x) -> np.ndarray:
    if hasattr(x, "detach"):  # torch tensor
        x = x.detach().cpu().numpy()
    return np.asarray(x)


@dataclass(frozen=True)
class SemanticMetrics:
    """Fractions in [0,1]; per-class arrays [C] with NaN where undefined (see module rules)."""

    total_accuracy: float
    mean_class_accuracy: float
    miou: float
    fwiou: float
    class_accuracy: np.ndarray
    class_iou: np.ndarray
    num_pixels: int

    def as_report(self) -> dict[str, float]:
        """The paper's four figures in percent."""
        return {"total_accuracy_percent": 100.0 * self.total_accuracy,
                "mean_class_accuracy_percent": 100.0 * self.mean_class_accuracy,
                "miou_percent": 100.0 * self.miou, "fwiou_percent": 100.0 * self.fwiou}


class ConfusionMatrix:
    """Accumulates a [C,C] confusion matrix (rows ground truth, columns prediction) over frames,
    plus ``unpredicted`` [C]: valid ground-truth pixels whose prediction was an ignore label."""

    def __init__(self, num_classes: int, ignore_labels: int | Sequence[int] | None = 255):
        if num_classes < 1:
            raise ValueError("num_classes must be >= 1")
        self.num_classes = int(num_classes)
        if ignore_labels is None:
            ignore_labels = ()
        elif np.isscalar(ignore_labels):
            ignore_labels = (ignore_labels,)
        self.ignore_labels = tuple(int(v) for v in ignore_labels)
        if any(0 <= v < num_classes for v in self.ignore_labels):
            raise ValueError(f"ignore labels {self.ignore_labels} overlap the classes [0, {num_classes})")
        self.matrix = np.zeros((num_classes, num_classes), np.int64)
        self.unpredicted = np.zeros(num_classes, np.int64)

    def update(self, pred, gt) -> None:
        """Add one frame (or batch): integer label maps of equal shape (numpy or torch)."""
        pred, gt = _as_numpy(pred), _as_numpy(gt)
        if pred.shape != gt.shape:
            raise ValueError(f"prediction shape {pred.shape} != ground truth shape {gt.shape}")
        for name, arr in (("prediction", pred), ("ground truth", gt)):
            if not (np.issubdtype(arr.dtype, np.integer) or arr.dtype == bool):
                raise ValueError(f"{name} labels must be integers, got {arr.dtype}")
        pred = pred.reshape(-1).astype(np.int64)
        gt = gt.reshape(-1).astype(np.int64)
        c = self.num_classes
        gt_ignored = np.isin(gt, self.ignore_labels)
        pred_ignored = np.isin(pred, self.ignore_labels)
        for name, arr, ign in (("ground truth", gt, gt_ignored), ("prediction", pred, pred_ignored)):
            bad = ~ign & ((arr < 0) | (arr >= c))
            if bad.any():
                raise ValueError(f"{name} has labels outside [0, {c}) that are not ignore labels: "
                                 f"{np.unique(arr[bad])[:10].tolist()}")
        valid = ~gt_ignored
        scored = valid & ~pred_ignored
        self.matrix += np.bincount(gt[scored] * c + pred[scored], minlength=c * c).reshape(c, c)
        self.unpredicted += np.bincount(gt[valid & pred_ignored], minlength=c)

    def update_many(self, pairs: Iterable[tuple[object, object]]) -> None:
        """Add (pred, gt) frame pairs."""
        for pred, gt in pairs:
            self.update(pred, gt)

    @property
    def num_pixels(self) -> int:
        """Valid (non-ignored ground truth) pixels counted so far."""
        return int(self.matrix.sum() + self.unpredicted.sum())

    def compute(self) -> SemanticMetrics:
        """Metrics of everything accumulated; ``ValueError`` if no valid pixel was seen."""
        return metrics_from_confusion(self.matrix, self.unpredicted)


def metrics_from_confusion(matrix: np.ndarray, unpredicted: np.ndarray | None = None) -> SemanticMetrics:
    """Metrics from a [C,C] confusion matrix (rows GT, cols prediction) and optional [C]
    counts of valid-GT pixels with no prediction."""
    m = np.asarray(matrix, dtype=np.float64)
    if m.ndim != 2 or m.shape[0] != m.shape[1]:
        raise ValueError(f"confusion matrix must be square, got {m.shape}")
    c = m.shape[0]
    missing = np.zeros(c) if unpredicted is None else np.asarray(unpredicted, np.float64).reshape(c)
    gt_count = m.sum(axis=1) + missing
    pred_count = m.sum(axis=0)
    total = gt_count.sum()
    if total <= 0:
        raise ValueError("no valid pixels: every ground-truth pixel was ignored or none were given")
    tp = np.diag(m)
    union = gt_count + pred_count - tp
    with np.errstate(invalid="ignore", divide="ignore"):
        class_acc = np.where(gt_count > 0, tp / gt_count, np.nan)
        class_iou = np.where(union > 0, tp / union, np.nan)
    freq = gt_count / total
    present = gt_count > 0
    return SemanticMetrics(
        total_accuracy=float(tp.sum() / total),
        mean_class_accuracy=float(np.nanmean(class_acc)),
        miou=float(np.nanmean(class_iou)),
        fwiou=float((freq[present] * class_iou[present]).sum()),
        class_accuracy=class_acc,
        class_iou=class_iou,
        num_pixels=int(total),
    )


def semantic_metrics(preds: Iterable, gts: Iterable, num_classes: int,
                     ignore_labels: int | Sequence[int] | None = 255) -> SemanticMetrics:
    """One-call version: accumulate every (pred, gt) label map pair, then compute."""
    cm = ConfusionMatrix(num_classes, ignore_labels)
    cm.update_many(zip(preds, gts, strict=True))
    return cm.compute()
