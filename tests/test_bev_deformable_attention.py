"""bev_deformable_attention (docs/design.md §9): the fused CPU op against the pure-torch reference (forward,
all eight gradients, half / bfloat16), gradcheck, opcheck, torch.compile, argument checks and a
randomized sweep of tiny shapes."""
from __future__ import annotations

import numpy as np
import pytest
import torch

from livip3d import ops
from livip3d.reference.bev_deformable import bev_deformable_attention as reference

from helpers import (
    bev_attention_inputs as make_inputs,
    bev_pixel_coordinates as pixel_coordinates,
    bev_smooth_inputs as smooth_inputs,
    devices,
)

TOL = {torch.float32: dict(rtol=1e-5, atol=1e-6), torch.float64: dict(rtol=1e-12, atol=1e-12)}
NAMES = ("value", "reference_xy", "offsets", "query", "w1", "b1", "w2", "b2")

CASES = {
    # name: (B, Nq, E, Hh, H, W, P, hidden, temperature)
    "b2q5_h2_p4": (2, 5, 8, 2, 5, 7, 4, 5, 1.5),
    "b1q4_h3_p3_hid7": (1, 4, 12, 3, 7, 5, 3, 7, 0.7),
    "b2q3_h1_p1": (2, 3, 6, 1, 4, 9, 1, 3, 3.0),
    "b1q3_h8_p4_hid32": (1, 3, 32, 8, 6, 6, 4, 32, 1.5),
    "b1q2_h4_p6_H1": (1, 2, 8, 4, 1, 6, 6, 4, 1.5),  # one-row map
    "b2q2_h2_p2_W1": (2, 2, 4, 2, 5, 1, 2, 6, 1.0),  # one-column map
}
REGIMES = {
    # name: (reference mode, offset std, offset_scale)
    "interior": ("interior", 1.0, 1.5),
    "edges_large_offsets": ("edges", 8.0, 1.5),
    "far_outside": ("edges", 3.0, 7.0),
    "zero_scale": ("any", 2.0, 0.0),
}


def run(fn, inputs, shape, offset_scale):
    return fn(*inputs, num_heads=shape[3], offset_scale=offset_scale, temperature=shape[8])


@pytest.mark.parametrize("dtype", [torch.float32, torch.float64])
@pytest.mark.parametrize("regime", list(REGIMES))
@pytest.mark.parametrize("case", list(CASES))
def test_forward_matches_reference(case, regime, dtype, gen):
    shape = CASES[case]
    mode, std, scale = REGIMES[regime]
    inputs = make_inputs(shape, mode, std, dtype=dtype, generator=gen)
    centre, context = run(ops.bev_deformable_attention, inputs, shape, scale)
    e_centre, e_context = run(reference, inputs, shape, scale)
    assert centre.dtype == context.dtype == dtype and centre.shape == e_centre.shape
    torch.testing.assert_close(centre, e_centre, **TOL[dtype])
    torch.testing.assert_close(context, e_context, **TOL[dtype])


def forward_backward(fn, inputs, shape, scale, grads):
    leaves = [t.detach().clone().requires_grad_() for t in inputs]
    centre, context = run(fn, leaves, shape, scale)
    out = torch.autograd.grad((centre * grads[0]).sum() + (context * grads[1]).sum(), leaves)
    return (centre.detach(), context.detach()), out


@pytest.mark.parametrize("regime", list(REGIMES))
@pytest.mark.parametrize("case", list(CASES))
def test_backward_matches_reference_autograd(case, regime, gen):
    shape = CASES[case]
    mode, std, scale = REGIMES[regime]
    inputs = make_inputs(shape, mode, std, generator=gen)
    grads = [torch.randn(shape[0], shape[1], shape[2], generator=gen, dtype=torch.float64) for _ in range(2)]
    _, fused = forward_backward(ops.bev_deformable_attention, inputs, shape, scale, grads)
    _, expected = forward_backward(reference, inputs, shape, scale, grads)
    for name, a, e in zip(NAMES, fused, expected):
        assert a.shape == e.shape and a.dtype == e.dtype, name
        torch.testing.assert_close(a, e, rtol=1e-10, atol=1e-11, msg=lambda m: f"grad {name}: {m}")


def test_backward_is_deterministic(gen):
    shape = (2, 7, 12, 3, 5, 6, 4, 5, 1.5)
    inputs = make_inputs(shape, "edges", 3.0, dtype=torch.float32, generator=gen)
    grads = [torch.randn(2, 7, 12, generator=gen) for _ in range(2)]
    _, a = forward_backward(ops.bev_deformable_attention, inputs, shape, 1.5, grads)
    threads = torch.get_num_threads()
    try:
        torch.set_num_threads(1)
        _, b = forward_backward(ops.bev_deformable_attention, inputs, shape, 1.5, grads)
    finally:
        torch.set_num_threads(threads)
    for name, x, y in zip(NAMES, a, b):
        assert torch.equal(x, y), name


