"""The project's TinyMask2Former: shapes, loss, a few training steps, ONNX export."""

import numpy as np
import torch

from nis_slam_core.segmentation import OnnxSegmenter, SegmenterConfig, preprocess
from nis_slam_core.segmentation.model import TinyMask2Former, TinyMask2FormerConfig
from nis_slam_core.segmentation.postprocess import mask2former_probabilities
from nis_slam_core.segmentation.training import (
    TrainConfig,
    augment,
    class_weights,
    frame_sampling_weights,
    export_tiny_mask2former,
    mask_targets,
    semantic_probabilities,
    set_loss,
    train,
)

SMALL = TinyMask2FormerConfig(n_classes=3, channels=(8, 8, 16, 16), dim=16, n_queries=4, n_layers=2, n_heads=2, ffn_dim=16)


def toy_frames(n=6, h=64, w=64, seed=0):
    """Flat-coloured rectangles: class c has colour COLORS[c]."""
    rng = np.random.default_rng(seed)
    colors = np.array([[200, 30, 30], [30, 200, 30], [30, 30, 200]], np.uint8)
    labels = np.zeros((n, h, w), np.uint8)
    for i in range(n):
        for c in (1, 2):
            y, x = rng.integers(0, h - 24, 2)
            labels[i, y : y + 24, x : x + 24] = c
    labels[:, 0] = 255
    return colors[np.minimum(labels, 2)], labels


def test_shapes_and_no_multihead_attention():
    torch.manual_seed(0)
    m = TinyMask2Former(SMALL).eval()
    assert not any(isinstance(x, torch.nn.MultiheadAttention) for x in m.modules())
    with torch.no_grad():
        preds = m.forward_all(torch.zeros(2, 3, 64, 96))
    assert len(preds) == SMALL.n_layers + 1
    cls, masks = preds[-1]
    assert cls.shape == (2, 4, 4) and masks.shape == (2, 4, 16, 24)


def test_semantic_probabilities_match_numpy_postprocess():
    g = torch.Generator().manual_seed(0)
    cls, masks = torch.randn(1, 5, 4, generator=g), torch.randn(1, 5, 6, 7, generator=g)
    ref = mask2former_probabilities(cls[0].numpy(), masks[0].numpy())
    np.testing.assert_allclose(semantic_probabilities(cls, masks)[0].numpy(), ref, atol=1e-6)


def test_mask_targets_area_fractions():
    labels = torch.tensor([[[0, 1, 255, 255], [0, 1, 255, 255]]], dtype=torch.uint8)
    frac, valid = mask_targets(labels, 2, (1, 2))
    assert frac[0, :, 0].tolist() == [[0.5, 0.0], [0.5, 0.0]] and valid[0].tolist() == [[1.0, 0.0]]


def test_matched_loss_prefers_the_right_answer():
    labels = torch.zeros(1, 8, 8, dtype=torch.uint8)
    labels[0, :, 4:] = 2
    frac, valid = mask_targets(labels, 3, (8, 8))
    good_cls = torch.full((1, 3, 4), -10.0)
    good_cls[0, 0, 0] = good_cls[0, 1, 2] = good_cls[0, 2, 3] = 10.0  # q0 class 0, q1 class 2, q2 none
    masks = torch.full((1, 3, 8, 8), -10.0)
    masks[0, 0, :, :4] = masks[0, 1, :, 4:] = 10.0
    cfg = TrainConfig()
    good = set_loss(good_cls, masks, frac, valid, cfg)
    swapped = set_loss(good_cls, masks.flip(-1), frac, valid, cfg)  # masks on the wrong halves
    assert good < 0.05 < swapped


def test_class_weights_and_rare_frame_sampling():
    labels = np.zeros((3, 4, 4), np.uint8)
    labels[:, :, 2:] = 1
    labels[2, 0, 0] = 2  # class 2: 1 pixel in 1 frame
    labels[1, 0, 0] = 255
    w = class_weights(labels, 4, 1.0).numpy()
    counts = np.array([22, 24, 1])  # 3 x 8 left-half pixels less one void and one class-2 pixel
    np.testing.assert_allclose(w[:3], np.median(counts) / counts, rtol=1e-6)
    assert w[3] == w.max()  # absent class
    assert class_weights(labels, 4, 0.0).tolist() == [1.0] * 4
    p = frame_sampling_weights(labels, 4, 0.5)
    assert abs(p.sum() - 1) < 1e-12
    assert p[2] > p[0] and p[0] == p[1]


def test_augment_keeps_shapes_and_labels():
    images, labels = toy_frames(1)
    img, lab = augment(images[0], labels[0], np.random.default_rng(0), (32, 48))
    assert img.shape == (32, 48, 3) and img.dtype == np.uint8 and lab.shape == (32, 48) and lab.dtype == np.uint8
    assert set(np.unique(lab)) <= {0, 1, 2, 255}


def test_few_steps_lower_the_loss_and_export_runs(tmp_path):
    torch.set_num_threads(1)
    torch.manual_seed(0)
    images, labels = toy_frames()
    m = TinyMask2Former(SMALL)
    res = train(m, images, labels, TrainConfig(steps=30, batch_size=4, lr=5e-3, warmup_steps=5, log_every=10, crop=(48, 48)))
    assert res.steps == 30 and res.history[-1][0] == 30
    assert res.history[-1][2] < res.history[0][2]
    path = export_tiny_mask2former(m, tmp_path / "tiny.onnx", ("a", "b", "c"), (64, 64))
    seg = OnnxSegmenter(path, config=SegmenterConfig(num_threads=1))
    assert seg.label_map.names == ("a", "b", "c") and seg.input_size((480, 640)) == (64, 64)
    x = torch.from_numpy(preprocess(images[0], (96, 64), seg.mean, seg.std))
    with torch.no_grad():
        ref_c, ref_m = m(x)
    got_c, got_m = seg.session.run(None, {"pixel_values": x.numpy()})  # another size than exported
    np.testing.assert_allclose(got_c, ref_c.numpy(), atol=1e-4)
    np.testing.assert_allclose(got_m, ref_m.numpy(), atol=1e-4)
    assert seg.segment(images[0]).labels.shape == (64, 64)


def test_training_is_deterministic_without_budgets():
    """No time budget by default: the same seed gives the same weights (the shipped model can be rerun)."""
    torch.set_num_threads(1)
    images, labels = toy_frames()
    cfg = TrainConfig(steps=4, batch_size=2, warmup_steps=2, crop=(32, 32))
    assert cfg.cpu_budget_s is None and cfg.wall_budget_s is None
    weights = []
    for _ in range(2):
        torch.manual_seed(0)
        m = TinyMask2Former(SMALL)
        assert train(m, images, labels, cfg).steps == 4
        weights.append(m.state_dict())
    assert all(torch.equal(weights[0][k], weights[1][k]) for k in weights[0])
