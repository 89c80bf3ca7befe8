// Schema of pillar_features and the checks both backends share.
#include "pillar_features.h"

#include <torch/library.h>

namespace livip3d {

GridSpec check_pillar_features(const at::Tensor& voxels, const at::Tensor& num_points,
                               const at::Tensor& coors, at::ArrayRef<double> voxel_size,
                               at::ArrayRef<double> point_cloud_range) {
  TORCH_CHECK_VALUE(voxels.dim() == 3, "voxels must be a 3-D tensor (M, max_points, C), got shape ",
                    voxels.sizes());
  TORCH_CHECK_VALUE(voxels.size(2) >= 3, "voxels must have at least 3 channels (x, y, z), got ",
                    voxels.size(2));
  TORCH_CHECK_TYPE(at::isFloatingType(voxels.scalar_type()),
                   "voxels must have a floating dtype, got ", voxels.scalar_type());
  const int64_t m = voxels.size(0);
  TORCH_CHECK_VALUE(num_points.dim() == 1 && num_points.size(0) == m,
                    "num_points must have shape (", m, ",) to match voxels, got ", num_points.sizes());
  TORCH_CHECK_TYPE(num_points.scalar_type() == at::kInt, "num_points must be int32, got ",
                   num_points.scalar_type());
  TORCH_CHECK_VALUE(coors.dim() == 2 && coors.size(0) == m && (coors.size(1) == 3 || coors.size(1) == 4),
                    "coors must have shape (", m, ", 3) or (", m, ", 4) to match voxels, got ",
                    coors.sizes());
  TORCH_CHECK_TYPE(coors.scalar_type() == at::kInt, "coors must be int32, got ", coors.scalar_type());
  TORCH_CHECK_VALUE(num_points.device() == voxels.device() && coors.device() == voxels.device(),
                    "voxels (", voxels.device(), "), num_points (", num_points.device(), ") and coors (",
                    coors.device(), ") must be on one device");
  return make_grid_spec(voxel_size, point_cloud_range);
}

void check_folded_pfn(const at::Tensor& weight, const at::Tensor& bias, const at::Tensor& like,
                      const char* like_name, int64_t channels, bool with_center_z, bool with_distance) {
  const int64_t width = decorated_width(channels, with_center_z, with_distance);
  TORCH_CHECK_VALUE(weight.dim() == 2 && weight.size(1) == width, "weight must have shape (F, ", width, ") for ",
                    like_name, " with ", channels, " channels",
                    with_center_z || with_distance ? " and the optional decorations" : "", ", got ",
                    weight.sizes());
  TORCH_CHECK_VALUE(bias.dim() == 1 && bias.size(0) == weight.size(0), "bias must have shape (",
                    weight.size(0), ",), got ", bias.sizes());
  TORCH_CHECK_TYPE(weight.scalar_type() == like.scalar_type() && bias.scalar_type() == like.scalar_type(),
                   "weight (", weight.scalar_type(), ") and bias (", bias.scalar_type(),
                   ") must have the dtype of ", like_name, " (", like.scalar_type(), ")");
  TORCH_CHECK_VALUE(weight.device() == like.device() && bias.device() == like.device(),
                    "weight (", weight.device(), ") and bias (", bias.device(),
                    ") must be on the device of ", like_name, " (", like.device(), ")");
}

TORCH_LIBRARY_FRAGMENT(livip3d, m) {
  m.def(
      "pillar_features(Tensor voxels, Tensor num_points, Tensor coors, float[] voxel_size, "
      "float[] point_cloud_range, bool with_center_z=False, bool with_distance=False) -> Tensor");
}

}  // namespace livip3d
