// pillar_scatter on the GPU: each cell takes the largest row index that claims it (atomicMax, so
// the later row wins as on the CPU), then the canvas is gathered cell by cell.
#include <ATen/Dispatch.h>
#include <ATen/cuda/CUDAContext.h>
#include <c10/cuda/CUDAGuard.h>
#include <torch/library.h>

#include "../pillar_scatter.h"
#include "canvas_gather.cuh"
#include "cuda_helpers.cuh"

namespace livip3d {
namespace cuda {
namespace {

__global__ void claim_cells(const int32_t* __restrict__ coors, int columns, int64_t rows, int64_t batch_size,
                            int64_t ny, int64_t nx, int32_t* __restrict__ cell_rows) {
  LIVIP3D_KERNEL_LOOP(r, rows) {
    const int64_t cell = canvas_cell(coors + r * columns, columns, batch_size, ny, nx);
    if (cell >= 0) atomicMax(cell_rows + cell, static_cast<int32_t>(r));
  }
}

template <typename scalar_t>
__global__ void gather_rows(const scalar_t* __restrict__ grad_canvas, const int32_t* __restrict__ coors, int columns,
                            const int32_t* __restrict__ cell_rows, int64_t rows, int64_t channels,
                            int64_t batch_size, int64_t ny, int64_t nx, scalar_t* __restrict__ grad) {
  const int64_t plane = ny * nx;
  LIVIP3D_KERNEL_LOOP(t, rows * channels) {
    const int64_t r = t / channels, f = t - r * channels;
    const int64_t cell = canvas_cell(coors + r * columns, columns, batch_size, ny, nx);
    const bool owner = cell >= 0 && cell_rows[cell] == r;
    grad[t] = owner ? grad_canvas[((cell / plane) * channels + f) * plane + cell % plane] : scalar_t(0);
  }
}

void check_cuda(const at::Tensor& t, const char* name) {
  TORCH_CHECK_VALUE(t.is_cuda(), name, " must be a CUDA tensor here, got ", t.device());
}

std::tuple<at::Tensor, at::Tensor> pillar_scatter_cuda(const at::Tensor& features_in, const at::Tensor& coors_in,
                                                       int64_t ny, int64_t nx, int64_t batch_size) {
  check_pillar_scatter(features_in, coors_in, ny, nx, batch_size);
  check_cuda(features_in, "pillar_features");
  const c10::cuda::CUDAGuard guard(features_in.device());
  const at::Tensor features = features_in.contiguous();
  const at::Tensor coors = coors_in.contiguous();
  cudaStream_t stream = at::cuda::getCurrentCUDAStream();
  at::Tensor cell_rows = at::empty({batch_size, ny, nx}, coors.options());
  C10_CUDA_CHECK(cudaMemsetAsync(cell_rows.data_ptr(), 0xFF, cell_rows.nbytes(), stream));  // -1
  const int64_t rows = features.size(0);
  if (rows > 0) {
    claim_cells<<<blocks_for(rows), kThreads, 0, stream>>>(coors.const_data_ptr<int32_t>(),
                                                           static_cast<int>(coors.size(1)), rows, batch_size, ny,
                                                           nx, cell_rows.mutable_data_ptr<int32_t>());
    C10_CUDA_KERNEL_LAUNCH_CHECK();
  }
  at::Tensor canvas = at::empty({batch_size, features.size(1), ny, nx}, features.options());
  launch_gather_canvas(features, cell_rows, canvas);
  return {canvas, cell_rows};
}

at::Tensor pillar_scatter_backward_cuda(const at::Tensor& grad_in, const at::Tensor& coors_in,
                                        const at::Tensor& cell_rows_in, int64_t num_pillars) {
  check_pillar_scatter_backward(grad_in, coors_in, cell_rows_in, num_pillars);
  check_cuda(grad_in, "grad_canvas");
  const c10::cuda::CUDAGuard guard(grad_in.device());
  const at::Tensor grad = grad_in.contiguous();
  const at::Tensor coors = coors_in.contiguous();
  const at::Tensor cell_rows = cell_rows_in.contiguous();
  const int64_t channels = grad.size(1);
  at::Tensor out = at::empty({num_pillars, channels}, grad.options());
  if (out.numel() == 0) return out;
  cudaStream_t stream = at::cuda::getCurrentCUDAStream();
  AT_DISPATCH_FLOATING_TYPES_AND2(at::kHalf, at::kBFloat16, grad.scalar_type(), "pillar_scatter_backward_cuda", [&] {
    gather_rows<scalar_t><<<blocks_for(num_pillars * channels), kThreads, 0, stream>>>(
        grad.const_data_ptr<scalar_t>(), coors.const_data_ptr<int32_t>(), static_cast<int>(coors.size(1)),
        cell_rows.const_data_ptr<int32_t>(), num_pillars, channels, grad.size(0), grad.size(2), grad.size(3),
        out.mutable_data_ptr<scalar_t>());
    C10_CUDA_KERNEL_LAUNCH_CHECK();
  });
  return out;
}

}  // namespace
}  // namespace cuda

TORCH_LIBRARY_IMPL(livip3d, CUDA, m) {
  m.impl("pillar_scatter", &cuda::pillar_scatter_cuda);
  m.impl("_pillar_scatter_backward", &cuda::pillar_scatter_backward_cuda);
}

}  // namespace livip3d
