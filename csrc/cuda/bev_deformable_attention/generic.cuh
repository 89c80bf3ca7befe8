// The generic bev_deformable_attention CUDA kernels, for every shape and dtype: one warp per
// (b, q, h) task, lanes over channels d (sampling, weighted sum) or hidden units j (the MLP),
// exchanging through the warp's shared memory; the MLP weights are staged once per block. The
// backward runs persistent warps that recompute the forward of their tasks and backpropagate, and
// finish_backward_kernel reduces the blocks' MLP gradients in a fixed order.
#pragma once

#include <cstdint>

#include "../../common/bev_math.h"
#include "device.cuh"
#include "shape.cuh"

namespace livip3d {
namespace cuda {
namespace bev_attention {

// The forward of one task up to the softmax weights, into the warp scratch: S, Q, DX, DY and L
// (the weights). Ends with the warp synchronized. With pre != nullptr the pre-activations are kept.
template <typename scalar_t, typename acc_t>
__device__ void task_forward(const BevShape<acc_t>& s, const WarpScratch<acc_t>& w, const Locations<acc_t>& loc,
                             const scalar_t* __restrict__ vh, const scalar_t* __restrict__ qh,
                             const scalar_t* __restrict__ off_task, const acc_t* w1t, const acc_t* b1s,
                             const acc_t* w2s, acc_t b2, int lane, bool keep_pre) {
  const int64_t d_n = s.head_dim, p_n = s.num_points, hid = s.hidden, ld = w1t_stride(hid);
  for (int64_t d = lane; d < d_n; d += 32) w.Q[d] = static_cast<acc_t>(qh[d]);
  for (int64_t p = 0; p < p_n; ++p) {
    const Point<scalar_t, acc_t> pt = point_of(s, loc, off_task, p);
    if (lane == 0) {
      w.DX[p] = pt.dx;
      w.DY[p] = pt.dy;
    }
    for (int64_t d = lane; d < d_n; d += 32) w.S[p * d_n + d] = bev::sample_channel(pt.bil, vh + d * s.map.channel);
  }
  __syncwarp();
  // MLP: lane j computes pre[p][j] for its hidden units; per-lane partial logits, then warp sums.
  for (int64_t p = 0; p < p_n; ++p) w.LP[p * 32 + lane] = acc_t(0);
  for (int64_t j = lane; j < hid; j += 32) {
    acc_t base = b1s[j];
    for (int64_t d = 0; d < d_n; ++d) base += w1t[(d_n + d) * ld + j] * w.Q[d];
    const acc_t cx = w1t[2 * d_n * ld + j], cy = w1t[(2 * d_n + 1) * ld + j];
    for (int64_t p = 0; p < p_n; ++p) {
      acc_t pre = base;
      const acc_t* sp = w.S + p * d_n;
      for (int64_t d = 0; d < d_n; ++d) pre += w1t[d * ld + j] * sp[d];
      pre += cx * w.DX[p];
      pre += cy * w.DY[p];
      if (keep_pre) w.PRE[p * hid + j] = pre;
      w.LP[p * 32 + lane] += w2s[j] * bev::relu(pre);
    }
  }
  for (int64_t p = 0; p < p_n; ++p) {
    const acc_t logit = warp_sum(w.LP[p * 32 + lane]) + b2;
    if (lane == 0) w.L[p] = logit;
  }
  __syncwarp();
  if (lane == 0) bev::softmax_t(w.L, p_n, s.temperature);
  __syncwarp();
}

template <typename scalar_t, typename acc_t>
__global__ void bev_attention_forward_kernel(BevShape<acc_t> s, const scalar_t* __restrict__ value,
                                             const scalar_t* __restrict__ ref, const scalar_t* __restrict__ offsets,
                                             const scalar_t* __restrict__ query, const scalar_t* __restrict__ w1,
                                             const scalar_t* __restrict__ b1, const scalar_t* __restrict__ w2,
                                             const scalar_t* __restrict__ b2, scalar_t* __restrict__ centre,
                                             scalar_t* __restrict__ context) {
  extern __shared__ __align__(16) unsigned char shared_bytes[];
  acc_t* smem = reinterpret_cast<acc_t*>(shared_bytes);
  const int64_t width1 = 2 * s.head_dim + 2;
  acc_t* w1t = smem;
  acc_t* b1s = w1t + width1 * w1t_stride(s.hidden);
  acc_t* w2s = b1s + s.hidden;
  stage_mlp<scalar_t, acc_t>(s, w1, b1, w2, w1t, nullptr, b1s, w2s);
  __syncthreads();
  const int warp = threadIdx.x / 32, lane = threadIdx.x % 32;
  const int64_t task = static_cast<int64_t>(blockIdx.x) * (blockDim.x / 32) + warp;
  if (task >= s.tasks) return;
  const WarpScratch<acc_t> w(w2s + s.hidden + warp * warp_floats(s, false), s, false);
  const int64_t h = task % s.num_heads, bq = task / s.num_heads, b = bq / s.num_query;
  const int64_t d_n = s.head_dim;
  const scalar_t* vh = value + b * s.map.batch + h * d_n * s.map.channel;
  const Locations<acc_t> loc = centre_of(s, ref, bq);
  const int64_t row = bq * s.channels + h * d_n;
  for (int64_t d = lane; d < d_n; d += 32) {
    centre[row + d] = static_cast<scalar_t>(bev::sample_channel(loc.centre, vh + d * s.map.channel));
  }
  task_forward<scalar_t, acc_t>(s, w, loc, vh, query + row, offsets + task * s.num_points * 2, w1t, b1s, w2s,
                                static_cast<acc_t>(b2[0]), lane, false);
  for (int64_t d = lane; d < d_n; d += 32) {
    acc_t sum = acc_t(0);
    for (int64_t p = 0; p < s.num_points; ++p) sum += w.L[p] * w.S[p * d_n + d];
    context[row + d] = static_cast<scalar_t>(sum);
  }
}

template <typename scalar_t, typename acc_t>
__global__ void bev_attention_backward_kernel(
    BevShape<acc_t> s, const scalar_t* __restrict__ grad_centre, const scalar_t* __restrict__ grad_context,
    const scalar_t* __restrict__ value, const scalar_t* __restrict__ ref, const scalar_t* __restrict__ offsets,
    const scalar_t* __restrict__ query, const scalar_t* __restrict__ w1, const scalar_t* __restrict__ b1,
    const scalar_t* __restrict__ w2, const scalar_t* __restrict__ b2, acc_t* __restrict__ grad_value,
    acc_t* __restrict__ grad_ref_heads, acc_t* __restrict__ grad_offsets, acc_t* __restrict__ grad_query,
    acc_t* __restrict__ mlp_partials) {
  extern __shared__ __align__(16) unsigned char shared_bytes[];
  acc_t* smem = reinterpret_cast<acc_t*>(shared_bytes);
  const int64_t d_n = s.head_dim, p_n = s.num_points, hid = s.hidden, width1 = 2 * d_n + 2;
  acc_t* w1t = smem;
  acc_t* w1s = w1t + width1 * w1t_stride(hid);
  acc_t* b1s = w1s + width1 * hid;
  acc_t* w2s = b1s + hid;
  stage_mlp<scalar_t, acc_t>(s, w1, b1, w2, w1t, w1s, b1s, w2s);
  const int warps = blockDim.x / 32, warp = threadIdx.x / 32, lane = threadIdx.x % 32;
  const WarpScratch<acc_t> w(w2s + hid + warp * warp_floats(s, true), s, true);
  const int64_t mlp_n = mlp_floats(s);
  acc_t* gw1t = w.GM;  // (2D + 2, hidden): lane j owns column j
  acc_t* gb1 = gw1t + width1 * hid;
  acc_t* gw2 = gb1 + hid;
  acc_t* gb2 = gw2 + hid;
  for (int64_t i = lane; i < mlp_n; i += 32) w.GM[i] = acc_t(0);
  __syncthreads();
  const acc_t b2v = static_cast<acc_t>(b2[0]);

  for (int64_t task = static_cast<int64_t>(blockIdx.x) * warps + warp; task < s.tasks;
       task += static_cast<int64_t>(gridDim.x) * warps) {
    const int64_t h = task % s.num_heads, bq = task / s.num_heads, b = bq / s.num_query;
    const int64_t row = bq * s.channels + h * d_n;
    const scalar_t* vh = value + b * s.map.batch + h * d_n * s.map.channel;
    acc_t* gvh = grad_value + b * s.map.batch + h * d_n * s.map.channel;
    const scalar_t* off_task = offsets + task * p_n * 2;
    const Locations<acc_t> loc = centre_of(s, ref, bq);
    task_forward<scalar_t, acc_t>(s, w, loc, vh, query + row, off_task, w1t, b1s, w2s, b2v, lane, true);
    const scalar_t* gctx = grad_context + row;
    // d/d(weight_p) = sum_d gctx[d] * S[p][d]; softmax of logit / T.
    acc_t dot = acc_t(0);
    for (int64_t p = 0; p < p_n; ++p) {
      acc_t g = acc_t(0);
      for (int64_t d = lane; d < d_n; d += 32) g += static_cast<acc_t>(gctx[d]) * w.S[p * d_n + d];
      g = warp_sum(g);
      if (lane == 0) w.GW[p] = g;
      dot += w.L[p] * g;
    }
    for (int64_t j = lane; j < hid; j += 32) w.GPS[j] = acc_t(0);
    __syncwarp();
    acc_t gcx = acc_t(0), gcy = acc_t(0);
    for (int64_t p = 0; p < p_n; ++p) {
      const acc_t weight = w.L[p];
      const acc_t glogit = weight * (w.GW[p] - dot) / s.temperature;
      if (lane == 0) *gb2 += glogit;
      const acc_t* sp = w.S + p * d_n;
      acc_t gdx = acc_t(0), gdy = acc_t(0);
      for (int64_t j = lane; j < hid; j += 32) {
        const acc_t pre = w.PRE[p * hid + j];
        // torch.relu's gradient: NaN passes; glogit * relu(pre) for every unit, as the reference's
        // w2 gradient (a non-finite glogit reaches the inactive units too).
        const acc_t gp = bev::relu_passes(pre) ? glogit * w2s[j] : acc_t(0);
        w.GP[j] = gp;
        w.GPS[j] += gp;
        gw2[j] += glogit * bev::relu(pre);
        gb1[j] += gp;
        for (int64_t d = 0; d < d_n; ++d) gw1t[d * hid + j] += gp * sp[d];
        gw1t[2 * d_n * hid + j] += gp * w.DX[p];
        gw1t[(2 * d_n + 1) * hid + j] += gp * w.DY[p];
        gdx += gp * w1t[2 * d_n * w1t_stride(hid) + j];
        gdy += gp * w1t[(2 * d_n + 1) * w1t_stride(hid) + j];
      }
      gdx = warp_sum(gdx);
      gdy = warp_sum(gdy);
      __syncwarp();
      // d/d(sample) = weight * gctx + w1[:, :D]^T gp; then the sample's own backward.
      const Point<scalar_t, acc_t> pt = point_of(s, loc, off_task, p);
      auto grad = [&](int64_t d) {
        acc_t g = weight * static_cast<acc_t>(gctx[d]);
        for (int64_t j = 0; j < hid; ++j) g += w.GP[j] * w1s[j * width1 + d];
        return g;
      };
      acc_t ggx, ggy;
      sample_backward<scalar_t, acc_t>(s, pt.bil, vh, gvh, grad, lane, &ggx, &ggy);
      if (!pt.pass_x) ggx = acc_t(0);
      if (!pt.pass_y) ggy = acc_t(0);
      gcx += ggx;
      gcy += ggy;
      gdx += ggx;
      gdy += ggy;
      if (lane == 0) {
        acc_t* go = grad_offsets + (task * p_n + p) * 2;
        go[0] = ((gdx * s.per_axis_x) * s.offset_scale) * (acc_t(1) - pt.tx * pt.tx);
        go[1] = ((gdy * s.per_axis_y) * s.offset_scale) * (acc_t(1) - pt.ty * pt.ty);
      }
      __syncwarp();  // GP is rewritten by the next point
    }
    // The query part of the MLP, shared by the P points: its gradients use sum_p gp.
    for (int64_t j = lane; j < hid; j += 32) {
      const acc_t g = w.GPS[j];
      for (int64_t d = 0; d < d_n; ++d) gw1t[(d_n + d) * hid + j] += g * w.Q[d];
    }
    for (int64_t d = lane; d < d_n; d += 32) {
      acc_t g = acc_t(0);
      for (int64_t j = 0; j < hid; ++j) g += w.GPS[j] * w1s[j * width1 + d_n + d];
      grad_query[row + d] = g;
    }
    // The centre sample.
    const scalar_t* gcen = grad_centre + row;
    acc_t ggx, ggy;
    sample_backward<scalar_t, acc_t>(s, loc.centre, vh, gvh,
                                     [&](int64_t d) { return static_cast<acc_t>(gcen[d]); }, lane, &ggx, &ggy);
    const acc_t limit = bev::grid_clamp_limit<acc_t>();
    if (bev::clamp_passes(loc.cx, -limit, limit)) gcx += ggx;
    if (bev::clamp_passes(loc.cy, -limit, limit)) gcy += ggy;
    if (lane == 0) {
      grad_ref_heads[task * 2] = acc_t(2) * gcx;
      grad_ref_heads[task * 2 + 1] = acc_t(2) * gcy;
    }
    __syncwarp();  // the scratch is rewritten by the next task
  }
  // The block's MLP partial: warps summed in warp order.
  __syncthreads();
  const acc_t* first = w2s + hid;
  const int64_t stride = warp_floats(s, true), gm_offset = w.GM - (w2s + hid + warp * stride);
  for (int64_t i = threadIdx.x; i < mlp_n; i += blockDim.x) {
    acc_t sum = acc_t(0);
    for (int k = 0; k < warps; ++k) sum += first[k * stride + gm_offset + i];
    mlp_partials[blockIdx.x * mlp_n + i] = sum;
  }
}

// The backward's last step, deterministic. The blocks' MLP partials are summed one warp per entry
// (lane l sums blocks l, l + 32, ... in order, then a fixed shuffle tree) into `total`, the w1
// gradient written as (hidden, 2D + 2) like w1; the reference_xy gradient is summed over heads in
// head order, a thread per (b, q, axis).
template <typename acc_t>
__global__ void finish_backward_kernel(const acc_t* __restrict__ partials, int64_t blocks, int64_t n,
                                       int64_t width1, int64_t hid, const acc_t* __restrict__ grad_ref_heads,
                                       int64_t ref_entries, int64_t heads, acc_t* __restrict__ total,
                                       acc_t* __restrict__ grad_ref) {
  const int lane = threadIdx.x % 32;
  const int64_t thread = blockIdx.x * static_cast<int64_t>(blockDim.x) + threadIdx.x;
  const int64_t threads = static_cast<int64_t>(gridDim.x) * blockDim.x;
  for (int64_t i = thread / 32; i < n; i += threads / 32) {
    acc_t sum = acc_t(0);
    for (int64_t b = lane; b < blocks; b += 32) sum += partials[b * n + i];
    sum = warp_sum(sum);
    const int64_t w1_entries = width1 * hid;  // partials hold w1 transposed: [k * hid + j]
    if (lane == 0) total[i < w1_entries ? (i % hid) * width1 + i / hid : i] = sum;
  }
  for (int64_t r = thread; r < ref_entries; r += threads) {  // r = bq * 2 + axis
    const int64_t bq = r / 2, axis = r % 2;
    acc_t sum = acc_t(0);
    for (int64_t h = 0; h < heads; ++h) sum += grad_ref_heads[(bq * heads + h) * 2 + axis];
    grad_ref[r] = sum;
  }
}

}  // namespace bev_attention
}  // namespace cuda
}  // namespace livip3d
