"""Positional encoding: the paper's gamma, channel order, shapes."""

import math

import pytest
import torch

from nis_slam_core.encoding import PositionalEncoding


def test_paper_gamma_channel_order():
    pe = PositionalEncoding(8)
    assert pe.out_dim == 48 and list(pe.parameters()) == []
    p = torch.tensor([[0.1, -0.3, 0.7]], dtype=torch.float64)
    out = pe.double()(p)[0]
    expected = []
    for axis in range(3):
        for k in range(8):
            a = 2.0**k * math.pi * p[0, axis].item()
            expected += [math.sin(a), math.cos(a)]
    expected = torch.tensor(expected, dtype=torch.float64)
    torch.testing.assert_close(out, expected, rtol=1e-6, atol=1e-6)


def test_float32_shapes_and_range():
    pe = PositionalEncoding()
    x = torch.rand(5, 7, 3, generator=torch.Generator().manual_seed(0))
    out = pe(x)
    assert out.shape == (5, 7, 48) and out.dtype == torch.float32
    assert out.abs().max() <= 1.0
    sin, cos = out[..., 0::2], out[..., 1::2]
    torch.testing.assert_close(sin**2 + cos**2, torch.ones_like(sin))
    # The lowest frequency separates the ends of the unit box: period 2.
    ends = pe(torch.tensor([[0.0, 0.0, 0.0], [1.0, 1.0, 1.0]]))
    assert (ends[0, 1] - ends[1, 1]).abs() == pytest.approx(2.0)


def test_bad_input_raises():
    with pytest.raises(ValueError):
        PositionalEncoding(0)
    with pytest.raises(ValueError):
        PositionalEncoding()(torch.zeros(4, 2))
