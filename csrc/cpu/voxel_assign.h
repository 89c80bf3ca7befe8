// First-come voxel assignment on the CPU, shared by hard_voxelize and the fused pillar encoder.
#pragma once

#include <ATen/core/Tensor.h>
#include <ATen/Dispatch.h>
#include <ATen/OpMathType.h>
#include <ATen/Parallel.h>

#include <algorithm>
#include <atomic>
#include <functional>
#include <memory>
#include <vector>

#if defined(__SSE2__)
#include <emmintrin.h>
#endif

#include "../hard_voxelize.h"

namespace livip3d {
namespace cpu {

// Where each kept point went. Rows are numbered sample by sample, and inside a sample in the
// order the voxels' first points appear; slots in the order of the points.
struct VoxelAssignment {
  int64_t num_rows = 0;
  std::vector<int32_t> slot_point;    // num_rows * max_points, point index or -1
  std::vector<int32_t> row_count;     // kept points per row
  std::vector<int64_t> row_cell;      // cell index of each row
  std::vector<int64_t> row_sample;    // sample of each row
  std::vector<int32_t> sample_voxels; // rows per sample
};

// Open addressing over the cells that received a voxel; at most max_voxels per sample, so the
// table never grows. A cell's key and row share one entry (one cache line per probe), and
// prefetch() lets the pass over the points ask for a later point's entry ahead of time: the
// table is larger than the L1 and the points visit it in no particular order.
class CellTable {
 public:
  explicit CellTable(int64_t max_entries) {
    int64_t capacity = 16;
    while (capacity < 2 * max_entries) capacity <<= 1;
    entries_.assign(capacity, Entry{});
    mask_ = static_cast<uint64_t>(capacity - 1);
  }
  void clear() { std::fill(entries_.begin(), entries_.end(), Entry{}); }
  void prefetch(int64_t cell) const { __builtin_prefetch(&entries_[home(cell)]); }
  // The row of `cell`, or -1 when the cell has none.
  int64_t find(int64_t cell, uint64_t* slot) const {
    uint64_t h = home(cell);
    while (entries_[h].key != -1 && entries_[h].key != cell) h = (h + 1) & mask_;
    *slot = h;
    return entries_[h].key == cell ? entries_[h].row : -1;
  }
  void insert_at(uint64_t slot, int64_t cell, int64_t row) { entries_[slot] = Entry{cell, row}; }

 private:
  struct Entry {
    int64_t key = -1;
    int64_t row = 0;
  };
  uint64_t home(int64_t cell) const { return (static_cast<uint64_t>(cell) * 0x9E3779B97F4A7C15ull) >> 20 & mask_; }
  std::vector<Entry> entries_;
  uint64_t mask_;
};

// The points' cell indices, computed chunk by chunk by whichever thread claims a chunk first, so
// that the first-come pass can start on chunk 0 while other threads compute the later ones (the
// pass is sequential by definition; the cells were a parallel pass of their own before it).
class CellChunks {
 public:
  static constexpr int64_t kPoints = 16384;

  template <typename Compute>
  CellChunks(int64_t n, Compute compute)
      : n_(n), chunks_((n + kPoints - 1) / kPoints), cell_(new int64_t[std::max<int64_t>(n, 1)]),
        state_(new std::atomic<int>[std::max<int64_t>(chunks_, 1)]), compute_(std::move(compute)) {
    for (int64_t k = 0; k < chunks_; ++k) state_[k].store(kFree, std::memory_order_relaxed);
  }
  int64_t chunks() const { return chunks_; }
  // Computes chunk k unless another thread has claimed it.
  void try_compute(int64_t k) {
    int expected = kFree;
    if (!state_[k].compare_exchange_strong(expected, kClaimed, std::memory_order_acq_rel)) return;
    const int64_t begin = k * kPoints;
    compute_(begin, std::min(n_, begin + kPoints), cell_.get());
    state_[k].store(kDone, std::memory_order_release);
  }
  // Chunk k's cells, computed here if no thread has claimed them, else waited for (the thread that
  // claimed them is computing them: no deadlock, one thread alone computes every chunk itself).
  const int64_t* ready(int64_t k) {
    try_compute(k);
    while (state_[k].load(std::memory_order_acquire) != kDone) {
#if defined(__SSE2__)
      _mm_pause();
#endif
    }
    return cell_.get();
  }

