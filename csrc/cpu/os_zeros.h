// Zero-filled CPU tensors straight from the operating system, for the large gradients the CPU
// backward kernels scatter into (the BEV map's 64 MiB, the camera features' ~190 MB).
//
// An anonymous mapping comes zeroed, so there is no fill pass over it; transparent huge pages are
// asked for, so the first touches fault in 2 MiB pages instead of 4 KiB ones (for a 64 MiB buffer 32
// faults instead of 16 Ki, which cost more than the fill) and the scatter's random updates miss the
// TLB less. The cost: when the kernel must compact memory to find huge pages, a call can stall (one
// of 589 ms was seen on a busy machine, against ~60 ms typical). Small tensors, other systems and a
// failed mapping fall back to at::zeros.
#pragma once

#include <ATen/core/Tensor.h>
#include <ATen/ops/empty_strided.h>
#include <ATen/ops/from_blob.h>
#include <ATen/ops/zeros.h>

#include <cstdint>

#if defined(__linux__)
#include <sys/mman.h>
#endif

namespace livip3d {
namespace cpu {

// A dense zero tensor of the given sizes and strides (which must describe a non-overlapping, dense
// layout). shift: the start's offset modulo 4 KiB from a huge-page boundary (to keep the buffer from
// aliasing another one in the low address bits; 0 for none).
inline at::Tensor os_zeros(at::IntArrayRef sizes, at::IntArrayRef strides, const at::TensorOptions& options,
                           uintptr_t shift = 0) {
  int64_t numel = 1;
  for (const int64_t s : sizes) numel *= s;
  const size_t bytes = static_cast<size_t>(numel) * c10::elementSize(c10::typeMetaToScalarType(options.dtype()));
#if defined(__linux__) && defined(MADV_HUGEPAGE)
  constexpr size_t kHuge = size_t(2) << 20;
  if (bytes >= 4 * kHuge) {
    const size_t length = bytes + 2 * kHuge;  // room to start on a huge-page boundary, plus the shift
    void* base = mmap(nullptr, length, PROT_READ | PROT_WRITE, MAP_PRIVATE | MAP_ANONYMOUS, -1, 0);
    if (base != MAP_FAILED) {
      const uintptr_t aligned = (reinterpret_cast<uintptr_t>(base) + kHuge - 1) & ~(uintptr_t(kHuge) - 1);
      madvise(reinterpret_cast<void*>(aligned), length - (aligned - reinterpret_cast<uintptr_t>(base)),
              MADV_HUGEPAGE);  // a hint only
      const uintptr_t start = aligned + (shift & 4095);
      return at::from_blob(
          reinterpret_cast<void*>(start), sizes, strides, [base, length](void*) { munmap(base, length); },
          options);
    }
  }
#endif
  return at::empty_strided(sizes, strides, options).zero_();
}

}  // namespace cpu
}  // namespace livip3d