def test_only_one_output_used(gen):
    shape = CASES["b2q5_h2_p4"]
    inputs = [t.requires_grad_() for t in make_inputs(shape, generator=gen)]
    centre, _ = run(ops.bev_deformable_attention, inputs, shape, 1.5)
    got = torch.autograd.grad(centre.sum(), inputs, allow_unused=True)
    e_centre, _ = run(reference, inputs, shape, 1.5)
    expected = torch.autograd.grad(e_centre.sum(), inputs, allow_unused=True)
    for name, a, e in zip(NAMES, got, expected):
        torch.testing.assert_close(a, torch.zeros_like(a) if e is None else e, rtol=1e-12, atol=1e-12,
                                   msg=lambda m: f"grad {name}: {m}")


@pytest.mark.parametrize("name,shape,offset_std,offset_scale,ref_range", [
    ("inside", (2, 2, 8, 2, 5, 7, 3, 4, 1.5), 0.7, 1.5, (0.2, 0.8)),
    ("mixed", (1, 3, 12, 3, 6, 5, 2, 3, 0.8), 1.5, 2.5, (0.05, 0.95)),
    ("p1_h1", (1, 2, 4, 1, 4, 3, 1, 5, 1.5), 1.0, 1.5, (0.05, 0.95)),
])
def test_gradcheck(name, shape, offset_std, offset_scale, ref_range, gen):
    inputs = smooth_inputs(shape, gen, offset_std, offset_scale, ref_range)
    if name == "mixed":
        pix = pixel_coordinates(inputs, shape, offset_scale)
        outside = (pix[:, 0] < 0) | (pix[:, 0] > shape[5] - 1) | (pix[:, 1] < 0) | (pix[:, 1] > shape[4] - 1)
        assert bool(outside.any()) and not bool(outside.all())
    inputs = [t.detach().requires_grad_() for t in inputs]

    def fn(*args):
        return run(ops.bev_deformable_attention, args, shape, offset_scale)

    assert torch.autograd.gradcheck(fn, tuple(inputs), eps=1e-6, atol=1e-6, rtol=1e-4)


@pytest.mark.parametrize("dtype", [torch.float32, torch.float64])
def test_opcheck(dtype, gen):
    shape = (2, 3, 8, 2, 5, 7, 3, 4, 1.5)
    inputs = [t.requires_grad_() for t in make_inputs(shape, "edges", 2.0, dtype=dtype, generator=gen)]
    args = (*inputs, 2, 1.5, 1.5)
    torch.library.opcheck(torch.ops.livip3d.bev_deformable_attention.default, args)
    grads = [torch.randn(2, 3, 8, generator=gen, dtype=torch.float64).to(dtype) for _ in range(2)]
    torch.library.opcheck(torch.ops.livip3d._bev_deformable_attention_backward.default,
                          (*grads, *[t.detach() for t in inputs], 2, 1.5, 1.5))


class Attention(torch.nn.Module):
    def __init__(self, channels, num_heads, hidden):
        super().__init__()
        d = channels // num_heads
        self.num_heads = num_heads
        self.offsets = torch.nn.Linear(channels, num_heads * 4 * 2)
        self.mlp1 = torch.nn.Linear(2 * d + 2, hidden)
        self.mlp2 = torch.nn.Linear(hidden, 1)

    def forward(self, value, query, reference_xy):
        b, nq, _ = query.shape
        offsets = self.offsets(query).view(b, nq, self.num_heads, 4, 2)
        centre, context = ops.bev_deformable_attention(value, reference_xy, offsets, query, self.mlp1.weight,
                                                       self.mlp1.bias, self.mlp2.weight, self.mlp2.bias,
                                                       num_heads=self.num_heads)
        return centre + 2 * context


@pytest.mark.slow
def test_torch_compile_fullgraph(gen):
    torch._dynamo.reset()
    module = Attention(16, 4, 8)
    value = torch.randn(2, 16, 6, 5, generator=gen)
    query = torch.randn(2, 5, 16, generator=gen)
    ref = torch.rand(2, 5, 2, generator=gen)
    compiled = torch.compile(module, fullgraph=True, backend="aot_eager")
    out = compiled(value, query, ref)
    torch.testing.assert_close(out, module(value, query, ref), rtol=1e-6, atol=1e-6)
    out.sum().backward()
    compiled_grads = [p.grad.clone() for p in module.parameters()]
    module.zero_grad()
    module(value, query, ref).sum().backward()
    for a, p in zip(compiled_grads, module.parameters()):
        torch.testing.assert_close(a, p.grad, rtol=1e-5, atol=1e-6)


