// Python bindings of the CPU encoding kernels (float32 CPU tensors).
#include <torch/extension.h>

#include "common.h"
#include "geometry_mlp.h"
#include "mapping_step.h"
#include "plane_match.h"
#include "sdf_head.h"

#ifndef NIS_ENC_BUILD_ID
#define NIS_ENC_BUILD_ID unversioned
#endif
#define NIS_ENC_STR2(x) #x
#define NIS_ENC_STR(x) NIS_ENC_STR2(x)

namespace {

// The marker lets the loader check, without importing, that this binary was built from the
// current sources (see _kernels.py).
const char kBuildId[] = "NIS_ENC_BUILD_ID=" NIS_ENC_STR(NIS_ENC_BUILD_ID) ";";

void check_f32_cpu(const at::Tensor& t, const char* name) {
  TORCH_CHECK(t.device().is_cpu(), name, " must be a CPU tensor");
  TORCH_CHECK(t.scalar_type() == at::kFloat, name, " must be float32");
  TORCH_CHECK(t.is_contiguous(), name, " must be contiguous");
}

nis_enc::Problem make_problem(const at::Tensor& x, const at::Tensor& table,
                              const at::Tensor& offsets, const at::Tensor& scale,
                              const at::Tensor& shift) {
  check_f32_cpu(x, "x");
  check_f32_cpu(table, "table");
  check_f32_cpu(scale, "scale");
  check_f32_cpu(shift, "shift");
  TORCH_CHECK(x.dim() == 2 && x.size(1) == 3, "x must be [N,3]");
  TORCH_CHECK(table.dim() == 2, "table must be [R,F]");
  TORCH_CHECK(scale.dim() == 2 && scale.size(1) == 3, "scale must be [L,3]");
  const int64_t L = scale.size(0);
  TORCH_CHECK(shift.dim() == 2 && shift.size(0) == L && shift.size(1) == 3, "shift must be [L,3]");
  TORCH_CHECK(offsets.device().is_cpu() && offsets.scalar_type() == at::kLong &&
                  offsets.is_contiguous() && offsets.dim() == 1 && offsets.size(0) == L + 1,
              "offsets must be a contiguous int64 CPU tensor [L+1]");
  const int64_t* off = offsets.data_ptr<int64_t>();
  TORCH_CHECK(off[0] == 0 && off[L] == table.size(0), "offsets must run from 0 to the table's rows");
  for (int64_t l = 0; l < L; ++l) {
    const int64_t T = off[l + 1] - off[l];
    TORCH_CHECK(T > 0 && (T & (T - 1)) == 0 && T <= (int64_t(1) << 31),
                "every level's row count must be a power of two <= 2^31");
  }
  nis_enc::Problem p;
  p.x = x.data_ptr<float>();
  p.n_points = x.size(0);
  p.table = table.data_ptr<float>();
  p.offsets = off;
  p.n_levels = (int)L;
  p.n_features = (int)table.size(1);
  p.scale = scale.data_ptr<float>();
  p.shift = shift.data_ptr<float>();
  p.n_threads = std::max(1, at::get_num_threads());
  return p;
}

using nis_enc::BackwardFn;
using nis_enc::ForwardFn;

at::Tensor forward(ForwardFn fn, const at::Tensor& x, const at::Tensor& table,
                   const at::Tensor& offsets, const at::Tensor& scale, const at::Tensor& shift) {
  const nis_enc::Problem p = make_problem(x, table, offsets, scale, shift);
  at::Tensor out = at::empty({x.size(0), scale.size(0) * table.size(1)}, x.options());
  {
    pybind11::gil_scoped_release no_gil;
    fn(p, out.data_ptr<float>());
  }
  return out;
}

std::vector<at::Tensor> backward(BackwardFn fn, const at::Tensor& grad_out, const at::Tensor& x,
                                 const at::Tensor& table, const at::Tensor& offsets,
                                 const at::Tensor& scale, const at::Tensor& shift, bool need_x,
                                 bool need_table) {
  const nis_enc::Problem p = make_problem(x, table, offsets, scale, shift);
  TORCH_CHECK(grad_out.device().is_cpu() && grad_out.scalar_type() == at::kFloat,
              "grad_out must be a float32 CPU tensor");
  TORCH_CHECK(grad_out.dim() == 2 && grad_out.size(0) == x.size(0) &&
                  grad_out.size(1) == scale.size(0) * table.size(1),
              "grad_out must be [N, L*F]");
  // Rows may be strided (a column slice of a larger gradient); elements within a row not.
  const at::Tensor g = (grad_out.stride(1) == 1 && grad_out.stride(0) >= grad_out.size(1))
                           ? grad_out
                           : grad_out.contiguous();
  at::Tensor gx = need_x ? at::empty_like(x) : at::Tensor();
  at::Tensor gt = need_table ? at::zeros_like(table) : at::Tensor();
  {
    pybind11::gil_scoped_release no_gil;
    fn(p, g.data_ptr<float>(), g.stride(0), need_table ? gt.data_ptr<float>() : nullptr,
       need_x ? gx.data_ptr<float>() : nullptr);
  }
  return {gx, gt};
}

// pybind11 wrappers binding a kernel pair to Python signatures.
template <ForwardFn fn>
at::Tensor forward_py(const at::Tensor& x, const at::Tensor& table, const at::Tensor& offsets,
                      const at::Tensor& scale, const at::Tensor& shift) {
  return forward(fn, x, table, offsets, scale, shift);
}

template <BackwardFn fn>
std::vector<at::Tensor> backward_py(const at::Tensor& grad_out, const at::Tensor& x,
                                    const at::Tensor& table, const at::Tensor& offsets,
                                    const at::Tensor& scale, const at::Tensor& shift,
                                    bool need_x, bool need_table) {
  return backward(fn, grad_out, x, table, offsets, scale, shift, need_x, need_table);
}

template <ForwardFn fn, BackwardFn bwd>
std::vector<at::Tensor> sdf_head_py(const at::Tensor& x, const at::Tensor& table,
                                    const at::Tensor& offsets, const at::Tensor& scale,
                                    const at::Tensor& shift, const at::Tensor& lo,
                                    const at::Tensor& extent, const at::Tensor& powers,
                                    const at::Tensor& phase, const at::Tensor& w1,
                                    const at::Tensor& b1, const at::Tensor& w2, double b2,
                                    bool need_grad) {
  const nis_enc::Problem p = make_problem(x, table, offsets, scale, shift);
  const char* names[] = {"lo", "extent", "powers", "phase", "w1", "b1", "w2"};
  const at::Tensor* ts[] = {&lo, &extent, &powers, &phase, &w1, &b1, &w2};
  for (int i = 0; i < 7; ++i) check_f32_cpu(*ts[i], names[i]);
  TORCH_CHECK(lo.numel() == 3 && extent.numel() == 3, "lo and extent must have 3 elements");
  TORCH_CHECK(powers.dim() == 1 && phase.sizes() == powers.sizes() && powers.size(0) % 2 == 0,
              "powers and phase must be [2n]");
  const float* pw = powers.data_ptr<float>();
  const float* ph = phase.data_ptr<float>();
  for (int64_t c = 0; c < powers.size(0); c += 2) {
    TORCH_CHECK(pw[c] == pw[c + 1] && ph[c] == 0.0f && std::abs(ph[c + 1] - (float)(M_PI / 2)) < 1e-6f,
                "the PE channels must come as (sine, cosine) pairs of one power");
  }
  const int64_t H = w1.size(0), D = 3 * powers.size(0) + scale.size(0) * table.size(1);
  TORCH_CHECK(w1.dim() == 2 && w1.size(1) == D, "w1 must be [H, 3 * 2n + L*F]");
  TORCH_CHECK(b1.dim() == 1 && b1.size(0) == H && w2.dim() == 1 && w2.size(0) == H,
              "b1 and w2 must be [H]");
  pybind11::gil_scoped_release no_gil;
  return nis_enc::sdf_head(p, fn, bwd, x, lo, extent, powers, phase, w1, b1, w2, b2, need_grad);
}


void check_pe(const at::Tensor& lo, const at::Tensor& extent, const at::Tensor& powers,
              const at::Tensor& phase) {
  const char* names[] = {"lo", "extent", "powers", "phase"};
  const at::Tensor* ts[] = {&lo, &extent, &powers, &phase};
  for (int i = 0; i < 4; ++i) check_f32_cpu(*ts[i], names[i]);
  TORCH_CHECK(lo.numel() == 3 && extent.numel() == 3, "lo and extent must have 3 elements");
  TORCH_CHECK(powers.dim() == 1 && phase.sizes() == powers.sizes() && powers.size(0) % 2 == 0,
              "powers and phase must be [2n]");
  const float* pw = powers.data_ptr<float>();
  const float* ph = phase.data_ptr<float>();
  for (int64_t c = 0; c < powers.size(0); c += 2) {
    TORCH_CHECK(pw[c] == pw[c + 1] && ph[c] == 0.0f && std::abs(ph[c + 1] - (float)(M_PI / 2)) < 1e-6f,
                "the PE channels must come as (sine, cosine) pairs of one power");
  }
}

void check_mlp(const nis_enc::Problem& p, const at::Tensor& powers, const at::Tensor& w1,
               const at::Tensor& w2) {
  check_f32_cpu(w1, "w1");
  check_f32_cpu(w2, "w2");
  const int64_t D = 3 * powers.size(0) + (int64_t)p.n_levels * p.n_features;
  TORCH_CHECK(w1.dim() == 2 && w1.size(1) == D, "w1 must be [H, 3 * 2n + L*F]");
  TORCH_CHECK(w2.dim() == 2 && w2.size(1) == w1.size(0), "w2 must be [O, H]");
  TORCH_CHECK(w1.size(0) <= nis_enc::kMaxMlpHidden, "the hidden layer must be at most ",
              nis_enc::kMaxMlpHidden, " wide");
}

template <ForwardFn fn>
std::vector<at::Tensor> geometry_forward_py(const at::Tensor& x, const at::Tensor& table,
                                            const at::Tensor& offsets, const at::Tensor& scale,
                                            const at::Tensor& shift, const at::Tensor& lo,
                                            const at::Tensor& extent, const at::Tensor& powers,
                                            const at::Tensor& phase, const at::Tensor& w1,
                                            const at::Tensor& b1, const at::Tensor& w2,
                                            const at::Tensor& b2) {
  const nis_enc::Problem p = make_problem(x, table, offsets, scale, shift);
  check_pe(lo, extent, powers, phase);
  check_mlp(p, powers, w1, w2);
  check_f32_cpu(b1, "b1");
  check_f32_cpu(b2, "b2");
  TORCH_CHECK(b1.dim() == 1 && b1.size(0) == w1.size(0) && b2.dim() == 1 && b2.size(0) == w2.size(0),
              "b1 must be [H] and b2 [O]");
  pybind11::gil_scoped_release no_gil;
  return nis_enc::geometry_forward(p, fn, x, lo, extent, powers, phase, w1, b1, w2, b2);
}

template <BackwardFn fn>
std::vector<at::Tensor> geometry_backward_py(const at::Tensor& g_sdf, const at::Tensor& used,
                                             const c10::optional<at::Tensor>& g_latent_opt,
                                             const c10::optional<at::Tensor>& g_feats_opt,
                                             const at::Tensor& x, const at::Tensor& table,
                                             const at::Tensor& offsets, const at::Tensor& scale,
                                             const at::Tensor& shift, const at::Tensor& extent,
                                             const at::Tensor& powers, const at::Tensor& w1,
                                             const at::Tensor& w2, const at::Tensor& pe,
                                             const at::Tensor& feats, const at::Tensor& hr,
                                             bool need_x) {
  const nis_enc::Problem p = make_problem(x, table, offsets, scale, shift);
  check_mlp(p, powers, w1, w2);
  const at::Tensor g_latent = g_latent_opt.has_value() ? *g_latent_opt : at::Tensor();
  const at::Tensor g_feats = g_feats_opt.has_value() ? *g_feats_opt : at::Tensor();
  const int64_t N = x.size(0), LF = (int64_t)p.n_levels * p.n_features, O = w2.size(0);
  check_f32_cpu(g_sdf, "g_sdf");
  TORCH_CHECK(g_sdf.numel() == N, "g_sdf must have N elements");
  TORCH_CHECK(used.device().is_cpu() && used.scalar_type() == at::kLong && used.is_contiguous() && used.dim() == 1,
              "used must be a contiguous int64 CPU vector");
  const int64_t U = used.size(0);
  const int64_t* up = used.data_ptr<int64_t>();
  for (int64_t k = 0; k < U; ++k) TORCH_CHECK(up[k] >= 0 && up[k] < N, "used entries must index the points");
  if (g_latent.defined()) {
    check_f32_cpu(g_latent, "g_latent_used");
    TORCH_CHECK(g_latent.dim() == 2 && g_latent.size(0) == U && g_latent.size(1) == O - 1,
                "g_latent_used must be [U,O-1]");
  }
  if (g_feats.defined()) {
    check_f32_cpu(g_feats, "g_feats_used");
    TORCH_CHECK(g_feats.dim() == 2 && g_feats.size(0) == U && g_feats.size(1) == LF,
                "g_feats_used must be [U,L*F]");
  }
  check_f32_cpu(pe, "pe");
  check_f32_cpu(feats, "feats");
  check_f32_cpu(hr, "hr");
  TORCH_CHECK(pe.dim() == 2 && pe.size(0) == N && pe.size(1) == 3 * powers.size(0), "pe must be [N,6n]");
  TORCH_CHECK(feats.dim() == 2 && feats.size(0) == N && feats.size(1) == LF, "feats must be [N,L*F]");
  TORCH_CHECK(hr.dim() == 2 && hr.size(0) == N && hr.size(1) == nis_enc::mlp_padded_hidden(w1.size(0)),
              "hr must be [N,H rounded up to 8]");
  pybind11::gil_scoped_release no_gil;
  return nis_enc::geometry_backward(p, fn, g_sdf, used, g_latent, g_feats, extent, powers, w1, w2, pe,
                                    feats, hr, need_x);
}

void check_decoder(const at::Tensor& a, const at::Tensor& b, const at::Tensor& w1) {
  check_f32_cpu(a, "a");
  check_f32_cpu(b, "b");
  check_f32_cpu(w1, "w1");
  TORCH_CHECK(a.dim() == 2 && b.dim() == 2 && a.size(0) == b.size(0), "a and b must be [N,A] and [N,B]");
  TORCH_CHECK(w1.dim() == 2 && w1.size(1) == a.size(1) + b.size(1), "w1 must be [H, A+B]");
  TORCH_CHECK(w1.size(0) <= nis_enc::kMaxMlpHidden, "the hidden layer must be at most ",
              nis_enc::kMaxMlpHidden, " wide");
}

at::Tensor mlp_hidden_py(const at::Tensor& a, const at::Tensor& b, const at::Tensor& w1,
                         const at::Tensor& b1) {
  check_decoder(a, b, w1);
  check_f32_cpu(b1, "b1");
  TORCH_CHECK(b1.dim() == 1 && b1.size(0) == w1.size(0), "b1 must be [H]");
  pybind11::gil_scoped_release no_gil;
  return nis_enc::mlp_forward(a, b, w1, b1, at::Tensor(), at::Tensor(), at::get_num_threads())[1];
}

std::vector<at::Tensor> mlp_hidden_backward_py(const at::Tensor& g_h, const at::Tensor& a,
                                               const at::Tensor& b, const at::Tensor& hr,
                                               const at::Tensor& w1, bool need_a, bool need_b) {
  check_decoder(a, b, w1);
  check_f32_cpu(g_h, "g_h");
  check_f32_cpu(hr, "hr");
  TORCH_CHECK(g_h.dim() == 2 && g_h.size(0) == a.size(0) && g_h.size(1) == w1.size(0), "g_h must be [N,H]");
  TORCH_CHECK(hr.dim() == 2 && hr.size(0) == a.size(0) && hr.size(1) == nis_enc::mlp_padded_hidden(w1.size(0)),
              "hr must be [N,H rounded up to 8]");
  pybind11::gil_scoped_release no_gil;
  const std::vector<at::Tensor> m = nis_enc::mlp_backward(
      at::Tensor(), at::Tensor(), g_h, at::Tensor(), a, b, hr, w1, at::Tensor(), need_a, need_b,
      at::get_num_threads());
  return {m[0], m[1], m[4], m[5]};
}

void check_rays(const at::Tensor& sdf, const at::Tensor& z) {
  check_f32_cpu(sdf, "sdf");
  check_f32_cpu(z, "z");
  TORCH_CHECK(sdf.dim() == 2 && z.sizes() == sdf.sizes(), "sdf and z must be [R,M]");
}

std::vector<at::Tensor> bell_weights_py(const at::Tensor& sdf, const at::Tensor& z,
                                        double truncation, double delta, double min_weight) {
  check_rays(sdf, z);
  TORCH_CHECK(truncation > 0 && delta > 0, "truncation and delta must be positive");
  const int nt = std::max(1, at::get_num_threads());
  pybind11::gil_scoped_release no_gil;
  return nis_enc::bell_weights(sdf, z, truncation, delta, min_weight, nt);
}

void check_render_loss(const at::Tensor& sdf, const at::Tensor& z, const at::Tensor& w,
                       const at::Tensor& used, const at::Tensor& ray_start,
                       const at::Tensor& rgb_used, const at::Tensor& color,
                       const at::Tensor& depth, const at::Tensor& scale) {
  check_rays(sdf, z);
  const int64_t R = sdf.size(0), M = sdf.size(1);
  check_f32_cpu(w, "w");
  TORCH_CHECK(w.sizes() == sdf.sizes(), "w must be [R,M]");
  for (const at::Tensor* t : {&used, &ray_start}) {
    TORCH_CHECK(t->device().is_cpu() && t->scalar_type() == at::kLong && t->is_contiguous() && t->dim() == 1,
                "used and ray_start must be contiguous int64 CPU vectors");
  }
  TORCH_CHECK(ray_start.size(0) == R + 1, "ray_start must be [R+1]");
  const int64_t* rs = ray_start.data_ptr<int64_t>();
  TORCH_CHECK(rs[0] == 0 && rs[R] == used.size(0), "ray_start must run from 0 to len(used)");
  const int64_t* up = used.data_ptr<int64_t>();
  for (int64_t r = 0; r < R; ++r) {
    TORCH_CHECK(rs[r + 1] >= rs[r], "ray_start must not decrease");
    for (int64_t k = rs[r]; k < rs[r + 1]; ++k) {
      TORCH_CHECK(up[k] >= r * M && up[k] < (r + 1) * M, "used entries must lie in their ray");
    }
  }
  check_f32_cpu(rgb_used, "rgb_used");
  TORCH_CHECK(rgb_used.dim() == 2 && rgb_used.size(0) == used.size(0) && rgb_used.size(1) == 3,
              "rgb_used must be [U,3]");
  check_f32_cpu(color, "color");
  check_f32_cpu(depth, "depth");
  TORCH_CHECK(color.dim() == 2 && color.size(0) == R && color.size(1) == 3, "color must be [R,3]");
  TORCH_CHECK(depth.dim() == 1 && depth.size(0) == R, "depth must be [R]");
  if (scale.defined()) {
    check_f32_cpu(scale, "scale");
    TORCH_CHECK(scale.dim() == 1 && scale.size(0) == R, "scale must be [R]");
  }
}

std::vector<at::Tensor> render_loss_forward_py(const at::Tensor& sdf, const at::Tensor& z,
                                               const at::Tensor& w, const at::Tensor& used,
                                               const at::Tensor& ray_start,
                                               const at::Tensor& rgb_used, const at::Tensor& color,
                                               const at::Tensor& depth,
                                               const c10::optional<at::Tensor>& scale,
                                               double truncation) {
  const at::Tensor sc = scale.has_value() ? *scale : at::Tensor();
  check_render_loss(sdf, z, w, used, ray_start, rgb_used, color, depth, sc);
  const int nt = std::max(1, at::get_num_threads());
  pybind11::gil_scoped_release no_gil;
  return nis_enc::render_loss_forward(sdf, z, w, used, ray_start, rgb_used, color, depth, sc,
                                      truncation, nt);
}

std::vector<at::Tensor> render_loss_backward_py(
    const at::Tensor& g_terms, const at::Tensor& sdf, const at::Tensor& z, const at::Tensor& w,
    const at::Tensor& used, const at::Tensor& ray_start, const at::Tensor& rgb_used,
    const at::Tensor& color, const at::Tensor& depth, const c10::optional<at::Tensor>& scale,
    const at::Tensor& rgb, const at::Tensor& depth_r, const at::Tensor& counts, double truncation,
    double delta) {
  const at::Tensor sc = scale.has_value() ? *scale : at::Tensor();
  check_render_loss(sdf, z, w, used, ray_start, rgb_used, color, depth, sc);
  const int64_t R = sdf.size(0);
  check_f32_cpu(g_terms, "g_terms");
  check_f32_cpu(rgb, "rgb");
  check_f32_cpu(depth_r, "depth_r");
  check_f32_cpu(counts, "counts");
  TORCH_CHECK(g_terms.numel() == 4 && counts.numel() == 3, "g_terms must be [4] and counts [3]");
  TORCH_CHECK(rgb.dim() == 2 && rgb.size(0) == R && rgb.size(1) == 3 && depth_r.dim() == 1 &&
                  depth_r.size(0) == R, "rgb must be [R,3] and depth_r [R]");
  const int nt = std::max(1, at::get_num_threads());
  pybind11::gil_scoped_release no_gil;
  return nis_enc::render_loss_backward(g_terms, sdf, z, w, used, ray_start, rgb_used, color, depth,
                                       sc, rgb, depth_r, counts, truncation, delta, nt);
}

constexpr const char* kSdfHeadDoc =
    "x [N,3], table, offsets, scale, shift, lo [3], extent [3], powers [2n], phase [2n], "
    "w1 [H,D], b1 [H], w2 [H], b2, need_grad -> [sdf [N], grad [N,3] or None]: the geometry "
    "MLP's output 0 and its gradient w.r.t. x";
constexpr const char* kForwardDoc = "x [N,3], table [R,F], offsets [L+1] int64, scale [L,3], shift [L,3] -> [N, L*F]";
constexpr const char* kBackwardDoc =
    "grad_out [N, L*F] (rows may be strided), x, table, offsets, scale, shift, need_x, "
    "need_table -> [grad_x [N,3] or None, grad_table [R,F] or None]";

}  // namespace

