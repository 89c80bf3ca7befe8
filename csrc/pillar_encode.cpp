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
  const int64_t width = decorated_width(points.size(1), with_center_z, with_distance);
  TORCH_CHECK_VALUE(weight.dim() == 2 && weight.size(1) == width, "weight must have shape (F, ", width,
                    ") for points with ", points.size(1), " channels",
                    with_center_z || with_distance ? " and the optional decorations" : "", ", got ",
                    weight.sizes());
  TORCH_CHECK_VALUE(bias.dim() == 1 && bias.size(0) == weight.size(0), "bias must have shape (",
                    weight.size(0), ",), got ", bias.sizes());
  TORCH_CHECK_TYPE(weight.scalar_type() == points.scalar_type() && bias.scalar_type() == points.scalar_type(),
                   "weight (", weight.scalar_type(), ") and bias (", bias.scalar_type(),
                   ") must have the dtype of points (", points.scalar_type(), ")");
  TORCH_CHECK_VALUE(weight.device() == points.device() && bias.device() == points.device(),
                    "weight (", weight.device(), ") and bias (", bias.device(),
                    ") must be on the device of points (", points.device(), ")");
  return problem;
}

TORCH_LIBRARY_FRAGMENT(livip3d, m) {
  m.def(
      "pillar_encode(Tensor points, SymInt[] sample_sizes, float[] voxel_size, "
      "float[] point_cloud_range, int max_points, int max_voxels, Tensor weight, Tensor bias, "
      "bool with_center_z=False, bool with_distance=False) -> Tensor");
}

}  // namespace livip3d
