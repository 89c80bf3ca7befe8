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

// The number of slots of the voxel whose sorted run starts at `start`: the run length capped at
// max_points. For a whole warp (every lane calls it, every lane gets the count): lanes compare 32
// keys at a time and a ballot finds the end of the run, instead of one dependent load per slot.
__device__ inline int voxel_slots_warp(const uint32_t* sorted_keys, int64_t n, int32_t start, int max_points,
                                       int lane) {
  const uint32_t key = sorted_keys[start];
  int count = 0;
  while (count < max_points) {
    const int64_t i = static_cast<int64_t>(start) + count + lane;
    const bool same = count + lane < max_points && i < n && sorted_keys[i] == key;
    const unsigned run = __ballot_sync(0xffffffffu, same);
    const int here = __ffs(~run) - 1;  // the first lane that is not in the run; -1: all 32 are
    if (here < 0) {
      count += 32;
      continue;
    }
    count += here;
    break;
  }
  return count < max_points ? count : max_points;
}

}  // namespace cuda
}  // namespace livip3d
