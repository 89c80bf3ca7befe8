// First-come voxel assignment on the GPU, shared by hard_voxelize and pillar_encode.
//
// No atomics decide the result, so it is deterministic and equal to the CPU's sequential pass:
//  1. each point gets a 32-bit key (sample, cell), or a sentinel when it is dropped;
//  2. a stable radix sort by key groups each voxel's points in input order;
//  3. the first point of each group (its head) is flagged at its input position, and an
//     exclusive scan over input order numbers the heads first-come;
//  4. per sample, ranks past max_voxels are dropped and rows are laid out sample by sample.
// A voxel's slots are then its group in the sorted order: positions row_start .. row_start + P.
#pragma once

#include <ATen/ATen.h>

#include "../hard_voxelize.h"

namespace livip3d {
namespace cuda {

struct VoxelOrder {
  at::Tensor sorted_keys;   // (N,) int32 holding uint32 keys, ascending
  at::Tensor sorted_index;  // (N,) int32 input index of each sorted point
  at::Tensor head_flag;     // (N + 1,) int32 1 at the input position of each voxel's first point
  at::Tensor head_pos;      // (N,) int32 for a head: its position in the sorted arrays
  at::Tensor rank;          // (N + 1,) int32 heads before each input position
  at::Tensor sample_first_rank;  // (B,) int32 heads before each sample
  at::Tensor sample_rows;   // (B + 1,) int32 first output row of each sample; [B] = rows in all
  at::Tensor num_voxels;    // (B,) int32 rows of each sample
  uint32_t sentinel;        // key of dropped points: num_samples * num_cells
};

// Steps 1-4 without a host synchronization.
VoxelOrder order_voxels(const at::Tensor& points, const VoxelizeProblem& problem);

// Rows of the voxels: for row r < sample_rows[B], row_start[r] is the sorted position of its first
// point and row_key[r] its key. Both have `rows` entries (the count read back, or the capacity);
// entries past sample_rows[B] are left unset. When cell_rows is defined ((B * cells,) int32 filled
// with -1), each row's entry is set to the row.
void build_rows(const VoxelOrder& order, const VoxelizeProblem& problem, at::Tensor& row_start,
                at::Tensor& row_key, at::Tensor* cell_rows);

// Points held by the voxel whose first point sits at sorted position `start` (at most max_points).
__device__ inline int voxel_slots(const int32_t* sorted_keys, int64_t n, int32_t start, int max_points) {
  const int32_t key = sorted_keys[start];
  int count = 1;
  while (count < max_points && start + count < n && sorted_keys[start + count] == key) ++count;
  return count;
}

}  // namespace cuda
}  // namespace livip3d