@pytest.mark.parametrize("dtype,tol", [(torch.float16, 2e-2), (torch.bfloat16, 1e-1)])
def test_half_and_bfloat16(dtype, tol, gen):
    shape = (2, 3, 12, 3, 5, 7, 4, 5, 1.5)
    inputs64 = make_inputs(shape, "edges", 3.0, generator=gen)
    inputs = [t.to(dtype) for t in inputs64]
    rounded = [t.float() for t in inputs]  # the reference in float32 on the rounded inputs
    centre, context = run(ops.bev_deformable_attention, inputs, shape, 1.5)
    assert centre.dtype == context.dtype == dtype
    e_centre, e_context = run(reference, rounded, shape, 1.5)
    torch.testing.assert_close(centre.float(), e_centre, rtol=tol, atol=tol)
    torch.testing.assert_close(context.float(), e_context, rtol=tol, atol=tol)
    grads = [torch.randn(2, 3, 12, generator=gen) for _ in range(2)]
    _, got = forward_backward(ops.bev_deformable_attention, inputs, shape, 1.5, [g.to(dtype) for g in grads])
    _, expected = forward_backward(reference, rounded, shape, 1.5, grads)
    for name, a, e in zip(NAMES, got, expected):
        assert a.dtype == dtype, name
        scale = max(1.0, float(e.abs().max()))
        torch.testing.assert_close(a.float(), e, rtol=4 * tol, atol=4 * tol * scale,
                                   msg=lambda m: f"grad {name}: {m}")


def test_empty_queries():
    inputs = make_inputs((2, 0, 8, 2, 5, 7, 3, 4, 1.5))
    centre, context = ops.bev_deformable_attention(*inputs, num_heads=2)
    assert centre.shape == context.shape == (2, 0, 8)


def _good():
    return make_inputs((2, 3, 8, 2, 5, 7, 3, 4, 1.5))


def _bad_case(name):
    value, ref, offsets, query, w1, b1, w2, b2 = _good()
    kwargs = dict(num_heads=2, offset_scale=1.5, temperature=1.5)
    if name == "heads_not_dividing":
        kwargs["num_heads"] = 3
        offsets = offsets[:, :, :1].expand(-1, -1, 3, -1, -1)
        match = "not divisible by num_heads"
    elif name == "w1_width":
        w1 = w1[:, :-1]
        match = "w1 must be"
    elif name == "batch_mismatch":
        ref = ref[:1]
        match = "reference_xy"
    elif name == "nq_mismatch":
        query = query[:, :2]
        match = "query must be"
    elif name == "offsets_heads":
        offsets = offsets[:, :, :1]
        match = "offsets must be"
    elif name == "temperature_zero":
        kwargs["temperature"] = 0.0
        match = "temperature"
    elif name == "temperature_negative":
        kwargs["temperature"] = -1.0
        match = "temperature"
    elif name == "offset_scale_negative":
        kwargs["offset_scale"] = -0.5
        match = "offset_scale"
    elif name == "b1_shape":
        b1 = b1[:-1]
        match = "b1 must be"
    elif name == "w2_shape":
        w2 = w2[:, :-1]
        match = "w2 must be"
    return (value, ref, offsets, query, w1, b1, w2, b2), kwargs, ValueError, match


BAD = ["heads_not_dividing", "w1_width", "batch_mismatch", "nq_mismatch", "offsets_heads", "temperature_zero",
       "temperature_negative", "offset_scale_negative", "b1_shape", "w2_shape"]


@pytest.mark.parametrize("name", BAD)
def test_bad_arguments(name):
    args, kwargs, error, match = _bad_case(name)
    with pytest.raises(error, match=match):
        ops.bev_deformable_attention(*args, **kwargs)


@pytest.mark.parametrize("name", BAD)
def test_bad_arguments_fake(name):
    from torch._subclasses.fake_tensor import FakeTensorMode

    args, kwargs, error, match = _bad_case(name)
    with FakeTensorMode() as mode:
        fake = [mode.from_tensor(t) for t in args]
        with pytest.raises(error, match=match):
            ops.bev_deformable_attention(*fake, **kwargs)


