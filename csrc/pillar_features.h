// pillar_features: the PointPillars point decoration (docs/design.md §4). Shared checks.
#pragma once

#include <ATen/core/Tensor.h>

#include "voxel_grid.h"

namespace livip3d {

// The optional decorations (f_center z, distance) of a grid, in the precision acc_t.
template <typename acc_t>
Decorations<acc_t> make_decorations(const GridSpec& grid, bool with_center_z, bool with_distance) {
  Decorations<acc_t> d;
  d.centre_z = with_center_z;
  d.distance = with_distance;
  d.size_z = static_cast<acc_t>(grid.size[2]);
  d.offset_z = static_cast<acc_t>(grid.size[2] / 2 + grid.lo[2]);
  return d;
}

// Decorated channels per point: C + 5, plus one for each option on.
inline int64_t decorated_width(int64_t channels, bool with_center_z, bool with_distance) {
  return channels + 5 + (with_center_z ? 1 : 0) + (with_distance ? 1 : 0);
}

// Validates a folded Pillar Feature Net layer for inputs `like` (named `like_name`) with `channels`
// raw channels: weight (F, decorated_width) and bias (F,), in the dtype and on the device of `like`.
void check_folded_pfn(const at::Tensor& weight, const at::Tensor& bias, const at::Tensor& like,
                      const char* like_name, int64_t channels, bool with_center_z, bool with_distance);

// Validates voxels (M, P, C >= 3), num_points (M,) int32 and coors (M, 3 or 4) int32 on one
// device, and returns the grid.
GridSpec check_pillar_features(const at::Tensor& voxels, const at::Tensor& num_points,
                               const at::Tensor& coors, at::ArrayRef<double> voxel_size,
                               at::ArrayRef<double> point_cloud_range);

}  // namespace livip3d
