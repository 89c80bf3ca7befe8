// Schemas of hard_voxelize and hard_voxelize_static, and the argument checks both backends share.
#include "hard_voxelize.h"

#include "checks.h"

#include <torch/library.h>

#include <limits>

namespace livip3d {

VoxelizeProblem check_hard_voxelize(const at::Tensor& points, c10::SymIntArrayRef sample_sizes,
                                    at::ArrayRef<double> voxel_size,
                                    at::ArrayRef<double> point_cloud_range, int64_t max_points,
                                    int64_t max_voxels) {
  check_voxelize_points(points);
  TORCH_CHECK_VALUE(max_points >= 1, "max_points must be at least 1, got ", max_points);
  TORCH_CHECK_VALUE(max_voxels >= 1, "max_voxels must be at least 1, got ", max_voxels);
  // num_points and the slot counts are int32.
  TORCH_CHECK_VALUE(max_points <= kInt32Max, "max_points must be at most 2^31 - 1 (", kInt32Max, "), got ",
                    max_points);
  VoxelizeProblem problem;
  problem.grid = make_grid_spec(voxel_size, point_cloud_range);
  problem.max_points = max_points;
  problem.max_voxels = max_voxels;
  problem.batched = !sample_sizes.empty();
  problem.offsets.push_back(0);
  if (problem.batched) {
    for (size_t b = 0; b < sample_sizes.size(); ++b) {
      const int64_t size = sample_sizes[b].expect_int();
      TORCH_CHECK_VALUE(size >= 0, "sample_sizes[", b, "] must be non-negative, got ", size);
    }
    for (size_t b = 0; b < sample_sizes.size(); ++b) {
      const int64_t size = sample_sizes[b].expect_int();
      // Compared before adding, so that no sum of huge sizes can wrap around to points' rows.
      TORCH_CHECK_VALUE(size <= points.size(0) - problem.offsets.back(), "sample_sizes add up to more than the ",
                        points.size(0), " rows of points (sample_sizes[", b, "] = ", size, ")");
      problem.offsets.push_back(problem.offsets.back() + size);
    }
    TORCH_CHECK_VALUE(problem.offsets.back() == points.size(0), "sample_sizes add up to ",
                      problem.offsets.back(), " points but points has ", points.size(0), " rows");
  } else {
    problem.offsets.push_back(points.size(0));
  }
  // Voxel keys (sample, cell) are 32-bit on the GPU, with one value kept for "no voxel".
  const int64_t key_limit = static_cast<int64_t>(std::numeric_limits<uint32_t>::max()) - 1;
  const int64_t cells = problem.grid.num_cells();
  const int64_t samples = problem.num_samples();
  uint64_t keys = 0;
  TORCH_CHECK_VALUE(!c10::mul_overflows(static_cast<uint64_t>(cells), static_cast<uint64_t>(samples), &keys) &&
                        keys <= static_cast<uint64_t>(key_limit),
                    "the grid has ", problem.grid.dims[0], " x ", problem.grid.dims[1], " x ", problem.grid.dims[2],
                    " = ", cells, " cells, which times ", samples, " samples exceeds the 2^32 - 2 (", key_limit,
                    ") voxel keys hard_voxelize supports: use larger voxels or voxelize fewer clouds per call");
  check_voxelize_point_count(points, "hard_voxelize");  // the GPU hash table: N <= 2^30
  // Output rows (int32 row indices on both backends): B x max_voxels.
  checked_product({samples, max_voxels}, "B x max_voxels (output rows of hard_voxelize_static)", kInt32Max,
                  "the 2^31 - 1 rows hard_voxelize supports");
  // The voxels of B x max_voxels rows (hard_voxelize_static; the CUDA kernels lay every variant out so).
  checked_product({samples * max_voxels, max_points, points.size(1)}, "B x max_voxels x max_points x C", kInt64Max,
                  "the int64 element count of a tensor, 2^63 - 1");
  return problem;
}

TORCH_LIBRARY_FRAGMENT(livip3d, m) {
  m.def(
      "hard_voxelize(Tensor points, SymInt[] sample_sizes, float[] voxel_size, "
      "float[] point_cloud_range, int max_points, int max_voxels) "
      "-> (Tensor voxels, Tensor coors, Tensor num_points)");
  m.def(
      "hard_voxelize_static(Tensor points, SymInt[] sample_sizes, float[] voxel_size, "
      "float[] point_cloud_range, int max_points, int max_voxels) "
      "-> (Tensor voxels, Tensor coors, Tensor num_points, Tensor num_voxels)");
}

}  // namespace livip3d