def test_bad_dtypes():
    value, ref, offsets, query, w1, b1, w2, b2 = _good()
    with pytest.raises(TypeError, match="query is .* but value is .*one dtype"):
        ops.bev_deformable_attention(value, ref, offsets, query.float(), w1, b1, w2, b2, num_heads=2)
    with pytest.raises(TypeError, match="value must have a floating dtype"):
        ops.bev_deformable_attention(value.long(), ref, offsets, query, w1, b1, w2, b2, num_heads=2)


def test_random_sweep(seed):
    """≥ 1000 tiny random problems against the reference (forward), float64 and float32."""
    rng = np.random.default_rng(seed)
    gen = torch.Generator().manual_seed(seed)
    for trial in range(1000):
        num_heads = int(rng.integers(1, 4))
        d = int(rng.integers(1, 4))
        shape = (int(rng.integers(1, 3)), int(rng.integers(1, 4)), num_heads * d, num_heads, int(rng.integers(1, 6)),
                 int(rng.integers(1, 6)), int(rng.integers(1, 5)), int(rng.integers(1, 6)),
                 float(rng.choice([0.5, 1.0, 1.5, 3.0])))
        mode = str(rng.choice(["interior", "edges", "any"]))
        std = float(rng.choice([0.5, 1.0, 3.0, 8.0]))
        scale = float(rng.choice([0.0, 0.5, 1.5, 4.0]))
        dtype = torch.float64 if trial % 2 else torch.float32
        inputs = make_inputs(shape, mode, std, dtype=dtype, generator=gen)
        got = run(ops.bev_deformable_attention, inputs, shape, scale)
        expected = run(reference, inputs, shape, scale)
        for a, e, what in zip(got, expected, ("centre", "context")):
            torch.testing.assert_close(a, e, **TOL[dtype],
                                       msg=lambda m: f"{what}, trial {trial}, shape {shape}, {mode}, "
                                                     f"std {std}, scale {scale}, {dtype}: {m}")


def test_double_backward_refuses():
    torch.manual_seed(0)
    value = torch.randn(1, 4, 5, 6, dtype=torch.float64, requires_grad=True)
    ref_xy = torch.rand(1, 2, 2, dtype=torch.float64)
    offsets = torch.randn(1, 2, 2, 3, 2, dtype=torch.float64)
    query = torch.randn(1, 2, 4, dtype=torch.float64)
    w1, b1 = torch.randn(3, 6, dtype=torch.float64), torch.randn(3, dtype=torch.float64)
    w2, b2 = torch.randn(1, 3, dtype=torch.float64), torch.randn(1, dtype=torch.float64)
    centre, context = ops.bev_deformable_attention(value, ref_xy, offsets, query, w1, b1, w2, b2, num_heads=2)
    (grad,) = torch.autograd.grad(context.sum(), value, create_graph=True)
    with pytest.raises(RuntimeError, match="double backward is not implemented"):
        grad.sum().backward()


# ------------------------------------------------------------------------------- layouts, CUDA
def value_layouts(value):
    """The same map as contiguous, channels-last (the fast layout) and a strided channel slice."""
    yield "contiguous", value
    yield "channels_last", value.contiguous(memory_format=torch.channels_last)
    wide = torch.randn(value.shape[0], value.shape[1] + 2, *value.shape[2:], dtype=value.dtype, device=value.device)
    wide[:, 2:] = value
    yield "strided", wide[:, 2:]


@pytest.mark.parametrize("device", devices)
def test_value_layouts_agree(device, gen):
    """Every layout of value gives the same outputs (bitwise: the same arithmetic) and gradients; the
    value gradient keeps a channels-last layout."""
    shape = (2, 6, 24, 3, 7, 5, 4, 6, 1.5)
    inputs = [t.to(device) for t in make_inputs(shape, "edges", 3.0, dtype=torch.float32, generator=gen)]
    grads = [torch.randn(2, 6, 24, generator=gen).to(device) for _ in range(2)]
    base_out, base_grads = forward_backward(ops.bev_deformable_attention, inputs, shape, 1.5, grads)
    for name, value in value_layouts(inputs[0]):
        leaves = [value.detach().requires_grad_()] + [t.detach().clone().requires_grad_() for t in inputs[1:]]
        centre, context = run(ops.bev_deformable_attention, leaves, shape, 1.5)
        assert torch.equal(centre, base_out[0]) and torch.equal(context, base_out[1]), name
        got = torch.autograd.grad((centre * grads[0]).sum() + (context * grads[1]).sum(), leaves)
        for what, a, e in zip(NAMES, got, base_grads):
            torch.testing.assert_close(a, e, rtol=1e-5, atol=1e-6, msg=lambda m: f"{name} grad {what}: {m}")
        if name == "channels_last":
            assert got[0].is_contiguous(memory_format=torch.channels_last)


