// The geometry MLP of a mapping iteration over all N sample points (see geometry_mlp.cpp):
// h = relu(w1 [PE, features] + b1), SDF = w2[0] . h + b2[0], and its backward to the weights
// and the MLP input. The latent outputs (w2 rows 1..) are needed at the few weighing samples
// only; the caller computes them and their backward with dense products on those rows.
#pragma once

#include <ATen/ATen.h>

#include <vector>

namespace nis_enc {

// Widest hidden layer the kernels take (the Python side checks it too: fused_mapping.py).
constexpr int64_t kMaxMlpHidden = 64;

// Hidden width as the kernels store it: H rounded up to a multiple of 8 (zero columns).
inline int64_t mlp_padded_hidden(int64_t H) { return (H + 7) / 8 * 8; }

// pe [N,P], feats [N,LF] (the MLP input [pe, feats]), w1 [H,P+LF], b1 [H], w2 [O,H], b2 [O]
// (H <= kMaxMlpHidden) -> {sdf [N], hr [N,Hp] = relu(h), padded with zero columns}.
std::vector<at::Tensor> mlp_forward(const at::Tensor& pe, const at::Tensor& feats,
                                    const at::Tensor& w1, const at::Tensor& b1,
                                    const at::Tensor& w2, const at::Tensor& b2, int n_threads);

// Backward from g_sdf [N] and, at the used rows used [U] int64 (ascending), the gradient
// w.r.t. h pulled back from the latent outputs g_h_used [U,H] and the gradient w.r.t. the
// features g_feats_used [U,LF] (each undefined: none) -> {g_w1 [H,P+LF], g_b1 [H],
// g_w2_sdf [H] (w2 row 0), g_b2_sdf [1], g_feats [N,LF16], g_pe [N,P16] (undefined unless
// need_pe)}: the gradients w.r.t. the features and the PE, rows padded to a multiple of 16.
std::vector<at::Tensor> mlp_backward(const at::Tensor& g_sdf, const at::Tensor& used,
                                     const at::Tensor& g_h_used, const at::Tensor& g_feats_used,
                                     const at::Tensor& pe, const at::Tensor& feats,
                                     const at::Tensor& hr, const at::Tensor& w1,
                                     const at::Tensor& w2, bool need_pe, int n_threads);

// Row stride of the input gradients mlp_backward returns: n rounded up to a multiple of 16.
inline int64_t mlp_grad_stride(int64_t n) { return (n + 15) / 16 * 16; }

}  // namespace nis_enc
