"""bev_sample (docs/design.md §10, unfused): the op against the pure-torch reference
(F.grid_sample per head) on CPU and CUDA, layouts, gradients, gradcheck, opcheck, torch.compile,
low precision, argument checks and a randomized sweep."""
from __future__ import annotations

import numpy as np
import pytest
import torch

from livip3d import ops
from livip3d.reference.bev_deformable import bev_sample as reference

from helpers import bev_sample_inputs as make, devices

TOL = {torch.float32: dict(rtol=1e-5, atol=1e-6), torch.float64: dict(rtol=1e-12, atol=1e-12)}

CASES = {
    # name: (B, Nq, E, heads, H, W, P)
    "b2_h2_p3": (2, 5, 8, 2, 5, 7, 3),
    "b1_h4_p1_square": (1, 6, 16, 4, 6, 6, 1),
    "b2_h1_p5_H1": (2, 3, 3, 1, 1, 9, 5),  # one-row map
    "b1_h3_p2_W1": (1, 4, 12, 3, 8, 1, 2),  # one-column map
    "b1_h8_d32": (1, 3, 256, 8, 4, 5, 2),  # the paper's head dim: more than one warp of channels? no: 32
    "b1_h2_d40": (1, 3, 80, 2, 5, 4, 3),  # D > 32: lanes loop on CUDA
}


def layouts(value):
    yield "contiguous", value
    yield "channels_last", value.contiguous(memory_format=torch.channels_last)
    wide = torch.randn(value.shape[0], value.shape[1] + 3, *value.shape[2:], dtype=value.dtype, device=value.device)
    wide[:, 1:1 + value.shape[1]] = value
    yield "strided", wide[:, 1:1 + value.shape[1]]


@pytest.mark.parametrize("device", devices)
@pytest.mark.parametrize("dtype", [torch.float32, torch.float64])
@pytest.mark.parametrize("case", list(CASES))
def test_forward_matches_reference(case, dtype, device, gen):
    shape = CASES[case]
    value, grid = make(shape, dtype=dtype, gen=gen)
    expected = reference(value, grid, shape[3])
    for name, v in layouts(value.to(device)):
        out = ops.bev_sample(v, grid.to(device), shape[3])
        assert out.shape == expected.shape and out.dtype == dtype and out.device.type == device
        assert bool((out != 0).any())
        torch.testing.assert_close(out.cpu(), expected, **TOL[dtype], msg=lambda m: f"{name}: {m}")


@pytest.mark.parametrize("device", devices)
@pytest.mark.parametrize("case", list(CASES))
def test_backward_matches_reference(case, device, gen):
    shape = CASES[case]
    value, grid = make(shape, gen=gen)
    upstream = torch.randn(reference(value, grid, shape[3]).shape, generator=gen, dtype=torch.float64)
    v, g = value.clone().requires_grad_(), grid.clone().requires_grad_()
    expected = torch.autograd.grad((reference(v, g, shape[3]) * upstream).sum(), (v, g))
    for name, lay in layouts(value.to(device)):
        v, g = lay.detach().clone().requires_grad_(), grid.to(device).requires_grad_()
        if name == "strided":
            v = lay.detach().requires_grad_()
        got = torch.autograd.grad((ops.bev_sample(v, g, shape[3]) * upstream.to(device)).sum(), (v, g))
        for what, a, e in zip(("value", "grid"), got, expected):
            torch.testing.assert_close(a.cpu(), e, rtol=1e-10, atol=1e-11, msg=lambda m: f"{name} grad {what}: {m}")
        if name == "channels_last":
            assert got[0].is_contiguous(memory_format=torch.channels_last), "the value gradient keeps the layout"


def test_gradcheck(gen):
    shape = (2, 3, 6, 2, 4, 5, 2)
    for _ in range(100):  # no sample within 1e-3 px of a bilinear kink (integer pixel coordinates)
        value, grid = make(shape, spread=1.3, gen=gen)
        pix = torch.stack([((grid[..., 0] + 1) * shape[5] - 1) / 2, ((grid[..., 1] + 1) * shape[4] - 1) / 2], -1)
        if float((pix - pix.round()).abs().min()) > 1e-3:
            break
    value.requires_grad_()
    grid.requires_grad_()
    assert torch.autograd.gradcheck(lambda v, g: ops.bev_sample(v, g, 2), (value, grid), eps=1e-6, atol=1e-7)


