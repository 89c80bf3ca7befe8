// Autograd of pfn_batch_norm_max (livip3d/compat/pfn_batch_norm.py has the derivation): the
// gradient of y is, per channel, an affine function of y plus one entry per (pillar, channel) at
// the selected slot, so dW = dy^T x and dx = dy W reduce to the Gram matrix of x, its column sums
// and one product with a one-hot matrix of the selected slots. In ATen ops.
#include "../pfn_batch_norm.h"

#include <ATen/ATen.h>

#include "autograd.h"

namespace livip3d::autograd {

// Named, not anonymous: the build compiles the autograd files as one unity file.
namespace pfn_batch_norm_impl {

class PfnBatchNormMax : public torch::autograd::Function<PfnBatchNormMax> {
 public:
  static variable_list forward(AutogradContext* ctx, const at::Tensor& x, const at::Tensor& weight,
                               const std::optional<at::Tensor>& gamma, const std::optional<at::Tensor>& beta,
                               double eps) {
    PfnBatchNormForward r;
    {
      at::AutoDispatchBelowADInplaceOrView below;
      r = pfn_batch_norm_max_forward(x, weight, gamma, beta, eps);
    }
    ctx->save_for_backward({x, weight, gamma.has_value() ? *gamma : at::Tensor(), r.selected, r.index, r.z, r.mean_x,
                            r.cov, r.mean, r.invstd, r.scale});
    ctx->mark_non_differentiable({r.mean, r.var});
    return {r.out, r.mean, r.var};
  }

  static variable_list backward(AutogradContext* ctx, variable_list grads) {
    const variable_list s = ctx->get_saved_variables();
    const at::Tensor &x = s[0], &weight = s[1], &gamma = s[2], &selected = s[3], &index = s[4], &z = s[5];
    const at::Tensor &mean_x = s[6], &cov = s[7], &mean = s[8], &invstd = s[9], &scale = s[10];
    const int64_t m = x.size(0), p = x.size(1), c = x.size(2), n = m * p;
    const at::Tensor w = cast(weight, at::kDouble);
    const at::Tensor dz = cast(at::where(z.gt(0), grads[0], c10::Scalar(0)), at::kDouble);  // relu'(0) = 0
    const at::Tensor y_hat = cast(selected, at::kDouble).sub(mean).mul(invstd);
    const at::Tensor d_beta = dz.sum(0);
    const at::Tensor d_gamma = dz.mul(y_hat).sum(0);
    // dy = s dz_sel - s d_beta / N - s d_gamma / N * y_hat  =  sparse + a + b * y
    const at::Tensor b = scale.neg().mul(d_gamma).mul(invstd).div(n);
    const at::Tensor a = scale.neg().mul(d_beta).div(n).sub(b.mul(mean));
    const at::Tensor sparse = scale.mul(dz);  // (M, F)
    at::Tensor grad_x, grad_weight, grad_gamma, grad_beta;
    // The sparse part of dy as a one-hot (M * P, F) matrix: `sparse` at each pillar's selected
    // slot, zero elsewhere (deterministic, unlike an index_add), in float32 at least. Both
    // gradients are one product with it.
    at::Tensor slots;
    const auto acc = at::promote_types(x.scalar_type(), at::kFloat);
    if (ctx->needs_input_grad(0) || ctx->needs_input_grad(1)) {
      slots = at::zeros({m, p, w.size(0)}, x.options().dtype(acc));
      slots.scatter_(1, index.unsqueeze(1), cast(sparse, acc).unsqueeze(1));
      slots = slots.reshape({m * p, -1});
    }
    if (ctx->needs_input_grad(0)) {
      // dx = a W + x (W^T diag(b) W) + the sparse rows times W
      const at::Tensor dx = cast(at::matmul(a, w), x.scalar_type())
                                .add(at::matmul(x, cast(at::matmul(w.t(), b.unsqueeze(1).mul(w)), x.scalar_type())));
      grad_x = dx.add(cast(at::matmul(slots, cast(w, acc)).reshape({m, p, c}), x.scalar_type()));
    }
    if (ctx->needs_input_grad(1)) {
      // dW = dy^T x = a sum(x) + b (W sum(x x^T)) + the sparse rows' transpose times x (a product
      // over the N rows in `acc`, as mmdet3d's own dW = dy^T x is in the input's precision)
      const at::Tensor sum_x = mean_x.mul(n);
      const at::Tensor second = cov.mul(n).add(at::outer(sum_x, mean_x));  // sum over rows of x x^T
      // as (x^T slots)^T: the same product, 3x faster than slots^T x on a CPU BLAS (N ~ 600 k rows)
      const at::Tensor sparse_term = cast(at::matmul(cast(x.reshape({m * p, c}), acc).t(), slots).t(), at::kDouble);
      grad_weight = cast(a.unsqueeze(1).mul(sum_x).add(b.unsqueeze(1).mul(at::matmul(w, second))).add(sparse_term),
                         weight.scalar_type());
    }
    if (gamma.defined() && ctx->needs_input_grad(2)) grad_gamma = cast(d_gamma, gamma.scalar_type());
    if (gamma.defined() && ctx->needs_input_grad(3)) grad_beta = cast(d_beta, gamma.scalar_type());
    return {grad_x, grad_weight, grad_gamma, grad_beta, at::Tensor()};
  }
};

std::tuple<at::Tensor, at::Tensor, at::Tensor> pfn_batch_norm_max_autograd(const at::Tensor& x, const at::Tensor& weight,
                                                                           const std::optional<at::Tensor>& gamma,
                                                                           const std::optional<at::Tensor>& beta,
                                                                           double eps) {
  const variable_list out = PfnBatchNormMax::apply(x, weight, gamma, beta, eps);
  return {out[0], out[1], out[2]};
}

}  // namespace pfn_batch_norm_impl

TORCH_LIBRARY_IMPL(livip3d, Autograd, m) {
  m.impl("pfn_batch_norm_max", &pfn_batch_norm_impl::pfn_batch_norm_max_autograd);
}

}  // namespace livip3d::autograd
