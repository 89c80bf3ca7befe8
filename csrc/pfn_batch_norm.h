// pfn_batch_norm_max: one PFN layer in training mode, max over P of relu(batch_norm(x @ weight.T))
// with the batch statistics, without its (M, P, F) intermediates (livip3d/compat/pfn_batch_norm.py
// says how: the statistics from the Gram matrix of x, one max over the slots; docs/design.md §6.2).
//
// Three ops: the public pfn_batch_norm_max (out, mean, var) and the forward and backward it is
// made of, _pfn_batch_norm_max_forward (which also returns what the backward needs) and
// _pfn_batch_norm_max_backward. Both have an ATen implementation (CompositeExplicitAutograd: the
// CPU, fake tensors, and CUDA shapes past the kernels' limits) and CUDA kernels
// (csrc/cuda/pfn_batch_norm_kernel.cu), because on a GPU the ATen version's ~60 small calls per
// training step cost far more host time than their kernels take.
#pragma once

#include <ATen/core/Tensor.h>

#include <array>
#include <optional>
#include <tuple>

namespace livip3d {

// _pfn_batch_norm_max_forward's outputs, in schema order (PfnBatchNormForward's fields).
using PfnBatchNormForwardTuple = std::tuple<at::Tensor, at::Tensor, at::Tensor, at::Tensor, at::Tensor, at::Tensor,
                                            at::Tensor, at::Tensor, at::Tensor>;

// The forward and what its backward needs, in _pfn_batch_norm_max_forward's output order.
struct PfnBatchNormForward {
  at::Tensor out, mean, var;              // (M, F) in x's dtype; (F,), (F,) float64, biased variance
  at::Tensor selected, index;             // y = x W^T at each (pillar, channel)'s selected slot, that slot (int64)
  at::Tensor mean_x, cov, invstd, scale;  // float64: mean (C,) and covariance (C, C) of the rows of x;
                                          // 1 / sqrt(var + eps) and gamma / sqrt(var + eps) (F,)
  PfnBatchNormForwardTuple as_tuple() const {
    return {out, mean, var, selected, index, mean_x, cov, invstd, scale};
  }
};

// (grad_x, grad_weight, grad_gamma, grad_beta); grad_x / grad_weight undefined where output_mask
// says so, grad_gamma / grad_beta undefined without gamma.
using PfnBatchNormGrads = std::tuple<at::Tensor, at::Tensor, at::Tensor, at::Tensor>;

// t in `dtype`: t itself when it already is (Tensor::to returns its input then, which an op below
// autograd must not do for opcheck's schema check), else a converted copy.
inline at::Tensor cast(const at::Tensor& t, at::ScalarType dtype) {
  return t.scalar_type() == dtype ? t : t.to(dtype);
}

void check_pfn_batch_norm(const at::Tensor& x, const at::Tensor& weight, const std::optional<at::Tensor>& gamma,
                          const std::optional<at::Tensor>& beta);

// The backward op's arguments: shapes, dtypes and devices as the forward op returns them.
void check_pfn_batch_norm_backward(const at::Tensor& grad, const at::Tensor& x, const at::Tensor& weight,
                                   const std::optional<at::Tensor>& gamma, const at::Tensor& out,
                                   const at::Tensor& selected, const at::Tensor& index, const at::Tensor& mean_x,
                                   const at::Tensor& cov, const at::Tensor& mean, const at::Tensor& invstd,
                                   const at::Tensor& scale);

// The ATen implementations (any backend).
PfnBatchNormForward pfn_batch_norm_max_forward_aten(const at::Tensor& x, const at::Tensor& weight,
                                                    const std::optional<at::Tensor>& gamma,
                                                    const std::optional<at::Tensor>& beta, double eps);

PfnBatchNormGrads pfn_batch_norm_max_backward_aten(const at::Tensor& grad, const at::Tensor& x,
                                                   const at::Tensor& weight, const std::optional<at::Tensor>& gamma,
                                                   const at::Tensor& out, const at::Tensor& selected,
                                                   const at::Tensor& index, const at::Tensor& mean_x,
                                                   const at::Tensor& cov, const at::Tensor& mean,
                                                   const at::Tensor& invstd, const at::Tensor& scale,
                                                   std::array<bool, 2> output_mask);

}  // namespace livip3d
