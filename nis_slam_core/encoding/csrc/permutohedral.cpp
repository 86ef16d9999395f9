// Permutohedral lattice A*_3 cell: elevation onto the plane sum(e) = 0 in R^4, the enclosing
// simplex by rounding to the nearest remainder-0 point and ranking (Adams et al. 2010, as in
// PermutoSDF), barycentric weights, and d(weights)/dx. Mirrors permutohedral.py::lattice_simplex.
#include "common.h"

// x86-64: also compile an AVX2 clone of the vectorised loops, picked at load time.
#if defined(__x86_64__) && defined(__GNUC__) && !defined(__clang__)
#define NIS_ENC_CLONES __attribute__((target_clones("avx2", "default")))
#else
#define NIS_ENC_CLONES
#endif

namespace nis_enc {
namespace {

// c ? a : b through bit masks (if-conversion of float selects on int conditions fails, and
// this keeps the loops vectorisable).
inline float blend(bool c, float a, float b) {
  const uint32_t m = 0u - (uint32_t)c;
  return __builtin_bit_cast(float, (__builtin_bit_cast(uint32_t, a) & m) |
                                       (__builtin_bit_cast(uint32_t, b) & ~m));
}

// v[r] for r in 0..3, as blends.
inline float select4(int32_t r, const float* v) {
  return blend(r == 0, v[0], blend(r == 1, v[1], blend(r == 2, v[2], v[3])));
}

struct PermutoCell {
  static constexpr int K = 4;
  struct Chunk {
    uint32_t idx[4][kChunk];
    float w[4][kChunk];
    int32_t rank[4][kChunk];
    int n;
  };
  static void locate(const Points& pts, const float* sc, const float* sh, uint32_t mask,
                     Chunk& out);
  static void grad_x(const Chunk& cell, const float (*G)[kChunk], const float* sc, float* gx0,
                     float* gx1, float* gx2);
};

NIS_ENC_CLONES
void PermutoCell::locate(const Points& pts, const float* sc, const float* sh, uint32_t mask,
                         Chunk& out) {
  const float s0 = sc[0], s1 = sc[1], s2 = sc[2];
  const float h0 = sh[0], h1 = sh[1], h2 = sh[2];
  const int n = pts.n;
  out.n = n;
  for (int i = 0; i < n; ++i) {
    const float c0 = pts.c[0][i] * s0 + h0;
    const float c1 = pts.c[1][i] * s1 + h1;
    const float c2 = pts.c[2][i] * s2 + h2;
    // Elevation (Adams et al.): e_i = sum_{j>=i} c_j - i c_{i-1}; sc holds the column norms.
    const float sm = c2 + c1;
    float el[4] = {sm + c0, sm - c0, c2 - 2.0f * c1, -3.0f * c2};

    // Nearest remainder-0 point (coordinates multiples of 4), coordinate-wise, ties down:
    // 4 ceil(e/4 - 1/2). The subtraction is exact wherever the result is close to a tie.
    int32_t rem[4];
    for (int j = 0; j < 4; ++j) rem[j] = 4 * ceil_int(el[j] * 0.25f - 0.5f);
    const int32_t sum = (rem[0] + rem[1] + rem[2] + rem[3]) >> 2;  // exact: multiples of 4

    // rank[j]: number of coordinates with a larger residual (ties: lower index counts larger).
    float d[4];
    for (int j = 0; j < 4; ++j) d[j] = el[j] - (float)rem[j];
    const int32_t c01 = d[0] < d[1], c02 = d[0] < d[2], c03 = d[0] < d[3];
    const int32_t c12 = d[1] < d[2], c13 = d[1] < d[3], c23 = d[2] < d[3];
    int32_t rk[4] = {c01 + c02 + c03, (1 - c01) + c12 + c13, (1 - c02) + (1 - c12) + c23,
                     (1 - c03) + (1 - c13) + (1 - c23)};
    // Bring the rounded point back onto the plane.
    for (int j = 0; j < 4; ++j) {
      const int32_t r = rk[j] + sum;
      const int32_t wrap = 4 * ((int32_t)(r < 0) - (int32_t)(r > 3));
      rk[j] = (r + wrap) & 3;  // & 3: no-op for finite input, keeps NaN/inf in range
      rem[j] += wrap;
    }

    // Barycentric weights: w_k = D(3-k) - D(4-k), w_0 wrapping around, where D(r) is the
    // delta of the coordinate with rank r. The final ranks order the final residuals
    // (descending), so D is the deltas sorted by a min/max network: no data-dependent
    // indexing, and ties give equal values whichever coordinate they come from.
    float delta[4];
    for (int j = 0; j < 4; ++j) delta[j] = (el[j] - (float)rem[j]) * 0.25f;
    const float a = std::max(delta[0], delta[1]), b = std::min(delta[0], delta[1]);
    const float c = std::max(delta[2], delta[3]), e = std::min(delta[2], delta[3]);
    const float t1 = std::min(a, c), t2 = std::max(b, e);
    const float dr0 = std::max(a, c), dr3 = std::min(b, e);
    const float dr1 = std::max(t1, t2), dr2 = std::min(t1, t2);
    out.w[0][i] = dr3 + (1.0f + (0.0f - dr0));
    out.w[1][i] = dr2 - dr3;
    out.w[2][i] = dr1 - dr2;
    out.w[3][i] = dr0 - dr1;

    // Vertex k: rem + k, minus 4 where rank > 3 - k (first three coordinates), hashed as in
    // spatial_hash with the products expanded: (rem + k - 4 b) P = rem P + k P - b 4P.
    const uint32_t r0 = (uint32_t)rem[0];
    const uint32_t r1 = (uint32_t)rem[1] * kPrime1;
    const uint32_t r2 = (uint32_t)rem[2] * kPrime2;
    for (int k = 0; k < 4; ++k) {
      const uint32_t b0 = 0u - (uint32_t)(rk[0] > 3 - k);  // all ones where the vertex wraps
      const uint32_t b1 = 0u - (uint32_t)(rk[1] > 3 - k);
      const uint32_t b2 = 0u - (uint32_t)(rk[2] > 3 - k);
      const uint32_t h0 = r0 + (uint32_t)k - (b0 & 4u);
      const uint32_t h1 = r1 + (uint32_t)k * kPrime1 - (b1 & (4u * kPrime1));
      const uint32_t h2 = r2 + (uint32_t)k * kPrime2 - (b2 & (4u * kPrime2));
      out.idx[k][i] = (h0 ^ h1 ^ h2) & mask;
    }
    for (int j = 0; j < 4; ++j) out.rank[j][i] = rk[j];
  }
}

// gx0..2[i] += d loss / dx_i, from G[k][i] = d loss / d w_k.
NIS_ENC_CLONES
void PermutoCell::grad_x(const Chunk& cell, const float (*G)[kChunk], const float* sc, float* gx0,
                    float* gx1, float* gx2) {
  const float s0 = sc[0], s1 = sc[1], s2 = sc[2];
  for (int i = 0; i < cell.n; ++i) {
    // d w_k / d e_j = 0.25 ([k == 3 - r_j] - [k == (4 - r_j) mod 4]), so
    // d loss / d e_j = 0.25 dg[r_j] with dg[r] = G[3 - r] - G[(4 - r) mod 4].
    const float dg[4] = {G[3][i] - G[0][i], G[2][i] - G[3][i], G[1][i] - G[2][i],
                         G[0][i] - G[1][i]};
    float ge[4];
    for (int j = 0; j < 4; ++j) ge[j] = 0.25f * select4(cell.rank[j][i], dg);
    // Transpose of the elevation.
    const float g01 = ge[0] + ge[1];
    gx0[i] += (ge[0] - ge[1]) * s0;
    gx1[i] += (g01 - 2.0f * ge[2]) * s1;
    gx2[i] += (g01 + ge[2] - 3.0f * ge[3]) * s2;
  }
}

}  // namespace

void permutohedral_forward(const Problem& p, float* out) {
  forward_dispatch<PermutoCell>(p, out);
}

void permutohedral_backward(const Problem& p, const float* grad_out, int64_t grad_stride,
                            float* grad_table, float* grad_x) {
  backward_dispatch<PermutoCell>(p, grad_out, grad_stride, grad_table, grad_x);
}

}  // namespace nis_enc
