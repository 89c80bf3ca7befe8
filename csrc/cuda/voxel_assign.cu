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

template <typename scalar_t>
__global__ void compute_keys(const scalar_t* __restrict__ points, int64_t channels,
                             VoxelGrid<at::opmath_type<scalar_t>> grid, SampleChunk chunk,
                             uint32_t num_cells, uint32_t sentinel, int32_t* __restrict__ keys,
                             int32_t* __restrict__ index) {
  using acc_t = at::opmath_type<scalar_t>;
  const int64_t begin = chunk.offsets[0];
  LIVIP3D_KERNEL_LOOP(j, chunk.offsets[chunk.count] - begin) {
    const int64_t i = begin + j;
    int s = 0;
    while (i >= chunk.offsets[s + 1]) ++s;  // samples per chunk are few; empty ones are skipped
    const scalar_t* p = points + i * channels;
    const int64_t cell = grid.cell_of(static_cast<acc_t>(p[0]), static_cast<acc_t>(p[1]),
                                      static_cast<acc_t>(p[2]));
    const uint32_t key =
        cell < 0 ? sentinel : static_cast<uint32_t>(chunk.first + s) * num_cells + static_cast<uint32_t>(cell);
    keys[i] = static_cast<int32_t>(key);
    index[i] = static_cast<int32_t>(i);
  }
}

