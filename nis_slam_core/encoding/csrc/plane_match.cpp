// Projective point-to-plane association (the compiled form of PlaneTarget.match, float64).
//
// Every float operation follows plane_target.py's numpy reference in the same order: the
// projection, round-half-to-even pixel choice (nearbyint), the central-difference normal of
// the back-projected +-1 pixel neighbours, its orientation towards the reference camera, the
// 3-D distance gate and the signed distance along the world normal. The rigid transforms are
// written out as three products summed left to right, where numpy's matmul may sum in another
// order: results agree to float64 rounding.
#include "plane_match.h"

#include <cmath>

namespace nis_enc {

namespace {

struct Pinhole {
  double fx, fy, cx, cy;
  // z * ((u - cx) / fx, (v - cy) / fy, 1), as geometry.backproject_pixels
  inline void backproject(double u, double v, double z, double* out) const {
    out[0] = (u - cx) / fx * z;
    out[1] = (v - cy) / fy * z;
    out[2] = 1.0 * z;
  }
};

inline void rigid(const double* T, const double* x, double* out) {
  for (int j = 0; j < 3; ++j) out[j] = x[0] * T[4 * j] + x[1] * T[4 * j + 1] + x[2] * T[4 * j + 2] + T[4 * j + 3];
}

inline void rotate(const double* T, const double* x, double* out) {
  for (int j = 0; j < 3; ++j) out[j] = x[0] * T[4 * j] + x[1] * T[4 * j + 1] + x[2] * T[4 * j + 2];
}

void check_f64(const at::Tensor& t, const char* name) {
  TORCH_CHECK(t.device().is_cpu() && t.scalar_type() == at::kDouble && t.is_contiguous(), name,
              " must be a contiguous float64 CPU tensor");
}

}  // namespace

std::vector<at::Tensor> plane_match(const at::Tensor& depth, const at::Tensor& c2w, const at::Tensor& w2c,
                                    const at::Tensor& intr, const at::Tensor& q, double max_distance,
                                    double edge_jump) {
  check_f64(depth, "depth");
  check_f64(c2w, "c2w");
  check_f64(w2c, "w2c");
  check_f64(intr, "intr");
  check_f64(q, "q");
  TORCH_CHECK(depth.dim() == 2, "depth must be [H,W]");
  TORCH_CHECK(c2w.sizes() == at::IntArrayRef({4, 4}) && w2c.sizes() == at::IntArrayRef({4, 4}),
              "c2w and w2c must be [4,4]");
  TORCH_CHECK(intr.numel() == 4, "intr must be (fx, fy, cx, cy)");
  TORCH_CHECK(q.dim() == 2 && q.size(1) == 3, "q must be [N,3]");
  const int64_t H = depth.size(0), W = depth.size(1), N = q.size(0);
  const double* dep = depth.data_ptr<double>();
  const double* pose = c2w.data_ptr<double>();
  const double* inv = w2c.data_ptr<double>();
  const double* k = intr.data_ptr<double>();
  const Pinhole cam{k[0], k[1], k[2], k[3]};
  const double* qp = q.data_ptr<double>();
  at::Tensor ok = at::zeros({N}, at::kBool);
  at::Tensor r = at::empty({N}, at::kDouble);
  at::Tensor n = at::empty({N, 3}, at::kDouble);
  bool* okp = ok.data_ptr<bool>();
  double* rp = r.data_ptr<double>();
  double* np_ = n.data_ptr<double>();
  int64_t m = 0;
  for (int64_t i = 0; i < N; ++i) {
    const double* qi = qp + 3 * i;
    double p[3];
    rigid(inv, qi, p);
    const double z = p[2];
    if (!(z > 1e-6)) continue;  // NaN too
    const double u = std::nearbyint(cam.fx * p[0] / z + cam.cx);
    const double v = std::nearbyint(cam.fy * p[1] / z + cam.cy);
    if (!(u >= 1 && u <= W - 2 && v >= 1 && v <= H - 2)) continue;
    const int64_t iu = static_cast<int64_t>(u), iv = static_cast<int64_t>(v);
    const double d0 = dep[iv * W + iu];
    const double nb[4] = {dep[iv * W + iu - 1], dep[iv * W + iu + 1], dep[(iv - 1) * W + iu], dep[(iv + 1) * W + iu]};
    if (!(d0 > 0)) continue;
    bool good = true;
    for (double d : nb) good &= d > 0 && std::abs(d - d0) <= edge_jump * d0;
    if (!good) continue;
    double x0[3], a[3], b[3], tu[3], tv[3];
    cam.backproject(u, v, d0, x0);
    cam.backproject(u + 1, v, nb[1], a);
    cam.backproject(u - 1, v, nb[0], b);
    for (int j = 0; j < 3; ++j) tu[j] = a[j] - b[j];
    cam.backproject(u, v + 1, nb[3], a);
    cam.backproject(u, v - 1, nb[2], b);
    for (int j = 0; j < 3; ++j) tv[j] = a[j] - b[j];
    double c[3] = {tu[1] * tv[2] - tu[2] * tv[1], tu[2] * tv[0] - tu[0] * tv[2], tu[0] * tv[1] - tu[1] * tv[0]};
    const double norm = std::sqrt(c[0] * c[0] + c[1] * c[1] + c[2] * c[2]);
    if (!(norm > 1e-12)) continue;
    for (double& x : c) x = x / norm;
    if (c[0] * x0[0] + c[1] * x0[1] + c[2] * x0[2] > 0) {
      for (double& x : c) x = -x;
    }
    double xw[3], nw[3], diff[3];
    rigid(pose, x0, xw);
    rotate(pose, c, nw);
    for (int j = 0; j < 3; ++j) diff[j] = qi[j] - xw[j];
    if (!(std::sqrt(diff[0] * diff[0] + diff[1] * diff[1] + diff[2] * diff[2]) <= max_distance)) continue;
    okp[i] = true;
    rp[m] = nw[0] * diff[0] + nw[1] * diff[1] + nw[2] * diff[2];
    for (int j = 0; j < 3; ++j) np_[3 * m + j] = nw[j];
    ++m;
  }
  return {ok, r.narrow(0, 0, m), n.narrow(0, 0, m)};
}

}  // namespace nis_enc
