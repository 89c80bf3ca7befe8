"""One PFN layer in training mode without its (M, P, F) intermediates:
``max over P of relu(batch_norm(x @ weight.T))``, with the batch norm's batch statistics.

mmdet3d's ``PFNLayer`` materialises ``y = x W^T`` (M, P, F), normalises it (three passes), applies
the ReLU and takes the max over the P slots; its backward goes through each of those tensors again.
Two facts make most of that unnecessary:

* The batch norm is, per channel f, an affine map ``z = s_f y + t_f`` (``s_f = gamma_f / sqrt(var_f +
  eps)``, ``t_f = beta_f - mean_f s_f``) and ReLU is monotonic, so the max over P of
  ``relu(z)`` is ``relu(s_f * max_p y + t_f)`` when ``s_f >= 0`` and ``relu(s_f * min_p y + t_f)``
  when ``s_f < 0``: only the max and min of y over P are needed, and the slot they come from.
* y is linear in x, so its per-channel mean and variance over the N = M * P rows follow from the
  column sums and the C x C Gram matrix of x (C ~ 10, F ~ 64): ``mean = W mean_x``,
  ``var = diag(W Cov_x W^T)``. In the backward the gradient of y is, per channel, an affine
  function of y plus one entry per (pillar, channel) (the selected slot), so ``dW = dy^T x`` and
  ``dx = dy W`` again reduce to the Gram matrix, the column sums and one product each with the
  one-hot (N, F) matrix of those entries.

The op is ``torch.ops.livip3d.pfn_batch_norm_max`` (``csrc/pfn_batch_norm.cpp``; docs/design.md
§6.2): ATen calls on the CPU, and on a GPU six CUDA kernels per forward + backward instead of ~60
small ATen calls, because there the layer's launches cost more host time than its arithmetic.

The statistics are taken in float64 (the Gram matrix of centred x, no cancellation); the products
with the one-hot matrix in float32 at least, as mmdet3d's own ``dy^T x`` and ``dy W`` are. The
float32 result is at least as close to a float64 truth as mmdet3d's (tested within 4x of its error).
Padded slots count in the statistics, as in mmdet3d (they are rows of x like any other).
Ties: where two slots give the same y the first is selected, as torch.max / torch.min return;
where s_f == 0 every slot gives the same z and slot 0 is selected, as torch.max over equal values
does. The statistics come first (they do not need y), so one max over the slots serves every
channel: a channel with s_f < 0 takes the max of x (-W_f)^T, which is minus the min of y.
"""
from __future__ import annotations

import torch
from torch import nn

from .. import ops  # loads the compiled library (pfn_batch_norm_max)


def applies(norm: nn.Module) -> bool:
    """Whether `norm` is a plain BatchNorm1d that normalises with batch statistics in this call
    (training mode, or no running statistics). SyncBatchNorm is left to torch: its statistics
    come from every process."""
    return type(norm) is nn.BatchNorm1d and (norm.training or norm.running_mean is None)


def _update_running_stats(norm: nn.BatchNorm1d, mean: torch.Tensor, var: torch.Tensor, n: int) -> None:
    """What torch's batch_norm does to the running statistics in training mode."""
    if not (norm.training and norm.track_running_stats):
        return
    norm.num_batches_tracked.add_(1)
    factor = 1.0 / float(norm.num_batches_tracked) if norm.momentum is None else norm.momentum
    unbiased = var * (n / max(n - 1, 1))
    norm.running_mean.mul_(1 - factor).add_(mean.to(norm.running_mean.dtype), alpha=factor)
    norm.running_var.mul_(1 - factor).add_(unbiased.to(norm.running_var.dtype), alpha=factor)


def linear_batch_norm_relu_max(x: torch.Tensor, weight: torch.Tensor, norm: nn.BatchNorm1d) -> torch.Tensor:
    """``max over P of relu(norm(x @ weight.T))`` for x (M, P, C), weight (F, C), `norm` a
    BatchNorm1d(F) normalising with batch statistics (`applies(norm)`): (M, 1, F), with the
    running statistics updated as torch's batch_norm does. Equal to mmdet3d's PFN layer up to
    rounding (module docstring)."""
    gamma = norm.weight if norm.affine else None
    beta = norm.bias if norm.affine else None
    out, mean, var = torch.ops.livip3d.pfn_batch_norm_max(x, weight, gamma, beta, norm.eps)
    with torch.no_grad():
        _update_running_stats(norm, mean, var, x.shape[0] * x.shape[1])
    return out.unsqueeze(1)
