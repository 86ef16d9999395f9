// Projective point-to-plane association (the compiled form of PlaneTarget.match, float64),
// and frame-to-frame odometry's Gauss-Newton loop on it (FrameOdometry._gauss_newton).
//
// Every float operation follows plane_target.py's numpy reference in the same order: the
// projection, round-half-to-even pixel choice (nearbyint), the central-difference normal of
// the back-projected +-1 pixel neighbours, its orientation towards the reference camera, the
// 3-D distance gate and the signed distance along the world normal. The rigid transforms are
// written out as three products summed left to right, where numpy's matmul may sum in another
// order: results agree to float64 rounding.
#include "plane_match.h"

#include <algorithm>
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

// The association of one world point qi [3]: true with its signed distance *r and world
// unit normal nw [3] when it lands on a usable reference pixel within max_distance.
bool match_point(const double* dep, int64_t H, int64_t W, const double* pose, const double* inv,
                 const Pinhole& cam, const double* qi, double max_distance, double edge_jump, double* r,
                 double* nw) {
  double p[3];
  rigid(inv, qi, p);
  const double z = p[2];
  if (!(z > 1e-6)) return false;  // NaN too
  const double u = std::nearbyint(cam.fx * p[0] / z + cam.cx);
  const double v = std::nearbyint(cam.fy * p[1] / z + cam.cy);
  if (!(u >= 1 && u <= W - 2 && v >= 1 && v <= H - 2)) return false;
  const int64_t iu = static_cast<int64_t>(u), iv = static_cast<int64_t>(v);
  const double d0 = dep[iv * W + iu];
  const double nb[4] = {dep[iv * W + iu - 1], dep[iv * W + iu + 1], dep[(iv - 1) * W + iu], dep[(iv + 1) * W + iu]};
  if (!(d0 > 0)) return false;
  bool good = true;
  for (double d : nb) good &= d > 0 && std::abs(d - d0) <= edge_jump * d0;
  if (!good) return false;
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
  if (!(norm > 1e-12)) return false;
  for (double& x : c) x = x / norm;
  if (c[0] * x0[0] + c[1] * x0[1] + c[2] * x0[2] > 0) {
    for (double& x : c) x = -x;
  }
  double xw[3], diff[3];
  rigid(pose, x0, xw);
  rotate(pose, c, nw);
  for (int j = 0; j < 3; ++j) diff[j] = qi[j] - xw[j];
  if (!(std::sqrt(diff[0] * diff[0] + diff[1] * diff[1] + diff[2] * diff[2]) <= max_distance)) return false;
  *r = nw[0] * diff[0] + nw[1] * diff[1] + nw[2] * diff[2];
  return true;
}

// exp of a left twist xi = (rho, phi) [6] into T [4,4] row-major, as lie.se3_exp_np.
void se3_exp(const double* xi, double* T) {
  const double* rho = xi;
  const double* phi = xi + 3;
  const double theta2 = phi[0] * phi[0] + phi[1] * phi[1] + phi[2] * phi[2];
  double a, b, c;
  if (theta2 < 1e-8) {
    a = 1 - theta2 / 6;
    b = 0.5 - theta2 / 24;
    c = 1.0 / 6 - theta2 / 120;
  } else {
    const double theta = std::sqrt(theta2);
    a = std::sin(theta) / theta;
    b = (1 - std::cos(theta)) / theta2;
    c = (theta - std::sin(theta)) / (theta2 * theta);
  }
  const double k[9] = {0, -phi[2], phi[1], phi[2], 0, -phi[0], -phi[1], phi[0], 0};
  double k2[9];
  for (int i = 0; i < 3; ++i)
    for (int j = 0; j < 3; ++j) k2[3 * i + j] = k[3 * i] * k[j] + k[3 * i + 1] * k[3 + j] + k[3 * i + 2] * k[6 + j];
  for (int i = 0; i < 3; ++i) {
    double vrow[3];
    for (int j = 0; j < 3; ++j) {
      const double id = i == j ? 1.0 : 0.0;
      T[4 * i + j] = id + a * k[3 * i + j] + b * k2[3 * i + j];
      vrow[j] = id + b * k[3 * i + j] + c * k2[3 * i + j];
    }
    T[4 * i + 3] = vrow[0] * rho[0] + vrow[1] * rho[1] + vrow[2] * rho[2];
  }
  T[12] = T[13] = T[14] = 0.0;
  T[15] = 1.0;
}

// x [6] solving A x = b for a symmetric positive definite A [6,6] (Cholesky); false when A
// is not positive definite.
bool solve_spd6(const double* A, const double* b, double* x) {
  double L[36] = {0};
  for (int i = 0; i < 6; ++i) {
    for (int j = 0; j <= i; ++j) {
      double sum = A[6 * i + j];
      for (int k = 0; k < j; ++k) sum -= L[6 * i + k] * L[6 * j + k];
      if (i == j) {
        if (!(sum > 0)) return false;
        L[6 * i + i] = std::sqrt(sum);
      } else {
        L[6 * i + j] = sum / L[6 * j + j];
      }
    }
  }
  double y[6];
  for (int i = 0; i < 6; ++i) {
    double sum = b[i];
    for (int k = 0; k < i; ++k) sum -= L[6 * i + k] * y[k];
    y[i] = sum / L[6 * i + i];
  }
  for (int i = 5; i >= 0; --i) {
    double sum = y[i];
    for (int k = i + 1; k < 6; ++k) sum -= L[6 * k + i] * x[k];
    x[i] = sum / L[6 * i + i];
  }
  return true;
}

