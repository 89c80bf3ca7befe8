// Schema of dynamic_voxelize and the argument checks both backends share (docs/design.md §3.1).
#include "dynamic_voxelize.h"

#include <torch/library.h>

namespace livip3d {

GridSpec check_dynamic_voxelize(const at::Tensor& points, at::ArrayRef<double> voxel_size,
                                at::ArrayRef<double> point_cloud_range) {
  check_voxelize_points(points);
  GridSpec grid = make_grid_spec(voxel_size, point_cloud_range);
  // No 32-bit voxel keys here (hard_voxelize's limit on cells): the output holds per-axis int32
  // indices, which make_grid_spec bounds.
  check_voxelize_point_count(points, "dynamic_voxelize");
  return grid;
}

TORCH_LIBRARY_FRAGMENT(livip3d, m) {
  m.def("dynamic_voxelize(Tensor points, float[] voxel_size, float[] point_cloud_range) -> Tensor coors");
}

}  // namespace livip3d
