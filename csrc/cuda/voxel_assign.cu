// First-come voxel assignment on the GPU (see voxel_assign.cuh for the method).
#include <ATen/Dispatch.h>
#include <ATen/OpMathType.h>
#include <ATen/cuda/CUDAContext.h>
#include <c10/cuda/CUDAGuard.h>
#include <cub/cub.cuh>

#include "../common/pillar_math.h"
#include "cuda_helpers.cuh"
#include "voxel_assign.cuh"

namespace livip3d {
namespace cuda {
namespace {

// Sample boundaries travel as kernel parameters (capture-safe, no host-to-device copy); batches
// larger than one chunk take several launches.
constexpr int kChunkSamples = 64;
struct SampleChunk {
  int64_t offsets[kChunkSamples + 1];  // point offsets of samples first .. first + count
  int32_t first;
  int32_t count;
};

// Hash-table entries: (key << 32) | smallest point index of the key; all ones when empty (no key is
// all ones: check_hard_voxelize keeps keys below UINT32_MAX).
using Entry = unsigned long long;
constexpr Entry kEmpty = ~Entry(0);

__device__ __forceinline__ uint32_t hash_of(uint32_t key, uint32_t mask) {
  key ^= key >> 16;  // murmur3's finalizer: neighbouring cells spread over the table
  key *= 0x85ebca6bu;
  key ^= key >> 13;
  key *= 0xc2b2ae35u;
  key ^= key >> 16;
  return key & mask;
}

// Step 1: the key of each point, and its cell's table slot (-1 when dropped).
template <typename scalar_t>
__global__ void insert_points(const scalar_t* __restrict__ points, int64_t channels,
                              VoxelGrid<at::opmath_type<scalar_t>> grid, SampleChunk chunk, uint32_t num_cells,
                              uint32_t sentinel, Entry* __restrict__ table, uint32_t mask,
                              uint32_t* __restrict__ keys, int32_t* __restrict__ slots) {
  using acc_t = at::opmath_type<scalar_t>;
  const int64_t begin = chunk.offsets[0];
  LIVIP3D_KERNEL_LOOP(j, chunk.offsets[chunk.count] - begin) {
    const int64_t i = begin + j;
    int s = 0;
    while (i >= chunk.offsets[s + 1]) ++s;  // samples per chunk are few; empty ones are skipped
    const scalar_t* p = points + i * channels;
    const int64_t cell = grid.cell_of(static_cast<acc_t>(p[0]), static_cast<acc_t>(p[1]),
                                      static_cast<acc_t>(p[2]));
    if (cell < 0) {
      keys[i] = sentinel;
      slots[i] = -1;
      continue;
    }
    const uint32_t key = static_cast<uint32_t>(chunk.first + s) * num_cells + static_cast<uint32_t>(cell);
    const Entry entry = (static_cast<Entry>(key) << 32) | static_cast<uint32_t>(i);
    uint32_t h = hash_of(key, mask);
    while (true) {  // linear probing; the table is at least twice the points
      const Entry prev = atomicCAS(table + h, kEmpty, entry);
      if (prev == kEmpty) break;
      if (static_cast<uint32_t>(prev >> 32) == key) {
        if (prev > entry) atomicMin(table + h, entry);
        break;
      }
      h = (h + 1) & mask;
    }
    keys[i] = key;
    slots[i] = static_cast<int32_t>(h);
  }
}

// Step 2: a point is its voxel's head when it holds its cell's smallest index.
__global__ void flag_heads(const int32_t* __restrict__ slots, const Entry* __restrict__ table, int64_t n,
                           int32_t* __restrict__ head_flag) {
  LIVIP3D_KERNEL_LOOP(i, n) {
    const int32_t slot = slots[i];
    head_flag[i] = slot >= 0 && static_cast<uint32_t>(table[slot]) == static_cast<uint32_t>(i);
  }
  if (blockIdx.x == 0 && threadIdx.x == 0) head_flag[n] = 0;  // so that rank[n] counts every head
}

// One thread walks the chunk's samples: ranks are per sample, rows sample by sample.
__global__ void layout_samples(const int32_t* __restrict__ rank, SampleChunk chunk, int64_t max_voxels,
                               int32_t* __restrict__ sample_first_rank, int32_t* __restrict__ sample_rows,
                               int32_t* __restrict__ num_voxels) {
  if (chunk.first == 0) sample_rows[0] = 0;
  for (int s = 0; s < chunk.count; ++s) {
    const int b = chunk.first + s;
    const int32_t first = rank[chunk.offsets[s]];
    const int64_t kept = min(static_cast<int64_t>(rank[chunk.offsets[s + 1]] - first), max_voxels);
    sample_first_rank[b] = first;
    num_voxels[b] = static_cast<int32_t>(kept);
    sample_rows[b + 1] = sample_rows[b] + static_cast<int32_t>(kept);
  }
}

// Step 3: the output row of each point (dropped_row when its point or its voxel is dropped); heads
// also record their row's key (and cell).
__global__ void assign_rows(const uint32_t* __restrict__ keys, const int32_t* __restrict__ slots,
                            const Entry* __restrict__ table, const int32_t* __restrict__ rank,
                            const int32_t* __restrict__ sample_first_rank, const int32_t* __restrict__ sample_rows,
                            int64_t n, uint32_t num_cells, int64_t max_voxels, uint32_t dropped_row,
                            uint32_t* __restrict__ rows, int32_t* __restrict__ index, int32_t* __restrict__ row_key,
                            int32_t* __restrict__ cell_rows) {
  LIVIP3D_KERNEL_LOOP(i, n) {
    const int32_t slot = slots[i];
    uint32_t row = dropped_row;
    if (slot >= 0) {
      const uint32_t key = keys[i];
      const uint32_t head = static_cast<uint32_t>(table[slot]);
      const uint32_t b = key / num_cells;
      const int64_t local = rank[head] - sample_first_rank[b];
      if (local < max_voxels) {
        row = static_cast<uint32_t>(sample_rows[b] + local);
        if (head == static_cast<uint32_t>(i)) {
          row_key[row] = static_cast<int32_t>(key);
          if (cell_rows != nullptr) cell_rows[key] = static_cast<int32_t>(row);
        }
      }
    }
    rows[i] = row;
    index[i] = static_cast<int32_t>(i);
  }
}

// After the sort: where each row's run starts.
__global__ void mark_row_starts(const uint32_t* __restrict__ sorted_rows, int64_t n, uint32_t dropped_row,
                                int32_t* __restrict__ row_start) {
  LIVIP3D_KERNEL_LOOP(p, n) {
    const uint32_t row = sorted_rows[p];
    if (row != dropped_row && (p == 0 || sorted_rows[p - 1] != row)) row_start[row] = static_cast<int32_t>(p);
  }
}

std::vector<SampleChunk> chunks_of(const VoxelizeProblem& problem) {
  std::vector<SampleChunk> chunks;
  for (int64_t first = 0; first < problem.num_samples(); first += kChunkSamples) {
    SampleChunk c{};
    c.first = static_cast<int32_t>(first);
    c.count = static_cast<int32_t>(std::min<int64_t>(kChunkSamples, problem.num_samples() - first));
    for (int s = 0; s <= c.count; ++s) c.offsets[s] = problem.offsets[first + s];
    chunks.push_back(c);
  }
  return chunks;
}

int bit_length(uint64_t v) { return v == 0 ? 1 : 64 - __builtin_clzll(v); }

template <typename T>
T* typed(at::Tensor& t) {
  return reinterpret_cast<T*>(t.data_ptr());
}

}  // namespace

VoxelOrder order_voxels(const at::Tensor& points, const VoxelizeProblem& problem, at::Tensor* cell_rows,
                        RowCountReadback* readback) {
  const int64_t n = points.size(0);
  const int64_t num_samples = problem.num_samples();
  const uint32_t num_cells = static_cast<uint32_t>(problem.grid.num_cells());
  const uint32_t sentinel = static_cast<uint32_t>(num_samples) * num_cells;
  cudaStream_t stream = at::cuda::getCurrentCUDAStream();
  const auto i32 = points.options().dtype(at::kInt);
  VoxelOrder order;
  order.dropped_row = static_cast<uint32_t>(problem.capacity());
  order.sorted_rows = at::empty({n}, i32);
  order.sorted_index = at::empty({n}, i32);
  order.row_start = at::empty({problem.capacity()}, i32);
  order.row_key = at::empty({problem.capacity()}, i32);
  order.sample_rows = at::empty({num_samples + 1}, i32);
  order.num_voxels = at::empty({num_samples}, i32);
  at::Tensor keys = at::empty({n}, i32), slots = at::empty({n}, i32), head_flag = at::empty({n + 1}, i32);
  at::Tensor rank = at::empty({n + 1}, i32), sample_first_rank = at::empty({num_samples}, i32);
  const int table_bits = std::max(10, bit_length(static_cast<uint64_t>(std::max<int64_t>(2 * n - 1, 1))));
  at::Tensor table = at::empty({int64_t(1) << table_bits}, points.options().dtype(at::kLong));
  C10_CUDA_CHECK(cudaMemsetAsync(table.data_ptr(), 0xFF, table.nbytes(), stream));
  const uint32_t mask = static_cast<uint32_t>((uint64_t(1) << table_bits) - 1);
  const auto chunks = chunks_of(problem);

  AT_DISPATCH_FLOATING_TYPES_AND2(at::kHalf, at::kBFloat16, points.scalar_type(), "order_voxels", [&] {
    const auto grid = problem.grid.as<at::opmath_type<scalar_t>>();
    for (const auto& chunk : chunks) {
      const int64_t work = chunk.offsets[chunk.count] - chunk.offsets[0];
      if (work == 0) continue;
      insert_points<scalar_t><<<blocks_for(work), kThreads, 0, stream>>>(
          points.const_data_ptr<scalar_t>(), points.size(1), grid, chunk, num_cells, sentinel, typed<Entry>(table),
          mask, typed<uint32_t>(keys), slots.mutable_data_ptr<int32_t>());
      C10_CUDA_KERNEL_LAUNCH_CHECK();
    }
  });
  flag_heads<<<blocks_for(n), kThreads, 0, stream>>>(slots.const_data_ptr<int32_t>(), typed<Entry>(table), n,
                                                     head_flag.mutable_data_ptr<int32_t>());
  C10_CUDA_KERNEL_LAUNCH_CHECK();

  at::Tensor rows = at::empty({n}, i32), index = at::empty({n}, i32);
  size_t sort_bytes = 0, scan_bytes = 0;
  const int end_bit = bit_length(order.dropped_row);
  C10_CUDA_CHECK(cub::DeviceRadixSort::SortPairs(nullptr, sort_bytes, typed<uint32_t>(rows),
                                                 typed<uint32_t>(order.sorted_rows), typed<int32_t>(index),
                                                 typed<int32_t>(order.sorted_index), static_cast<int>(n), 0, end_bit,
                                                 stream));
  C10_CUDA_CHECK(cub::DeviceScan::ExclusiveSum(nullptr, scan_bytes, typed<int32_t>(head_flag), typed<int32_t>(rank),
                                               static_cast<int>(n + 1), stream));
  at::Tensor temp = scratch(static_cast<int64_t>(std::max(sort_bytes, scan_bytes)), points);
  C10_CUDA_CHECK(cub::DeviceScan::ExclusiveSum(temp.data_ptr(), scan_bytes, typed<int32_t>(head_flag),
                                               typed<int32_t>(rank), static_cast<int>(n + 1), stream));
  for (const auto& chunk : chunks) {
    layout_samples<<<1, 1, 0, stream>>>(rank.const_data_ptr<int32_t>(), chunk, problem.max_voxels,
                                        sample_first_rank.mutable_data_ptr<int32_t>(),
                                        order.sample_rows.mutable_data_ptr<int32_t>(),
                                        order.num_voxels.mutable_data_ptr<int32_t>());
    C10_CUDA_KERNEL_LAUNCH_CHECK();
  }
  if (readback != nullptr) {
    readback->host = at::empty({1}, at::TensorOptions().dtype(at::kInt).pinned_memory(true));
    C10_CUDA_CHECK(cudaMemcpyAsync(readback->host.mutable_data_ptr<int32_t>(),
                                   order.sample_rows.const_data_ptr<int32_t>() + num_samples, sizeof(int32_t),
                                   cudaMemcpyDeviceToHost, stream));
    readback->ready.record(at::cuda::getCurrentCUDAStream());
  }
  if (n == 0) return order;
  assign_rows<<<blocks_for(n), kThreads, 0, stream>>>(
      typed<uint32_t>(keys), slots.const_data_ptr<int32_t>(), typed<Entry>(table), rank.const_data_ptr<int32_t>(),
      sample_first_rank.const_data_ptr<int32_t>(), order.sample_rows.const_data_ptr<int32_t>(), n, num_cells,
      problem.max_voxels, order.dropped_row, typed<uint32_t>(rows), index.mutable_data_ptr<int32_t>(),
      order.row_key.mutable_data_ptr<int32_t>(), cell_rows ? cell_rows->mutable_data_ptr<int32_t>() : nullptr);
  C10_CUDA_KERNEL_LAUNCH_CHECK();
  C10_CUDA_CHECK(cub::DeviceRadixSort::SortPairs(temp.data_ptr(), sort_bytes, typed<uint32_t>(rows),
                                                 typed<uint32_t>(order.sorted_rows), typed<int32_t>(index),
                                                 typed<int32_t>(order.sorted_index), static_cast<int>(n), 0, end_bit,
                                                 stream));
  mark_row_starts<<<blocks_for(n), kThreads, 0, stream>>>(typed<uint32_t>(order.sorted_rows), n, order.dropped_row,
                                                          order.row_start.mutable_data_ptr<int32_t>());
  C10_CUDA_KERNEL_LAUNCH_CHECK();
  return order;
}

}  // namespace cuda
}  // namespace livip3d
