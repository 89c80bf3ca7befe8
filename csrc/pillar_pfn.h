// pillar_pfn: the folded Pillar Feature Net layer on voxels for inference, voxels -> pillar
// features (decorate, Linear with BatchNorm folded, ReLU, max over slots), docs/design.md §6.1.
#pragma once

#include "pillar_features.h"

namespace livip3d {

// Validates the voxels as check_pillar_features does and the folded PFN (weight (F,
// decorated_width), bias (F,)); returns the grid.
GridSpec check_pillar_pfn(const at::Tensor& voxels, const at::Tensor& num_points, const at::Tensor& coors,
                          at::ArrayRef<double> voxel_size, at::ArrayRef<double> point_cloud_range,
                          const at::Tensor& weight, const at::Tensor& bias, bool with_center_z,
                          bool with_distance);

}  // namespace livip3d
