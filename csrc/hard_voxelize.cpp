// Schemas of hard_voxelize and hard_voxelize_static, and the argument checks both backends share.
#include "hard_voxelize.h"

#include <torch/library.h>

#include <limits>

namespace livip3d {

VoxelizeProblem check_hard_voxelize(const at::Tensor& points, c10::SymIntArrayRef sample_sizes,
                                    at::ArrayRef<double> voxel_size,
                                    at::ArrayRef<double> point_cloud_range, int64_t max_points,
                                    int64_t max_voxels) {
  TORCH_CHECK_VALUE(points.dim() == 2, "points must be a 2-D tensor (N, C), got shape ",
                    points.sizes());
  TORCH_CHECK_VALUE(points.size(1) >= 3, "points must have at least 3 channels (x, y, z), got ",
                    points.size(1));
  TORCH_CHECK_TYPE(at::isFloatingType(points.scalar_type()),
                   "points must have a floating dtype, got ", points.scalar_type());
  TORCH_CHECK_VALUE(max_points >= 1, "max_points must be at least 1, got ", max_points);
  TORCH_CHECK_VALUE(max_voxels >= 1, "max_voxels must be at least 1, got ", max_voxels);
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
      problem.offsets.push_back(problem.offsets.back() + size);
    }
    TORCH_CHECK_VALUE(problem.offsets.back() == points.size(0), "sample_sizes add up to ",
                      problem.offsets.back(), " points but points has ", points.size(0), " rows");
  } else {
    problem.offsets.push_back(points.size(0));
  }
  // Voxel keys (sample, cell) are 32-bit on the GPU, with one value kept for "no voxel".
  const int64_t keys = problem.num_samples() * problem.grid.num_cells();
  TORCH_CHECK_VALUE(keys < std::numeric_limits<uint32_t>::max(), "the grid has ",
                    problem.grid.num_cells(), " cells, which times ", problem.num_samples(),
                    " samples exceeds 2^32 - 1 voxel keys: voxelize fewer clouds per call");
  TORCH_CHECK_VALUE(points.size(0) < std::numeric_limits<int32_t>::max(),
                    "points has more than 2^31 - 1 rows: ", points.size(0));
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
