// Autograd of pfn_batch_norm_max (docs/design.md §6.2): the forward op below autograd, the
// backward op in the backward; the backward op has no double backward.
#include "../pfn_batch_norm.h"

#include "autograd.h"

namespace livip3d::autograd {

// Named, not anonymous: the build compiles the autograd files as one unity file.
namespace pfn_batch_norm_impl {

using Opt = std::optional<at::Tensor>;
class PfnBatchNormMax : public torch::autograd::Function<PfnBatchNormMax> {
 public:
  static variable_list forward(AutogradContext* ctx, const at::Tensor& x, const at::Tensor& weight, const Opt& gamma,
                               const Opt& beta, double eps) {
    static auto op =
        typed_op<PfnBatchNormForwardTuple(const at::Tensor&, const at::Tensor&, const Opt&, const Opt&, double)>(
            "_pfn_batch_norm_max_forward");
    PfnBatchNormForwardTuple r;
    {
      at::AutoDispatchBelowADInplaceOrView below;
      r = op.call(x, weight, gamma, beta, eps);
    }
    auto& [out, mean, var, selected, index, mean_x, cov, invstd, scale] = r;
    ctx->save_for_backward({x, weight, gamma.has_value() ? *gamma : at::Tensor(), out, selected, index, mean_x, cov,
                            mean, invstd, scale});
    ctx->mark_non_differentiable({mean, var});
    return {out, mean, var};
  }

  static variable_list backward(AutogradContext* ctx, variable_list grads) {
    static auto op = typed_op<PfnBatchNormGrads(
        const at::Tensor&, const at::Tensor&, const at::Tensor&, const Opt&, const at::Tensor&, const at::Tensor&,
        const at::Tensor&, const at::Tensor&, const at::Tensor&, const at::Tensor&, const at::Tensor&,
        const at::Tensor&, std::array<bool, 2>)>("_pfn_batch_norm_max_backward");
    const variable_list s = ctx->get_saved_variables();
    const Opt gamma = s[2].defined() ? Opt(s[2]) : std::nullopt;
    const at::Tensor grad = or_zeros(grads[0], s[3]);
    auto [grad_x, grad_weight, grad_gamma, grad_beta] = call_in_backward([&] {
      return op.call(grad, s[0], s[1], gamma, s[3], s[4], s[5], s[6], s[7], s[8], s[9], s[10],
                     {ctx->needs_input_grad(0), ctx->needs_input_grad(1)});
    });
    // (needs_input_grad counts only the inputs given: no gamma, no index 2)
    if (!gamma.has_value()) return {grad_x, grad_weight, at::Tensor(), at::Tensor(), at::Tensor()};
    return {grad_x, grad_weight, ctx->needs_input_grad(2) ? grad_gamma : at::Tensor(),
            ctx->needs_input_grad(3) ? grad_beta : at::Tensor(), at::Tensor()};
  }
};

std::tuple<at::Tensor, at::Tensor, at::Tensor> pfn_batch_norm_max_autograd(const at::Tensor& x, const at::Tensor& weight,
                                                                           const Opt& gamma, const Opt& beta,
                                                                           double eps) {
  const variable_list out = PfnBatchNormMax::apply(x, weight, gamma, beta, eps);
  return {out[0], out[1], out[2]};
}

}  // namespace pfn_batch_norm_impl

TORCH_LIBRARY_IMPL(livip3d, Autograd, m) {
  m.impl("pfn_batch_norm_max", &pfn_batch_norm_impl::pfn_batch_norm_max_autograd);
  m.impl("_pfn_batch_norm_max_forward", not_differentiable("_pfn_batch_norm_max_forward",
                                                           "it is the forward of torch.ops.livip3d.pfn_batch_norm_max, which is"));
  m.impl("_pfn_batch_norm_max_backward", no_double_backward("pfn_batch_norm_max"));
}

}  // namespace livip3d::autograd
