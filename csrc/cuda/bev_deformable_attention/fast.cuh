// The fast-path bev_deformable_attention CUDA kernels: head dim D = 32, hidden <= 32, P <= 4 and
// float accumulation (float32, half, bfloat16). Which calls take them: launch.cuh (fast_path).
#pragma once

#include <cmath>
#include <cstdint>

#include "../../common/bev_math.h"
#include "device.cuh"
#include "shape.cuh"

namespace livip3d {
namespace cuda {
namespace bev_attention {

// Fast path: D = 32 (lane = channel = hidden unit), hidden <= 32, P <= 4, float accumulation (the
// paper's shape in float32, half and bfloat16). Each lane keeps its hidden unit's column of w1 in
// registers and reads the samples as float4 broadcasts: the generic kernels' MLP is bound by
// shared-memory instructions (two per multiply-add), this one issues one per four.
constexpr int kFastD = 32;
constexpr int kFastMaxPoints = 4;  // the paper's P; register arrays sized by it
// Backward blocks: 4 warps of up to 168 registers, 3 blocks an SM (128 registers spill).
constexpr int kFastBackwardWarps = 4;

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
// ahead measured slower at the paper shape: its loop state cost registers, 2 blocks an SM instead
// of 3.)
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

}  // namespace bev_attention
}  // namespace cuda
}  // namespace livip3d