@pytest.mark.parametrize("device", devices)
def test_opcheck(device, gen):
    value, grid = make((2, 3, 8, 2, 5, 4, 3), device=device, gen=gen)
    value.requires_grad_()
    grid.requires_grad_()
    torch.library.opcheck(torch.ops.livip3d.bev_sample.default, (value, grid, 2))
    grad = torch.randn(2, 3, 2, 3, 4, dtype=torch.float64, device=device)
    torch.library.opcheck(torch.ops.livip3d._bev_sample_backward.default, (grad, value.detach(), grid.detach(), 2))


@pytest.mark.slow
def test_torch_compile_fullgraph(gen):
    torch._dynamo.reset()

    class Sampler(torch.nn.Module):
        def __init__(self):
            super().__init__()
            self.offsets = torch.nn.Linear(8, 2 * 3 * 2)

        def forward(self, value, query):
            grid = torch.tanh(self.offsets(query)).view(*query.shape[:2], 2, 3, 2)
            return ops.bev_sample(value, grid, 2).sum(dim=3)

    module = Sampler()
    value = torch.randn(2, 8, 5, 6, generator=gen)
    query = torch.randn(2, 4, 8, generator=gen)
    compiled = torch.compile(module, fullgraph=True, backend="aot_eager")
    out = compiled(value, query)
    torch.testing.assert_close(out, module(value, query))
    out.sum().backward()
    got = [p.grad.clone() for p in module.parameters()]
    module.zero_grad()
    module(value, query).sum().backward()
    for a, p in zip(got, module.parameters()):
        torch.testing.assert_close(a, p.grad)


def low_precision_error(fused, torch_low, exact):
    """(error of the fused op, error of torch at the same precision) against the exact result."""
    return float((fused.double() - exact).abs().max()), float((torch_low.double() - exact).abs().max())


@pytest.mark.parametrize("device", devices)
@pytest.mark.parametrize("dtype", [torch.float16, torch.bfloat16])
def test_half_and_bfloat16(dtype, device, gen):
    """docs/design.md §13.4: the fused op's error against the exact result is at most ~2x the error of the
    pure-torch op run in the same precision (plus one ulp of the output's magnitude)."""
    shape = (2, 7, 64, 2, 9, 11, 4)
    value64, grid64 = make(shape, gen=gen)
    value, grid = value64.to(device, dtype), grid64.to(device, dtype)
    exact = reference(value.double().cpu(), grid.double().cpu(), 2)
    out = ops.bev_sample(value, grid, 2)
    assert out.dtype == dtype
    low = reference(value.float(), grid.float(), 2).to(dtype)  # torch's sampling, rounded to dtype
    err, err_torch = low_precision_error(out.cpu(), low.cpu(), exact)
    ulp = float(torch.finfo(dtype).eps) * float(exact.abs().max())
    assert err <= 2 * err_torch + ulp, (err, err_torch)
    upstream = torch.randn(out.shape, generator=gen, dtype=torch.float64)
    v, g = value.clone().requires_grad_(), grid.clone().requires_grad_()
    got = torch.autograd.grad((ops.bev_sample(v, g, 2) * upstream.to(device, dtype)).sum(), (v, g))
    v, g = value.double().cpu().requires_grad_(), grid.double().cpu().requires_grad_()
    expected = torch.autograd.grad((reference(v, g, 2) * upstream.to(dtype).double()).sum(), (v, g))
    for what, a, e in zip(("value", "grid"), got, expected):
        assert a.dtype == dtype
        scale = max(1.0, float(e.abs().max()))
        torch.testing.assert_close(a.double().cpu(), e, rtol=0, atol=8 * float(torch.finfo(dtype).eps) * scale,
                                   msg=lambda m: f"grad {what}: {m}")


@pytest.mark.parametrize("device", devices)
def test_nan_grid_samples_the_first_pixel(device):
    value = torch.arange(2 * 3 * 4, dtype=torch.float32, device=device).reshape(1, 2, 3, 4) + 1
    grid = torch.tensor([[[[[float("nan"), 0.3]], [[0.1, float("nan")]]]]], device=device)  # (1, 1, 2, 1, 2)
    edge = torch.tensor([[[[[-1.0, 0.3]], [[0.1, -1.0]]]]], device=device)
    out = ops.bev_sample(value, grid, 2)
    assert bool(torch.isfinite(out).all())
    torch.testing.assert_close(out, ops.bev_sample(value, edge, 2))


