"""Bad models, bad images, bad label maps: clear exceptions naming the file or shape."""

import numpy as np
import pytest
import torch

from nis_slam_core.segmentation import (
    ClassCountError,
    InputLayoutError,
    LabelMapError,
    ModelLoadError,
    ModelOutputError,
    OnnxSegmenter,
    SegmentationError,
    SegmenterConfig,
    label_map_from_names,
    load_label_map,
)

from .conftest import PixelLogits, export, opaque_class_count_model


@pytest.fixture(scope="module")
def model(onnx_dir):
    return export(PixelLogits(3), onnx_dir / "err.onnx", (16, 16), ["logits"])


def test_missing_and_corrupt_model_files(tmp_path):
    with pytest.raises(ModelLoadError, match="not found: .*nope.onnx"):
        OnnxSegmenter(tmp_path / "nope.onnx")
    bad = tmp_path / "corrupt.onnx"
    bad.write_bytes(b"\x08\x07not a protobuf" * 10)
    with pytest.raises(ModelLoadError, match="corrupt.onnx"):
        OnnxSegmenter(bad)
    with pytest.raises(SegmentationError):  # the base class catches all of them
        OnnxSegmenter(tmp_path)


def test_unsupported_model_io(onnx_dir):
    class TwoD(torch.nn.Module):
        def forward(self, x):
            return x.mean(dim=(2, 3))

    path = export(TwoD(), onnx_dir / "twod.onnx", (8, 8), ["y"])
    with pytest.raises(ModelLoadError, match=r"twod.onnx.*per-pixel logits format"):
        OnnxSegmenter(path)


def test_no_available_provider(model):
    with pytest.raises(ModelLoadError, match="none of the providers"):
        OnnxSegmenter(model, config=SegmenterConfig(providers=("NoSuchExecutionProvider",)))


def test_static_size_conflicts_with_config(model):
    with pytest.raises(ModelLoadError, match="fixed at 16x16.*32x32"):
        OnnxSegmenter(model, config=SegmenterConfig(input_height=32, input_width=32))


@pytest.mark.parametrize(
    ("image", "match"),
    [
        (np.zeros((16, 16), np.uint8), r"\(16, 16\) \(grayscale"),
        (np.zeros((3, 16, 20), np.uint8), r"\(3, 16, 20\) \(looks like CHW"),
        (np.zeros((16, 16, 4), np.uint8), r"RGBA"),
        (np.zeros((16, 16, 3), np.float32), r"uint8.*float32"),
        (np.zeros((0, 16, 3), np.uint8), r"empty"),
        (np.zeros((1, 16, 16, 3), np.uint8), r"4-D"),
        ([[1, 2, 3]], r"got list"),
    ],
)
def test_bad_image_layouts(model, image, match):
    with pytest.raises(InputLayoutError, match=match):
        OnnxSegmenter(model).segment(image)


def test_class_count_mismatch(model):
    with pytest.raises(ClassCountError, match=r"err.onnx: model outputs 3 classes but the label map has 2"):
        OnnxSegmenter(model, label_map_from_names(["a", "b"]))


def test_class_count_mismatch_found_on_first_run(onnx_dir):
    path = opaque_class_count_model(onnx_dir / "dyn.onnx")
    seg = OnnxSegmenter(path, label_map_from_names(["a", "b", "c", "d"]))
    assert seg.n_model_classes is None
    with pytest.raises(ClassCountError, match="outputs 3 classes"):
        seg.segment(np.zeros((16, 16, 3), np.uint8))


def test_non_finite_output_is_an_error(onnx_dir):
    net = PixelLogits(2)
    with torch.no_grad():
        net.conv.bias[0] = float("nan")
    path = export(net, onnx_dir / "nan.onnx", (16, 16), ["logits"])
    with pytest.raises(ModelOutputError, match="non-finite"):
        OnnxSegmenter(path).segment(np.zeros((16, 16, 3), np.uint8))


@pytest.mark.parametrize(
    ("text", "match"),
    [
        ("classes: [", "not valid YAML"),
        ("- a\n- b\n", "expected a mapping"),
        ("classes: []\n", "non-empty list"),
        ("classes:\n  - name: a\n    color: [1, 2]\n", r"classes\[0\]: color"),
        ("classes:\n  - name: a\n    colour: [1, 2, 3]\n", "unknown keys"),
        ("classes:\n  - name: a\n  - name: a\n", "not unique"),
        ("classes:\n  - name: a\nmodel_classes:\n  - {name: x, slam_class: b}\n", "unknown SLAM class 'b'"),
        ("classes:\n  - name: a\nmodel_classes:\n  - {name: x}\n", r"model_classes\[0\]"),
    ],
)
def test_bad_label_maps(tmp_path, text, match):
    path = tmp_path / "labels.yaml"
    path.write_text(text)
    with pytest.raises(LabelMapError, match=match) as info:
        load_label_map(path)
    assert "labels.yaml" in str(info.value)


def test_missing_label_map(tmp_path):
    with pytest.raises(LabelMapError, match="not found"):
        load_label_map(tmp_path / "none.yaml")
