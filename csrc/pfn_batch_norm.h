// pfn_batch_norm_max: one PFN layer in training mode, max over P of relu(batch_norm(x @ weight.T))
// with the batch statistics, without its (M, P, F) intermediates (livip3d/compat/pfn_batch_norm.py
// says how: the statistics from the Gram matrix of x, one max over the slots). In ATen ops, so one
// implementation serves every backend and fake tensors; the point of the C++ is host time (a
// Python autograd.Function of ~70 small ops costs more host time than its CUDA kernels).
#pragma once

#include <ATen/core/Tensor.h>

#include <optional>

namespace livip3d {

// The forward and what its backward needs.
struct PfnBatchNormForward {
  at::Tensor out, mean, var;                    // (M, F); (F,), (F,) float64, biased variance
  at::Tensor selected, index, z;                // y at the selected slot, that slot, the pre-ReLU value
  at::Tensor mean_x, cov, invstd, scale;        // float64 statistics of x and the per-channel affine map
};

// t in `dtype`: t itself when it already is (Tensor::to returns its input then, which an op below
// autograd must not do for opcheck's schema check), else a converted copy.
inline at::Tensor cast(const at::Tensor& t, at::ScalarType dtype) {
  return t.scalar_type() == dtype ? t : t.to(dtype);
}

PfnBatchNormForward pfn_batch_norm_max_forward(const at::Tensor& x, const at::Tensor& weight,
                                               const std::optional<at::Tensor>& gamma,
                                               const std::optional<at::Tensor>& beta, double eps);

}  // namespace livip3d
