"""OnnxSegmenter on real onnxruntime sessions of tiny models exported here."""

import math

import numpy as np
import pytest
import torch

from nis_slam_core.segmentation import (
    LabelMap,
    ModelMetadata,
    OnnxSegmenter,
    SegmenterConfig,
    label_map_from_names,
    preprocess,
    write_metadata,
)

from .conftest import ConstantMask2Former, PixelLogits, export

LN2, LN3 = math.log(2.0), math.log(3.0)


@pytest.fixture(scope="module")
def m2f_path(onnx_dir):
    cls = torch.tensor([[LN2, 0.0, 0.0], [0.0, LN3, 0.0]])
    masks = torch.tensor([[[0.0, LN3]], [[LN3, -LN3]]])
    return export(ConstantMask2Former(cls, masks), onnx_dir / "m2f.onnx", (16, 16), ["class_logits", "mask_logits"])


@pytest.fixture(scope="module")
def logits_path(onnx_dir):
    return export(PixelLogits(4), onnx_dir / "logits.onnx", (32, 32), ["logits"], dynamic=True)


def test_mask2former_session_hand_computed(m2f_path):
    seg = OnnxSegmenter(m2f_path, label_map_from_names(["a", "b"]))
    assert seg.output_format == "mask2former" and seg.n_model_classes == 2
    res = seg.segment(np.zeros((1, 2, 3), np.uint8))  # image size == mask size: no resampling
    assert res.labels.shape == (1, 2) and res.labels.dtype == np.uint16
    assert res.labels.tolist() == [[1, 0]]
    np.testing.assert_allclose(res.confidence, [[0.575 / 0.975, 0.425 / 0.7625]], rtol=1e-5)
    np.testing.assert_allclose(res.probabilities[..., 0], [[0.4 / 0.975, 0.425 / 0.7625]], rtol=1e-5)


def test_mask2former_resized_to_image_bilinearly(m2f_path):
    seg = OnnxSegmenter(m2f_path)
    low = seg.model_probabilities(np.zeros((8, 8, 3), np.uint8))
    res = seg.segment(np.zeros((6, 10, 3), np.uint8))
    ref = torch.nn.functional.interpolate(torch.from_numpy(low)[None], size=(6, 10), mode="bilinear", align_corners=False)
    np.testing.assert_allclose(res.probabilities, ref[0].permute(1, 2, 0).numpy(), atol=1e-5)
    assert res.confidence.dtype == np.float32 and (res.confidence <= 1).all() and (res.confidence >= 0.5).all()
    np.testing.assert_array_equal(res.labels, res.probabilities.argmax(-1))


def test_logits_session_matches_torch_dynamic_size(logits_path):
    seg = OnnxSegmenter(logits_path, config=SegmenterConfig(num_threads=1, mean=(0.5, 0.5, 0.5), std=(0.25, 0.25, 0.25)))
    assert seg.output_format == "logits"
    rng = np.random.default_rng(0)
    img = rng.integers(0, 256, (50, 70, 3), dtype=np.uint8)
    assert seg.input_size((50, 70)) == (64, 96)
    res = seg.segment(img)
    assert res.probabilities.shape == (50, 70, 4)
    x = preprocess(img, (64, 96), (0.5, 0.5, 0.5), (0.25, 0.25, 0.25))
    # the preprocessing is (rgb / 255 - mean) / std after a bilinear resize
    assert abs(float(x.max()) - (1.0 - 0.5) / 0.25) < 1e-3 + 4 * (1 - img.max() / 255)
    with torch.no_grad():
        p = torch.softmax(PixelLogits(4)(torch.from_numpy(x)), dim=1)
        ref = torch.nn.functional.interpolate(p, size=(50, 70), mode="bilinear", align_corners=False)[0]
    np.testing.assert_allclose(res.probabilities, ref.permute(1, 2, 0).numpy(), atol=1e-4)
    assert (res.labels == res.probabilities.argmax(-1)).mean() > 0.999


def test_probabilities_downsampled_or_omitted(logits_path):
    img = np.full((48, 64, 3), 100, np.uint8)
    res = OnnxSegmenter(logits_path, config=SegmenterConfig(probabilities_downsample=4)).segment(img)
    assert res.labels.shape == (48, 64) and res.probabilities.shape == (12, 16, 4)
    np.testing.assert_allclose(res.probabilities.sum(-1), 1.0, atol=1e-5)
    res = OnnxSegmenter(logits_path, config=SegmenterConfig(return_probabilities=False)).segment(img)
    assert res.probabilities is None and res.confidence.shape == (48, 64)


def test_model_classes_mapped_onto_slam_classes(logits_path):
    lm = LabelMap(
        names=("floor", "wall"),
        colors=np.array([[1, 2, 3], [4, 5, 6]], np.uint8),
        model_names=("rug", "tiles", "brick", "plaster"),
        model_to_slam=np.array([0, 0, 1, 1]),
    )
    img = np.random.default_rng(1).integers(0, 256, (32, 32, 3), dtype=np.uint8)
    full = OnnxSegmenter(logits_path).segment(img).probabilities
    mapped = OnnxSegmenter(logits_path, lm).segment(img).probabilities
    np.testing.assert_allclose(mapped[..., 0], full[..., 0] + full[..., 1], atol=1e-5)
    np.testing.assert_allclose(mapped[..., 1], full[..., 2] + full[..., 3], atol=1e-5)


def test_metadata_sets_normalisation_and_classes(onnx_dir):
    path = export(PixelLogits(3), onnx_dir / "meta.onnx", (16, 16), ["logits"])
    write_metadata(path, ModelMetadata("logits", (0.1, 0.2, 0.3), (0.5, 0.5, 0.5), ("x", "y", "z")))
    seg = OnnxSegmenter(path)
    assert seg.mean == (0.1, 0.2, 0.3) and seg.std == (0.5, 0.5, 0.5)
    assert seg.label_map.names == ("x", "y", "z") and seg.input_size((100, 100)) == (16, 16)
    assert OnnxSegmenter(path, config=SegmenterConfig(mean=(0.0, 0.0, 0.0))).mean == (0.0, 0.0, 0.0)


def test_metadata_input_size_for_dynamic_model(logits_path, tmp_path):
    path = tmp_path / "sized.onnx"
    path.write_bytes(logits_path.read_bytes())
    write_metadata(path, ModelMetadata(input_size=(64, 96)))
    assert OnnxSegmenter(path).input_size((480, 640)) == (64, 96)
    cfg = SegmenterConfig(input_height=32, input_width=32)
    assert OnnxSegmenter(path, config=cfg).input_size((480, 640)) == (32, 32)
    assert OnnxSegmenter(path).segment(np.zeros((48, 64, 3), np.uint8)).labels.shape == (48, 64)


def test_threads_and_provider_fallback(logits_path):
    seg = OnnxSegmenter(logits_path, config=SegmenterConfig(num_threads=1, providers=("CUDAExecutionProvider", "CPUExecutionProvider")))
    opts = seg.session.get_session_options()
    assert opts.intra_op_num_threads == 1
    assert opts.get_session_config_entry("session.intra_op.allow_spinning") == "0"
    assert "CPUExecutionProvider" in seg.providers
