// Fills a (B, F, ny, nx) canvas from per-cell rows: each thread owns one cell and writes its F
// channels, so stores are coalesced along x and the canvas is written exactly once (no memset).
#pragma once

#include <ATen/ATen.h>

#include "cuda_helpers.cuh"

namespace livip3d {
namespace cuda {

template <typename scalar_t>
__global__ void gather_canvas(const scalar_t* __restrict__ rows_features, const int32_t* __restrict__ cell_rows,
                              int64_t batch_size, int64_t channels, int64_t plane, scalar_t* __restrict__ canvas) {
  LIVIP3D_KERNEL_LOOP(cell, batch_size * plane) {
    const int64_t b = cell / plane, yx = cell - b * plane;
    const int32_t row = cell_rows[cell];
    scalar_t* dst = canvas + b * channels * plane + yx;
    if (row < 0) {
      for (int64_t f = 0; f < channels; ++f) dst[f * plane] = scalar_t(0);
    } else {
      const scalar_t* src = rows_features + static_cast<int64_t>(row) * channels;
      for (int64_t f = 0; f < channels; ++f) dst[f * plane] = src[f];
    }
  }
}

// canvas (B, F, ny, nx) from rows_features (R, F) and cell_rows (B, ny, nx), -1 for empty cells.
inline void launch_gather_canvas(const at::Tensor& rows_features, const at::Tensor& cell_rows, at::Tensor& canvas) {
  const int64_t batch_size = canvas.size(0), channels = canvas.size(1), plane = canvas.size(2) * canvas.size(3);
  if (canvas.numel() == 0) return;
  cudaStream_t stream = at::cuda::getCurrentCUDAStream();
  AT_DISPATCH_FLOATING_TYPES_AND2(at::kHalf, at::kBFloat16, canvas.scalar_type(), "gather_canvas", [&] {
    gather_canvas<scalar_t><<<blocks_for(batch_size * plane), kThreads, 0, stream>>>(
        rows_features.const_data_ptr<scalar_t>(), cell_rows.const_data_ptr<int32_t>(), batch_size, channels,
        plane, canvas.mutable_data_ptr<scalar_t>());
    C10_CUDA_KERNEL_LAUNCH_CHECK();
  });
}

}  // namespace cuda
}  // namespace livip3d
