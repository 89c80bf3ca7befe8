// Schemas of bev_deformable_attention and its backward, and the checks both backends share.
#include "bev_deformable_attention.h"
#include "checks.h"

#include <torch/library.h>

#include <cmath>

namespace livip3d {

namespace {
void check_like(const at::Tensor& t, const char* name, int64_t dim, const at::Tensor& value) {
  TORCH_CHECK_TYPE(at::isFloatingType(t.scalar_type()), name, " must have a floating dtype, got ", dtype_name(t.scalar_type()));
  TORCH_CHECK_VALUE(t.dim() == dim, name, " must be a ", dim, "-D tensor, got shape ", t.sizes());
  TORCH_CHECK_TYPE(t.scalar_type() == value.scalar_type(), name, " is ", dtype_name(t.scalar_type()), " but value is ",
                   dtype_name(value.scalar_type()), "; pass every tensor in one dtype");
  TORCH_CHECK_VALUE(t.device() == value.device(), name, " is on ", t.device(), " but value is on ", value.device());
}
}  // namespace

void check_bev_deformable_attention(const at::Tensor& value, const at::Tensor& reference_xy,
                                    const at::Tensor& offsets, const at::Tensor& query, const at::Tensor& w1,
                                    const at::Tensor& b1, const at::Tensor& w2, const at::Tensor& b2,
                                    int64_t num_heads, double offset_scale, double temperature) {
  TORCH_CHECK_TYPE(at::isFloatingType(value.scalar_type()), "value must have a floating dtype, got ",
                   dtype_name(value.scalar_type()));
  TORCH_CHECK_VALUE(value.dim() == 4, "value must be a 4-D tensor (B, E, H, W), got shape ", value.sizes());
  TORCH_CHECK_VALUE(num_heads >= 1, "num_heads must be at least 1, got ", num_heads);
  const int64_t batch = value.size(0), channels = value.size(1);
  TORCH_CHECK_VALUE(channels % num_heads == 0, "value has E = ", channels,
                    " channels, not divisible by num_heads = ", num_heads);
  TORCH_CHECK_VALUE(value.size(2) >= 1 && value.size(3) >= 1, "value must have H, W >= 1, got shape ",
                    value.sizes());
  const int64_t head_dim = channels / num_heads;
  check_like(reference_xy, "reference_xy", 3, value);
  check_like(offsets, "offsets", 5, value);
  check_like(query, "query", 3, value);
  TORCH_CHECK_VALUE(reference_xy.size(0) == batch && reference_xy.size(2) == 2,
                    "reference_xy must be (B, Nq, 2) with B = ", batch, " (the B of value), got shape ",
                    reference_xy.sizes());
  const int64_t num_query = reference_xy.size(1);
  TORCH_CHECK_VALUE(offsets.size(0) == batch && offsets.size(1) == num_query && offsets.size(2) == num_heads &&
                        offsets.size(3) >= 1 && offsets.size(4) == 2,
                    "offsets must be (B, Nq, num_heads, P, 2) = (", batch, ", ", num_query, ", ", num_heads,
                    ", P >= 1, 2), got shape ", offsets.sizes());
  TORCH_CHECK_VALUE(query.size(0) == batch && query.size(1) == num_query && query.size(2) == channels,
                    "query must be (B, Nq, E) = (", batch, ", ", num_query, ", ", channels, "), got shape ",
                    query.sizes());
  check_like(w1, "w1", 2, value);
  check_like(b1, "b1", 1, value);
  check_like(w2, "w2", 2, value);
  check_like(b2, "b2", 1, value);
  const int64_t hidden = w1.size(0);
  TORCH_CHECK_VALUE(w1.size(1) == 2 * head_dim + 2, "w1 must be (hidden, 2 * D + 2) = (hidden, ", 2 * head_dim + 2,
                    ") for head dim D = ", head_dim, ", got shape ", w1.sizes());
  TORCH_CHECK_VALUE(hidden >= 1, "w1 must have at least one hidden unit, got shape ", w1.sizes());
  TORCH_CHECK_VALUE(b1.size(0) == hidden, "b1 must be (hidden,) = (", hidden, ",) to match w1, got shape ",
                    b1.sizes());
  TORCH_CHECK_VALUE(w2.size(0) == 1 && w2.size(1) == hidden, "w2 must be (1, hidden) = (1, ", hidden,
                    ") to match w1, got shape ", w2.sizes());
  TORCH_CHECK_VALUE(b2.size(0) == 1, "b2 must be (1,), got shape ", b2.sizes());
  // The kernels count points and hidden units in int (indices themselves are int64).
  TORCH_CHECK_VALUE(offsets.size(3) <= kInt32Max && hidden <= kInt32Max, "P (", offsets.size(3),
                    ") and hidden (", hidden, ") must be at most 2^31 - 1");
  TORCH_CHECK_VALUE(std::isfinite(offset_scale) && offset_scale >= 0,
                    "offset_scale must be finite and >= 0 (BEV cells), got ", offset_scale);
  TORCH_CHECK_VALUE(std::isfinite(temperature) && temperature > 0, "temperature must be finite and > 0, got ",
                    temperature);
}

void check_bev_deformable_attention_backward(const at::Tensor& grad_centre, const at::Tensor& grad_context,
                                             const at::Tensor& value, const at::Tensor& reference_xy,
                                             const at::Tensor& offsets, const at::Tensor& query,
                                             const at::Tensor& w1, const at::Tensor& b1, const at::Tensor& w2,
                                             const at::Tensor& b2, int64_t num_heads, double offset_scale,
                                             double temperature) {
  check_bev_deformable_attention(value, reference_xy, offsets, query, w1, b1, w2, b2, num_heads, offset_scale,
                                 temperature);
  check_like(grad_centre, "grad_centre", 3, value);
  check_like(grad_context, "grad_context", 3, value);
  TORCH_CHECK_VALUE(grad_centre.sizes() == query.sizes(), "grad_centre must be (B, Nq, E) = ", query.sizes(),
                    ", got shape ", grad_centre.sizes());
  TORCH_CHECK_VALUE(grad_context.sizes() == query.sizes(), "grad_context must be (B, Nq, E) = ", query.sizes(),
                    ", got shape ", grad_context.sizes());
}

TORCH_LIBRARY_FRAGMENT(livip3d, m) {
  m.def(
      "bev_deformable_attention(Tensor value, Tensor reference_xy, Tensor offsets, Tensor query, Tensor w1, "
      "Tensor b1, Tensor w2, Tensor b2, int num_heads, float offset_scale, float temperature) "
      "-> (Tensor centre, Tensor context)");
  m.def(
      "_bev_deformable_attention_backward(Tensor grad_centre, Tensor grad_context, Tensor value, "
      "Tensor reference_xy, Tensor offsets, Tensor query, Tensor w1, Tensor b1, Tensor w2, Tensor b2, "
      "int num_heads, float offset_scale, float temperature) -> (Tensor grad_value, Tensor grad_reference_xy, "
      "Tensor grad_offsets, Tensor grad_query, Tensor grad_w1, Tensor grad_b1, Tensor grad_w2, Tensor grad_b2)");
}

}  // namespace livip3d
