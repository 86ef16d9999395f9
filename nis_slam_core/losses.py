"""The six objective terms of NIS-SLAM (paper Sec. Objective Functions) and their weighted sum.

All inputs are per-ray batches; depths in metres, colours in 0..1, SDF in truncation units.
Rays without a valid depth measurement (depth 0) are excluded from the depth, SDF and
free-space terms.
"""

from __future__ import annotations

from dataclasses import dataclass

import torch

from .config import LossConfig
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


def sdf_losses(result: RenderResult, depth: torch.Tensor, truncation: float) -> tuple[torch.Tensor, torch.Tensor]:
    """(L_sdf, L_fs). L_sdf: mean over samples within +-truncation of the measured depth of
    (z + sdf * tr - D)^2 [m^2]; L_fs: mean over samples in front of D - tr of (sdf - 1)^2."""
    z, sdf = result.z, result.sdf
    valid = (depth > 0)[:, None]
    d = depth[:, None]
    front = valid & (z < d - truncation)
    near = valid & ((z - d).abs() <= truncation)
    l_sdf = _masked_mean((z + sdf * truncation - d) ** 2, near)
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
) -> LossTerms:
    """Weighted sum of all terms. color: [R,3]; depth: [R] metres; sem_target/fused: [R,C].

    sem_weight overrides cfg.semantic (tracking uses 0); sem_valid [R] bool marks rays that
    have a semantic target; smoothness is a precomputed L_reg."""
    zero = depth.new_zeros(())
    valid = depth > 0
    l_c = ((result.rgb - color) ** 2).mean() if result.rgb is not None else zero
    l_d = _masked_mean((result.depth - depth) ** 2, valid)
    l_sdf, l_fs = sdf_losses(result, depth, truncation)
    w_sem = cfg.semantic if sem_weight is None else sem_weight
    l_sem = zero
    if w_sem > 0 and sem_target is not None and result.sem_prob is not None:
        l_sem = semantic_loss(result.sem_prob, sem_target, sem_fused, cfg.fusion_alpha, sem_valid)
    l_reg = smoothness if smoothness is not None else zero
    total = (cfg.color * l_c + cfg.depth * l_d + cfg.free_space * l_fs + cfg.sdf * l_sdf
             + w_sem * l_sem + cfg.smoothness * l_reg)
    return LossTerms(color=l_c, depth=l_d, sdf=l_sdf, free_space=l_fs, semantic=l_sem, smoothness=l_reg, total=total)
