// CPU runtime pieces the kernels share: threads claiming work one task at a time, and zero-filled
// buffers straight from the operating system (fresh, or from a pool of kept mappings).
#pragma once

#include <ATen/Parallel.h>
#include <ATen/core/Tensor.h>
#include <ATen/ops/empty_strided.h>
#include <ATen/ops/from_blob.h>
#include <ATen/ops/zeros.h>

#include <algorithm>
#include <atomic>
#include <cstddef>
#include <cstdint>
#include <cstring>
#include <deque>
#include <memory>
#include <mutex>
#include <vector>

#if defined(__SSE2__)
#include <emmintrin.h>
#endif
#if defined(__linux__)
#include <sys/mman.h>
#endif

namespace livip3d {
namespace cpu {

// ------------------------------------------------------------------------------ claiming work
// The tasks 0 .. tasks - 1 of a call, handed out one at a time to whichever thread asks next. On
// a shared machine a thread can lose its core for a while: with at::parallel_for's static split
// the call then waits for that thread's whole share, here only for its current task.
class TaskQueue {
 public:
  explicit TaskQueue(int64_t tasks) : tasks_(tasks) {}
  // The next unclaimed task, or -1 when none is left.
  int64_t claim() {
    const int64_t task = next_.fetch_add(1, std::memory_order_relaxed);
    return task < tasks_ ? task : -1;
  }

 private:
  std::atomic<int64_t> next_{0};
  const int64_t tasks_;
};

// Runs worker(queue) on min(threads, tasks) threads at once, all claiming from one queue of
// `tasks` tasks (a worker keeps its per-thread state across the tasks it claims). Nothing runs
// when there are no tasks. The results must not depend on which thread runs which task.
template <typename Worker>
void parallel_workers(int64_t tasks, const Worker& worker) {
  if (tasks <= 0) return;
  TaskQueue queue(tasks);
  const int64_t workers = std::max<int64_t>(1, std::min<int64_t>(at::get_num_threads(), tasks));
  at::parallel_for(0, workers, 1, [&](int64_t, int64_t) { worker(queue); });
}

// Runs fn(task) for every task in [0, tasks), each thread taking the next task when it is done
// with one (parallel_workers without per-thread state).
template <typename Fn>
void parallel_tasks(int64_t tasks, const Fn& fn) {
  parallel_workers(tasks, [&](TaskQueue& queue) {
    for (int64_t task = queue.claim(); task >= 0; task = queue.claim()) fn(task);
  });
}

// ------------------------------------------------------------------------- zero-filled buffers
// The large gradients the backward kernels scatter into (the BEV map's 64 MiB, the camera
// features' ~190 MB) must come zeroed. An anonymous mapping comes zeroed, so there is no fill pass
// over it, and transparent huge pages are asked for, so the first touches fault in 2 MiB pages
// instead of 4 KiB ones (for 64 MiB, 32 faults instead of 16 Ki, which cost more than the fill) and
// the scatter's random updates miss the TLB less. The cost: when the kernel must compact memory to
// find huge pages, a call can stall (hundreds of ms were seen on a busy machine). Small buffers,
// other systems and a failed mapping fall back to at::zeros.
constexpr size_t kHugePage = size_t(2) << 20;

// Buffers of at least this many bytes come from mappings.
constexpr size_t kMinMappedBytes = 4 * kHugePage;

struct Mapping {
  void* base;     // nullptr: no mapping
  size_t length;  // bytes, a multiple of kHugePage
};

// length bytes (a multiple of kHugePage) of fresh zero pages starting on a huge-page boundary, with
// transparent huge pages asked for; {nullptr, 0} where that is not available.
inline Mapping map_zero_pages(size_t length) {
#if defined(__linux__) && defined(MADV_HUGEPAGE)
  void* raw = mmap(nullptr, length + kHugePage, PROT_READ | PROT_WRITE, MAP_PRIVATE | MAP_ANONYMOUS, -1, 0);
  if (raw == MAP_FAILED) return {nullptr, 0};
  // Trimmed to start on a huge-page boundary, so that all of it can be backed by huge pages.
  const uintptr_t start = (reinterpret_cast<uintptr_t>(raw) + kHugePage - 1) & ~(uintptr_t(kHugePage) - 1);
  const size_t head = start - reinterpret_cast<uintptr_t>(raw);
  if (head > 0) munmap(raw, head);
  munmap(reinterpret_cast<void*>(start + length), kHugePage - head);
  madvise(reinterpret_cast<void*>(start), length, MADV_HUGEPAGE);  // a hint only
  return {reinterpret_cast<void*>(start), length};
#else
  (void)length;
  return {nullptr, 0};
#endif
}

inline void unmap(const Mapping& m) {
#if defined(__linux__)
  if (m.base != nullptr) munmap(m.base, m.length);
#else
  (void)m;
#endif
}

inline size_t round_up(size_t n, size_t multiple) { return (n + multiple - 1) / multiple * multiple; }

// Mappings kept for reuse. Fresh pages cost a page fault each and the OS zeroes them about as fast
// as a memset; faulted in one by one from inside a scatter's random updates they cost much more.
// So a large gradient's memory is kept when it is freed, and the next backward of the same size
// zeroes it with streaming stores instead of mapping new pages. At most kKeep freed mappings wait
// (that memory stays reserved meanwhile).
class MappingPool {
 public:
  static constexpr size_t kKeep = 2;

