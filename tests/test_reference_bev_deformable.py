"""Reference of bev_deformable_attention (docs/design.md §9), livip3d.reference.bev_deformable,
against an independent implementation written here: explicit Python loops over (b, q, h, p) in
float64 with a hand-written bilinear border sampler. Also gradcheck of every input, softmax
weights, argument checks."""
from __future__ import annotations

import math

import numpy as np
import pytest
import torch

from livip3d.reference.bev_deformable import (
    GRID_CLAMP,
    bev_attention_weights,
    bev_deformable_attention,
    bev_deformable_grid,
    bev_sample,
)

from helpers import (
    bev_attention_inputs as make_inputs,
    bev_pixel_coordinates as pixel_coordinates,
    bev_smooth_inputs as smooth_inputs,
)

LOOP_TOL = dict(rtol=1e-12, atol=1e-12)


# ------------------------------------------------------------------ independent loop version
def loop_bilinear_border(channel_map: np.ndarray, gx: float, gy: float) -> np.ndarray:
    """channel_map (C, H, W) float64 sampled at normalized (gx, gy): align_corners=False, border."""
    _, height, width = channel_map.shape
    x = ((gx + 1.0) * width - 1.0) / 2.0
    y = ((gy + 1.0) * height - 1.0) / 2.0
    x = min(max(x, 0.0), width - 1.0)  # border padding clamps the coordinate
    y = min(max(y, 0.0), height - 1.0)
    x0, y0 = math.floor(x), math.floor(y)
    fx, fy = x - x0, y - y0
    out = np.zeros(channel_map.shape[0])
    for yy, wy in ((y0, 1.0 - fy), (y0 + 1, fy)):
        for xx, wx in ((x0, 1.0 - fx), (x0 + 1, fx)):
            if 0 <= yy < height and 0 <= xx < width:  # the neighbour past the last pixel has weight 0
                out += wy * wx * channel_map[:, yy, xx]
    return out


def clamp_grid(g: float) -> float:
    return min(max(g, -(1.0 - 1e-4)), 1.0 - 1e-4)


def loop_attention(value, reference_xy, offsets, query, w1, b1, w2, b2, num_heads, offset_scale, temperature):
    """Returns (centre, context, weights, grid, delta) as float64 numpy arrays."""
    value, ref, off, qry, w1, b1, w2, b2 = (np.asarray(t.detach().double().cpu()) for t in
                                            (value, reference_xy, offsets, query, w1, b1, w2, b2))
    batch, channels, height, width = value.shape
    num_query, num_points = ref.shape[1], off.shape[3]
    d = channels // num_heads
    centre = np.zeros((batch, num_query, channels))
    context = np.zeros((batch, num_query, channels))
    weights = np.zeros((batch, num_query, num_heads, num_points))
    grid = np.zeros((batch, num_query, num_heads, num_points, 2))
    delta = np.zeros((batch, num_query, num_heads, num_points, 2))
    for b in range(batch):
        for q in range(num_query):
            cx, cy = 2.0 * ref[b, q, 0] - 1.0, 2.0 * ref[b, q, 1] - 1.0
            for h in range(num_heads):
                head_map = value[b, h * d:(h + 1) * d]
                centre[b, q, h * d:(h + 1) * d] = loop_bilinear_border(head_map, clamp_grid(cx), clamp_grid(cy))
                samples, logits = [], []
                for p in range(num_points):
                    dx = math.tanh(off[b, q, h, p, 0]) * offset_scale * 2.0 / width
                    dy = math.tanh(off[b, q, h, p, 1]) * offset_scale * 2.0 / height
                    gx, gy = clamp_grid(cx + dx), clamp_grid(cy + dy)
                    delta[b, q, h, p] = dx, dy
                    grid[b, q, h, p] = gx, gy
                    s = loop_bilinear_border(head_map, gx, gy)
                    x = list(s) + list(qry[b, q, h * d:(h + 1) * d]) + [dx, dy]
                    hidden = []
                    for j in range(w1.shape[0]):
                        z = b1[j]
                        for i in range(len(x)):
                            z += w1[j, i] * x[i]
                        hidden.append(max(z, 0.0))
                    logit = b2[0]
                    for j in range(len(hidden)):
                        logit += w2[0, j] * hidden[j]
                    samples.append(s)
                    logits.append(logit / temperature)
                top = max(logits)
                exps = [math.exp(a - top) for a in logits]
                total = sum(exps)
                for p in range(num_points):
                    weights[b, q, h, p] = exps[p] / total
                    context[b, q, h * d:(h + 1) * d] += weights[b, q, h, p] * samples[p]
    return centre, context, weights, grid, delta


