"""Pre-processing facts stored in an ONNX file's metadata (JSON strings, never pickles)."""

from __future__ import annotations

import json
from dataclasses import dataclass
from pathlib import Path

import onnx

from .errors import ModelLoadError

KEY_FORMAT = "nis_slam.output_format"
KEY_MEAN = "nis_slam.mean"
KEY_STD = "nis_slam.std"
KEY_CLASSES = "nis_slam.class_names"
KEY_INPUT_SIZE = "nis_slam.input_size"


@dataclass(frozen=True)
class ModelMetadata:
    """What a model file says about itself; None where it says nothing."""

    output_format: str | None = None  # "mask2former" or "logits"
    mean: tuple[float, float, float] | None = None
    std: tuple[float, float, float] | None = None
    class_names: tuple[str, ...] | None = None
    input_size: tuple[int, int] | None = None  # (h, w) to feed a model with dynamic H/W


def write_metadata(path: str | Path, meta: ModelMetadata) -> None:
    """Add ``meta`` to the metadata_props of the ONNX file at ``path`` (rewrites the file)."""
    model = onnx.load(str(path))
    values = {
        KEY_FORMAT: meta.output_format,
        KEY_MEAN: None if meta.mean is None else json.dumps(list(meta.mean)),
        KEY_STD: None if meta.std is None else json.dumps(list(meta.std)),
        KEY_CLASSES: None if meta.class_names is None else json.dumps(list(meta.class_names)),
        KEY_INPUT_SIZE: None if meta.input_size is None else json.dumps(list(meta.input_size)),
    }
    kept = [p for p in model.metadata_props if p.key not in values]
    del model.metadata_props[:]
    model.metadata_props.extend(kept)
    for key, value in values.items():
        if value is not None:
            model.metadata_props.add(key=key, value=value)
    onnx.save(model, str(path))


def _triple(raw: str, key: str, where: str) -> tuple[float, float, float]:
    try:
        value = json.loads(raw)
        ok = isinstance(value, list) and len(value) == 3 and all(isinstance(v, (int, float)) for v in value)
    except json.JSONDecodeError:
        ok = False
    if not ok:
        raise ModelLoadError(f"{where}: metadata {key} must be a JSON list of 3 numbers, got {raw!r}")
    return (float(value[0]), float(value[1]), float(value[2]))


def parse_metadata(props: dict[str, str], where: str) -> ModelMetadata:
    """Read :class:`ModelMetadata` from an onnxruntime ``custom_metadata_map``."""
    fmt = props.get(KEY_FORMAT)
    if fmt is not None and fmt not in ("mask2former", "logits"):
        raise ModelLoadError(f"{where}: metadata {KEY_FORMAT}={fmt!r} is not mask2former/logits")
    names = None
    if KEY_CLASSES in props:
        try:
            names = json.loads(props[KEY_CLASSES])
        except json.JSONDecodeError as exc:
            raise ModelLoadError(f"{where}: metadata {KEY_CLASSES} is not JSON: {exc}") from exc
        if not isinstance(names, list) or not all(isinstance(n, str) for n in names):
            raise ModelLoadError(f"{where}: metadata {KEY_CLASSES} must be a list of strings")
        names = tuple(names)
    size = None
    if KEY_INPUT_SIZE in props:
        try:
            size = json.loads(props[KEY_INPUT_SIZE])
        except json.JSONDecodeError:
            size = None
        if not (isinstance(size, list) and len(size) == 2 and all(isinstance(v, int) and v > 0 for v in size)):
            raise ModelLoadError(f"{where}: metadata {KEY_INPUT_SIZE} must be a JSON list [h, w] of positive ints")
        size = (size[0], size[1])
    return ModelMetadata(
        output_format=fmt,
        mean=_triple(props[KEY_MEAN], KEY_MEAN, where) if KEY_MEAN in props else None,
        std=_triple(props[KEY_STD], KEY_STD, where) if KEY_STD in props else None,
        class_names=names,
        input_size=size,
    )
