// dynamic_voxelize: the cell of every point, no per-voxel cap (docs/design.md §3.1). Declarations
// shared by the schema file and the CPU and CUDA kernels.
#pragma once

#include <ATen/core/Tensor.h>

#include "voxel_grid.h"

namespace livip3d {

// The checks both backends run: points (N, C) as hard_voxelize takes them, the grid of
// make_grid_spec, N <= 2^30; the same messages as hard_voxelize's.
GridSpec check_dynamic_voxelize(const at::Tensor& points, at::ArrayRef<double> voxel_size,
                                at::ArrayRef<double> point_cloud_range);

}  // namespace livip3d
