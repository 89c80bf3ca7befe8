// Voxel-grid math shared by the CPU and CUDA pillar kernels: one source of truth, so that both
// backends (and the pure-torch reference, which follows the same formulas) agree to the bit.
#pragma once

#include <c10/macros/Macros.h>
#include <cmath>
#include <cstdint>

#include "rounding.h"  // mul_rn, LIVIP3D_UNROLL

namespace livip3d {

// The voxel grid in the precision used for coordinates (float for float/half/bfloat16 points,
// double for double points).
template <typename acc_t>
struct VoxelGrid {
  acc_t lo[3];
  acc_t hi[3];
  acc_t size[3];
  acc_t centre_offset[2];  // size / 2 + lo for x and y, rounded once from double on the host
  int32_t dims[3];         // (nx, ny, nz)

  // The per-axis cell (x, y, z) of a point: false when the point lies outside the half-open box
  // [lo, hi) or is NaN/inf (c is then unspecified). floor((p - lo) / size) can round up to dims for
  // a point just below hi; such a point belongs to the last cell. Every voxelization op
  // (hard_voxelize, pillar_encode, dynamic_voxelize) places points with this one function.
  C10_HOST_DEVICE inline bool cell_xyz(acc_t px, acc_t py, acc_t pz, int32_t c[3]) const {
    const acc_t p[3] = {px, py, pz};
LIVIP3D_UNROLL
    for (int d = 0; d < 3; ++d) {
      if (!(p[d] >= lo[d] && p[d] < hi[d])) return false;  // false for NaN as well
      // p >= lo makes the quotient >= 0, where truncation is floor (and, unlike ::floor without
      // SSE4.1, no library call per axis on the CPU); it is finite unless the grid, rounded to
      // acc_t, is extreme (a size near acc_t's smallest or a range near its largest), where the
      // conversion was as undefined with floor
      const int64_t q = static_cast<int64_t>((p[d] - lo[d]) / size[d]);
      c[d] = static_cast<int32_t>(q < dims[d] ? q : dims[d] - 1);
    }
    return true;
  }

  // Linear cell index ((z * ny) + y) * nx + x of a point, or -1 when it lies in no cell (cell_xyz).
  C10_HOST_DEVICE inline int64_t cell_of(acc_t px, acc_t py, acc_t pz) const {
    int32_t c[3];
    if (!cell_xyz(px, py, pz, c)) return -1;
    return (static_cast<int64_t>(c[2]) * dims[1] + c[1]) * dims[0] + c[0];
  }

  // dynamic_voxelize's coors row of a point: its cell as (z, y, x), or -1 in all three columns
  // when it lies in no cell (docs/design.md §3.1).
  C10_HOST_DEVICE inline void write_zyx(acc_t px, acc_t py, acc_t pz, int32_t* zyx) const {
    int32_t c[3];
    const bool inside = cell_xyz(px, py, pz, c);
LIVIP3D_UNROLL
    for (int d = 0; d < 3; ++d) zyx[d] = inside ? c[2 - d] : -1;
  }

  // Centre of column x (axis 0) or row y (axis 1): index * size + (size / 2 + lo), grouped as
  // mmdet3d's PillarFeatureNet groups it.
  C10_HOST_DEVICE inline acc_t centre(int axis, int64_t index) const {
    return mul_rn(static_cast<acc_t>(index), size[axis]) + centre_offset[axis];
  }
};

// Mean x, y, z of a voxel's first n points, summed in slot order (so that every backend and the
// reference round alike); zeros for an empty voxel. slot(k) points at the k-th point's channels.
template <typename acc_t, typename SlotPtr>
C10_HOST_DEVICE inline void voxel_mean(SlotPtr slot, int n, acc_t mean[3]) {
  acc_t sum[3] = {0, 0, 0};
  for (int k = 0; k < n; ++k) {
    const auto* p = slot(k);
LIVIP3D_UNROLL
    for (int d = 0; d < 3; ++d) sum[d] += static_cast<acc_t>(p[d]);
  }
LIVIP3D_UNROLL
  for (int d = 0; d < 3; ++d) mean[d] = n > 0 ? sum[d] / static_cast<acc_t>(n) : acc_t(0);
}

// The optional decorations after the C + 5 default ones, in mmdet3d's order: z minus the voxel's
// z centre (f_center z), then the distance sqrt((x*x + y*y) + z*z) of the raw point from the
// origin (mmdet3d's with_distance). The z centre is index * size_z + (size_z / 2 + z_lo), grouped
// and rounded as the x and y centres.
template <typename acc_t>
struct Decorations {
  bool centre_z = false;
  bool distance = false;
  acc_t size_z = 0;
  acc_t offset_z = 0;  // size_z / 2 + z_lo, rounded once from double on the host

