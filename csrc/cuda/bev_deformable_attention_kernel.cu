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

// Shared-memory sizes (in acc_t elements). Block: w1 transposed (2D + 2, hidden), b1, w2, and for
// the backward w1 itself (hidden, 2D + 2): lanes over j read the first, lanes over d the second,
// both without bank conflicts.
template <typename acc_t>
__host__ __device__ inline int64_t block_floats(const BevShape<acc_t>& s, bool backward) {
  const int64_t w = (2 * s.head_dim + 2) * s.hidden;
  return (backward ? 2 * w : w) + 2 * s.hidden;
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

// Stages the MLP weights into shared memory: w1t[k * hidden + j] = w1[j, k] (and w1 itself).
template <typename scalar_t, typename acc_t>
__device__ void stage_mlp(const BevShape<acc_t>& s, const scalar_t* __restrict__ w1, const scalar_t* __restrict__ b1,
                          const scalar_t* __restrict__ w2, acc_t* w1t, acc_t* w1s, acc_t* b1s, acc_t* w2s) {
  const int64_t width1 = 2 * s.head_dim + 2, n = width1 * s.hidden;
  for (int64_t i = threadIdx.x; i < n; i += blockDim.x) {
    const int64_t j = i / width1, k = i % width1;
    const acc_t v = static_cast<acc_t>(w1[i]);
    w1t[k * s.hidden + j] = v;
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

template <typename scalar_t, typename acc_t>
__device__ __forceinline__ Locations<acc_t> centre_of(const BevShape<acc_t>& s, const scalar_t* __restrict__ ref,
                                                      int64_t bq) {
  const acc_t limit = bev::grid_clamp_limit<acc_t>();
  Locations<acc_t> loc;
  loc.cx = acc_t(2) * static_cast<acc_t>(ref[bq * 2]) - acc_t(1);
  loc.cy = acc_t(2) * static_cast<acc_t>(ref[bq * 2 + 1]) - acc_t(1);
  loc.centre = bev::bilinear_border(bev::clamp(loc.cx, -limit, limit), bev::clamp(loc.cy, -limit, limit), s.height,
                                    s.width, s.map.row, s.map.col);
  return loc;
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
__device__ __forceinline__ Point<scalar_t, acc_t> point_of(const BevShape<acc_t>& s, const Locations<acc_t>& loc,
                                                           const scalar_t* __restrict__ off_task, int64_t p) {
  const acc_t limit = bev::grid_clamp_limit<acc_t>();
  Point<scalar_t, acc_t> pt;
  pt.dx = bev::bounded_offset(static_cast<acc_t>(off_task[2 * p]), s.offset_scale, s.per_axis_x, &pt.tx);
  pt.dy = bev::bounded_offset(static_cast<acc_t>(off_task[2 * p + 1]), s.offset_scale, s.per_axis_y, &pt.ty);
  const acc_t gx = loc.cx + pt.dx, gy = loc.cy + pt.dy;
  pt.pass_x = bev::clamp_passes(gx, -limit, limit);
  pt.pass_y = bev::clamp_passes(gy, -limit, limit);
  pt.bil = bev::bilinear_border(bev::clamp(gx, -limit, limit), bev::clamp(gy, -limit, limit), s.height, s.width,
                                s.map.row, s.map.col);
  return pt;
}

// The forward of one task up to the softmax weights, into the warp scratch: S, Q, DX, DY and L
// (the weights). Ends with the warp synchronized. With pre != nullptr the pre-activations are kept.
template <typename scalar_t, typename acc_t>
__device__ void task_forward(const BevShape<acc_t>& s, const WarpScratch<acc_t>& w, const Locations<acc_t>& loc,
                             const scalar_t* __restrict__ vh, const scalar_t* __restrict__ qh,
                             const scalar_t* __restrict__ off_task, const acc_t* w1t, const acc_t* b1s,
                             const acc_t* w2s, acc_t b2, int lane, bool keep_pre) {
  const int64_t d_n = s.head_dim, p_n = s.num_points, hid = s.hidden;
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
    for (int64_t d = 0; d < d_n; ++d) base += w1t[(d_n + d) * hid + j] * w.Q[d];
    const acc_t cx = w1t[2 * d_n * hid + j], cy = w1t[(2 * d_n + 1) * hid + j];
    for (int64_t p = 0; p < p_n; ++p) {
      acc_t pre = base;
      const acc_t* sp = w.S + p * d_n;
      for (int64_t d = 0; d < d_n; ++d) pre += w1t[d * hid + j] * sp[d];
      pre += cx * w.DX[p];
      pre += cy * w.DY[p];
      if (keep_pre) w.PRE[p * hid + j] = pre;
      w.LP[p * 32 + lane] += w2s[j] * (pre > acc_t(0) ? pre : acc_t(0));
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
  acc_t* b1s = w1t + width1 * s.hidden;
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
  acc_t* w1s = w1t + width1 * hid;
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
        const bool active = pre > acc_t(0);
        const acc_t gp = active ? glogit * w2s[j] : acc_t(0);
        w.GP[j] = gp;
        w.GPS[j] += gp;
        if (active) gw2[j] += glogit * pre;
        gb1[j] += gp;
        for (int64_t d = 0; d < d_n; ++d) gw1t[d * hid + j] += gp * sp[d];
        gw1t[2 * d_n * hid + j] += gp * w.DX[p];
        gw1t[(2 * d_n + 1) * hid + j] += gp * w.DY[p];
        gdx += gp * w1t[2 * d_n * hid + j];
        gdy += gp * w1t[(2 * d_n + 1) * hid + j];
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

// Sums the blocks' MLP partials in block order: deterministic.
template <typename acc_t>
__global__ void sum_partials_kernel(const acc_t* __restrict__ partials, int64_t blocks, int64_t n,
                                    acc_t* __restrict__ total) {
  LIVIP3D_KERNEL_LOOP(i, n) {
    acc_t sum = acc_t(0);
    for (int64_t b = 0; b < blocks; ++b) sum += partials[b * n + i];
    total[i] = sum;
  }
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

template <typename Kernel>
void allow_shared(Kernel kernel, int64_t bytes) {
  if (bytes > 48 * 1024) {
    C10_CUDA_CHECK(cudaFuncSetAttribute(kernel, cudaFuncAttributeMaxDynamicSharedMemorySize,
                                        static_cast<int>(bytes)));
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
    const auto [warps, bytes] = launch_shape(s, false, "bev_deformable_attention");
    auto kernel = bev_attention_forward_kernel<scalar_t, acc_t>;
    allow_shared(kernel, bytes);
    const int64_t blocks = (s.tasks + warps - 1) / warps;
    TORCH_CHECK_VALUE(blocks < (int64_t(1) << 31), "bev_deformable_attention: too many queries for one launch");
    kernel<<<static_cast<unsigned int>(blocks), warps * 32, bytes, at::cuda::getCurrentCUDAStream()>>>(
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
    at::Tensor total = at::zeros({mlp_n}, acc_opts);
    if (s.tasks > 0) {
      const auto [warps, bytes] = launch_shape(s, true, "bev_deformable_attention backward");
      auto kernel = bev_attention_backward_kernel<scalar_t, acc_t>;
      allow_shared(kernel, bytes);
      // Persistent blocks: as many as fit on the device at once, so the MLP partials stay few.
      int per_sm = 0;
      C10_CUDA_CHECK(cudaOccupancyMaxActiveBlocksPerMultiprocessor(&per_sm, kernel, warps * 32, bytes));
      const int sms = at::cuda::getCurrentDeviceProperties()->multiProcessorCount;
      const int64_t blocks =
          std::max<int64_t>(1, std::min<int64_t>((s.tasks + warps - 1) / warps, int64_t(std::max(per_sm, 1)) * sms));
      at::Tensor partials = at::empty({blocks, mlp_n}, acc_opts);
      const auto stream = at::cuda::getCurrentCUDAStream();
      kernel<<<static_cast<unsigned int>(blocks), warps * 32, bytes, stream>>>(
          s, grad_centre.const_data_ptr<scalar_t>(), grad_context.const_data_ptr<scalar_t>(),
          value.const_data_ptr<scalar_t>(), ref.const_data_ptr<scalar_t>(), offsets.const_data_ptr<scalar_t>(),
          query.const_data_ptr<scalar_t>(), w1.const_data_ptr<scalar_t>(), b1.const_data_ptr<scalar_t>(),
          w2.const_data_ptr<scalar_t>(), b2.const_data_ptr<scalar_t>(), gv.mutable_data_ptr<acc_t>(),
          gref_heads.mutable_data_ptr<acc_t>(), goff.mutable_data_ptr<acc_t>(), gq.mutable_data_ptr<acc_t>(),
          partials.mutable_data_ptr<acc_t>());
      C10_CUDA_KERNEL_LAUNCH_CHECK();
      sum_partials_kernel<acc_t><<<blocks_for(mlp_n), kThreads, 0, stream>>>(
          partials.const_data_ptr<acc_t>(), blocks, mlp_n, total.mutable_data_ptr<acc_t>());
      C10_CUDA_KERNEL_LAUNCH_CHECK();
    }
    grad_value = gv.to(dtype);
    grad_ref = gref_heads.sum(2).to(dtype);  // over heads, in head order
    grad_offsets = goff.to(dtype);
    grad_query = gq.to(dtype);
    grad_w1 = total.narrow(0, 0, width1 * hid).view({width1, hid}).t().to(dtype).contiguous();
    grad_b1 = total.narrow(0, width1 * hid, hid).to(dtype).clone();
    grad_w2 = total.narrow(0, width1 * hid + hid, hid).reshape({1, hid}).to(dtype).clone();
    grad_b2 = total.narrow(0, width1 * hid + 2 * hid, 1).to(dtype).clone();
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
