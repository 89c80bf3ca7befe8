// pillar_scatter: pillar features (M, F) into a dense BEV canvas (B, F, ny, nx). Shared checks
// and the row -> cell rule both backends use.
#pragma once

#include <ATen/core/Tensor.h>
#include <c10/macros/Macros.h>

namespace livip3d {

// The flat cell (b * ny + y) * nx + x of a coors row (b is 0 for 3-column coors), or -1 for a row
// outside the canvas: the padding rows (-1) of hard_voxelize_static land here.
C10_HOST_DEVICE inline int64_t canvas_cell(const int32_t* coor, int columns, int64_t batch_size,
                                           int64_t ny, int64_t nx) {
  const int64_t b = columns == 4 ? coor[0] : 0;
  const int64_t y = coor[columns - 2], x = coor[columns - 1];
  if (b < 0 || b >= batch_size || y < 0 || y >= ny || x < 0 || x >= nx) return -1;
  return (b * ny + y) * nx + x;
}

void check_pillar_scatter(const at::Tensor& features, const at::Tensor& coors, int64_t ny, int64_t nx,
                          int64_t batch_size);
void check_pillar_scatter_backward(const at::Tensor& grad_canvas, const at::Tensor& coors,
                                   const at::Tensor& cell_rows, int64_t num_pillars);

}  // namespace livip3d