@pytest.mark.parametrize("dtype", [torch.float32, torch.float64, torch.bfloat16])
@pytest.mark.parametrize("threads", [1, 2])
def test_cpu_forward_chunks_and_layouts(dtype, threads, gen):
    """The CPU forward cuts its work into chunks the threads claim (256 tasks on a channels-last map;
    (b, h, up to 1024 queries) on a channel-major one, sampled plane by plane in row order): with
    several chunks of each kind and a last partial one, both layouts give the same bits, whatever the
    thread count, and match the reference."""
    shape = (2, 1100, 24, 3, 9, 13, 3, 7, 0.9)  # 2 x 1100 x 3 tasks; 1100 queries: two query chunks
    inputs = [t.to(dtype) for t in make_inputs(shape, "edges", 3.0, dtype=torch.float64, generator=gen)]
    # the reference in the op's dtype, or in float32 from the same rounded inputs for bfloat16
    expected_dtype = torch.float32 if dtype == torch.bfloat16 else dtype
    expected = run(reference, [t.to(expected_dtype) for t in inputs], shape, 1.5)
    previous = torch.get_num_threads()
    torch.set_num_threads(threads)
    try:
        outputs = {name: run(ops.bev_deformable_attention, [value] + inputs[1:], shape, 1.5)
                   for name, value in value_layouts(inputs[0]) if name != "strided"}
    finally:
        torch.set_num_threads(previous)
    for a, e in zip(outputs["contiguous"], outputs["channels_last"]):
        assert torch.equal(a, e)
    # float32: 5e4 outputs, so a few land a little past TOL's atol of 1e-6 (FMA vs torch rounding)
    tol = {torch.bfloat16: dict(rtol=2e-2, atol=2e-2), torch.float32: dict(rtol=1e-4, atol=1e-5),
           torch.float64: TOL[torch.float64]}[dtype]
    for a, e in zip(outputs["contiguous"], expected):
        torch.testing.assert_close(a.to(expected_dtype), e, **tol)


CUDA_CASES = {
    # name: (B, Nq, E, Hh, H, W, P, hidden, temperature): the lane mappings' corner cases
    "paper_heads_d32_hid32": (1, 37, 256, 8, 13, 11, 4, 32, 1.5),
    "d40_hid48": (2, 9, 80, 2, 6, 9, 3, 48, 1.0),  # D and hidden > 32: lanes loop
    "d3_hid5_p1": (2, 11, 12, 4, 5, 4, 1, 5, 0.7),
    "p7_h1_W1": (1, 6, 16, 1, 8, 1, 7, 9, 2.0),
    "many_queries": (2, 700, 32, 4, 9, 12, 4, 16, 1.5),  # several tasks per persistent warp
}


@pytest.mark.cuda
@pytest.mark.parametrize("regime", ["interior", "edges_large_offsets", "far_outside"])
@pytest.mark.parametrize("case", list(CUDA_CASES))
def test_cuda_matches_reference(case, regime, gen):
    """float64 on the GPU against the float64 reference: forward and all eight gradients, with a
    channels-last and a contiguous map."""
    shape = CUDA_CASES[case]
    mode, std, scale = REGIMES[regime]
    inputs = make_inputs(shape, mode, std, dtype=torch.float64, generator=gen)
    grads = [torch.randn(shape[0], shape[1], shape[2], generator=gen, dtype=torch.float64) for _ in range(2)]
    e_out, e_grads = forward_backward(reference, inputs, shape, scale, grads)
    for name, value in list(value_layouts(inputs[0].cuda()))[:2]:
        cuda_inputs = [value] + [t.cuda() for t in inputs[1:]]
        out, got = forward_backward(ops.bev_deformable_attention, cuda_inputs, shape, scale,
                                    [g.cuda() for g in grads])
        for what, a, e in zip(("centre", "context"), out, e_out):
            assert a.is_cuda
            torch.testing.assert_close(a.cpu(), e, rtol=1e-11, atol=1e-12, msg=lambda m: f"{name} {what}: {m}")
        for what, a, e in zip(NAMES, got, e_grads):
            assert a.is_cuda and a.shape == e.shape
            torch.testing.assert_close(a.cpu(), e, rtol=1e-9, atol=1e-10, msg=lambda m: f"{name} grad {what}: {m}")


