"""Shared helpers: tiny torch modules exported to real ONNX files for onnxruntime."""

from __future__ import annotations

import warnings
from pathlib import Path

import onnx
import pytest
import torch

torch.set_num_threads(1)


def export(module: torch.nn.Module, path: Path, size: tuple[int, int], output_names: list[str], dynamic: bool = False) -> Path:
    """Export ``module`` (one [1, 3, H, W] input) with the torch.export-based exporter."""
    x = torch.zeros(1, 3, *size)
    shapes = ({2: torch.export.Dim("h", min=8, max=1024), 3: torch.export.Dim("w", min=8, max=1024)},) if dynamic else None
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        torch.onnx.export(
            module.eval(), (x,), str(path), input_names=["pixel_values"], output_names=output_names,
            dynamo=True, dynamic_shapes=shapes, verbose=False, external_data=False,
        )
    return path


class ConstantMask2Former(torch.nn.Module):
    """Outputs fixed class logits [1, Q, C+1] and mask logits [1, Q, h, w], whatever the image."""

    def __init__(self, class_logits: torch.Tensor, mask_logits: torch.Tensor) -> None:
        super().__init__()
        self.cls = torch.nn.Parameter(class_logits[None].float())
        self.masks = torch.nn.Parameter(mask_logits[None].float())

    def forward(self, x: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        zero = x.mean() * 0.0
        return self.cls + zero, self.masks + zero


class PixelLogits(torch.nn.Module):
    """A seeded 3x3 conv: per-pixel logits [1, C, H, W] at the input resolution."""

    def __init__(self, n_classes: int, seed: int = 0) -> None:
        super().__init__()
        g = torch.Generator().manual_seed(seed)
        self.conv = torch.nn.Conv2d(3, n_classes, 3, padding=1)
        with torch.no_grad():
            self.conv.weight.copy_(torch.randn(self.conv.weight.shape, generator=g))
            self.conv.bias.copy_(torch.randn(self.conv.bias.shape, generator=g))

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        return self.conv(x)


def opaque_class_count_model(path: Path) -> Path:
    """An ONNX model whose per-pixel logits (the input itself, C = 3) have a channel count
    that only a run reveals: ``Tile(x, [1, ceil(sigmoid(max x)), 1, 1])``."""
    h = onnx.helper
    one = h.make_tensor("one", onnx.TensorProto.INT64, [1], [1])
    nodes = [
        h.make_node("ReduceMax", ["x"], ["m"], keepdims=1),
        h.make_node("Sigmoid", ["m"], ["s"]),
        h.make_node("Ceil", ["s"], ["c"]),
        h.make_node("Cast", ["c"], ["ci"], to=onnx.TensorProto.INT64),
        h.make_node("Reshape", ["ci", "one"], ["k"]),
        h.make_node("Concat", ["one", "k", "one", "one"], ["reps"], axis=0),
        h.make_node("Tile", ["x", "reps"], ["logits"]),
    ]
    graph = h.make_graph(
        nodes, "opaque",
        [h.make_tensor_value_info("x", onnx.TensorProto.FLOAT, [1, 3, 16, 16])],
        [h.make_tensor_value_info("logits", onnx.TensorProto.FLOAT, None)],
        initializer=[one],
    )
    onnx.save(h.make_model(graph, opset_imports=[h.make_opsetid("", 18)]), str(path))
    return path


@pytest.fixture(scope="session")
def onnx_dir(tmp_path_factory: pytest.TempPathFactory) -> Path:
    return tmp_path_factory.mktemp("onnx")
