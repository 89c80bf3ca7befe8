// The portable build of the CPU bev_deformable_attention kernels: 16-byte vectors (SSE2 on x86-64,
// NEON on arm64), no fused multiply-adds. The host side is bev_deformable_attention_kernel.cpp.
#define LIVIP3D_BEV_ISA portable
#define LIVIP3D_BEV_VEC_BYTES 16
#define LIVIP3D_BEV_FMA 0
#include "bev_deformable_attention/backward.h"
#include "bev_deformable_attention/forward.h"

namespace livip3d {
namespace bev_cpu {
namespace portable {
LIVIP3D_BEV_INSTANTIATE
}  // namespace portable
}  // namespace bev_cpu
}  // namespace livip3d
