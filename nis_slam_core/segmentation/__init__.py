"""2-D semantic segmentation: ONNX inference and the project's own small model.

``OnnxSegmenter(model_path, label_map, SegmenterConfig(...)).segment(rgb)`` turns an
[H, W, 3] uint8 RGB image into a :class:`SegmentationResult` (labels, confidence,
probabilities). Torch-side code (the project's model, training, exporters) lives in
submodules that are imported on demand so inference needs only onnxruntime and numpy.
"""

from .config import IMAGENET_MEAN, IMAGENET_STD, SegmenterConfig
from .errors import (
    ClassCountError,
    InputLayoutError,
    LabelMapError,
    ModelLoadError,
    ModelOutputError,
    SegmentationError,
)
from .label_map import LabelMap, default_palette, label_map_from_names, load_label_map, save_label_map
from .metadata import ModelMetadata, write_metadata
from .onnx_segmenter import OnnxSegmenter
from .postprocess import (
    labels_and_confidence,
    logits_probabilities,
    mask2former_probabilities,
    resize_probabilities,
)
from .preprocess import check_image, preprocess
from .result import SegmentationResult

__all__ = [
    "IMAGENET_MEAN",
    "IMAGENET_STD",
    "ClassCountError",
    "InputLayoutError",
    "LabelMap",
    "LabelMapError",
    "ModelLoadError",
    "ModelMetadata",
    "ModelOutputError",
    "OnnxSegmenter",
    "SegmentationError",
    "SegmentationResult",
    "SegmenterConfig",
    "check_image",
    "default_palette",
    "label_map_from_names",
    "labels_and_confidence",
    "load_label_map",
    "logits_probabilities",
    "mask2former_probabilities",
    "preprocess",
    "resize_probabilities",
    "save_label_map",
    "write_metadata",
]
