// Launch helpers shared by the CUDA kernels.
#pragma once

#include <ATen/ATen.h>
#include <ATen/cuda/CUDAContext.h>
#include <c10/cuda/CUDAException.h>

#include <algorithm>
#include <cstdint>

namespace livip3d {
namespace cuda {

constexpr int kThreads = 256;

inline unsigned int blocks_for(int64_t work, int threads = kThreads) {
  const int64_t blocks = (work + threads - 1) / threads;
  return static_cast<unsigned int>(std::max<int64_t>(1, std::min<int64_t>(blocks, 1 << 30)));
}

// A grid-stride loop over [0, n), with 64-bit indices where n can pass 2^31.
#define LIVIP3D_KERNEL_LOOP(i, n)                                                          \
  for (int64_t i = blockIdx.x * static_cast<int64_t>(blockDim.x) + threadIdx.x; i < (n); \
       i += static_cast<int64_t>(blockDim.x) * gridDim.x)

// For the backwards that scatter gradients with float atomicAdd (the order of the additions, and so
// the rounding, varies from run to run): under torch.use_deterministic_algorithms(True) they raise,
// or warn with warn_only=True, as torch's own grid_sampler_2d_backward does on CUDA. `op` names the
// op as users call it (docs/design.md §13.6).
inline void alert_atomic_backward(const char* op) { at::globalContext().alertNotDeterministic(op); }

// Scratch memory from torch's caching allocator (capture-safe, stream-ordered).
inline at::Tensor scratch(int64_t bytes, const at::Tensor& like) {
  return at::empty({std::max<int64_t>(bytes, 1)}, like.options().dtype(at::kByte));
}

}  // namespace cuda
}  // namespace livip3d