@pytest.mark.cuda
@pytest.mark.parametrize("case", list(CUDA_CASES))
def test_cuda_float32_matches_cpu(case, gen):
    # Offsets N(0, 1): with larger ones float32 tanh saturates to exactly 1 and a point of a reference
    # on the map edge lands exactly on a pixel centre, a kink where float32 results legitimately differ.
    shape = CUDA_CASES[case]
    inputs = make_inputs(shape, "edges", 1.0, dtype=torch.float32, generator=gen)
    grads = [torch.randn(shape[0], shape[1], shape[2], generator=gen) for _ in range(2)]
    cpu_out, cpu_grads = forward_backward(ops.bev_deformable_attention, inputs, shape, 1.5, grads)
    value = inputs[0].cuda().contiguous(memory_format=torch.channels_last)
    gpu_out, gpu_grads = forward_backward(ops.bev_deformable_attention, [value] + [t.cuda() for t in inputs[1:]],
                                          shape, 1.5, [g.cuda() for g in grads])
    for what, a, e in zip(("centre", "context"), gpu_out, cpu_out):
        torch.testing.assert_close(a.cpu(), e, rtol=2e-5, atol=2e-5 * max(1.0, float(e.abs().max())),
                                   msg=lambda m: f"{what}: {m}")
    for what, a, e in zip(NAMES, gpu_grads, cpu_grads):
        torch.testing.assert_close(a.cpu(), e, rtol=1e-4, atol=1e-4 * max(1.0, float(e.abs().max())),
                                   msg=lambda m: f"grad {what}: {m}")


@pytest.mark.cuda
@pytest.mark.parametrize("dtype", [torch.float16, torch.bfloat16])
def test_cuda_half_and_bfloat16(dtype, gen):
    """docs/design.md §13.4: the fused op's error against the exact (float64) result is at most ~2x the error
    of the pure-torch reference run in the same precision (plus an ulp of the output's magnitude)."""
    shape = CUDA_CASES["paper_heads_d32_hid32"]
    inputs = [t.to(dtype) for t in make_inputs(shape, "edges", 3.0, generator=gen)]
    exact = run(reference, [t.double() for t in inputs], shape, 1.5)
    fused = run(ops.bev_deformable_attention, [t.cuda() for t in inputs], shape, 1.5)
    low = run(reference, [t.cuda() for t in inputs], shape, 1.5)  # torch at the same precision
    for what, f, l, e in zip(("centre", "context"), fused, low, exact):
        assert f.dtype == dtype
        err = float((f.double().cpu() - e).abs().max())
        err_torch = float((l.double().cpu() - e).abs().max())
        ulp = float(torch.finfo(dtype).eps) * float(e.abs().max())
        assert err <= 2 * err_torch + ulp, (what, err, err_torch)
    grads = [torch.randn(shape[0], shape[1], shape[2], generator=gen).to(dtype) for _ in range(2)]
    _, got = forward_backward(ops.bev_deformable_attention, [t.cuda() for t in inputs], shape, 1.5,
                              [g.cuda() for g in grads])
    _, low_grads = forward_backward(reference, [t.cuda() for t in inputs], shape, 1.5, [g.cuda() for g in grads])
    _, exact_grads = forward_backward(reference, [t.double() for t in inputs], shape, 1.5,
                                      [g.double() for g in grads])
    for what, f, l, e in zip(NAMES, got, low_grads, exact_grads):
        assert f.dtype == dtype
        err = float((f.double().cpu() - e).abs().max())
        err_torch = float((l.double().cpu() - e).abs().max())
        ulp = float(torch.finfo(dtype).eps) * float(e.abs().max())
        assert err <= 2 * err_torch + 2 * ulp, (what, err, err_torch)


@pytest.mark.cuda
def test_cuda_paper_shape(gen):
    """docs/design.md §1 / §9 shapes: value 1 x 256 x 256 x 256 (channels-last), Nq 900, 8 heads,
    4 points, hidden 32: CUDA against the CPU op (float32), forward and the gradients."""
    shape = (1, 900, 256, 8, 256, 256, 4, 32, 1.5)
    inputs = make_inputs(shape, "edges", 1.0, dtype=torch.float32, generator=gen)
    inputs[0] = inputs[0].contiguous(memory_format=torch.channels_last)
    grads = [torch.randn(1, 900, 256, generator=gen) for _ in range(2)]
    cpu_out, cpu_grads = forward_backward(ops.bev_deformable_attention, inputs, shape, 1.5, grads)
    gpu_out, gpu_grads = forward_backward(ops.bev_deformable_attention, [t.cuda() for t in inputs], shape, 1.5,
                                          [g.cuda() for g in grads])
    for what, a, e in zip(("centre", "context"), gpu_out, cpu_out):
        torch.testing.assert_close(a.cpu(), e, rtol=2e-5, atol=2e-5 * float(e.abs().max()))
    for what, a, e in zip(NAMES, gpu_grads, cpu_grads):
        # b2's gradient is zero analytically (softmax is shift invariant): both are rounding noise.
        torch.testing.assert_close(a.cpu(), e, rtol=1e-4, atol=1e-4 * max(1.0, float(e.abs().max())),
                                   msg=lambda m: f"grad {what}: {m}")


