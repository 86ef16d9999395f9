"""What makes one RGB-D frame usable, below tracking, mapping and the dataset readers, which
all check their input the same way: :class:`FrameError` and :func:`sanitize_depth`."""

from __future__ import annotations

import numpy as np


class FrameError(ValueError):
    """A frame cannot be used (wrong size, no valid depth, non-finite pose)."""


def sanitize_depth(depth: np.ndarray, max_depth: float | None = None) -> np.ndarray:
    """Depth (H, W) in metres -> float32 copy with NaN, inf, values <= 0 and values above
    ``max_depth`` (if given) set to 0 (= invalid)."""
    d = np.array(depth, dtype=np.float32, copy=True)
    bad = ~np.isfinite(d) | (d <= 0)
    if max_depth is not None:
        bad |= d > max_depth
    d[bad] = 0.0
    return d
