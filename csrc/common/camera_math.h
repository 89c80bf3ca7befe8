// Math of the multi-camera projection with masked bilinear sampling (docs/design.md §7), shared by the CPU
// and CUDA kernels: the projection and its validity mask, grid_sample's bilinear zero-padding
// sample (align_corners=False) with its gradient wrt the pixel position, and the masked softmax /
// sigmoid weights. Every step follows livip3d/reference/multi_camera.py operation by operation, so
// that the mask matches the reference bit for bit.
#pragma once

#include <c10/macros/Macros.h>
#include <cmath>
#include <cstdint>

#include "rounding.h"  // mul_rn, add_rn

namespace livip3d {
namespace camera {

template <typename acc_t>
C10_HOST_DEVICE inline bool is_finite(acc_t x) {
  return x - x == acc_t(0);  // false for NaN and +-inf; no dependence on <cmath> overloads on device
}

// De-normalization of a point: extent[axis] = max - min (rounded from double on the host) and
// low[axis] = min, both in the computation dtype.
template <typename acc_t>
struct Range {
  acc_t low[3], extent[3];
};

// One (query, camera) projection. (u, v, depth) are rows 0..2 of lidar2img @ [x, y, z, 1].
template <typename acc_t>
struct Projection {
  acc_t gx, gy;      // normalized grid position, meaningful only where valid
  acc_t px, py;      // pixel position u / depth, v / depth (valid pairs)
  acc_t depth;
  bool valid;        // finite point, depth > eps, -1 < gx < 1, -1 < gy < 1 (strict)
};

// The metric point of a normalized reference point; false when a coordinate is not finite (the
// point is then invalid in every camera and gets no gradient).
template <typename acc_t>
C10_HOST_DEVICE inline bool denormalize(const acc_t ref[3], const Range<acc_t>& range, acc_t point[3]) {
  bool finite = true;
  for (int axis = 0; axis < 3; ++axis) {
    finite = finite && is_finite(ref[axis]);
    point[axis] = add_rn(mul_rn(ref[axis], range.extent[axis]), range.low[axis]);
  }
  return finite;
}

// m: the camera's 4 x 4 lidar2img, row-major; height, width: the image size pixels are normalized by.
template <typename acc_t>
C10_HOST_DEVICE inline Projection<acc_t> project(const acc_t point[3], bool finite, const acc_t* m, acc_t eps,
                                                 acc_t height, acc_t width) {
  acc_t row[3];
  for (int r = 0; r < 3; ++r) {
    const acc_t* mr = m + 4 * r;
    row[r] = add_rn(add_rn(add_rn(mul_rn(mr[0], point[0]), mul_rn(mr[1], point[1])), mul_rn(mr[2], point[2])),
                    mr[3]);
  }
  Projection<acc_t> p;
  p.depth = row[2];
  const acc_t denominator = row[2] > eps ? row[2] : eps;  // max(depth, eps); NaN depth fails below anyway
  p.px = row[0] / denominator;
  p.py = row[1] / denominator;
  p.gx = add_rn(mul_rn(p.px / width, acc_t(2)), acc_t(-1));
  p.gy = add_rn(mul_rn(p.py / height, acc_t(2)), acc_t(-1));
  p.valid = finite && row[2] > eps && p.gx > acc_t(-1) && p.gx < acc_t(1) && p.gy > acc_t(-1) && p.gy < acc_t(1);
  return p;
}

// d(loss)/d(point) of a valid projection from d(loss)/d(gx), d(loss)/d(gy):
// gx = u / depth / W * 2 - 1, so d gx / d u = 2 / (W depth), d gx / d depth = -2 px / (W depth).
template <typename acc_t>
C10_HOST_DEVICE inline void project_backward(const Projection<acc_t>& p, const acc_t* m, acc_t height, acc_t width,
                                             acc_t grad_gx, acc_t grad_gy, acc_t grad_point[3]) {
  const acc_t tx = grad_gx * acc_t(2) / width;  // d(loss)/d(px)
  const acc_t ty = grad_gy * acc_t(2) / height;
  const acc_t gu = tx / p.depth;
  const acc_t gv = ty / p.depth;
  const acc_t gd = -(tx * p.px + ty * p.py) / p.depth;
  for (int c = 0; c < 3; ++c) grad_point[c] += gu * m[c] + gv * m[4 + c] + gd * m[8 + c];
}

// A bilinear zero-padding sample of one (H, W) plane at a normalized position (grid_sample,
// align_corners=False): the four neighbours nw, ne, sw, se with their offsets y * row + x * col
// (row = W, col = 1 in a contiguous plane) and weights, as torch's CPU kernel computes them; a
// neighbour outside the plane reads as 0.
template <typename acc_t>
struct Bilinear {
  int64_t offset[4];
  acc_t weight[4];
  bool inside[4];
  acc_t wx, wy;     // fractional parts x - floor(x), y - floor(y)
  acc_t scale_x, scale_y;  // d(pixel x) / d(gx) = W / 2, likewise y
};

template <typename acc_t>
C10_HOST_DEVICE inline Bilinear<acc_t> bilinear_zeros(acc_t gx, acc_t gy, int64_t height, int64_t width,
                                                      int64_t row, int64_t col) {
  Bilinear<acc_t> s;
  const acc_t fw = static_cast<acc_t>(width), fh = static_cast<acc_t>(height);
  // ((g + 1) * size - 1) / 2, written as torch's CPU kernel writes it (the same value bit for bit).
  const acc_t x = (gx + acc_t(1)) * (fw / acc_t(2)) - acc_t(0.5);
  const acc_t y = (gy + acc_t(1)) * (fh / acc_t(2)) - acc_t(0.5);
  const acc_t x0 = ::floor(x), y0 = ::floor(y);
  s.wx = x - x0;
  s.wy = y - y0;
  const acc_t e = acc_t(1) - s.wx, n = s.wy, so = acc_t(1) - s.wy;
  s.weight[0] = so * e;
  s.weight[1] = so * s.wx;
  s.weight[2] = n * e;
  s.weight[3] = n * s.wx;
  s.scale_x = fw / acc_t(2);
  s.scale_y = fh / acc_t(2);
  // A valid grid point lies in (-1, 1), so x0 and y0 are in [-1, size - 1]: int64 is safe.
  const int64_t ix = static_cast<int64_t>(x0), iy = static_cast<int64_t>(y0);
  const bool x_in0 = ix >= 0, x_in1 = ix + 1 < width, y_in0 = iy >= 0, y_in1 = iy + 1 < height;
  s.inside[0] = x_in0 && y_in0;
  s.inside[1] = x_in1 && y_in0;
  s.inside[2] = x_in0 && y_in1;
  s.inside[3] = x_in1 && y_in1;
  s.offset[0] = iy * row + ix * col;
  s.offset[1] = s.offset[0] + col;
  s.offset[2] = s.offset[0] + row;
  s.offset[3] = s.offset[2] + col;
  return s;
}

// The same for a contiguous plane: offsets y * W + x.
template <typename acc_t>
C10_HOST_DEVICE inline Bilinear<acc_t> bilinear_zeros(acc_t gx, acc_t gy, int64_t height, int64_t width) {
  return bilinear_zeros(gx, gy, height, width, width, int64_t(1));
}

template <typename acc_t, typename scalar_t>
C10_HOST_DEVICE inline void corner_values(const Bilinear<acc_t>& s, const scalar_t* plane, acc_t v[4]) {
  for (int k = 0; k < 4; ++k) v[k] = s.inside[k] ? static_cast<acc_t>(plane[s.offset[k]]) : acc_t(0);
}

// The sample from the four corner values, summed nw, ne, sw, se as torch sums them.
template <typename acc_t>
C10_HOST_DEVICE inline acc_t interpolate(const Bilinear<acc_t>& s, const acc_t v[4]) {
  return ((v[0] * s.weight[0] + v[1] * s.weight[1]) + v[2] * s.weight[2]) + v[3] * s.weight[3];
}

// d(sample)/d(pixel x), d(sample)/d(pixel y) from the corner values (zeros outside the plane).
template <typename acc_t>
C10_HOST_DEVICE inline void interpolate_pixel_grad(const Bilinear<acc_t>& s, const acc_t v[4], acc_t* dx,
                                                   acc_t* dy) {
  const acc_t wy0 = acc_t(1) - s.wy, wx0 = acc_t(1) - s.wx;
  *dx = (v[1] - v[0]) * wy0 + (v[3] - v[2]) * s.wy;
  *dy = (v[2] - v[0]) * wx0 + (v[3] - v[1]) * s.wx;
}

enum class WeightMode : int { kSoftmax = 0, kSigmoid = 1 };

// In place: logits[e] of the n = Ncam * L entries of one query -> weights. valid_cam[cam] masks
// the entries cam * levels .. cam * levels + levels - 1. Softmax: over the valid entries only, all
// zero when none is valid; sigmoid: sigmoid(logit) where valid, else 0.
template <typename acc_t>
C10_HOST_DEVICE inline void entry_weights(acc_t* w, const bool* valid_cam, int64_t cams, int64_t levels,
                                          WeightMode mode) {
  // Loops over (camera, level) rather than e with cam = e / levels: no division per entry.
  const int64_t n = cams * levels;
  if (mode == WeightMode::kSigmoid) {
    for (int64_t cam = 0, e = 0; cam < cams; ++cam) {
      for (int64_t l = 0; l < levels; ++l, ++e) {
        w[e] = valid_cam[cam] ? acc_t(1) / (acc_t(1) + ::exp(-w[e])) : acc_t(0);
      }
    }
    return;
  }
  bool any = false;
  acc_t top = acc_t(0);
  for (int64_t cam = 0, e = 0; cam < cams; ++cam) {
    for (int64_t l = 0; l < levels; ++l, ++e) {
      if (!valid_cam[cam]) continue;
      top = (!any || w[e] > top) ? w[e] : top;
      any = true;
    }
  }
  acc_t total = acc_t(0);
  for (int64_t cam = 0, e = 0; cam < cams; ++cam) {
    for (int64_t l = 0; l < levels; ++l, ++e) {
      w[e] = valid_cam[cam] ? ::exp(w[e] - top) : acc_t(0);
      total += w[e];
    }
  }
  for (int64_t e = 0; e < n; ++e) w[e] = any ? w[e] / total : acc_t(0);
}

// In place: grad_w[e] = d(loss)/d(weight e) -> d(loss)/d(logit e), given the weights w.
template <typename acc_t>
C10_HOST_DEVICE inline void entry_weights_backward(acc_t* grad_w, const acc_t* w, const bool* valid_cam,
                                                   int64_t cams, int64_t levels, WeightMode mode) {
  if (mode == WeightMode::kSigmoid) {
    for (int64_t cam = 0, e = 0; cam < cams; ++cam) {
      for (int64_t l = 0; l < levels; ++l, ++e) {
        grad_w[e] = valid_cam[cam] ? grad_w[e] * w[e] * (acc_t(1) - w[e]) : acc_t(0);
      }
    }
    return;
  }
  acc_t dot = acc_t(0);
  for (int64_t cam = 0, e = 0; cam < cams; ++cam) {
    for (int64_t l = 0; l < levels; ++l, ++e) {
      if (valid_cam[cam]) dot += w[e] * grad_w[e];
    }
  }
  for (int64_t cam = 0, e = 0; cam < cams; ++cam) {
    for (int64_t l = 0; l < levels; ++l, ++e) {
      grad_w[e] = valid_cam[cam] ? w[e] * (grad_w[e] - dot) : acc_t(0);
    }
  }
}

}  // namespace camera
}  // namespace livip3d
