// hard_voxelize: deterministic first-come hard voxelization (docs/design.md §3). Declarations shared by the
// schema file and the CPU and CUDA kernels.
#pragma once

#include <ATen/core/Tensor.h>

#include <vector>

#include "voxel_grid.h"

namespace livip3d {

// A validated call: the grid, and the clouds as contiguous point ranges [offsets[b], offsets[b+1]).
struct VoxelizeProblem {
  GridSpec grid;
  std::vector<int64_t> offsets;  // num_samples + 1 entries
  bool batched;                  // coors get a leading batch column
  int64_t max_points;
  int64_t max_voxels;

  int64_t num_samples() const { return static_cast<int64_t>(offsets.size()) - 1; }
  int64_t coor_columns() const { return batched ? 4 : 3; }
  int64_t capacity() const { return num_samples() * max_voxels; }
};

VoxelizeProblem check_hard_voxelize(const at::Tensor& points, c10::SymIntArrayRef sample_sizes,
                                    at::ArrayRef<double> voxel_size,
                                    at::ArrayRef<double> point_cloud_range, int64_t max_points,
                                    int64_t max_voxels);

// Output rows of the static variant past the voxel count: zero voxels, zero num_points, coors -1.
constexpr int32_t kPaddingCoor = -1;

}  // namespace livip3d
