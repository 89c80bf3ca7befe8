// Device helpers of the bev_deformable_attention CUDA kernels: warp sums, staging the MLP weights
// into shared memory, a task's sampling locations (the centre and each offset point, through the
// shared math of common/bev_math.h) and the backward of one bilinear sample of a head's D channels.
#pragma once

#include <cstdint>

#include "../../common/bev_math.h"
#include "shape.cuh"

namespace livip3d {
namespace cuda {
namespace bev_attention {

template <typename acc_t>
__device__ __forceinline__ acc_t warp_sum(acc_t v) {
#pragma unroll
  for (int o = 16; o > 0; o >>= 1) v += __shfl_xor_sync(0xffffffffu, v, o);
  return v;
}

// Stages the MLP weights into shared memory: w1t[k * w1t_stride + j] = w1[j, k] (and w1 itself).
template <typename scalar_t, typename acc_t>
__device__ void stage_mlp(const BevShape<acc_t>& s, const scalar_t* __restrict__ w1, const scalar_t* __restrict__ b1,
                          const scalar_t* __restrict__ w2, acc_t* w1t, acc_t* w1s, acc_t* b1s, acc_t* w2s) {
  const int64_t width1 = 2 * s.head_dim + 2, n = width1 * s.hidden, ld = w1t_stride(s.hidden);
  for (int64_t i = threadIdx.x; i < n; i += blockDim.x) {
    const int64_t j = i / width1, k = i % width1;
    const acc_t v = static_cast<acc_t>(w1[i]);
    w1t[k * ld + j] = v;
    if (w1s != nullptr) w1s[i] = v;
  }
  for (int64_t j = threadIdx.x; j < s.hidden; j += blockDim.x) {
    b1s[j] = static_cast<acc_t>(b1[j]);
    w2s[j] = static_cast<acc_t>(w2[j]);
  }
}

// The sampling locations of one task, the same on every lane.
template <typename acc_t>
struct Locations {
  acc_t cx, cy;  // unclamped centre 2 * ref - 1
  bev::Bilinear<acc_t> centre;
};

template <typename acc_t>
__device__ __forceinline__ Locations<acc_t> centre_at(const BevShape<acc_t>& s, acc_t ref_x, acc_t ref_y) {
  const acc_t limit = bev::grid_clamp_limit<acc_t>();
  Locations<acc_t> loc;
  loc.cx = acc_t(2) * ref_x - acc_t(1);
  loc.cy = acc_t(2) * ref_y - acc_t(1);
  loc.centre = bev::bilinear_border(bev::clamp(loc.cx, -limit, limit), bev::clamp(loc.cy, -limit, limit), s.height,
                                    s.width, s.map.row, s.map.col);
  return loc;
}

template <typename scalar_t, typename acc_t>
__device__ __forceinline__ Locations<acc_t> centre_of(const BevShape<acc_t>& s, const scalar_t* __restrict__ ref,
                                                      int64_t bq) {
  return centre_at(s, static_cast<acc_t>(ref[bq * 2]), static_cast<acc_t>(ref[bq * 2 + 1]));
}

// Offset point p of a task: its bilinear sample (clamped grid), its delta and tanh values and
// whether the clamp passes (for the backward).
template <typename scalar_t, typename acc_t>
struct Point {
  bev::Bilinear<acc_t> bil;
  acc_t dx, dy, tx, ty;
  bool pass_x, pass_y;
};

template <typename scalar_t, typename acc_t>
__device__ __forceinline__ Point<scalar_t, acc_t> point_at(const BevShape<acc_t>& s, const Locations<acc_t>& loc,
                                                           acc_t raw_x, acc_t raw_y) {
  const acc_t limit = bev::grid_clamp_limit<acc_t>();
  Point<scalar_t, acc_t> pt;
  pt.dx = bev::bounded_offset(raw_x, s.offset_scale, s.per_axis_x, &pt.tx);
  pt.dy = bev::bounded_offset(raw_y, s.offset_scale, s.per_axis_y, &pt.ty);
  const acc_t gx = loc.cx + pt.dx, gy = loc.cy + pt.dy;
  pt.pass_x = bev::clamp_passes(gx, -limit, limit);
  pt.pass_y = bev::clamp_passes(gy, -limit, limit);
  pt.bil = bev::bilinear_border(bev::clamp(gx, -limit, limit), bev::clamp(gy, -limit, limit), s.height, s.width,
                                s.map.row, s.map.col);
  return pt;
}

template <typename scalar_t, typename acc_t>
__device__ __forceinline__ Point<scalar_t, acc_t> point_of(const BevShape<acc_t>& s, const Locations<acc_t>& loc,
                                                           const scalar_t* __restrict__ off_task, int64_t p) {
  return point_at<scalar_t, acc_t>(s, loc, static_cast<acc_t>(off_task[2 * p]),
                                   static_cast<acc_t>(off_task[2 * p + 1]));
}

// Backward of one bilinear sample of the head's D channels, lane d holding grads g(d) = grad(d):
// scatters into the value gradient and returns (on every lane) d(loss)/d(normalized grid), zero
// along an axis where the border clamp is active.
template <typename scalar_t, typename acc_t, typename Grad>
__device__ __forceinline__ void sample_backward(const BevShape<acc_t>& s, const bev::Bilinear<acc_t>& bil,
                                                const scalar_t* __restrict__ vh, acc_t* gvh, Grad grad, int lane,
                                                acc_t* ggx, acc_t* ggy) {
  acc_t gix = acc_t(0), giy = acc_t(0);
  for (int64_t d = lane; d < s.head_dim; d += 32) {
    const acc_t g = grad(d);
    acc_t* gp = gvh + d * s.map.channel;
#pragma unroll
    for (int c = 0; c < 4; ++c) {
      if (bil.valid[c]) atomicAdd(gp + bil.offset[c], bil.weight[c] * g);
    }
    bev::sample_channel_pixel_grad(bil, vh + d * s.map.channel, g, &gix, &giy);
  }
  *ggx = warp_sum(gix) * bil.ax.grad_mult;
  *ggy = warp_sum(giy) * bil.ay.grad_mult;
}

}  // namespace bev_attention
}  // namespace cuda
}  // namespace livip3d
