// Autograd of bev_deformable_attention (docs/design.md §9): the eight gradients from one backward
// op; the backward op has no double backward.
#include "autograd.h"

namespace livip3d::autograd {

// Named, not anonymous: the build compiles the autograd files as one unity file.
namespace bev_deformable_attention_impl {

using Outputs = std::tuple<at::Tensor, at::Tensor>;
using Grads = std::tuple<at::Tensor, at::Tensor, at::Tensor, at::Tensor, at::Tensor, at::Tensor, at::Tensor,
                         at::Tensor>;

class BevDeformableAttention : public torch::autograd::Function<BevDeformableAttention> {
 public:
  static variable_list forward(AutogradContext* ctx, const at::Tensor& value, const at::Tensor& reference_xy,
                               const at::Tensor& offsets, const at::Tensor& query, const at::Tensor& w1,
                               const at::Tensor& b1, const at::Tensor& w2, const at::Tensor& b2, int64_t num_heads,
                               double offset_scale, double temperature) {
    static auto op = typed_op<Outputs(const at::Tensor&, const at::Tensor&, const at::Tensor&, const at::Tensor&,
                                      const at::Tensor&, const at::Tensor&, const at::Tensor&, const at::Tensor&,
                                      int64_t, double, double)>("bev_deformable_attention");
    at::AutoDispatchBelowADInplaceOrView below;
    auto [centre, context] =
        op.call(value, reference_xy, offsets, query, w1, b1, w2, b2, num_heads, offset_scale, temperature);
    ctx->save_for_backward({value, reference_xy, offsets, query, w1, b1, w2, b2});
    ctx->saved_data["num_heads"] = num_heads;
    ctx->saved_data["offset_scale"] = offset_scale;
    ctx->saved_data["temperature"] = temperature;
    return {centre, context};
  }

  static variable_list backward(AutogradContext* ctx, variable_list grads) {
    static auto op = typed_op<Grads(const at::Tensor&, const at::Tensor&, const at::Tensor&, const at::Tensor&,
                                    const at::Tensor&, const at::Tensor&, const at::Tensor&, const at::Tensor&,
                                    const at::Tensor&, const at::Tensor&, int64_t, double, double)>(
        "_bev_deformable_attention_backward");
    const variable_list saved = ctx->get_saved_variables();
    const at::Tensor& query = saved[3];
    const at::Tensor grad_centre = or_zeros(grads[0], query);
    const at::Tensor grad_context = or_zeros(grads[1], query);
    const int64_t num_heads = ctx->saved_data["num_heads"].toInt();
    const double offset_scale = ctx->saved_data["offset_scale"].toDouble();
    const double temperature = ctx->saved_data["temperature"].toDouble();
    auto [gv, gr, go, gq, gw1, gb1, gw2, gb2] = call_in_backward([&] {
      return op.call(grad_centre, grad_context, saved[0], saved[1], saved[2], saved[3], saved[4], saved[5], saved[6],
                     saved[7], num_heads, offset_scale, temperature);
    });
    return {gv, gr, go, gq, gw1, gb1, gw2, gb2, at::Tensor(), at::Tensor(), at::Tensor()};
  }
};

Outputs bev_deformable_attention_autograd(const at::Tensor& value, const at::Tensor& reference_xy,
                                          const at::Tensor& offsets, const at::Tensor& query, const at::Tensor& w1,
                                          const at::Tensor& b1, const at::Tensor& w2, const at::Tensor& b2,
                                          int64_t num_heads, double offset_scale, double temperature) {
  const variable_list out = BevDeformableAttention::apply(value, reference_xy, offsets, query, w1, b1, w2, b2,
                                                          num_heads, offset_scale, temperature);
  return {out[0], out[1]};
}

}  // namespace bev_deformable_attention_impl

TORCH_LIBRARY_IMPL(livip3d, Autograd, m) {
  m.impl("bev_deformable_attention", &bev_deformable_attention_impl::bev_deformable_attention_autograd);
  m.impl("_bev_deformable_attention_backward", no_double_backward("bev_deformable_attention"));
}

}  // namespace livip3d::autograd
