// pillar_encode on the GPU: the first-come order of voxel_assign.cuh, then one warp per voxel
// decorates its points into shared memory and reduces them through the folded PFN (folded_pfn.cuh),
// then the canvas is gathered cell by cell. No host synchronization.
#include <ATen/Dispatch.h>
#include <ATen/OpMathType.h>
#include <ATen/cuda/CUDAContext.h>
#include <c10/cuda/CUDAGuard.h>
#include <torch/library.h>

#include "../common/pillar_math.h"
#include "../pillar_encode.h"
#include "canvas_gather.cuh"
#include "folded_pfn.cuh"
#include "cuda_helpers.cuh"
#include "voxel_assign.cuh"

namespace livip3d {
namespace cuda {
namespace {

struct PfnShape {
  int channels, width, out_channels, max_points;
  int64_t nx, num_cells;
};

template <typename scalar_t>
__global__ void __launch_bounds__(kPfnWarpsPerBlock * 32)
    encode_pillars(const scalar_t* __restrict__ points, const uint32_t* __restrict__ sorted_rows,
                   const int32_t* __restrict__ sorted_index, int64_t n, const int32_t* __restrict__ row_start,
                   const int32_t* __restrict__ row_key,
                   const int32_t* __restrict__ total_rows, VoxelGrid<at::opmath_type<scalar_t>> grid,
                   Decorations<at::opmath_type<scalar_t>> extra, PfnShape shape,
                   const scalar_t* __restrict__ weight, const scalar_t* __restrict__ bias,
                   scalar_t* __restrict__ pillars) {
  using acc_t = at::opmath_type<scalar_t>;
  acc_t *w, *b;
  acc_t* features = stage_pfn<scalar_t, acc_t>(weight, bias, shape.out_channels, shape.width, shape.max_points, w, b);
  const int warp = threadIdx.x / 32, lane = threadIdx.x % 32;
  const int64_t used = *total_rows;
  for (int64_t r = blockIdx.x * static_cast<int64_t>(kPfnWarpsPerBlock) + warp; r < used;
       r += static_cast<int64_t>(gridDim.x) * kPfnWarpsPerBlock) {
    const int32_t start = row_start[r];
    const int count = voxel_slots_warp(sorted_rows, n, start, shape.max_points, lane);
    const int64_t cell = static_cast<uint32_t>(row_key[r]) % shape.num_cells;  // one z cell: y * nx + x
    pfn_voxel_warp<scalar_t, acc_t>(
        [&](int k) { return points + static_cast<int64_t>(sorted_index[start + k]) * shape.channels; }, count,
        shape.channels, shape.width, shape.max_points, grid.centre(0, cell % shape.nx), grid.centre(1, cell / shape.nx),
        extra.centre(0) /* a pillar grid: every voxel is in z cell 0 */, extra, w, b, shape.out_channels, features,
        pillars + r * shape.out_channels);
  }
}

at::Tensor pillar_encode_cuda(const at::Tensor& points_in, c10::SymIntArrayRef sample_sizes,
                              at::ArrayRef<double> voxel_size, at::ArrayRef<double> point_cloud_range,
                              int64_t max_points, int64_t max_voxels, const at::Tensor& weight_in,
                              const at::Tensor& bias_in, bool with_center_z, bool with_distance) {
  const auto problem = check_pillar_encode(points_in, sample_sizes, voxel_size, point_cloud_range, max_points,
                                           max_voxels, weight_in, bias_in, with_center_z,
                                           with_distance);  // names a device mismatch first
  TORCH_CHECK_VALUE(points_in.is_cuda(), "points must be a CUDA tensor here, got ", points_in.device());
  const c10::cuda::CUDAGuard guard(points_in.device());
  const at::Tensor points = points_in.contiguous();
  const at::Tensor weight = weight_in.contiguous();
  const at::Tensor bias = bias_in.contiguous();
  const int64_t nx = problem.grid.dims[0], ny = problem.grid.dims[1];
  const int64_t out_channels = weight.size(0), rows = problem.capacity();
  at::Tensor canvas = at::empty({problem.num_samples(), out_channels, ny, nx}, points.options());
  if (canvas.numel() == 0) return canvas;
  cudaStream_t stream = at::cuda::getCurrentCUDAStream();
  const auto i32 = points.options().dtype(at::kInt);

  at::Tensor cell_rows = at::empty({problem.num_samples(), ny, nx}, i32);
  C10_CUDA_CHECK(cudaMemsetAsync(cell_rows.data_ptr(), 0xFF, cell_rows.nbytes(), stream));  // -1: empty
  const VoxelOrder order = order_voxels(points, problem, &cell_rows);

  at::Tensor pillars = at::empty({rows, out_channels}, points.options());
  const PfnShape shape{static_cast<int>(points.size(1)),
                       static_cast<int>(decorated_width(points.size(1), with_center_z, with_distance)),
                       static_cast<int>(out_channels), static_cast<int>(max_points), nx, problem.grid.num_cells()};
  AT_DISPATCH_FLOATING_TYPES_AND2(at::kHalf, at::kBFloat16, points.scalar_type(), "pillar_encode_cuda", [&] {
    using acc_t = at::opmath_type<scalar_t>;
    // from the int64 sizes, before the int fields of `shape` are trusted (the 48 KiB bound keeps them small)
    const size_t shared = pfn_shared_bytes<acc_t>(
        "pillar_encode", out_channels, decorated_width(points.size(1), with_center_z, with_distance), max_points);
    if (points.size(0) > 0) {
      const unsigned int blocks = blocks_for(rows, kPfnWarpsPerBlock);
      encode_pillars<scalar_t><<<blocks, kPfnWarpsPerBlock * 32, shared, stream>>>(
          points.const_data_ptr<scalar_t>(),
          reinterpret_cast<const uint32_t*>(order.sorted_rows.const_data_ptr<int32_t>()),
          order.sorted_index.const_data_ptr<int32_t>(), points.size(0), order.row_start.const_data_ptr<int32_t>(),
          order.row_key.const_data_ptr<int32_t>(),
          order.sample_rows.const_data_ptr<int32_t>() + problem.num_samples(),
          problem.grid.as<acc_t>(), make_decorations<acc_t>(problem.grid, with_center_z, with_distance), shape,
          weight.const_data_ptr<scalar_t>(), bias.const_data_ptr<scalar_t>(),
          pillars.mutable_data_ptr<scalar_t>());
      C10_CUDA_KERNEL_LAUNCH_CHECK();
    }
  });
  launch_gather_canvas(pillars, cell_rows, canvas);
  return canvas;
}

}  // namespace
}  // namespace cuda

TORCH_LIBRARY_IMPL(livip3d, CUDA, m) { m.impl("pillar_encode", &cuda::pillar_encode_cuda); }

}  // namespace livip3d
