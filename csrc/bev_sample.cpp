// Schemas of bev_sample and its backward, and the checks both backends share.
#include "bev_sample.h"
#include "checks.h"

#include <torch/library.h>

namespace livip3d {

void check_bev_sample(const at::Tensor& value, const at::Tensor& grid, int64_t num_heads) {
  TORCH_CHECK_TYPE(at::isFloatingType(value.scalar_type()), "value must have a floating dtype, got ",
                   dtype_name(value.scalar_type()));
  TORCH_CHECK_VALUE(value.dim() == 4, "value must be a 4-D tensor (B, E, H, W), got shape ", value.sizes());
  TORCH_CHECK_VALUE(num_heads >= 1, "num_heads must be at least 1, got ", num_heads);
  TORCH_CHECK_VALUE(value.size(1) % num_heads == 0, "value has E = ", value.size(1),
                    " channels, not divisible by num_heads = ", num_heads);
  TORCH_CHECK_VALUE(value.size(2) >= 1 && value.size(3) >= 1, "value must have H, W >= 1, got shape ",
                    value.sizes());
  TORCH_CHECK_TYPE(grid.scalar_type() == value.scalar_type(), "grid is ", dtype_name(grid.scalar_type()), " but value is ",
                   dtype_name(value.scalar_type()), "; pass both in one dtype");
  TORCH_CHECK_VALUE(grid.device() == value.device(), "grid is on ", grid.device(), " but value is on ",
                    value.device());
  TORCH_CHECK_VALUE(grid.dim() == 5 && grid.size(0) == value.size(0) && grid.size(2) == num_heads &&
                        grid.size(4) == 2,
                    "grid must be (B, Nq, num_heads, P, 2) = (", value.size(0), ", Nq, ", num_heads,
                    ", P, 2), got shape ", grid.sizes());
  checked_product({grid.size(0), grid.size(1), num_heads, grid.size(3), value.size(1) / num_heads},
                  "the samples B x Nq x num_heads x P x D", kInt64Max, "the int64 element count of a tensor, 2^63 - 1");
}

void check_bev_sample_backward(const at::Tensor& grad, const at::Tensor& value, const at::Tensor& grid,
                               int64_t num_heads) {
  check_bev_sample(value, grid, num_heads);
  const int64_t head_dim = value.size(1) / num_heads;
  TORCH_CHECK_TYPE(grad.scalar_type() == value.scalar_type(), "grad is ", dtype_name(grad.scalar_type()), " but value is ",
                   dtype_name(value.scalar_type()));
  TORCH_CHECK_VALUE(grad.device() == value.device(), "grad is on ", grad.device(), " but value is on ",
                    value.device());
  TORCH_CHECK_VALUE(grad.dim() == 5 && grad.size(0) == grid.size(0) && grad.size(1) == grid.size(1) &&
                        grad.size(2) == num_heads && grad.size(3) == grid.size(3) && grad.size(4) == head_dim,
                    "grad must be (B, Nq, num_heads, P, D) = (", grid.size(0), ", ", grid.size(1), ", ", num_heads,
                    ", ", grid.size(3), ", ", head_dim, "), got shape ", grad.sizes());
}

TORCH_LIBRARY_FRAGMENT(livip3d, m) {
  m.def("bev_sample(Tensor value, Tensor grid, int num_heads) -> Tensor");
  m.def("_bev_sample_backward(Tensor grad, Tensor value, Tensor grid, int num_heads) "
        "-> (Tensor grad_value, Tensor grad_grid)");
}

}  // namespace livip3d
