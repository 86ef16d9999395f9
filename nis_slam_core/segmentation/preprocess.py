"""Image checks and network input preparation (resize, normalise, HWC -> NCHW)."""

from __future__ import annotations

import cv2
import numpy as np

from .errors import InputLayoutError


def check_image(image: object) -> np.ndarray:
    """Return ``image`` if it is an [H, W, 3] uint8 RGB array, else raise InputLayoutError."""
    if not isinstance(image, np.ndarray):
        raise InputLayoutError(f"expected a numpy HxWx3 uint8 RGB image, got {type(image).__name__}")
    shape = image.shape
    if image.ndim == 2:
        raise InputLayoutError(f"expected HxWx3 uint8 RGB, got shape {shape} (grayscale HxW?)")
    if image.ndim != 3:
        raise InputLayoutError(f"expected HxWx3 uint8 RGB, got {image.ndim}-D shape {shape}")
    if shape[2] != 3:
        hint = " (looks like CHW; transpose to HWC)" if shape[0] in (1, 3, 4) else ""
        hint = hint or (" (RGBA? drop the alpha channel)" if shape[2] == 4 else "")
        raise InputLayoutError(f"expected HxWx3 uint8 RGB, got shape {shape}{hint}")
    if shape[0] < 1 or shape[1] < 1:
        raise InputLayoutError(f"empty image of shape {shape}")
    if image.dtype != np.uint8:
        raise InputLayoutError(
            f"expected dtype uint8 (0..255), got {image.dtype} for image of shape {shape}"
        )
    return image


def preprocess(
    image: np.ndarray,
    size: tuple[int, int],
    mean: tuple[float, float, float],
    std: tuple[float, float, float],
) -> np.ndarray:
    """[H, W, 3] uint8 RGB -> [1, 3, h, w] float32 network input, ``size`` = (h, w).

    Bilinear resize (half-pixel centres), then ``(rgb / 255 - mean) / std`` per channel.
    """
    image = check_image(image)
    h, w = size
    if image.shape[:2] != (h, w):
        image = cv2.resize(image, (w, h), interpolation=cv2.INTER_LINEAR)
    scale = (1.0 / (255.0 * np.asarray(std, np.float32))).astype(np.float32)
    offset = (-np.asarray(mean, np.float32) / np.asarray(std, np.float32)).astype(np.float32)
    x = image.astype(np.float32) * scale + offset
    return np.ascontiguousarray(x.transpose(2, 0, 1)[None])
