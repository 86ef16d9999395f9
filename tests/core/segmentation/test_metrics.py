"""Confusion matrix and scores against hand-counted cases."""

import numpy as np
import pytest

from nis_slam_core.segmentation.metrics import confusion_matrix, scores


def test_hand_counted():
    gt = np.array([[0, 0, 1, 1], [2, 2, 255, 1]])
    pred = np.array([[0, 1, 1, 1], [2, 0, 0, 9]])
    cm = confusion_matrix(gt, pred, 3)
    assert cm.tolist() == [[1, 1, 0, 0], [0, 2, 0, 1], [1, 0, 1, 0]]
    s = scores(cm, ("a", "b", "c"))
    assert s["pixels"] == 7 and s["pixel_accuracy"] == pytest.approx(4 / 7)
    # IoU a = 1/(2+2-1), b = 2/(3+3-2), c = 1/(2+1-1)
    assert s["per_class"]["a"]["iou"] == pytest.approx(1 / 3, abs=1e-4)
    assert s["per_class"]["b"]["iou"] == pytest.approx(0.5, abs=1e-4)
    assert s["miou"] == pytest.approx((1 / 3 + 0.5 + 0.5) / 3)
    assert s["per_class"]["b"]["chance_iou"] == pytest.approx((3 / 7) / (2 - 3 / 7), abs=1e-4)


def test_absent_classes_left_out_of_miou():
    cm = confusion_matrix(np.zeros((2, 2), int), np.zeros((2, 2), int), 4)
    s = scores(cm, ("a", "b", "c", "d"))
    assert s["miou"] == 1.0 and list(s["per_class"]) == ["a"]


def test_shape_mismatch():
    with pytest.raises(ValueError, match="differ in shape"):
        confusion_matrix(np.zeros((2, 2)), np.zeros((2, 3)), 2)