# ------------------------------------------------------------------------------------ inputs
CASES = {
    # name: (B, Nq, E, Hh, H, W, P, hidden, temperature)
    "b1q1_h2_p1": (1, 1, 8, 2, 5, 7, 1, 3, 1.5),
    "b2q3_h2_p4": (2, 3, 8, 2, 5, 7, 4, 5, 1.5),
    "b2q2_h3_p3": (2, 2, 12, 3, 7, 5, 3, 4, 0.7),
    "b1q3_h3_p2": (1, 3, 12, 3, 4, 9, 2, 3, 3.0),
    "b2q2_h1_p2_H1": (2, 2, 6, 1, 1, 6, 2, 4, 1.5),  # one-row map: y always clamps
}
# name: (reference mode, offset std, offset_scale)
REGIMES = {
    "interior": ("interior", 1.0, 1.5),
    "edges_large_offsets": ("edges", 8.0, 1.5),  # refs at 0 / 1, tanh saturated: outside the map
    "far_outside": ("edges", 3.0, 7.0),  # samples many cells off the map
    "zero_scale": ("any", 2.0, 0.0),  # every offset point is the centre
}


# ------------------------------------------------------------------------- forward vs loops
@pytest.mark.parametrize("regime", list(REGIMES))
@pytest.mark.parametrize("case", list(CASES))
def test_matches_loops(case, regime, gen):
    shape = CASES[case]
    ref_mode, offset_std, offset_scale = REGIMES[regime]
    num_heads, num_points, temperature = shape[3], shape[6], shape[8]
    inputs = make_inputs(shape, ref_mode, offset_std, generator=gen)
    centre, context = bev_deformable_attention(*inputs, num_heads=num_heads, offset_scale=offset_scale,
                                               temperature=temperature)
    e_centre, e_context, e_weights, e_grid, e_delta = loop_attention(*inputs, num_heads, offset_scale, temperature)
    batch, num_query, channels = shape[:3]
    assert centre.shape == context.shape == (batch, num_query, channels)
    assert centre.dtype == context.dtype == torch.float64
    torch.testing.assert_close(centre, torch.from_numpy(e_centre), **LOOP_TOL)
    torch.testing.assert_close(context, torch.from_numpy(e_context), **LOOP_TOL)

    value, ref, offsets, query, w1, b1, w2, b2 = inputs
    centre_grid, grid, delta = bev_deformable_grid(ref, offsets, shape[4], shape[5], offset_scale)
    torch.testing.assert_close(grid, torch.from_numpy(e_grid), **LOOP_TOL)
    torch.testing.assert_close(delta, torch.from_numpy(e_delta), **LOOP_TOL)
    samples = bev_sample(value, grid, num_heads)
    weights = bev_attention_weights(samples, query, delta, w1, b1, w2, b2, temperature)
    torch.testing.assert_close(weights, torch.from_numpy(e_weights), **LOOP_TOL)
    if regime == "zero_scale":
        torch.testing.assert_close(context, centre, **LOOP_TOL)
    if num_points == 1:  # softmax over one point: weight 1, the context is that sample
        torch.testing.assert_close(context, samples[:, :, :, 0].reshape(batch, num_query, channels), **LOOP_TOL)


def test_default_arguments_match_loops(gen):
    """Defaults num_heads=8, offset_scale=1.5, temperature=1.5 (D = 2 here, hidden 32)."""
    shape = (1, 2, 16, 8, 6, 5, 4, 32, 1.5)
    inputs = make_inputs(shape, "any", 2.0, generator=gen)
    centre, context = bev_deformable_attention(*inputs)
    e_centre, e_context, *_ = loop_attention(*inputs, 8, 1.5, 1.5)
    torch.testing.assert_close(centre, torch.from_numpy(e_centre), **LOOP_TOL)
    torch.testing.assert_close(context, torch.from_numpy(e_context), **LOOP_TOL)


