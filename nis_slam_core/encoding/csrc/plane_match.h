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

// Frame-to-frame odometry (FrameOdometry.align's Gauss-Newton loop): camera points [N,3]
// (float64, metres) of a frame, from the pose init [4,4], aligned to the tangent planes of
// the reference depth [H,W] at c2w [4,4] for up to ``iterations`` Huber-weighted,
// 1/z^2-weighted point-to-plane steps on the left SE(3) update (damped by ``damping`` x the
// diagonal; each step capped to half of max_distance and 0.1 rad; the association radius
// shrinks from max_distance to half of it). Returns the pose [4,4].
at::Tensor odometry_align(const at::Tensor& depth, const at::Tensor& c2w, const at::Tensor& intr,
                          const at::Tensor& points, const at::Tensor& init, int64_t iterations,
                          double max_distance, double huber, double damping, double edge_jump);

}  // namespace nis_enc
