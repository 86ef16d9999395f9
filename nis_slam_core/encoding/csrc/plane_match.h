// Projective point-to-plane association against one depth frame (see plane_target.py).
#pragma once

#include <torch/extension.h>

#include <vector>

namespace nis_enc {

// q [N,3] world points (float64) against the reference depth [H,W] (float64, metres, 0 =
// invalid) seen by a pinhole camera intr = (fx, fy, cx, cy) at camera-to-world c2w [4,4]
// (w2c [4,4] its inverse). Returns {ok [N] bool, r [M] signed point-to-plane distances,
// n [M,3] world unit normals}, M = ok.sum(), in the order of ok's true entries.
std::vector<at::Tensor> plane_match(const at::Tensor& depth, const at::Tensor& c2w, const at::Tensor& w2c,
                                    const at::Tensor& intr, const at::Tensor& q, double max_distance,
                                    double edge_jump);

}  // namespace nis_enc
