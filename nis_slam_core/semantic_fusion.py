"""Multi-view noisy semantic fusion (paper Sec. Multi-view Noisy Semantic Fusion).

Each keyframe pixel is back-projected with the keyframe's depth, moved into each of the k
previous non-keyframes with the relative pose, projected with K, and the non-keyframe's class
probabilities are bilinearly sampled there (``S_{t-i -> t}``). Views where the point falls
outside the image or lies behind that view's own depth (occluded) are skipped. The warped
probabilities are combined with ``softmax`` weights of the sampled confidences:
``S^m_t = sum_i softmax_i(Conf_{t-i}) * S_{t-i -> t}``.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import torch
import torch.nn.functional as F

from .geometry import Intrinsics, backproject_pixels


@dataclass
class SemanticView:
    """One frame's 2-D semantics at resolution h x w, with its pose and depth.

    pose: [4,4] camera-to-world; depth: [h,w] metres (0 = invalid) at the semantic resolution;
    probs: [h,w,C] class probabilities; confidence: [h,w] in 0..1."""

    pose: np.ndarray
    depth: np.ndarray
    probs: np.ndarray
    confidence: np.ndarray


def fuse_into(keyframe: SemanticView, others: list[SemanticView], camera: Intrinsics,
              occlusion_margin: float = 0.05) -> np.ndarray | None:
    """Fused target S^m [h,w,C] for ``keyframe`` from ``others``; None when no view helps.

    camera: intrinsics at full image resolution (scaled to the semantic resolution here).
    Pixels that no other view sees get all-zero rows (no fused supervision there)."""
    if not others:
        return None
    h, w, c = keyframe.probs.shape
    cam = camera.resized(w, h)
    v, u = np.mgrid[0:h, 0:w].astype(np.float64)
    d = keyframe.depth.astype(np.float64)
    pts = backproject_pixels(cam, u, v, d).reshape(-1, 3)
    world = pts @ keyframe.pose[:3, :3].T + keyframe.pose[:3, 3]
    valid_kf = (d.reshape(-1) > 0)
    logits, warped = [], []
    for view in others:
        w2c = np.linalg.inv(view.pose)
        p = world @ w2c[:3, :3].T + w2c[:3, 3]
        z = p[:, 2]
        zs = np.where(z > 1e-6, z, 1.0)
        pu = cam.fx * p[:, 0] / zs + cam.cx
        pv = cam.fy * p[:, 1] / zs + cam.cy
        inside = valid_kf & (z > 1e-6) & (pu >= 0) & (pu <= w - 1) & (pv >= 0) & (pv <= h - 1)
        grid = torch.from_numpy(np.stack([pu / (w - 1) * 2 - 1, pv / (h - 1) * 2 - 1], -1).astype(np.float32)).view(1, h, w, 2)
        stack = np.concatenate([view.probs, view.confidence[..., None], view.depth[..., None]], axis=-1)
        img = torch.from_numpy(np.ascontiguousarray(stack.transpose(2, 0, 1), dtype=np.float32))[None]
        sampled = F.grid_sample(img, grid, mode="bilinear", align_corners=True)[0].reshape(c + 2, -1).numpy()
        # occlusion: the view's own (nearest) depth must not be much closer than the point
        near = F.grid_sample(img[:, c + 1:], grid, mode="nearest", align_corners=True)[0, 0].reshape(-1).numpy()
        visible = inside & ((near <= 0) | (z <= near + occlusion_margin))
        logits.append(np.where(visible, sampled[c], -np.inf))
        warped.append(sampled[:c].T)
    logits = np.stack(logits)  # [k, h*w]
    any_view = np.isfinite(logits).any(axis=0)
    if not any_view.any():
        return None
    safe = np.where(any_view, logits.max(axis=0), 0.0)
    weights = np.exp(logits - safe)  # softmax over views, -inf -> 0
    weights = weights / np.maximum(weights.sum(axis=0), 1e-12)
    fused = (weights[..., None] * np.stack(warped)).sum(axis=0)
    fused[~any_view] = 0.0
    return fused.reshape(h, w, c).astype(np.float32)
