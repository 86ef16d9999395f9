// The geometry head's signed distance and its gradient w.r.t. the points in one call (see
// sdf_head.cpp). Uses ATen for the dense parts; the encoding kernels come as function pointers.
#pragma once

#include <ATen/ATen.h>

#include <vector>

#include "common.h"

namespace nis_enc {

using ForwardFn = void (*)(const Problem&, float*);
using BackwardFn = void (*)(const Problem&, const float*, int64_t, float*, float*);

// Points p.x [N,3] (world metres) -> {sdf [N], d sdf / d x [N,3] (undefined unless need_grad)} of
// mlp([PE((x - lo) / extent), encoding(x)]) output 0, the MLP being
// linear(w1 [H,D], b1 [H]) -> ReLU -> dot(w2 [H]) + b2; PE channels sin((xn * powers) * pi +
// phase) per axis (powers, phase [2n]: pairs of equal powers with phases 0 and pi/2, i.e. sine
// and cosine). x, lo, extent, powers, phase, w1, b1, w2: float32 CPU.
std::vector<at::Tensor> sdf_head(const Problem& p, ForwardFn forward, BackwardFn backward,
                                 const at::Tensor& x, const at::Tensor& lo,
                                 const at::Tensor& extent, const at::Tensor& powers,
                                 const at::Tensor& phase, const at::Tensor& w1,
                                 const at::Tensor& b1, const at::Tensor& w2, double b2,
                                 bool need_grad);

}  // namespace nis_enc
