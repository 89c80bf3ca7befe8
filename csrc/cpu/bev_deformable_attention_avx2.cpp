// The AVX2 + FMA build of the CPU bev_deformable_attention kernels (x86-64 with GCC): 32-byte
// vectors and explicit fused multiply-adds, no automatic contraction (so the sampling arithmetic is
// the same for every layout of value). Used where the CPU has AVX2 and FMA (use_avx2() in
// bev_deformable_attention_kernel.cpp, the host side).
//
// Everything that is not a kernel of this build (the standard library, ATen, the shared math,
// plan.h) is included before the target pragma, so that none of it is compiled for AVX2: an inline
// function of theirs compiled here would otherwise be an AVX2 copy the linker may pick for the
// whole library.
#include "bev_deformable_attention/plan.h"

#if LIVIP3D_BEV_X86
#include <immintrin.h>

#include <algorithm>
#include <cstdint>
#include <cstring>
#include <type_traits>
#include <vector>

#include "../common/bev_math.h"
#include "runtime.h"

#pragma GCC push_options
#pragma GCC target("avx2,fma")
#pragma GCC optimize("fp-contract=off")
#define LIVIP3D_BEV_ISA avx2
#define LIVIP3D_BEV_VEC_BYTES 32
#define LIVIP3D_BEV_FMA 1
#include "bev_deformable_attention/backward.h"
#include "bev_deformable_attention/forward.h"

namespace livip3d {
namespace bev_cpu {
namespace avx2 {
LIVIP3D_BEV_INSTANTIATE
}  // namespace avx2
}  // namespace bev_cpu
}  // namespace livip3d
#pragma GCC pop_options
#endif