void inverse_rigid(const double* T, double* out) {
  for (int i = 0; i < 3; ++i) {
    for (int j = 0; j < 3; ++j) out[4 * i + j] = T[4 * j + i];
    out[4 * i + 3] = -(T[i] * T[3] + T[4 + i] * T[7] + T[8 + i] * T[11]);
  }
  out[12] = out[13] = out[14] = 0.0;
  out[15] = 1.0;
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
    double ri, nw[3];
    if (!match_point(dep, H, W, pose, inv, cam, qp + 3 * i, max_distance, edge_jump, &ri, nw)) continue;
    okp[i] = true;
    rp[m] = ri;
    for (int j = 0; j < 3; ++j) np_[3 * m + j] = nw[j];
    ++m;
  }
  return {ok, r.narrow(0, 0, m), n.narrow(0, 0, m)};
}

at::Tensor odometry_align(const at::Tensor& depth, const at::Tensor& c2w, const at::Tensor& intr,
                          const at::Tensor& points, const at::Tensor& init, int64_t iterations,
                          double max_distance, double huber, double damping, double edge_jump) {
  check_f64(depth, "depth");
  check_f64(c2w, "c2w");
  check_f64(intr, "intr");
  check_f64(points, "points");
  check_f64(init, "init");
  TORCH_CHECK(depth.dim() == 2, "depth must be [H,W]");
  TORCH_CHECK(c2w.sizes() == at::IntArrayRef({4, 4}) && init.sizes() == at::IntArrayRef({4, 4}),
              "c2w and init must be [4,4]");
  TORCH_CHECK(intr.numel() == 4, "intr must be (fx, fy, cx, cy)");
  TORCH_CHECK(points.dim() == 2 && points.size(1) == 3, "points must be [N,3]");
  const int64_t H = depth.size(0), W = depth.size(1), N = points.size(0);
  const double* dep = depth.data_ptr<double>();
  const double* ref = c2w.data_ptr<double>();
  double inv[16];
  inverse_rigid(ref, inv);
  const double* k = intr.data_ptr<double>();
  const Pinhole cam{k[0], k[1], k[2], k[3]};
  const double* pts = points.data_ptr<double>();
  at::Tensor out = init.clone();
  double* pose = out.data_ptr<double>();
  double distance = max_distance;
  for (int64_t it = 0; it < iterations; ++it) {
    double hess[36] = {0}, g[6] = {0};
    int64_t matched = 0;
    for (int64_t i = 0; i < N; ++i) {
      const double* pc = pts + 3 * i;
      double q[3], r, n[3];
      rigid(pose, pc, q);
      if (!match_point(dep, H, W, ref, inv, cam, q, distance, edge_jump, &r, n)) continue;
      ++matched;
      const double a = std::abs(r);
      const double w = 1.0 / (pc[2] * pc[2]) * (a <= huber ? 1.0 : huber / std::max(a, 1e-12));
      const double jac[6] = {n[0], n[1], n[2], q[1] * n[2] - q[2] * n[1], q[2] * n[0] - q[0] * n[2],
                             q[0] * n[1] - q[1] * n[0]};
      for (int u = 0; u < 6; ++u) {
        g[u] += w * jac[u] * r;
        for (int v = 0; v <= u; ++v) hess[6 * u + v] += w * jac[u] * jac[v];
      }
    }
    if (matched < 6) break;
    double dmax = 0.0;
    for (int u = 0; u < 6; ++u) {
      for (int v = 0; v < u; ++v) hess[6 * v + u] = hess[6 * u + v];
      dmax = std::max(dmax, hess[7 * u]);
    }
    if (!(dmax > 0)) break;
    // Levenberg-style damping keeps the directions the planes leave free where they are
    for (int u = 0; u < 6; ++u) hess[7 * u] += damping * std::max(hess[7 * u], 1e-6 * dmax);
    double step[6];
    if (!solve_spd6(hess, g, step)) break;
    double tn = 0.0, rn = 0.0, smax = 0.0;
    for (int u = 0; u < 6; ++u) {
      step[u] = -step[u];
      (u < 3 ? tn : rn) += step[u] * step[u];
      smax = std::max(smax, std::abs(step[u]));
    }
    const double scale = std::max({std::sqrt(tn) / (0.5 * max_distance), std::sqrt(rn) / 0.1, 1.0});
    double xi[6], T[16], next[16];
    for (int u = 0; u < 6; ++u) xi[u] = step[u] / scale;
    se3_exp(xi, T);
    for (int i = 0; i < 4; ++i)
      for (int j = 0; j < 4; ++j)
        next[4 * i + j] = T[4 * i] * pose[j] + T[4 * i + 1] * pose[4 + j] + T[4 * i + 2] * pose[8 + j] +
                          T[4 * i + 3] * pose[12 + j];
    std::copy(next, next + 16, pose);
    distance = std::max(0.5 * max_distance, distance * 0.8);  // tighter association as it converges
    if (smax < 1e-5) break;
  }
  return out;
}

}  // namespace nis_enc
