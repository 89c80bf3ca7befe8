// Schemas, checks and the ATen implementation of pfn_batch_norm_max and its forward and backward
// ops (the derivation is livip3d/compat/pfn_batch_norm.py's; docs/design.md §6.2).
#include "pfn_batch_norm.h"

#include <ATen/ATen.h>
#include <torch/library.h>

namespace livip3d {

void check_pfn_batch_norm(const at::Tensor& x, const at::Tensor& weight, const std::optional<at::Tensor>& gamma,
                          const std::optional<at::Tensor>& beta) {
  TORCH_CHECK_VALUE(x.dim() == 3, "x must be a 3-D tensor (M, P, C), got shape ", x.sizes());
  TORCH_CHECK_VALUE(weight.dim() == 2 && weight.size(1) == x.size(2), "weight must have shape (F, ", x.size(2),
                    "), got ", weight.sizes());
  TORCH_CHECK_VALUE(x.size(1) >= 1, "x must have at least one slot (P >= 1), got shape ", x.sizes());
  TORCH_CHECK_TYPE(at::isFloatingType(x.scalar_type()) && weight.scalar_type() == x.scalar_type(),
                   "x (", x.scalar_type(), ") and weight (", weight.scalar_type(), ") must share one floating dtype");
  TORCH_CHECK_VALUE(weight.device() == x.device(), "x (", x.device(), ") and weight (", weight.device(),
                    ") must be on one device");
  TORCH_CHECK_VALUE(gamma.has_value() == beta.has_value(), "gamma and beta must be given together (affine) or not");
  for (const auto* t : {&gamma, &beta}) {
    if (t->has_value()) {
      TORCH_CHECK_VALUE((*t)->dim() == 1 && (*t)->size(0) == weight.size(0), "gamma and beta must have shape (",
                        weight.size(0), ",), got ", (*t)->sizes());
      TORCH_CHECK_TYPE(at::isFloatingType((*t)->scalar_type()), "gamma and beta must be floating, got ",
                       (*t)->scalar_type());
      TORCH_CHECK_VALUE((*t)->device() == x.device(), "gamma and beta (", (*t)->device(),
                        ") must be on the device of x (", x.device(), ")");
    }
  }
}

void check_pfn_batch_norm_backward(const at::Tensor& grad, const at::Tensor& x, const at::Tensor& weight,
                                   const std::optional<at::Tensor>& gamma, const at::Tensor& out,
                                   const at::Tensor& selected, const at::Tensor& index, const at::Tensor& mean_x,
                                   const at::Tensor& cov, const at::Tensor& mean, const at::Tensor& invstd,
                                   const at::Tensor& scale) {
  check_pfn_batch_norm(x, weight, gamma, gamma);  // gamma twice: the backward has no beta, only gamma's checks
  const int64_t m = x.size(0), c = x.size(2), f = weight.size(0);
  for (const at::Tensor* t : {&grad, &out, &selected, &index}) {
    TORCH_CHECK_VALUE(t->sizes() == at::IntArrayRef({m, f}), "grad, out, selected and index must have shape (", m,
                      ", ", f, "), got ", t->sizes());
    TORCH_CHECK_VALUE(t->device() == x.device(), "the backward's tensors must be on the device of x");
  }
  TORCH_CHECK_TYPE(grad.scalar_type() == x.scalar_type() && out.scalar_type() == x.scalar_type() &&
                       selected.scalar_type() == x.scalar_type() && index.scalar_type() == at::kLong,
                   "grad, out and selected must have the dtype of x, index int64");
  TORCH_CHECK_VALUE(mean_x.sizes() == at::IntArrayRef({c}) && cov.sizes() == at::IntArrayRef({c, c}),
                    "mean_x and cov must have shapes (", c, ",) and (", c, ", ", c, ")");
  for (const at::Tensor* t : {&mean_x, &cov, &mean, &invstd, &scale}) {
    TORCH_CHECK_TYPE(t->scalar_type() == at::kDouble && t->device() == x.device(),
                     "the statistics must be float64 tensors on the device of x, got ", t->scalar_type());
  }
  for (const at::Tensor* t : {&mean, &invstd, &scale}) {
    TORCH_CHECK_VALUE(t->sizes() == at::IntArrayRef({f}), "mean, invstd and scale must have shape (", f, ",)");
  }
}

// The derivation of livip3d/compat/pfn_batch_norm.py, step by step.
PfnBatchNormForward pfn_batch_norm_max_forward_aten(const at::Tensor& x, const at::Tensor& weight,
                                                    const std::optional<at::Tensor>& gamma,
                                                    const std::optional<at::Tensor>& beta, double eps) {
  check_pfn_batch_norm(x, weight, gamma, beta);
  PfnBatchNormForward r;
  const int64_t m = x.size(0), p = x.size(1), c = x.size(2), n = m * p;
  const at::Tensor rows = cast(x.reshape({n, c}), at::kDouble);
  r.mean_x = n ? rows.mean(0) : at::zeros({c}, rows.options());
  const at::Tensor centred = rows.sub(r.mean_x);
  r.cov = at::matmul(centred.t(), centred).div(std::max<int64_t>(n, 1));  // (C, C)
  const at::Tensor w = cast(weight, at::kDouble);
  r.mean = at::matmul(w, r.mean_x);                                     // (F,)
  r.var = at::matmul(w, r.cov).mul(w).sum(1);                           // (F,), biased
  r.invstd = at::rsqrt(r.var.add(eps));
  r.scale = gamma.has_value() ? r.invstd.mul(cast(*gamma, at::kDouble)) : r.invstd.clone();  // outputs never alias
  const at::Tensor shift =
      beta.has_value() ? cast(*beta, at::kDouble).sub(r.mean.mul(r.scale)) : r.mean.neg().mul(r.scale);
  // One max over the slots: channels with s_f < 0 take the max of -y (their weight rows negated).
  const at::Tensor sign = cast(at::where(r.scale.lt(0), c10::Scalar(-1.0), c10::Scalar(1.0)), weight.scalar_type());
  auto [signed_max, index] = at::matmul(x, weight.mul(sign.unsqueeze(1)).t()).max(1);  // (M, F)
  // s_f == 0: every slot gives the same z, so slot 0, as torch.max over equal values.
  const at::Tensor flat = r.scale.eq(0);
  signed_max = at::where(flat, at::matmul(x.select(1, 0), weight.t()), signed_max);
  r.index = at::where(flat, at::zeros_like(index), index);
  r.selected = signed_max.mul(sign);
  r.out = at::relu(r.selected.mul(cast(r.scale, x.scalar_type())).add(cast(shift, x.scalar_type())));
  return r;
}

// The gradient of y is, per channel, an affine function of y plus one entry per (pillar, channel)
// at the selected slot, so dW = dy^T x and dx = dy W reduce to the Gram matrix of x, its column
// sums and one product with a one-hot matrix of the selected slots.
PfnBatchNormGrads pfn_batch_norm_max_backward_aten(const at::Tensor& grad, const at::Tensor& x,
                                                   const at::Tensor& weight, const std::optional<at::Tensor>& gamma,
                                                   const at::Tensor& out, const at::Tensor& selected,
                                                   const at::Tensor& index, const at::Tensor& mean_x,
                                                   const at::Tensor& cov, const at::Tensor& mean,
                                                   const at::Tensor& invstd, const at::Tensor& scale,
                                                   std::array<bool, 2> output_mask) {
  check_pfn_batch_norm_backward(grad, x, weight, gamma, out, selected, index, mean_x, cov, mean, invstd, scale);
  const int64_t m = x.size(0), p = x.size(1), c = x.size(2), n = m * p;
  const at::Tensor w = cast(weight, at::kDouble);
  // relu'(0) = 0; out > 0 exactly where the pre-ReLU value is
  const at::Tensor dz = cast(at::where(out.gt(0), grad, c10::Scalar(0)), at::kDouble);
  const at::Tensor y_hat = cast(selected, at::kDouble).sub(mean).mul(invstd);
  const at::Tensor d_beta = dz.sum(0);
  const at::Tensor d_gamma = dz.mul(y_hat).sum(0);
  // dy = s dz_sel - s d_beta / N - s d_gamma / N * y_hat  =  sparse + a + b * y
  const int64_t rows = std::max<int64_t>(n, 1);  // no rows: every sum is 0, and so the gradients
  const at::Tensor b = scale.neg().mul(d_gamma).mul(invstd).div(rows);
  const at::Tensor a = scale.neg().mul(d_beta).div(rows).sub(b.mul(mean));
  const at::Tensor sparse = scale.mul(dz);  // (M, F)
  at::Tensor grad_x, grad_weight, grad_gamma, grad_beta;
  // The sparse part of dy as a one-hot (M * P, F) matrix: `sparse` at each pillar's selected
  // slot, zero elsewhere (deterministic, unlike an index_add), in float32 at least. Both
  // gradients are one product with it.
  at::Tensor slots;
  const auto acc = at::promote_types(x.scalar_type(), at::kFloat);
  if (output_mask[0] || output_mask[1]) {
    slots = at::zeros({m, p, w.size(0)}, x.options().dtype(acc));
    slots.scatter_(1, index.unsqueeze(1), cast(sparse, acc).unsqueeze(1));
    slots = slots.reshape({m * p, w.size(0)});
  }
  if (output_mask[0]) {
    // dx = a W + x (W^T diag(b) W) + the sparse rows times W
    const at::Tensor dx = cast(at::matmul(a, w), x.scalar_type())
                              .add(at::matmul(x, cast(at::matmul(w.t(), b.unsqueeze(1).mul(w)), x.scalar_type())));
    grad_x = dx.add(cast(at::matmul(slots, cast(w, acc)).reshape({m, p, c}), x.scalar_type()));
  }
  if (output_mask[1]) {
    // dW = dy^T x = a sum(x) + b (W sum(x x^T)) + the sparse rows' transpose times x (a product
    // over the N rows in `acc`, as mmdet3d's own dW = dy^T x is in the input's precision)
    const at::Tensor sum_x = mean_x.mul(n);
    const at::Tensor second = cov.mul(n).add(at::outer(sum_x, mean_x));  // sum over rows of x x^T
    // as (x^T slots)^T: the same product, 3x faster than slots^T x on a CPU BLAS (N ~ 600 k rows)
    const at::Tensor sparse_term = cast(at::matmul(cast(x.reshape({m * p, c}), acc).t(), slots).t(), at::kDouble);
    grad_weight = cast(a.unsqueeze(1).mul(sum_x).add(b.unsqueeze(1).mul(at::matmul(w, second))).add(sparse_term),
                       weight.scalar_type());
  }
  if (gamma.has_value()) {
    grad_gamma = cast(d_gamma, gamma->scalar_type());
    grad_beta = cast(d_beta, gamma->scalar_type());
  }
  return {grad_x, grad_weight, grad_gamma, grad_beta};
}

namespace {

PfnBatchNormForwardTuple forward_aten(const at::Tensor& x, const at::Tensor& weight,
                                      const std::optional<at::Tensor>& gamma, const std::optional<at::Tensor>& beta,
                                      double eps) {
  return pfn_batch_norm_max_forward_aten(x, weight, gamma, beta, eps).as_tuple();
}

// Without autograd (no grad, inference, fake tensors): the forward op, three of its outputs.
std::tuple<at::Tensor, at::Tensor, at::Tensor> pfn_batch_norm_max(const at::Tensor& x, const at::Tensor& weight,
                                                                  const std::optional<at::Tensor>& gamma,
                                                                  const std::optional<at::Tensor>& beta, double eps) {
  using Opt = std::optional<at::Tensor>;
  using Signature = PfnBatchNormForwardTuple(const at::Tensor&, const at::Tensor&, const Opt&, const Opt&, double);
  static auto op = c10::Dispatcher::singleton()
                       .findSchemaOrThrow("livip3d::_pfn_batch_norm_max_forward", "")
                       .typed<Signature>();
  const PfnBatchNormForwardTuple r = op.call(x, weight, gamma, beta, eps);
  return {std::get<0>(r), std::get<1>(r), std::get<2>(r)};
}

}  // namespace

TORCH_LIBRARY_FRAGMENT(livip3d, m) {
  m.def("pfn_batch_norm_max(Tensor x, Tensor weight, Tensor? gamma, Tensor? beta, float eps) -> (Tensor, Tensor, Tensor)");
  m.def("_pfn_batch_norm_max_forward(Tensor x, Tensor weight, Tensor? gamma, Tensor? beta, float eps) -> (Tensor out, "
        "Tensor mean, Tensor var, Tensor selected, Tensor index, Tensor mean_x, Tensor cov, Tensor invstd, Tensor scale)");
  m.def("_pfn_batch_norm_max_backward(Tensor grad, Tensor x, Tensor weight, Tensor? gamma, Tensor out, "
        "Tensor selected, Tensor index, Tensor mean_x, Tensor cov, Tensor mean, Tensor invstd, Tensor scale, "
        "bool[2] output_mask) -> (Tensor grad_x, Tensor grad_weight, Tensor grad_gamma, Tensor grad_beta)");
}

TORCH_LIBRARY_IMPL(livip3d, CompositeExplicitAutograd, m) {
  m.impl("pfn_batch_norm_max", &pfn_batch_norm_max);
  m.impl("_pfn_batch_norm_max_forward", &forward_aten);
  m.impl("_pfn_batch_norm_max_backward", &pfn_batch_norm_max_backward_aten);
}

}  // namespace livip3d
