// Schema of pillar_encode and the checks both backends share.
#include "pillar_encode.h"

#include <torch/library.h>

namespace livip3d {

VoxelizeProblem check_pillar_encode(const at::Tensor& points, c10::SymIntArrayRef sample_sizes,
                                    at::ArrayRef<double> voxel_size,
                                    at::ArrayRef<double> point_cloud_range, int64_t max_points,
                                    int64_t max_voxels, const at::Tensor& weight, const at::Tensor& bias,
                                    bool with_center_z, bool with_distance) {
  VoxelizeProblem problem =
      check_hard_voxelize(points, sample_sizes, voxel_size, point_cloud_range, max_points, max_voxels);
  TORCH_CHECK_VALUE(problem.grid.dims[2] == 1,
                    "pillar_encode needs a pillar grid (one z cell): voxel_size z must equal the z "
                    "extent of point_cloud_range, got ",
                    problem.grid.dims[2], " z cells");
  check_folded_pfn(weight, bias, points, "points", points.size(1), with_center_z, with_distance);
  return problem;
}

TORCH_LIBRARY_FRAGMENT(livip3d, m) {
  m.def(
      "pillar_encode(Tensor points, SymInt[] sample_sizes, float[] voxel_size, "
      "float[] point_cloud_range, int max_points, int max_voxels, Tensor weight, Tensor bias, "
      "bool with_center_z=False, bool with_distance=False) -> Tensor");
}

}  // namespace livip3d
