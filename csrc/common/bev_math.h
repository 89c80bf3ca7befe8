// Math of the deformable BEV attention (docs/design.md §9) shared by the CPU and CUDA kernels: the bounded
// offsets, the grid clamp, bilinear border sampling (grid_sample's align_corners=False, border
// padding) with its gradient, the attention MLP's ReLU and the softmax over the sampling points.
// The formulas follow livip3d/reference/bev_deformable.py step by step, non-finite values included
// (see relu, border_axis and softmax_t).
#pragma once

#include <c10/macros/Macros.h>
#include <cmath>
#include <cstdint>

#include "rounding.h"  // LIVIP3D_UNROLL

namespace livip3d {
namespace bev {

// Sampling grids are clamped to [-kGridClamp, kGridClamp] (reference GRID_CLAMP), rounded once
// from double into the precision of the computation.
template <typename acc_t>
C10_HOST_DEVICE inline acc_t grid_clamp_limit() {
  return static_cast<acc_t>(1.0 - 1e-4);
}

template <typename acc_t>
C10_HOST_DEVICE inline acc_t clamp(acc_t x, acc_t lo, acc_t hi) {
  return x < lo ? lo : (x > hi ? hi : x);
}

// torch.clamp's gradient mask: 1 inside [lo, hi] (ends included), else 0.
template <typename acc_t>
C10_HOST_DEVICE inline bool clamp_passes(acc_t x, acc_t lo, acc_t hi) {
  return x >= lo && x <= hi;
}

// One bounded offset component in normalized units: (tanh(raw) * scale) * per_axis, per_axis being
// 2 / W for x and 2 / H for y. tanh_out receives tanh(raw) (the backward needs 1 - tanh^2).
template <typename acc_t>
C10_HOST_DEVICE inline acc_t bounded_offset(acc_t raw, acc_t scale, acc_t per_axis, acc_t* tanh_out) {
  const acc_t t = ::tanh(raw);
  *tanh_out = t;
  return (t * scale) * per_axis;
}

// border_axis and bilinear_border are always inlined: the CPU kernel's AVX2 build (its own target
// and fp-contract options) must compile them with its options, not call a default-ISA copy.
//
// One axis of a bilinear border sample: the pixel coordinate ((g + 1) * size - 1) / 2 clamped into
// [0, size - 1], its two neighbours i0 and i0 + 1 (the second one only when inside the map) with
// their weights, and d(pixel)/d(g): size / 2, or 0 where the border clamp is active (torch's
// clip_coordinates_set_grad).
template <typename acc_t>
struct BorderAxis {
  int64_t i0;
  acc_t w0, w1;     // weights of i0 and i0 + 1
  bool has1;        // i0 + 1 < size
  acc_t grad_mult;  // d(pixel coordinate) / d(normalized g)
};

template <typename acc_t>
C10_HOST_DEVICE C10_ALWAYS_INLINE BorderAxis<acc_t> border_axis(acc_t g, int64_t size) {
  const acc_t n = static_cast<acc_t>(size);
  acc_t x = ((g + acc_t(1)) * n - acc_t(1)) / acc_t(2);
  acc_t mult = n / acc_t(2);
  if (!(x >= acc_t(0))) {  // also catches NaN
    x = acc_t(0);
    mult = acc_t(0);
  } else if (x > n - acc_t(1)) {
    x = n - acc_t(1);
    mult = acc_t(0);
  }
  BorderAxis<acc_t> a;
  const acc_t f0 = ::floor(x);
  a.i0 = static_cast<int64_t>(f0);
  a.w1 = x - f0;
  a.w0 = acc_t(1) - a.w1;
  a.has1 = a.i0 + 1 < size;
  a.grad_mult = mult;
  return a;
}

// The four neighbours of a 2-D sample: element offsets y * row_stride + x * col_stride into one
// channel of the map (row_stride = W, col_stride = 1 for a contiguous (B, E, H, W) map; W * E and E
// for channels-last) and their weights (0 for a neighbour past the last row / column, whose offset
// is then that of i0, so it is never out of bounds).
template <typename acc_t>
struct Bilinear {
  int64_t offset[4];  // nw, ne, sw, se
  acc_t weight[4];
  bool valid[4];
  BorderAxis<acc_t> ax, ay;
};

template <typename acc_t>
C10_HOST_DEVICE C10_ALWAYS_INLINE Bilinear<acc_t> bilinear_border(acc_t gx, acc_t gy, int64_t height, int64_t width,
                                                       int64_t row_stride, int64_t col_stride) {
  Bilinear<acc_t> s;
  s.ax = border_axis(gx, width);
  s.ay = border_axis(gy, height);
  const int64_t x0 = s.ax.i0 * col_stride, y0 = s.ay.i0 * row_stride;
  const int64_t x1 = s.ax.has1 ? x0 + col_stride : x0;
  const int64_t y1 = s.ay.has1 ? y0 + row_stride : y0;
  s.offset[0] = y0 + x0;
  s.offset[1] = y0 + x1;
  s.offset[2] = y1 + x0;
  s.offset[3] = y1 + x1;
  s.valid[0] = true;
  s.valid[1] = s.ax.has1;
  s.valid[2] = s.ay.has1;
  s.valid[3] = s.ax.has1 && s.ay.has1;
  s.weight[0] = s.ax.w0 * s.ay.w0;
  s.weight[1] = s.valid[1] ? s.ax.w1 * s.ay.w0 : acc_t(0);
  s.weight[2] = s.valid[2] ? s.ax.w0 * s.ay.w1 : acc_t(0);
  s.weight[3] = s.valid[3] ? s.ax.w1 * s.ay.w1 : acc_t(0);
  return s;
}

// One channel of a sample; plane points at the channel's first value (row 0, column 0).
template <typename acc_t, typename scalar_t>
C10_HOST_DEVICE inline acc_t sample_channel(const Bilinear<acc_t>& s, const scalar_t* plane) {
  acc_t out = acc_t(0);
LIVIP3D_UNROLL
  for (int k = 0; k < 4; ++k) {
    if (s.valid[k]) out += s.weight[k] * static_cast<acc_t>(plane[s.offset[k]]);
  }
  return out;
}

// d(sample)/d(pixel x) and d(sample)/d(pixel y) of one channel, times the incoming gradient g:
// only neighbours inside the map contribute (as in grid_sampler_2d_backward).
template <typename acc_t, typename scalar_t>
C10_HOST_DEVICE inline void sample_channel_pixel_grad(const Bilinear<acc_t>& s, const scalar_t* plane, acc_t g,
                                                      acc_t* gix, acc_t* giy) {
  const acc_t v[4] = {
      s.valid[0] ? static_cast<acc_t>(plane[s.offset[0]]) : acc_t(0),
      s.valid[1] ? static_cast<acc_t>(plane[s.offset[1]]) : acc_t(0),
      s.valid[2] ? static_cast<acc_t>(plane[s.offset[2]]) : acc_t(0),
      s.valid[3] ? static_cast<acc_t>(plane[s.offset[3]]) : acc_t(0)};
  const acc_t wx0 = s.ax.w0, wx1 = s.ax.w1, wy0 = s.ay.w0, wy1 = s.ay.w1;
  *gix += g * ((v[1] - v[0]) * wy0 + (v[3] - v[2]) * wy1);
  *giy += g * ((v[2] - v[0]) * wx0 + (v[3] - v[1]) * wx1);
}

// The attention MLP's ReLU as torch.relu gives it for every input: NaN passes (a NaN sample,
// offset or weight must not become a plausible number), +inf stays, -inf and every v <= 0 give 0
// (+0, also for -0: the sign of a zero never reaches an output). relu_passes is its gradient mask
// (torch's threshold_backward): the upstream gradient passes where v is not <= 0, NaN included.
template <typename acc_t>
C10_HOST_DEVICE C10_ALWAYS_INLINE acc_t relu(acc_t v) {
  return v <= acc_t(0) ? acc_t(0) : v;
}

template <typename acc_t>
C10_HOST_DEVICE C10_ALWAYS_INLINE bool relu_passes(acc_t v) {
  return !(v <= acc_t(0));
}

// exp in the precision of acc_t: on the host std::exp (expf for float; the global ::exp may be the
// double function), on the device CUDA's overload (expf for float).
template <typename acc_t>
C10_HOST_DEVICE C10_ALWAYS_INLINE acc_t exp_acc(acc_t x) {
#if defined(__CUDA_ARCH__)
  return ::exp(x);
#else
  return std::exp(x);
#endif
}

// In place: logits[p] -> softmax over p of logits[p] / temperature. Non-finite logits give what
// torch.softmax gives: a NaN or a +inf logit (inf - inf) makes every weight of the row NaN, as do
// all -inf; some -inf among finite logits get weight 0.
template <typename acc_t>
C10_HOST_DEVICE C10_ALWAYS_INLINE void softmax_t(acc_t* logits, int64_t n, acc_t temperature) {
  acc_t top = logits[0] / temperature;
  for (int64_t p = 0; p < n; ++p) {
    logits[p] = logits[p] / temperature;
    top = logits[p] > top ? logits[p] : top;
  }
  acc_t total = acc_t(0);
  for (int64_t p = 0; p < n; ++p) {
    logits[p] = exp_acc(logits[p] - top);
    total += logits[p];
  }
  for (int64_t p = 0; p < n; ++p) logits[p] = logits[p] / total;
}

}  // namespace bev
}  // namespace livip3d
