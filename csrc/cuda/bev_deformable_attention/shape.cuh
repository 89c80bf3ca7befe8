// The sizes of a bev_deformable_attention call as the CUDA kernels take them (BevShape), the
// block size, and the shared-memory layout of the generic kernels (per block: the staged MLP
// weights; per warp: a task's scratch).
#pragma once

#include <ATen/ATen.h>

#include <cstdint>

#include "../../bev_map.h"

namespace livip3d {
namespace cuda {
namespace bev_attention {

constexpr int kMaxWarpsPerBlock = 8;
constexpr int64_t kSharedBudget = 96 * 1024;  // per block; above 48 KiB needs the opt-in below

template <typename acc_t>
struct BevShape {
  int64_t num_query, num_heads, head_dim, num_points, hidden, height, width, channels, tasks;
  MapStrides map;
  acc_t offset_scale, temperature, per_axis_x, per_axis_y;
};

template <typename acc_t>
BevShape<acc_t> shape_of(const at::Tensor& value, const at::Tensor& offsets, const at::Tensor& w1, int64_t num_heads,
                         double offset_scale, double temperature) {
  BevShape<acc_t> s;
  s.channels = value.size(1);
  s.height = value.size(2);
  s.width = value.size(3);
  s.num_query = offsets.size(1);
  s.num_heads = num_heads;
  s.head_dim = s.channels / num_heads;
  s.num_points = offsets.size(3);
  s.hidden = w1.size(0);
  s.tasks = value.size(0) * s.num_query * num_heads;
  s.map = map_strides(value);
  s.offset_scale = static_cast<acc_t>(offset_scale);
  s.temperature = static_cast<acc_t>(temperature);
  s.per_axis_x = static_cast<acc_t>(2.0 / static_cast<double>(s.width));
  s.per_axis_y = static_cast<acc_t>(2.0 / static_cast<double>(s.height));
  return s;
}

// Row stride of w1 transposed in shared memory, (2D + 2) rows of hidden: one padding column, so
// that staging it (consecutive threads write consecutive rows k of one column j) hits distinct
// banks; unpadded, a row is 32 floats and those writes are a 32-way bank conflict.
__host__ __device__ inline int64_t w1t_stride(int64_t hidden) { return hidden + 1; }

// Shared-memory sizes (in acc_t elements). Block: w1 transposed (2D + 2, hidden) with row stride
// w1t_stride, b1, w2, and for the backward w1 itself (hidden, 2D + 2): lanes over j read the
// first, lanes over d the second, both without bank conflicts.
template <typename acc_t>
__host__ __device__ inline int64_t block_floats(const BevShape<acc_t>& s, bool backward) {
  const int64_t width1 = 2 * s.head_dim + 2;
  return width1 * w1t_stride(s.hidden) + (backward ? width1 * s.hidden : 0) + 2 * s.hidden;
}

// Per warp. Forward: samples S (P, D), query Q (D), deltas DX, DY (P), per-lane logit partials
// LP (P, 32), logits / weights L (P). Backward adds pre-activations PRE (P, hidden), GW (P),
// GP and GPS (hidden) and the warp's MLP gradient partial (mlp_floats).
template <typename acc_t>
__host__ __device__ inline int64_t mlp_floats(const BevShape<acc_t>& s) {
  return (2 * s.head_dim + 2) * s.hidden + 2 * s.hidden + 1;
}

template <typename acc_t>
__host__ __device__ inline int64_t warp_floats(const BevShape<acc_t>& s, bool backward) {
  const int64_t p = s.num_points, d = s.head_dim;
  int64_t n = p * d + d + 2 * p + 32 * p + p;
  if (backward) n += p * s.hidden + p + 2 * s.hidden + mlp_floats(s);
  return n;
}

template <typename acc_t>
struct WarpScratch {
  acc_t *S, *Q, *DX, *DY, *LP, *L, *PRE, *GW, *GP, *GPS, *GM;
  __device__ WarpScratch(acc_t* base, const BevShape<acc_t>& s, bool backward) {
    const int64_t p = s.num_points, d = s.head_dim;
    S = base;
    Q = S + p * d;
    DX = Q + d;
    DY = DX + p;
    LP = DY + p;
    L = LP + 32 * p;
    PRE = L + p;
    GW = PRE + (backward ? p * s.hidden : 0);
    GP = GW + (backward ? p : 0);
    GPS = GP + (backward ? s.hidden : 0);
    GM = GPS + (backward ? s.hidden : 0);
  }
};

}  // namespace bev_attention
}  // namespace cuda
}  // namespace livip3d
