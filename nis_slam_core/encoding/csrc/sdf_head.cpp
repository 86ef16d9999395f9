// The tracker's inner loop on a frozen map: the SDF of camera points and its gradient w.r.t.
// the points, for one Gauss-Newton step. Encoding forward, positional encoding, the geometry
// MLP's SDF output, then the chain rule back to the points (the encoding's position-only
// backward) -- in one call instead of ~100 small autograd operations. Mirrors
// model.py::ImplicitMap.geometry float for float where the reference's rounding order is
// fixed (the PE angles, sin through ATen); the dot products may sum in another order, and the
// PE derivative is taken from the partner channel (d sin / d a = cos, d cos / d a = -sin) rather
// than from a cosine of each angle: the two differ by the angle's float rounding.
#include "sdf_head.h"

#include <cmath>

namespace nis_enc {

std::vector<at::Tensor> sdf_head(const Problem& p, ForwardFn forward, BackwardFn backward,
                                 const at::Tensor& x, const at::Tensor& lo,
                                 const at::Tensor& extent, const at::Tensor& powers,
                                 const at::Tensor& phase, const at::Tensor& w1,
                                 const at::Tensor& b1, const at::Tensor& w2, double b2,
                                 bool need_grad) {
  const int64_t N = p.n_points, LF = (int64_t)p.n_levels * p.n_features;
  const int64_t C = powers.size(0), P = 3 * C, D = P + LF, H = w1.size(0);
  const float pi = (float)M_PI;
  const float* xp = x.data_ptr<float>();
  const float* lop = lo.data_ptr<float>();
  const float* ext = extent.data_ptr<float>();
  const float* pw = powers.data_ptr<float>();
  const float* ph = phase.data_ptr<float>();

  // Positional encoding: the angles as the reference rounds them, sin through ATen.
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

  at::Tensor feats = at::empty({N, LF}, x.options());
  forward(p, feats.data_ptr<float>());
  // h = w1 [PE, features] + b1 [N,H], as two products on w1's column blocks (no concatenation).
  at::Tensor h = at::addmm(b1, pe, w1.narrow(1, 0, P).t());
  h.addmm_(feats, w1.narrow(1, P, LF).t());

  // SDF = w2 . relu(h) + b2; its gradient w.r.t. h, then w.r.t. the MLP input.
  at::Tensor sdf = at::empty({N}, x.options());
  at::Tensor gh = need_grad ? at::empty({N, H}, x.options()) : at::Tensor();
  const float* hp = h.data_ptr<float>();
  const float* w2p = w2.data_ptr<float>();
  float* sp = sdf.data_ptr<float>();
  float* ghp = need_grad ? gh.data_ptr<float>() : nullptr;
  for (int64_t n = 0; n < N; ++n) {
    float s = 0.0f;
    for (int64_t j = 0; j < H; ++j) {
      const float v = hp[n * H + j];
      const float on = (float)(v > 0.0f);  // arithmetic, not a branch: the signs are random
      s += (v * on) * w2p[j];
      if (ghp != nullptr) ghp[n * H + j] = on * w2p[j];
    }
    sp[n] = s + (float)b2;
  }
  if (!need_grad) return {sdf, at::Tensor()};
  const at::Tensor gin = at::mm(gh, w1);  // [N,D]: d sdf / d [PE, features]

  at::Tensor grad = at::empty({N, 3}, x.options());
  float* gp = grad.data_ptr<float>();
  const float* gi = gin.data_ptr<float>();
  backward(p, gi + P, D, nullptr, gp);  // the features' part, from the encoding kernel
  const float* pp = pe.data_ptr<float>();
  for (int64_t n = 0; n < N; ++n) {
    for (int ax = 0; ax < 3; ++ax) {
      const float* g = gi + n * D + ax * C;
      const float* v = pp + n * P + ax * C;
      float s = 0.0f;  // channels (sin a, cos a) per power: d/da = (cos a, -sin a)
      for (int64_t c = 0; c < C; c += 2) s += (g[c] * v[c + 1] - g[c + 1] * v[c]) * pi * pw[c];
      gp[3 * n + ax] += s / ext[ax];
    }
  }
  return {sdf, grad};
}

}  // namespace nis_enc
