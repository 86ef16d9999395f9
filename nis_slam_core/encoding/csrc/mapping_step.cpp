// The mapping iteration's hot path, forward and backward, in a handful of compiled calls instead
// of ~200 small autograd operations: the geometry head (encoding + PE -> MLP -> SDF and latent)
// with its gradients w.r.t. the table, the MLP weights and the points; the normalised bell
// weights; the composited colour and depth with the depth / colour / SDF / free-space losses
// and their gradients w.r.t. the SDF and the decoded colours. Dense products go through ATen
// (BLAS); everything per sample or per ray is a plain OpenMP loop. Mirrors model.py (geometry),
// render.py (bell_weights, render_rays) and losses.py (total_loss) up to float rounding: sums
// run in another order and the reductions accumulate in double.
#include "mapping_step.h"

#include "geometry_mlp.h"

#include <omp.h>

#include <cmath>
#include <limits>

namespace nis_enc {
namespace {

// Per-thread partial sums reduced in thread order: deterministic for a given thread count.
struct Partials {
  explicit Partials(int n_threads, int n_values) : n(n_values), v((size_t)n_threads * n_values, 0.0) {}
  double* of(int t) { return v.data() + (size_t)t * n; }
  double total(int k, int n_threads) const {
    double s = 0.0;
    for (int t = 0; t < n_threads; ++t) s += v[(size_t)t * n + k];
    return s;
  }
  int n;
  std::vector<double> v;
};

// The PE layout geometry_forward's recurrence assumes (positional.py): channel pairs (sine,
// cosine) of 2^0, 2^1, ... pi t, i.e. powers 1, 1, 2, 2, 4, 4, ... and phases 0, pi/2, ...
void check_powers_of_two(const at::Tensor& powers, const at::Tensor& phase) {
  const int64_t C = powers.size(0);
  TORCH_CHECK(C % 2 == 0 && phase.size(0) == C, "the positional encoding must come in (sin, cos) pairs");
  const float* pw = powers.data_ptr<float>();
  const float* ph = phase.data_ptr<float>();
  for (int64_t c = 0; c < C; c += 2) {
    TORCH_CHECK(pw[c] == std::ldexp(1.0f, (int)(c / 2)) && pw[c + 1] == pw[c] && ph[c] == 0.0f &&
                    ph[c + 1] == (float)(M_PI / 2),
                "the fused geometry kernel takes the positional encoding's powers of two only");
  }
}

}  // namespace

std::vector<at::Tensor> geometry_forward(const Problem& p, ForwardFn forward, const at::Tensor& x,
                                         const at::Tensor& lo, const at::Tensor& extent,
                                         const at::Tensor& powers, const at::Tensor& phase,
                                         const at::Tensor& w1, const at::Tensor& b1,
                                         const at::Tensor& w2, const at::Tensor& b2) {
  const int64_t N = p.n_points, LF = (int64_t)p.n_levels * p.n_features;
  const int64_t C = powers.size(0), P = 3 * C;
  check_powers_of_two(powers, phase);
  const float pi = (float)M_PI;
  const float* xp = x.data_ptr<float>();
  const float* lop = lo.data_ptr<float>();
  const float* ext = extent.data_ptr<float>();
  // PE: sine and cosine of the lowest frequency's angle per axis, through ATen, then the
  // double-angle recurrence up the powers of two. It is as close to the exact values as the
  // reference's per-channel sine of the float-rounded angle (~3e-5 at 2^7 pi), and differs
  // from it by up to ~2e-5.
  at::Tensor angle = at::empty({N, 3}, x.options());
  float* an = angle.data_ptr<float>();
#pragma omp parallel for schedule(static) num_threads(p.n_threads)
  for (int64_t n = 0; n < N; ++n) {
    for (int ax = 0; ax < 3; ++ax) an[3 * n + ax] = ((xp[3 * n + ax] - lop[ax]) / ext[ax]) * pi;
  }
  const at::Tensor sin0 = at::sin(angle), cos0 = at::cos(angle);
  const float* s0 = sin0.data_ptr<float>();
  const float* c0 = cos0.data_ptr<float>();
  at::Tensor pe = at::empty({N, P}, x.options());
  float* a = pe.data_ptr<float>();
#pragma omp parallel for schedule(static) num_threads(p.n_threads)
  for (int64_t n = 0; n < N; ++n) {
    for (int ax = 0; ax < 3; ++ax) {
      float sv = s0[3 * n + ax], cv = c0[3 * n + ax];
      float* row = a + n * P + ax * C;
      for (int64_t c = 0; c < C; c += 2) {
        row[c] = sv;
        row[c + 1] = cv;
        const float s2 = 2.0f * sv * cv;
        cv = (cv - sv) * (cv + sv);
        sv = s2;
      }
    }
  }
  at::Tensor feats = at::empty({N, LF}, x.options());
  forward(p, feats.data_ptr<float>());
  std::vector<at::Tensor> mlp = mlp_forward(pe, feats, w1, b1, w2, b2, p.n_threads);
  return {mlp[0], feats, pe, mlp[1]};
}

std::vector<at::Tensor> geometry_backward(const Problem& p, BackwardFn backward,
                                          const at::Tensor& g_sdf, const at::Tensor& used,
                                          const at::Tensor& g_latent_used,
                                          const at::Tensor& g_feats_used,
                                          const at::Tensor& extent, const at::Tensor& powers,
                                          const at::Tensor& w1, const at::Tensor& w2,
                                          const at::Tensor& pe, const at::Tensor& feats,
                                          const at::Tensor& hr, bool need_x) {
  const int64_t N = p.n_points, C = powers.size(0), P = 3 * C;
  const int64_t H = w1.size(0), O = w2.size(0);
  // The latent outputs live at the used rows only: their backward as dense products there.
  at::Tensor g_h_used, hr_used;
  if (g_latent_used.defined()) {
    g_h_used = at::mm(g_latent_used, w2.narrow(0, 1, O - 1));
    hr_used = hr.index_select(0, used).narrow(1, 0, H);
  }
  const std::vector<at::Tensor> m = mlp_backward(g_sdf, used, g_h_used, g_feats_used, pe, feats, hr,
                                                 w1, w2, need_x, true, p.n_threads);
  at::Tensor g_w2 = at::zeros({O, H}, g_sdf.options());
  at::Tensor g_b2 = at::zeros({O}, g_sdf.options());
  g_w2.select(0, 0).copy_(m[2]);
  g_b2.narrow(0, 0, 1).copy_(m[3]);
  if (g_latent_used.defined()) {
    g_w2.narrow(0, 1, O - 1).copy_(at::mm(g_latent_used.t(), hr_used));
    g_b2.narrow(0, 1, O - 1).copy_(g_latent_used.sum(0));
  }
  const at::Tensor& g_feats = m[5];
  at::Tensor g_table = at::zeros({(int64_t)p.offsets[p.n_levels], p.n_features}, g_sdf.options());
  at::Tensor g_x = need_x ? at::empty({N, 3}, g_sdf.options()) : at::Tensor();
  backward(p, g_feats.data_ptr<float>(), g_feats.size(1), g_table.data_ptr<float>(),
           need_x ? g_x.data_ptr<float>() : nullptr);
  if (need_x) {
    const int64_t gs = m[4].size(1);
    const float pi = (float)M_PI;
    const float* gi = m[4].data_ptr<float>();
    const float* pp = pe.data_ptr<float>();
    const float* pw = powers.data_ptr<float>();
    const float* ext = extent.data_ptr<float>();
    float* gp = g_x.data_ptr<float>();
#pragma omp parallel for schedule(static) num_threads(p.n_threads)
    for (int64_t n = 0; n < N; ++n) {
      for (int ax = 0; ax < 3; ++ax) {
        const float* g = gi + n * gs + ax * C;
        const float* v = pp + n * P + ax * C;
        float s = 0.0f;  // channels (sin a, cos a) per power: d/da = (cos a, -sin a)
        for (int64_t c = 0; c < C; c += 2) s += (g[c] * v[c + 1] - g[c + 1] * v[c]) * pi * pw[c];
        gp[3 * n + ax] += s / ext[ax];
      }
    }
  }
  return {g_x, g_table, m[0], m[1], g_w2, g_b2};
}

std::vector<at::Tensor> bell_weights(const at::Tensor& sdf, const at::Tensor& z, double truncation,
                                     double delta, double min_weight, int n_threads) {
  const int64_t R = sdf.size(0), M = sdf.size(1);
  const float tr = (float)truncation, d2 = (float)(delta * delta), mw = (float)min_weight;
  const bool all = min_weight <= 0.0;
  at::Tensor w = at::empty({R, M}, sdf.options());
  at::Tensor ray_start = at::empty({R + 1}, sdf.options().dtype(at::kLong));
  const float* sp = sdf.data_ptr<float>();
  const float* zp = z.data_ptr<float>();
  float* wp = w.data_ptr<float>();
  int64_t* rs = ray_start.data_ptr<int64_t>();
  rs[0] = 0;
#pragma omp parallel for schedule(static) num_threads(n_threads)
  for (int64_t r = 0; r < R; ++r) {
    const float* s = sp + r * M;
    const float* zz = zp + r * M;
    float* wr = wp + r * M;
    float limit = std::numeric_limits<float>::infinity();
    for (int64_t i = 0; i + 1 < M; ++i) {
      if (s[i] > 0.0f && s[i + 1] <= 0.0f) {
        limit = zz[i] + tr;
        break;
      }
    }
    float sum = 0.0f;
    for (int64_t i = 0; i < M; ++i) {
      const float sv = s[i] * tr;
      const bool keep = std::fabs(s[i]) < 1.0f && zz[i] <= limit;
      const float b = keep ? std::exp(-(sv * sv) / d2) : 0.0f;
      wr[i] = b;
      sum += b;
    }
    const float den = sum + 1e-8f;
    int64_t count = 0;
    for (int64_t i = 0; i < M; ++i) {
      wr[i] /= den;
      count += all || wr[i] > mw;
    }
    rs[r + 1] = count;
  }
  for (int64_t r = 0; r < R; ++r) rs[r + 1] += rs[r];
  at::Tensor used = at::empty({rs[R]}, ray_start.options());
  int64_t* up = used.data_ptr<int64_t>();
#pragma omp parallel for schedule(static) num_threads(n_threads)
  for (int64_t r = 0; r < R; ++r) {
    int64_t k = rs[r];
    for (int64_t i = 0; i < M; ++i) {
      if (all || wp[r * M + i] > mw) up[k++] = r * M + i;
    }
  }
  return {w, used, ray_start};
}

namespace {

// Pointers and sizes shared by the render-loss forward and backward.
struct RenderLossArgs {
  RenderLossArgs(const at::Tensor& sdf, const at::Tensor& z, const at::Tensor& w,
                 const at::Tensor& used, const at::Tensor& ray_start, const at::Tensor& rgb_used,
                 const at::Tensor& color, const at::Tensor& depth, const at::Tensor& scale,
                 double truncation)
      : R(sdf.size(0)), M(sdf.size(1)), tr((float)truncation), s(sdf.data_ptr<float>()),
        z(z.data_ptr<float>()), w(w.data_ptr<float>()), used(used.data_ptr<int64_t>()),
        rs(ray_start.data_ptr<int64_t>()), rgb_used(rgb_used.data_ptr<float>()),
        color(color.data_ptr<float>()), depth(depth.data_ptr<float>()),
        scale(scale.defined() ? scale.data_ptr<float>() : nullptr) {}
  // The sample's distance to the surface (metres, losses.py::sdf_losses): > tr in front of the
  // band, |.| <= tr inside it.
  float dist(int64_t r, int64_t i) const {
    float d = depth[r] - z[r * M + i];
    if (scale != nullptr) d = d * scale[r];
    return d;
  }
  int64_t R, M;
  float tr;
  const float *s, *z, *w;
  const int64_t *used, *rs;
  const float *rgb_used, *color, *depth, *scale;
};

}  // namespace

std::vector<at::Tensor> render_loss_forward(const at::Tensor& sdf, const at::Tensor& z,
                                            const at::Tensor& w, const at::Tensor& used,
                                            const at::Tensor& ray_start,
                                            const at::Tensor& rgb_used, const at::Tensor& color,
                                            const at::Tensor& depth, const at::Tensor& scale,
                                            double truncation, int n_threads) {
  const RenderLossArgs a(sdf, z, w, used, ray_start, rgb_used, color, depth, scale, truncation);
  const int64_t R = a.R, M = a.M;
  at::Tensor rgb = at::empty({R, 3}, sdf.options());
  at::Tensor depth_r = at::empty({R}, sdf.options());
  float* rgbp = rgb.data_ptr<float>();
  float* dp = depth_r.data_ptr<float>();
  const int nt = std::max(1, n_threads);
  Partials part(nt, 7);  // color, depth, sdf, fs sums; valid, near, front counts
#pragma omp parallel num_threads(nt)
  {
    double* acc = part.of(omp_get_thread_num());
#pragma omp for schedule(static)
    for (int64_t r = 0; r < R; ++r) {
      float c[3] = {0.0f, 0.0f, 0.0f};
      for (int64_t k = a.rs[r]; k < a.rs[r + 1]; ++k) {
        const float wk = a.w[a.used[k]];
        for (int j = 0; j < 3; ++j) c[j] += wk * a.rgb_used[3 * k + j];
      }
      float d = 0.0f;
      for (int64_t i = 0; i < M; ++i) d += a.w[r * M + i] * a.z[r * M + i];
      for (int j = 0; j < 3; ++j) {
        rgbp[3 * r + j] = c[j];
        const double e = (double)c[j] - a.color[3 * r + j];
        acc[0] += e * e;
      }
      dp[r] = d;
      if (!(a.depth[r] > 0.0f)) continue;
      const double ed = (double)d - a.depth[r];
      acc[1] += ed * ed;
      acc[4] += 1.0;
      for (int64_t i = 0; i < M; ++i) {
        const float dist = a.dist(r, i);
        const float sv = a.s[r * M + i];
        if (dist > a.tr) {
          const double e = (double)sv - 1.0;
          acc[3] += e * e;
          acc[6] += 1.0;
        } else if (std::fabs(dist) <= a.tr) {
          const double e = (double)(sv * a.tr) - dist;
          acc[2] += e * e;
          acc[5] += 1.0;
        }
      }
    }
  }
  at::Tensor terms = at::empty({4}, sdf.options());
  at::Tensor counts = at::empty({3}, sdf.options());
  float* tp = terms.data_ptr<float>();
  float* cp = counts.data_ptr<float>();
  for (int k = 0; k < 3; ++k) cp[k] = (float)part.total(4 + k, nt);
  tp[0] = (float)(part.total(0, nt) / (3.0 * std::max<int64_t>(R, 1)));
  tp[1] = (float)(part.total(1, nt) / std::max(1.0f, cp[0]));
  tp[2] = (float)(part.total(2, nt) / std::max(1.0f, cp[1]));
  tp[3] = (float)(part.total(3, nt) / std::max(1.0f, cp[2]));
  return {terms, rgb, depth_r, counts};
}

std::vector<at::Tensor> render_loss_backward(
    const at::Tensor& g_terms, const at::Tensor& sdf, const at::Tensor& z, const at::Tensor& w,
    const at::Tensor& used, const at::Tensor& ray_start, const at::Tensor& rgb_used,
    const at::Tensor& color, const at::Tensor& depth, const at::Tensor& scale,
    const at::Tensor& rgb, const at::Tensor& depth_r, const at::Tensor& counts, double truncation,
    double delta, int n_threads) {
  const RenderLossArgs a(sdf, z, w, used, ray_start, rgb_used, color, depth, scale, truncation);
  const int64_t R = a.R, M = a.M;
  const float* gt = g_terms.data_ptr<float>();
  const float* cp = counts.data_ptr<float>();
  const float kc = 2.0f * gt[0] / (3.0f * (float)std::max<int64_t>(R, 1));
  const float kd = 2.0f * gt[1] / std::max(1.0f, cp[0]);
  const float ks = 2.0f * a.tr * gt[2] / std::max(1.0f, cp[1]);
  const float kf = 2.0f * gt[3] / std::max(1.0f, cp[2]);
  const float kb = -2.0f * a.tr * a.tr / (float)(delta * delta);  // d log bell / d sdf per sdf
  at::Tensor g_sdf = at::empty({R, M}, sdf.options());
  at::Tensor g_rgb_used = at::empty_like(rgb_used);
  float* gs = g_sdf.data_ptr<float>();
  float* gc = g_rgb_used.data_ptr<float>();
  const float* rgbp = rgb.data_ptr<float>();
  const float* dp = depth_r.data_ptr<float>();
#pragma omp parallel num_threads(std::max(1, n_threads))
  {
    std::vector<float> gw(M);
#pragma omp for schedule(static)
    for (int64_t r = 0; r < R; ++r) {
      const bool valid = a.depth[r] > 0.0f;
      float g_rgb[3];
      for (int j = 0; j < 3; ++j) g_rgb[j] = kc * (rgbp[3 * r + j] - a.color[3 * r + j]);
      const float g_dep = valid ? kd * (dp[r] - a.depth[r]) : 0.0f;
      for (int64_t i = 0; i < M; ++i) gw[i] = g_dep * a.z[r * M + i];
      for (int64_t k = a.rs[r]; k < a.rs[r + 1]; ++k) {
        const int64_t i = a.used[k] - r * M;
        const float wk = a.w[a.used[k]];
        const float* ck = a.rgb_used + 3 * k;
        gw[i] += g_rgb[0] * ck[0] + g_rgb[1] * ck[1] + g_rgb[2] * ck[2];
        for (int j = 0; j < 3; ++j) gc[3 * k + j] = g_rgb[j] * wk;
      }
      float dot = 0.0f;
      for (int64_t i = 0; i < M; ++i) dot += gw[i] * a.w[r * M + i];
      for (int64_t i = 0; i < M; ++i) {
        const float sv = a.s[r * M + i];
        float g = a.w[r * M + i] * (gw[i] - dot) * (kb * sv);
        if (valid) {
          const float dist = a.dist(r, i);
          if (dist > a.tr) {
            g += kf * (sv - 1.0f);
          } else if (std::fabs(dist) <= a.tr) {
            g += ks * (sv * a.tr - dist);
          }
        }
        gs[r * M + i] = g;
      }
    }
  }
  return {g_sdf, g_rgb_used};
}

}  // namespace nis_enc
