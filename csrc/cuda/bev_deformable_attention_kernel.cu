// bev_deformable_attention on the GPU: one warp per (b, q, h). Lanes own channels d (sampling,
// weighted sum) or hidden units j (the attention MLP), exchanging through the warp's shared memory;
// the MLP weights are staged once per block. The P x D samples live in shared memory only.
//
// Value is read through its strides: with a channels-last map a head's D channels at one pixel are
// one coalesced 4 * D byte read (and the value-gradient scatter one coalesced atomic burst), with a
// contiguous (B, E, H, W) map every lane touches its own cache line.
//
// Backward: persistent warps recompute the forward of their tasks and backpropagate. The value
// gradient is scattered with atomics (so its bits depend on the order the warps run in, like
// grid_sample's backward); the MLP weight gradients are summed per warp in shared memory, per block
// in warp order and over blocks in block order by a second kernel, so they are deterministic; the
// reference_xy gradient is written per head and summed over heads in head order.
#include <ATen/Dispatch.h>
#include <ATen/OpMathType.h>
#include <ATen/cuda/CUDAContext.h>
#include <c10/cuda/CUDAGuard.h>
#include <torch/library.h>

#include <map>
#include <mutex>
#include <tuple>
#include <type_traits>

#include "../bev_deformable_attention.h"
#include "../common/bev_math.h"
#include "cuda_helpers.cuh"

