// Host-side parsing and validation of (voxel_size, point_cloud_range), shared by every pillar op
// and both backends.
#pragma once

#include <ATen/core/Tensor.h>

#include <cmath>

#include "checks.h"
#include "common/pillar_math.h"

namespace livip3d {

// The most cells one axis of a grid may have (cell indices are int32, and 2^31 - 1 is kept free).
constexpr int64_t kMaxAxisCells = 2147483646;

// The most points one call of a voxelization op takes: hard_voxelize's GPU hash table has
// 2^ceil(log2(2N)) slots, indexed in int32. dynamic_voxelize keeps the same limit, so that every
// voxelization op accepts the same clouds.
constexpr int64_t kMaxVoxelizePoints = int64_t{1} << 30;

// The shape and dtype checks of a voxelization op's points (N, C).
inline void check_voxelize_points(const at::Tensor& points) {
  TORCH_CHECK_VALUE(points.dim() == 2, "points must be a 2-D tensor (N, C), got shape ", points.sizes());
  TORCH_CHECK_VALUE(points.size(1) >= 3, "points must have at least 3 channels (x, y, z), got ", points.size(1));
  TORCH_CHECK_TYPE(at::isFloatingType(points.scalar_type()), "points must have a floating dtype, got ",
                   dtype_name(points.scalar_type()));
}

// N <= kMaxVoxelizePoints; `op` names the op in the message.
inline void check_voxelize_point_count(const at::Tensor& points, const char* op) {
  TORCH_CHECK_VALUE(points.size(0) <= kMaxVoxelizePoints, "points has ", points.size(0), " rows, more than the 2^30 (",
                    kMaxVoxelizePoints, ") ", op, " supports");
}

struct GridSpec {
  double lo[3];
  double hi[3];
  double size[3];
  int64_t dims[3];  // (nx, ny, nz)

  int64_t num_cells() const { return dims[0] * dims[1] * dims[2]; }

  template <typename acc_t>
  VoxelGrid<acc_t> as() const {
    VoxelGrid<acc_t> g;
    for (int d = 0; d < 3; ++d) {
      g.lo[d] = static_cast<acc_t>(lo[d]);
      g.hi[d] = static_cast<acc_t>(hi[d]);
      g.size[d] = static_cast<acc_t>(size[d]);
      g.dims[d] = static_cast<int32_t>(dims[d]);
    }
    for (int d = 0; d < 2; ++d) g.centre_offset[d] = static_cast<acc_t>(size[d] / 2 + lo[d]);
    return g;
  }
};

// The grid must tile the range exactly (up to rounding of the inputs), as every PointPillars and
// SECOND configuration does; otherwise the last partial cell would be ambiguous.
inline GridSpec make_grid_spec(at::ArrayRef<double> voxel_size, at::ArrayRef<double> point_cloud_range) {
  TORCH_CHECK_VALUE(voxel_size.size() == 3, "voxel_size must have 3 values (x, y, z), got ",
                    voxel_size.size());
  TORCH_CHECK_VALUE(point_cloud_range.size() == 6,
                    "point_cloud_range must have 6 values (x_min, y_min, z_min, x_max, y_max, z_max), got ",
                    point_cloud_range.size());
  GridSpec g;
  const char* axis = "xyz";
  for (int d = 0; d < 3; ++d) {
    g.lo[d] = point_cloud_range[d];
    g.hi[d] = point_cloud_range[d + 3];
    g.size[d] = voxel_size[d];
    TORCH_CHECK_VALUE(std::isfinite(g.lo[d]) && std::isfinite(g.hi[d]) && g.lo[d] < g.hi[d],
                      "point_cloud_range: the ", axis[d], " low end (", g.lo[d],
                      ") must be finite and below the high end (", g.hi[d], ")");
    TORCH_CHECK_VALUE(std::isfinite(g.size[d]) && g.size[d] > 0, "voxel_size: the ", axis[d],
                      " size must be positive and finite, got ", g.size[d]);
    const double cells = (g.hi[d] - g.lo[d]) / g.size[d];
    const double rounded = std::round(cells);
    // The tolerance covers the rounding of the inputs (float32 sizes too), not a partial cell.
    // Cell indices per axis are int32 (coors), so an axis has at most kMaxAxisCells cells.
    TORCH_CHECK_VALUE(std::isfinite(cells) && cells < static_cast<double>(kMaxAxisCells) + 0.5,
                      "voxel_size: the ", axis[d], " axis of the grid has ", cells, " cells (extent ",
                      g.hi[d] - g.lo[d], " / voxel size ", g.size[d], "), more than the ", kMaxAxisCells,
                      " (2^31 - 2) cells an axis may have");
    TORCH_CHECK_VALUE(rounded >= 1 && std::abs(cells - rounded) <= 1e-6 * std::max(1.0, rounded),
                      "voxel_size: the ", axis[d], " extent of point_cloud_range (", g.hi[d] - g.lo[d],
                      ") must be a whole multiple of the voxel size (", g.size[d], "), got ", cells,
                      " cells");
    g.dims[d] = static_cast<int64_t>(rounded);
  }
  // Flat cell indices (z * ny + y) * nx + x are int64.
  checked_product({g.dims[0], g.dims[1], g.dims[2]}, "the grid's cell count nx x ny x nz", kInt64Max,
                  "the int64 range of cell indices, 2^63 - 1");
  return g;
}

}  // namespace livip3d