 private:
  static constexpr int kFree = 0, kClaimed = 1, kDone = 2;
  const int64_t n_, chunks_;
  std::unique_ptr<int64_t[]> cell_;
  std::unique_ptr<std::atomic<int>[]> state_;
  std::function<void(int64_t, int64_t, int64_t*)> compute_;
};

// The first-come pass over the points of every sample, in order (`chunks` hands out the cells).
inline VoxelAssignment first_come(CellChunks& chunks, const VoxelizeProblem& problem, int64_t n) {
  const int64_t max_points = problem.max_points;
  VoxelAssignment a;
  const int64_t capacity = std::min<int64_t>(problem.capacity(), n);
  a.slot_point.reserve(capacity * max_points);
  a.row_count.reserve(capacity);
  a.row_cell.reserve(capacity);
  a.row_sample.reserve(capacity);
  int64_t largest_sample = 0;
  for (int64_t b = 0; b < problem.num_samples(); ++b)
    largest_sample = std::max(largest_sample, problem.offsets[b + 1] - problem.offsets[b]);
  CellTable table(std::min(largest_sample, problem.max_voxels));
  const int64_t* cell = nullptr;
  int64_t ready_end = 0;  // cell[i] is ready for i < ready_end
  for (int64_t b = 0; b < problem.num_samples(); ++b) {
    if (b > 0) table.clear();
    const int64_t first_row = a.num_rows;
    int64_t last_cell = -1, last_row = -1;  // LiDAR points come in runs through one cell
    constexpr int64_t kAhead = 16;           // points between a prefetch and its lookup
    const int64_t end = problem.offsets[b + 1];
    for (int64_t i = problem.offsets[b]; i < end; ++i) {
      if (i >= ready_end) {
        cell = chunks.ready(i / CellChunks::kPoints);
        ready_end = std::min(n, (i / CellChunks::kPoints + 1) * CellChunks::kPoints);
      }
      if (i + kAhead < std::min(end, ready_end) && cell[i + kAhead] >= 0) table.prefetch(cell[i + kAhead]);
      const int64_t c = cell[i];
      if (c < 0) continue;
      int64_t row = last_row;
      if (c != last_cell) {
        uint64_t slot;
        row = table.find(c, &slot);
        if (row < 0) {
          if (a.num_rows - first_row >= problem.max_voxels) continue;  // voxel dropped
          row = a.num_rows++;
          table.insert_at(slot, c, row);
          a.slot_point.resize(a.slot_point.size() + max_points, -1);
          a.row_count.push_back(0);
          a.row_cell.push_back(c);
          a.row_sample.push_back(b);
        }
        last_cell = c;
        last_row = row;
      }
      int32_t& count = a.row_count[row];
      if (count < max_points) a.slot_point[row * max_points + count++] = static_cast<int32_t>(i);
    }
    a.sample_voxels.push_back(static_cast<int32_t>(a.num_rows - first_row));
  }
  return a;
}

inline VoxelAssignment assign_voxels(const at::Tensor& points, const VoxelizeProblem& problem) {
  const int64_t n = points.size(0);
  const int64_t channels = points.size(1);
  VoxelAssignment a;
  AT_DISPATCH_FLOATING_TYPES_AND2(at::kHalf, at::kBFloat16, points.scalar_type(), "assign_voxels", [&] {
    using acc_t = at::opmath_type<scalar_t>;
    const auto grid = problem.grid.as<acc_t>();
    const scalar_t* p = points.const_data_ptr<scalar_t>();
    CellChunks chunks(n, [&](int64_t begin, int64_t end, int64_t* cell) {
      for (int64_t i = begin; i < end; ++i) {
        const scalar_t* q = p + i * channels;
        cell[i] = grid.cell_of(static_cast<acc_t>(q[0]), static_cast<acc_t>(q[1]), static_cast<acc_t>(q[2]));
      }
    });
    // One thread runs the pass (the first to arrive); the others compute chunks ahead of it.
    std::atomic<bool> pass_taken{false};
    const int64_t workers = std::max<int64_t>(1, std::min<int64_t>(at::get_num_threads(), chunks.chunks()));
    at::parallel_for(0, workers, 1, [&](int64_t, int64_t) {
      if (!pass_taken.exchange(true)) {
        a = first_come(chunks, problem, n);
      } else {
        for (int64_t k = 1; k < chunks.chunks(); ++k) chunks.try_compute(k);
      }
    });
  });
  return a;
}

// (b,) z, y, x of each row; rows from num_rows to coors.size(0) are padding (-1).
inline void write_coors(const VoxelAssignment& a, const GridSpec& grid, bool batched, int32_t* coors,
                        int64_t total_rows) {
  const int64_t columns = batched ? 4 : 3;
  for (int64_t r = 0; r < total_rows; ++r) {
    int32_t* out = coors + r * columns;
    if (r >= a.num_rows) {
      std::fill(out, out + columns, kPaddingCoor);
      continue;
    }
    const int64_t c = a.row_cell[r];
    if (batched) *out++ = static_cast<int32_t>(a.row_sample[r]);
    out[0] = static_cast<int32_t>(c / (grid.dims[0] * grid.dims[1]));
    out[1] = static_cast<int32_t>(c / grid.dims[0] % grid.dims[1]);
    out[2] = static_cast<int32_t>(c % grid.dims[0]);
  }
}

}  // namespace cpu
}  // namespace livip3d
