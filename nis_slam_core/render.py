"""SDF-based volume rendering of colour, depth and semantics (paper Sec. SDF-based Volume Rendering).

Rays: ``origin + z * direction`` with ``direction = R_wc @ K^-1 [u, v, 1]``, so ``z`` is the
depth along the camera's optical axis in metres (the quantity a depth camera measures).
Samples: M_c stratified-uniform samples in [near, far] plus M_f uniform samples in
``depth +- surface_range`` (depth-guided sampling, replaces importance sampling).
Weights: the Gaussian bell ``w_i = exp(-s_i^2 / delta^2)`` of the signed distance ``s_i`` in
metres (``delta`` in metres), restricted to the truncation band and cut after the first surface
crossing so that surfaces hidden behind the first one get no weight, then normalised along the ray.
"""

from __future__ import annotations

from dataclasses import dataclass

import torch

from .geometry import Intrinsics, ray_directions
from .model import ImplicitMap, class_probabilities


@dataclass
class Rays:
    """A batch of R camera rays in world coordinates. origins, directions: [R,3] metres."""

    origins: torch.Tensor
    directions: torch.Tensor


@dataclass
class RenderResult:
    """Rendered ray properties. rgb: [R,3]; depth: [R] metres; sem_prob: [R,C] or None;
    z: [R,M] sample depths (metres); sdf: [R,M] (truncation units); weights: [R,M]."""

    rgb: torch.Tensor | None
    depth: torch.Tensor
    sem_prob: torch.Tensor | None
    z: torch.Tensor
    sdf: torch.Tensor
    weights: torch.Tensor


def pixel_rays(c2w: torch.Tensor, u: torch.Tensor, v: torch.Tensor, camera: Intrinsics) -> Rays:
    """Rays through pixels (u, v) [R] of ``camera`` with pose c2w [4,4] or per-ray poses
    [R,4,4]; directions have z = 1 in the camera frame (depth along them is metres of z)."""
    dirs_cam = ray_directions(camera, u, v)
    if c2w.dim() == 2:
        return Rays(origins=c2w[:3, 3].expand_as(dirs_cam), directions=dirs_cam @ c2w[:3, :3].T)
    return Rays(origins=c2w[:, :3, 3], directions=torch.einsum("rij,rj->ri", c2w[:, :3, :3], dirs_cam))


