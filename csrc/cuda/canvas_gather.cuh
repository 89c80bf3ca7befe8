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

// The same for float canvases whose plane is a multiple of 4: a thread owns 4 neighbouring cells
// and writes float4s, a quarter of the store instructions (the canvas write is the op's floor).
static __global__ void gather_canvas_float4(const float* __restrict__ rows_features, const int4* __restrict__ cell_rows,
                                            int64_t batch_size, int64_t channels, int64_t plane,
                                            float* __restrict__ canvas) {
  const int64_t quads = plane / 4;
  LIVIP3D_KERNEL_LOOP(quad, batch_size * quads) {
    const int64_t b = quad / quads, yx = (quad - b * quads) * 4;
    const int4 rows = cell_rows[quad];
    const float* src[4] = {rows.x < 0 ? nullptr : rows_features + static_cast<int64_t>(rows.x) * channels,
                           rows.y < 0 ? nullptr : rows_features + static_cast<int64_t>(rows.y) * channels,
                           rows.z < 0 ? nullptr : rows_features + static_cast<int64_t>(rows.z) * channels,
                           rows.w < 0 ? nullptr : rows_features + static_cast<int64_t>(rows.w) * channels};
    float4* dst = reinterpret_cast<float4*>(canvas + b * channels * plane + yx);
    const int64_t step = plane / 4;
    if (src[0] == nullptr && src[1] == nullptr && src[2] == nullptr && src[3] == nullptr) {
      for (int64_t f = 0; f < channels; ++f) dst[f * step] = make_float4(0.f, 0.f, 0.f, 0.f);
    } else {
      for (int64_t f = 0; f < channels; ++f) {
        dst[f * step] = make_float4(src[0] ? src[0][f] : 0.f, src[1] ? src[1][f] : 0.f, src[2] ? src[2][f] : 0.f,
                                    src[3] ? src[3][f] : 0.f);
      }
    }
  }
}

// canvas (B, F, ny, nx) from rows_features (R, F) and cell_rows (B, ny, nx), -1 for empty cells.
inline void launch_gather_canvas(const at::Tensor& rows_features, const at::Tensor& cell_rows, at::Tensor& canvas) {
  const int64_t batch_size = canvas.size(0), channels = canvas.size(1), plane = canvas.size(2) * canvas.size(3);
  if (canvas.numel() == 0) return;
  cudaStream_t stream = at::cuda::getCurrentCUDAStream();
  if (canvas.scalar_type() == at::kFloat && plane % 4 == 0) {
    gather_canvas_float4<<<blocks_for(batch_size * plane / 4), kThreads, 0, stream>>>(
        rows_features.const_data_ptr<float>(), reinterpret_cast<const int4*>(cell_rows.const_data_ptr<int32_t>()),
        batch_size, channels, plane, canvas.mutable_data_ptr<float>());
    C10_CUDA_KERNEL_LAUNCH_CHECK();
    return;
  }
  AT_DISPATCH_FLOATING_TYPES_AND2(at::kHalf, at::kBFloat16, canvas.scalar_type(), "gather_canvas", [&] {
    gather_canvas<scalar_t><<<blocks_for(batch_size * plane), kThreads, 0, stream>>>(
        rows_features.const_data_ptr<scalar_t>(), cell_rows.const_data_ptr<int32_t>(), batch_size, channels,
        plane, canvas.mutable_data_ptr<scalar_t>());
    C10_CUDA_KERNEL_LAUNCH_CHECK();
  });
}

}  // namespace cuda
}  // namespace livip3d
