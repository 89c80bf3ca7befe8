// dynamic_voxelize on the GPU: one thread per point (grid-stride), the cell math of the CPU kernel
// (VoxelGrid::write_zyx), so both give the same bits (docs/design.md §3.1). No host synchronization.
#include <ATen/Dispatch.h>
#include <ATen/OpMathType.h>
#include <ATen/cuda/CUDAContext.h>
#include <c10/cuda/CUDAGuard.h>
#include <torch/library.h>

#include "../common/pillar_math.h"
#include "../dynamic_voxelize.h"
#include "cuda_helpers.cuh"

namespace livip3d {
namespace cuda {
namespace {

template <typename scalar_t>
__global__ void dynamic_voxelize_kernel(const scalar_t* __restrict__ points, int64_t n, int64_t row_stride,
                                        int64_t channel_stride, VoxelGrid<at::opmath_type<scalar_t>> grid,
                                        int32_t* __restrict__ coors) {
  using acc_t = at::opmath_type<scalar_t>;
  LIVIP3D_KERNEL_LOOP(i, n) {
    const scalar_t* q = points + i * row_stride;
    grid.write_zyx(static_cast<acc_t>(q[0]), static_cast<acc_t>(q[channel_stride]),
                   static_cast<acc_t>(q[2 * channel_stride]), coors + 3 * i);
  }
}

at::Tensor dynamic_voxelize_cuda(const at::Tensor& points, at::ArrayRef<double> voxel_size,
                                 at::ArrayRef<double> point_cloud_range) {
  TORCH_CHECK_VALUE(points.is_cuda(), "points must be a CUDA tensor here, got ", points.device());
  const GridSpec spec = check_dynamic_voxelize(points, voxel_size, point_cloud_range);
  const c10::cuda::CUDAGuard guard(points.device());
  const int64_t n = points.size(0);
  at::Tensor coors = at::empty({n, 3}, points.options().dtype(at::kInt));
  if (n == 0) return coors;
  cudaStream_t stream = at::cuda::getCurrentCUDAStream();
  // Read through the strides: only x, y, z of each row are needed, so a view is never copied.
  AT_DISPATCH_FLOATING_TYPES_AND2(at::kHalf, at::kBFloat16, points.scalar_type(), "dynamic_voxelize_cuda", [&] {
    dynamic_voxelize_kernel<scalar_t><<<blocks_for(n), kThreads, 0, stream>>>(
        points.const_data_ptr<scalar_t>(), n, points.stride(0), points.stride(1),
        spec.as<at::opmath_type<scalar_t>>(), coors.mutable_data_ptr<int32_t>());
    C10_CUDA_KERNEL_LAUNCH_CHECK();
  });
  return coors;
}

}  // namespace
}  // namespace cuda

TORCH_LIBRARY_IMPL(livip3d, CUDA, m) { m.impl("dynamic_voxelize", &cuda::dynamic_voxelize_cuda); }

}  // namespace livip3d
