// Cube (trilinear) hash-grid cell, Instant-NGP style: floor, fractional part, 8 corners,
// trilinear weights and d(weights)/dx. Mirrors hashgrid.py::grid_cell.
#include "common.h"

#if defined(__x86_64__) && defined(__GNUC__) && !defined(__clang__)
#define NIS_ENC_CLONES __attribute__((target_clones("avx2", "default")))
#else
#define NIS_ENC_CLONES
#endif

namespace nis_enc {
namespace {

struct CubeCell {
  static constexpr int K = 8;
  struct Chunk {
    uint32_t idx[8][kChunk];
    float w[8][kChunk];
    float t[3][kChunk];  // fractional position inside the cell
    int n;
  };
  static void locate(const Points& pts, const float* sc, const float* sh, uint32_t mask,
                     Chunk& out);
  static void grad_x(const Chunk& cell, const float (*G)[kChunk], const float* sc, float* gx0,
                     float* gx1, float* gx2);
};

NIS_ENC_CLONES
void CubeCell::locate(const Points& pts, const float* sc, const float* sh, uint32_t mask,
                      Chunk& out) {
  const float s[3] = {sc[0], sc[1], sc[2]};
  const float h[3] = {sh[0], sh[1], sh[2]};
  const int n = pts.n;
  out.n = n;
  for (int i = 0; i < n; ++i) {
    int32_t c[3];
    float t[3];
    for (int j = 0; j < 3; ++j) {
      const float u = pts.c[j][i] * s[j] + h[j];
      c[j] = floor_int(u);
      t[j] = u - (float)c[j];
      out.t[j][i] = t[j];
    }
    for (int k = 0; k < 8; ++k) {
      const int bx = k & 1, by = (k >> 1) & 1, bz = (k >> 2) & 1;
      const float wx = bx ? t[0] : 1.0f - t[0];
      const float wy = by ? t[1] : 1.0f - t[1];
      const float wz = bz ? t[2] : 1.0f - t[2];
      out.w[k][i] = wx * wy * wz;
      out.idx[k][i] = spatial_hash(c[0] + bx, c[1] + by, c[2] + bz, mask);
    }
  }
}

NIS_ENC_CLONES
void CubeCell::grad_x(const Chunk& cell, const float (*G)[kChunk], const float* sc, float* gx0,
                    float* gx1, float* gx2) {
  const float a0 = sc[0], a1 = sc[1], a2 = sc[2];
  for (int i = 0; i < cell.n; ++i) {
    const float t0 = cell.t[0][i], t1 = cell.t[1][i], t2 = cell.t[2][i];
    const float u0 = 1.0f - t0, u1 = 1.0f - t1, u2 = 1.0f - t2;
    float g[8];
    for (int k = 0; k < 8; ++k) g[k] = G[k][i];
    // Corner k has offsets (k & 1, k >> 1 & 1, k >> 2 & 1).
    const float dx = u1 * u2 * (g[1] - g[0]) + t1 * u2 * (g[3] - g[2]) +
                     u1 * t2 * (g[5] - g[4]) + t1 * t2 * (g[7] - g[6]);
    const float dy = u0 * u2 * (g[2] - g[0]) + t0 * u2 * (g[3] - g[1]) +
                     u0 * t2 * (g[6] - g[4]) + t0 * t2 * (g[7] - g[5]);
    const float dz = u0 * u1 * (g[4] - g[0]) + t0 * u1 * (g[5] - g[1]) +
                     u0 * t1 * (g[6] - g[2]) + t0 * t1 * (g[7] - g[3]);
    gx0[i] += dx * a0;
    gx1[i] += dy * a1;
    gx2[i] += dz * a2;
  }
}

}  // namespace

void hashgrid_forward(const Problem& p, float* out) { forward_dispatch<CubeCell>(p, out); }

void hashgrid_backward(const Problem& p, const float* grad_out, int64_t grad_stride,
                       float* grad_table, float* grad_x) {
  backward_dispatch<CubeCell>(p, grad_out, grad_stride, grad_table, grad_x);
}

}  // namespace nis_enc
