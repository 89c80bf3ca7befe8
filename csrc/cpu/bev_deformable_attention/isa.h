// The instruction set the kernel headers of this folder are compiled for, chosen by the translation
// unit that includes them (bev_deformable_attention_portable.cpp, bev_deformable_attention_avx2.cpp),
// which defines, before including any of them:
//   LIVIP3D_BEV_ISA        the namespace of that build's kernels (livip3d::bev_cpu::<ISA>),
//   LIVIP3D_BEV_VEC_BYTES  the vector width: 16 (SSE2 / NEON) or 32 (AVX2),
//   LIVIP3D_BEV_FMA        1 for explicit fused multiply-adds (AVX2 + FMA), else 0.
// Automatic contraction is off in every build (-std=c++20 implies -ffp-contract=off for GCC; the
// AVX2 unit says it again), so every rounding in the kernels is the one written.
#pragma once

#if !defined(LIVIP3D_BEV_ISA) || !defined(LIVIP3D_BEV_VEC_BYTES) || !defined(LIVIP3D_BEV_FMA)
#error "define LIVIP3D_BEV_ISA, LIVIP3D_BEV_VEC_BYTES and LIVIP3D_BEV_FMA before including the CPU BEV kernels"
#endif
#if LIVIP3D_BEV_VEC_BYTES != 16 && LIVIP3D_BEV_VEC_BYTES != 32
#error "LIVIP3D_BEV_VEC_BYTES must be 16 or 32"
#endif
#if LIVIP3D_BEV_FMA && LIVIP3D_BEV_VEC_BYTES != 32
#error "LIVIP3D_BEV_FMA needs 32-byte (AVX2) vectors"
#endif
