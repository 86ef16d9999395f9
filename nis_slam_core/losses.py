"""The six objective terms of NIS-SLAM (paper Sec. Objective Functions) and their weighted sum.

All inputs are per-ray batches; depths in metres, colours in 0..1, SDF in truncation units.
Rays without a valid depth measurement (depth 0) are excluded from the depth, SDF and
free-space terms.
"""

from __future__ import annotations

from dataclasses import dataclass

import cv2
import numpy as np
import torch

from .config import LossConfig
from .geometry import Intrinsics, ray_directions
from .model import ImplicitMap
from .render import RenderResult


@dataclass
class LossTerms:
    """Unweighted terms (0-d tensors) and the weighted total."""

    color: torch.Tensor
    depth: torch.Tensor
    sdf: torch.Tensor
    free_space: torch.Tensor
    semantic: torch.Tensor
    smoothness: torch.Tensor
    total: torch.Tensor

    def as_floats(self) -> dict[str, float]:
        """Plain floats for logging."""
        return {k: float(getattr(self, k).detach()) for k in self.__dataclass_fields__}


def _masked_mean(x: torch.Tensor, mask: torch.Tensor) -> torch.Tensor:
    n = mask.sum()
    return (x * mask).sum() / n.clamp(min=1)


def distance_scale(depth: np.ndarray, camera: Intrinsics, min_scale: float, step: int = 3) -> np.ndarray:
    """Per-pixel factor k [H,W] (float32) from projective to tangent-plane distance.

    A sample at depth z on the ray through pixel (u, v) lies (D - z) * k from the plane
    tangent to the surface at the measured point, with k = |n . (x, y, 1)|, n the unit
    surface normal and (x, y, 1) = K^-1 [u, v, 1] the ray direction with unit optical-axis
    component (k = 1 for a fronto-parallel surface, small at grazing incidence). Normals come
    from central differences over +-``step`` pixels of the box-filtered depth (metres, 0 =
    invalid); k is clamped to [min_scale, |(x, y, 1)|], and is 1 (the projective distance)
    where the neighbourhood is invalid or jumps in depth (an occlusion edge).
    """
    d = np.asarray(depth, np.float32)
    h, w = d.shape
    k = np.ones((h, w), np.float32)
    if h <= 2 * step or w <= 2 * step:
        return k
    valid = (d > 0).astype(np.float32)
    size = (2 * step + 1, 2 * step + 1)
    num = cv2.boxFilter(d * valid, -1, size, normalize=False, borderType=cv2.BORDER_CONSTANT)
    den = cv2.boxFilter(valid, -1, size, normalize=False, borderType=cv2.BORDER_CONSTANT)
    ds = np.where(den > 0, num / np.maximum(den, 1.0), 0.0).astype(np.float32)
    v, u = np.mgrid[0:h, 0:w].astype(np.float32)
    rays = ray_directions(camera, u, v)
    x, y = rays[..., 0], rays[..., 1]
    p = rays * ds[..., None]
    s = step
    du = p[s:-s, 2 * s:] - p[s:-s, :-2 * s]
    dv = p[2 * s:, s:-s] - p[:-2 * s, s:-s]
    n = np.cross(du, dv)
    norm = np.linalg.norm(n, axis=-1)
    c = d[s:-s, s:-s]
    nb = np.stack([d[s:-s, 2 * s:], d[s:-s, :-2 * s], d[2 * s:, s:-s], d[:-2 * s, s:-s]])
    ok = (c > 0) & np.all(nb > 0, axis=0) & np.all(np.abs(nb - c) < 0.1 * c * s, axis=0) & (norm > 0)
    full = den >= size[0] * size[1]  # the whole filter window valid
    ok &= full[s:-s, 2 * s:] & full[s:-s, :-2 * s] & full[2 * s:, s:-s] & full[:-2 * s, s:-s]
    xs, ys = x[s:-s, s:-s], y[s:-s, s:-s]
    kk = np.abs(n[..., 0] * xs + n[..., 1] * ys + n[..., 2]) / np.maximum(norm, 1e-12)
    kk = np.clip(kk, min_scale, np.sqrt(1.0 + xs * xs + ys * ys))
    k[s:-s, s:-s] = np.where(ok, kk, 1.0)
    return k


