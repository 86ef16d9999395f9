"""Typed settings of ONNX segmentation inference."""

from __future__ import annotations

from dataclasses import dataclass
from typing import Literal

IMAGENET_MEAN = (0.485, 0.456, 0.406)
IMAGENET_STD = (0.229, 0.224, 0.225)


@dataclass
class SegmenterConfig:
    """How :class:`~nis_slam_core.segmentation.OnnxSegmenter` runs a model.

    A value of None means "take it from the model file": its static input shape or its
    metadata (written by the project's exporters); failing that the defaults below.
    ``mean``/``std`` are per RGB channel in 0..1 units: ``x = (rgb / 255 - mean) / std``.
    """

    input_height: int | None = None  # pixels fed to the network (the image is resized)
    input_width: int | None = None
    mean: tuple[float, float, float] | None = None  # default IMAGENET_MEAN
    std: tuple[float, float, float] | None = None  # default IMAGENET_STD
    output_format: Literal["auto", "mask2former", "logits"] | None = None  # None = "auto"
    size_divisor: int = 32  # models with dynamic H/W: image size rounded up to a multiple
    num_threads: int = 2  # onnxruntime intra-op threads
    allow_spinning: bool = False  # busy-wait between ops: lower latency on idle cores, but
    # steals CPU from the tracking/mapping processes on a shared machine
    providers: tuple[str, ...] = ("CPUExecutionProvider",)  # e.g. ("CUDAExecutionProvider", "CPUExecutionProvider")
    return_probabilities: bool = True
    probabilities_downsample: int = 1  # probabilities at (H // d, W // d); labels stay HxW
