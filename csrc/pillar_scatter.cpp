// Schemas of pillar_scatter and its backward, and the checks both backends share.
#include "pillar_scatter.h"

#include "checks.h"

#include <torch/library.h>

namespace livip3d {

namespace {
void check_coors(const at::Tensor& coors, int64_t rows) {
  TORCH_CHECK_VALUE(coors.dim() == 2 && coors.size(0) == rows && (coors.size(1) == 3 || coors.size(1) == 4),
                    "coors must have shape (", rows, ", 3) or (", rows, ", 4), got ", coors.sizes());
  TORCH_CHECK_TYPE(coors.scalar_type() == at::kInt, "coors must be int32, got ", dtype_name(coors.scalar_type()));
}
}  // namespace

void check_pillar_scatter(const at::Tensor& features, const at::Tensor& coors, int64_t ny, int64_t nx,
                          int64_t batch_size) {
  TORCH_CHECK_VALUE(features.dim() == 2, "pillar_features must be a 2-D tensor (M, F), got shape ",
                    features.sizes());
  TORCH_CHECK_TYPE(at::isFloatingType(features.scalar_type()),
                   "pillar_features must have a floating dtype, got ", dtype_name(features.scalar_type()));
  check_coors(coors, features.size(0));
  TORCH_CHECK_VALUE(coors.device() == features.device(), "coors (", coors.device(),
                    ") must be on the device of pillar_features (", features.device(), ")");
  TORCH_CHECK_VALUE(ny >= 1 && nx >= 1, "grid_size must be positive, got (", ny, ", ", nx, ")");
  TORCH_CHECK_VALUE(batch_size >= 1, "batch_size must be at least 1, got ", batch_size);
  // cell_rows holds row indices as int32; cells and canvas elements are indexed in int64.
  TORCH_CHECK_VALUE(features.size(0) <= kInt32Max, "pillar_features has ", features.size(0),
                    " rows, more than the 2^31 - 1 pillar_scatter supports");
  checked_product({batch_size, ny, nx}, "the canvas cells batch_size x ny x nx", kInt64Max, "2^63 - 1");
  checked_product({batch_size, features.size(1), ny, nx}, "the canvas size batch_size x F x ny x nx", kInt64Max,
                  "2^63 - 1");
}

void check_pillar_scatter_backward(const at::Tensor& grad_canvas, const at::Tensor& coors,
                                   const at::Tensor& cell_rows, int64_t num_pillars) {
  TORCH_CHECK_VALUE(grad_canvas.dim() == 4, "grad_canvas must be (B, F, ny, nx), got ", grad_canvas.sizes());
  check_coors(coors, num_pillars);
  TORCH_CHECK_VALUE(cell_rows.dim() == 3 && cell_rows.size(0) == grad_canvas.size(0) &&
                        cell_rows.size(1) == grad_canvas.size(2) && cell_rows.size(2) == grad_canvas.size(3),
                    "cell_rows must be (B, ny, nx) to match grad_canvas, got ", cell_rows.sizes());
  TORCH_CHECK_TYPE(cell_rows.scalar_type() == at::kInt, "cell_rows must be int32, got ",
                   dtype_name(cell_rows.scalar_type()));
  TORCH_CHECK_VALUE(coors.device() == grad_canvas.device() && cell_rows.device() == grad_canvas.device(),
                    "grad_canvas, coors and cell_rows must be on one device");
}

TORCH_LIBRARY_FRAGMENT(livip3d, m) {
  m.def(
      "pillar_scatter(Tensor pillar_features, Tensor coors, int ny, int nx, int batch_size) "
      "-> (Tensor canvas, Tensor cell_rows)");
  m.def(
      "_pillar_scatter_backward(Tensor grad_canvas, Tensor coors, Tensor cell_rows, int num_pillars) "
      "-> Tensor");
}

}  // namespace livip3d