def sdf_losses(result: RenderResult, depth: torch.Tensor, truncation: float,
               scale: torch.Tensor | None = None) -> tuple[torch.Tensor, torch.Tensor]:
    """(L_sdf, L_fs). With the sample's distance to the surface ``s = (D - z) * k`` (metres;
    k = 1, the paper's projective distance along the optical axis, when ``scale`` [R] is None):
    L_sdf: mean over samples with |s| <= truncation of (sdf * tr - s)^2 [m^2], i.e. the paper's
    (z + sdf * tr - D)^2 at k = 1; L_fs: mean over samples with s > truncation (in front of
    the band) of (sdf - 1)^2."""
    z, sdf = result.z, result.sdf
    valid = (depth > 0)[:, None]
    dist = depth[:, None] - z
    if scale is not None:
        dist = dist * scale[:, None]
    front = valid & (dist > truncation)
    near = valid & (dist.abs() <= truncation)
    l_sdf = _masked_mean((sdf * truncation - dist) ** 2, near)
    l_fs = _masked_mean((sdf - 1.0) ** 2, front)
    return l_sdf, l_fs


def semantic_loss(sem_prob: torch.Tensor, target: torch.Tensor, fused: torch.Tensor | None, alpha: float,
                  valid: torch.Tensor | None = None) -> torch.Tensor:
    """L_sem = -mean_r sum_c (S + alpha * S^m) log s_hat. sem_prob, target, fused: [R,C]."""
    goal = target if fused is None else target + alpha * fused
    per_ray = -(goal * torch.log(sem_prob.clamp(min=1e-6))).sum(dim=-1)
    if valid is None:
        return per_ray.mean()
    return _masked_mean(per_ray, valid)


def smoothness_loss(model: ImplicitMap, n_points: int, epsilon: float, region: float, generator: torch.Generator | None) -> torch.Tensor:
    """L_reg = mean (F(p) - F(p + eps))^2 over points in one small random region of the map box.

    region: side of the random cube (metres); epsilon: perturbation length (metres)."""
    lo, hi = model.bounds[0], model.bounds[1]
    dev = lo.device
    centre = lo + (hi - lo) * torch.rand(3, device=dev, generator=generator)
    p = centre + (torch.rand(n_points, 3, device=dev, generator=generator) - 0.5) * region
    step = torch.randn(n_points, 3, device=dev, generator=generator)
    step = epsilon * step / step.norm(dim=1, keepdim=True).clamp(min=1e-9)
    f = model.features(torch.cat([p, p + step]))
    return ((f[:n_points] - f[n_points:]) ** 2).sum(dim=-1).mean()


def total_loss(
    cfg: LossConfig,
    result: RenderResult,
    color: torch.Tensor,
    depth: torch.Tensor,
    truncation: float,
    sem_target: torch.Tensor | None = None,
    sem_fused: torch.Tensor | None = None,
    sem_weight: float | None = None,
    sem_valid: torch.Tensor | None = None,
    smoothness: torch.Tensor | None = None,
    sdf_scale: torch.Tensor | None = None,
) -> LossTerms:
    """Weighted sum of all terms. color: [R,3]; depth: [R] metres; sem_target/fused: [R,C].

    sem_weight overrides cfg.semantic (tracking uses 0); sem_valid [R] bool marks rays that
    have a semantic target; smoothness is a precomputed L_reg; sdf_scale [R] turns the
    projective distance of L_sdf / L_fs into the tangent-plane one (:func:`sdf_losses`)."""
    zero = depth.new_zeros(())
    valid = depth > 0
    l_c = ((result.rgb - color) ** 2).mean() if result.rgb is not None else zero
    l_d = _masked_mean((result.depth - depth) ** 2, valid)
    l_sdf, l_fs = sdf_losses(result, depth, truncation, sdf_scale)
    w_sem = cfg.semantic if sem_weight is None else sem_weight
    l_sem = zero
    if w_sem > 0 and sem_target is not None and result.sem_prob is not None:
        l_sem = semantic_loss(result.sem_prob, sem_target, sem_fused, cfg.fusion_alpha, sem_valid)
    l_reg = smoothness if smoothness is not None else zero
    total = (cfg.color * l_c + cfg.depth * l_d + cfg.free_space * l_fs + cfg.sdf * l_sdf
             + w_sem * l_sem + cfg.smoothness * l_reg)
    return LossTerms(color=l_c, depth=l_d, sdf=l_sdf, free_space=l_fs, semantic=l_sem, smoothness=l_reg, total=total)
