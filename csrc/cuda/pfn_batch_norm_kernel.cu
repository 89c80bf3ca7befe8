// pfn_batch_norm_max's forward and backward on the GPU (docs/design.md §6.2): three kernels each
// way instead of the ATen version's ~30 small calls each, because on a GPU this layer is bound by
// the host's launches, not by its arithmetic. No atomics: every sum is a fixed-order reduction
// (per-block partials, then one block), so the results are bitwise the same run to run, and no
// host synchronization.
//
// Forward:  gram_partials   the column sums and the upper-triangle Gram matrix of the rows of x,
//                           shifted by row 0 (no cancellation for data far from the origin), per block
//           finalize_stats  mean_x, cov; per channel mean, var, invstd, scale, shift (one block)
//           select_slots    one warp per pillar: y = x W^T at every slot, the (signed) max, z, ReLU
// Backward: channel_partials  per block: sum dz, sum dz y_hat, and sum dz x[selected slot] per channel
//           finalize_grads    (one block) the gamma, beta and weight gradients; A = W^T diag(b) W, a W
//           input_grad        one warp per pillar: dx = a W + x A + the selected slots' rows of W
// Shapes past the kernels' shared-memory bounds, and gamma / beta in another dtype than x, take the
// ATen implementation (csrc/pfn_batch_norm.cpp) instead. The backward expects `index` to be the
// forward's (slots in [0, P)): _pfn_batch_norm_max_backward is internal, called by the autograd;
// another index stops the kernel with a device-side assert (checking it on the host would sync).
#include <ATen/ATen.h>
#include <ATen/Dispatch.h>
#include <ATen/OpMathType.h>
#include <ATen/cuda/CUDAContext.h>
#include <c10/cuda/CUDAGuard.h>
#include <torch/library.h>

#include <algorithm>

#include "../pfn_batch_norm.h"
#include "cuda_helpers.cuh"