@pytest.mark.parametrize("device", devices)
def test_empty(device):
    value = torch.randn(2, 8, 5, 4, device=device, requires_grad=True)
    for grid in (torch.zeros(2, 0, 2, 3, 2, device=device), torch.zeros(2, 4, 2, 0, 2, device=device)):
        grid.requires_grad_()
        out = ops.bev_sample(value, grid, 2)
        assert out.shape == (*grid.shape[:4], 4)
        gv, gg = torch.autograd.grad(out.sum(), (value, grid))
        assert bool((gv == 0).all()) and gg.shape == grid.shape


def _bad(name):
    value, grid = make((2, 3, 8, 2, 5, 4, 3))
    heads = 2
    if name == "heads":
        heads, match, error = 3, "not divisible by num_heads", ValueError
    elif name == "grid_heads":
        grid, match, error = grid[:, :, :1], "grid must be", ValueError
    elif name == "grid_batch":
        grid, match, error = grid[:1], "grid must be", ValueError
    elif name == "grid_last":
        grid, match, error = grid[..., :1], "grid must be", ValueError
    elif name == "value_dim":
        value, match, error = value[0], "value must be a 4-D", ValueError
    elif name == "dtype":
        grid, match, error = grid.float(), "grid is .*(Float|float32) but value is .*(Double|float64)", TypeError
    elif name == "integer":
        value, match, error = value.long(), "value must have a floating dtype", TypeError
    return (value, grid, heads), error, match


BAD = ["heads", "grid_heads", "grid_batch", "grid_last", "value_dim", "dtype", "integer"]


@pytest.mark.parametrize("name", BAD)
def test_bad_arguments(name):
    args, error, match = _bad(name)
    with pytest.raises(error, match=match):
        ops.bev_sample(*args)


@pytest.mark.parametrize("name", BAD)
def test_bad_arguments_fake(name):
    from torch._subclasses.fake_tensor import FakeTensorMode

    (value, grid, heads), error, match = _bad(name)
    with FakeTensorMode() as mode:
        with pytest.raises(error, match=match):
            ops.bev_sample(mode.from_tensor(value), mode.from_tensor(grid), heads)


@pytest.mark.cuda
def test_wrong_device():
    value, grid = make((1, 2, 4, 2, 3, 3, 2))
    with pytest.raises(ValueError, match="grid is on cpu but value is on cuda"):
        ops.bev_sample(value.cuda(), grid, 2)


@pytest.mark.parametrize("device", devices)
def test_random_sweep(seed, device):
    """≥ 1000 tiny random problems against the reference: forward, and the gradients every 10th."""
    rng = np.random.default_rng(seed)
    gen = torch.Generator().manual_seed(seed)
    for trial in range(1000):
        heads = int(rng.integers(1, 4))
        shape = (int(rng.integers(1, 3)), int(rng.integers(0, 4)), heads * int(rng.integers(1, 5)), heads,
                 int(rng.integers(1, 6)), int(rng.integers(1, 6)), int(rng.integers(1, 4)))
        dtype = torch.float64 if trial % 2 else torch.float32
        value, grid = make(shape, spread=float(rng.choice([0.5, 1.0, 2.0, 5.0])), dtype=dtype, gen=gen)
        expected = reference(value, grid, heads)
        got = ops.bev_sample(value.to(device), grid.to(device), heads)
        torch.testing.assert_close(got.cpu(), expected, **TOL[dtype], msg=lambda m: f"trial {trial} {shape}: {m}")
        if trial % 10 == 0 and dtype == torch.float64:
            v, g = value.clone().requires_grad_(), grid.clone().requires_grad_()
            e = torch.autograd.grad(reference(v, g, heads).sum(), (v, g))
            v, g = value.to(device).requires_grad_(), grid.to(device).requires_grad_()
            a = torch.autograd.grad(ops.bev_sample(v, g, heads).sum(), (v, g))
            for x, y in zip(a, e):
                torch.testing.assert_close(x.cpu(), y, rtol=1e-10, atol=1e-11, msg=lambda m: f"trial {trial}: {m}")


