"""The fused CPU path of a mapping iteration: rendering and losses in a few compiled calls.

Same objective as :func:`~nis_slam_core.render.render_rays` followed by
:func:`~nis_slam_core.losses.total_loss` (the torch reference, and the path on CUDA or other
dtypes), computed by the C++/OpenMP kernels of ``encoding/csrc/mapping_step.cpp`` (the MLPs in
``geometry_mlp.cpp``):

- :class:`_Geometry`: sample points [N,3] -> lattice features + PE -> geometry MLP -> (SDF,
  latent), then the normalised Gaussian-bell weights (no gradient needed: the backward of
  :class:`_RenderLoss` differentiates them analytically) and the samples that weigh, with
  the backward to the hash table, the MLP weights and (for pose optimisation) the points in
  one call;
- :class:`_RenderLoss`: composited colour and depth, the colour / depth / SDF / free-space
  terms, and their gradients w.r.t. the SDF and the decoded colours.

The colour and semantic decoders run on the weighing samples only (as the reference does), their
hidden layers through the same MLP kernels (:class:`_Decoder`). Values and gradients agree with
the reference to float rounding (tests/core/test_mapping_fused.py).
"""

from __future__ import annotations

import torch

from .config import LossConfig
from .encoding._kernels import kernel_applies, load_extension
from .losses import LossTerms, semantic_loss
from .model import ImplicitMap, class_probabilities
from .render import Rays


def fused_applies(model: ImplicitMap) -> bool:
    """Whether the fused kernels can run this map: built, compiled encoding backend, CPU float32,
    a geometry MLP no wider than the kernels take (``max_mlp_hidden``)."""
    grid, ext = model.grid, load_extension()
    return (ext is not None and grid.backend == "compiled" and kernel_applies(grid.table, grid.table)
            and model.geo[0].weight.dtype == torch.float32 and model.geo[0].out_features <= ext.max_mlp_hidden)


class _Geometry(torch.autograd.Function):
    """(points [R*M,3], table, w1, b1, w2, b2) at sample depths z [R,M] -> (sdf [R,M]; the
    bell weights w [R,M]; the weighing samples used [U] (flat indices, ray by ray) and
    ray_start [R+1]; at those samples the features [U,L*F], latent [U,latent] and PE [U,6n]).
    Only the SDF, the features and the latent carry gradients: the backward takes them at the
    used rows alone, so no dense [R*M, ...] gradient is ever built."""

    @staticmethod
    def forward(ctx, points, table, w1, b1, w2, b2, model, z, delta, min_weight):
        ext = load_extension()
        grid, pe = model.grid, model.pe
        lo = model.bounds[0].contiguous()
        extent = (model.bounds[1] - model.bounds[0]).contiguous()
        sdf, feats, pe_t, hr = getattr(ext, f"{grid.kernel}_geometry_forward")(
            points, table, grid.offsets, grid.level_scale, grid.shift, lo, extent, pe.powers, pe.phase,
            w1, b1, w2, b2)
        sdf = sdf.reshape(z.shape)
        w, used, ray_start = ext.bell_weights(sdf, z, model.cfg.model.truncation, delta, min_weight)
        feats_u = feats.index_select(0, used)
        latent_u = torch.addmm(b2[1:], hr.index_select(0, used)[:, :w1.shape[0]], w2[1:].t())
        pe_u = pe_t.index_select(0, used)
        ctx.save_for_backward(points, table, w1, w2, pe_t, feats, hr, extent, used)
        ctx.model = model
        ctx.mark_non_differentiable(w, used, ray_start, pe_u)
        ctx.set_materialize_grads(False)
        return sdf, w, used, ray_start, feats_u, latent_u, pe_u

    @staticmethod
    def backward(ctx, g_sdf, _g_w, _g_used, _g_rs, g_feats_u, g_latent_u, _g_pe):
        points, table, w1, w2, pe_t, feats, hr, extent, used = ctx.saved_tensors
        grid, pe = ctx.model.grid, ctx.model.pe
        g_sdf = points.new_zeros(points.shape[0]) if g_sdf is None else g_sdf.contiguous()
        g_x, g_table, g_w1, g_b1, g_w2, g_b2 = getattr(load_extension(), f"{grid.kernel}_geometry_backward")(
            g_sdf, used, None if g_latent_u is None else g_latent_u.contiguous(),
            None if g_feats_u is None else g_feats_u.contiguous(), points, table, grid.offsets, grid.level_scale,
            grid.shift, extent, pe.powers, w1, w2, pe_t, feats, hr, ctx.needs_input_grad[0])
        return g_x, g_table, g_w1, g_b1, g_w2, g_b2, None, None, None, None


class _Decoder(torch.autograd.Function):
    """A decoder MLP (linear -> ReLU -> linear, model.py's ``_mlp``) on the input [a [U,A], b [U,B]]
    -> [U,O]: the hidden layer and its backward through the MLP kernels (one pass over the
    rows instead of BLAS products on skinny operands), the small output layer in torch."""

    @staticmethod
    def forward(ctx, a, b, w1, b1, w2, b2):
        hr = load_extension().mlp_hidden(a, b, w1, b1)  # [U, H rounded up to 8]
        ctx.save_for_backward(a, b, w1, w2, hr)
        return torch.addmm(b2, hr[:, :w1.shape[0]], w2.t())

    @staticmethod
    def backward(ctx, g_out):
        a, b, w1, w2, hr = ctx.saved_tensors
        h = hr[:, :w1.shape[0]]
        g_w1, g_b1, g_a, g_b = load_extension().mlp_hidden_backward(
            (g_out @ w2).contiguous(), a, b, hr, w1, ctx.needs_input_grad[0], ctx.needs_input_grad[1])
        return (None if g_a is None else g_a[:, :a.shape[1]], None if g_b is None else g_b[:, :b.shape[1]],
                g_w1, g_b1, g_out.t() @ h, g_out.sum(0))


