"""Low-frequency positional encoding of normalised 3-D coordinates (paper's PE, NeRF style)."""

from __future__ import annotations

import math

import torch
from torch import nn


class PositionalEncoding(nn.Module):
    """PE(p) = [gamma(x), gamma(y), gamma(z)], gamma(t) = (sin(2^0 pi t), cos(2^0 pi t), ...,
    sin(2^(n-1) pi t), cos(2^(n-1) pi t)): [..., 3] -> [..., 6 n] (n = 8: 48 channels).

    Input: coordinates already normalised to the map box, expected in [0, 1] (or [-1, 1]);
    the lowest frequency has period 2, so any interval of length < 2 is encoded without
    aliasing. Output channel ``axis * 2n + 2k`` is sin(2^k pi p_axis), ``+ 1`` its cosine.
    Works in the input's dtype; no parameters (``out_dim`` = 6 n).
    """

    def __init__(self, n_frequencies: int = 8) -> None:
        super().__init__()
        if n_frequencies < 1:
            raise ValueError(f"n_frequencies must be >= 1, got {n_frequencies}")
        self.n_frequencies = n_frequencies
        self.out_dim = 6 * n_frequencies
        # Each power of two twice (sine, cosine), exact in every float dtype; pi is applied in
        # the input's dtype. cos(a) is computed as sin(a + pi/2): one sine over all channels
        # instead of a sine, a cosine and a stack.
        powers = torch.tensor([2.0**k for k in range(n_frequencies) for _ in range(2)])
        self.register_buffer("powers", powers, persistent=False)
        self.register_buffer("phase", torch.tensor([0.0, math.pi / 2] * n_frequencies), persistent=False)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        """x: [..., 3] normalised coordinates -> [..., 6 n]."""
        if x.ndim < 1 or x.shape[-1] != 3 or not x.is_floating_point():
            raise ValueError(f"expected floating points of shape [..., 3], got {x.shape} {x.dtype}")
        angles = (x[..., :, None] * self.powers.to(x.dtype)) * math.pi + self.phase.to(x.dtype)  # [..., 3, 2n]
        return torch.sin(angles).reshape(*x.shape[:-1], self.out_dim)
