// The MLPs of a mapping iteration (see geometry_mlp.cpp): the geometry head over all N sample
// points, h = relu(w1 [PE, features] + b1) and SDF = w2[0] . h + b2[0], and the decoders'
// hidden layers at the weighing samples, with their backward to the weights and the inputs.
// Layer two's other outputs (the latent, colours, class logits: few rows or few columns) are
// left to dense products by the caller.
#pragma once

#include <ATen/ATen.h>

#include <vector>

namespace nis_enc {

// Widest hidden layer the kernels take (the Python side checks it too: fused_mapping.py).
constexpr int64_t kMaxMlpHidden = 64;

// Hidden width as the kernels store it: H rounded up to a multiple of 8 (zero columns).
inline int64_t mlp_padded_hidden(int64_t H) { return (H + 7) / 8 * 8; }

// Layer one of an MLP on the input [a [N,A], b [N,B]]: w1 [H,A+B], b1 [H] (H <= kMaxMlpHidden)
// -> {out [N] = w2[0] . hr + b2[0] (undefined when w2 is), hr [N,Hp] = relu(h), padded with
// zero columns}; w2 [O,H], b2 [O] or undefined (the caller runs layer two).
std::vector<at::Tensor> mlp_forward(const at::Tensor& a, const at::Tensor& b,
                                    const at::Tensor& w1, const at::Tensor& b1,
                                    const at::Tensor& w2, const at::Tensor& b2, int n_threads);

// Its backward. d loss / d h (before the ReLU) of row n: g_out[n] w2[0] (g_out [N] or
// undefined) plus, at the rows in used [U] int64 (ascending; undefined: every row), that
// row's entry of g_h_used [U,H] (or undefined); g_b_used [U,B] (or undefined) adds to the
// gradient w.r.t. b at those rows -> {g_w1 [H,A+B], g_b1 [H], g_w2 row 0 [H] and g_b2[0] [1]
// (from g_out), g_a [N,A16], g_b [N,B16] (each undefined unless needed)}: the input
// gradients' rows padded to a multiple of 16 (mlp_grad_stride).
std::vector<at::Tensor> mlp_backward(const at::Tensor& g_out, const at::Tensor& used,
                                     const at::Tensor& g_h_used, const at::Tensor& g_b_used,
                                     const at::Tensor& a, const at::Tensor& b,
                                     const at::Tensor& hr, const at::Tensor& w1,
                                     const at::Tensor& w2, bool need_a, bool need_b,
                                     int n_threads);

// Row stride of the input gradients mlp_backward returns: n rounded up to a multiple of 16.
inline int64_t mlp_grad_stride(int64_t n) { return (n + 15) / 16 * 16; }

}  // namespace nis_enc
