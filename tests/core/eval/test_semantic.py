import numpy as np
import pytest
import torch

from nis_slam_core.eval.semantic import ConfusionMatrix, metrics_from_confusion, semantic_metrics

GT = np.array([[0, 0, 1], [1, 1, 255]])
PRED = np.array([[0, 1, 1], [1, 0, 0]])


def test_two_class_confusion_by_hand():
    cm = ConfusionMatrix(2, ignore_labels=255)
    cm.update(PRED, GT)
    # rows = GT, cols = prediction; the 255 pixel is not counted.
    np.testing.assert_array_equal(cm.matrix, [[1, 1], [1, 2]])
    assert cm.num_pixels == 5
    m = cm.compute()
    assert m.total_accuracy == pytest.approx(3 / 5)
    np.testing.assert_allclose(m.class_accuracy, [1 / 2, 2 / 3])
    assert m.mean_class_accuracy == pytest.approx(7 / 12)
    np.testing.assert_allclose(m.class_iou, [1 / 3, 1 / 2])  # 1/(2+2-1), 2/(3+3-2)
    assert m.miou == pytest.approx(5 / 12)
    assert m.fwiou == pytest.approx(2 / 5 * 1 / 3 + 3 / 5 * 1 / 2)
    rep = m.as_report()
    assert rep["miou_percent"] == pytest.approx(500 / 12)
    assert rep["total_accuracy_percent"] == pytest.approx(60.0)


def test_accumulation_over_frames_equals_one_batch():
    rng = np.random.default_rng(0)
    frames = [(rng.integers(0, 4, (6, 7)), rng.integers(0, 4, (6, 7))) for _ in range(5)]
    cm = ConfusionMatrix(4, ignore_labels=None)
    cm.update_many(frames)
    batch = ConfusionMatrix(4, ignore_labels=None)
    batch.update(np.stack([p for p, _ in frames]), np.stack([g for _, g in frames]))
    np.testing.assert_array_equal(cm.matrix, batch.matrix)
    assert cm.matrix.sum() == 5 * 42
    one_call = semantic_metrics([p for p, _ in frames], [g for _, g in frames], 4, ignore_labels=None)
    assert one_call.miou == pytest.approx(cm.compute().miou)
    # Identical prediction: everything is 1.
    perfect = semantic_metrics([g for _, g in frames], [g for _, g in frames], 4)
    assert perfect.total_accuracy == perfect.mean_class_accuracy == perfect.miou == perfect.fwiou == 1.0


def test_absent_classes_are_excluded_from_means():
    cm = ConfusionMatrix(5, ignore_labels=-1)
    cm.update(PRED, np.where(GT == 255, -1, GT))  # classes 2, 3, 4 absent from GT and prediction
    m = cm.compute()
    assert np.isnan(m.class_iou[2:]).all() and np.isnan(m.class_accuracy[2:]).all()
    assert m.miou == pytest.approx(5 / 12)
    assert m.mean_class_accuracy == pytest.approx(7 / 12)
    # Class 3 predicted but absent from GT: IoU 0 counts in mIoU, accuracy stays undefined.
    cm.update(np.array([3]), np.array([0]))
    m = cm.compute()
    assert m.class_iou[3] == 0.0 and np.isnan(m.class_accuracy[3])
    iou0 = 1 / (3 + 2 - 1)
    assert m.miou == pytest.approx((iou0 + 1 / 2 + 0.0) / 3)
    assert m.mean_class_accuracy == pytest.approx((1 / 3 + 2 / 3) / 2)


def test_ignore_labels_in_prediction_count_as_wrong():
    cm = ConfusionMatrix(2, ignore_labels=(255, -1))
    cm.update(np.array([0, 255, -1, 1]), np.array([0, 0, 1, 1]))
    np.testing.assert_array_equal(cm.matrix, [[1, 0], [0, 1]])
    np.testing.assert_array_equal(cm.unpredicted, [1, 1])
    m = cm.compute()
    assert m.total_accuracy == pytest.approx(0.5)
    np.testing.assert_allclose(m.class_iou, [0.5, 0.5])
    # Ignored ground truth removes the pixel whatever was predicted.
    cm2 = ConfusionMatrix(2, ignore_labels=255)
    cm2.update(np.array([0, 1]), np.array([255, 255]))
    assert cm2.num_pixels == 0
    with pytest.raises(ValueError, match="no valid pixels"):
        cm2.compute()


def test_torch_inputs_and_bad_inputs():
    cm = ConfusionMatrix(2)
    cm.update(torch.from_numpy(PRED), torch.from_numpy(GT))
    np.testing.assert_array_equal(cm.matrix, [[1, 1], [1, 2]])
    with pytest.raises(ValueError, match="shape"):
        cm.update(PRED[:1], GT)
    with pytest.raises(ValueError, match="outside"):
        cm.update(np.array([2]), np.array([0]))
    with pytest.raises(ValueError, match="outside"):
        cm.update(np.array([0]), np.array([7]))
    with pytest.raises(ValueError, match="integers"):
        cm.update(np.array([0.5]), np.array([0]))
    with pytest.raises(ValueError, match="overlap"):
        ConfusionMatrix(3, ignore_labels=2)
    with pytest.raises(ValueError):
        metrics_from_confusion(np.zeros((2, 3)))