  C10_HOST_DEVICE inline int extra() const { return (centre_z ? 1 : 0) + (distance ? 1 : 0); }
  C10_HOST_DEVICE inline acc_t centre(int64_t index) const {
    return mul_rn(static_cast<acc_t>(index), size_z) + offset_z;
  }
};

// The C + 5 decorated channels of one point, in mmdet3d's order: the C raw channels, xyz minus
// the voxel mean (f_cluster), xy minus the pillar centre (f_center). emit(channel, value).
template <typename acc_t, typename scalar_t, typename Emit>
C10_HOST_DEVICE inline void decorate_point(const scalar_t* point, int channels, const acc_t mean[3],
                                           acc_t centre_x, acc_t centre_y, Emit emit) {
  for (int c = 0; c < channels; ++c) emit(c, static_cast<acc_t>(point[c]));
LIVIP3D_UNROLL
  for (int d = 0; d < 3; ++d) emit(channels + d, static_cast<acc_t>(point[d]) - mean[d]);
  emit(channels + 3, static_cast<acc_t>(point[0]) - centre_x);
  emit(channels + 4, static_cast<acc_t>(point[1]) - centre_y);
}

// The same, then the optional decorations of `extra` (channels C + 5 on); centre_z is the z centre
// of the point's voxel (extra.centre(z index)). Reads only the point's raw channels, so emit may
// write the decorations in place after them.
template <typename acc_t, typename scalar_t, typename Emit>
C10_HOST_DEVICE inline void decorate_point(const scalar_t* point, int channels, const acc_t mean[3],
                                           acc_t centre_x, acc_t centre_y, const Decorations<acc_t>& extra,
                                           acc_t centre_z, Emit emit) {
  decorate_point<acc_t>(point, channels, mean, centre_x, centre_y, emit);
  int c = channels + 5;
  const acc_t x = static_cast<acc_t>(point[0]), y = static_cast<acc_t>(point[1]),
              z = static_cast<acc_t>(point[2]);
  if (extra.centre_z) emit(c++, z - centre_z);
  if (extra.distance) emit(c, static_cast<acc_t>(::sqrt((mul_rn(x, x) + mul_rn(y, y)) + mul_rn(z, z))));
}

// The Pillar Feature Net with BatchNorm folded into (w, b): per output channel, the max over the
// voxel's slots of ReLU(b + sum_f w_f * feature_f), summed in f order. Padded slots hold zero
// features and so give ReLU(b + sum_f w_f * 0) (= ReLU(b) for finite weights, NaN where a weight
// is NaN or infinite, as the unfused chain gives); they take part in the max as in mmdet3d.
// ReLU and max propagate NaN as torch.relu and torch.amax do: a NaN anywhere in a voxel's sums
// makes that channel NaN (a plain `y > best` test would drop it). The max starts at 0, the
// ReLU floor.
template <typename acc_t>
C10_HOST_DEVICE inline acc_t pfn_max(acc_t y, acc_t best) {
  return (y > best || y != y) ? y : best;  // y != y: NaN wins, and a NaN best stays
}

// Where the max starts: ReLU of the padded-slot value when the voxel has padded slots, else 0.
template <typename acc_t>
C10_HOST_DEVICE inline acc_t pfn_start(acc_t padded_value, bool padded) {
  return padded ? pfn_max(padded_value, acc_t(0)) : acc_t(0);
}

// b + sum_f w_f * 0 in f order: what a padded (all-zero) slot gives before the ReLU.
template <typename acc_t, typename W>
C10_HOST_DEVICE inline acc_t pfn_padded_value(int width, W w, acc_t b) {
  acc_t y = b;
  for (int f = 0; f < width; ++f) y += static_cast<acc_t>(w(f)) * acc_t(0);
  return y;
}

// One output channel over `count` slots; features is count x width, row-major; w(f) the weights.
template <typename acc_t, typename W>
C10_HOST_DEVICE inline acc_t pfn_channel(const acc_t* features, int count, int width, bool padded,
                                         W w, acc_t b) {
  acc_t best = pfn_start(padded ? pfn_padded_value<acc_t>(width, w, b) : acc_t(0), padded);
  for (int k = 0; k < count; ++k) {
    acc_t y = b;
    for (int f = 0; f < width; ++f) y += static_cast<acc_t>(w(f)) * features[k * width + f];
    best = pfn_max(y, best);
  }
  return best;
}

}  // namespace livip3d
