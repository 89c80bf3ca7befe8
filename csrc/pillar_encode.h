// pillar_encode: the fused PointPillars front end for inference, points -> BEV canvas
// (voxelize, decorate, Linear with BatchNorm folded, ReLU, max over slots, scatter).
#pragma once

#include "hard_voxelize.h"
#include "pillar_features.h"

namespace livip3d {

// Validates the voxelization arguments and the folded PFN (weight (F, decorated_width), bias
// (F,)); the grid must be a pillar grid (one z cell).
VoxelizeProblem check_pillar_encode(const at::Tensor& points, c10::SymIntArrayRef sample_sizes,
                                    at::ArrayRef<double> voxel_size,
                                    at::ArrayRef<double> point_cloud_range, int64_t max_points,
                                    int64_t max_voxels, const at::Tensor& weight, const at::Tensor& bias,
                                    bool with_center_z, bool with_distance);

}  // namespace livip3d
