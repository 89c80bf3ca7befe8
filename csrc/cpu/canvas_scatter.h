// Rows of features into a (B, F, ny, nx) canvas on the CPU and back (the scatter and its gather
// backward), one channel plane at a time: moving a row's F channels at once would touch F pages a
// plane apart per row and thrash the TLB. The rows' values are first transposed, in tiles, to one
// column per channel, so that each plane's pass reads its values in sequence (a strided read per
// value instead missed the caches once per value: a 64-channel plane pass is 20 k rows 256 bytes
// apart) and its only random accesses fall in one plane.
#pragma once

#include <ATen/Parallel.h>

#include <algorithm>
#include <cstdint>
#include <vector>

namespace livip3d {
namespace cpu {

// The rows that own a cell (cell[r] >= 0), grouped by batch in row order: row[j] and its cell within
// the plane yx[j]; the rows of batch b are j in [start[b], start[b + 1]).
struct CanvasRows {
  std::vector<int64_t> row, yx, start;

  CanvasRows(const int64_t* cell, int64_t rows, int64_t batch_size, int64_t plane) : start(batch_size + 1, 0) {
    for (int64_t r = 0; r < rows; ++r) {
      if (cell[r] >= 0) ++start[cell[r] / plane + 1];
    }
    for (int64_t b = 0; b < batch_size; ++b) start[b + 1] += start[b];
    row.resize(start[batch_size]);
    yx.resize(start[batch_size]);
    std::vector<int64_t> next(start.begin(), start.end() - 1);
    for (int64_t r = 0; r < rows; ++r) {
      if (cell[r] < 0) continue;
      const int64_t j = next[cell[r] / plane]++;
      row[j] = r;
      yx[j] = cell[r] % plane;
    }
  }
  int64_t size() const { return static_cast<int64_t>(row.size()); }
};

constexpr int64_t kTransposeTile = 64;  // 64 rows x 64 channels of float: 16 KiB, in L1

// columns[k * kept + j] = features[rows.row[j] * channels + k], in tiles of rows.
template <typename scalar_t>
void gather_columns(const scalar_t* features, const CanvasRows& rows, int64_t channels, scalar_t* columns) {
  const int64_t kept = rows.size();
  at::parallel_for(0, (kept + kTransposeTile - 1) / kTransposeTile, 1, [&](int64_t begin, int64_t end) {
    for (int64_t tile = begin; tile < end; ++tile) {
      const int64_t j0 = tile * kTransposeTile, j1 = std::min(kept, j0 + kTransposeTile);
      for (int64_t k = 0; k < channels; ++k) {
        scalar_t* dst = columns + k * kept;
        for (int64_t j = j0; j < j1; ++j) dst[j] = features[rows.row[j] * channels + k];
      }
    }
  });
}

// The inverse of gather_columns: out[rows.row[j] * channels + k] = columns[k * kept + j].
template <typename scalar_t>
void scatter_columns(const scalar_t* columns, const CanvasRows& rows, int64_t channels, scalar_t* out) {
  const int64_t kept = rows.size();
  at::parallel_for(0, (kept + kTransposeTile - 1) / kTransposeTile, 1, [&](int64_t begin, int64_t end) {
    for (int64_t tile = begin; tile < end; ++tile) {
      const int64_t j0 = tile * kTransposeTile, j1 = std::min(kept, j0 + kTransposeTile);
      for (int64_t k = 0; k < channels; ++k) {
        const scalar_t* src = columns + k * kept;
        for (int64_t j = j0; j < j1; ++j) out[rows.row[j] * channels + k] = src[j];
      }
    }
  });
}

// canvas[b, f, yx] = features[r, f] for every row r with cell[r] = b * plane + yx >= 0. The canvas
// must be zeroed beforehand; rows with cell -1 are skipped. At most one row may own a cell.
template <typename scalar_t>
void scatter_rows(const scalar_t* features, const int64_t* cell, int64_t rows, int64_t batch_size,
                  int64_t channels, int64_t plane, scalar_t* canvas) {
  const CanvasRows kept(cell, rows, batch_size, plane);
  std::vector<scalar_t> columns(static_cast<size_t>(channels * kept.size()));
  gather_columns(features, kept, channels, columns.data());
  at::parallel_for(0, batch_size * channels, 1, [&](int64_t begin, int64_t end) {
    for (int64_t bf = begin; bf < end; ++bf) {
      const int64_t b = bf / channels, f = bf % channels;
      scalar_t* dst = canvas + bf * plane;
      const scalar_t* src = columns.data() + f * kept.size();
      for (int64_t j = kept.start[b]; j < kept.start[b + 1]; ++j) dst[kept.yx[j]] = src[j];
    }
  });
}

// The gather backward of scatter_rows: out[r, f] = canvas[b, f, yx] for every row r with cell[r] =
// b * plane + yx >= 0, and 0 for the rows with cell -1. out (rows x channels) is written whole.
template <typename scalar_t>
void gather_rows(const scalar_t* canvas, const int64_t* cell, int64_t rows, int64_t batch_size,
                 int64_t channels, int64_t plane, scalar_t* out) {
  const CanvasRows kept(cell, rows, batch_size, plane);
  const int64_t n = kept.size();
  std::vector<scalar_t> columns(static_cast<size_t>(channels * n));
  at::parallel_for(0, batch_size * channels, 1, [&](int64_t begin, int64_t end) {
    for (int64_t bf = begin; bf < end; ++bf) {
      const int64_t b = bf / channels, f = bf % channels;
      const scalar_t* src = canvas + bf * plane;
      scalar_t* dst = columns.data() + f * n;
      for (int64_t j = kept.start[b]; j < kept.start[b + 1]; ++j) dst[j] = src[kept.yx[j]];
    }
  });
  std::fill(out, out + rows * channels, scalar_t(0));
  scatter_columns(columns.data(), kept, channels, out);
}

}  // namespace cpu
}  // namespace livip3d