def test_hand_computed_border():
    """A 1-channel 2x3 map sampled at hand-worked locations (one head, D = 1)."""
    value = torch.tensor([[[[0.0, 1.0, 2.0], [10.0, 11.0, 12.0]]]], dtype=torch.float64)
    # pixel x = ((gx + 1) * 3 - 1) / 2, y = ((gy + 1) * 2 - 1) / 2
    grid = torch.tensor([[-1.0, -1.0],  # pixel (-0.5, -0.5) -> clamped (0, 0): 0
                         [0.0, 0.0],  # pixel (1, 0.5): 0.5 * 1 + 0.5 * 11 = 6
                         [1.0, 1.0],  # pixel (2.5, 1.5) -> clamped (2, 1): 12
                         [5.0, -3.0],  # far outside: (2, 0): 2
                         [-1.0 / 3.0, 0.25]],  # pixel (0.5, 0.75): 0.25 * 0.5 + 0.75 * 10.5 = 8
                        dtype=torch.float64).reshape(1, 1, 1, 5, 2)
    out = bev_sample(value, grid, 1)
    torch.testing.assert_close(out.reshape(-1), torch.tensor([0.0, 6.0, 12.0, 2.0, 8.0], dtype=torch.float64),
                               **LOOP_TOL)


@pytest.mark.parametrize("num_heads,channels,height,width", [(2, 8, 5, 7), (3, 12, 7, 5), (1, 3, 1, 4), (4, 4, 3, 2)])
def test_bev_sample_matches_loops(num_heads, channels, height, width, gen):
    batch, num_query, num_points = 2, 3, 4
    value = torch.randn(batch, channels, height, width, generator=gen, dtype=torch.float64)
    grid = 3.2 * torch.rand(batch, num_query, num_heads, num_points, 2, generator=gen, dtype=torch.float64) - 1.6
    # Exact edges, pixel centres and the clamp bound.
    grid[0, 0, 0, 0] = torch.tensor([-1.0, 1.0])
    grid[0, 0, 0, 1] = torch.tensor([1.0 / width, -1.0 + 1.0 / height])
    grid[-1, -1, -1, -1] = torch.tensor([GRID_CLAMP, -GRID_CLAMP])
    out = bev_sample(value, grid, num_heads)
    d = channels // num_heads
    assert out.shape == (batch, num_query, num_heads, num_points, d)
    expected = np.zeros(out.shape)
    v = value.numpy()
    for b in range(batch):
        for q in range(num_query):
            for h in range(num_heads):
                for p in range(num_points):
                    gx, gy = grid[b, q, h, p].tolist()
                    expected[b, q, h, p] = loop_bilinear_border(v[b, h * d:(h + 1) * d], gx, gy)
    torch.testing.assert_close(out, torch.from_numpy(expected), **LOOP_TOL)


def test_grid_clamp_and_delta_bounds(gen):
    height, width, scale = 5, 7, 2.5
    ref = torch.tensor([[[0.0, 1.0], [1.0, 0.0], [0.5, 0.5]]], dtype=torch.float64)
    offsets = 50.0 * torch.randn(1, 3, 2, 4, 2, generator=gen, dtype=torch.float64)
    centre_grid, grid, delta = bev_deformable_grid(ref, offsets, height, width, scale)
    assert centre_grid.shape == (1, 3, 2) and grid.shape == delta.shape == (1, 3, 2, 4, 2)
    torch.testing.assert_close(centre_grid[0, 0], torch.tensor([-GRID_CLAMP, GRID_CLAMP], dtype=torch.float64),
                               rtol=0, atol=0)
    torch.testing.assert_close(centre_grid[0, 2], torch.zeros(2, dtype=torch.float64), rtol=0, atol=0)
    assert float(grid.abs().max()) <= GRID_CLAMP
    bound = torch.tensor([2.0 * scale / width, 2.0 * scale / height], dtype=torch.float64)
    assert bool((delta.abs() <= bound).all())
    # delta is not clamped: refs on the edges push samples out, yet delta keeps its full size.
    assert bool((delta.abs() > 0.9 * bound).any())
    unclamped = (2 * ref - 1)[:, :, None, None, :] + delta
    torch.testing.assert_close(grid, unclamped.clamp(-GRID_CLAMP, GRID_CLAMP), rtol=0, atol=0)
    assert bool((unclamped.abs() > 1).any())


