// pillar_features on the GPU: one thread per (voxel, slot), the math from common/pillar_math.h.
#include <ATen/Dispatch.h>
#include <ATen/OpMathType.h>
#include <ATen/cuda/CUDAContext.h>
#include <c10/cuda/CUDAGuard.h>
#include <torch/library.h>

#include "../pillar_features.h"
#include "cuda_helpers.cuh"

namespace livip3d {
namespace cuda {
namespace {

template <typename scalar_t>
__global__ void decorate(const scalar_t* __restrict__ voxels, const int32_t* __restrict__ num_points,
                         const int32_t* __restrict__ coors, int64_t rows, int max_points, int channels,
                         int coor_columns, VoxelGrid<at::opmath_type<scalar_t>> grid,
                         Decorations<at::opmath_type<scalar_t>> extra, scalar_t* __restrict__ out) {
  using acc_t = at::opmath_type<scalar_t>;
  const int width = channels + 5 + extra.extra();
  LIVIP3D_KERNEL_LOOP(t, rows * max_points) {
    const int64_t r = t / max_points;
    const int k = static_cast<int>(t - r * max_points);
    const int count = min(max(num_points[r], 0), max_points);
    scalar_t* dst = out + t * width;
    if (k >= count) {
      for (int c = 0; c < width; ++c) dst[c] = scalar_t(0);
      continue;
    }
    const scalar_t* voxel = voxels + r * max_points * channels;
    acc_t mean[3];
    voxel_mean<acc_t>([&](int j) { return voxel + j * channels; }, count, mean);
    const int32_t* coor = coors + r * coor_columns;
    decorate_point<acc_t>(voxel + k * channels, channels, mean, grid.centre(0, coor[coor_columns - 1]),
                          grid.centre(1, coor[coor_columns - 2]), extra, extra.centre(coor[coor_columns - 3]),
                          [&](int c, acc_t value) { dst[c] = static_cast<scalar_t>(value); });
  }
}

at::Tensor pillar_features_cuda(const at::Tensor& voxels_in, const at::Tensor& num_points_in,
                                const at::Tensor& coors_in, at::ArrayRef<double> voxel_size,
                                at::ArrayRef<double> point_cloud_range, bool with_center_z,
                                bool with_distance) {
  const GridSpec spec = check_pillar_features(voxels_in, num_points_in, coors_in, voxel_size, point_cloud_range);
  TORCH_CHECK_VALUE(voxels_in.is_cuda(), "voxels must be a CUDA tensor here, got ", voxels_in.device());
  const c10::cuda::CUDAGuard guard(voxels_in.device());
  const at::Tensor voxels = voxels_in.contiguous();
  const at::Tensor num_points = num_points_in.contiguous();
  const at::Tensor coors = coors_in.contiguous();
  const int64_t rows = voxels.size(0), max_points = voxels.size(1), channels = voxels.size(2);
  at::Tensor out =
      at::empty({rows, max_points, decorated_width(channels, with_center_z, with_distance)}, voxels.options());
  if (out.numel() == 0) return out;
  cudaStream_t stream = at::cuda::getCurrentCUDAStream();
  AT_DISPATCH_FLOATING_TYPES_AND2(at::kHalf, at::kBFloat16, voxels.scalar_type(), "pillar_features_cuda", [&] {
    decorate<scalar_t><<<blocks_for(rows * max_points), kThreads, 0, stream>>>(
        voxels.const_data_ptr<scalar_t>(), num_points.const_data_ptr<int32_t>(), coors.const_data_ptr<int32_t>(),
        rows, static_cast<int>(max_points), static_cast<int>(channels), static_cast<int>(coors.size(1)),
        spec.as<at::opmath_type<scalar_t>>(),
        make_decorations<at::opmath_type<scalar_t>>(spec, with_center_z, with_distance), out.mutable_data_ptr<scalar_t>());
    C10_CUDA_KERNEL_LAUNCH_CHECK();
  });
  return out;
}

}  // namespace
}  // namespace cuda

TORCH_LIBRARY_IMPL(livip3d, CUDA, m) { m.impl("pillar_features", &cuda::pillar_features_cuda); }

}  // namespace livip3d