PYBIND11_MODULE(TORCH_EXTENSION_NAME, m) {
  m.attr("max_mlp_hidden") = nis_enc::kMaxMlpHidden;  // widest geometry MLP of the fused path
  m.doc() = "CPU kernels of the permutohedral-lattice and cube hash encodings";
  m.def("build_id", []() { return std::string(kBuildId); });
  m.def("plane_match", &nis_enc::plane_match, pybind11::call_guard<pybind11::gil_scoped_release>(),
        "depth [H,W], c2w [4,4], w2c [4,4], intr (fx, fy, cx, cy), q [N,3] (float64), max_distance, "
        "edge_jump -> [ok [N] bool, r [M], n [M,3]]");
  m.def("odometry_align", &nis_enc::odometry_align, pybind11::call_guard<pybind11::gil_scoped_release>(),
        "depth [H,W], c2w [4,4], intr (fx, fy, cx, cy), points [N,3] (camera, float64), init [4,4], "
        "iterations, max_distance, huber, damping, edge_jump -> pose [4,4]");
  m.def("permutohedral_forward", &forward_py<nis_enc::permutohedral_forward>, kForwardDoc);
  m.def("permutohedral_backward", &backward_py<nis_enc::permutohedral_backward>, kBackwardDoc);
  m.def("hashgrid_forward", &forward_py<nis_enc::hashgrid_forward>, kForwardDoc);
  m.def("hashgrid_backward", &backward_py<nis_enc::hashgrid_backward>, kBackwardDoc);
  m.def("permutohedral_sdf_head",
        &sdf_head_py<nis_enc::permutohedral_forward, nis_enc::permutohedral_backward>, kSdfHeadDoc);
  m.def("hashgrid_sdf_head", &sdf_head_py<nis_enc::hashgrid_forward, nis_enc::hashgrid_backward>,
        kSdfHeadDoc);
  m.def("permutohedral_geometry_forward", &geometry_forward_py<nis_enc::permutohedral_forward>,
        "x, table, offsets, scale, shift, lo, extent, powers, phase, w1, b1, w2, b2 -> "
        "[sdf [N], feats [N,L*F], pe [N,6n], relu(h) [N,H rounded up to 8]]");
  m.def("hashgrid_geometry_forward", &geometry_forward_py<nis_enc::hashgrid_forward>,
        "as permutohedral_geometry_forward");
  m.def("permutohedral_geometry_backward", &geometry_backward_py<nis_enc::permutohedral_backward>,
        "g_sdf [N], used [U], g_latent_used [U,O-1] or None, g_feats_used [U,L*F] or None, x, "
        "table, offsets, scale, shift, extent, powers, w1, w2, pe, feats, relu(h), need_x -> "
        "[g_x or None, g_table, g_w1, g_b1, g_w2, g_b2]");
  m.def("hashgrid_geometry_backward", &geometry_backward_py<nis_enc::hashgrid_backward>,
        "as permutohedral_geometry_backward");
  m.def("mlp_hidden", &mlp_hidden_py,
        "a [N,A], b [N,B], w1 [H,A+B], b1 [H] -> relu(w1 [a, b] + b1) [N,H rounded up to 8] "
        "(zero pad columns)");
  m.def("mlp_hidden_backward", &mlp_hidden_backward_py,
        "g_h [N,H] (d loss / d relu output), a, b, relu output, w1, need_a, need_b -> "
        "[g_w1, g_b1, g_a [N,A rounded up to 16] or None, g_b [N,B rounded up to 16] or None]");
  m.def("bell_weights", &bell_weights_py,
        "sdf [R,M], z [R,M], truncation, delta, min_weight -> [w [R,M], used [U], ray_start [R+1]]");
  m.def("render_loss_forward", &render_loss_forward_py,
        "sdf, z, w, used, ray_start, rgb_used [U,3], color [R,3], depth [R], scale [R] or None, "
        "truncation -> [terms [4], rgb [R,3], depth [R], counts [3]]");
  m.def("render_loss_backward", &render_loss_backward_py,
        "g_terms [4], sdf, z, w, used, ray_start, rgb_used, color, depth, scale or None, rgb, "
        "depth_r, counts, truncation, delta -> [g_sdf [R,M], g_rgb_used [U,3]]");
}
