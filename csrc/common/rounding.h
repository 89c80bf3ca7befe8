// Arithmetic whose rounding must not depend on the compiler, shared by the CPU and CUDA kernels
// (and the loop-unrolling macro the shared math uses).
#pragma once

#include <c10/macros/Macros.h>

// Loop unrolling for nvcc; host compilers unroll these short loops themselves.
#if defined(__CUDACC__)
#define LIVIP3D_UNROLL _Pragma("unroll")
#else
#define LIVIP3D_UNROLL
#endif

namespace livip3d {

// IEEE multiply and add, never contracted into a fused multiply-add: nvcc contracts a * b + c into
// one FMA by default, gcc on x86-64 does not, and the pure-torch references never do (a contracted
// product could move a point across a voxel or image bound relative to the reference).
C10_HOST_DEVICE inline float mul_rn(float a, float b) {
#if defined(__CUDA_ARCH__)
  return __fmul_rn(a, b);
#else
  return a * b;
#endif
}
C10_HOST_DEVICE inline double mul_rn(double a, double b) {
#if defined(__CUDA_ARCH__)
  return __dmul_rn(a, b);
#else
  return a * b;
#endif
}
C10_HOST_DEVICE inline float add_rn(float a, float b) {
#if defined(__CUDA_ARCH__)
  return __fadd_rn(a, b);
#else
  return a + b;
#endif
}
C10_HOST_DEVICE inline double add_rn(double a, double b) {
#if defined(__CUDA_ARCH__)
  return __dadd_rn(a, b);
#else
  return a + b;
#endif
}

}  // namespace livip3d