@pytest.mark.cuda
def test_cuda_mlp_gradients_are_deterministic(gen):
    shape = CUDA_CASES["many_queries"]
    inputs = [t.cuda() for t in make_inputs(shape, "edges", 3.0, dtype=torch.float32, generator=gen)]
    grads = [torch.randn(shape[0], shape[1], shape[2], generator=gen).cuda() for _ in range(2)]
    _, a = forward_backward(ops.bev_deformable_attention, inputs, shape, 1.5, grads)
    _, b = forward_backward(ops.bev_deformable_attention, inputs, shape, 1.5, grads)
    for name in ("reference_xy", "offsets", "query", "w1", "b1", "w2", "b2"):
        i = NAMES.index(name)
        assert torch.equal(a[i], b[i]), name


@pytest.mark.cuda
def test_cuda_opcheck_and_empty(gen):
    shape = (2, 3, 8, 2, 5, 7, 3, 4, 1.5)
    inputs = [t.cuda().requires_grad_() for t in make_inputs(shape, "edges", 2.0, dtype=torch.float32, generator=gen)]
    torch.library.opcheck(torch.ops.livip3d.bev_deformable_attention.default, (*inputs, 2, 1.5, 1.5))
    empty = [t.cuda() for t in make_inputs((2, 0, 8, 2, 5, 7, 3, 4, 1.5))]
    centre, context = ops.bev_deformable_attention(*empty, num_heads=2)
    assert centre.shape == (2, 0, 8) and centre.is_cuda
    leaves = [t.requires_grad_() for t in empty]
    centre, context = ops.bev_deformable_attention(*leaves, num_heads=2)
    grads = torch.autograd.grad(centre.sum() + context.sum(), leaves)
    assert all(bool((g == 0).all()) for g in grads)


@pytest.mark.cuda
def test_cuda_refuses_what_does_not_fit_shared_memory():
    d, hidden = 256, 1024  # the staged MLP alone is 2 MiB
    inputs = make_inputs((1, 2, d, 1, 4, 4, 2, hidden, 1.5), dtype=torch.float32)
    with pytest.raises(ValueError, match="shared memory"):
        ops.bev_deformable_attention(*[t.cuda() for t in inputs], num_heads=1)


@pytest.mark.cuda
def test_cuda_wrong_device():
    inputs = make_inputs((1, 2, 8, 2, 4, 4, 2, 3, 1.5), dtype=torch.float32)
    with pytest.raises(ValueError, match="query is on cpu but value is on cuda"):
        ops.bev_deformable_attention(inputs[0].cuda(), *[t.cuda() for t in inputs[1:3]], inputs[3],
                                     *[t.cuda() for t in inputs[4:]], num_heads=2)


# ------------------------------------------------------------------------------ non-finite inputs
NONFINITE = {"nan": float("nan"), "inf": float("inf"), "-inf": float("-inf")}
NONFINITE_SHAPES = {
    # (B, Nq, E, Hh, H, W, P, hidden, T): hidden 5 and 24 leave padding units (CPU vectors, CUDA lanes)
    "d4_hid5": (1, 3, 8, 2, 5, 6, 3, 5, 1.5),
    "d32_hid24": (1, 4, 64, 2, 6, 7, 4, 24, 1.5),  # the CUDA fast path's shape class
}


class _NanGridSafeFunctional:
    """torch.nn.functional for the reference, except that grid_sample first puts NaN grid entries at
    -1, where border padding clamps them to the first pixel with a zero grid gradient: what
    grid_sample's forward does with a NaN entry (its CPU backward crashes on one)."""

    def __getattr__(self, name):
        return getattr(torch.nn.functional, name)

    @staticmethod
    def grid_sample(x, grid, **kwargs):
        return torch.nn.functional.grid_sample(x, torch.where(torch.isnan(grid), -1.0, grid), **kwargs)


def nan_safe_reference(*args, **kwargs):
    import livip3d.reference.bev_deformable as module
    from unittest import mock

    with mock.patch.object(module, "F", _NanGridSafeFunctional()):
        return reference(*args, **kwargs)


