"""Export Hugging Face ``transformers`` Mask2Former (``Mask2FormerForUniversalSegmentation``)
to ONNX for :class:`~nis_slam_core.segmentation.OnnxSegmenter`.

What works on torch 2.13 / transformers 5.x / onnxruntime 1.32 (and why):
- the torch.export-based exporter (``dynamo=True``, opset 18) with **eager** attention. With
  the default SDPA attention, torch.export fails inside Swin's attention (an ``aten.view`` of
  the non-contiguous SDPA output). The legacy TorchScript exporter does export, but traces the
  deformable-attention reference grid (``torch.linspace``) in float64, so its ``GridSample``
  gets a double grid that onnxruntime has no kernel for.
- a fixed input size: the pixel decoder's multi-scale deformable attention uses the feature
  map sizes as Python ints, so one file serves one H x W (export one per resolution).

``transformers`` is imported lazily: inference never needs it.
"""

from __future__ import annotations

import json
import logging
import warnings
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import torch

from .config import IMAGENET_MEAN, IMAGENET_STD
from .label_map import label_map_from_names, save_label_map
from .metadata import ModelMetadata, write_metadata

log = logging.getLogger(__name__)


class Mask2FormerOnnxWrapper(torch.nn.Module):
    """pixel_values [1, 3, H, W] -> (class_logits [1, Q, C+1], mask_logits [1, Q, H/4, W/4])."""

    def __init__(self, model: torch.nn.Module) -> None:
        super().__init__()
        self.model = model

    def forward(self, pixel_values: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        out = self.model(pixel_values=pixel_values)
        return out.class_queries_logits, out.masks_queries_logits


@dataclass(frozen=True)
class ExportReport:
    """What :func:`export_mask2former` wrote and how closely onnxruntime matches torch."""

    onnx_path: Path
    labels_path: Path
    class_names: tuple[str, ...]
    max_abs_diff_class: float | None  # None when the check was skipped
    max_abs_diff_mask: float | None


def class_names_of(model: torch.nn.Module) -> tuple[str, ...]:
    """The model's class names in output order (``config.id2label``)."""
    id2label = {int(k): str(v) for k, v in model.config.id2label.items()}
    n = model.config.num_labels
    return tuple(id2label.get(i, f"class_{i}") for i in range(n))


def normalisation_of(name_or_dir: str) -> tuple[tuple[float, float, float], tuple[float, float, float]]:
    """(mean, std) in 0..1 units from the model's ``preprocessor_config.json``, else ImageNet's."""
    from transformers.utils import cached_file

    try:
        path = cached_file(name_or_dir, "preprocessor_config.json", _raise_exceptions_for_missing_entries=False)
    except OSError:
        path = None
    if path is None:
        log.info("%s: no preprocessor_config.json; using ImageNet mean/std", name_or_dir)
        return IMAGENET_MEAN, IMAGENET_STD
    cfg = json.loads(Path(path).read_text())
    if abs(float(cfg.get("rescale_factor", 1 / 255)) - 1 / 255) > 1e-9 or not cfg.get("do_normalize", True):
        raise ValueError(f"{path}: only rescale_factor 1/255 with normalisation is supported")
    mean = tuple(float(v) for v in cfg.get("image_mean", IMAGENET_MEAN))
    std = tuple(float(v) for v in cfg.get("image_std", IMAGENET_STD))
    return mean, std  # type: ignore[return-value]


def load_mask2former(name_or_dir: str) -> torch.nn.Module:
    """``Mask2FormerForUniversalSegmentation.from_pretrained`` (safetensors only), eval mode."""
    from transformers import Mask2FormerForUniversalSegmentation

    model = Mask2FormerForUniversalSegmentation.from_pretrained(
        name_or_dir, attn_implementation="eager", use_safetensors=True
    )
    return model.eval()


def export_mask2former(
    model: torch.nn.Module,
    out: str | Path,
    height: int,
    width: int,
    mean: tuple[float, float, float] = IMAGENET_MEAN,
    std: tuple[float, float, float] = IMAGENET_STD,
    labels_out: str | Path | None = None,
    opset: int = 18,
    check: bool = True,
    seed: int = 0,
) -> ExportReport:
    """Export ``model`` at a fixed [1, 3, height, width] input; write a label map beside it.

    The ONNX file carries the normalisation and class names as metadata. With ``check``, runs
    onnxruntime and torch on one seeded random input and reports the largest differences.
    """
    if height % 32 or width % 32:
        raise ValueError(f"height and width must be multiples of 32, got {height}x{width}")
    out = Path(out)
    labels_out = Path(labels_out) if labels_out is not None else out.with_suffix(".labels.yaml")
    model = model.eval()
    if hasattr(model, "set_attn_implementation"):
        model.set_attn_implementation("eager")
    wrapper = Mask2FormerOnnxWrapper(model).eval()
    x = torch.randn(1, 3, height, width, generator=torch.Generator().manual_seed(seed))
    out.parent.mkdir(parents=True, exist_ok=True)
    with warnings.catch_warnings(), torch.no_grad():
        warnings.simplefilter("ignore")
        torch.onnx.export(
            wrapper, (x,), str(out), input_names=["pixel_values"],
            output_names=["class_logits", "mask_logits"], opset_version=opset, dynamo=True, verbose=False,
            external_data=False,
        )
    names = class_names_of(model)
    write_metadata(out, ModelMetadata("mask2former", tuple(mean), tuple(std), names))
    save_label_map(label_map_from_names(names), labels_out)
    diff_c = diff_m = None
    if check:
        import onnxruntime as ort

        with torch.no_grad():
            ref_c, ref_m = wrapper(x)
        sess = ort.InferenceSession(str(out), providers=["CPUExecutionProvider"])
        got_c, got_m = sess.run(["class_logits", "mask_logits"], {"pixel_values": x.numpy()})
        diff_c = float(np.abs(got_c - ref_c.numpy()).max())
        diff_m = float(np.abs(got_m - ref_m.numpy()).max())
    return ExportReport(out, labels_out, names, diff_c, diff_m)
