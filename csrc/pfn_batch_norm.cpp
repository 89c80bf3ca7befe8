// Schema, checks and the forward math of pfn_batch_norm_max (livip3d/compat/pfn_batch_norm.py).
#include "pfn_batch_norm.h"

#include <ATen/ATen.h>
#include <torch/library.h>

namespace livip3d {

namespace {

void check_pfn_batch_norm(const at::Tensor& x, const at::Tensor& weight, const std::optional<at::Tensor>& gamma,
                          const std::optional<at::Tensor>& beta) {
  TORCH_CHECK_VALUE(x.dim() == 3, "x must be a 3-D tensor (M, P, C), got shape ", x.sizes());
  TORCH_CHECK_VALUE(weight.dim() == 2 && weight.size(1) == x.size(2), "weight must have shape (F, ", x.size(2),
                    "), got ", weight.sizes());
  TORCH_CHECK_VALUE(x.size(1) >= 1, "x must have at least one slot (P >= 1), got shape ", x.sizes());
  TORCH_CHECK_TYPE(at::isFloatingType(x.scalar_type()) && weight.scalar_type() == x.scalar_type(),
                   "x (", x.scalar_type(), ") and weight (", weight.scalar_type(), ") must share one floating dtype");
  TORCH_CHECK_VALUE(gamma.has_value() == beta.has_value(), "gamma and beta must be given together (affine) or not");
  for (const auto* t : {&gamma, &beta}) {
    if (t->has_value()) {
      TORCH_CHECK_VALUE((*t)->dim() == 1 && (*t)->size(0) == weight.size(0), "gamma and beta must have shape (",
                        weight.size(0), ",), got ", (*t)->sizes());
    }
  }
}

}  // namespace

// The derivation of livip3d/compat/pfn_batch_norm.py, step by step.
PfnBatchNormForward pfn_batch_norm_max_forward(const at::Tensor& x, const at::Tensor& weight,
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
  r.scale = gamma.has_value() ? r.invstd.mul(cast(*gamma, at::kDouble)) : r.invstd;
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
  r.z = r.selected.mul(cast(r.scale, x.scalar_type())).add(cast(shift, x.scalar_type()));
  r.out = at::relu(r.z);
  return r;
}

namespace {

std::tuple<at::Tensor, at::Tensor, at::Tensor> pfn_batch_norm_max(const at::Tensor& x, const at::Tensor& weight,
                                                                  const std::optional<at::Tensor>& gamma,
                                                                  const std::optional<at::Tensor>& beta, double eps) {
  PfnBatchNormForward r = pfn_batch_norm_max_forward(x, weight, gamma, beta, eps);
  return {r.out, r.mean, r.var};
}

}  // namespace

TORCH_LIBRARY_FRAGMENT(livip3d, m) {
  m.def("pfn_batch_norm_max(Tensor x, Tensor weight, Tensor? gamma, Tensor? beta, float eps) -> (Tensor, Tensor, Tensor)");
}

TORCH_LIBRARY_IMPL(livip3d, CompositeExplicitAutograd, m) {
  m.impl("pfn_batch_norm_max", &pfn_batch_norm_max);
}

}  // namespace livip3d
