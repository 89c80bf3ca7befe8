// hard_voxelize on the GPU: the first-come order of voxel_assign.cuh, then one thread per slot
// copies its point (or zeros) into the voxel tensor.
#include <ATen/Dispatch.h>
#include <ATen/cuda/CUDAContext.h>
#include <c10/cuda/CUDAGuard.h>
#include <torch/library.h>

#include "cuda_helpers.cuh"
#include "voxel_assign.cuh"

namespace livip3d {
namespace cuda {
namespace {

struct RowLayout {
  int64_t nx, ny, num_cells;
  int32_t max_points;
  bool batched;
};

// Writes the (b,) z, y, x of a key.
__device__ inline void write_coor(uint32_t key, const RowLayout& layout, int32_t* out) {
  const int64_t cell = key % layout.num_cells;
  if (layout.batched) *out++ = static_cast<int32_t>(key / layout.num_cells);
  out[0] = static_cast<int32_t>(cell / (layout.nx * layout.ny));
  out[1] = static_cast<int32_t>(cell / layout.nx % layout.ny);
  out[2] = static_cast<int32_t>(cell % layout.nx);
}

template <typename scalar_t>
__global__ void gather_voxels(const scalar_t* __restrict__ points, int channels,
                              const uint32_t* __restrict__ sorted_rows, const int32_t* __restrict__ sorted_index,
                              int64_t n, const int32_t* __restrict__ row_start, const int32_t* __restrict__ row_key,
                              const int32_t* __restrict__ total_rows, int64_t rows, bool pad, RowLayout layout,
                              scalar_t* __restrict__ voxels, int32_t* __restrict__ coors,
                              int32_t* __restrict__ num_points) {
  const int columns = layout.batched ? 4 : 3;
  const int64_t used = *total_rows;
  LIVIP3D_KERNEL_LOOP(t, rows * layout.max_points) {
    const int64_t r = t / layout.max_points;
    const int s = static_cast<int>(t - r * layout.max_points);
    scalar_t* dst = voxels + t * channels;
    if (r >= used) {
      if (!pad) continue;  // rows the caller cuts off
      for (int c = 0; c < channels; ++c) dst[c] = scalar_t(0);  // padding row of the static variant
      if (s == 0) {
        for (int c = 0; c < columns; ++c) coors[r * columns + c] = kPaddingCoor;
        num_points[r] = 0;
      }
      continue;
    }
    const int64_t start = row_start[r];
    const bool held = start + s < n && sorted_rows[start + s] == static_cast<uint32_t>(r);
    if (held) {
      const scalar_t* src = points + static_cast<int64_t>(sorted_index[start + s]) * channels;
      for (int c = 0; c < channels; ++c) dst[c] = src[c];
      const bool last = s + 1 == layout.max_points || start + s + 1 >= n ||
                        sorted_rows[start + s + 1] != static_cast<uint32_t>(r);
      if (last) num_points[r] = s + 1;
    } else {
      for (int c = 0; c < channels; ++c) dst[c] = scalar_t(0);
    }
    if (s == 0) write_coor(static_cast<uint32_t>(row_key[r]), layout, coors + r * columns);
  }
}

struct Outputs {
  at::Tensor voxels, coors, num_points;
};

// The first-come order's rows into outputs of capacity rows; rows past the voxel count are padding
// (pad) or left unwritten.
Outputs write_voxels(const at::Tensor& points, const VoxelizeProblem& problem, const VoxelOrder& order, bool pad) {
  const int64_t rows = problem.capacity();
  const auto i32 = points.options().dtype(at::kInt);
  Outputs out{at::empty({rows, problem.max_points, points.size(1)}, points.options()),
              at::empty({rows, problem.coor_columns()}, i32), at::empty({rows}, i32)};
  if (rows == 0) return out;
  const RowLayout layout{problem.grid.dims[0], problem.grid.dims[1], problem.grid.num_cells(),
                         static_cast<int32_t>(problem.max_points), problem.batched};
  cudaStream_t stream = at::cuda::getCurrentCUDAStream();
  AT_DISPATCH_FLOATING_TYPES_AND2(at::kHalf, at::kBFloat16, points.scalar_type(), "hard_voxelize_cuda", [&] {
    gather_voxels<scalar_t><<<blocks_for(rows * problem.max_points), kThreads, 0, stream>>>(
        points.const_data_ptr<scalar_t>(), static_cast<int>(points.size(1)),
        reinterpret_cast<const uint32_t*>(order.sorted_rows.const_data_ptr<int32_t>()),
        order.sorted_index.const_data_ptr<int32_t>(), points.size(0), order.row_start.const_data_ptr<int32_t>(),
        order.row_key.const_data_ptr<int32_t>(), order.sample_rows.const_data_ptr<int32_t>() + problem.num_samples(),
        rows, pad, layout, out.voxels.mutable_data_ptr<scalar_t>(), out.coors.mutable_data_ptr<int32_t>(),
        out.num_points.mutable_data_ptr<int32_t>());
    C10_CUDA_KERNEL_LAUNCH_CHECK();
  });
  return out;
}

// voxels, coors, num_points and num_voxels. fixed_size: in the capacity's rows, padded, no host
// synchronization. Otherwise in the voxel count's rows: the count's copy to the host is queued as
// soon as it is known, the host waits for it once every kernel is queued (the GPU never waits for
// the host, and the host's round trip overlaps the sort and the gather), and the outputs are cut to
// it, copied into compact tensors when they would keep more than twice the memory they need.
std::tuple<at::Tensor, at::Tensor, at::Tensor, at::Tensor> voxelize(
    const at::Tensor& points_in, c10::SymIntArrayRef sample_sizes, at::ArrayRef<double> voxel_size,
    at::ArrayRef<double> point_cloud_range, int64_t max_points, int64_t max_voxels, bool fixed_size) {
  TORCH_CHECK_VALUE(points_in.is_cuda(), "points must be a CUDA tensor here, got ", points_in.device());
  const auto problem =
      check_hard_voxelize(points_in, sample_sizes, voxel_size, point_cloud_range, max_points, max_voxels);
  const c10::cuda::CUDAGuard guard(points_in.device());
  const at::Tensor points = points_in.contiguous();
  RowCountReadback count;
  const VoxelOrder order = order_voxels(points, problem, nullptr, fixed_size ? nullptr : &count);
  Outputs out = write_voxels(points, problem, order, fixed_size);
  if (!fixed_size) {
    const int64_t rows = count.wait();
    const bool compact = 2 * rows < problem.capacity();
    for (at::Tensor* t : {&out.voxels, &out.coors, &out.num_points}) {
      *t = t->narrow(0, 0, rows);
      if (compact) *t = t->clone();
    }
  }
  return {out.voxels, out.coors, out.num_points, order.num_voxels};
}

std::tuple<at::Tensor, at::Tensor, at::Tensor> hard_voxelize_cuda(
    const at::Tensor& points, c10::SymIntArrayRef sample_sizes, at::ArrayRef<double> voxel_size,
    at::ArrayRef<double> point_cloud_range, int64_t max_points, int64_t max_voxels) {
  auto [voxels, coors, num_points, num_voxels] =
      voxelize(points, sample_sizes, voxel_size, point_cloud_range, max_points, max_voxels, false);
  return {voxels, coors, num_points};
}

std::tuple<at::Tensor, at::Tensor, at::Tensor, at::Tensor> hard_voxelize_static_cuda(
    const at::Tensor& points, c10::SymIntArrayRef sample_sizes, at::ArrayRef<double> voxel_size,
    at::ArrayRef<double> point_cloud_range, int64_t max_points, int64_t max_voxels) {
  return voxelize(points, sample_sizes, voxel_size, point_cloud_range, max_points, max_voxels, true);
}

}  // namespace
}  // namespace cuda

TORCH_LIBRARY_IMPL(livip3d, CUDA, m) {
  m.impl("hard_voxelize", &cuda::hard_voxelize_cuda);
  m.impl("hard_voxelize_static", &cuda::hard_voxelize_static_cuda);
}

}  // namespace livip3d