  // Never destroyed: a gradient may be freed during static destruction.
  static MappingPool& get() {
    static MappingPool* pool = new MappingPool();
    return *pool;
  }

  // A mapping of length bytes (a multiple of kHugePage) starting on a huge-page boundary. *fresh:
  // new zero pages, else a pooled mapping with stale contents. base is nullptr where no mapping is
  // available.
  Mapping take(size_t length, bool* fresh) {
    *fresh = true;
    {
      std::lock_guard<std::mutex> lock(mutex_);
      for (auto it = free_.begin(); it != free_.end(); ++it) {
        if (it->length == length) {
          const Mapping m = *it;
          free_.erase(it);
          *fresh = false;
          return m;
        }
      }
    }
    return map_zero_pages(length);
  }

  void give(const Mapping& m) {
    std::lock_guard<std::mutex> lock(mutex_);
    free_.push_front(m);
    while (free_.size() > kKeep) {
      unmap(free_.back());
      free_.pop_back();
    }
  }

 private:
  std::mutex mutex_;
  std::deque<Mapping> free_;  // the most recently freed first
};

// Zeroes [d, d + n) with stores that bypass the caches (no read of the stale lines first).
inline void stream_zero(char* d, size_t n) {
#if defined(__SSE2__)
  size_t i = 0;
  for (; i < n && (reinterpret_cast<uintptr_t>(d + i) & 15) != 0; ++i) d[i] = 0;
  const __m128i zero = _mm_setzero_si128();
  for (; i + 16 <= n; i += 16) _mm_stream_si128(reinterpret_cast<__m128i*>(d + i), zero);
  for (; i < n; ++i) d[i] = 0;
  _mm_sfence();
#else
  std::memset(d, 0, n);
#endif
}

// A zeroed block of at least `bytes` bytes (rounded up to huge pages) from MappingPool, starting on
// a huge-page boundary, zeroed by all threads (or faulted in up front when fresh); the mapping goes
// back to the pool when the last copy of owner is gone. base is nullptr below kMinMappedBytes or
// where no mapping is available.
struct ZeroBlock {
  char* base = nullptr;
  std::shared_ptr<Mapping> owner;
};

inline ZeroBlock pooled_zero_block(size_t bytes) {
  constexpr size_t kPage = 4096;
  const size_t length = round_up(bytes, kHugePage);
  bool fresh = true;
  const Mapping m = bytes >= kMinMappedBytes ? MappingPool::get().take(length, &fresh) : Mapping{nullptr, 0};
  if (m.base == nullptr) return {};
  char* base = static_cast<char*>(m.base);
  parallel_tasks(static_cast<int64_t>(length / kHugePage), [&](int64_t chunk) {
    char* d = base + chunk * kHugePage;
    if (fresh) {
      // Fault the (zero) pages in now, all threads at once, rather than one by one in the scatter.
      for (size_t i = 0; i < kHugePage; i += kPage) d[i] = 0;
    } else {
      stream_zero(d, kHugePage);
    }
  });
  return {base, std::shared_ptr<Mapping>(new Mapping(m), [](Mapping* mapping) {
            MappingPool::get().give(*mapping);
            delete mapping;
          })};
}

// Contiguous zero tensors of the given sizes (or those of `like`), in the dtype of options: all in
// one pooled_zero_block when they are large together, else at::zeros each.
inline std::vector<at::Tensor> pooled_zeros(const std::vector<at::IntArrayRef>& sizes, const at::TensorOptions& options) {
  constexpr size_t kPage = 4096;
  const size_t elem = c10::elementSize(c10::typeMetaToScalarType(options.dtype()));
  std::vector<size_t> offsets;
  size_t total = 0;
  for (const at::IntArrayRef shape : sizes) {
    size_t numel = 1;
    for (const int64_t s : shape) numel *= static_cast<size_t>(s);
    offsets.push_back(total);
    total += round_up(numel * elem, kPage);
  }
  const ZeroBlock block = pooled_zero_block(total);
  std::vector<at::Tensor> out;
  for (size_t i = 0; i < sizes.size(); ++i) {
    if (block.base == nullptr) {
      out.push_back(at::zeros(sizes[i], options));
    } else {
      const std::shared_ptr<Mapping> owner = block.owner;
      out.push_back(at::from_blob(block.base + offsets[i], sizes[i], [owner](void*) {}, options));
    }
  }
  return out;
}

inline std::vector<at::Tensor> pooled_zeros(at::ArrayRef<at::Tensor> like, const at::TensorOptions& options) {
  std::vector<at::IntArrayRef> sizes;
  for (const at::Tensor& t : like) sizes.push_back(t.sizes());
  return pooled_zeros(sizes, options);
}

// One contiguous zero tensor of the given sizes, as pooled_zeros.
inline at::Tensor pooled_zero_tensor(at::IntArrayRef sizes, const at::TensorOptions& options) {
  return pooled_zeros(std::vector<at::IntArrayRef>{sizes}, options)[0];
}

// A zero tensor with the sizes and strides of the dense BEV map value, for its gradient (the BEV
// backwards), from pooled_zero_block: a backward per training step then zeroes kept memory instead of
// faulting in fresh pages. It starts 512 bytes (mod 4 KiB) after value's address: the backward
// stores to the gradient and loads value at the same offsets, which would otherwise alias in the
// low 12 address bits (neighbours are 0 or +-1 KiB apart mod 4 KiB, channels 128 bytes).
inline at::Tensor zeros_like_map(const at::Tensor& value, const at::TensorOptions& options) {
  const size_t shift = (reinterpret_cast<uintptr_t>(value.const_data_ptr()) + 512) & 4095;
  const size_t bytes = static_cast<size_t>(value.numel()) * c10::elementSize(c10::typeMetaToScalarType(options.dtype()));
  const ZeroBlock block = pooled_zero_block(shift + bytes);
  if (block.base == nullptr) return at::empty_strided(value.sizes(), value.strides(), options).zero_();
  const std::shared_ptr<Mapping> owner = block.owner;
  return at::from_blob(block.base + shift, value.sizes(), value.strides(), [owner](void*) {}, options);
}

}  // namespace cpu
}  // namespace livip3d