def sample_depths(
    depth: torch.Tensor,
    n_uniform: int,
    n_surface: int,
    near: float,
    far: float,
    surface_range: float,
    generator: torch.Generator | None = None,
    perturb: bool = True,
    inner_range: float = 0.0,
    uniform_to_depth: bool = False,
) -> torch.Tensor:
    """Depth-guided sample depths [R, M_c + M_f], sorted, in metres.

    depth: [R] measured depth (metres, 0 = unknown). Rays with unknown depth get their M_f
    samples spread uniformly over [near, far] too. ``inner_range`` > 0 (metres) draws the
    first half of the M_f samples from ``depth +- inner_range`` instead of
    ``depth +- surface_range``: denser near the surface, the band still covered.
    ``uniform_to_depth``: the M_c stratified samples of rays with a depth span [near,
    min(far, depth + surface_range)] instead of [near, far]: none lands behind the band,
    where no loss term reaches and a fitted map gives no rendering weight.
    """
    r = depth.shape[0]
    dev = depth.device
    valid = depth > 0
    bins = torch.linspace(0.0, 1.0, n_uniform + 1, device=dev)[:-1]
    jitter = torch.rand(r, n_uniform, device=dev, generator=generator) if perturb else torch.full((r, n_uniform), 0.5, device=dev)
    if uniform_to_depth:
        end = torch.where(valid, (depth + surface_range).clamp(min=near, max=far), torch.full_like(depth, far))
        z_uniform = near + (end - near)[:, None] * (bins + jitter / n_uniform)
    else:
        z_uniform = near + (far - near) * (bins + jitter / n_uniform)
    if n_surface == 0:
        return z_uniform
    t = torch.rand(r, n_surface, device=dev, generator=generator) if perturb else torch.linspace(0, 1, n_surface, device=dev).expand(r, -1)
    half = torch.full((n_surface,), float(surface_range), device=dev)
    if inner_range > 0:
        half[: n_surface // 2] = float(inner_range)
    d = depth[:, None]
    lo = torch.where(valid[:, None], (d - half).clamp(min=near), torch.full_like(d, near))
    hi = torch.where(valid[:, None], d + half, torch.full_like(d, far))
    z_surface = lo + (hi - lo) * t
    return torch.sort(torch.cat([z_uniform, z_surface], dim=1), dim=1).values


def bell_weights(sdf: torch.Tensor, z: torch.Tensor, truncation: float, delta: float) -> torch.Tensor:
    """Normalised rendering weights [R,M] from sdf [R,M] (truncation units) at sorted depths z.

    ``delta`` (metres) is the bell width. Only samples inside the truncation band (|sdf| < 1)
    weigh, so a wide coarse-stage bell is not biased by free space; samples more than one
    truncation behind the first positive-to-negative zero crossing get zero weight (the first
    visible surface wins).
    """
    s = sdf * truncation
    w = torch.exp(-(s * s) / (delta * delta)) * (sdf.abs() < 1).to(sdf.dtype)
    crossing = (sdf[:, :-1] > 0) & (sdf[:, 1:] <= 0)
    has_crossing = crossing.any(dim=1)
    first = torch.argmax(crossing.to(torch.int8), dim=1)
    z_surf = torch.gather(z, 1, first[:, None]).squeeze(1)
    limit = torch.where(has_crossing, z_surf + truncation, torch.full_like(z_surf, float("inf")))
    w = w * (z <= limit[:, None]).to(w.dtype)
    return w / (w.sum(dim=1, keepdim=True) + 1e-8)


def render_rays(
    model: ImplicitMap,
    rays: Rays,
    z: torch.Tensor,
    delta: float,
    color: bool = True,
    semantics: bool = True,
    min_weight: float = 1e-4,
) -> RenderResult:
    """Render R rays at sample depths z [R,M]: colour, depth, semantic probabilities.

    The colour and semantic decoders only run on samples whose (normalised) weight exceeds
    ``min_weight``: free-space and hidden samples (most of the M_c uniform ones) contribute
    nothing, and skipping them halves the decoders' cost. 0 decodes every sample."""
    r, m = z.shape
    points = (rays.origins[:, None, :] + z[..., None] * rays.directions[:, None, :]).reshape(-1, 3)
    sdf_flat, latent, feats, pe = model.geometry(points)
    sdf = sdf_flat.reshape(r, m)
    weights = bell_weights(sdf, z, model.cfg.model.truncation, delta)
    used = torch.nonzero(weights.detach().reshape(-1) > min_weight).squeeze(1) if min_weight > 0 else None

    def decoded(decode, *inputs: torch.Tensor) -> torch.Tensor:
        """decode(*inputs) at every sample [R*M,K], zeros where skipped."""
        if used is None:
            return decode(*inputs)
        out = decode(*(x[used] for x in inputs))
        return out.new_zeros(r * m, out.shape[1]).index_copy(0, used, out)

    rgb = None
    if color:
        rgb = (weights[..., None] * decoded(model.decode_color, feats, latent).reshape(r, m, 3)).sum(dim=1)
    sem = None
    if semantics:
        probs = decoded(lambda p, lat: class_probabilities(model.decode_semantics(p, lat)), pe, latent)
        # detached weights: the semantic loss must not move the geometry (paper: stop-gradient)
        sem = (weights.detach()[..., None] * probs.reshape(r, m, -1)).sum(dim=1)
    depth = (weights * z).sum(dim=1)
    return RenderResult(rgb=rgb, depth=depth, sem_prob=sem, z=z, sdf=sdf, weights=weights)