namespace livip3d {
namespace cuda {
namespace {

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

template <typename acc_t>
__device__ __forceinline__ acc_t warp_sum(acc_t v) {
#pragma unroll
  for (int o = 16; o > 0; o >>= 1) v += __shfl_xor_sync(0xffffffffu, v, o);
  return v;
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

// ---------------------------------------------------------------------------------------------
// Fast path: D = 32 (lane = channel = hidden unit), hidden <= 32, P <= 4, float accumulation (the
// paper's shape in float32, half and bfloat16). Each lane keeps its hidden unit's column of w1 in
// registers and reads the samples as float4 broadcasts: the generic kernels' MLP is bound by
// shared-memory instructions (two per multiply-add), this one issues one per four.
constexpr int kFastD = 32;
constexpr int kFastMaxPoints = 4;  // the paper's P; register arrays sized by it
// Backward blocks: 4 warps of up to 168 registers, 3 blocks an SM (128 registers spill).
constexpr int kFastBackwardWarps = 4;

inline bool fast_path(int64_t head_dim, int64_t hidden, int64_t points, bool float_acc) {
  return float_acc && head_dim == kFastD && hidden <= 32 && points <= kFastMaxPoints;
}

__host__ __device__ inline int64_t round4(int64_t n) { return (n + 3) / 4 * 4; }

// Stages the MLP weights for the fast kernels (blocks of kWarps warps): w1 transposed with row
// stride hidden + 1, optionally w1 itself, b1, w2. Warp w copies rows j = w, w + kWarps, ... of w1,
// its lanes over the 2D + 2 columns: no index division, and every load of a thread is in flight at
// once (the generic stage_mlp's loop waits for one L2 round trip per element it copies).
template <typename scalar_t, int kWarps>
__device__ __forceinline__ void stage_fast(const scalar_t* __restrict__ w1, const scalar_t* __restrict__ b1,
                                           const scalar_t* __restrict__ w2, int hid, float* w1t, float* w1s,
                                           float* b1s, float* w2s) {
  constexpr int width1 = 2 * kFastD + 2;
  const int warp = threadIdx.x / 32, lane = threadIdx.x % 32, ld = hid + 1;
#pragma unroll
  for (int r = 0; r < (32 + kWarps - 1) / kWarps; ++r) {
    const int j = warp + r * kWarps;
#pragma unroll
    for (int k0 = 0; k0 < width1; k0 += 32) {
      const int k = k0 + lane;
      if (j < hid && k < width1) {
        const float v = static_cast<float>(w1[j * width1 + k]);
        w1t[k * ld + j] = v;
        if (w1s != nullptr) w1s[j * width1 + k] = v;
      }
    }
  }
  if (threadIdx.x < hid) {
    b1s[threadIdx.x] = static_cast<float>(b1[threadIdx.x]);
    w2s[threadIdx.x] = static_cast<float>(w2[threadIdx.x]);
  }
}

// The global inputs of one fast task, one coalesced load each: the reference point (every lane),
// the raw offsets (lane i < 2P holds component i: x, y of point i / 2) and the lane's query channel.
struct FastInputs {
  float ref_x, ref_y, offset, query;
};

template <typename scalar_t>
__device__ __forceinline__ FastInputs load_fast_inputs(const BevShape<float>& s, const scalar_t* __restrict__ ref,
                                                       const scalar_t* __restrict__ offsets,
                                                       const scalar_t* __restrict__ query, int64_t task, int lane) {
  const int64_t h = task % s.num_heads, bq = task / s.num_heads;
  const int p2 = 2 * static_cast<int>(s.num_points);
  FastInputs in;
  in.ref_x = static_cast<float>(ref[bq * 2]);
  in.ref_y = static_cast<float>(ref[bq * 2 + 1]);
  in.offset = lane < p2 ? static_cast<float>(offsets[task * p2 + lane]) : 0.f;
  in.query = static_cast<float>(query[bq * s.channels + h * kFastD + lane]);
  return in;
}

// Point p of a fast task, its raw offsets taken from the lanes that loaded them.
template <typename scalar_t>
__device__ __forceinline__ Point<scalar_t, float> fast_point(const BevShape<float>& s, const Locations<float>& loc,
                                                             const FastInputs& in, int p) {
  const float raw_x = __shfl_sync(0xffffffffu, in.offset, 2 * p);
  const float raw_y = __shfl_sync(0xffffffffu, in.offset, 2 * p + 1);
  return point_at<scalar_t, float>(s, loc, raw_x, raw_y);
}

// Per warp: samples S (P x 32), query Q (32); the backward adds GP and GPS (32 each) and the warp's
// share of the w1 gradient, GWS (sample part) and GWQ (query part), (D, 32) each: lane j owns column j.
constexpr int kFastWarpFloats = kFastMaxPoints * kFastD + kFastD;
constexpr int kFastWarpFloatsBackward = kFastWarpFloats + 2 * kFastD + 2 * kFastD * 32 + kFastMaxPoints * 32 +
                                        4 * kFastMaxPoints;  // + PRE (P, 32) and the weights, deltas, g

// pre = init + sum_d w[d] * x[d] in d order, x read from shared memory as float4 (16-byte aligned).
__device__ __forceinline__ float dot32(float init, const float (&w)[kFastD], const float* x) {
  const float4* x4 = reinterpret_cast<const float4*>(x);
#pragma unroll
  for (int i = 0; i < kFastD / 4; ++i) {
    const float4 v = x4[i];
    init += w[4 * i] * v.x;
    init += w[4 * i + 1] * v.y;
    init += w[4 * i + 2] * v.z;
    init += w[4 * i + 3] * v.w;
  }
  return init;
}

// The lane's hidden unit j = lane: the sample part of its w1 column in registers (used P times per
// task), the delta weights, b1, w2; zeros for lanes past hidden, which then contribute nothing. The
// query part (used once per task) stays in shared memory: registers bound the occupancy.
struct FastColumn {
  float ws[kFastD], wx, wy, b1, w2;
  const float* wq;  // shared memory, stride hidden
  bool on;
};

__device__ __forceinline__ void load_column(FastColumn& c, const float* w1t, const float* b1s, const float* w2s,
                                            int hid, int lane) {
  const bool on = lane < hid;
  c.on = on;
  const int ld = hid + 1;  // w1t_stride
  c.wq = w1t + kFastD * ld + (on ? lane : 0);
#pragma unroll
  for (int d = 0; d < kFastD; ++d) c.ws[d] = on ? w1t[d * ld + lane] : 0.f;
  c.wx = on ? w1t[2 * kFastD * ld + lane] : 0.f;
  c.wy = on ? w1t[(2 * kFastD + 1) * ld + lane] : 0.f;
  c.b1 = on ? b1s[lane] : 0.f;
  c.w2 = on ? w2s[lane] : 0.f;
}

// The forward of one task on the fast path, up to the softmax weights: lane d's samples sp, the
// deltas, the pre-activations of unit j = lane and the weights (on every lane).
template <typename scalar_t>
struct FastTask {
  float sp[kFastMaxPoints], dx[kFastMaxPoints], dy[kFastMaxPoints], pre[kFastMaxPoints], w[kFastMaxPoints];
  float query;
};

template <typename scalar_t>
__device__ __forceinline__ void fast_forward(const BevShape<float>& s, const FastColumn& c, float b2,
                                             const Locations<float>& loc, const scalar_t* __restrict__ vh,
                                             const FastInputs& in, float* S, float* Q, int lane,
                                             FastTask<scalar_t>& t) {
  const int p_n = static_cast<int>(s.num_points);
  t.query = in.query;
#pragma unroll
  for (int p = 0; p < kFastMaxPoints; ++p) {
    if (p < p_n) {
      const Point<scalar_t, float> pt = fast_point<scalar_t>(s, loc, in, p);
      t.dx[p] = pt.dx;
      t.dy[p] = pt.dy;
      t.sp[p] = bev::sample_channel(pt.bil, vh + lane * s.map.channel);
    }
  }
  __syncwarp();  // the previous task's readers of S and Q are done
#pragma unroll
  for (int p = 0; p < kFastMaxPoints; ++p) {
    if (p < p_n) S[p * kFastD + lane] = t.sp[p];
  }
  Q[lane] = t.query;
  __syncwarp();
  float base = c.b1;
  const int ld = static_cast<int>(s.hidden) + 1;  // w1t_stride
  if (c.on) {
    const float4* q4 = reinterpret_cast<const float4*>(Q);
#pragma unroll
    for (int i = 0; i < kFastD / 4; ++i) {
      const float4 v = q4[i];
      base += c.wq[(4 * i) * ld] * v.x;
      base += c.wq[(4 * i + 1) * ld] * v.y;
      base += c.wq[(4 * i + 2) * ld] * v.z;
      base += c.wq[(4 * i + 3) * ld] * v.w;
    }
  }
  float top = -INFINITY;
#pragma unroll
  for (int p = 0; p < kFastMaxPoints; ++p) {
    if (p < p_n) {
      float pre = dot32(base, c.ws, S + p * kFastD);
      pre += c.wx * t.dx[p];
      pre += c.wy * t.dy[p];
      t.pre[p] = pre;
      // A lane past hidden has zero weights, but 0 * inf is NaN: its ReLU term is masked (c.on).
      t.w[p] = (warp_sum(c.on ? c.w2 * bev::relu(pre) : 0.f) + b2) / s.temperature;
      top = fmaxf(top, t.w[p]);
    }
  }
  float total = 0.f;
#pragma unroll
  for (int p = 0; p < kFastMaxPoints; ++p) {
    if (p < p_n) {
      t.w[p] = ::exp(t.w[p] - top);
      total += t.w[p];
    }
  }
#pragma unroll
  for (int p = 0; p < kFastMaxPoints; ++p) {
    if (p < p_n) t.w[p] = t.w[p] / total;
  }
}

// A warp per task, 3 blocks an SM. The task's inputs are in flight while the block stages the MLP
// weights. (A persistent variant that loops over tasks and loads the next task's inputs a task
// ahead ran slower on an H100: 19.2 us against 17.4 us at the paper shape, 2026-12-12; its loop
// state cost registers, 2 blocks an SM instead of 3.)
template <typename scalar_t>
__global__ void __launch_bounds__(kMaxWarpsPerBlock * 32, 3)
    bev_attention_forward_fast(BevShape<float> s, const scalar_t* __restrict__ value, const scalar_t* __restrict__ ref,
                               const scalar_t* __restrict__ offsets, const scalar_t* __restrict__ query,
                               const scalar_t* __restrict__ w1, const scalar_t* __restrict__ b1,
                               const scalar_t* __restrict__ w2, const scalar_t* __restrict__ b2,
                               scalar_t* __restrict__ centre, scalar_t* __restrict__ context) {
  extern __shared__ __align__(16) unsigned char shared_bytes[];
  float* smem = reinterpret_cast<float*>(shared_bytes);
  const int hid = static_cast<int>(s.hidden);
  const int warp = threadIdx.x / 32, lane = threadIdx.x % 32;
  const int64_t task = static_cast<int64_t>(blockIdx.x) * kMaxWarpsPerBlock + warp;
  const FastInputs in = task < s.tasks ? load_fast_inputs(s, ref, offsets, query, task, lane) : FastInputs{};
  float* w1t = smem;
  float* b1s = w1t + (2 * kFastD + 2) * (hid + 1);
  float* w2s = b1s + hid;
  stage_fast<scalar_t, kMaxWarpsPerBlock>(w1, b1, w2, hid, w1t, nullptr, b1s, w2s);
  __syncthreads();
  if (task >= s.tasks) return;
  float* S = smem + round4((2 * kFastD + 2) * (hid + 1) + 2 * hid) + warp * kFastWarpFloats;
  float* Q = S + kFastMaxPoints * kFastD;
  FastColumn c;
  load_column(c, w1t, b1s, w2s, hid, lane);
  const float b2v = static_cast<float>(b2[0]);
  const int64_t h = task % s.num_heads, bq = task / s.num_heads, b = bq / s.num_query;
  const scalar_t* vh = value + b * s.map.batch + h * kFastD * s.map.channel;
  const Locations<float> loc = centre_at(s, in.ref_x, in.ref_y);
  const float centre_value = bev::sample_channel(loc.centre, vh + lane * s.map.channel);
  FastTask<scalar_t> t;
  fast_forward<scalar_t>(s, c, b2v, loc, vh, in, S, Q, lane, t);
  float sum = 0.f;
#pragma unroll
  for (int p = 0; p < kFastMaxPoints; ++p) {
    if (p < s.num_points) sum += t.w[p] * t.sp[p];
  }
  const int64_t row = bq * s.channels + h * kFastD;
  centre[row + lane] = static_cast<scalar_t>(centre_value);
  context[row + lane] = static_cast<scalar_t>(sum);
}

template <typename scalar_t>
__global__ void __launch_bounds__(kFastBackwardWarps * 32, 3) bev_attention_backward_fast(
    BevShape<float> s, const scalar_t* __restrict__ grad_centre, const scalar_t* __restrict__ grad_context,
    const scalar_t* __restrict__ value, const scalar_t* __restrict__ ref, const scalar_t* __restrict__ offsets,
    const scalar_t* __restrict__ query, const scalar_t* __restrict__ w1, const scalar_t* __restrict__ b1,
    const scalar_t* __restrict__ w2, const scalar_t* __restrict__ b2, float* __restrict__ grad_value,
    float* __restrict__ grad_ref_heads, float* __restrict__ grad_offsets, float* __restrict__ grad_query,
    float* __restrict__ mlp_partials) {
  extern __shared__ __align__(16) unsigned char shared_bytes[];
  float* smem = reinterpret_cast<float*>(shared_bytes);
  const int hid = static_cast<int>(s.hidden), width1 = 2 * kFastD + 2, p_n = static_cast<int>(s.num_points);
  float* w1t = smem;
  float* w1s = w1t + width1 * (hid + 1);
  float* b1s = w1s + width1 * hid;
  float* w2s = b1s + hid;
  float* acc = w2s + hid;  // the block's MLP gradient, mlp_floats entries
  const int64_t mlp_n = mlp_floats(s);
  stage_fast<scalar_t, kFastBackwardWarps>(w1, b1, w2, hid, w1t, w1s, b1s, w2s);
  for (int64_t i = threadIdx.x; i < mlp_n; i += blockDim.x) acc[i] = 0.f;
  __syncthreads();
  const int warps = blockDim.x / 32, warp = threadIdx.x / 32, lane = threadIdx.x % 32;
  float* S = smem + round4(width1 * (hid + 1) + width1 * hid + 2 * hid + mlp_n) + warp * kFastWarpFloatsBackward;
  float* Q = S + kFastMaxPoints * kFastD;
  float* GP = Q + kFastD;
  float* GPS = GP + kFastD;
  float* GWS = GPS + kFastD;  // [d * 32 + j]
  float* GWQ = GWS + kFastD * 32;
  float* PRE = GWQ + kFastD * 32;  // [p * 32 + j]
  float* UW = PRE + kFastMaxPoints * 32;  // per point, the same on every lane: weight, dx, dy, g
  float* UDX = UW + kFastMaxPoints;
  float* UDY = UDX + kFastMaxPoints;
  float* UG = UDY + kFastMaxPoints;
  FastColumn c;
  load_column(c, w1t, b1s, w2s, hid, lane);
  // This lane's share of the MLP gradient (unit j = lane), summed over the warp's tasks.
#pragma unroll
  for (int d = 0; d < kFastD; ++d) GWS[d * 32 + lane] = GWQ[d * 32 + lane] = 0.f;
  float gwx = 0.f, gwy = 0.f, gb1 = 0.f, gw2 = 0.f, gb2 = 0.f;
  const float b2v = static_cast<float>(b2[0]);
  const float limit = bev::grid_clamp_limit<float>();

  for (int64_t task = static_cast<int64_t>(blockIdx.x) * warps + warp; task < s.tasks;
       task += static_cast<int64_t>(gridDim.x) * warps) {
    const int64_t h = task % s.num_heads, bq = task / s.num_heads, b = bq / s.num_query;
    const int64_t row = bq * s.channels + h * kFastD;
    const scalar_t* vh = value + b * s.map.batch + h * kFastD * s.map.channel;
    float* gvh = grad_value + b * s.map.batch + h * kFastD * s.map.channel;
    const float gctx = static_cast<float>(grad_context[row + lane]);
    const float gcen = static_cast<float>(grad_centre[row + lane]);
    const FastInputs in = load_fast_inputs(s, ref, offsets, query, task, lane);
    const Locations<float> loc = centre_at(s, in.ref_x, in.ref_y);
    FastTask<scalar_t> t;
    fast_forward<scalar_t>(s, c, b2v, loc, vh, in, S, Q, lane, t);
    // Softmax of logit / T: d/d(logit_p) = w_p (g_p - sum_q w_q g_q) / T with g_p = gctx . sample_p.
    // The per-point values go to shared memory so that the point loop below need not be unrolled
    // (unrolled, its registers spill).
    float dot = 0.f;
#pragma unroll
    for (int p = 0; p < kFastMaxPoints; ++p) {
      if (p < p_n) {
        const float g = warp_sum(gctx * t.sp[p]);
        dot += t.w[p] * g;
        PRE[p * 32 + lane] = t.pre[p];
        if (lane == 0) {
          UW[p] = t.w[p];
          UDX[p] = t.dx[p];
          UDY[p] = t.dy[p];
          UG[p] = g;
        }
      }
    }
    __syncwarp();
    float gps = 0.f, gcx = 0.f, gcy = 0.f;
#pragma unroll 1
    for (int p = 0; p < p_n; ++p) {
      const float weight = UW[p], pre = PRE[p * 32 + lane];
      const float glogit = weight * (UG[p] - dot) / s.temperature;
      gb2 += glogit;  // the same on every lane; lane 0's is kept
      // torch.relu's gradient (NaN passes); 0 on the lanes past hidden, as in the forward
      const float gp = c.on && bev::relu_passes(pre) ? glogit * c.w2 : 0.f;
      gw2 += glogit * bev::relu(pre);  // every unit, as the generic kernel
      gb1 += gp;
      gps += gp;
      const float4* s4 = reinterpret_cast<const float4*>(S + p * kFastD);
#pragma unroll
      for (int i = 0; i < kFastD / 4; ++i) {
        const float4 v = s4[i];
        GWS[(4 * i) * 32 + lane] += gp * v.x;
        GWS[(4 * i + 1) * 32 + lane] += gp * v.y;
        GWS[(4 * i + 2) * 32 + lane] += gp * v.z;
        GWS[(4 * i + 3) * 32 + lane] += gp * v.w;
      }
      gwx += gp * UDX[p];
      gwy += gp * UDY[p];
      float gdx = warp_sum(gp * c.wx), gdy = warp_sum(gp * c.wy);
      GP[lane] = gp;
      __syncwarp();
      // d/d(sample_p[d]) for d = lane: weight * gctx + sum_j gp_j w1[j, d].
      float gs = weight * gctx;
      for (int j = 0; j < hid; ++j) gs += GP[j] * w1s[j * width1 + lane];
      const Point<scalar_t, float> pt = fast_point<scalar_t>(s, loc, in, p);
      float ggx, ggy;
      sample_backward<scalar_t, float>(s, pt.bil, vh, gvh, [&](int64_t) { return gs; }, lane, &ggx, &ggy);
      if (!pt.pass_x) ggx = 0.f;
      if (!pt.pass_y) ggy = 0.f;
      gcx += ggx;
      gcy += ggy;
      gdx += ggx;
      gdy += ggy;
      if (lane == 0) {
        float* go = grad_offsets + (task * p_n + p) * 2;
        go[0] = ((gdx * s.per_axis_x) * s.offset_scale) * (1.f - pt.tx * pt.tx);
        go[1] = ((gdy * s.per_axis_y) * s.offset_scale) * (1.f - pt.ty * pt.ty);
      }
      __syncwarp();  // GP is rewritten by the next point
    }
    // The query part, shared by the P points: its gradients use gps = sum_p gp.
    const float4* q4 = reinterpret_cast<const float4*>(Q);
#pragma unroll
    for (int i = 0; i < kFastD / 4; ++i) {
      const float4 v = q4[i];
      GWQ[(4 * i) * 32 + lane] += gps * v.x;
      GWQ[(4 * i + 1) * 32 + lane] += gps * v.y;
      GWQ[(4 * i + 2) * 32 + lane] += gps * v.z;
      GWQ[(4 * i + 3) * 32 + lane] += gps * v.w;
    }
    GPS[lane] = gps;
    __syncwarp();
    float gq = 0.f;
    for (int j = 0; j < hid; ++j) gq += GPS[j] * w1s[j * width1 + kFastD + lane];
    grad_query[row + lane] = gq;
    float ggx, ggy;
    sample_backward<scalar_t, float>(s, loc.centre, vh, gvh, [&](int64_t) { return gcen; }, lane, &ggx, &ggy);
    if (bev::clamp_passes(loc.cx, -limit, limit)) gcx += ggx;
    if (bev::clamp_passes(loc.cy, -limit, limit)) gcy += ggy;
    if (lane == 0) {
      grad_ref_heads[task * 2] = 2.f * gcx;
      grad_ref_heads[task * 2 + 1] = 2.f * gcy;
    }
  }
  // The block's MLP gradient: warps add their shares in warp order (lane j owns unit j's entries).
  float* gw1t = acc;
  float* gb1s = gw1t + width1 * hid;
  float* gw2s = gb1s + hid;
  for (int k = 0; k < warps; ++k) {
    if (warp == k && lane < hid) {
#pragma unroll
      for (int d = 0; d < kFastD; ++d) {
        gw1t[d * hid + lane] += GWS[d * 32 + lane];
        gw1t[(kFastD + d) * hid + lane] += GWQ[d * 32 + lane];
      }
      gw1t[2 * kFastD * hid + lane] += gwx;
      gw1t[(2 * kFastD + 1) * hid + lane] += gwy;
      gb1s[lane] += gb1;
      gw2s[lane] += gw2;
      if (lane == 0) gw2s[hid] += gb2;
    }
    __syncthreads();
  }
  for (int64_t i = threadIdx.x; i < mlp_n; i += blockDim.x) mlp_partials[blockIdx.x * mlp_n + i] = acc[i];
}

// Warps per block so that the block's shared memory fits the budget; the byte count, or an error.
template <typename acc_t>
std::pair<int, int64_t> launch_shape(const BevShape<acc_t>& s, bool backward, const char* op) {
  const int64_t block = block_floats(s, backward) * sizeof(acc_t);
  const int64_t per_warp = warp_floats(s, backward) * sizeof(acc_t);
  int64_t warps = (kSharedBudget - block) / per_warp;
  warps = std::min<int64_t>(kMaxWarpsPerBlock, warps);
  const int device = at::cuda::current_device();
  const int64_t limit = at::cuda::getDeviceProperties(device)->sharedMemPerBlockOptin;
  if (warps < 1) warps = 1;
  const int64_t bytes = block + warps * per_warp;
  TORCH_CHECK_VALUE(bytes <= limit, op, ": the CUDA kernel needs ", bytes,
                    " bytes of shared memory per block for head dim D = ", s.head_dim, ", P = ", s.num_points,
                    ", hidden = ", s.hidden, " (the device allows ", limit, "); use fewer points or hidden units");
  return {static_cast<int>(warps), bytes};
}

// Host-side launch set-up, cached per (kernel, device): cudaFuncSetAttribute and the occupancy query
// cost microseconds a call, as much as the kernels themselves at small sizes.
struct LaunchCache {
  std::mutex mutex;
  std::map<std::tuple<const void*, int, int64_t>, int64_t> entries;
};

inline LaunchCache& launch_cache() {
  static LaunchCache cache;
  return cache;
}

// Lets `kernel` use `bytes` of dynamic shared memory (above 48 KiB needs the opt-in).
template <typename Kernel>
void allow_shared(Kernel kernel, int64_t bytes) {
  if (bytes <= 48 * 1024) return;
  LaunchCache& cache = launch_cache();
  const int device = at::cuda::current_device();
  std::lock_guard<std::mutex> lock(cache.mutex);
  int64_t& allowed = cache.entries[{reinterpret_cast<const void*>(kernel), device, -1}];
  if (allowed >= bytes) return;
  C10_CUDA_CHECK(cudaFuncSetAttribute(kernel, cudaFuncAttributeMaxDynamicSharedMemorySize, static_cast<int>(bytes)));
  allowed = bytes;
}

// As many blocks as the device runs at once (for the persistent backward), at most `wanted`.
template <typename Kernel>
int64_t resident_blocks(Kernel kernel, int threads, int64_t bytes, int64_t wanted) {
  LaunchCache& cache = launch_cache();
  const int device = at::cuda::current_device();
  int64_t per_device;
  {
    std::lock_guard<std::mutex> lock(cache.mutex);
    int64_t& entry = cache.entries[{reinterpret_cast<const void*>(kernel), device, bytes * 4096 + threads}];
    if (entry == 0) {
      int per_sm = 0;
      C10_CUDA_CHECK(cudaOccupancyMaxActiveBlocksPerMultiprocessor(&per_sm, kernel, threads, bytes));
      entry = int64_t(std::max(per_sm, 1)) * at::cuda::getCurrentDeviceProperties()->multiProcessorCount;
    }
    per_device = entry;
  }
  return std::max<int64_t>(1, std::min<int64_t>(wanted, per_device));
}

// Launches the fast forward when the shape and accumulation type allow; false otherwise.
template <typename scalar_t, typename acc_t>
bool try_forward_fast(const BevShape<acc_t>& s, const at::Tensor& value, const at::Tensor& ref,
                      const at::Tensor& offsets, const at::Tensor& query, const at::Tensor& w1, const at::Tensor& b1,
                      const at::Tensor& w2, const at::Tensor& b2, at::Tensor& centre, at::Tensor& context,
                      cudaStream_t stream) {
  if constexpr (!std::is_same_v<acc_t, float>) {
    return false;
  } else {
    if (!fast_path(s.head_dim, s.hidden, s.num_points, true)) return false;
    const int warps = kMaxWarpsPerBlock;
    const int64_t bytes =
        (round4((2 * kFastD + 2) * w1t_stride(s.hidden) + 2 * s.hidden) + warps * kFastWarpFloats) * 4;
    auto kernel = bev_attention_forward_fast<scalar_t>;
    const int64_t blocks = (s.tasks + warps - 1) / warps;
    TORCH_CHECK_VALUE(blocks < (int64_t(1) << 31), "bev_deformable_attention: too many queries for one launch");
    kernel<<<static_cast<unsigned int>(blocks), warps * 32, bytes, stream>>>(
        s, value.const_data_ptr<scalar_t>(), ref.const_data_ptr<scalar_t>(), offsets.const_data_ptr<scalar_t>(),
        query.const_data_ptr<scalar_t>(), w1.const_data_ptr<scalar_t>(), b1.const_data_ptr<scalar_t>(),
        w2.const_data_ptr<scalar_t>(), b2.const_data_ptr<scalar_t>(), centre.mutable_data_ptr<scalar_t>(),
        context.mutable_data_ptr<scalar_t>());
    C10_CUDA_KERNEL_LAUNCH_CHECK();
    return true;
  }
}

// The same for the backward; launch(kernel, warps, bytes) starts the persistent kernel.
template <typename scalar_t, typename acc_t, typename Launch>
bool try_backward_fast(const BevShape<acc_t>& s, Launch&& launch) {
  if constexpr (!std::is_same_v<acc_t, float>) {
    return false;
  } else {
    if (!fast_path(s.head_dim, s.hidden, s.num_points, true)) return false;
    const int warps = kFastBackwardWarps;
    const int64_t width1 = 2 * kFastD + 2;
    const int64_t bytes = (round4(width1 * w1t_stride(s.hidden) + width1 * s.hidden + 2 * s.hidden + mlp_floats(s)) +
                           warps * kFastWarpFloatsBackward) * 4;
    launch(bev_attention_backward_fast<scalar_t>, warps, bytes);
    return true;
  }
}

std::tuple<at::Tensor, at::Tensor> bev_deformable_attention_cuda(
    const at::Tensor& value_in, const at::Tensor& ref_in, const at::Tensor& offsets_in, const at::Tensor& query_in,
    const at::Tensor& w1_in, const at::Tensor& b1_in, const at::Tensor& w2_in, const at::Tensor& b2_in,
    int64_t num_heads, double offset_scale, double temperature) {
  check_bev_deformable_attention(value_in, ref_in, offsets_in, query_in, w1_in, b1_in, w2_in, b2_in, num_heads,
                                 offset_scale, temperature);
  const c10::cuda::CUDAGuard guard(value_in.device());
  const at::Tensor value = bev_map_layout(value_in), ref = ref_in.contiguous(), offsets = offsets_in.contiguous(),
                   query = query_in.contiguous(), w1 = w1_in.contiguous(), b1 = b1_in.contiguous(),
                   w2 = w2_in.contiguous(), b2 = b2_in.contiguous();
  at::Tensor centre = at::empty(query.sizes(), query.options());
  at::Tensor context = at::empty(query.sizes(), query.options());
  if (query.numel() == 0) return {centre, context};
  AT_DISPATCH_FLOATING_TYPES_AND2(at::kHalf, at::kBFloat16, value.scalar_type(), "bev_deformable_attention_cuda", [&] {
    using acc_t = at::opmath_type<scalar_t>;
    const BevShape<acc_t> s = shape_of<acc_t>(value, offsets, w1, num_heads, offset_scale, temperature);
    const auto stream = at::cuda::getCurrentCUDAStream();
    if (try_forward_fast<scalar_t>(s, value, ref, offsets, query, w1, b1, w2, b2, centre, context, stream)) return;
    const auto [warps, bytes] = launch_shape(s, false, "bev_deformable_attention");
    auto kernel = bev_attention_forward_kernel<scalar_t, acc_t>;
    allow_shared(kernel, bytes);
    const int64_t blocks = (s.tasks + warps - 1) / warps;
    TORCH_CHECK_VALUE(blocks < (int64_t(1) << 31), "bev_deformable_attention: too many queries for one launch");
    kernel<<<static_cast<unsigned int>(blocks), warps * 32, bytes, stream>>>(
        s, value.const_data_ptr<scalar_t>(), ref.const_data_ptr<scalar_t>(), offsets.const_data_ptr<scalar_t>(),
        query.const_data_ptr<scalar_t>(), w1.const_data_ptr<scalar_t>(), b1.const_data_ptr<scalar_t>(),
        w2.const_data_ptr<scalar_t>(), b2.const_data_ptr<scalar_t>(), centre.mutable_data_ptr<scalar_t>(),
        context.mutable_data_ptr<scalar_t>());
    C10_CUDA_KERNEL_LAUNCH_CHECK();
  });
  return {centre, context};
}

std::tuple<at::Tensor, at::Tensor, at::Tensor, at::Tensor, at::Tensor, at::Tensor, at::Tensor, at::Tensor>
bev_deformable_attention_backward_cuda(const at::Tensor& grad_centre_in, const at::Tensor& grad_context_in,
                                       const at::Tensor& value_in, const at::Tensor& ref_in,
                                       const at::Tensor& offsets_in, const at::Tensor& query_in,
                                       const at::Tensor& w1_in, const at::Tensor& b1_in, const at::Tensor& w2_in,
                                       const at::Tensor& b2_in, int64_t num_heads, double offset_scale,
                                       double temperature) {
  check_bev_deformable_attention_backward(grad_centre_in, grad_context_in, value_in, ref_in, offsets_in, query_in,
                                          w1_in, b1_in, w2_in, b2_in, num_heads, offset_scale, temperature);
  const c10::cuda::CUDAGuard guard(value_in.device());
  const at::Tensor value = bev_map_layout(value_in), ref = ref_in.contiguous(), offsets = offsets_in.contiguous(),
                   query = query_in.contiguous(), w1 = w1_in.contiguous(), b1 = b1_in.contiguous(),
                   w2 = w2_in.contiguous(), b2 = b2_in.contiguous(), grad_centre = grad_centre_in.contiguous(),
                   grad_context = grad_context_in.contiguous();
  const auto dtype = value.scalar_type();
  at::Tensor grad_value, grad_ref, grad_offsets, grad_query, grad_w1, grad_b1, grad_w2, grad_b2;
  AT_DISPATCH_FLOATING_TYPES_AND2(at::kHalf, at::kBFloat16, dtype, "bev_deformable_attention_backward_cuda", [&] {
    using acc_t = at::opmath_type<scalar_t>;
    const BevShape<acc_t> s = shape_of<acc_t>(value, offsets, w1, num_heads, offset_scale, temperature);
    const auto acc_opts = value.options().dtype(c10::CppTypeToScalarType<acc_t>::value);
    const int64_t hid = s.hidden, width1 = 2 * s.head_dim + 2, mlp_n = mlp_floats(s);
    at::Tensor gv = at::zeros_like(value, acc_opts);  // the strides of value (dense: preserved)
    TORCH_INTERNAL_ASSERT(gv.strides() == value.strides());
    at::Tensor gref_heads = at::empty({value.size(0), s.num_query, s.num_heads, 2}, acc_opts);
    at::Tensor goff = at::empty(offsets.sizes(), acc_opts);
    at::Tensor gq = at::empty(query.sizes(), acc_opts);
    // Written whole by finish_backward_kernel when there are tasks; no tasks: zero MLP gradients.
    at::Tensor total = s.tasks > 0 ? at::empty({mlp_n}, acc_opts) : at::zeros({mlp_n}, acc_opts);
    at::Tensor gref = at::empty({value.size(0), s.num_query, 2}, acc_opts);
    if (s.tasks > 0) {
      const auto stream = at::cuda::getCurrentCUDAStream();
      at::Tensor partials;
      auto launch = [&](auto kernel, int warps, int64_t bytes) {
        allow_shared(kernel, bytes);
        // Persistent blocks: as many as run at once, so the MLP partials stay few.
        const int64_t blocks = resident_blocks(kernel, warps * 32, bytes, (s.tasks + warps - 1) / warps);
        partials = at::empty({blocks, mlp_n}, acc_opts);
        kernel<<<static_cast<unsigned int>(blocks), warps * 32, bytes, stream>>>(
            s, grad_centre.const_data_ptr<scalar_t>(), grad_context.const_data_ptr<scalar_t>(),
            value.const_data_ptr<scalar_t>(), ref.const_data_ptr<scalar_t>(), offsets.const_data_ptr<scalar_t>(),
            query.const_data_ptr<scalar_t>(), w1.const_data_ptr<scalar_t>(), b1.const_data_ptr<scalar_t>(),
            w2.const_data_ptr<scalar_t>(), b2.const_data_ptr<scalar_t>(), gv.mutable_data_ptr<acc_t>(),
            gref_heads.mutable_data_ptr<acc_t>(), goff.mutable_data_ptr<acc_t>(), gq.mutable_data_ptr<acc_t>(),
            partials.mutable_data_ptr<acc_t>());
        C10_CUDA_KERNEL_LAUNCH_CHECK();
      };
      if (!try_backward_fast<scalar_t>(s, launch)) {
        const auto [warps, bytes] = launch_shape(s, true, "bev_deformable_attention backward");
        launch(bev_attention_backward_kernel<scalar_t, acc_t>, warps, bytes);
      }
      const int64_t ref_entries = gref.numel();
      finish_backward_kernel<acc_t><<<blocks_for(std::max(mlp_n * 32, ref_entries)), kThreads, 0, stream>>>(
          partials.const_data_ptr<acc_t>(), partials.size(0), mlp_n, width1, hid,
          gref_heads.const_data_ptr<acc_t>(), ref_entries, s.num_heads, total.mutable_data_ptr<acc_t>(),
          gref.mutable_data_ptr<acc_t>());
      C10_CUDA_KERNEL_LAUNCH_CHECK();
    }
    grad_value = gv.to(dtype);
    grad_ref = gref.to(dtype);
    grad_offsets = goff.to(dtype);
    grad_query = gq.to(dtype);
    grad_w1 = total.narrow(0, 0, width1 * hid).view({hid, width1}).to(dtype);
    grad_b1 = total.narrow(0, width1 * hid, hid).to(dtype);
    grad_w2 = total.narrow(0, width1 * hid + hid, hid).view({1, hid}).to(dtype);
    grad_b2 = total.narrow(0, width1 * hid + 2 * hid, 1).to(dtype);
  });
  return {grad_value, grad_ref, grad_offsets, grad_query, grad_w1, grad_b1, grad_w2, grad_b2};
}

}  // namespace

TORCH_LIBRARY_IMPL(livip3d, CUDA, m) {
  m.impl("bev_deformable_attention", &bev_deformable_attention_cuda);
  m.impl("_bev_deformable_attention_backward", &bev_deformable_attention_backward_cuda);
}

}  // namespace cuda
}  // namespace livip3d
