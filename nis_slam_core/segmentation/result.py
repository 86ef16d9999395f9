"""The output type of 2-D segmentation."""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np


@dataclass(frozen=True)
class SegmentationResult:
    """Per-pixel semantics of one image, at the image's resolution.

    ``labels``: [H, W] uint16 class ids. ``confidence``: [H, W] float32 in 0..1, the
    probability of the chosen class. ``probabilities``: [H', W', C] float32 summing to 1 over
    C (H' = H // d, W' = W // d for ``probabilities_downsample`` d), or None when not asked for.
    """

    labels: np.ndarray
    confidence: np.ndarray
    probabilities: np.ndarray | None

    @property
    def n_classes(self) -> int | None:
        """C, when probabilities are present."""
        return None if self.probabilities is None else int(self.probabilities.shape[-1])