# ------------------------------------------------------------------------------ attention
def test_softmax_weights_sum_to_one(gen):
    shape = (2, 3, 12, 3, 5, 7, 4, 5, 1.5)
    value, ref, offsets, query, w1, b1, w2, b2 = make_inputs(shape, "any", 3.0, generator=gen)
    w2 = 4.0 * w2  # sharp logits too
    _, grid, delta = bev_deformable_grid(ref, offsets, 5, 7)
    samples = bev_sample(value, grid, 3)
    for temperature in (0.1, 1.5, 50.0):
        weights = bev_attention_weights(samples, query, delta, w1, b1, w2, b2, temperature)
        assert weights.shape == (2, 3, 3, 4)
        assert bool((weights >= 0).all())
        torch.testing.assert_close(weights.sum(-1), torch.ones(2, 3, 3, dtype=torch.float64), **LOOP_TOL)


def test_constant_map_gives_constant_context(gen):
    """Weights summing to one: a map constant per channel gives that constant as centre and context."""
    shape = (2, 3, 8, 2, 5, 7, 3, 4, 1.5)
    value, ref, offsets, query, w1, b1, w2, b2 = make_inputs(shape, "edges", 5.0, generator=gen)
    level = torch.randn(8, generator=gen, dtype=torch.float64)
    value = level[None, :, None, None].expand(2, 8, 5, 7).contiguous()
    centre, context = bev_deformable_attention(value, ref, offsets, query, w1, b1, w2, b2, num_heads=2)
    torch.testing.assert_close(centre, level.expand(2, 3, 8), **LOOP_TOL)
    torch.testing.assert_close(context, level.expand(2, 3, 8), **LOOP_TOL)


def test_temperature_scaling_invariance(gen):
    """logit / T: scaling the last Linear and T together changes nothing."""
    shape = (1, 3, 8, 2, 5, 7, 4, 3, 1.5)
    value, ref, offsets, query, w1, b1, w2, b2 = make_inputs(shape, "any", 2.0, generator=gen)
    _, a = bev_deformable_attention(value, ref, offsets, query, w1, b1, w2, b2, num_heads=2, temperature=1.5)
    _, b = bev_deformable_attention(value, ref, offsets, query, w1, b1, 4 * w2, 4 * b2, num_heads=2, temperature=6.0)
    torch.testing.assert_close(a, b, rtol=1e-12, atol=1e-12)


def test_empty_queries():
    inputs = make_inputs((2, 0, 8, 2, 5, 7, 3, 4, 1.5))
    centre, context = bev_deformable_attention(*inputs, num_heads=2)
    assert centre.shape == context.shape == (2, 0, 8)


@pytest.mark.parametrize("dtype,tol", [(torch.float32, 1e-5), (torch.float16, 2e-2), (torch.bfloat16, 1e-1)])
def test_other_dtypes(dtype, tol, gen):
    """Computed in the input dtype; close to the float64 loops."""
    shape = (2, 3, 12, 3, 5, 7, 4, 5, 1.5)
    inputs64 = make_inputs(shape, "edges", 3.0, generator=gen)
    inputs = [t.to(dtype) for t in inputs64]
    centre, context = bev_deformable_attention(*inputs, num_heads=3)
    assert centre.dtype == context.dtype == dtype
    e_centre, e_context, *_ = loop_attention(*inputs, 3, 1.5, 1.5)  # loops on the rounded inputs
    torch.testing.assert_close(centre.double(), torch.from_numpy(e_centre), rtol=tol, atol=tol)
    torch.testing.assert_close(context.double(), torch.from_numpy(e_context), rtol=tol, atol=tol)


