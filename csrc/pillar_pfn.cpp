// Schema of pillar_pfn and the checks both backends share.
#include "pillar_pfn.h"

#include <torch/library.h>

namespace livip3d {

GridSpec check_pillar_pfn(const at::Tensor& voxels, const at::Tensor& num_points, const at::Tensor& coors,
                          at::ArrayRef<double> voxel_size, at::ArrayRef<double> point_cloud_range,
                          const at::Tensor& weight, const at::Tensor& bias, bool with_center_z,
                          bool with_distance) {
  const GridSpec grid = check_pillar_features(voxels, num_points, coors, voxel_size, point_cloud_range);
  TORCH_CHECK_VALUE(voxels.size(1) >= 1, "voxels must have at least one slot (max_points >= 1) for the max over "
                    "the slots, got shape ", voxels.sizes());
  check_folded_pfn(weight, bias, voxels, "voxels", voxels.size(2), with_center_z, with_distance);
  return grid;
}

TORCH_LIBRARY_FRAGMENT(livip3d, m) {
  m.def(
      "pillar_pfn(Tensor voxels, Tensor num_points, Tensor coors, float[] voxel_size, "
      "float[] point_cloud_range, Tensor weight, Tensor bias, bool with_center_z=False, "
      "bool with_distance=False) -> Tensor");
}

}  // namespace livip3d
