// Autograd of bev_sample (docs/design.md §10): gradients to value and grid from the backward op;
// the backward op has no double backward.
#include "autograd.h"

namespace livip3d::autograd {

// Named, not anonymous: the build compiles the autograd files as one unity file.
namespace bev_sample_impl {

class BevSample : public torch::autograd::Function<BevSample> {
 public:
  static variable_list forward(AutogradContext* ctx, const at::Tensor& value, const at::Tensor& grid,
                               int64_t num_heads) {
    static auto op = typed_op<at::Tensor(const at::Tensor&, const at::Tensor&, int64_t)>("bev_sample");
    at::AutoDispatchBelowADInplaceOrView below;
    at::Tensor out = op.call(value, grid, num_heads);
    ctx->save_for_backward({value, grid});
    ctx->saved_data["num_heads"] = num_heads;
    return {out};
  }

  static variable_list backward(AutogradContext* ctx, variable_list grads) {
    static auto op = typed_op<std::tuple<at::Tensor, at::Tensor>(const at::Tensor&, const at::Tensor&,
                                                                 const at::Tensor&, int64_t)>("_bev_sample_backward");
    const variable_list saved = ctx->get_saved_variables();
    const int64_t num_heads = ctx->saved_data["num_heads"].toInt();
    auto [grad_value, grad_grid] = call_in_backward([&] { return op.call(grads[0], saved[0], saved[1], num_heads); });
    return {grad_value, grad_grid, at::Tensor()};
  }
};

at::Tensor bev_sample_autograd(const at::Tensor& value, const at::Tensor& grid, int64_t num_heads) {
  return BevSample::apply(value, grid, num_heads)[0];
}

}  // namespace bev_sample_impl

TORCH_LIBRARY_IMPL(livip3d, Autograd, m) {
  m.impl("bev_sample", &bev_sample_impl::bev_sample_autograd);
  m.impl("_bev_sample_backward", no_double_backward("bev_sample"));
}

}  // namespace livip3d::autograd
