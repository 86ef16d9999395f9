// The geometry MLP over every sample point of a mapping iteration, forward and backward, as
// OpenMP loops over row chunks with the hidden layer in float vectors (GCC vector extensions):
// 16-float vectors compiled for x86-64-v4 (AVX-512) where the CPU has it and the padded hidden
// width is a multiple of 16, else 8-float vectors with an x86-64-v3 clone (AVX2 with fused
// multiply-adds) picked at load time where the CPU has it. The shapes are skinny (tens of
// thousands of rows, a hidden layer of 32): the weights stay in L1 and every row is read once
// per pass, where BLAS would pack and transpose the [N, ...] operands for each product. Sums
// run in another order than the torch reference's products (and fuse multiply-adds): values
// agree to float rounding.
#include "geometry_mlp.h"


#include <algorithm>
#include <cstring>

// This file only: a * b + c may round once (the clone with FMA), unlike the encoding kernels,
// which mirror the reference's rounding exactly. The vector helpers below are inlined, so the
// AVX argument-passing note does not apply.
#pragma GCC optimize("fp-contract=fast")
#pragma GCC diagnostic ignored "-Wpsabi"

namespace nis_enc {
namespace {

// W-float vectors (W = 8 or 16).
template <int W>
struct Lanes;
template <>
struct Lanes<8> {
  typedef float V __attribute__((vector_size(8 * sizeof(float))));
};
template <>
struct Lanes<16> {
  typedef float V __attribute__((vector_size(16 * sizeof(float))));
};
template <int W>
using Vec = typename Lanes<W>::V;

template <int W>
inline Vec<W> load(const float* p) {
  Vec<W> v;
  std::memcpy(&v, p, sizeof(Vec<W>));
  return v;
}
template <int W>
inline void store(float* p, const Vec<W>& v) {
  std::memcpy(p, &v, sizeof(Vec<W>));
}

// Columns c0 .. c0+n of w [H][D] as [H][stride], zero beyond n.
std::vector<float> weight_columns(const float* w, int64_t H, int64_t D, int64_t c0, int64_t n,
                                  int64_t stride) {
  std::vector<float> out((size_t)H * stride, 0.0f);
  for (int64_t j = 0; j < H; ++j) std::memcpy(&out[j * stride], w + j * D + c0, n * sizeof(float));
  return out;
}

// v [n] zero-padded to np.
std::vector<float> padded(const float* v, int64_t n, int64_t np) {
  std::vector<float> out(np, 0.0f);
  std::memcpy(out.data(), v, n * sizeof(float));
  return out;
}

// Rows per task of the parallel loops (dynamic schedule: a thread slowed by other load on its
// core takes fewer). The backward keeps one set of partial sums per task, reduced in task
// order: the gradients do not depend on the thread count or the schedule.
constexpr int64_t kRowChunk = 2048;

int64_t row_chunks(int64_t N) { return (N + kRowChunk - 1) / kRowChunk; }

// The MLP input is two row blocks side by side, [a [N,A], b [N,B]] (e.g. [PE, features]).
struct ForwardArgs {
  const float *a, *b, *w1t, *b1, *w2s;  // w1t [A+B][Hp], b1 / w2s (w2 row 0, or null) [Hp]
  float b2s;
  float *hr, *out;  // out [N]: w2s . hr + b2s (when w2s is given)
  int64_t A, B;
};

// Points per block of the forward: independent accumulator chains for the pipelines (16
// vector registers with 8-float vectors, 32 with 16-float ones).
template <int W>
constexpr int kForwardBlock = W == 16 ? 4 : 3;

template <int W, int HV>
inline __attribute__((always_inline)) void forward_rows(const ForwardArgs& a, int64_t n0,
                                                        int64_t n1) {
  typedef Vec<W> V;
  constexpr int64_t Hp = W * HV;
  constexpr int PB = kForwardBlock<W>;
  const V zero = {};
  for (int64_t nb = n0; nb < n1; nb += PB) {
    const int np = (int)std::min<int64_t>(PB, n1 - nb);
    const float *xa[PB], *xb[PB];  // rows past np repeat the last one (computed, not stored)
    for (int p = 0; p < PB; ++p) {
      const int64_t n = nb + std::min(p, np - 1);
      xa[p] = a.a + n * a.A;
      xb[p] = a.b + n * a.B;
    }
    V acc[PB][HV];
    for (int q = 0; q < HV; ++q) {
      const V b = load<W>(a.b1 + W * q);
      for (int p = 0; p < PB; ++p) acc[p][q] = b;
    }
    const float* w = a.w1t;
    for (int64_t k = 0; k < a.A; ++k, w += Hp) {
      for (int q = 0; q < HV; ++q) {
        const V wq = load<W>(w + W * q);
        for (int p = 0; p < PB; ++p) acc[p][q] += wq * xa[p][k];
      }
    }
    for (int64_t k = 0; k < a.B; ++k, w += Hp) {
      for (int q = 0; q < HV; ++q) {
        const V wq = load<W>(w + W * q);
        for (int p = 0; p < PB; ++p) acc[p][q] += wq * xb[p][k];
      }
    }
    for (int p = 0; p < np; ++p) {
      V dot = zero;
      float* h = a.hr + (nb + p) * Hp;
      for (int q = 0; q < HV; ++q) {
        const V r = acc[p][q] > zero ? acc[p][q] : zero;
        store<W>(h + W * q, r);
        if (a.w2s != nullptr) dot += r * load<W>(a.w2s + W * q);
      }
      if (a.w2s == nullptr) continue;
      float s = 0.0f;
      for (int i = 0; i < W; ++i) s += dot[i];
      a.out[nb + p] = s + a.b2s;
    }
  }
}

// Points per block of the backward: their d loss / d h rows are reused for the input
// gradients and the weight gradient while in registers / L1.
constexpr int kPointBlock = 4;

// d loss / d h of a row: g_out[n] w2s (the output of forward_rows, when given) plus, at the
// rows in used (every row when used is null), that row's entry of g_h_used.
struct BackwardArgs {
  const float* g_out;  // [N] or null
  const int64_t* used;
  int64_t U;
  const float *g_h_used, *g_b_used;  // [U,H], [U,B] (added to the b-block gradient) or null
  const float *a, *b, *hr, *w2s;     // hr [N][Hp], w2s [Hp] (with g_out)
  const float *w1a, *w1b;            // w1's a / b columns as [H][A16] / [H][B16]
  float *g_a, *g_b;                  // [N][A16], [N][B16] or null
  int64_t A, B, H, A16, B16;
};

// A thread's partial sums: g_w1 transposed [A+B][Hp], g_b1 and g_w2 row 0 [Hp], g_b2[0].
struct Partial {
  float *gw1t, *gb1, *gw2s;
  double gb2s;
};

// out[p][c] = sum_j gh[p][j] w[j][c] for the block's np points, c < stride (a multiple of 16).
template <int W>
inline __attribute__((always_inline)) void input_grads(const float (*gh)[kMaxMlpHidden], int np,
                                                       int64_t H, const float* w,
                                                       int64_t stride, float* out) {
  typedef Vec<W> V;
  constexpr int NV = 16 / W;  // vectors per 16 columns
  constexpr int PB = kPointBlock;
  const V zero = {};
  for (int64_t c = 0; c < stride; c += 16) {
    V acc[PB][NV];
    for (int p = 0; p < PB; ++p) {
      for (int v = 0; v < NV; ++v) acc[p][v] = zero;
    }
    for (int64_t j = 0; j < H; ++j) {
      V wv[NV];
      for (int v = 0; v < NV; ++v) wv[v] = load<W>(w + j * stride + c + W * v);
      for (int p = 0; p < PB; ++p) {
        for (int v = 0; v < NV; ++v) acc[p][v] += wv[v] * gh[p][j];
      }
    }
    for (int p = 0; p < np; ++p) {
      for (int v = 0; v < NV; ++v) store<W>(out + p * stride + c + W * v, acc[p][v]);
    }
  }
}

// gw [width][Hp] += sum_p x[p][c] gh[p] for the block's points, two vectors of the hidden
// layer at a time (their gh rows held in registers across the columns).
template <int W, int HV>
inline __attribute__((always_inline)) void weight_grads(const float (*gh)[kMaxMlpHidden],
                                                        const float* const* x, int64_t width,
                                                        float* gw) {
  typedef Vec<W> V;
  constexpr int64_t Hp = W * HV;
  constexpr int PB = kPointBlock;
  const V zero = {};
  for (int q0 = 0; q0 < HV; q0 += 2) {
    const bool two = q0 + 1 < HV;
    V g0[PB], g1[PB];
    for (int p = 0; p < PB; ++p) {
      g0[p] = load<W>(gh[p] + W * q0);
      g1[p] = two ? load<W>(gh[p] + W * q0 + W) : zero;
    }
    float* o = gw + W * q0;
    for (int64_t c = 0; c < width; ++c, o += Hp) {
      V s0 = load<W>(o);
      V s1 = two ? load<W>(o + W) : zero;
      for (int p = 0; p < PB; ++p) {
        s0 += g0[p] * x[p][c];
        s1 += g1[p] * x[p][c];
      }
      store<W>(o, s0);
      if (two) store<W>(o + W, s1);
    }
  }
}

template <int W, int HV>
inline __attribute__((always_inline)) void backward_rows(const BackwardArgs& a, int64_t n0,
                                                         int64_t n1, Partial& out) {
  typedef Vec<W> V;
  constexpr int64_t Hp = W * HV;
  constexpr int PB = kPointBlock;
  const V zero = {};
  V gb1[HV], gw2[HV];
  for (int q = 0; q < HV; ++q) gb1[q] = gw2[q] = zero;
  double gb2 = 0.0;
  alignas(64) float gh[PB][kMaxMlpHidden];
  int64_t slot[PB];  // the point's entry of used, or -1
  int64_t k = a.used == nullptr ? 0 : std::lower_bound(a.used, a.used + a.U, n0) - a.used;
  for (int64_t nb = n0; nb < n1; nb += PB) {
    const int np = (int)std::min<int64_t>(PB, n1 - nb);
    for (int p = 0; p < PB; ++p) {
      float* g = gh[p];
      if (p >= np) {  // a zero row adds nothing below
        std::fill(g, g + Hp, 0.0f);
        slot[p] = -1;
        continue;
      }
      const int64_t n = nb + p;
      const float gs = a.g_out != nullptr ? a.g_out[n] : 0.0f;
      if (a.used == nullptr) {
        slot[p] = n;
      } else {
        slot[p] = k < a.U && a.used[k] == n ? k++ : -1;
      }
      for (int q = 0; q < HV; ++q) store<W>(g + W * q, a.g_out != nullptr ? load<W>(a.w2s + W * q) * gs : zero);
      if (slot[p] >= 0 && a.g_h_used != nullptr) {
        const float* gl = a.g_h_used + slot[p] * a.H;
        for (int64_t j = 0; j < a.H; ++j) g[j] += gl[j];
      }
      const float* h = a.hr + n * Hp;
      for (int q = 0; q < HV; ++q) {
        const V hv = load<W>(h + W * q);
        const V gv = hv > zero ? load<W>(g + W * q) : zero;  // through the ReLU
        store<W>(g + W * q, gv);
        gb1[q] += gv;
        gw2[q] += hv * gs;
      }
      gb2 += gs;
    }
    if (a.g_a != nullptr) input_grads<W>(gh, np, a.H, a.w1a, a.A16, a.g_a + nb * a.A16);
    if (a.g_b != nullptr) {
      input_grads<W>(gh, np, a.H, a.w1b, a.B16, a.g_b + nb * a.B16);
      for (int p = 0; p < np && a.g_b_used != nullptr; ++p) {
        if (slot[p] < 0) continue;
        float* o = a.g_b + (nb + p) * a.B16;
        const float* gf = a.g_b_used + slot[p] * a.B;
        for (int64_t c = 0; c < a.B; ++c) o[c] += gf[c];
      }
    }
    // g_w1^T [A+B][Hp] += x_p gh_p^T over the block (x = [a, b]; rows past np: gh zero).
    const float *xa[PB], *xb[PB];
    for (int p = 0; p < PB; ++p) {
      const int64_t n = nb + std::min(p, np - 1);
      xa[p] = a.a + n * a.A;
      xb[p] = a.b + n * a.B;
    }
    weight_grads<W, HV>(gh, xa, a.A, out.gw1t);
    weight_grads<W, HV>(gh, xb, a.B, out.gw1t + a.A * Hp);
  }
  for (int q = 0; q < HV; ++q) {
    store<W>(out.gb1 + W * q, gb1[q]);
    store<W>(out.gw2s + W * q, gw2[q]);
  }
  out.gb2s = gb2;
}

// 8-float vectors, Hp / 8 of them.
__attribute__((target_clones("arch=x86-64-v3", "default"))) void forward_range8(const ForwardArgs& a,
                                                                     int64_t n0, int64_t n1,
                                                                     int hv) {
  switch (hv) {
    case 1: forward_rows<8, 1>(a, n0, n1); break;
    case 2: forward_rows<8, 2>(a, n0, n1); break;
    case 3: forward_rows<8, 3>(a, n0, n1); break;
    case 4: forward_rows<8, 4>(a, n0, n1); break;
    case 5: forward_rows<8, 5>(a, n0, n1); break;
    case 6: forward_rows<8, 6>(a, n0, n1); break;
    case 7: forward_rows<8, 7>(a, n0, n1); break;
    default: forward_rows<8, 8>(a, n0, n1); break;
  }
}

__attribute__((target_clones("arch=x86-64-v3", "default"))) void backward_range8(const BackwardArgs& a,
                                                                      int64_t n0, int64_t n1,
                                                                      Partial& out, int hv) {
  switch (hv) {
    case 1: backward_rows<8, 1>(a, n0, n1, out); break;
    case 2: backward_rows<8, 2>(a, n0, n1, out); break;
    case 3: backward_rows<8, 3>(a, n0, n1, out); break;
    case 4: backward_rows<8, 4>(a, n0, n1, out); break;
    case 5: backward_rows<8, 5>(a, n0, n1, out); break;
    case 6: backward_rows<8, 6>(a, n0, n1, out); break;
    case 7: backward_rows<8, 7>(a, n0, n1, out); break;
    default: backward_rows<8, 8>(a, n0, n1, out); break;
  }
}

#if defined(__x86_64__) && defined(__GNUC__) && !defined(__clang__)
#define NIS_MLP_WIDE 1
// 16-float vectors (AVX-512), Hp / 16 of them; only called where wide_vectors() holds.
__attribute__((target("arch=x86-64-v4"))) void forward_range16(const ForwardArgs& a, int64_t n0,
                                                               int64_t n1, int hv) {
  switch (hv) {
    case 1: forward_rows<16, 1>(a, n0, n1); break;
    case 2: forward_rows<16, 2>(a, n0, n1); break;
    case 3: forward_rows<16, 3>(a, n0, n1); break;
    default: forward_rows<16, 4>(a, n0, n1); break;
  }
}

__attribute__((target("arch=x86-64-v4"))) void backward_range16(const BackwardArgs& a, int64_t n0,
                                                                int64_t n1, Partial& out, int hv) {
  switch (hv) {
    case 1: backward_rows<16, 1>(a, n0, n1, out); break;
    case 2: backward_rows<16, 2>(a, n0, n1, out); break;
    case 3: backward_rows<16, 3>(a, n0, n1, out); break;
    default: backward_rows<16, 4>(a, n0, n1, out); break;
  }
}
#endif

// Whether the 16-float kernels run: built for x86-64, the CPU has x86-64-v4's AVX-512
// subsets, and the padded hidden width Hp is a multiple of 16.
bool wide_vectors(int64_t Hp) {
#ifdef NIS_MLP_WIDE
  __builtin_cpu_init();
  return Hp % 16 == 0 && __builtin_cpu_supports("avx512f") && __builtin_cpu_supports("avx512vl") &&
         __builtin_cpu_supports("avx512bw") && __builtin_cpu_supports("avx512dq");
#else
  (void)Hp;
  return false;
#endif
}

void forward_range(const ForwardArgs& a, int64_t n0, int64_t n1, int64_t Hp, bool wide) {
#ifdef NIS_MLP_WIDE
  if (wide) return forward_range16(a, n0, n1, (int)(Hp / 16));
#endif
  (void)wide;
  forward_range8(a, n0, n1, (int)(Hp / 8));
}

void backward_range(const BackwardArgs& a, int64_t n0, int64_t n1, Partial& out, int64_t Hp,
                    bool wide) {
#ifdef NIS_MLP_WIDE
  if (wide) return backward_range16(a, n0, n1, out, (int)(Hp / 16));
#endif
  (void)wide;
  backward_range8(a, n0, n1, out, (int)(Hp / 8));
}

}  // namespace

std::vector<at::Tensor> mlp_forward(const at::Tensor& a, const at::Tensor& b,
                                    const at::Tensor& w1, const at::Tensor& b1,
                                    const at::Tensor& w2, const at::Tensor& b2, int n_threads) {
  const int64_t N = a.size(0), A = a.size(1), B = b.size(1), D = A + B;
  const int64_t H = w1.size(0), Hp = mlp_padded_hidden(H);
  const bool dot = w2.defined();
  const float* w1d = w1.data_ptr<float>();
  std::vector<float> w1t((size_t)D * Hp, 0.0f);
  for (int64_t j = 0; j < H; ++j) {
    for (int64_t k = 0; k < D; ++k) w1t[k * Hp + j] = w1d[j * D + k];
  }
  const std::vector<float> b1p = padded(b1.data_ptr<float>(), H, Hp);
  const std::vector<float> w2s = dot ? padded(w2.data_ptr<float>(), H, Hp) : std::vector<float>();
  at::Tensor hr = at::empty({N, Hp}, a.options());
  at::Tensor out = dot ? at::empty({N}, a.options()) : at::Tensor();
  const ForwardArgs args{a.data_ptr<float>(), b.data_ptr<float>(), w1t.data(), b1p.data(),
                         dot ? w2s.data() : nullptr, dot ? b2.data_ptr<float>()[0] : 0.0f,
                         hr.data_ptr<float>(), dot ? out.data_ptr<float>() : nullptr, A, B};
  const bool wide = wide_vectors(Hp);
#pragma omp parallel for schedule(dynamic, 1) num_threads(std::max(1, n_threads))
  for (int64_t c = 0; c < row_chunks(N); ++c) {
    forward_range(args, c * kRowChunk, std::min(N, (c + 1) * kRowChunk), Hp, wide);
  }
  return {out, hr};
}

std::vector<at::Tensor> mlp_backward(const at::Tensor& g_out, const at::Tensor& used,
                                     const at::Tensor& g_h_used, const at::Tensor& g_b_used,
                                     const at::Tensor& a, const at::Tensor& b,
                                     const at::Tensor& hr, const at::Tensor& w1,
                                     const at::Tensor& w2, bool need_a, bool need_b,
                                     int n_threads) {
  const int64_t N = a.size(0), A = a.size(1), B = b.size(1), D = A + B;
  const int64_t H = w1.size(0), Hp = mlp_padded_hidden(H);
  const int64_t A16 = mlp_grad_stride(A), B16 = mlp_grad_stride(B);
  const float* w1d = w1.data_ptr<float>();
  const std::vector<float> w1a = need_a ? weight_columns(w1d, H, D, 0, A, A16) : std::vector<float>();
  const std::vector<float> w1b = need_b ? weight_columns(w1d, H, D, A, B, B16) : std::vector<float>();
  const std::vector<float> w2s = g_out.defined() ? padded(w2.data_ptr<float>(), H, Hp) : std::vector<float>();
  at::Tensor g_a = need_a ? at::empty({N, A16}, a.options()) : at::Tensor();
  at::Tensor g_b = need_b ? at::empty({N, B16}, a.options()) : at::Tensor();
  const BackwardArgs args{g_out.defined() ? g_out.data_ptr<float>() : nullptr,
                          used.defined() ? used.data_ptr<int64_t>() : nullptr,
                          used.defined() ? used.size(0) : N,
                          g_h_used.defined() ? g_h_used.data_ptr<float>() : nullptr,
                          g_b_used.defined() ? g_b_used.data_ptr<float>() : nullptr,
                          a.data_ptr<float>(), b.data_ptr<float>(), hr.data_ptr<float>(),
                          g_out.defined() ? w2s.data() : nullptr, w1a.data(), w1b.data(),
                          need_a ? g_a.data_ptr<float>() : nullptr,
                          need_b ? g_b.data_ptr<float>() : nullptr, A, B, H, A16, B16};
  const int64_t nc = row_chunks(N);
  std::vector<float> gw1t((size_t)nc * D * Hp, 0.0f), gb1((size_t)nc * Hp), gw2s((size_t)nc * Hp);
  std::vector<double> gb2s(nc, 0.0);
  const bool wide = wide_vectors(Hp);
#pragma omp parallel for schedule(dynamic, 1) num_threads(std::max(1, n_threads))
  for (int64_t c = 0; c < nc; ++c) {
    Partial part{&gw1t[(size_t)c * D * Hp], &gb1[(size_t)c * Hp], &gw2s[(size_t)c * Hp], 0.0};
    backward_range(args, c * kRowChunk, std::min(N, (c + 1) * kRowChunk), part, Hp, wide);
    gb2s[c] = part.gb2s;
  }
  at::Tensor g_w1 = at::empty({H, D}, a.options());
  at::Tensor g_b1 = at::empty({H}, a.options());
  at::Tensor g_w2s = at::empty({H}, a.options());
  at::Tensor g_b2s = at::empty({1}, a.options());
  float* gw = g_w1.data_ptr<float>();
  for (int64_t j = 0; j < H; ++j) {
    for (int64_t k = 0; k < D; ++k) {
      float s = 0.0f;
      for (int64_t t = 0; t < nc; ++t) s += gw1t[((size_t)t * D + k) * Hp + j];
      gw[j * D + k] = s;
    }
    float b = 0.0f, w = 0.0f;
    for (int64_t t = 0; t < nc; ++t) {
      b += gb1[(size_t)t * Hp + j];
      w += gw2s[(size_t)t * Hp + j];
    }
    g_b1.data_ptr<float>()[j] = b;
    g_w2s.data_ptr<float>()[j] = w;
  }
  double b2 = 0.0;
  for (int64_t t = 0; t < nc; ++t) b2 += gb2s[t];
  g_b2s.data_ptr<float>()[0] = (float)b2;
  return {g_w1, g_b1, g_w2s, g_b2s, g_a, g_b};
}

}  // namespace nis_enc