# ---------------------------------------------------------------------------------- gradients
@pytest.mark.parametrize("name,shape,offset_std,offset_scale,ref_range", [
    # Every sample inside the map.
    ("inside", (2, 2, 8, 2, 5, 7, 3, 4, 1.5), 0.7, 1.5, (0.2, 0.8)),
    # References in [0.05, 0.95] and larger offsets: many samples beyond the border.
    ("mixed", (1, 3, 12, 3, 6, 5, 2, 3, 0.8), 1.5, 2.5, (0.05, 0.95)),
    ("p1_h1", (1, 2, 4, 1, 4, 3, 1, 5, 1.5), 1.0, 1.5, (0.05, 0.95)),
])
def test_gradcheck_all_inputs(name, shape, offset_std, offset_scale, ref_range, gen):
    inputs = smooth_inputs(shape, gen, offset_std, offset_scale, ref_range)
    num_heads, temperature = shape[3], shape[8]
    if name == "mixed":
        pix = pixel_coordinates(inputs, shape, offset_scale)
        outside = (pix[:, 0] < 0) | (pix[:, 0] > shape[5] - 1) | (pix[:, 1] < 0) | (pix[:, 1] > shape[4] - 1)
        assert bool(outside.any()) and not bool(outside.all())
    inputs = [t.detach().requires_grad_() for t in inputs]

    def fn(*args):
        return bev_deformable_attention(*args, num_heads=num_heads, offset_scale=offset_scale,
                                        temperature=temperature)

    assert torch.autograd.gradcheck(fn, tuple(inputs), eps=1e-6, atol=1e-6, rtol=1e-4)
    # Every input receives a gradient of its own shape.
    centre, context = fn(*inputs)
    grads = torch.autograd.grad(centre.sum() + (context * torch.randn_like(context)).sum(), inputs)
    for arg, grad in zip(inputs, grads):
        assert grad is not None and grad.shape == arg.shape


def test_gradcheck_bev_sample(gen):
    value = torch.randn(2, 6, 4, 5, generator=gen, dtype=torch.float64)
    while True:
        grid = 2.6 * torch.rand(2, 3, 3, 2, 2, generator=gen, dtype=torch.float64) - 1.3
        px = ((grid[..., 0] + 1) * 5 - 1) / 2
        py = ((grid[..., 1] + 1) * 4 - 1) / 2
        pix = torch.stack([px, py], -1)
        if float((pix - pix.round()).abs().min()) > 1e-3:
            break
    assert torch.autograd.gradcheck(lambda v, g: bev_sample(v, g, 3),
                                    (value.requires_grad_(), grid.requires_grad_()), eps=1e-6, atol=1e-6)
    # Beyond the border the location gets no gradient (the coordinate is clamped).
    out = bev_sample(value, grid, 3)
    (g_grid,) = torch.autograd.grad(out.sum(), grid)
    torch.testing.assert_close(g_grid[..., 0][px > 4], torch.zeros_like(g_grid[..., 0][px > 4]), rtol=0, atol=0)
    torch.testing.assert_close(g_grid[..., 1][py < 0], torch.zeros_like(g_grid[..., 1][py < 0]), rtol=0, atol=0)


# ------------------------------------------------------------------------------- arguments
def _base():
    return dict(zip(("value", "reference_xy", "offsets", "query", "w1", "b1", "w2", "b2"),
                    make_inputs((2, 3, 8, 2, 5, 7, 4, 3, 1.5))))


def _with(**changes):
    def build():
        args = _base()
        kwargs = dict(num_heads=2)
        for key, change in changes.items():
            if key in args:
                args[key] = change(args[key]) if callable(change) else change
            else:
                kwargs[key] = change
        return args, kwargs
    return build


