// SIMD primitives of the CPU bev_deformable_attention kernels: GCC / Clang vector extension types
// of LIVIP3D_BEV_VEC_BYTES bytes with their loads, stores, ReLU and multiply-adds (explicit fused
// multiply-adds where LIVIP3D_BEV_FMA is 1), and tanh of many floats at once. Compiled once per
// instruction set (isa.h).
#pragma once

#include <cstdint>
#include <cstring>
#include <type_traits>

#include "isa.h"

#if LIVIP3D_BEV_FMA
#include <immintrin.h>
#endif

namespace livip3d {
namespace bev_cpu {
namespace LIVIP3D_BEV_ISA {

template <typename T>
struct Vecs {
  typedef T Vec __attribute__((vector_size(LIVIP3D_BEV_VEC_BYTES)));
  static constexpr int64_t kWidth = LIVIP3D_BEV_VEC_BYTES / static_cast<int64_t>(sizeof(T));
  static inline Vec load(const T* p) {
    Vec v;
    std::memcpy(&v, p, sizeof(Vec));
    return v;
  }
  static inline void store(T* p, Vec v) { std::memcpy(p, &v, sizeof(Vec)); }
  static inline Vec splat(T x) { return x - Vec{}; }  // x - 0 is x (also -0 and NaN)
  // bev::relu lane by lane: NaN passes (as torch.relu), -0 and every other v <= 0 give +0.
  static inline Vec relu(Vec v) { return v <= Vec{} ? Vec{} : v; }
  // relu of a hidden unit's lanes, 0 where live is 0 (MlpPacked's padding units).
  static inline Vec relu_live(Vec v, Vec live) { return (v <= Vec{}) | (live == Vec{}) ? Vec{} : v; }
  // a * b + c
  static inline Vec madd(Vec a, Vec b, Vec c) {
#if LIVIP3D_BEV_FMA
    if constexpr (std::is_same_v<T, float>) {
      return reinterpret_cast<Vec>(_mm256_fmadd_ps(reinterpret_cast<__m256>(a), reinterpret_cast<__m256>(b),
                                                   reinterpret_cast<__m256>(c)));
    } else {
      return reinterpret_cast<Vec>(_mm256_fmadd_pd(reinterpret_cast<__m256d>(a), reinterpret_cast<__m256d>(b),
                                                   reinterpret_cast<__m256d>(c)));
    }
#else
    return a * b + c;
#endif
  }
  static inline T hsum(Vec v) {
    T s = v[0];
    for (int64_t i = 1; i < kWidth; ++i) s += v[i];
    return s;
  }
};

// Scalar a * b + c with the rounding of Vecs::madd (one rounding where FMA is used).
template <typename T>
inline T madd1(T a, T b, T c) {
#if LIVIP3D_BEV_FMA
  if constexpr (std::is_same_v<T, float>) {
    return __builtin_fmaf(a, b, c);
  } else {
    return __builtin_fma(a, b, c);
  }
#else
  return a * b + c;
#endif
}

// Vectors per pass over the hidden units (or channels): the most, up to kMaxPass, that divide n / W.
template <typename T>
inline int pass_vectors(int64_t n) {
  constexpr int kMaxPass = 2;
  const int64_t v = n / Vecs<T>::kWidth;
  for (int r = kMaxPass; r > 1; r /= 2) {
    if (v % r == 0) return r;
  }
  return 1;
}

// tanh in the precision of acc_t (float: tanhf, not the double function).
template <typename acc_t>
inline acc_t tanh_acc(acc_t x) {
  return std::tanh(x);
}

// tanh of n floats, computed in double precision W / 2 at a time: 1 - 2 / (exp(2|x|) + 1) with the
// sign of x, |x| capped at 10 (tanh is 1 in float beyond 9.1), exp(y) = 2^k * exp(r) with
// |r| <= ln 2 / 2 and a degree-11 Taylor polynomial (relative error < 1e-14), and the series
// x - x^3 / 3 + 2 x^5 / 15 below |x| = 1e-3, where the subtraction would cancel; error well under
// the final rounding to float (libm's tanhf took a fifth of the forward).
inline void tanh_floats(const float* x, float* out, int64_t n) {
  typedef double Vd __attribute__((vector_size(LIVIP3D_BEV_VEC_BYTES)));
  typedef int64_t Vl __attribute__((vector_size(LIVIP3D_BEV_VEC_BYTES)));
  constexpr int64_t kW = LIVIP3D_BEV_VEC_BYTES / 8;
  const Vd zero = {}, one = 1.0 - zero, cap = 10.0 - zero, small = 1e-3 - zero;
  const Vd magic = 6755399441055744.0 - zero;  // 1.5 * 2^52: adding it rounds to an integer
  for (int64_t i0 = 0; i0 < n; i0 += kW) {
    Vd v = {};
    for (int64_t i = 0; i < kW && i0 + i < n; ++i) v[i] = static_cast<double>(x[i0 + i]);
    Vd a = v < zero ? -v : v;
    a = a > cap ? cap : a;
    const Vd y = a * 2.0;
    const Vd kd = y * 1.4426950408889634 + magic;
    const Vd k = kd - magic;
    const Vd r = (y - k * 0.693147180369123816490) - k * 1.90821492927058770002e-10;
    Vd p = 1.0 / 39916800.0 - zero;
    p = p * r + 1.0 / 3628800.0;
    p = p * r + 1.0 / 362880.0;
    p = p * r + 1.0 / 40320.0;
    p = p * r + 1.0 / 5040.0;
    p = p * r + 1.0 / 720.0;
    p = p * r + 1.0 / 120.0;
    p = p * r + 1.0 / 24.0;
    p = p * r + 1.0 / 6.0;
    p = p * r + 0.5;
    p = p * r + 1.0;
    p = p * r + 1.0;
    const Vl ki = reinterpret_cast<Vl>(kd) - reinterpret_cast<Vl>(magic);
    const Vd e = p * reinterpret_cast<Vd>((ki + 1023) << 52);
    Vd t = one - 2.0 / (e + one);
    const Vd a2 = a * a;
    const Vd series = a * (one + a2 * (a2 * (2.0 / 15.0) - 1.0 / 3.0));
    t = a < small ? series : t;
    t = v < zero ? -t : t;
    for (int64_t i = 0; i < kW && i0 + i < n; ++i) out[i0 + i] = static_cast<float>(t[i]);
  }
}

// tanh of n values in the precision of acc_t (the float build's tanh_floats, else tanh_acc), for
// the raw offsets of many tasks at once: tanh_floats is a polynomial whose latency, one task's 2P
// values at a time, was a fifth of the forward.
template <typename acc_t>
inline void tanh_range(const acc_t* raw, acc_t* out, int64_t n) {
  if constexpr (std::is_same_v<acc_t, float>) {
    if (n > 0) tanh_floats(raw, out, n);
  } else {
    for (int64_t i = 0; i < n; ++i) out[i] = tanh_acc(raw[i]);
  }
}

}  // namespace LIVIP3D_BEV_ISA
}  // namespace bev_cpu
}  // namespace livip3d
