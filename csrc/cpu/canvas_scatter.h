// Rows of features into a (B, F, ny, nx) canvas on the CPU, one channel plane at a time: writing
// a row's F channels at once would touch F pages a plane apart per row and thrash the TLB.
#pragma once

#include <ATen/Parallel.h>

#include <cstdint>

namespace livip3d {
namespace cpu {

// canvas[b, f, yx] = features[r, f] for every row r with cell[r] = b * plane + yx >= 0. The canvas
// must be zeroed beforehand; rows with cell -1 are skipped.
template <typename scalar_t>
void scatter_rows(const scalar_t* features, const int64_t* cell, int64_t rows, int64_t batch_size,
                  int64_t channels, int64_t plane, scalar_t* canvas) {
  at::parallel_for(0, batch_size * channels, 1, [&](int64_t begin, int64_t end) {
    for (int64_t bf = begin; bf < end; ++bf) {
      const int64_t b = bf / channels, f = bf % channels;
      scalar_t* dst = canvas + bf * plane;
      for (int64_t r = 0; r < rows; ++r) {
        if (cell[r] < 0 || cell[r] / plane != b) continue;
        dst[cell[r] - b * plane] = features[r * channels + f];
      }
    }
  });
}

}  // namespace cpu
}  // namespace livip3d