namespace livip3d {
namespace cuda {
namespace {

constexpr int kReduceThreads = 256;   // gram_partials, channel_partials
constexpr int kFinalizeThreads = 1024;  // finalize_*: one block, one warp per entry of the partials
constexpr int kTileRows = 64;         // rows of x per gram_partials tile
constexpr int kTilePillars = 32;      // pillars per channel_partials tile
constexpr int kMaxPerThread = 16;     // accumulators per thread in the partial kernels
constexpr int kSlotWarps = 8;         // warps per block in select_slots and input_grad
constexpr size_t kSharedLimit = 48 * 1024;

// The Gram kernel's entries: the C column sums, then the C (C + 1) / 2 products x_i x_j, i <= j.
__host__ __device__ inline int64_t gram_entries(int64_t c) { return c + c * (c + 1) / 2; }

__device__ inline void pair_of(int q, int c, int& i, int& j) {  // q-th upper-triangle pair, row by row
  i = 0;
  while (q >= c - i) {
    q -= c - i;
    ++i;
  }
  j = i + q;
}

// The shift of the Gram kernel: row 0 of x, or 0 in a column where row 0 is not finite (an inf
// shift would turn the column's sum into inf - inf = NaN where the unshifted mean is inf).
template <typename scalar_t>
__device__ inline double row_shift(const scalar_t* x, int64_t rows, int k) {
  const double v = rows > 0 ? static_cast<double>(x[k]) : 0.0;
  return isfinite(v) ? v : 0.0;
}

// Fixed-order warp sum: every lane ends with the same value, the same bits every run.
__device__ inline double warp_sum(double v) {
  for (int o = 16; o > 0; o >>= 1) v += __shfl_xor_sync(0xffffffffu, v, o);
  return v;
}

// Sum of partials[0..blocks)[e] for every entry e < entries into totals (shared), one warp per
// entry, lanes striding over the blocks: fixed order, so deterministic.
__device__ inline void reduce_partials(const double* __restrict__ partials, int blocks, int entries, double* totals) {
  const int warp = threadIdx.x / 32, lane = threadIdx.x % 32, warps = blockDim.x / 32;
  for (int e = warp; e < entries; e += warps) {
    double s = 0;
    for (int b = lane; b < blocks; b += 32) s += partials[static_cast<int64_t>(b) * entries + e];
    s = warp_sum(s);
    if (lane == 0) totals[e] = s;
  }
  __syncthreads();
}

// The block's per-thread accumulators acc[k] (entry lane + k * span of each of `groups` row groups)
// summed over the groups and written to partials[blockIdx.x]. Called by every thread.
__device__ inline void write_partials(const double* acc, int span, int groups, int entries, double* scratch,
                                      double* __restrict__ partials) {
  const int group = threadIdx.x / span, lane = threadIdx.x % span;
#pragma unroll
  for (int k = 0; k < kMaxPerThread; ++k) {
    if (k * span >= entries) break;  // the same for every thread
    scratch[threadIdx.x] = group < groups ? acc[k] : 0.0;
    __syncthreads();
    const int e = lane + k * span;
    if (group == 0 && e < entries) {
      double s = 0;
      for (int g = 0; g < groups; ++g) s += scratch[g * span + lane];
      partials[static_cast<int64_t>(blockIdx.x) * entries + e] = s;
    }
    __syncthreads();
  }
}

// ------------------------------------------------------------------------------------ forward
template <typename scalar_t>
__global__ void __launch_bounds__(kReduceThreads)
    gram_partials(const scalar_t* __restrict__ x, int64_t rows, int c, double* __restrict__ partials) {
  extern __shared__ double gram_shared[];
  const int entries = static_cast<int>(gram_entries(c));
  const int groups = max(1, static_cast<int>(blockDim.x) / entries);  // row groups, each with every entry
  const int span = blockDim.x / groups;
  const int group = threadIdx.x / span, lane = threadIdx.x % span;
  double* tile = gram_shared;              // (kTileRows, c)
  double* shift = tile + kTileRows * c;    // (c,): row 0
  double* scratch = shift + c;             // (blockDim,)
  for (int k = threadIdx.x; k < c; k += blockDim.x) shift[k] = row_shift(x, rows, k);
  int first_of[kMaxPerThread], second_of[kMaxPerThread];  // -1: a column sum
#pragma unroll
  for (int k = 0; k < kMaxPerThread; ++k) {
    const int e = lane + k * span;
    first_of[k] = e < c ? e : 0;
    second_of[k] = -1;
    if (e >= c && e < entries) pair_of(e - c, c, first_of[k], second_of[k]);
  }
  double acc[kMaxPerThread] = {};
  __syncthreads();
  const int64_t tiles = (rows + kTileRows - 1) / kTileRows;
  for (int64_t t = blockIdx.x; t < tiles; t += gridDim.x) {
    const int64_t start = t * kTileRows;
    const int n = static_cast<int>(std::min<int64_t>(kTileRows, rows - start));
    for (int k = threadIdx.x; k < n * c; k += blockDim.x) tile[k] = static_cast<double>(x[start * c + k]) - shift[k % c];
    __syncthreads();
    if (group < groups) {
#pragma unroll
      for (int k = 0; k < kMaxPerThread; ++k) {
        if (lane + k * span >= entries) break;
        const int i = first_of[k], j = second_of[k];
        double s = 0;
        if (j < 0) {
          for (int r = group; r < n; r += groups) s += tile[r * c + i];
        } else {
          for (int r = group; r < n; r += groups) s += tile[r * c + i] * tile[r * c + j];
        }
        acc[k] += s;
      }
    }
    __syncthreads();
  }
  write_partials(acc, span, groups, entries, scratch, partials);
}

// One block: the statistics of the rows and of y = x W^T per channel.
template <typename scalar_t>
__global__ void __launch_bounds__(kFinalizeThreads)
    finalize_stats(const double* __restrict__ partials, int blocks, const scalar_t* __restrict__ x, int64_t rows,
                   int c, const scalar_t* __restrict__ weight, int channels, const scalar_t* __restrict__ gamma,
                   const scalar_t* __restrict__ beta, double eps, double* __restrict__ mean_x, double* __restrict__ cov,
                   double* __restrict__ mean, double* __restrict__ var, double* __restrict__ invstd,
                   double* __restrict__ scale, double* __restrict__ shift_out) {
  extern __shared__ double stats_shared[];
  const int entries = static_cast<int>(gram_entries(c));
  double* totals = stats_shared;        // (entries,)
  double* mx = totals + entries;        // (c,)
  double* cv = mx + c;                  // (c, c)
  reduce_partials(partials, blocks, entries, totals);
  const double n = static_cast<double>(std::max<int64_t>(rows, 1));
  for (int i = threadIdx.x; i < c; i += blockDim.x) {
    const double d = totals[i] / n;  // the mean of the shifted rows
    mx[i] = row_shift(x, rows, i) + d;
    mean_x[i] = mx[i];
  }
  for (int q = threadIdx.x; q < entries - c; q += blockDim.x) {
    int i, j;
    pair_of(q, c, i, j);
    // the covariance is shift-invariant: E[(x-k)(x-k)^T] - E[x-k] E[x-k]^T
    const double v = totals[c + q] / n - (totals[i] / n) * (totals[j] / n);
    cv[i * c + j] = v;
    cv[j * c + i] = v;
    cov[i * c + j] = v;
    cov[j * c + i] = v;
  }
  __syncthreads();
  for (int f = threadIdx.x; f < channels; f += blockDim.x) {
    const scalar_t* w = weight + static_cast<int64_t>(f) * c;
    double m = 0, v = 0;
    for (int i = 0; i < c; ++i) {
      const double wi = static_cast<double>(w[i]);
      m += wi * mx[i];
      double row = 0;
      for (int j = 0; j < c; ++j) row += cv[i * c + j] * static_cast<double>(w[j]);
      v += wi * row;
    }
    v = v > 0 ? v : (v == v ? 0.0 : v);  // rounding can leave a zero variance slightly negative
    const double inv = 1.0 / sqrt(v + eps);
    const double s = gamma ? inv * static_cast<double>(gamma[f]) : inv;
    mean[f] = m;
    var[f] = v;
    invstd[f] = inv;
    scale[f] = s;
    shift_out[f] = beta ? static_cast<double>(beta[f]) - m * s : -m * s;
  }
}

// One warp per pillar. A channel with scale < 0 takes the max of -y (the min of y), one with
// scale == 0 slot 0; ties take the first slot and NaN wins, as torch.max. The sign and zero tests
// are on the float64 scale (a tiny scale rounds to 0 in float16), the comparisons on y rounded to
// scalar_t, as the ATen version's are.
template <typename scalar_t>
__global__ void __launch_bounds__(kSlotWarps * 32)
    select_slots(const scalar_t* __restrict__ x, int64_t pillars, int slots, int c, const scalar_t* __restrict__ weight,
                 int channels, const double* __restrict__ scale, const double* __restrict__ shift,
                 scalar_t* __restrict__ out, scalar_t* __restrict__ selected, int64_t* __restrict__ index) {
  using acc_t = at::opmath_type<scalar_t>;
  extern __shared__ unsigned char slots_shared[];
  acc_t* w = reinterpret_cast<acc_t*>(slots_shared);   // (channels, c)
  acc_t* s = w + channels * c;                          // (channels,): scale in scalar_t
  acc_t* t = s + channels;                              // (channels,): shift in scalar_t
  acc_t* g = t + channels;                              // (channels,): -1, 0 or +1, the float64 scale's sign
  acc_t* rows = g + channels + (threadIdx.x / 32) * slots * c;  // this warp's (slots, c)
  for (int i = threadIdx.x; i < channels * c; i += blockDim.x) w[i] = static_cast<acc_t>(weight[i]);
  for (int f = threadIdx.x; f < channels; f += blockDim.x) {
    s[f] = static_cast<acc_t>(static_cast<scalar_t>(scale[f]));
    t[f] = static_cast<acc_t>(static_cast<scalar_t>(shift[f]));
    g[f] = scale[f] < 0 ? acc_t(-1) : (scale[f] == 0 ? acc_t(0) : acc_t(1));  // NaN: +1, as ATen's lt / eq
  }
  __syncthreads();
  const int lane = threadIdx.x % 32;
  for (int64_t r = blockIdx.x * static_cast<int64_t>(kSlotWarps) + threadIdx.x / 32; r < pillars;
       r += static_cast<int64_t>(gridDim.x) * kSlotWarps) {
    const scalar_t* xr = x + r * slots * c;
    for (int k = lane; k < slots * c; k += 32) rows[k] = static_cast<acc_t>(xr[k]);
    __syncwarp();
    for (int f = lane; f < channels; f += 32) {
      const acc_t* wf = w + f * c;
      const acc_t sf = s[f];
      const int last = g[f] == acc_t(0) ? 1 : slots;  // scale 0: slot 0
      const acc_t sign = g[f] < acc_t(0) ? acc_t(-1) : acc_t(1);
      acc_t best = 0;
      int64_t at = 0;
      for (int p = 0; p < last; ++p) {
        acc_t y = 0;
        for (int i = 0; i < c; ++i) y += rows[p * c + i] * wf[i];
        const acc_t v = static_cast<acc_t>(static_cast<scalar_t>(sign * y));
        if (p == 0 || v > best || (v != v && best == best)) {
          best = v;
          at = p;
        }
      }
      const scalar_t sel = static_cast<scalar_t>(sign * best);
      const scalar_t z0 = static_cast<scalar_t>(static_cast<acc_t>(sel) * sf);
      const scalar_t z = static_cast<scalar_t>(static_cast<acc_t>(z0) + t[f]);
      const int64_t o = r * channels + f;
      selected[o] = sel;
      index[o] = at;
      out[o] = z > scalar_t(0) || z != z ? z : scalar_t(0);  // relu, NaN kept
    }
    __syncwarp();
  }
}

// ----------------------------------------------------------------------------------- backward
// Per block, for every channel f: sum dz, sum dz y_hat and sum dz x[m, index[m, f], :] over its
// pillars (entry f * (c + 2) + k, k = 0, 1, then the c columns).
template <typename scalar_t>
__global__ void __launch_bounds__(kReduceThreads)
    channel_partials(const scalar_t* __restrict__ grad, const scalar_t* __restrict__ out,
                     const scalar_t* __restrict__ selected, const int64_t* __restrict__ index,
                     const scalar_t* __restrict__ x, const double* __restrict__ mean, const double* __restrict__ invstd,
                     int64_t pillars, int slots, int c, int channels, double* __restrict__ partials) {
  extern __shared__ double channel_shared[];
  const int width = c + 2, entries = channels * width;
  double* dz = channel_shared;                        // (kTilePillars, channels)
  double* dzy = dz + kTilePillars * channels;         // (kTilePillars, channels)
  double* scratch = dzy + kTilePillars * channels;    // (blockDim,)
  int* at = reinterpret_cast<int*>(scratch + blockDim.x);  // (kTilePillars, channels)
  double acc[kMaxPerThread] = {};
  const int64_t tiles = (pillars + kTilePillars - 1) / kTilePillars;
  for (int64_t t = blockIdx.x; t < tiles; t += gridDim.x) {
    const int64_t start = t * kTilePillars;
    const int n = static_cast<int>(std::min<int64_t>(kTilePillars, pillars - start));
    for (int k = threadIdx.x; k < n * channels; k += blockDim.x) {
      const int64_t o = start * channels + k;
      const int f = k % channels;
      // relu'(0) = 0: out > 0 exactly where the pre-ReLU value is
      const double d = out[o] > scalar_t(0) ? static_cast<double>(grad[o]) : 0.0;
      dz[k] = d;
      dzy[k] = d * ((static_cast<double>(selected[o]) - mean[f]) * invstd[f]);
      CUDA_KERNEL_ASSERT(index[o] >= 0 && index[o] < slots);
      at[k] = static_cast<int>(index[o]);
    }
    __syncthreads();
#pragma unroll
    for (int k = 0; k < kMaxPerThread; ++k) {
      const int e = threadIdx.x + k * blockDim.x;
      if (e >= entries) break;
      const int f = e / width, col = e % width;
      double s = 0;
      if (col == 0) {
        for (int r = 0; r < n; ++r) s += dz[r * channels + f];
      } else if (col == 1) {
        for (int r = 0; r < n; ++r) s += dzy[r * channels + f];
      } else {
        for (int r = 0; r < n; ++r) {
          const int64_t row = (start + r) * slots + at[r * channels + f];
          s += dz[r * channels + f] * static_cast<double>(x[row * c + col - 2]);
        }
      }
      acc[k] += s;
    }
    __syncthreads();
  }
  // one row group of blockDim threads: entry e = threadIdx.x + k * blockDim.x
  write_partials(acc, blockDim.x, 1, entries, scratch, partials);
}

// One block: dz's sums, then the gradients of gamma, beta and the weight, and what input_grad
// needs (A = W^T diag(b) W (c, c) and a W (c,), in `dx_terms`).
template <typename scalar_t>
__global__ void __launch_bounds__(kFinalizeThreads)
    finalize_grads(const double* __restrict__ partials, int blocks, int64_t rows, int c, int channels,
                   const scalar_t* __restrict__ weight, const double* __restrict__ mean_x,
                   const double* __restrict__ cov, const double* __restrict__ mean, const double* __restrict__ invstd,
                   const double* __restrict__ scale, scalar_t* __restrict__ grad_weight, scalar_t* __restrict__ grad_gamma,
                   scalar_t* __restrict__ grad_beta, double* __restrict__ dx_terms) {
  extern __shared__ double grads_shared[];
  const int width = c + 2, entries = channels * width;
  double* totals = grads_shared;     // (channels, width)
  double* a = totals + entries;      // (channels,)
  double* b = a + channels;          // (channels,)
  reduce_partials(partials, blocks, entries, totals);
  const double n = static_cast<double>(std::max<int64_t>(rows, 1));  // no rows: every sum is 0, and so the gradients
  for (int f = threadIdx.x; f < channels; f += blockDim.x) {
    const double d_beta = totals[f * width], d_gamma = totals[f * width + 1];
    // dy = s dz_sel - s d_beta / N - s d_gamma / N * y_hat  =  sparse + a + b * y
    b[f] = -scale[f] * d_gamma * invstd[f] / n;
    a[f] = -scale[f] * d_beta / n - b[f] * mean[f];
    if (grad_gamma) {
      grad_gamma[f] = static_cast<scalar_t>(d_gamma);
      grad_beta[f] = static_cast<scalar_t>(d_beta);
    }
  }
  __syncthreads();
  if (grad_weight) {
    // dW = a sum(x) + b (W sum(x x^T)) + s sum dz x[selected]; sum(x x^T) = n (cov + mean_x mean_x^T)
    for (int e = threadIdx.x; e < channels * c; e += blockDim.x) {
      const int f = e / c, j = e % c;
      double second = 0;
      for (int i = 0; i < c; ++i) {
        second += static_cast<double>(weight[f * c + i]) * (cov[i * c + j] + mean_x[i] * mean_x[j]);
      }
      const double g = a[f] * n * mean_x[j] + b[f] * n * second + scale[f] * totals[f * width + 2 + j];
      grad_weight[e] = static_cast<scalar_t>(g);
    }
  }
  if (dx_terms) {
    for (int e = threadIdx.x; e < c * c + c; e += blockDim.x) {
      double s = 0;
      if (e < c * c) {  // A[i][j] = sum_f W[f][i] b[f] W[f][j]
        const int i = e / c, j = e % c;
        for (int f = 0; f < channels; ++f) {
          s += static_cast<double>(weight[f * c + i]) * b[f] * static_cast<double>(weight[f * c + j]);
        }
      } else {  // (a W)[j]
        const int j = e - c * c;
        for (int f = 0; f < channels; ++f) s += a[f] * static_cast<double>(weight[f * c + j]);
      }
      dx_terms[e] = s;
    }
  }
}

// One warp per pillar: dx[p] = a W + x[p] A + sum over the channels that selected slot p of
// s dz W[f] (in a fixed channel order: deterministic).
template <typename scalar_t>
__global__ void __launch_bounds__(kSlotWarps * 32)
    input_grad(const scalar_t* __restrict__ grad, const scalar_t* __restrict__ out, const int64_t* __restrict__ index,
               const scalar_t* __restrict__ x, const scalar_t* __restrict__ weight, const double* __restrict__ scale,
               const double* __restrict__ dx_terms, int64_t pillars, int slots, int c, int channels,
               scalar_t* __restrict__ dx) {
  using acc_t = at::opmath_type<scalar_t>;
  extern __shared__ unsigned char input_shared[];
  acc_t* A = reinterpret_cast<acc_t*>(input_shared);  // (c, c)
  acc_t* aw = A + c * c;                               // (c,)
  acc_t* w = aw + c;                                   // (channels, c)
  const int warp = threadIdx.x / 32, lane = threadIdx.x % 32;
  acc_t* rows = w + channels * c + warp * (slots * c + channels);  // this warp's (slots, c)
  acc_t* sparse = rows + slots * c;                                // (channels,)
  int* at = reinterpret_cast<int*>(w + channels * c + kSlotWarps * (slots * c + channels)) + warp * channels;
  for (int i = threadIdx.x; i < c * c + c; i += blockDim.x) A[i] = static_cast<acc_t>(dx_terms[i]);
  for (int i = threadIdx.x; i < channels * c; i += blockDim.x) w[i] = static_cast<acc_t>(weight[i]);
  __syncthreads();
  for (int64_t r = blockIdx.x * static_cast<int64_t>(kSlotWarps) + warp; r < pillars;
       r += static_cast<int64_t>(gridDim.x) * kSlotWarps) {
    const scalar_t* xr = x + r * slots * c;
    for (int k = lane; k < slots * c; k += 32) rows[k] = static_cast<acc_t>(xr[k]);
    for (int f = lane; f < channels; f += 32) {
      const int64_t o = r * channels + f;
      sparse[f] = out[o] > scalar_t(0) ? static_cast<acc_t>(scale[f] * static_cast<double>(grad[o])) : acc_t(0);
      CUDA_KERNEL_ASSERT(index[o] >= 0 && index[o] < slots);
      at[f] = static_cast<int>(index[o]);
    }
    __syncwarp();
    for (int k = lane; k < slots * c; k += 32) {
      const int p = k / c, j = k % c;
      acc_t v = aw[j];
      for (int i = 0; i < c; ++i) v += rows[p * c + i] * A[i * c + j];
      for (int f = 0; f < channels; ++f) {
        if (at[f] == p) v += sparse[f] * w[f * c + j];
      }
      dx[r * slots * c + k] = static_cast<scalar_t>(v);
    }
    __syncwarp();
  }
}

// ------------------------------------------------------------------------------------ launchers
template <typename acc_t>
size_t select_shared_bytes(int64_t slots, int64_t c, int64_t channels) {
  return sizeof(acc_t) * (channels * (c + 3) + kSlotWarps * slots * c);
}

template <typename acc_t>
size_t input_shared_bytes(int64_t slots, int64_t c, int64_t channels) {
  return sizeof(acc_t) * (c * c + c + channels * c + kSlotWarps * (slots * c + channels)) +
         sizeof(int) * kSlotWarps * channels;
}

size_t gram_shared_bytes(int64_t c) { return sizeof(double) * (kTileRows * c + c + kReduceThreads); }
size_t stats_shared_bytes(int64_t c) { return sizeof(double) * (gram_entries(c) + c + c * c); }
size_t channel_shared_bytes(int64_t channels) {
  return sizeof(double) * (2 * kTilePillars * channels + kReduceThreads) + sizeof(int) * kTilePillars * channels;
}
size_t grads_shared_bytes(int64_t c, int64_t channels) { return sizeof(double) * (channels * (c + 4)); }

// Whether the kernels take these shapes and dtypes (else the ATen implementation runs).
bool kernels_apply(const at::Tensor& x, const at::Tensor& weight, const std::optional<at::Tensor>& gamma) {
  const int64_t slots = x.size(1), c = x.size(2), channels = weight.size(0);
  if (gamma.has_value() && gamma->scalar_type() != x.scalar_type()) return false;
  if (c < 1 || channels < 1 || gram_entries(c) > kMaxPerThread * kReduceThreads ||
      channels * (c + 2) > kMaxPerThread * kReduceThreads) {
    return false;
  }
  const bool wide = x.scalar_type() == at::kDouble;  // acc_t is double, else float
  const size_t select =
      wide ? select_shared_bytes<double>(slots, c, channels) : select_shared_bytes<float>(slots, c, channels);
  const size_t input =
      wide ? input_shared_bytes<double>(slots, c, channels) : input_shared_bytes<float>(slots, c, channels);
  return gram_shared_bytes(c) <= kSharedLimit && stats_shared_bytes(c) <= kSharedLimit && select <= kSharedLimit &&
         input <= kSharedLimit && channel_shared_bytes(channels) <= kSharedLimit &&
         grads_shared_bytes(c, channels) <= kSharedLimit;
}

int reduce_blocks(int64_t work_tiles) {
  const int64_t sms = at::cuda::getCurrentDeviceProperties()->multiProcessorCount;
  return static_cast<int>(std::max<int64_t>(1, std::min<int64_t>(work_tiles, 2 * sms)));
}

PfnBatchNormForwardTuple forward_cuda(const at::Tensor& x_in, const at::Tensor& weight_in,
                                      const std::optional<at::Tensor>& gamma, const std::optional<at::Tensor>& beta,
                                      double eps) {
  check_pfn_batch_norm(x_in, weight_in, gamma, beta);
  if (!kernels_apply(x_in, weight_in, gamma) || (beta.has_value() && beta->scalar_type() != x_in.scalar_type())) {
    return pfn_batch_norm_max_forward_aten(x_in, weight_in, gamma, beta, eps).as_tuple();
  }
  const c10::cuda::CUDAGuard guard(x_in.device());
  const at::Tensor x = x_in.contiguous(), weight = weight_in.contiguous();
  const int64_t m = x.size(0), p = x.size(1), c = x.size(2), channels = weight.size(0), rows = m * p;
  PfnBatchNormForward r;
  const auto f64 = x.options().dtype(at::kDouble);
  r.out = at::empty({m, channels}, x.options());
  r.selected = at::empty({m, channels}, x.options());
  r.index = at::empty({m, channels}, x.options().dtype(at::kLong));
  r.mean_x = at::empty({c}, f64);
  r.cov = at::empty({c, c}, f64);
  r.mean = at::empty({channels}, f64);
  r.var = at::empty({channels}, f64);
  r.invstd = at::empty({channels}, f64);
  r.scale = at::empty({channels}, f64);
  const int blocks = reduce_blocks((rows + kTileRows - 1) / kTileRows);
  const int64_t entries = gram_entries(c);
  at::Tensor work = at::empty({blocks * entries + channels}, f64);  // the partials, then the shift
  double* partials = work.mutable_data_ptr<double>();
  double* shift = partials + blocks * entries;
  cudaStream_t stream = at::cuda::getCurrentCUDAStream();
  AT_DISPATCH_FLOATING_TYPES_AND2(at::kHalf, at::kBFloat16, x.scalar_type(), "pfn_batch_norm_max_cuda", [&] {
    using acc_t = at::opmath_type<scalar_t>;
    const scalar_t* xp = x.const_data_ptr<scalar_t>();
    const scalar_t* wp = weight.const_data_ptr<scalar_t>();
    const at::Tensor g = gamma.has_value() ? gamma->contiguous() : at::Tensor();
    const at::Tensor bt = beta.has_value() ? beta->contiguous() : at::Tensor();
    gram_partials<scalar_t><<<blocks, kReduceThreads, gram_shared_bytes(c), stream>>>(xp, rows, static_cast<int>(c),
                                                                                      partials);
    C10_CUDA_KERNEL_LAUNCH_CHECK();
    finalize_stats<scalar_t><<<1, kFinalizeThreads, stats_shared_bytes(c), stream>>>(
        partials, blocks, xp, rows, static_cast<int>(c), wp, static_cast<int>(channels),
        g.defined() ? g.const_data_ptr<scalar_t>() : nullptr, bt.defined() ? bt.const_data_ptr<scalar_t>() : nullptr,
        eps, r.mean_x.mutable_data_ptr<double>(), r.cov.mutable_data_ptr<double>(), r.mean.mutable_data_ptr<double>(),
        r.var.mutable_data_ptr<double>(), r.invstd.mutable_data_ptr<double>(), r.scale.mutable_data_ptr<double>(),
        shift);
    C10_CUDA_KERNEL_LAUNCH_CHECK();
    if (m > 0) {
      select_slots<scalar_t><<<blocks_for(m, kSlotWarps), kSlotWarps * 32, select_shared_bytes<acc_t>(p, c, channels),
                               stream>>>(xp, m, static_cast<int>(p), static_cast<int>(c), wp, static_cast<int>(channels),
                                         r.scale.const_data_ptr<double>(), shift, r.out.mutable_data_ptr<scalar_t>(),
                                         r.selected.mutable_data_ptr<scalar_t>(), r.index.mutable_data_ptr<int64_t>());
      C10_CUDA_KERNEL_LAUNCH_CHECK();
    }
  });
  return r.as_tuple();
}

PfnBatchNormGrads backward_cuda(const at::Tensor& grad_in, const at::Tensor& x_in, const at::Tensor& weight_in,
                                const std::optional<at::Tensor>& gamma, const at::Tensor& out_in,
                                const at::Tensor& selected_in, const at::Tensor& index_in, const at::Tensor& mean_x,
                                const at::Tensor& cov, const at::Tensor& mean, const at::Tensor& invstd,
                                const at::Tensor& scale, std::array<bool, 2> output_mask) {
  check_pfn_batch_norm_backward(grad_in, x_in, weight_in, gamma, out_in, selected_in, index_in, mean_x, cov, mean,
                                invstd, scale);
  if (!kernels_apply(x_in, weight_in, gamma)) {
    return pfn_batch_norm_max_backward_aten(grad_in, x_in, weight_in, gamma, out_in, selected_in, index_in, mean_x, cov,
                                            mean, invstd, scale, output_mask);
  }
  const c10::cuda::CUDAGuard guard(x_in.device());
  const at::Tensor x = x_in.contiguous(), weight = weight_in.contiguous(), grad = grad_in.contiguous();
  const at::Tensor out = out_in.contiguous(), selected = selected_in.contiguous(), index = index_in.contiguous();
  const at::Tensor mx = mean_x.contiguous(), cv = cov.contiguous(), mu = mean.contiguous(),
                   inv = invstd.contiguous(), sc = scale.contiguous();
  const int64_t m = x.size(0), p = x.size(1), c = x.size(2), channels = weight.size(0);
  at::Tensor grad_x, grad_weight, grad_gamma, grad_beta;
  if (output_mask[0]) grad_x = at::empty_like(x);
  if (output_mask[1]) grad_weight = at::empty_like(weight);
  if (gamma.has_value()) {
    grad_gamma = at::empty({channels}, gamma->options());
    grad_beta = at::empty({channels}, gamma->options());
  }
  const int blocks = reduce_blocks((m + kTilePillars - 1) / kTilePillars);
  const int64_t entries = channels * (c + 2);
  at::Tensor work = at::empty({blocks * entries + c * c + c}, x.options().dtype(at::kDouble));
  double* partials = work.mutable_data_ptr<double>();
  double* dx_terms = partials + blocks * entries;
  cudaStream_t stream = at::cuda::getCurrentCUDAStream();
  AT_DISPATCH_FLOATING_TYPES_AND2(at::kHalf, at::kBFloat16, x.scalar_type(), "pfn_batch_norm_max_backward_cuda", [&] {
    using acc_t = at::opmath_type<scalar_t>;
    channel_partials<scalar_t><<<blocks, kReduceThreads, channel_shared_bytes(channels), stream>>>(
        grad.const_data_ptr<scalar_t>(), out.const_data_ptr<scalar_t>(), selected.const_data_ptr<scalar_t>(),
        index.const_data_ptr<int64_t>(), x.const_data_ptr<scalar_t>(), mu.const_data_ptr<double>(),
        inv.const_data_ptr<double>(), m, static_cast<int>(p), static_cast<int>(c), static_cast<int>(channels),
        partials);
    C10_CUDA_KERNEL_LAUNCH_CHECK();
    finalize_grads<scalar_t><<<1, kFinalizeThreads, grads_shared_bytes(c, channels), stream>>>(
        partials, blocks, m * p, static_cast<int>(c), static_cast<int>(channels), weight.const_data_ptr<scalar_t>(),
        mx.const_data_ptr<double>(), cv.const_data_ptr<double>(), mu.const_data_ptr<double>(),
        inv.const_data_ptr<double>(), sc.const_data_ptr<double>(),
        grad_weight.defined() ? grad_weight.mutable_data_ptr<scalar_t>() : nullptr,
        grad_gamma.defined() ? grad_gamma.mutable_data_ptr<scalar_t>() : nullptr,
        grad_beta.defined() ? grad_beta.mutable_data_ptr<scalar_t>() : nullptr, output_mask[0] ? dx_terms : nullptr);
    C10_CUDA_KERNEL_LAUNCH_CHECK();
    if (output_mask[0] && m > 0) {
      input_grad<scalar_t><<<blocks_for(m, kSlotWarps), kSlotWarps * 32, input_shared_bytes<acc_t>(p, c, channels),
                             stream>>>(grad.const_data_ptr<scalar_t>(), out.const_data_ptr<scalar_t>(),
                                       index.const_data_ptr<int64_t>(), x.const_data_ptr<scalar_t>(),
                                       weight.const_data_ptr<scalar_t>(), sc.const_data_ptr<double>(), dx_terms, m,
                                       static_cast<int>(p), static_cast<int>(c), static_cast<int>(channels),
                                       grad_x.mutable_data_ptr<scalar_t>());
      C10_CUDA_KERNEL_LAUNCH_CHECK();
    }
  });
  return {grad_x, grad_weight, grad_gamma, grad_beta};
}

}  // namespace
}  // namespace cuda

TORCH_LIBRARY_IMPL(livip3d, CUDA, m) {
  m.impl("_pfn_batch_norm_max_forward", &cuda::forward_cuda);
  m.impl("_pfn_batch_norm_max_backward", &cuda::backward_cuda);
}

}  // namespace livip3d
