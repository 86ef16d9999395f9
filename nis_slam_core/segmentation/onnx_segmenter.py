"""2-D semantic segmentation with an ONNX model on onnxruntime."""

from __future__ import annotations

import logging
import math
from pathlib import Path

import numpy as np
import onnxruntime as ort

from .config import IMAGENET_MEAN, IMAGENET_STD, SegmenterConfig
from .errors import ClassCountError, ModelLoadError, ModelOutputError
from .label_map import LabelMap, label_map_from_names
from .metadata import parse_metadata
from .postprocess import (
    labels_and_confidence,
    logits_probabilities,
    map_classes,
    mask2former_probabilities,
    resize_probabilities,
)
from .preprocess import check_image, preprocess
from .result import SegmentationResult

log = logging.getLogger(__name__)


def _static(dim: object) -> int | None:
    return dim if isinstance(dim, int) and dim > 0 else None


class OnnxSegmenter:
    """Runs a segmentation model and returns per-pixel probabilities, labels and confidence.

    Accepts two output conventions (``output_format`` "auto" tells them apart by rank):
    Mask2Former's class logits [B, Q, C+1] + mask logits [B, Q, h, w], or per-pixel logits
    [B, C, H, W]. The one input is [B, 3, H, W] float32, normalised RGB.
    """

    def __init__(
        self,
        model_path: str | Path,
        label_map: LabelMap | None = None,
        config: SegmenterConfig | None = None,
    ) -> None:
        self.config = cfg = config if config is not None else SegmenterConfig()
        self.model_path = path = Path(model_path)
        if cfg.num_threads < 1 or cfg.size_divisor < 1 or cfg.probabilities_downsample < 1:
            raise ValueError(f"num_threads, size_divisor and probabilities_downsample must be >= 1: {cfg}")
        if not path.is_file():
            raise ModelLoadError(f"ONNX model file not found: {path}")
        self.session = self._open(path, cfg)
        meta = parse_metadata(self.session.get_modelmeta().custom_metadata_map, str(path))
        self.mean = cfg.mean or meta.mean or IMAGENET_MEAN
        self.std = cfg.std or meta.std or IMAGENET_STD
        if min(self.std) <= 0:
            raise ValueError(f"std must be positive, got {self.std}")
        self._input_name, self._static_size = self._check_input(path)
        self._default_size = meta.input_size
        self.output_format, self._outputs, model_classes = self._check_outputs(
            path, cfg.output_format or meta.output_format or "auto"
        )
        if label_map is None and meta.class_names is not None:
            label_map = label_map_from_names(meta.class_names)
        self.label_map = label_map
        self._matrix = None if label_map is None else label_map.mapping_matrix()
        self.n_model_classes = model_classes
        if model_classes is not None:
            self._check_class_count(model_classes)

    # --- loading --------------------------------------------------------------------------
    @staticmethod
    def _open(path: Path, cfg: SegmenterConfig) -> ort.InferenceSession:
        available = ort.get_available_providers()
        providers = [p for p in cfg.providers if p in available]
        dropped = [p for p in cfg.providers if p not in available]
        if dropped:
            log.warning("onnxruntime providers %s not available here (have %s)", dropped, available)
        if not providers:
            raise ModelLoadError(f"{path}: none of the providers {list(cfg.providers)} is available ({available})")
        opts = ort.SessionOptions()
        opts.intra_op_num_threads = cfg.num_threads
        opts.inter_op_num_threads = 1
        opts.execution_mode = ort.ExecutionMode.ORT_SEQUENTIAL
        opts.graph_optimization_level = ort.GraphOptimizationLevel.ORT_ENABLE_ALL
        opts.add_session_config_entry("session.intra_op.allow_spinning", "1" if cfg.allow_spinning else "0")
        try:
            return ort.InferenceSession(str(path), sess_options=opts, providers=providers)
        except Exception as exc:  # onnxruntime raises its own pybind exception types
            raise ModelLoadError(f"cannot load ONNX model {path}: {exc}") from exc

    def _check_input(self, path: Path) -> tuple[str, tuple[int, int] | None]:
        inputs = self.session.get_inputs()
        if len(inputs) != 1 or len(inputs[0].shape) != 4 or inputs[0].type != "tensor(float)":
            got = [(i.name, i.shape, i.type) for i in inputs]
            raise ModelLoadError(f"{path}: expected one float input [B, 3, H, W], got {got}")
        shape = inputs[0].shape
        if _static(shape[1]) not in (None, 3):
            raise ModelLoadError(f"{path}: input {inputs[0].name} has {shape[1]} channels, expected 3 (RGB)")
        h, w = _static(shape[2]), _static(shape[3])
        static = (h, w) if h is not None and w is not None else None
        cfg = self.config
        if static is not None and cfg.input_height is not None and cfg.input_width is not None:
            if (cfg.input_height, cfg.input_width) != static:
                raise ModelLoadError(
                    f"{path}: model input is fixed at {static[0]}x{static[1]} (HxW) but the config asks "
                    f"for {cfg.input_height}x{cfg.input_width}"
                )
        return inputs[0].name, static

    def _check_outputs(self, path: Path, fmt: str) -> tuple[str, list[str], int | None]:
        outs = self.session.get_outputs()
        ranks = [len(o.shape) for o in outs]
        if fmt == "auto":
            fmt = "mask2former" if sorted(ranks[:2]) == [3, 4] and len(outs) >= 2 else "logits"
        if fmt == "mask2former":
            if len(outs) < 2 or sorted(ranks[:2]) != [3, 4]:
                raise ModelLoadError(
                    f"{path}: Mask2Former format needs outputs [B, Q, C+1] and [B, Q, h, w], got "
                    f"{[(o.name, o.shape) for o in outs]}"
                )
            cls, msk = (outs[0], outs[1]) if ranks[0] == 3 else (outs[1], outs[0])
            c = _static(cls.shape[2])
            return fmt, [cls.name, msk.name], None if c is None else c - 1
        if len(outs) != 1 or ranks[0] != 4:
            raise ModelLoadError(
                f"{path}: per-pixel logits format needs one output [B, C, H, W], got "
                f"{[(o.name, o.shape) for o in outs]}"
            )
        return fmt, [outs[0].name], _static(outs[0].shape[1])

    def _check_class_count(self, n: int) -> None:
        if self.label_map is not None and n != self.label_map.n_model_classes:
            raise ClassCountError(
                f"{self.model_path}: model outputs {n} classes but the label map has "
                f"{self.label_map.n_model_classes} model classes {list(self.label_map.model_names or self.label_map.names)}"
            )

    def _first_run_class_count(self, n: int) -> None:
        """Check a class count the file's shapes left symbolic, once it is known."""
        if self.n_model_classes is None:
            self._check_class_count(n)
            self.n_model_classes = n

    # --- inference ------------------------------------------------------------------------
    @property
    def providers(self) -> list[str]:
        """Execution providers the session actually uses."""
        return self.session.get_providers()

    def input_size(self, image_size: tuple[int, int]) -> tuple[int, int]:
        """Network input (h, w) for an image of ``image_size`` (H, W).

        A fixed-size model's own size; else the config's; else the size the model file's
        metadata names; else the image size rounded up to ``size_divisor``.
        """
        if self._static_size is not None:
            return self._static_size
        cfg, d = self.config, self.config.size_divisor
        if cfg.input_height is None and cfg.input_width is None and self._default_size is not None:
            return self._default_size
        h = cfg.input_height or int(math.ceil(image_size[0] / d) * d)
        w = cfg.input_width or int(math.ceil(image_size[1] / d) * d)
        return h, w

    def model_probabilities(self, image: np.ndarray) -> np.ndarray:
        """[H, W, 3] uint8 RGB -> [C, h, w] float32 probabilities at the model's output size.

        C is the SLAM's class count where the label map maps model classes onto SLAM classes.
        """
        image = check_image(image)
        x = preprocess(image, self.input_size(image.shape[:2]), self.mean, self.std)
        outputs = self.session.run(self._outputs, {self._input_name: x})
        if self.output_format == "mask2former":
            cls, msk = outputs
            if cls.ndim != 3 or msk.ndim != 4 or cls.shape[0] != 1:
                raise ModelOutputError(
                    f"{self.model_path}: outputs {cls.shape}, {msk.shape}; expected [1, Q, C+1], [1, Q, h, w]"
                )
            self._first_run_class_count(cls.shape[2] - 1)
            probs = mask2former_probabilities(cls[0], msk[0])
        else:
            (logits,) = outputs
            if logits.ndim != 4 or logits.shape[0] != 1:
                raise ModelOutputError(f"{self.model_path}: output {logits.shape}; expected [1, C, H, W]")
            self._first_run_class_count(logits.shape[1])
            probs = logits_probabilities(logits[0])
        if not np.isfinite(probs).all():
            raise ModelOutputError(f"{self.model_path}: model produced non-finite values")
        return probs if self._matrix is None else map_classes(probs, self._matrix)

    def segment(self, image: np.ndarray, probabilities_size: tuple[int, int] | None = None) -> SegmentationResult:
        """[H, W, 3] uint8 RGB -> :class:`SegmentationResult` at the image's resolution; the
        probabilities at ``probabilities_size`` (h, w) or 1 / ``probabilities_downsample`` of it."""
        image = check_image(image)
        size = image.shape[:2]
        probs = self.model_probabilities(image)
        labels, confidence = labels_and_confidence(probs, size)
        out = None
        if self.config.return_probabilities:
            d = self.config.probabilities_downsample
            target = probabilities_size or (max(1, size[0] // d), max(1, size[1] // d))
            out = resize_probabilities(probs, target)
        return SegmentationResult(labels=labels, confidence=confidence, probabilities=out)
