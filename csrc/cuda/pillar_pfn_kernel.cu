// pillar_pfn on the GPU: one warp per voxel decorates its slots into shared memory and reduces them
// through the folded PFN (folded_pfn.cuh), as pillar_encode does after its voxelization. No host
// synchronization.
#include <ATen/Dispatch.h>
#include <ATen/OpMathType.h>
#include <ATen/cuda/CUDAContext.h>
#include <c10/cuda/CUDAGuard.h>
#include <torch/library.h>

#include <algorithm>

#include "../pillar_pfn.h"
#include "cuda_helpers.cuh"
#include "folded_pfn.cuh"

namespace livip3d {
namespace cuda {
namespace {

struct VoxelPfnShape {
  int channels, width, out_channels, max_points, coor_columns;
  int64_t rows;
};

template <typename scalar_t>
__global__ void __launch_bounds__(kPfnWarpsPerBlock * 32)
    voxel_pfn(const scalar_t* __restrict__ voxels, const int32_t* __restrict__ num_points,
              const int32_t* __restrict__ coors, VoxelGrid<at::opmath_type<scalar_t>> grid,
              Decorations<at::opmath_type<scalar_t>> extra, VoxelPfnShape shape, const scalar_t* __restrict__ weight,
              const scalar_t* __restrict__ bias, scalar_t* __restrict__ out) {
  using acc_t = at::opmath_type<scalar_t>;
  acc_t *w, *b;
  acc_t* features = stage_pfn<scalar_t, acc_t>(weight, bias, shape.out_channels, shape.width, shape.max_points, w, b);
  const int warp = threadIdx.x / 32;
  for (int64_t r = blockIdx.x * static_cast<int64_t>(kPfnWarpsPerBlock) + warp; r < shape.rows;
       r += static_cast<int64_t>(gridDim.x) * kPfnWarpsPerBlock) {
    const scalar_t* voxel = voxels + r * shape.max_points * shape.channels;
    const int count = min(max(num_points[r], 0), shape.max_points);
    const int32_t* coor = coors + r * shape.coor_columns;  // (.., z, y, x)
    pfn_voxel_warp<scalar_t, acc_t>([&](int k) { return voxel + k * shape.channels; }, count, shape.channels,
                                    shape.width, shape.max_points, grid.centre(0, coor[shape.coor_columns - 1]),
                                    grid.centre(1, coor[shape.coor_columns - 2]),
                                    extra.centre(coor[shape.coor_columns - 3]), extra, w, b, shape.out_channels,
                                    features, out + r * shape.out_channels);
  }
}

at::Tensor pillar_pfn_cuda(const at::Tensor& voxels_in, const at::Tensor& num_points_in, const at::Tensor& coors_in,
                           at::ArrayRef<double> voxel_size, at::ArrayRef<double> point_cloud_range,
                           const at::Tensor& weight_in, const at::Tensor& bias_in, bool with_center_z,
                           bool with_distance) {
  const GridSpec spec = check_pillar_pfn(voxels_in, num_points_in, coors_in, voxel_size, point_cloud_range,
                                         weight_in, bias_in, with_center_z, with_distance);
  TORCH_CHECK_VALUE(voxels_in.is_cuda(), "voxels must be a CUDA tensor here, got ", voxels_in.device());
  const c10::cuda::CUDAGuard guard(voxels_in.device());
  const at::Tensor voxels = voxels_in.contiguous();
  const at::Tensor num_points = num_points_in.contiguous();
  const at::Tensor coors = coors_in.contiguous();
  const at::Tensor weight = weight_in.contiguous();
  const at::Tensor bias = bias_in.contiguous();
  const VoxelPfnShape shape{static_cast<int>(voxels.size(2)),
                            static_cast<int>(decorated_width(voxels.size(2), with_center_z, with_distance)),
                            static_cast<int>(weight.size(0)), static_cast<int>(voxels.size(1)),
                            static_cast<int>(coors.size(1)), voxels.size(0)};
  at::Tensor out = at::empty({shape.rows, shape.out_channels}, voxels.options());
  if (out.numel() == 0) return out;
  cudaStream_t stream = at::cuda::getCurrentCUDAStream();
  AT_DISPATCH_FLOATING_TYPES_AND2(at::kHalf, at::kBFloat16, voxels.scalar_type(), "pillar_pfn_cuda", [&] {
    using acc_t = at::opmath_type<scalar_t>;
    // from the int64 sizes, before the int fields of `shape` are trusted (the 48 KiB bound keeps them small)
    const size_t shared = pfn_shared_bytes<acc_t>(
        "pillar_pfn", weight.size(0), decorated_width(voxels.size(2), with_center_z, with_distance), voxels.size(1));
    voxel_pfn<scalar_t><<<blocks_for(shape.rows, kPfnWarpsPerBlock), kPfnWarpsPerBlock * 32, shared, stream>>>(
        voxels.const_data_ptr<scalar_t>(), num_points.const_data_ptr<int32_t>(), coors.const_data_ptr<int32_t>(),
        spec.as<acc_t>(), make_decorations<acc_t>(spec, with_center_z, with_distance), shape,
        weight.const_data_ptr<scalar_t>(), bias.const_data_ptr<scalar_t>(), out.mutable_data_ptr<scalar_t>());
    C10_CUDA_KERNEL_LAUNCH_CHECK();
  });
  return out;
}

}  // namespace
}  // namespace cuda

TORCH_LIBRARY_IMPL(livip3d, CUDA, m) { m.impl("pillar_pfn", &cuda::pillar_pfn_cuda); }

}  // namespace livip3d