BAD = {
    "value_3d": (_with(value=lambda t: t[0]), ValueError, "value"),
    "E_not_divisible": (_with(num_heads=3), ValueError, "num_heads"),
    "num_heads_zero": (_with(num_heads=0), ValueError, "num_heads"),
    "num_heads_float": (_with(num_heads=2.0), TypeError, "num_heads"),
    "w1_in_dim": (_with(w1=lambda t: t[:, :-1]), ValueError, "w1"),
    "b1_hidden": (_with(b1=lambda t: t[:-1]), ValueError, "b1"),
    "w2_hidden": (_with(w2=lambda t: t[:, :-1]), ValueError, "w2"),
    "w2_rows": (_with(w2=lambda t: t.expand(2, -1)), ValueError, "w2"),
    "b2_shape": (_with(b2=lambda t: t.expand(2)), ValueError, "b2"),
    "w1_1d": (_with(w1=lambda t: t[0]), ValueError, "w1"),
    "reference_batch": (_with(reference_xy=lambda t: t[:1]), ValueError, "reference_xy"),
    "reference_last_dim": (_with(reference_xy=lambda t: torch.cat([t, t[..., :1]], -1)), ValueError, "reference_xy"),
    "offsets_nq": (_with(offsets=lambda t: t[:, :2]), ValueError, "offsets"),
    "offsets_batch": (_with(offsets=lambda t: t[:1]), ValueError, "offsets"),
    "offsets_heads": (_with(offsets=lambda t: t[:, :, :1]), ValueError, "offsets"),
    "offsets_last_dim": (_with(offsets=lambda t: t[..., :1]), ValueError, "offsets"),
    "offsets_no_points": (_with(offsets=lambda t: t[:, :, :, :0]), ValueError, "offsets"),
    "query_nq": (_with(query=lambda t: t[:, :2]), ValueError, "query"),
    "query_channels": (_with(query=lambda t: t[..., :4]), ValueError, "query"),
    "value_int": (_with(value=lambda t: t.long()), TypeError, "value"),
    "offsets_int": (_with(offsets=lambda t: t.int()), TypeError, "offsets"),
    "query_float32": (_with(query=lambda t: t.float()), TypeError, "query"),
    "w1_not_tensor": (_with(w1=lambda t: t.tolist()), TypeError, "w1"),
    "b2_other_device": (_with(b2=lambda t: t.to("meta")), ValueError, "b2"),
    "reference_other_device": (_with(reference_xy=lambda t: t.to("meta")), ValueError, "reference_xy"),
    "temperature_zero": (_with(temperature=0.0), ValueError, "temperature"),
    "temperature_negative": (_with(temperature=-1.5), ValueError, "temperature"),
    "temperature_nan": (_with(temperature=math.nan), ValueError, "temperature"),
    "offset_scale_negative": (_with(offset_scale=-0.1), ValueError, "offset_scale"),
}


@pytest.mark.parametrize("name", list(BAD))
def test_bad_arguments(name):
    build, error, word = BAD[name]
    args, kwargs = build()
    with pytest.raises(error, match=word):
        bev_deformable_attention(*args.values(), **kwargs)


def test_bad_arguments_of_helpers():
    value, ref, offsets, query, w1, b1, w2, b2 = _base().values()
    grid = torch.zeros(2, 3, 2, 4, 2, dtype=torch.float64)
    with pytest.raises(ValueError, match="num_heads"):
        bev_sample(value, grid[:, :, :1].expand(2, 3, 3, 4, 2), 3)
    with pytest.raises(ValueError, match="grid"):
        bev_sample(value, grid[:, :, :1], 2)
    with pytest.raises(ValueError, match="grid"):
        bev_sample(value, grid[:1], 2)
    with pytest.raises(TypeError, match="grid"):
        bev_sample(value, grid.float(), 2)
    with pytest.raises(ValueError, match="height"):
        bev_deformable_grid(ref, offsets, 0, 7)
    with pytest.raises(ValueError, match="offset_scale"):
        bev_deformable_grid(ref, offsets, 5, 7, -1.0)
    with pytest.raises(ValueError, match="offsets"):
        bev_deformable_grid(ref, offsets[:1], 5, 7)
    with pytest.raises(TypeError, match="offsets"):
        bev_deformable_grid(ref, offsets.float(), 5, 7)
    samples = torch.zeros(2, 3, 2, 4, 4, dtype=torch.float64)
    delta = torch.zeros(2, 3, 2, 4, 2, dtype=torch.float64)
    with pytest.raises(ValueError, match="query"):
        bev_attention_weights(samples, query[..., :6], delta, w1, b1, w2, b2)
    with pytest.raises(ValueError, match="delta"):
        bev_attention_weights(samples, query, delta[..., :1], w1, b1, w2, b2)
    with pytest.raises(ValueError, match="w1"):
        bev_attention_weights(samples, query, delta, w1[:, 1:], b1, w2, b2)
    with pytest.raises(ValueError, match="temperature"):
        bev_attention_weights(samples, query, delta, w1, b1, w2, b2, temperature=-2.0)
