// The folded Pillar Feature Net layer on the GPU, shared by pillar_encode and pillar_pfn: one warp
// per voxel, weights staged once per block in shared memory, the math of common/pillar_math.h.
#pragma once

#include <ATen/OpMathType.h>
#include <c10/util/Exception.h>

#include "../common/pillar_math.h"
#include "../voxel_grid.h"

namespace livip3d {
namespace cuda {

constexpr int kPfnWarpsPerBlock = 4;

// Shared memory per block: the weights (F x W) and bias (F), then each warp's slots (P x W).
template <typename acc_t>
size_t pfn_shared_bytes(const char* op, int64_t out_channels, int64_t width, int64_t max_points) {
  const size_t bytes = sizeof(acc_t) * (out_channels * (width + 1) +
                                        static_cast<size_t>(kPfnWarpsPerBlock) * max_points * width);
  TORCH_CHECK_VALUE(bytes <= 48 * 1024, op, ": max_points (", max_points, ") x ", width, " features and ",
                    out_channels, " output channels need ", bytes, " bytes of shared memory per block, more than 48 KiB");
  return bytes;
}

// The block's weights and bias into shared memory (acc_t); returns this warp's slot rows.
template <typename scalar_t, typename acc_t>
__device__ inline acc_t* stage_pfn(const scalar_t* __restrict__ weight, const scalar_t* __restrict__ bias,
                                   int out_channels, int width, int max_points, acc_t*& w, acc_t*& b) {
  extern __shared__ unsigned char pfn_shared[];
  w = reinterpret_cast<acc_t*>(pfn_shared);
  b = w + out_channels * width;
  for (int i = threadIdx.x; i < out_channels * width; i += blockDim.x) w[i] = weight[i];
  for (int i = threadIdx.x; i < out_channels; i += blockDim.x) b[i] = bias[i];
  __syncthreads();
  return b + out_channels + (threadIdx.x / 32) * max_points * width;
}

// One voxel of `count` slots through the folded PFN, by one warp: lane k stages slot k's raw
// channels (slot(k) points at them), every lane sums the mean from shared memory in slot order
// (the CPU's bits) and decorates its own rows, then lane o writes output channel o of `out`.
template <typename scalar_t, typename acc_t, typename Slot>
__device__ inline void pfn_voxel_warp(Slot slot, int count, int channels, int width, int max_points, acc_t cx,
                                      acc_t cy, acc_t cz, const Decorations<acc_t>& extra, const acc_t* w,
                                      const acc_t* b, int out_channels, acc_t* features, scalar_t* out) {
  const int lane = threadIdx.x % 32;
  for (int k = lane; k < count; k += 32) {
    const scalar_t* point = slot(k);
    acc_t* row = features + k * width;
    for (int c = 0; c < channels; ++c) row[c] = static_cast<acc_t>(point[c]);
  }
  __syncwarp();
  acc_t mean[3];
  voxel_mean<acc_t>([&](int k) { return features + k * width; }, count, mean);
  for (int k = lane; k < count; k += 32) {
    acc_t* row = features + k * width;  // decorations go after the raw channels they read
    decorate_point<acc_t>(row, channels, mean, cx, cy, extra, cz, [&](int c, acc_t value) { row[c] = value; });
  }
  __syncwarp();
  for (int o = lane; o < out_channels; o += 32) {
    const acc_t* wo = w + o * width;
    out[o] = static_cast<scalar_t>(
        pfn_channel<acc_t>(features, count, width, count < max_points, [&](int f) { return wo[f]; }, b[o]));
  }
  __syncwarp();
}

}  // namespace cuda
}  // namespace livip3d
