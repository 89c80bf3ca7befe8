// pillar_features: the 10-D PointPillars point decoration (SPEC §3). Shared checks.
#pragma once

#include <ATen/core/Tensor.h>

#include "voxel_grid.h"

namespace livip3d {

// Validates voxels (M, P, C >= 3), num_points (M,) int32 and coors (M, 3 or 4) int32 on one
// device, and returns the grid.
GridSpec check_pillar_features(const at::Tensor& voxels, const at::Tensor& num_points,
                               const at::Tensor& coors, at::ArrayRef<double> voxel_size,
                               at::ArrayRef<double> point_cloud_range);

}  // namespace livip3d
