// First-come voxel assignment on the GPU, shared by hard_voxelize and pillar_encode.
//
// No race decides the result, so it is deterministic and equal to the CPU's sequential pass:
//  1. each point gets a 32-bit key (sample, cell), or a sentinel when it is dropped, and is
//     inserted into a hash table keyed by cell that keeps the smallest point index of each cell
//     (an atomicMin: the table's layout depends on the race, the minima do not);
//  2. the point holding its cell's minimum is the voxel's head; an exclusive scan of the head
//     flags over input order numbers the voxels first-come;
//  3. per sample, voxels past max_voxels are dropped and rows are laid out sample by sample, so
//     each kept point knows its output row;
//  4. a stable radix sort by row (about 15 bits for 20,000 rows, two passes, where sorting by cell
//     would take three) groups each row's points in input order: its slots.
#pragma once

#include <ATen/ATen.h>
#include <ATen/cuda/CUDAEvent.h>

#include "../hard_voxelize.h"

namespace livip3d {
namespace cuda {

struct VoxelOrder {
  at::Tensor sorted_rows;   // (N,) int32 output row of each point, ascending; dropped points last
  at::Tensor sorted_index;  // (N,) int32 input index of each sorted point
  at::Tensor row_start;     // (capacity,) int32 sorted position of each row's first point
  at::Tensor row_key;       // (capacity,) int32 holding the uint32 key (sample * cells + cell) of each row
  at::Tensor sample_rows;   // (B + 1,) int32 first output row of each sample; [B] = rows in all
  at::Tensor num_voxels;    // (B,) int32 rows of each sample
  uint32_t dropped_row;     // sorted_rows value of dropped points: the capacity
};

// The number of output rows (sample_rows[B]) on its way to the host: order_voxels queues the copy
// as soon as the count is known, ahead of the sort, so that a caller who needs it (hard_voxelize's
// outputs are cut to it) waits for that copy only, not for every kernel queued behind it.
struct RowCountReadback {
  at::Tensor host;  // (1,) int32, pinned
  at::cuda::CUDAEvent ready;
  int64_t wait() {
    ready.synchronize();
    return host.const_data_ptr<int32_t>()[0];
  }
};

// Steps 1-4 without a host synchronization. Entries of row_start and row_key past sample_rows[B]
// are left unset. When cell_rows is given ((B * cells,) int32 filled with -1), each kept voxel's
// cell is set to its row. When readback is given, the row count is copied into it.
VoxelOrder order_voxels(const at::Tensor& points, const VoxelizeProblem& problem, at::Tensor* cell_rows = nullptr,
                        RowCountReadback* readback = nullptr);

// The number of slots of the row whose sorted run starts at `start`: the run length capped at
// max_points. For a whole warp (every lane calls it, every lane gets the count): lanes compare 32
// entries at a time and a ballot finds the end of the run, instead of one dependent load per slot.
__device__ inline int voxel_slots_warp(const uint32_t* sorted_rows, int64_t n, int32_t start, int max_points,
                                       int lane) {
  const uint32_t row = sorted_rows[start];
  int count = 0;
  while (count < max_points) {
    const int64_t i = static_cast<int64_t>(start) + count + lane;
    const bool same = count + lane < max_points && i < n && sorted_rows[i] == row;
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