def assert_same_values(a, e, what, **tol):
    """NaN where e is NaN, +-inf where e is +-inf, finite values close."""
    a = a.detach().cpu()
    for kind in (torch.isnan, torch.isposinf, torch.isneginf):
        assert torch.equal(kind(a), kind(e)), f"{what}: {kind.__name__} differs\n{a}\n{e}"
    finite = torch.isfinite(e)
    torch.testing.assert_close(a[finite], e[finite], **tol, msg=lambda m: f"{what}: {m}")


def nonfinite_inputs(shape, name, special, dtype, gen):
    inputs = make_inputs(shape, "interior", 1.0, dtype=dtype, generator=gen)
    i = NAMES.index(name)
    t = inputs[i].clone()
    flat = t.view(-1)
    for k in (1, flat.numel() // 2 + 3):  # two entries (b2 has one)
        flat[k % flat.numel()] = special
    inputs[i] = t
    return inputs


def check_nonfinite(shape, name, special, dtype, device, gen):
    inputs = nonfinite_inputs(shape, name, special, dtype, gen)
    grads = [torch.randn(shape[0], shape[1], shape[2], generator=gen, dtype=torch.float64).to(dtype)
             for _ in range(2)]
    # The reference on the CPU (CUDA's grid_sample backward mishandles NaN grids too).
    e_out, e_grads = forward_backward(nan_safe_reference, inputs, shape, 1.5, grads)
    tol = dict(rtol=1e-10, atol=1e-11) if dtype == torch.float64 else dict(rtol=1e-4, atol=1e-4)
    for layout, value in list(value_layouts(inputs[0].to(device)))[:2]:
        out, got = forward_backward(ops.bev_deformable_attention, [value] + [t.to(device) for t in inputs[1:]],
                                    shape, 1.5, [g.to(device) for g in grads])
        for what, a, e in zip(("centre", "context"), out, e_out):
            assert_same_values(a, e, f"{layout} {what}", **tol)
        for what, a, e in zip(NAMES, got, e_grads):
            scale = max(1.0, float(e[torch.isfinite(e)].abs().max())) if bool(torch.isfinite(e).any()) else 1.0
            assert_same_values(a, e, f"{layout} grad {what}", rtol=tol["rtol"], atol=tol["atol"] * scale)
    return e_out


@pytest.mark.parametrize("dtype", [torch.float64, torch.float32])
@pytest.mark.parametrize("special", list(NONFINITE))
@pytest.mark.parametrize("name", NAMES)
@pytest.mark.parametrize("shape", list(NONFINITE_SHAPES))
def test_nonfinite_inputs_match_reference(shape, name, special, dtype, gen):
    """NaN and +-inf in any input give the reference's outputs and gradients, NaN for NaN: the
    ReLU of the attention MLP lets NaN through (and its gradient) as torch.relu does, so a NaN
    sample, offset, query or weight makes the head's context NaN instead of a plausible number. A
    NaN sampling location (NaN offsets or reference point) is sampled at the border, as grid_sample
    samples it."""
    e_out = check_nonfinite(NONFINITE_SHAPES[shape], name, NONFINITE[special], dtype, "cpu", gen)
    # A NaN in offsets, query or the MLP reaches the context (a NaN value entry only where it is
    # sampled; a NaN reference point only moves the centre sample).
    if special == "nan" and name not in ("value", "reference_xy"):
        assert bool(torch.isnan(e_out[1]).any())


def test_nan_does_not_become_a_number(gen):
    """The case that was wrong: a NaN in w1 (or in a sample) used to be zeroed by the fused ReLU."""
    shape = NONFINITE_SHAPES["d4_hid5"]
    inputs = make_inputs(shape, "interior", 1.0, generator=gen)
    inputs[4] = inputs[4].clone()
    inputs[4][0, 0] = float("nan")
    _, context = run(ops.bev_deformable_attention, inputs, shape, 1.5)
    assert bool(torch.isnan(context).all())


@pytest.mark.cuda
@pytest.mark.parametrize("dtype", [torch.float64, torch.float32])
@pytest.mark.parametrize("special", list(NONFINITE))
@pytest.mark.parametrize("name", NAMES)
@pytest.mark.parametrize("shape", list(NONFINITE_SHAPES))
def test_cuda_nonfinite_inputs_match_reference(shape, name, special, dtype, gen):
    """The same on the GPU, generic kernels and (float32, D = 32) the fast path, both layouts."""
    check_nonfinite(NONFINITE_SHAPES[shape], name, NONFINITE[special], dtype, "cuda", gen)
