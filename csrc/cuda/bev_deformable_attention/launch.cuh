// Launch set-up of the bev_deformable_attention CUDA kernels: which kernels a call takes (the fast
// path or the generic kernels), block sizes and shared memory, and the per-device cache of the
// launch attributes.
//
// The fast path (fast.cuh) applies when head_dim == 32, hidden <= 32, P <= 4 and the computation is
// in float (value float32, float16 or bfloat16): the paper's configuration (E = 256, 8 heads,
// hidden 32, P = 4). Everything else, float64 and every other head dim included (the tiny config,
// E = 64 with 8 heads: D = 8), runs the generic kernels (generic.cuh), which give the same results
// up to float rounding.
#pragma once

#include <ATen/ATen.h>
#include <ATen/cuda/CUDAContext.h>
#include <c10/cuda/CUDAException.h>

#include <algorithm>
#include <cstdint>
#include <map>
#include <mutex>
#include <tuple>
#include <type_traits>
#include <utility>

#include "fast.cuh"
#include "generic.cuh"
#include "shape.cuh"

namespace livip3d {
namespace cuda {
namespace bev_attention {

// Whether a call takes the fast path (see the top of this file).
inline bool fast_path(int64_t head_dim, int64_t hidden, int64_t points, bool float_acc) {
  return float_acc && head_dim == kFastD && hidden <= 32 && points <= kFastMaxPoints;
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

}  // namespace bev_attention
}  // namespace cuda
}  // namespace livip3d
