// The tracker's inner loop on a frozen map: the SDF of camera points and its gradient w.r.t.
// the points, for one Gauss-Newton step. Encoding forward, positional encoding, the geometry
// MLP's SDF output, then the chain rule back to the points (the encoding's position-only
// backward) -- in one call instead of ~100 small autograd operations. Mirrors
// model.py::ImplicitMap.geometry float for float where the reference's rounding order is
// fixed (the PE angles, sin/cos through ATen); the dot products may sum in another order.
#include "sdf_head.h"

#include <cmath>

namespace nis_enc {

std::vector<at::Tensor> sdf_head(const Problem& p, ForwardFn forward, BackwardFn backward,
                                 const at::Tensor& x, const at::Tensor& lo,
                                 const at::Tensor& extent, const at::Tensor& powers,
                                 const at::Tensor& phase, const at::Tensor& w1,
                                 const at::Tensor& b1, const at::Tensor& w2, double b2) {
  const int64_t N = p.n_points, LF = (int64_t)p.n_levels * p.n_features;
  const int64_t C = powers.size(0), P = 3 * C, D = P + LF, H = w1.size(0);
  const float pi = (float)M_PI;
  const float* xp = x.data_ptr<float>();
  const float* lop = lo.data_ptr<float>();
  const float* ext = extent.data_ptr<float>();
  const float* pw = powers.data_ptr<float>();
  const float* ph = phase.data_ptr<float>();

  // Positional encoding: the angles as the reference rounds them, sin and cos through ATen.
  at::Tensor ang = at::empty({N, P}, x.options());
  float* a = ang.data_ptr<float>();
  for (int64_t n = 0; n < N; ++n) {
    for (int ax = 0; ax < 3; ++ax) {
      const float xn = (xp[3 * n + ax] - lop[ax]) / ext[ax];
      float* row = a + n * P + ax * C;
      for (int64_t c = 0; c < C; ++c) row[c] = (xn * pw[c]) * pi + ph[c];
    }
  }
  const at::Tensor pe = at::sin(ang);
  const at::Tensor dpe = at::cos(ang);

  at::Tensor feats = at::empty({N, LF}, x.options());
  forward(p, feats.data_ptr<float>());
  const at::Tensor h = at::addmm(b1, at::cat({pe, feats}, 1), w1.t());  // [N,H]

  // SDF = w2 . relu(h) + b2; its gradient w.r.t. h, then w.r.t. the MLP input.
  at::Tensor sdf = at::empty({N}, x.options());
  at::Tensor gh = at::empty({N, H}, x.options());
  const float* hp = h.data_ptr<float>();
  const float* w2p = w2.data_ptr<float>();
  float* sp = sdf.data_ptr<float>();
  float* ghp = gh.data_ptr<float>();
  for (int64_t n = 0; n < N; ++n) {
    float s = 0.0f;
    for (int64_t j = 0; j < H; ++j) {
      const float v = hp[n * H + j];
      const float on = (float)(v > 0.0f);  // arithmetic, not a branch: the signs are random
      s += (v * on) * w2p[j];
      ghp[n * H + j] = on * w2p[j];
    }
    sp[n] = s + (float)b2;
  }
  const at::Tensor gin = at::mm(gh, w1);  // [N,D]: d sdf / d [PE, features]

  at::Tensor grad = at::empty({N, 3}, x.options());
  float* gp = grad.data_ptr<float>();
  const float* gi = gin.data_ptr<float>();
  backward(p, gi + P, D, nullptr, gp);  // the features' part, from the encoding kernel
  const float* dp = dpe.data_ptr<float>();
  for (int64_t n = 0; n < N; ++n) {
    for (int ax = 0; ax < 3; ++ax) {
      const int64_t o = n * P + ax * C;
      float s = 0.0f;
      for (int64_t c = 0; c < C; ++c) s += (gi[n * D + ax * C + c] * dp[o + c] * pi) * pw[c];
      gp[3 * n + ax] += s / ext[ax];
    }
  }
  return {sdf, grad};
}

}  // namespace nis_enc
