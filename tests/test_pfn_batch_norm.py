"""livip3d.compat.pfn_batch_norm (one PFN layer in training mode from the Gram matrix of its input)
against the plain composition max(relu(batch_norm(linear(x)))) in float64: outputs, every
gradient and the running statistics, for the batch-norm settings a config can pick, negative and
zero gammas (the min and the tie branch), and on CUDA."""
from __future__ import annotations

import copy

import pytest
import torch
import torch.nn.functional as F
from torch import nn

from helpers import devices
from livip3d.compat import pfn_batch_norm


def _plain(x, weight, norm):
    y = F.linear(x, weight)
    z = F.relu(norm(y.permute(0, 2, 1).contiguous()))  # mmdet3d's (M, F, P) layout
    return torch.max(z, dim=2, keepdim=True)[0].permute(0, 2, 1)


def _case(seed, m=300, p=12, c=9, f=16, dtype=torch.float64, device="cpu"):
    gen = torch.Generator().manual_seed(seed)
    x = torch.randn(m, p, c, generator=gen, dtype=torch.float64) * 3 + 5  # a large mean: the Gram must be centred
    x[:, p // 2:] *= (torch.rand(m, 1, 1, generator=gen, dtype=torch.float64) > 0.5)  # padded (zero) slots
    weight = torch.randn(f, c, generator=gen, dtype=torch.float64) * 0.3
    return x.to(device, dtype), weight.to(device, dtype), gen


def _compare(norm_args, gamma=None, seed=0, device="cpu", x_grad=True):
    x, weight, gen = _case(seed, device=device)
    g = torch.randn(x.shape[0], 1, weight.shape[0], generator=gen, dtype=torch.float64).to(device)
    norm = nn.BatchNorm1d(weight.shape[0], **norm_args).to(device, torch.float64).train()
    if gamma is not None and norm.affine:
        with torch.no_grad():
            norm.weight.copy_(gamma.to(device))
            norm.bias.copy_(torch.linspace(-0.5, 0.5, weight.shape[0], dtype=torch.float64))
    results = []
    for fn, module in ((_plain, norm), (pfn_batch_norm.linear_batch_norm_relu_max, copy.deepcopy(norm))):
        assert pfn_batch_norm.applies(module)
        leaves = [x.clone().requires_grad_(x_grad), weight.clone().requires_grad_()]
        params = list(module.parameters())
        for _ in range(2):  # twice: the running statistics' second update
            out = fn(leaves[0], leaves[1], module)
        grads = torch.autograd.grad((out * g).sum(), [t for t in leaves if t.requires_grad] + params)
        results.append((out.detach(), grads, [b.clone() for b in module.buffers()]))
    (out_a, grads_a, buf_a), (out_b, grads_b, buf_b) = results
    torch.testing.assert_close(out_b, out_a, rtol=1e-10, atol=1e-10)
    assert len(grads_a) == len(grads_b)
    for i, (a, b) in enumerate(zip(grads_a, grads_b)):
        torch.testing.assert_close(b, a, rtol=1e-9, atol=1e-9, msg=lambda s: f"gradient {i}: {s}")
    for a, b in zip(buf_a, buf_b):
        torch.testing.assert_close(b, a, rtol=1e-10, atol=1e-10)


@pytest.mark.parametrize("norm_args", [dict(eps=1e-3, momentum=0.01), dict(momentum=None),
                                       dict(affine=False), dict(track_running_stats=False)],
                         ids=["mmdet3d", "cumulative", "no-affine", "no-running-stats"])
@pytest.mark.parametrize("device", devices)
def test_matches_the_plain_layer(norm_args, device):
    _compare(norm_args, device=device)


@pytest.mark.parametrize("device", devices)
def test_negative_and_zero_gammas(device):
    """A negative gamma takes each pillar's minimum slot, a zero gamma (+0 or -0) slot 0, as
    torch.max over equal values does."""
    gamma = torch.linspace(-1.5, 1.5, 16, dtype=torch.float64)
    gamma[3] = 0.0
    gamma[10] = -0.0
    gamma[12] = 0.0  # its beta is positive: a live tie (gamma[3]'s is negative: relu is 0)
    _compare(dict(eps=1e-3, momentum=0.01), gamma=gamma, device=device)


def test_weight_gradient_only():
    _compare(dict(eps=1e-3, momentum=0.01), x_grad=False)


def test_applies_only_to_batch_statistics():
    norm = nn.BatchNorm1d(4)
    assert pfn_batch_norm.applies(norm.train())
    assert not pfn_batch_norm.applies(norm.eval())
    assert pfn_batch_norm.applies(nn.BatchNorm1d(4, track_running_stats=False).eval())
    assert not pfn_batch_norm.applies(nn.SyncBatchNorm(4))


@pytest.mark.parametrize("device", devices)
def test_float32_error_no_worse_than_plain(device):
    """float32 against the float64 truth: within the plain float32 composition's own error."""
    x, weight, gen = _case(3, m=2000, p=20, c=10, f=64, device=device)
    g = torch.randn(2000, 1, 64, generator=gen, dtype=torch.float64).to(device)
    errors = {}
    truth = None
    for label, fn, dtype in (("truth", _plain, torch.float64), ("plain", _plain, torch.float32),
                             ("gram", pfn_batch_norm.linear_batch_norm_relu_max, torch.float32)):
        norm = nn.BatchNorm1d(64, eps=1e-3, momentum=0.01).to(device, dtype).train()
        w = weight.to(dtype).requires_grad_()
        out = fn(x.to(dtype), w, norm)
        (grad_w,) = torch.autograd.grad((out * g.to(dtype)).sum(), [w])
        result = [out.double(), grad_w.double()]
        if truth is None:
            truth = result
            continue
        errors[label] = [float((r - t).abs().max() / t.abs().max()) for r, t in zip(result, truth)]
    for i, what in enumerate(("forward", "weight gradient")):
        assert errors["gram"][i] <= 4 * max(errors["plain"][i], 2 ** -24), (what, errors)


# ------------------------------------------------------------------ the op itself (C++, ATen calls)
@pytest.mark.parametrize("device", devices)
@pytest.mark.parametrize("affine", [True, False])
def test_op_opcheck_and_gradcheck(device, affine):
    """torch.ops.livip3d.pfn_batch_norm_max: schema, fake tensors, autograd registration, and
    float64 gradients against finite differences (x, weight, gamma, beta; no padded slots, whose
    ties would make the max's derivative undefined)."""
    gen = torch.Generator().manual_seed(3)
    x = (torch.randn(20, 5, 6, generator=gen, dtype=torch.float64) * 3 + 5).to(device)
    weight = (torch.randn(7, 6, generator=gen, dtype=torch.float64) * 0.3).to(device)
    gamma = (torch.randn(7, generator=gen, dtype=torch.float64) + 0.5).to(device) if affine else None
    beta = torch.randn(7, generator=gen, dtype=torch.float64).to(device) if affine else None
    leaves = [t.requires_grad_(True) for t in (x, weight, gamma, beta) if t is not None]
    torch.library.opcheck(torch.ops.livip3d.pfn_batch_norm_max, (x, weight, gamma, beta, 1e-3))

    def out(*tensors):
        args = list(tensors) + [None, None] if not affine else list(tensors)
        return torch.ops.livip3d.pfn_batch_norm_max(*args, 1e-3)[0]
    assert torch.autograd.gradcheck(out, tuple(leaves))


@pytest.mark.parametrize("make, error, match", [
    (lambda x, w: (x[0], w, None, None), ValueError, r"x must be a 3-D tensor \(M, P, C\)"),
    (lambda x, w: (x, w[:, :-1], None, None), ValueError, r"weight must have shape \(F, 9\)"),
    (lambda x, w: (x, w.float(), None, None), TypeError, r"must share one floating dtype"),
    (lambda x, w: (x, w, torch.ones(16, dtype=torch.float64), None), ValueError, r"gamma and beta must be given together"),
    (lambda x, w: (x, w, torch.ones(3, dtype=torch.float64), torch.ones(3, dtype=torch.float64)), ValueError,
     r"gamma and beta must have shape \(16,\)"),
    (lambda x, w: (x[:, :0], w, None, None), ValueError, r"at least one slot"),
], ids=["x 2-D", "weight width", "dtypes differ", "gamma alone", "gamma shape", "no slots"])
def test_op_bad_input(make, error, match):
    x, weight, _ = _case(4, m=10, p=4)
    with pytest.raises(error, match=match):
        torch.ops.livip3d.pfn_batch_norm_max(*make(x, weight), 1e-3)


def test_op_backward_bad_input():
    """The backward op checks what it is given (its CUDA kernels index with it)."""
    x, weight, _ = _case(4, m=10, p=4)
    r = torch.ops.livip3d._pfn_batch_norm_max_forward(x, weight, None, None, 1e-3)
    out, mean, var, selected, index, mean_x, cov, invstd, scale = r
    args = [torch.ones_like(out), x, weight, None, out, selected, index, mean_x, cov, mean, invstd, scale, [True, True]]
    torch.ops.livip3d._pfn_batch_norm_max_backward(*args)
    with pytest.raises(ValueError, match=r"grad, out, selected and index must have shape \(10, 16\)"):
        torch.ops.livip3d._pfn_batch_norm_max_backward(*([out[:5]] + args[1:]))
    with pytest.raises(TypeError, match="index int64"):
        torch.ops.livip3d._pfn_batch_norm_max_backward(*(args[:6] + [index.int()] + args[7:]))
    with pytest.raises(ValueError, match=r"mean, invstd and scale must have shape \(16,\)"):
        torch.ops.livip3d._pfn_batch_norm_max_backward(*(args[:11] + [scale[:3]] + args[12:]))


@pytest.mark.parametrize("device", devices)
def test_no_pillars(device):
    """M = 0: an empty output, statistics of nothing (mean 0, var 0) and zero gradients, not NaN."""
    weight = torch.randn(16, 9, dtype=torch.float64, device=device, requires_grad=True)
    gamma = torch.ones(16, dtype=torch.float64, device=device, requires_grad=True)
    beta = torch.zeros(16, dtype=torch.float64, device=device, requires_grad=True)
    x = torch.zeros(0, 4, 9, dtype=torch.float64, device=device, requires_grad=True)
    out, mean, var = torch.ops.livip3d.pfn_batch_norm_max(x, weight, gamma, beta, 1e-3)
    assert out.shape == (0, 16) and not mean.any() and not var.any()
    grads = torch.autograd.grad(out.sum(), [x, weight, gamma, beta])
    assert grads[0].shape == x.shape
    for g in grads[1:]:
        assert torch.equal(g, torch.zeros_like(g))


# ---------------------------------------------------------------- the CUDA kernels against the CPU
def _run_op(x, weight, gamma, beta, g):
    leaves = [t.detach().clone().requires_grad_() for t in (x, weight, gamma, beta)]
    out, mean, var = torch.ops.livip3d.pfn_batch_norm_max(*leaves, 1e-3)
    grads = torch.autograd.grad((out * g).sum(), leaves)
    return [out, mean, var, *grads]


def _paper_case(seed, m=3000, p=20, c=11, f=64, dtype=torch.float64):
    x, weight, gen = _case(seed, m=m, p=p, c=c, f=f, dtype=dtype)
    gamma = (torch.randn(f, generator=gen, dtype=torch.float64) + 0.3).to(dtype)  # some negative
    gamma[min(5, f - 1)] = 0.0
    beta = torch.randn(f, generator=gen, dtype=torch.float64).to(dtype)
    g = torch.randn(m, f, generator=gen, dtype=torch.float64).to(dtype)
    return x, weight, gamma, beta, g


@pytest.mark.cuda
@pytest.mark.parametrize("shape", [dict(), dict(m=7, p=3, c=4, f=5), dict(m=2, p=1, c=20, f=130), dict(c=100, f=8)],
                         ids=["paper", "small", "one-slot-wide", "past-the-kernels"])
def test_cuda_matches_cpu_float64(shape):
    """float64 on the GPU (the kernels; the last shape falls back to the ATen version) against the
    CPU: outputs, statistics and every gradient to 1e-10, the same slots selected."""
    x, weight, gamma, beta, g = _paper_case(0, **shape)
    cpu = _run_op(x, weight, gamma, beta, g)
    cuda = _run_op(*(t.cuda() for t in (x, weight, gamma, beta, g)))
    names = ["out", "mean", "var", "grad x", "grad weight", "grad gamma", "grad beta"]
    for name, a, b in zip(names, cpu, cuda):
        torch.testing.assert_close(b.cpu(), a, rtol=1e-10, atol=1e-10, msg=lambda s: f"{name}: {s}")
    fwd = [torch.ops.livip3d._pfn_batch_norm_max_forward(*(t.to(d) for t in (x, weight, gamma, beta)), 1e-3)
           for d in ("cpu", "cuda")]
    assert torch.equal(fwd[1][4].cpu(), fwd[0][4]), "selected slots differ"


@pytest.mark.cuda
@pytest.mark.parametrize("dtype", [torch.float32, torch.float16, torch.bfloat16])
def test_cuda_low_precision_against_float64(dtype):
    """float32, float16 and bfloat16 on the GPU against the float64 truth: within 4x the CPU's own
    error at that dtype (the ATen version), or that dtype's resolution on a value of 1."""
    x, weight, gamma, beta, g = _paper_case(1, m=1500)
    truth = _run_op(x, weight, gamma, beta, g)
    low = [t.to(dtype) for t in (x, weight, gamma, beta, g)]
    cpu = _run_op(*low)
    cuda = _run_op(*(t.cuda() for t in low))
    eps = torch.finfo(dtype).eps
    for i, name in enumerate(["out", "mean", "var", "grad x", "grad weight", "grad gamma", "grad beta"]):
        scale = truth[i].abs().max().clamp_min(1e-30)
        err = {k: float((r[i].double().cpu() - truth[i]).abs().max() / scale) for k, r in (("cpu", cpu), ("cuda", cuda))}
        assert err["cuda"] <= 4 * max(err["cpu"], eps), (name, err)


@pytest.mark.cuda
def test_cuda_deterministic():
    """No atomics: forward and backward bitwise equal run to run (20 repeats), under deterministic mode too."""
    x, weight, gamma, beta, g = (t.float().cuda() for t in _paper_case(2, m=8000))
    first = _run_op(x, weight, gamma, beta, g)
    with _deterministic():
        for _ in range(20):
            again = _run_op(x, weight, gamma, beta, g)
            for a, b in zip(first, again):
                assert torch.equal(a, b)


class _deterministic:
    def __enter__(self):
        self.before = torch.are_deterministic_algorithms_enabled()
        torch.use_deterministic_algorithms(True)

    def __exit__(self, *exc):
        torch.use_deterministic_algorithms(self.before)


@pytest.mark.cuda
def test_cuda_non_finite_like_cpu():
    """A NaN or an inf in one pillar's slot: NaN and inf land where the CPU's do."""
    x, weight, gamma, beta, g = _paper_case(3, m=200)
    for value in (float("nan"), float("inf")):
        bad = x.clone()
        bad[17, 2, 1] = value
        cpu = _run_op(bad, weight, gamma, beta, g)
        cuda = _run_op(*(t.cuda() for t in (bad, weight, gamma, beta, g)))
        for a, b in zip(cpu, cuda):
            assert torch.equal(a.isnan(), b.cpu().isnan()) and torch.equal(a.isinf(), b.cpu().isinf())


@pytest.mark.cuda
def test_cuda_tiny_float16_scale_like_cpu():
    """float16 scales below 2^-25 round to 0 in float16: the kernel still takes the sign and the
    zero test from the float64 scale, so it selects the slots the ATen version does and gives
    gamma the same gradient (the output alone cannot tell: it is the shift there)."""
    x, weight, gamma, beta, g = (t.half() for t in _paper_case(6, m=400))
    weight *= 8  # y's spread ~10: invstd ~0.1
    gamma[:8] = torch.tensor([6e-8, -6e-8, 1.2e-7, -1.2e-7, 6e-8, -6e-8, 1.8e-7, -1.8e-7], dtype=torch.float16)
    fwd = [torch.ops.livip3d._pfn_batch_norm_max_forward(*(t.to(d) for t in (x, weight, gamma, beta)), 1e-3)
           for d in ("cpu", "cuda")]
    tiny = fwd[0][8][:8]
    assert (tiny != 0).all() and (tiny.abs() < 2.0 ** -25).all() and (tiny.half() == 0).all(), tiny
    want, got = fwd[0][4][:, :8], fwd[1][4][:, :8].cpu()
    assert (want != 0).float().mean() > 0.5  # a scale taken as 0 would select slot 0 everywhere
    # float16 rounding of y may break a near-tie differently (another summation order): a few
    assert (got != want).float().mean() < 0.01, "selected slots differ"
    truth = _run_op(*(t.double() for t in (x, weight, gamma, beta, g)))[5][:8]
    cpu = _run_op(x, weight, gamma, beta, g)[5][:8].double()
    cuda = _run_op(*(t.cuda() for t in (x, weight, gamma, beta, g)))[5][:8].double().cpu()
    scale = truth.abs().max()
    err_cpu, err_cuda = ((r - truth).abs().max() / scale for r in (cpu, cuda))
    assert err_cuda <= 4 * max(err_cpu, torch.finfo(torch.float16).eps), (err_cpu, err_cuda)


@pytest.mark.cuda
def test_cuda_inf_in_row_zero_like_cpu():
    """An inf in the first row (the kernels' shift): mean_x is inf where the CPU's is, not NaN."""
    x, weight, gamma, beta, _ = _paper_case(7, m=100)
    x[0, 0, 2] = float("inf")
    x[0, 0, 4] = -float("inf")
    cpu, cuda = (torch.ops.livip3d._pfn_batch_norm_max_forward(*(t.to(d) for t in (x, weight, gamma, beta)), 1e-3)
                 for d in ("cpu", "cuda"))
    mean_x = cuda[5].cpu()
    torch.testing.assert_close(mean_x, cpu[5], rtol=1e-12, atol=1e-12)  # inf compares equal to inf
    assert mean_x[2] == float("inf") and mean_x[4] == -float("inf")
    for a, b in zip(cpu, cuda):
        if a.is_floating_point():
            assert torch.equal(a.isnan(), b.cpu().isnan()) and torch.equal(a.isinf(), b.cpu().isinf())


@pytest.mark.parametrize("device", devices)
def test_beta_in_another_dtype(device):
    """gamma and beta need not share x's dtype (the ATen version casts them; on CUDA such a call
    takes it instead of the kernels): float32 x and gamma, float64 beta."""
    x, weight, gamma, beta, g = _paper_case(4, m=300, dtype=torch.float32)
    args = [t.to(device) for t in (x, weight, gamma)] + [beta.double().to(device)]
    got = _run_op(*args, g.to(device))
    want = _run_op(x, weight, gamma, beta.double(), g)
    for a, b in zip(want, got):
        torch.testing.assert_close(b.cpu(), a, rtol=1e-5, atol=1e-5)


@pytest.mark.parametrize("device", devices)
def test_backward_op_takes_strided_statistics(device):
    """The backward op reads mean, invstd and scale through views as well as fresh tensors."""
    x, weight, gamma, beta, g = (t.to(device) for t in _paper_case(5, m=200))
    out, mean, var, selected, index, mean_x, cov, invstd, scale = torch.ops.livip3d._pfn_batch_norm_max_forward(
        x, weight, gamma, beta, 1e-3)
    args = [g, x, weight, gamma, out, selected, index, mean_x, cov]
    dense = torch.ops.livip3d._pfn_batch_norm_max_backward(*args, mean, invstd, scale, [True, True])
    strided = [torch.stack([t, t], dim=1)[:, 0] for t in (mean, invstd, scale)]
    assert not strided[0].is_contiguous()
    viewed = torch.ops.livip3d._pfn_batch_norm_max_backward(*args, *strided, [True, True])
    for a, b in zip(dense, viewed):
        assert torch.equal(a, b)