__global__ void mark_heads(const uint32_t* __restrict__ sorted_keys, const int32_t* __restrict__ sorted_index,
                           int64_t n, uint32_t sentinel, int32_t* __restrict__ head_flag,
                           int32_t* __restrict__ head_pos) {
  LIVIP3D_KERNEL_LOOP(p, n) {
    const uint32_t key = sorted_keys[p];
    const bool head = key != sentinel && (p == 0 || sorted_keys[p - 1] != key);
    const int32_t i = sorted_index[p];
    head_flag[i] = head;
    head_pos[i] = static_cast<int32_t>(p);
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

__global__ void fill_rows(const int32_t* __restrict__ head_flag, const int32_t* __restrict__ head_pos,
                          const int32_t* __restrict__ rank, const uint32_t* __restrict__ sorted_keys,
                          const int32_t* __restrict__ sample_first_rank, const int32_t* __restrict__ sample_rows,
                          int64_t n, uint32_t num_cells, int64_t max_voxels, int64_t rows,
                          int32_t* __restrict__ row_start, int32_t* __restrict__ row_key,
                          int32_t* __restrict__ cell_rows) {
  LIVIP3D_KERNEL_LOOP(i, n) {
    if (!head_flag[i]) continue;
    const int32_t pos = head_pos[i];
    const uint32_t key = sorted_keys[pos];
    const uint32_t b = key / num_cells;
    const int64_t local = rank[i] - sample_first_rank[b];
    if (local >= max_voxels) continue;
    const int64_t row = sample_rows[b] + local;
    if (row >= rows) continue;
    row_start[row] = pos;
    row_key[row] = static_cast<int32_t>(key);
    if (cell_rows != nullptr) cell_rows[key] = static_cast<int32_t>(row);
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

int bit_length(uint32_t v) { return v == 0 ? 1 : 32 - __builtin_clz(v); }

}  // namespace

VoxelOrder order_voxels(const at::Tensor& points, const VoxelizeProblem& problem) {
  const int64_t n = points.size(0);
  const int64_t num_samples = problem.num_samples();
  const uint32_t num_cells = static_cast<uint32_t>(problem.grid.num_cells());
  cudaStream_t stream = at::cuda::getCurrentCUDAStream();
  const auto i32 = points.options().dtype(at::kInt);
  VoxelOrder order;
  order.sentinel = static_cast<uint32_t>(num_samples) * num_cells;
  at::Tensor keys = at::empty({n}, i32), index = at::empty({n}, i32);
  order.sorted_keys = at::empty({n}, i32);
  order.sorted_index = at::empty({n}, i32);
  order.head_pos = at::empty({n}, i32);
  order.rank = at::empty({n + 1}, i32);
  order.sample_first_rank = at::empty({num_samples}, i32);
  order.sample_rows = at::empty({num_samples + 1}, i32);
  order.num_voxels = at::empty({num_samples}, i32);
  const auto chunks = chunks_of(problem);

  AT_DISPATCH_FLOATING_TYPES_AND2(at::kHalf, at::kBFloat16, points.scalar_type(), "order_voxels", [&] {
    const auto grid = problem.grid.as<at::opmath_type<scalar_t>>();
    for (const auto& chunk : chunks) {
      const int64_t work = chunk.offsets[chunk.count] - chunk.offsets[0];
      if (work == 0) continue;
      compute_keys<scalar_t><<<blocks_for(work), kThreads, 0, stream>>>(
          points.const_data_ptr<scalar_t>(), points.size(1), grid, chunk, num_cells, order.sentinel,
          keys.mutable_data_ptr<int32_t>(), index.mutable_data_ptr<int32_t>());
      C10_CUDA_KERNEL_LAUNCH_CHECK();
    }
  });

  auto* keys_in = reinterpret_cast<uint32_t*>(keys.mutable_data_ptr<int32_t>());
  auto* keys_out = reinterpret_cast<uint32_t*>(order.sorted_keys.mutable_data_ptr<int32_t>());
  int32_t* index_in = index.mutable_data_ptr<int32_t>();
  int32_t* index_out = order.sorted_index.mutable_data_ptr<int32_t>();
  at::Tensor head_flag = at::empty({n + 1}, i32);
  const int end_bit = bit_length(order.sentinel);
  size_t sort_bytes = 0, scan_bytes = 0;
  C10_CUDA_CHECK(cub::DeviceRadixSort::SortPairs(nullptr, sort_bytes, keys_in, keys_out, index_in, index_out,
                                                 static_cast<int>(n), 0, end_bit, stream));
  C10_CUDA_CHECK(cub::DeviceScan::ExclusiveSum(nullptr, scan_bytes, head_flag.data_ptr<int32_t>(),
                                               order.rank.data_ptr<int32_t>(), static_cast<int>(n + 1), stream));
  at::Tensor temp = scratch(static_cast<int64_t>(std::max(sort_bytes, scan_bytes)), points);
  if (n > 0) {
    C10_CUDA_CHECK(cub::DeviceRadixSort::SortPairs(temp.data_ptr(), sort_bytes, keys_in, keys_out, index_in,
                                                   index_out, static_cast<int>(n), 0, end_bit, stream));
  }
  mark_heads<<<blocks_for(n), kThreads, 0, stream>>>(keys_out, index_out, n, order.sentinel,
                                                     head_flag.mutable_data_ptr<int32_t>(),
                                                     order.head_pos.mutable_data_ptr<int32_t>());
  C10_CUDA_KERNEL_LAUNCH_CHECK();
  C10_CUDA_CHECK(cub::DeviceScan::ExclusiveSum(temp.data_ptr(), scan_bytes, head_flag.data_ptr<int32_t>(),
                                               order.rank.data_ptr<int32_t>(), static_cast<int>(n + 1), stream));
  for (const auto& chunk : chunks) {
    layout_samples<<<1, 1, 0, stream>>>(order.rank.const_data_ptr<int32_t>(), chunk, problem.max_voxels,
                                        order.sample_first_rank.mutable_data_ptr<int32_t>(),
                                        order.sample_rows.mutable_data_ptr<int32_t>(),
                                        order.num_voxels.mutable_data_ptr<int32_t>());
    C10_CUDA_KERNEL_LAUNCH_CHECK();
  }
  order.head_flag = head_flag;
  return order;
}

void build_rows(const VoxelOrder& order, const VoxelizeProblem& problem, at::Tensor& row_start,
                at::Tensor& row_key, at::Tensor* cell_rows) {
  const int64_t n = order.sorted_keys.size(0);
  if (n == 0) return;
  cudaStream_t stream = at::cuda::getCurrentCUDAStream();
  fill_rows<<<blocks_for(n), kThreads, 0, stream>>>(
      order.head_flag.const_data_ptr<int32_t>(), order.head_pos.const_data_ptr<int32_t>(),
      order.rank.const_data_ptr<int32_t>(),
      reinterpret_cast<const uint32_t*>(order.sorted_keys.const_data_ptr<int32_t>()),
      order.sample_first_rank.const_data_ptr<int32_t>(), order.sample_rows.const_data_ptr<int32_t>(), n,
      static_cast<uint32_t>(problem.grid.num_cells()), problem.max_voxels, row_start.size(0),
      row_start.mutable_data_ptr<int32_t>(), row_key.mutable_data_ptr<int32_t>(),
      cell_rows ? cell_rows->mutable_data_ptr<int32_t>() : nullptr);
  C10_CUDA_KERNEL_LAUNCH_CHECK();
}

}  // namespace cuda
}  // namespace livip3d
