"""Segmentation scores from a confusion matrix: pixel accuracy, per-class and mean IoU."""

from __future__ import annotations

import numpy as np


def confusion_matrix(gt: np.ndarray, pred: np.ndarray, n_classes: int, ignore: int = 255) -> np.ndarray:
    """[C, C+1] int64 counts: rows = ground truth, columns = prediction, the last column
    counting predictions outside 0..C-1 (always wrong). ``ignore`` ground-truth pixels skipped."""
    if gt.shape != pred.shape:
        raise ValueError(f"ground truth {gt.shape} and prediction {pred.shape} differ in shape")
    g = gt.reshape(-1).astype(np.int64)
    p = pred.reshape(-1).astype(np.int64)
    keep = (g != ignore) & (g >= 0) & (g < n_classes)
    g, p = g[keep], p[keep]
    p = np.where((p >= 0) & (p < n_classes), p, n_classes)
    counts = np.bincount(g * (n_classes + 1) + p, minlength=n_classes * (n_classes + 1))
    return counts.reshape(n_classes, n_classes + 1)


def scores(cm: np.ndarray, names: tuple[str, ...]) -> dict:
    """Pixel accuracy, mean class accuracy, mIoU over classes present in the ground truth,
    per-class IoU, and the IoU a chance predictor would get (labels drawn independently with
    the ground-truth class frequencies: IoU_c = f_c / (2 - f_c))."""
    n = cm.shape[0]
    gt_count = cm.sum(1)
    pred_count = cm[:, :n].sum(0)
    tp = np.diag(cm[:, :n]).astype(np.float64)
    total = gt_count.sum()
    present = gt_count > 0
    iou = tp / np.maximum(gt_count + pred_count - tp, 1)
    acc = tp / np.maximum(gt_count, 1)
    freq = gt_count / max(total, 1)
    chance = freq / (2.0 - freq)
    return {
        "pixel_accuracy": float(tp.sum() / max(total, 1)),
        "mean_class_accuracy": float(acc[present].mean()) if present.any() else 0.0,
        "miou": float(iou[present].mean()) if present.any() else 0.0,
        "pixels": int(total),
        "per_class": {
            names[c]: {
                "iou": round(float(iou[c]), 4),
                "chance_iou": round(float(chance[c]), 4),
                "accuracy": round(float(acc[c]), 4),
                "frequency": round(float(freq[c]), 4),
            }
            for c in range(n)
            if present[c]
        },
    }
