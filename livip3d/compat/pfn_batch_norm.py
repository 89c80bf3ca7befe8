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
  ``dx = dy W`` again reduce to the Gram matrix, the column sums and a gather of the selected rows.

The statistics and the reductions over N are taken in float64 (the Gram matrix of centred x, no
cancellation), so the float32 result is at least as close to a float64 truth as mmdet3d's.
Padded slots count in the statistics, as in mmdet3d (they are rows of x like any other).
Ties: where two slots give the same y the first is selected, as torch.max / torch.min return;
where s_f == 0 every slot gives the same z and slot 0 is selected, as torch.max over equal values
does. The statistics come first (they do not need y), so one max over the slots serves every
channel: a channel with s_f < 0 takes the max of x (-W_f)^T, which is minus the min of y.
"""
from __future__ import annotations

import torch
from torch import nn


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


class _LinearBatchNormReluMax(torch.autograd.Function):
    @staticmethod
    def forward(ctx, x, weight, gamma, beta, eps):
        m, p, c = x.shape
        n = m * p
        rows = x.reshape(n, c).double()
        mean_x = rows.mean(dim=0) if n else rows.new_zeros(c)
        centred = rows - mean_x
        cov = centred.t() @ centred / max(n, 1)  # (C, C)
        del rows, centred
        w = weight.double()
        mean = w @ mean_x  # (F,)
        var = ((w @ cov) * w).sum(dim=1)  # (F,), biased, as the normalisation uses
        invstd = torch.rsqrt(var + eps)
        scale = invstd if gamma is None else invstd * gamma.double()
        shift = -mean * scale if beta is None else beta.double() - mean * scale
        # One max over the slots: the channels with s_f < 0 take the max of -y (their weight rows
        # negated, which negates y exactly), i.e. minus the min of y, first slot on ties as min's.
        sign = torch.where(scale < 0, -1.0, 1.0).to(weight.dtype)
        signed, index = torch.matmul(x, (weight * sign[:, None]).t()).max(dim=1)  # (M, F)
        # s_f == 0: every slot gives the same z, so slot 0, as torch.max over equal values (always
        # computed, 1/P of the matmul above: no host sync to ask whether any channel is flat)
        flat = scale == 0
        signed = torch.where(flat, torch.matmul(x[:, 0, :], weight.t()), signed)
        index = torch.where(flat, torch.zeros_like(index), index)
        selected = signed * sign  # y at the selected slot
        z = selected * scale.to(x.dtype) + shift.to(x.dtype)
        out = torch.relu(z)
        ctx.save_for_backward(x, weight, gamma, selected, index, z, mean_x, cov, mean, invstd, scale)
        ctx.n = n
        ctx.mark_non_differentiable(mean, var)
        return out, mean, var

    @staticmethod
    def backward(ctx, grad_out, _grad_mean, _grad_var):
        x, weight, gamma, selected, index, z, mean_x, cov, mean, invstd, scale = ctx.saved_tensors
        n = ctx.n
        m, p, c = x.shape
        w = weight.double()
        dz = torch.where(z > 0, grad_out, 0).double()  # (M, F): relu'(0) = 0, as torch's
        y_hat = (selected.double() - mean) * invstd  # the selected slots' normalised values
        d_beta = dz.sum(dim=0)  # (F,)
        d_gamma = (dz * y_hat).sum(dim=0)
        # dy = s dz_sel - s d_beta / N - s d_gamma / N * y_hat  =  sparse + a + b * y
        b = -scale * d_gamma * invstd / n
        a = -scale * d_beta / n - b * mean
        sparse = scale * dz  # (M, F): dy at each pillar's selected slot, beyond a + b y
        grad_x = grad_weight = None
        if ctx.needs_input_grad[0]:
            # dx = dy W = a W + x (W^T diag(b) W) + the sparse rows times W
            dx = (a @ w).to(x.dtype) + x @ (w.t() @ (b[:, None] * w)).to(x.dtype)
            # The sparse rows as a one-hot (M, P, F) product (deterministic, unlike an index_add),
            # in float32 at least: not a reduction over N, each entry sums the few channels whose
            # selected slot it is, and float64 would double the largest tensor of the step.
            acc = torch.promote_types(x.dtype, torch.float32)
            slots = torch.zeros(m, p, w.shape[0], dtype=acc, device=x.device)
            slots.scatter_(1, index.unsqueeze(1), sparse.to(acc).unsqueeze(1))
            grad_x = dx + (slots.reshape(m * p, -1) @ w.to(acc)).reshape(m, p, c).to(x.dtype)
        if ctx.needs_input_grad[1]:
            # dW = dy^T x = a sum(x) + b (W sum(x x^T)) + sum over pillars of sparse x_selected
            sum_x = mean_x * n
            second = cov * n + torch.outer(sum_x, mean_x)  # sum over rows of x x^T
            # each pillar's selected row of x per channel: rows m * P + index[m, f] of the (M * P, C) view
            flat_index = (index + torch.arange(m, device=x.device)[:, None] * p).reshape(-1)
            picked = x.reshape(m * p, c).index_select(0, flat_index).view(m, -1, c)  # (M, F, C)
            sparse_term = (picked * sparse.to(x.dtype).unsqueeze(-1)).sum(dim=0, dtype=torch.float64)
            grad_weight = (a[:, None] * sum_x + b[:, None] * (w @ second) + sparse_term).to(weight.dtype)
        grad_gamma = (d_gamma.to(gamma.dtype) if gamma is not None and ctx.needs_input_grad[2] else None)
        grad_beta = (d_beta.to(gamma.dtype) if gamma is not None and ctx.needs_input_grad[3] else None)
        return grad_x, grad_weight, grad_gamma, grad_beta, None


def linear_batch_norm_relu_max(x: torch.Tensor, weight: torch.Tensor, norm: nn.BatchNorm1d) -> torch.Tensor:
    """``max over P of relu(norm(x @ weight.T))`` for x (M, P, C), weight (F, C), `norm` a
    BatchNorm1d(F) normalising with batch statistics (`applies(norm)`): (M, 1, F), with the
    running statistics updated as torch's batch_norm does. Equal to mmdet3d's PFN layer up to
    rounding (module docstring)."""
    gamma = norm.weight if norm.affine else None
    beta = norm.bias if norm.affine else None
    out, mean, var = _LinearBatchNormReluMax.apply(x, weight, gamma, beta, norm.eps)
    with torch.no_grad():
        _update_running_stats(norm, mean, var, x.shape[0] * x.shape[1])
    return out.unsqueeze(1)
