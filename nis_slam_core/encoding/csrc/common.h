// Shared pieces of the CPU encoding kernels: the spatial hash, float floor/ceil matching
// torch for finite input, and the forward/backward drivers over points and levels.
//
// A cell type (PermutoCell, CubeCell) locates a chunk of kChunk points at one level in
// structure-of-arrays form (branch-free loops the compiler vectorises): K vertex indices and
// weights per point, plus what it needs to differentiate the weights w.r.t. the points. The
// drivers here do the table gathers and scatters. The Python reference implementations mirror
// every float operation of the cells in the same order, so the discrete decisions (floor,
// rounding, ranking) agree bit for bit and the outputs agree to float rounding.
#pragma once

#include <omp.h>

#include <algorithm>
#include <cstdint>
#include <cstring>
#include <vector>

namespace nis_enc {

// Points located together per level; their inputs and vertex data stay in L1.
constexpr int kChunk = 128;
// Chunks per task in the point-parallel loops (forward, position-only backward): a task runs
// level by level over its kGroup * kChunk points.
constexpr int kGroup = 16;
// Points per block of the table backward; its scratch is kBlock * (L*F + 3 * threads) floats.
constexpr int64_t kBlock = 65536;
// Points ahead whose table rows are prefetched in the gather/scatter loops (random access).
constexpr int kPrefetch = 8;

// Instant-NGP spatial hash of an integer 3-D key, reduced to [0, mask] (table size mask + 1,
// a power of two). Unsigned arithmetic: wrap-around is defined.
constexpr uint32_t kPrime1 = 2654435761u;
constexpr uint32_t kPrime2 = 805459861u;
inline uint32_t spatial_hash(int32_t a, int32_t b, int32_t c, uint32_t mask) {
  return ((uint32_t)a ^ (uint32_t)b * kPrime1 ^ (uint32_t)c * kPrime2) & mask;
}

// floor(v) and ceil(v) as ints (as torch.floor/ceil for finite input). The input is clamped
// to +-2^26 first (NaN maps to the upper bound) so the conversion and the integer lattice
// arithmetic after it (4 x, sums of four) never overflow; every coordinate the encodings
// accept (|x| / scale < 10^7) lies inside.
inline float clamp_int_range(float v) {
  v = v < 67108864.0f ? v : 67108864.0f;
  return v > -67108864.0f ? v : -67108864.0f;
}
inline int32_t floor_int(float v) {
  v = clamp_int_range(v);
  const int32_t i = (int32_t)v;
  return i - (int32_t)(v < (float)i);
}
inline int32_t ceil_int(float v) {
  v = clamp_int_range(v);
  const int32_t i = (int32_t)v;
  return i + (int32_t)(v > (float)i);
}

// Problem description shared by both encodings. x: [N,3]; table: [R,F], level l owning rows
// offsets[l] .. offsets[l+1] (a power of two of them); scale, shift: [L,3].
struct Problem {
  const float* x;
  int64_t n_points;
  const float* table;
  const int64_t* offsets;  // [L+1]
  int n_levels;
  int n_features;  // F
  const float* scale;
  const float* shift;
  int n_threads;
};

// Hash mask of level l: its row count minus one.
inline uint32_t level_mask(const Problem& p, int l) {
  return (uint32_t)(p.offsets[l + 1] - p.offsets[l] - 1);
}

// A chunk of points in structure-of-arrays form (unused lanes zero).
struct Points {
  float c[3][kChunk];
  int n;
};

inline void load_points(const Problem& p, int64_t n0, Points& pts) {
  pts.n = (int)std::min<int64_t>(kChunk, p.n_points - n0);
  const float* x = p.x + 3 * n0;
  for (int i = 0; i < pts.n; ++i) {
    pts.c[0][i] = x[3 * i];
    pts.c[1][i] = x[3 * i + 1];
    pts.c[2][i] = x[3 * i + 2];
  }
  for (int i = pts.n; i < kChunk; ++i) pts.c[0][i] = pts.c[1][i] = pts.c[2][i] = 0.0f;
}

// One table row of FT = 2 or 4 floats as a GCC/Clang (SSE-sized) vector: one load,
// multiply-add and store per row. Lane-wise the arithmetic is the scalar one, in the same
// order. Other feature counts use scalar loops.
template <int FT>
constexpr bool kVectorRow = FT == 2 || FT == 4;

typedef float Float2 __attribute__((vector_size(2 * sizeof(float))));
typedef float Float4 __attribute__((vector_size(4 * sizeof(float))));

template <int FT>
struct Row;

template <class VT, int FT>
struct RowOps {
  typedef VT V;
  static V load(const float* p) {
    V v;
    std::memcpy(&v, p, sizeof(V));
    return v;
  }
  static void store(float* p, V v) { std::memcpy(p, &v, sizeof(V)); }
  static float dot(V a, V b) {  // ((0 + a0 b0) + a1 b1) + ..., as the scalar loop
    const V prod = a * b;
    float s = 0.0f;
    for (int f = 0; f < FT; ++f) s += prod[f];
    return s;
  }
};

template <>
struct Row<2> : RowOps<Float2, 2> {};
template <>
struct Row<4> : RowOps<Float4, 4> {};

template <class Cell>
inline void prefetch_rows(const typename Cell::Chunk& cell, int i, const float* rows, int F) {
  if (i >= cell.n) return;
  for (int k = 0; k < Cell::K; ++k) __builtin_prefetch(rows + (int64_t)cell.idx[k][i] * F);
}

// out[i*stride + f] = sum_k w_ki table[idx_ki, f] for the chunk's points.
template <class Cell, int FT>
inline void chunk_gather(const typename Cell::Chunk& cell, const float* tl, int F_runtime,
                         float* __restrict out, int64_t stride) {
  constexpr int K = Cell::K;
  for (int i = 0; i < cell.n; ++i, out += stride) {
    prefetch_rows<Cell>(cell, i + kPrefetch, tl, FT > 0 ? FT : F_runtime);
    if constexpr (FT > 0) {
      float acc[FT] = {};
      for (int k = 0; k < K; ++k) {
        const float* e = tl + (int64_t)cell.idx[k][i] * FT;
        const float w = cell.w[k][i];
        for (int f = 0; f < FT; ++f) acc[f] += w * e[f];
      }
      for (int f = 0; f < FT; ++f) out[f] = acc[f];
    } else {
      const int F = FT > 0 ? FT : F_runtime;
      for (int f = 0; f < F; ++f) out[f] = 0.0f;
      for (int k = 0; k < K; ++k) {
        const float* e = tl + (int64_t)cell.idx[k][i] * F;
        const float w = cell.w[k][i];
        for (int f = 0; f < F; ++f) out[f] += w * e[f];
      }
    }
  }
}

// For one located chunk at one level, with g the gradient rows (stride g_stride):
// G[k][i] = sum_f g_if table[idx_ki, f] (when G is given) and gt[idx_ki, f] += w_ki g_if
// (when gt is given).
template <class Cell, int FT>
inline void chunk_vertex_grads(const typename Cell::Chunk& cell, const float* tl,
                               float* __restrict gt, const float* g, int64_t g_stride,
                               int F_runtime, float (*__restrict G)[kChunk]) {
  constexpr int K = Cell::K;
  const int F = FT > 0 ? FT : F_runtime;
  for (int i = 0; i < cell.n; ++i, g += g_stride) {
    if (gt != nullptr) prefetch_rows<Cell>(cell, i + kPrefetch, gt, F);
    if (G != nullptr) prefetch_rows<Cell>(cell, i + kPrefetch, tl, F);
    if constexpr (kVectorRow<FT>) {
      const typename Row<FT>::V gv = Row<FT>::load(g);
      for (int k = 0; k < K; ++k) {
        const int64_t base = (int64_t)cell.idx[k][i] * FT;
        if (gt != nullptr) {
          Row<FT>::store(gt + base, Row<FT>::load(gt + base) + cell.w[k][i] * gv);
        }
        if (G != nullptr) G[k][i] = Row<FT>::dot(gv, Row<FT>::load(tl + base));
      }
    } else {
      for (int k = 0; k < K; ++k) {
        const int64_t base = (int64_t)cell.idx[k][i] * F;
        if (gt != nullptr) {
          const float w = cell.w[k][i];
          for (int f = 0; f < F; ++f) gt[base + f] += w * g[f];
        }
        if (G != nullptr) {
          float s = 0.0f;
          for (int f = 0; f < F; ++f) s += g[f] * tl[base + f];
          G[k][i] = s;
        }
      }
    }
  }
}

// Forward: out[n, l*F + f] = sum_k w_k table[l, idx_k, f]. Parallel over point groups.
template <class Cell, int FT>
void forward_impl(const Problem& p, float* out) {
  constexpr int64_t kGroupPoints = (int64_t)kGroup * kChunk;
  const int L = p.n_levels;
  const int F = FT > 0 ? FT : p.n_features;
  const int64_t LF = (int64_t)L * F;
  const int64_t n_groups = (p.n_points + kGroupPoints - 1) / kGroupPoints;
#pragma omp parallel num_threads(p.n_threads)
  {
    std::vector<Points> pts(kGroup);
    typename Cell::Chunk cell;
#pragma omp for schedule(dynamic, 1)
    for (int64_t grp = 0; grp < n_groups; ++grp) {
      const int64_t g0 = grp * kGroupPoints;
      const int n_chunks = (int)((std::min(p.n_points - g0, kGroupPoints) + kChunk - 1) / kChunk);
      for (int c = 0; c < n_chunks; ++c) load_points(p, g0 + (int64_t)c * kChunk, pts[c]);
      for (int l = 0; l < L; ++l) {
        const float* tl = p.table + p.offsets[l] * F;
        const uint32_t mask = level_mask(p, l);
        for (int c = 0; c < n_chunks; ++c) {
          Cell::locate(pts[c], p.scale + 3 * l, p.shift + 3 * l, mask, cell);
          chunk_gather<Cell, FT>(cell, tl, F, out + (g0 + (int64_t)c * kChunk) * LF + l * F, LF);
        }
      }
    }
  }
}

// Position-only backward (frozen table, e.g. tracking): parallel over point groups.
template <class Cell, int FT>
void backward_x_impl(const Problem& p, const float* grad_out, int64_t gs, float* grad_x) {
  constexpr int K = Cell::K;
  constexpr int64_t kGroupPoints = (int64_t)kGroup * kChunk;
  const int L = p.n_levels;
  const int F = FT > 0 ? FT : p.n_features;
  const int64_t n_groups = (p.n_points + kGroupPoints - 1) / kGroupPoints;
#pragma omp parallel num_threads(p.n_threads)
  {
    std::vector<Points> pts(kGroup);
    typename Cell::Chunk cell;
    float G[K][kChunk];
    std::vector<float> gx((size_t)kGroup * 3 * kChunk);  // [chunk][3][kChunk]
#pragma omp for schedule(dynamic, 1)
    for (int64_t grp = 0; grp < n_groups; ++grp) {
      const int64_t g0 = grp * kGroupPoints;
      const int n_chunks = (int)((std::min(p.n_points - g0, kGroupPoints) + kChunk - 1) / kChunk);
      for (int c = 0; c < n_chunks; ++c) load_points(p, g0 + (int64_t)c * kChunk, pts[c]);
      std::fill(gx.begin(), gx.end(), 0.0f);
      for (int l = 0; l < L; ++l) {
        const float* tl = p.table + p.offsets[l] * F;
        const uint32_t mask = level_mask(p, l);
        for (int c = 0; c < n_chunks; ++c) {
          const int64_t n0 = g0 + (int64_t)c * kChunk;
          Cell::locate(pts[c], p.scale + 3 * l, p.shift + 3 * l, mask, cell);
          chunk_vertex_grads<Cell, FT>(cell, tl, nullptr, grad_out + n0 * gs + l * F, gs, F, G);
          float* q = gx.data() + (size_t)c * 3 * kChunk;
          Cell::grad_x(cell, G, p.scale + 3 * l, q, q + kChunk, q + 2 * kChunk);
        }
      }
      for (int c = 0; c < n_chunks; ++c) {
        const float* q = gx.data() + (size_t)c * 3 * kChunk;
        float* o = grad_x + 3 * (g0 + (int64_t)c * kChunk);
        for (int i = 0; i < pts[c].n; ++i) {
          o[3 * i] = q[i];
          o[3 * i + 1] = q[kChunk + i];
          o[3 * i + 2] = q[2 * kChunk + i];
        }
      }
    }
  }
}

// Backward with the table gradient (grad_table zeroed [R,F]; grad_x [N,3] optional).
// Level-owned: thread t handles levels t, t + nt, ... (a fixed assignment, so every table
// row is written by one thread, in point order: deterministic, no atomics). Per block of
// points, each thread first copies its levels' gradient columns out of grad_out into a
// contiguous [level][point][F] buffer, then runs level by level over the whole block (the
// level's table rows stay in cache). Position gradients go to a [3][block] buffer per
// thread, summed in thread order after a barrier. The scratch buffers are thread_local and
// reused across calls (no page faults per call).
template <class Cell, int FT>
void backward_table_impl(const Problem& p, const float* grad_out, int64_t gs, float* grad_table,
                         float* grad_x) {
  constexpr int K = Cell::K;
  const int L = p.n_levels;
  const int F = FT > 0 ? FT : p.n_features;
  const bool need_x = grad_x != nullptr;
  const int nt = std::max(1, std::min(p.n_threads, L));
  const int64_t bsize = std::min<int64_t>(kBlock, p.n_points);
  std::vector<float*> accs(nt, nullptr);
  for (int64_t b0 = 0; b0 < p.n_points; b0 += bsize) {
    const int64_t nb = std::min(bsize, p.n_points - b0);
#pragma omp parallel num_threads(nt)
    {
      const int tid = omp_get_thread_num();
      const int n_own = (L - tid + nt - 1) / nt;
      thread_local std::vector<float> gbuf_tls, abuf_tls;
      std::vector<float>& gbuf = gbuf_tls;  // resolve the thread-local address once
      if (gbuf.size() < (size_t)n_own * bsize * F) gbuf.resize((size_t)n_own * bsize * F);
      float* const gdst = gbuf.data();
      for (int64_t i = 0; i < nb; ++i) {
        const float* row = grad_out + (b0 + i) * gs;
        for (int j = 0; j < n_own; ++j) {
          std::memcpy(gdst + ((size_t)j * bsize + i) * F, row + (int64_t)(tid + j * nt) * F,
                      F * sizeof(float));
        }
      }
      float* a = nullptr;
      if (need_x) {
        std::vector<float>& abuf = abuf_tls;
        if (abuf.size() < (size_t)3 * bsize) abuf.resize((size_t)3 * bsize);
        a = abuf.data();
        std::fill(a, a + 3 * bsize, 0.0f);
        accs[tid] = a;
      }
      Points pts;
      typename Cell::Chunk cell;
      float G[K][kChunk];
      for (int j = 0; j < n_own; ++j) {
        const int l = tid + j * nt;
        const float* tl = p.table + p.offsets[l] * F;
        float* gt = grad_table + p.offsets[l] * F;
        const uint32_t mask = level_mask(p, l);
        const float* gl = gdst + (size_t)j * bsize * F;
        for (int64_t c0 = 0; c0 < nb; c0 += kChunk) {
          load_points(p, b0 + c0, pts);
          Cell::locate(pts, p.scale + 3 * l, p.shift + 3 * l, mask, cell);
          chunk_vertex_grads<Cell, FT>(cell, tl, gt, gl + c0 * F, F, F, need_x ? G : nullptr);
          if (need_x) {
            Cell::grad_x(cell, G, p.scale + 3 * l, a + c0, a + bsize + c0, a + 2 * bsize + c0);
          }
        }
      }
      if (need_x) {
#pragma omp barrier
#pragma omp for schedule(static)
        for (int64_t i = 0; i < nb; ++i) {
          float s0 = 0.0f, s1 = 0.0f, s2 = 0.0f;
          for (int t = 0; t < nt; ++t) {
            s0 += accs[t][i];
            s1 += accs[t][bsize + i];
            s2 += accs[t][2 * bsize + i];
          }
          float* out = grad_x + 3 * (b0 + i);
          out[0] = s0;
          out[1] = s1;
          out[2] = s2;
        }
      }
    }
  }
}

// Dispatch on the feature count: 1, 2, 4 and 8 are compiled with a fixed row length.
template <class Cell>
void forward_dispatch(const Problem& p, float* out) {
  switch (p.n_features) {
    case 1: forward_impl<Cell, 1>(p, out); break;
    case 2: forward_impl<Cell, 2>(p, out); break;
    case 4: forward_impl<Cell, 4>(p, out); break;
    case 8: forward_impl<Cell, 8>(p, out); break;
    default: forward_impl<Cell, 0>(p, out); break;
  }
}

// Backward. grad_out: [N, L*F] with row stride gs >= L*F (e.g. a column slice of the gradient
// of a concatenation). grad_table (zeroed [R,F]) and grad_x ([N,3]) are each optional.
template <class Cell, int FT>
void backward_impl(const Problem& p, const float* g, int64_t gs, float* gt, float* gx) {
  if (gt != nullptr) {
    backward_table_impl<Cell, FT>(p, g, gs, gt, gx);
  } else if (gx != nullptr) {
    backward_x_impl<Cell, FT>(p, g, gs, gx);
  }
}

template <class Cell>
void backward_dispatch(const Problem& p, const float* g, int64_t gs, float* gt, float* gx) {
  switch (p.n_features) {
    case 1: backward_impl<Cell, 1>(p, g, gs, gt, gx); break;
    case 2: backward_impl<Cell, 2>(p, g, gs, gt, gx); break;
    case 4: backward_impl<Cell, 4>(p, g, gs, gt, gx); break;
    case 8: backward_impl<Cell, 8>(p, g, gs, gt, gx); break;
    default: backward_impl<Cell, 0>(p, g, gs, gt, gx); break;
  }
}

void permutohedral_forward(const Problem& p, float* out);
void permutohedral_backward(const Problem& p, const float* grad_out, int64_t grad_stride,
                            float* grad_table, float* grad_x);
void hashgrid_forward(const Problem& p, float* out);
void hashgrid_backward(const Problem& p, const float* grad_out, int64_t grad_stride,
                       float* grad_table, float* grad_x);

}  // namespace nis_enc
