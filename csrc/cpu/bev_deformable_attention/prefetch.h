// Software prefetch of the value (and value-gradient) lines a bilinear sample of one head touches,
// for the CPU bev_deformable_attention kernels, which are bound by memory latency. Compiled once per
// instruction set (isa.h).
#pragma once

#include <cstdint>

#include "../../common/bev_math.h"
#include "isa.h"

namespace livip3d {
namespace bev_cpu {
namespace LIVIP3D_BEV_ISA {

// Calls fn(line) for the value lines a bilinear sample of the head's D channels touches: every
// 64-byte line of the d_n contiguous channels (channels-last) or one address per channel plane,
// at each valid neighbour (a line two neighbours share comes twice).
template <typename T, typename acc_t, typename Fn>
inline void for_each_sample_line(const bev::Bilinear<acc_t>& bil, const T* vh, int64_t channel_stride, int64_t d_n,
                                 Fn&& fn) {
  for (int c = 0; c < 4; ++c) {
    if (!bil.valid[c]) continue;
    const T* src = vh + bil.offset[c];
    if (channel_stride == 1) {
      const uintptr_t last = reinterpret_cast<uintptr_t>(src + d_n - 1);
      for (uintptr_t a = reinterpret_cast<uintptr_t>(src) & ~uintptr_t(63); a <= last; a += 64) {
        fn(reinterpret_cast<const char*>(a));
      }
    } else {
      for (int64_t d = 0; d < d_n; ++d) fn(reinterpret_cast<const char*>(src + d * channel_stride));
    }
  }
}

// Asks the cache for the value lines a bilinear sample will read (and, in the backward, with
// write intent for the value-gradient lines it will update).
template <typename T, typename acc_t>
inline void prefetch_sample(const bev::Bilinear<acc_t>& bil, const T* vh, int64_t channel_stride, int64_t d_n) {
  for_each_sample_line(bil, vh, channel_stride, d_n, [](const char* line) { __builtin_prefetch(line); });
}

template <typename T, typename acc_t>
inline void prefetch_sample_write(const bev::Bilinear<acc_t>& bil, T* gh, int64_t channel_stride, int64_t d_n) {
  for_each_sample_line(bil, gh, channel_stride, d_n, [](const char* line) { __builtin_prefetch(line, 1); });
}

// The value lines of one task's samples (channels-last map), issued one per tick() during the MLP
// of an earlier task instead of all at once: a burst of ~40 prefetches fills the core's line fill
// buffers and the pipeline then stalls on the prefetches behind them (profiled: the time sat on the
// sample loads, and ahead 0 and ahead 8 measured the same), while one per MLP step lets the compute
// run between them. Prefetching into L2 (t1 / t2) measured no better.
struct LinePrefetch {
  static constexpr int kMax = 256;
  const char* line[kMax];
  int n = 0, i = 0;
  inline void operator()() {
    if (i < n) __builtin_prefetch(line[i++]);
  }
  // Issues whatever is still pending.
  inline void drain() {
    while (i < n) __builtin_prefetch(line[i++]);
  }
  // Queues the lines of a sample of d_n contiguous elements at each valid neighbour (the caller
  // drained the previous list), skipping a line equal to the one queued just before.
  template <typename T, typename acc_t>
  inline void add(const bev::Bilinear<acc_t>& bil, const T* vh, int64_t d_n) {
    for_each_sample_line(bil, vh, 1, d_n, [&](const char* a) {
      if (n == kMax) return;  // a prefetch is only a hint
      if (n > 0 && line[n - 1] == a) return;
      line[n++] = a;
    });
  }
};

}  // namespace LIVIP3D_BEV_ISA
}  // namespace bev_cpu
}  // namespace livip3d
