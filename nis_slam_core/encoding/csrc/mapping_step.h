// The mapping iteration's hot path in a few compiled calls (see mapping_step.cpp): the
// geometry head forward and backward w.r.t. the map parameters and the points, and the SDF
// volume rendering with the depth / colour / SDF / free-space losses, forward and backward.
#pragma once

#include <ATen/ATen.h>

#include <vector>

#include "sdf_head.h"

namespace nis_enc {

// The geometry head: points x [N,3] (world metres) -> {sdf [N] = output 0 of w2 relu(w1 [PE,
// feats] + b1) + b2, feats [N,L*F], pe [N,6n], relu(h) [N,Hp] (geometry_mlp.h: H padded with
// zero columns)}; the latent outputs are left to the caller (needed at a few rows only). PE
// channels as in sdf_head.h, by the double-angle recurrence (powers and phase must be
// positional.py's powers of two, else an error); w1 [H,6n+L*F], b1 [H], w2 [O,H], b2 [O],
// H <= kMaxMlpHidden.
std::vector<at::Tensor> geometry_forward(const Problem& p, ForwardFn forward, const at::Tensor& x,
                                         const at::Tensor& lo, const at::Tensor& extent,
                                         const at::Tensor& powers, const at::Tensor& phase,
                                         const at::Tensor& w1, const at::Tensor& b1,
                                         const at::Tensor& w2, const at::Tensor& b2);

// Its backward from the gradients of the SDF g_sdf [N] and of the latent and the features at
// the used rows used [U] int64 (g_latent_used [U,O-1], g_feats_used [U,L*F]; undefined: none)
// -> {g_x [N,3] (undefined unless need_x), g_table [R,F], g_w1, g_b1, g_w2, g_b2}.
std::vector<at::Tensor> geometry_backward(const Problem& p, BackwardFn backward,
                                          const at::Tensor& g_sdf, const at::Tensor& used,
                                          const at::Tensor& g_latent_used,
                                          const at::Tensor& g_feats_used,
                                          const at::Tensor& extent, const at::Tensor& powers,
                                          const at::Tensor& w1, const at::Tensor& w2,
                                          const at::Tensor& pe, const at::Tensor& feats,
                                          const at::Tensor& hr, bool need_x);

// Normalised bell weights of render.py::bell_weights, sdf, z [R,M] -> {w [R,M], used [U] int64
// (flat indices r*M+i of the samples with w > min_weight, ray by ray; every sample when
// min_weight <= 0), ray_start [R+1] int64 (ray r's entries of used)}.
std::vector<at::Tensor> bell_weights(const at::Tensor& sdf, const at::Tensor& z, double truncation,
                                     double delta, double min_weight, int n_threads);

// Composited colour and depth and the losses of losses.py::total_loss that depend on them:
// {terms [4] = (L_color, L_depth, L_sdf, L_fs), rgb [R,3], depth [R], counts [3] = (valid rays,
// near samples, front samples)}. rgb_used [U,3]: the decoded colours of the used samples;
// color [R,3], depth [R] metres (0 = invalid), scale [R] (undefined: 1).
std::vector<at::Tensor> render_loss_forward(const at::Tensor& sdf, const at::Tensor& z,
                                            const at::Tensor& w, const at::Tensor& used,
                                            const at::Tensor& ray_start,
                                            const at::Tensor& rgb_used, const at::Tensor& color,
                                            const at::Tensor& depth, const at::Tensor& scale,
                                            double truncation, int n_threads);

// Its backward from the terms' gradients g_terms [4] -> {g_sdf [R,M], g_rgb_used [U,3]}.
std::vector<at::Tensor> render_loss_backward(
    const at::Tensor& g_terms, const at::Tensor& sdf, const at::Tensor& z, const at::Tensor& w,
    const at::Tensor& used, const at::Tensor& ray_start, const at::Tensor& rgb_used,
    const at::Tensor& color, const at::Tensor& depth, const at::Tensor& scale,
    const at::Tensor& rgb, const at::Tensor& depth_r, const at::Tensor& counts, double truncation,
    double delta, int n_threads);

}  // namespace nis_enc