@pytest.mark.cuda
def test_cuda_paper_shape(gen):
    """The paper's map (1 x 256 x 256 x 256, channels-last) and 900 x 8 x 5 samples, CUDA vs CPU."""
    value = torch.randn(1, 256, 256, 256, generator=gen).contiguous(memory_format=torch.channels_last)
    grid = 2 * torch.rand(1, 900, 8, 5, 2, generator=gen) - 1
    cpu = ops.bev_sample(value, grid, 8)
    gpu = ops.bev_sample(value.cuda(), grid.cuda(), 8)
    torch.testing.assert_close(gpu.cpu(), cpu, rtol=1e-5, atol=1e-6)


# ------------------------------------------------------------------------------ non-finite inputs
class _NanGridSafeFunctional:
    """torch.nn.functional for the reference, except that grid_sample first puts NaN grid entries at
    -1, where border padding clamps them to the first pixel with a zero grid gradient: what
    grid_sample's forward does with a NaN entry (its CPU backward crashes on one)."""

    def __getattr__(self, name):
        return getattr(torch.nn.functional, name)

    @staticmethod
    def grid_sample(x, grid, **kwargs):
        return torch.nn.functional.grid_sample(x, torch.where(torch.isnan(grid), -1.0, grid), **kwargs)


def nan_safe_reference(value, grid, num_heads):
    import livip3d.reference.bev_deformable as module
    from unittest import mock

    with mock.patch.object(module, "F", _NanGridSafeFunctional()):
        return reference(value, grid, num_heads)


def assert_same_values(a, e, what, **tol):
    """NaN where e is NaN, +-inf where e is +-inf, finite values close."""
    a = a.detach().cpu()
    for kind in (torch.isnan, torch.isposinf, torch.isneginf):
        assert torch.equal(kind(a), kind(e)), f"{what}: {kind.__name__} differs\n{a}\n{e}"
    finite = torch.isfinite(e)
    torch.testing.assert_close(a[finite], e[finite], **tol, msg=lambda m: f"{what}: {m}")


@pytest.mark.parametrize("device", devices)
@pytest.mark.parametrize("dtype", [torch.float64, torch.float32])
@pytest.mark.parametrize("special", ["nan", "inf", "-inf"])
@pytest.mark.parametrize("name", ["value", "grid"])
def test_nonfinite_inputs_match_reference(name, special, dtype, device, gen):
    """NaN and +-inf in value or grid give the reference's output and gradients: non-finite values
    propagate through the samples that read them (and through the grid gradient, which reads the
    neighbours' values); a NaN grid entry samples the first pixel along its axis with a zero grid
    gradient, +-inf the last / first pixel (border padding), as grid_sample does."""
    shape = CASES["b2_h2_p3"]
    value, grid = make(shape, dtype=dtype, gen=gen)
    t = value if name == "value" else grid
    flat = t.view(-1)
    for k in (1, 7, flat.numel() // 2):
        flat[k] = float(special)
    batch, nq, channels, heads, _, _, points = shape
    upstream = torch.randn(batch, nq, heads, points, channels // heads, generator=gen, dtype=torch.float64).to(dtype)
    v, g = value.clone().requires_grad_(), grid.clone().requires_grad_()
    e_out = nan_safe_reference(v, g, shape[3])
    expected = torch.autograd.grad((e_out * upstream).sum(), (v, g))
    tol = dict(rtol=1e-10, atol=1e-11) if dtype == torch.float64 else dict(rtol=1e-5, atol=1e-5)
    for layout, lay in list(layouts(value.to(device)))[:2]:
        v, g = lay.detach().clone().requires_grad_(), grid.to(device).requires_grad_()
        out = ops.bev_sample(v, g, shape[3])
        assert_same_values(out, e_out.detach(), f"{layout} out", **tol)
        got = torch.autograd.grad((out * upstream.to(device)).sum(), (v, g))
        for what, a, e in zip(("value", "grid"), got, expected):
            assert_same_values(a, e, f"{layout} grad {what}", **tol)
    if name == "value" and special == "nan":
        assert bool(torch.isnan(e_out).any())
