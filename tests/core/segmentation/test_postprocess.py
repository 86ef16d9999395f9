"""Post-processing against hand-computed numbers."""

import math

import numpy as np
import torch

from nis_slam_core.segmentation.postprocess import (
    labels_and_confidence,
    logits_probabilities,
    map_classes,
    mask2former_probabilities,
    resize_probabilities,
)

LN2, LN3 = math.log(2.0), math.log(3.0)
# Q = 2 queries, C = 2 classes + no-object; masks 1 x 2 (pixels A, B).
CLASS_LOGITS = np.array([[LN2, 0.0, 0.0], [0.0, LN3, 0.0]], np.float32)
MASK_LOGITS = np.array([[[0.0, LN3]], [[LN3, -LN3]]], np.float32)


def test_mask2former_hand_computed():
    # softmax rows: q0 = [.5, .25, .25] -> [.5, .25]; q1 = [.2, .6, .2] -> [.2, .6]
    # pixel A: sigmoid(q0)=.5, sigmoid(q1)=.75 -> c0 = .25+.15 = .4, c1 = .125+.45 = .575
    # pixel B: sigmoid(q0)=.75, sigmoid(q1)=.25 -> c0 = .375+.05 = .425, c1 = .1875+.15 = .3375
    p = mask2former_probabilities(CLASS_LOGITS, MASK_LOGITS)
    expected = np.array([[[0.4 / 0.975, 0.425 / 0.7625]], [[0.575 / 0.975, 0.3375 / 0.7625]]])
    assert p.shape == (2, 1, 2) and p.dtype == np.float32
    np.testing.assert_allclose(p, expected, rtol=1e-6)
    labels, conf = labels_and_confidence(p, (1, 2))
    assert labels.dtype == np.uint16 and labels.tolist() == [[1, 0]]
    np.testing.assert_allclose(conf, [[0.575 / 0.975, 0.425 / 0.7625]], rtol=1e-6)


def test_mask2former_all_masks_off_is_uniform_not_nan():
    p = mask2former_probabilities(CLASS_LOGITS, np.full((2, 1, 2), -1e4, np.float32))
    assert np.isfinite(p).all()
    np.testing.assert_allclose(p, 0.5)


def test_logits_softmax_hand_computed():
    logits = np.array([[[0.0]], [[LN3]]], np.float32)  # softmax -> [.25, .75]
    np.testing.assert_allclose(logits_probabilities(logits)[:, 0, 0], [0.25, 0.75], rtol=1e-6)


def test_resize_matches_torch_bilinear_and_keeps_sum():
    rng = np.random.default_rng(0)
    p = rng.random((5, 6, 7)).astype(np.float32)
    p /= p.sum(0, keepdims=True)
    out = resize_probabilities(p, (24, 28))
    ref = torch.nn.functional.interpolate(torch.from_numpy(p)[None], size=(24, 28), mode="bilinear", align_corners=False)
    np.testing.assert_allclose(out, ref[0].permute(1, 2, 0).numpy(), atol=1e-5)
    np.testing.assert_allclose(out.sum(-1), 1.0, atol=1e-5)


def test_labels_and_confidence_equal_argmax_of_resized():
    rng = np.random.default_rng(1)
    p = rng.random((7, 6, 8)).astype(np.float32)
    p /= p.sum(0, keepdims=True)
    labels, conf = labels_and_confidence(p, (45, 61))
    full = resize_probabilities(p, (45, 61))
    assert (labels == full.argmax(-1)).mean() > 0.999
    np.testing.assert_allclose(conf, full.max(-1), atol=1e-6)
    tie = np.full((3, 2, 2), 1 / 3, np.float32)
    assert labels_and_confidence(tie, (2, 2))[0].tolist() == [[0, 0], [0, 0]]


def test_resize_single_channel_and_many_channels():
    assert resize_probabilities(np.ones((1, 3, 3), np.float32), (6, 6)).shape == (6, 6, 1)
    many = np.full((600, 2, 2), 1 / 600, np.float32)
    out = resize_probabilities(many, (4, 4))
    assert out.shape == (4, 4, 600)
    np.testing.assert_allclose(out.sum(-1), 1.0, atol=1e-4)


def test_map_classes_sums_columns():
    p = np.array([[[0.2]], [[0.3]], [[0.5]]], np.float32)
    m = np.array([[1, 0], [1, 0], [0, 1]], np.float32)
    np.testing.assert_allclose(map_classes(p, m)[:, 0, 0], [0.5, 0.5])
