// hard_voxelize on the CPU: one sequential first-come pass over the points (cell indices and the
// copy into voxels run in parallel around it).
#include <ATen/ops/empty.h>
#include <torch/library.h>

#include <new>
#include <stdexcept>

#include "voxel_assign.h"

namespace livip3d {
namespace {

// Copies one point's `channels` values. A loop of a fixed, small count compiles to a few moves;
// std::copy of a run-time count is a memmove call per point (~7 % of hard_voxelize's CPU time).
template <typename scalar_t>
inline void copy_point(const scalar_t* src, scalar_t* dst, int64_t channels) {
  switch (channels) {
    case 4:
      for (int c = 0; c < 4; ++c) dst[c] = src[c];
      return;
    case 5:
      for (int c = 0; c < 5; ++c) dst[c] = src[c];
      return;
    default:
      std::copy(src, src + channels, dst);
  }
}

// Fills voxels (rows, max_points, C), coors and num_points for `rows` rows (>= a.num_rows; the
// rest is padding).
void fill_outputs(const at::Tensor& points, const cpu::VoxelAssignment& a, const VoxelizeProblem& problem,
                  at::Tensor& voxels, at::Tensor& coors, at::Tensor& num_points) {
  const int64_t channels = points.size(1);
  const int64_t max_points = problem.max_points;
  const int64_t rows = voxels.size(0);
  AT_DISPATCH_FLOATING_TYPES_AND2(at::kHalf, at::kBFloat16, points.scalar_type(), "hard_voxelize_cpu", [&] {
    const scalar_t* p = points.const_data_ptr<scalar_t>();
    scalar_t* v = voxels.mutable_data_ptr<scalar_t>();
    // Every row is written once, its empty slots and the padding rows zeroed here rather than by
    // a separate pass over the whole tensor.
    at::parallel_for(0, rows, 256, [&](int64_t begin, int64_t end) {
      for (int64_t r = begin; r < end; ++r) {
        const int64_t count = r < a.num_rows ? a.row_count[r] : 0;
        scalar_t* dst = v + r * max_points * channels;
        for (int64_t s = 0; s < count; ++s) {
          const scalar_t* src = p + static_cast<int64_t>(a.slot_point[r * max_points + s]) * channels;
          copy_point(src, dst + s * channels, channels);
        }
        std::fill(dst + count * channels, dst + max_points * channels, scalar_t(0));
      }
    });
  });
  int32_t* n = num_points.mutable_data_ptr<int32_t>();
  for (int64_t r = 0; r < rows; ++r) n[r] = r < a.num_rows ? a.row_count[r] : 0;
  cpu::write_coors(a, problem.grid, problem.batched, coors.mutable_data_ptr<int32_t>(), rows);
}

// voxels, coors, num_points and num_voxels, in the voxel count's rows or (fixed_size) the capacity.
std::tuple<at::Tensor, at::Tensor, at::Tensor, at::Tensor> voxelize(
    const at::Tensor& points_in, c10::SymIntArrayRef sample_sizes, at::ArrayRef<double> voxel_size,
    at::ArrayRef<double> point_cloud_range, int64_t max_points, int64_t max_voxels, bool fixed_size) {
  const auto problem =
      check_hard_voxelize(points_in, sample_sizes, voxel_size, point_cloud_range, max_points, max_voxels);
  const at::Tensor points = points_in.contiguous();
  cpu::VoxelAssignment a;
  try {
    a = cpu::assign_voxels(points, problem);
  } catch (const std::bad_alloc&) {
    TORCH_CHECK(false, "hard_voxelize: out of memory for the voxel table of up to ",
                std::min<int64_t>(problem.capacity(), points.size(0)), " voxels x max_points = ", max_points,
                " slots");
  } catch (const std::length_error&) {
    TORCH_CHECK(false, "hard_voxelize: the voxel table of up to ",
                std::min<int64_t>(problem.capacity(), points.size(0)), " voxels x max_points = ", max_points,
                " slots is too large");
  }
  const int64_t rows = fixed_size ? problem.capacity() : a.num_rows;
  const auto i32 = points.options().dtype(at::kInt);
  at::Tensor voxels = at::empty({rows, max_points, points.size(1)}, points.options());
  at::Tensor coors = at::empty({rows, problem.coor_columns()}, i32), num_points = at::empty({rows}, i32);
  fill_outputs(points, a, problem, voxels, coors, num_points);
  at::Tensor num_voxels = at::empty({problem.num_samples()}, i32);
  std::copy(a.sample_voxels.begin(), a.sample_voxels.end(), num_voxels.mutable_data_ptr<int32_t>());
  return {voxels, coors, num_points, num_voxels};
}

std::tuple<at::Tensor, at::Tensor, at::Tensor> hard_voxelize_cpu(
    const at::Tensor& points, c10::SymIntArrayRef sample_sizes, at::ArrayRef<double> voxel_size,
    at::ArrayRef<double> point_cloud_range, int64_t max_points, int64_t max_voxels) {
  auto [voxels, coors, num_points, num_voxels] =
      voxelize(points, sample_sizes, voxel_size, point_cloud_range, max_points, max_voxels, false);
  return {voxels, coors, num_points};
}

std::tuple<at::Tensor, at::Tensor, at::Tensor, at::Tensor> hard_voxelize_static_cpu(
    const at::Tensor& points, c10::SymIntArrayRef sample_sizes, at::ArrayRef<double> voxel_size,
    at::ArrayRef<double> point_cloud_range, int64_t max_points, int64_t max_voxels) {
  return voxelize(points, sample_sizes, voxel_size, point_cloud_range, max_points, max_voxels, true);
}

}  // namespace

TORCH_LIBRARY_IMPL(livip3d, CPU, m) {
  m.impl("hard_voxelize", &hard_voxelize_cpu);
  m.impl("hard_voxelize_static", &hard_voxelize_static_cpu);
}

}  // namespace livip3d