def _decode(mlp: torch.nn.Sequential, a: torch.Tensor, b: torch.Tensor) -> torch.Tensor:
    """``mlp(torch.cat([a, b], -1))`` through :class:`_Decoder`."""
    lin1, lin2 = mlp[0], mlp[2]
    return _Decoder.apply(a.contiguous(), b.contiguous(), lin1.weight, lin1.bias, lin2.weight, lin2.bias)


class _RenderLoss(torch.autograd.Function):
    """(sdf [R,M], rgb_used [U,3]) -> (terms [4] = L_color, L_depth, L_sdf, L_fs; rgb [R,3];
    depth [R] metres); rgb and depth are returned without gradient."""

    @staticmethod
    def forward(ctx, sdf, rgb_used, z, w, used, ray_start, color, depth, scale, truncation, delta):
        ext = load_extension()
        terms, rgb, depth_r, counts = ext.render_loss_forward(sdf, z, w, used, ray_start, rgb_used, color, depth,
                                                              scale, truncation)
        ctx.save_for_backward(sdf, rgb_used, z, w, used, ray_start, color, depth, rgb, depth_r, counts)
        ctx.scale, ctx.truncation, ctx.delta = scale, truncation, delta
        ctx.mark_non_differentiable(rgb, depth_r)
        return terms, rgb, depth_r

    @staticmethod
    def backward(ctx, g_terms, _g_rgb, _g_depth):
        sdf, rgb_used, z, w, used, ray_start, color, depth, rgb, depth_r, counts = ctx.saved_tensors
        g_sdf, g_rgb_used = load_extension().render_loss_backward(
            g_terms.contiguous(), sdf, z, w, used, ray_start, rgb_used, color, depth, ctx.scale, rgb, depth_r,
            counts, ctx.truncation, ctx.delta)
        return g_sdf, g_rgb_used, None, None, None, None, None, None, None, None, None


def fused_mapping_loss(
    model: ImplicitMap,
    rays: Rays,
    z: torch.Tensor,
    delta: float,
    cfg: LossConfig,
    color: torch.Tensor,
    depth: torch.Tensor,
    sem_target: torch.Tensor | None = None,
    sem_fused: torch.Tensor | None = None,
    sem_valid: torch.Tensor | None = None,
    smoothness: torch.Tensor | None = None,
    sdf_scale: torch.Tensor | None = None,
    min_weight: float = 1e-4,
) -> LossTerms:
    """The weighted loss of :func:`~nis_slam_core.losses.total_loss` on
    :func:`~nis_slam_core.render.render_rays` of R rays at sample depths z [R,M] (metres),
    through the fused kernels (``fused_applies(model)`` must hold). color [R,3] 0..1; depth
    [R] metres (0 = invalid); sem_target / sem_fused [R,C] or None (None: no semantic pass);
    sem_valid [R] bool; smoothness: a precomputed L_reg; sdf_scale [R] or None (projective
    distance); min_weight: as render_rays'. Differentiable w.r.t. the map parameters and,
    through ``rays``, the poses."""
    r, m = z.shape
    trunc = model.cfg.model.truncation
    z = z.contiguous()
    points = (rays.origins[:, None, :] + z[..., None] * rays.directions[:, None, :]).reshape(-1, 3).contiguous()
    lin1, lin2 = model.geo[0], model.geo[2]
    sdf, w, used, ray_start, feats_u, latent_u, pe_u = _Geometry.apply(
        points, model.grid.table, lin1.weight, lin1.bias, lin2.weight, lin2.bias, model, z, delta, min_weight)
    rgb_used = torch.sigmoid(_decode(model.color, feats_u, latent_u))  # model.decode_color
    scale = None if sdf_scale is None else sdf_scale.contiguous()
    terms, _, _ = _RenderLoss.apply(sdf, rgb_used, z, w, used, ray_start, color.contiguous(), depth.contiguous(),
                                    scale, trunc, delta)
    l_c, l_d, l_sdf, l_fs = terms.unbind(0)
    zero = depth.new_zeros(())
    l_sem = zero
    if cfg.semantic > 0 and sem_target is not None:
        probs = class_probabilities(_decode(model.semantic, pe_u, latent_u.detach()))  # decode_semantics
        ray_of = torch.div(used, m, rounding_mode="floor")
        sem = probs.new_zeros(r, probs.shape[1]).index_add_(0, ray_of, w.reshape(-1)[used, None] * probs)
        l_sem = semantic_loss(sem, sem_target, sem_fused, cfg.fusion_alpha, sem_valid)
    l_reg = smoothness if smoothness is not None else zero
    total = (cfg.color * l_c + cfg.depth * l_d + cfg.free_space * l_fs + cfg.sdf * l_sdf
             + cfg.semantic * l_sem + cfg.smoothness * l_reg)
    return LossTerms(color=l_c, depth=l_d, sdf=l_sdf, free_space=l_fs, semantic=l_sem, smoothness=l_reg, total=total)
