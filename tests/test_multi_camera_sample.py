"""multi_camera_sample (docs/design.md §7): the fused op against the pure-torch reference (forward, mask,
gradients of every level, the logits and the reference points), edge cases (image edges, points
behind or outside every camera, NaN / inf), half / bfloat16, gradcheck, opcheck, torch.compile,
argument checks in real and fake mode, a randomized sweep of tiny shapes, and CUDA tests."""
from __future__ import annotations

import math
import sys

import numpy as np
import pytest
import torch

from livip3d import ops
from livip3d.reference.multi_camera import multi_camera_sample as reference

from helpers import (
    CAMERA_BAD as BAD,
    CAMERA_CONFIGS as CONFIGS,
    CAMERA_GRAD_TOL as GRAD_TOL,
    CAMERA_RANGE as SMALL_RANGE,
    EDGE_CAMERAS,
    EDGE_RANGE,
    NUSCENES_RANGE,
    WEIGHT_MODES,
    assert_camera_out_close as assert_out_close,
    camera_base_args as base_args,
    camera_forward_backward as forward_backward,
    camera_gradcheck_problem as gradcheck_problem,
    camera_problem as problem,
    edge_queries,
    nuscenes_rig,
    random_camera_problem as random_problem,
    to_cuda,
)

H, W = 8.0, 16.0  # the image size of the exact-edge cameras


def assert_grads_close(got, expected, tol, context=""):
    names = [f"mlvl_feats[{i}]" for i in range(len(got) - 2)] + ["reference_points", "logits"]
    for name, a, e in zip(names, got, expected):
        assert a.shape == e.shape and a.dtype == e.dtype, name
        assert torch.isfinite(a).all(), name
        scale = max(1.0, float(e.abs().max())) if e.numel() else 1.0
        torch.testing.assert_close(a, e, rtol=tol["rtol"], atol=tol["atol"] * scale,
                                   msg=lambda m: f"grad {name} {context}: {m}")


# -------------------------------------------------------------------- against the reference
@pytest.mark.parametrize("weight_mode", WEIGHT_MODES)
@pytest.mark.parametrize("dtype", [torch.float32, torch.float64])
@pytest.mark.parametrize("config", range(len(CONFIGS)))
def test_forward_matches_reference(config, dtype, weight_mode, np_rng):
    feats, ref, lidar2img, logits, image_size = problem(np_rng, config, dtype)
    out, mask = ops.multi_camera_sample(feats, ref, lidar2img, logits, SMALL_RANGE, image_size, weight_mode)
    e_out, e_mask = reference(feats, ref, lidar2img, logits, SMALL_RANGE, image_size, weight_mode)
    assert out.dtype == dtype and out.shape == e_out.shape and mask.dtype == torch.bool
    assert torch.equal(mask, e_mask), f"mask differs at {torch.nonzero(mask != e_mask).tolist()}"
    assert mask.any() and (~mask).any()
    assert bool((e_out != 0).any())
    assert_out_close(out, e_out, dtype)


@pytest.mark.parametrize("weight_mode", WEIGHT_MODES)
@pytest.mark.parametrize("dtype", [torch.float32, torch.float64])
@pytest.mark.parametrize("config", range(len(CONFIGS)))
def test_backward_matches_reference(config, dtype, weight_mode, np_rng):
    feats, ref, lidar2img, logits, image_size = problem(np_rng, config, dtype)
    grad_out = torch.from_numpy(np_rng.normal(size=(ref.shape[0], ref.shape[1], feats[0].shape[2]))).to(dtype)
    args = (feats, ref, lidar2img, logits, SMALL_RANGE, image_size, weight_mode, grad_out)
    _, _, got = forward_backward(ops.multi_camera_sample, *args)
    _, _, expected = forward_backward(reference, *args)
    # (A softmax over one entry is constant: its logit gradient is zero.)
    nonzero = expected if logits.shape[2] > 1 or weight_mode == "sigmoid" else expected[:-1]
    assert all(bool((g != 0).any()) for g in nonzero)
    assert_grads_close(got, expected, GRAD_TOL[dtype])


def test_backward_is_deterministic(np_rng):
    feats, ref, lidar2img, logits, image_size = problem(np_rng, 4, torch.float32)
    grad_out = torch.randn(ref.shape[0], ref.shape[1], feats[0].shape[2])
    args = (feats, ref, lidar2img, logits, SMALL_RANGE, image_size, "softmax", grad_out)
    _, _, a = forward_backward(ops.multi_camera_sample, *args)
    threads = torch.get_num_threads()
    try:
        torch.set_num_threads(1)
        _, _, b = forward_backward(ops.multi_camera_sample, *args)
    finally:
        torch.set_num_threads(threads)
    for x, y in zip(a, b):
        assert torch.equal(x, y)


def _paper_like_problem(np_rng, channels, queries=300, sizes=((58, 100), (29, 50), (15, 25), (8, 13))):
    """Six nuScenes-like cameras, float32, most queries seen by one camera: most taps have all four
    corners inside, the case the CPU kernel samples four channels at a time."""
    lidar2img = nuscenes_rig(1).float()
    ref = torch.from_numpy(np_rng.random((1, queries, 3))).float()
    ref[..., 2] = 0.35 + 0.35 * ref[..., 2]
    logits = torch.from_numpy(np_rng.normal(size=(1, queries, 6 * len(sizes)))).float()
    feats = [torch.from_numpy(np_rng.normal(size=(1, 6, channels, h, w))).float() for h, w in sizes]
    grad_out = torch.from_numpy(np_rng.normal(size=(1, queries, channels))).float()
    return feats, ref, lidar2img, logits, grad_out


def test_channels_are_independent_bitwise(np_rng):
    """The output and the feature gradients of each channel are those of that channel sampled alone:
    the CPU kernel's four-channel path and its one-channel tail do the same arithmetic (C = 7: one
    group of four, then three single channels)."""
    feats, ref, lidar2img, logits, grad_out = _paper_like_problem(np_rng, channels=7)
    args = (ref, lidar2img, logits, NUSCENES_RANGE, (900, 1600), "softmax")
    out, mask, grads = forward_backward(ops.multi_camera_sample, feats, *args, grad_out)
    assert mask.any(-1).float().mean() > 0.9
    for c in range(7):
        one = [f[:, :, c:c + 1] for f in feats]
        out_c, mask_c, grads_c = forward_backward(ops.multi_camera_sample, one, *args, grad_out[..., c:c + 1])
        assert torch.equal(mask_c, mask)
        assert torch.equal(out_c, out[..., c:c + 1]), f"channel {c}"
        for level, (g, g_c) in enumerate(zip(grads[:-2], grads_c[:-2])):
            assert torch.equal(g_c, g[:, :, c:c + 1]), f"channel {c}, level {level}"


def test_large_gradients_reuse_their_memory(np_rng):
    """Feature gradients of >= 8 MB come from a pool of mappings on Linux: a backward after the
    previous gradients were overwritten (NaN) and freed gets exactly the same, correct gradients
    from the recycled memory, and one while they are still alive gets them too."""
    feats, ref, lidar2img, logits, grad_out = _paper_like_problem(
        np_rng, channels=64, sizes=((116, 200), (58, 100), (29, 50)))
    assert sum(f.numel() for f in feats) * 4 >= 8 << 20
    args = (feats, ref, lidar2img, logits, NUSCENES_RANGE, (900, 1600), "softmax", grad_out)
    _, _, expected = forward_backward(reference, *args)
    _, _, first = forward_backward(ops.multi_camera_sample, *args)
    assert_grads_close(first, expected, GRAD_TOL[torch.float32])
    kept = [g.clone() for g in first]
    pointer = first[0].data_ptr()
    for g in first:
        g.fill_(math.nan)
    del first, g
    _, _, second = forward_backward(ops.multi_camera_sample, *args)
    if sys.platform.startswith("linux"):
        assert second[0].data_ptr() == pointer  # the poisoned memory was reused
    for a, b in zip(second, kept):
        assert torch.equal(a, b)
    _, _, third = forward_backward(ops.multi_camera_sample, *args)  # second still alive
    assert third[0].data_ptr() != second[0].data_ptr()
    for a, b in zip(third, kept):
        assert torch.equal(a, b)


def test_mixed_input_dtypes_compute_in_float64(np_rng):
    """float32 levels with float64 lidar2img: the reference computes in float64, so does the op;
    the output stays float32 and every gradient keeps its input's dtype."""
    feats, ref, lidar2img, logits, image_size = problem(np_rng, 1, torch.float64)
    feats32, ref32, logits32 = [f.float() for f in feats], ref.float(), logits.float()
    grad_out = torch.randn(ref.shape[0], ref.shape[1], feats[0].shape[2])
    args = (feats32, ref32, lidar2img, logits32, SMALL_RANGE, image_size, "softmax", grad_out)
    out, mask, got = forward_backward(ops.multi_camera_sample, *args)
    e_out, e_mask, expected = forward_backward(reference, *args)
    assert out.dtype == torch.float32 and torch.equal(mask, e_mask)
    torch.testing.assert_close(out, e_out, rtol=0, atol=0)
    assert_grads_close(got, expected, GRAD_TOL[torch.float32])


@pytest.mark.parametrize("weight_mode", WEIGHT_MODES)
@pytest.mark.parametrize("dtype", [torch.float32, torch.float64])
def test_exact_edges(dtype, weight_mode, np_rng):
    queries = edge_queries(dtype)
    ref = torch.tensor([[q for q, _ in queries]], dtype=dtype)
    expected_mask = torch.tensor([[m for _, m in queries]])
    lidar2img = torch.tensor([EDGE_CAMERAS], dtype=dtype)
    feats = [torch.from_numpy(np_rng.normal(size=(1, 3, 2, h, w))).to(dtype) for h, w in [(4, 8), (2, 3)]]
    logits = torch.from_numpy(np_rng.normal(size=(1, len(queries), 6))).to(dtype)
    out, mask = ops.multi_camera_sample(feats, ref, lidar2img, logits, EDGE_RANGE, (H, W), weight_mode)
    e_out, _ = reference(feats, ref, lidar2img, logits, EDGE_RANGE, (H, W), weight_mode)
    assert torch.equal(mask, expected_mask)
    assert_out_close(out, e_out, dtype)
    none = ~expected_mask[0].any(-1)
    assert torch.equal(out[0, none], torch.zeros_like(out[0, none]))
    assert bool((out[0, ~none] != 0).any())


@pytest.mark.parametrize("weight_mode", WEIGHT_MODES)
def test_nonfinite_points_and_invisible_points(weight_mode):
    """NaN / inf points and points below every camera: zero rows, finite zero gradients there, and
    non-finite feature values that only invalid pairs would touch do not leak."""
    lidar2img = nuscenes_rig(1)
    ref = torch.tensor([[[0.75, 0.5, 0.5], [math.nan, 0.5, 0.5], [0.5, math.inf, 0.5], [0.5, 0.5, -math.inf],
                         [math.nan, math.nan, math.nan], [0.5, 0.5, 0.0], [0.5, 0.25, 0.55]]], dtype=torch.float64)
    feats = [torch.randn(1, 6, 4, 29, 50, dtype=torch.float64), torch.randn(1, 6, 4, 15, 25, dtype=torch.float64)]
    logits = torch.randn(1, 7, 12, dtype=torch.float64)
    grad_out = torch.randn(1, 7, 4, dtype=torch.float64)
    args = (feats, ref, lidar2img, logits, NUSCENES_RANGE, (900, 1600), weight_mode, grad_out)
    out, mask, got = forward_backward(ops.multi_camera_sample, *args)
    e_out, e_mask, expected = forward_backward(reference, *args)
    assert torch.equal(mask, e_mask)
    assert mask[0, 0].any() and mask[0, 6].any() and not mask[0, 1:6].any()
    assert torch.equal(out[0, 1:6], torch.zeros_like(out[0, 1:6]))
    assert_out_close(out, e_out, torch.float64)
    assert_grads_close(got, expected, GRAD_TOL[torch.float64])
    assert torch.equal(got[2][0, 1:6], torch.zeros_like(got[2][0, 1:6]))
    assert got[2][0, 0].abs().sum() > 0 and got[2][0, 6].abs().sum() > 0  # not detached
    # Every pair invalid and every feature value inf: exactly zero, no NaN anywhere.
    bad_feats = [torch.full((1, 6, 4, 3, 5), math.inf, dtype=torch.float64)]
    out, mask, grads = forward_backward(ops.multi_camera_sample, bad_feats, ref[:, 1:6], lidar2img,
                                        logits[:, 1:6, :6], NUSCENES_RANGE, (900, 1600), weight_mode,
                                        grad_out[:, 1:6])
    assert not mask.any() and torch.equal(out, torch.zeros_like(out))
    for grad in grads:
        assert torch.equal(grad, torch.zeros_like(grad))


def test_image_size_forms_agree(np_rng):
    feats, ref, lidar2img, logits, _ = random_problem(np_rng, 2, 12, 3, 2, [(6, 8), (3, 4)], False)
    pair = ops.multi_camera_sample(feats, ref, lidar2img, logits, SMALL_RANGE, (48, 64))
    assert pair[1].any()
    for size in (torch.tensor([48.0, 64.0]), torch.tensor([48, 64]).expand(2, 3, 2), [48.0, 64.0]):
        other = ops.multi_camera_sample(feats, ref, lidar2img, logits, SMALL_RANGE, size)
        assert torch.equal(pair[0], other[0]) and torch.equal(pair[1], other[1])


@pytest.mark.parametrize("weight_mode", WEIGHT_MODES)
def test_realistic_six_cameras(weight_mode, np_rng):
    """nuScenes-like rig, padded-size features, per-camera normalization sizes (padded, unpadded,
    reduced resolution), 4 levels: a query is seen by about one camera."""
    batch, queries = 2, 300
    lidar2img = nuscenes_rig(batch).float()
    ref = torch.from_numpy(np_rng.random((batch, queries, 3))).float()
    ref[..., 2] = 0.35 + 0.35 * ref[..., 2]
    logits = torch.from_numpy(np_rng.normal(size=(batch, queries, 24))).float()
    feats = [torch.from_numpy(np_rng.normal(size=(batch, 6, 8, h, w))).float()
             for h, w in [(58, 100), (29, 50), (15, 25), (8, 13)]]
    per_camera = torch.tensor([[900.0, 1600.0]] * 6).repeat(batch, 1, 1)
    per_camera[:, ::2] = torch.tensor([928.0, 1600.0])
    per_camera[1, 3] = torch.tensor([544.0, 900.0])
    grad_out = torch.randn(batch, queries, 8)
    args = (feats, ref, lidar2img, logits, NUSCENES_RANGE, per_camera, weight_mode, grad_out)
    out, mask, got = forward_backward(ops.multi_camera_sample, *args)
    e_out, e_mask, expected = forward_backward(reference, *args)
    assert torch.equal(mask, e_mask)
    assert 0.8 < float(mask.sum(-1).float().mean()) < 1.3
    assert_out_close(out, e_out, torch.float32)
    assert_grads_close(got, expected, GRAD_TOL[torch.float32])


def test_non_contiguous_inputs(np_rng):
    feats, ref, lidar2img, logits, image_size = problem(np_rng, 1, torch.float64)
    strided = [f.transpose(3, 4).contiguous().transpose(3, 4) for f in feats]
    assert not strided[0].is_contiguous()
    logits_t = logits.transpose(1, 2).contiguous().transpose(1, 2)
    out, mask = ops.multi_camera_sample(strided, ref, lidar2img, logits_t, SMALL_RANGE, image_size)
    e_out, e_mask = reference(feats, ref, lidar2img, logits, SMALL_RANGE, image_size)
    assert torch.equal(mask, e_mask)
    assert_out_close(out, e_out, torch.float64)


# ------------------------------------------------------------------------- low precision
def low_precision_errors(fn, inputs64, dtype, weight_mode, grad_out, device="cpu"):
    """Max abs errors (output, then each gradient) of `fn` run with levels / grad_out in `dtype`
    (the rest float32) against the float32 reference on the same rounded inputs."""
    feats, ref, lidar2img, logits, image_size = inputs64
    low = [f.to(device=device, dtype=dtype) for f in feats]
    ref32, l2i32, logits32 = (t.to(device=device, dtype=torch.float32) for t in (ref, lidar2img, logits))
    size = image_size.to(device) if isinstance(image_size, torch.Tensor) else image_size
    g = grad_out.to(device=device, dtype=dtype)
    out, mask, grads = forward_backward(fn, low, ref32, l2i32, logits32, SMALL_RANGE, size, weight_mode, g)
    e_out, e_mask, e_grads = forward_backward(reference, [f.float() for f in low], ref32, l2i32, logits32,
                                              SMALL_RANGE, size, weight_mode, g.float())
    assert out.dtype == dtype and all(a.dtype == b.dtype for a, b in zip(grads[:-2], low))
    assert torch.equal(mask, e_mask)
    errors = [float((out.float() - e_out).abs().max())]
    errors += [float((a.float() - e.float()).abs().max()) for a, e in zip(grads, e_grads)]
    scales = [float(e_out.abs().max())] + [float(e.abs().max()) for e in e_grads]
    return errors, scales


@pytest.mark.parametrize("dtype", [torch.float16, torch.bfloat16])
def test_half_and_bfloat16_cpu(dtype, np_rng):
    """The rule of docs/design.md §13.4: error vs the float32 reference at most ~2x that of the pure-torch op run
    at the same precision (plus a rounding floor of the output dtype)."""
    inputs = problem(np_rng, 3, torch.float64)
    grad_out = torch.from_numpy(np_rng.normal(size=(1, 25, 3)))
    fused, scales = low_precision_errors(ops.multi_camera_sample, inputs, dtype, "softmax", grad_out)
    torch_low, _ = low_precision_errors(reference, inputs, dtype, "softmax", grad_out)
    ulp = {torch.float16: 1e-3, torch.bfloat16: 8e-3}[dtype]
    for i, (a, r, s) in enumerate(zip(fused, torch_low, scales)):
        assert s > 0
        assert a <= 2 * r + ulp * max(s, 1.0), (i, a, r, s)


# ------------------------------------------------------------------- autograd machinery
@pytest.mark.parametrize("weight_mode", WEIGHT_MODES)
def test_gradcheck(weight_mode, seed):
    feats, ref, lidar2img, logits = gradcheck_problem(seed)
    _, mask = ops.multi_camera_sample(feats, ref, lidar2img, logits, SMALL_RANGE, (48, 64), weight_mode)
    assert mask.any() and (~mask.any(-1)).any()

    def fn(f0, f1, lg, rp):
        return ops.multi_camera_sample([f0, f1], rp, lidar2img, lg, SMALL_RANGE, (48, 64), weight_mode)[0]

    assert torch.autograd.gradcheck(fn, (*feats, logits, ref), eps=1e-6, atol=1e-6, rtol=1e-4)


@pytest.mark.parametrize("weight_mode", WEIGHT_MODES)
@pytest.mark.parametrize("dtype", [torch.float32, torch.float64])
def test_opcheck(dtype, weight_mode, np_rng):
    feats, ref, lidar2img, logits, image_size = problem(np_rng, 1, dtype)
    feats = [f.requires_grad_() for f in feats]
    ref, logits = ref.nan_to_num(0.5).requires_grad_(), logits.requires_grad_()
    args = (feats, ref, lidar2img, logits, list(SMALL_RANGE), image_size, weight_mode, 1e-5)
    torch.library.opcheck(torch.ops.livip3d.multi_camera_sample.default, args)
    grad_out = torch.randn(ref.shape[0], ref.shape[1], feats[0].shape[2], dtype=dtype)
    torch.library.opcheck(torch.ops.livip3d._multi_camera_sample_backward.default,
                          (grad_out, [f.detach() for f in feats], ref.detach(), lidar2img, logits.detach(),
                           list(SMALL_RANGE), image_size, weight_mode, 1e-5))


class ImageCrossAttention(torch.nn.Module):
    """A QGDF-like image branch: logits from the query, the op, an output projection."""

    def __init__(self, channels, cams, levels):
        super().__init__()
        self.attention = torch.nn.Linear(channels, cams * levels)
        self.output = torch.nn.Linear(channels, channels)

    def forward(self, mlvl_feats, query, reference_points, lidar2img):
        out, mask = ops.multi_camera_sample(mlvl_feats, reference_points, lidar2img, self.attention(query),
                                            SMALL_RANGE, (48, 64))
        return self.output(out) * mask.any(-1, keepdim=True)


@pytest.mark.slow
def test_torch_compile_fullgraph(np_rng):
    torch._dynamo.reset()
    feats, ref, lidar2img, _, _ = random_problem(np_rng, 2, 9, 3, 8, [(6, 8), (3, 4)], False, dtype=torch.float32)
    ref = ref.nan_to_num(0.5).clamp(-0.5, 1.5)
    module = ImageCrossAttention(8, 3, 2)
    query = torch.randn(2, 9, 8)
    feats = [f.requires_grad_() for f in feats]
    compiled = torch.compile(module, fullgraph=True, backend="aot_eager")
    out = compiled(feats, query, ref, lidar2img)
    expected = module(feats, query, ref, lidar2img)
    assert bool((expected != 0).any())
    torch.testing.assert_close(out, expected, rtol=1e-6, atol=1e-6)
    out.sum().backward()
    compiled_grads = [p.grad.clone() for p in module.parameters()] + [f.grad.clone() for f in feats]
    module.zero_grad()
    for f in feats:
        f.grad = None
    module(feats, query, ref, lidar2img).sum().backward()
    for a, b in zip(compiled_grads, [p.grad for p in module.parameters()] + [f.grad for f in feats]):
        torch.testing.assert_close(a, b, rtol=1e-5, atol=1e-6)


def test_double_backward_refuses(np_rng):
    feats, ref, lidar2img, logits = gradcheck_problem(3)
    out, _ = ops.multi_camera_sample(feats, ref, lidar2img, logits, SMALL_RANGE, (48, 64))
    (grad,) = torch.autograd.grad(out.sum(), feats[0], create_graph=True)
    with pytest.raises(RuntimeError, match="double backward is not implemented"):
        grad.sum().backward()


def test_empty_queries_and_batch(np_rng):
    feats, ref, lidar2img, logits, image_size = random_problem(np_rng, 2, 5, 3, 4, [(6, 8), (3, 4)], True)
    feats = [f.requires_grad_() for f in feats]
    out, mask = ops.multi_camera_sample(feats, ref[:, :0], lidar2img, logits[:, :0], SMALL_RANGE, image_size)
    assert out.shape == (2, 0, 4) and mask.shape == (2, 0, 3)
    grads = torch.autograd.grad(out.sum(), feats)
    assert all(torch.equal(g, torch.zeros_like(f)) for g, f in zip(grads, feats))
    out, mask = ops.multi_camera_sample([f[:0] for f in feats], ref[:0], lidar2img[:0], logits[:0], SMALL_RANGE,
                                        (48, 64))
    assert out.shape == (0, 5, 4) and mask.shape == (0, 5, 3)
    # No channels: an empty output, the mask still computed, empty feature gradients.
    no_channels = [f[:, :, :0].detach().requires_grad_() for f in feats]
    out, mask = ops.multi_camera_sample(no_channels, ref, lidar2img, logits, SMALL_RANGE, image_size)
    _, e_mask = reference(no_channels, ref, lidar2img, logits, SMALL_RANGE, image_size)
    assert out.shape == (2, 5, 0) and torch.equal(mask, e_mask)
    grads = torch.autograd.grad(out.sum(), no_channels)
    assert [g.shape for g in grads] == [f.shape for f in no_channels]


# ---------------------------------------------------------------------------- bad arguments
@pytest.mark.parametrize("change, error, match", [b[1:] for b in BAD], ids=[b[0] for b in BAD])
def test_bad_arguments(change, error, match):
    args = base_args()
    ops.multi_camera_sample(**args)  # the base arguments are fine
    change(args)
    with pytest.raises(error, match=match):
        ops.multi_camera_sample(**args)


def _fake(mode, value):
    if isinstance(value, torch.Tensor):
        return mode.from_tensor(value)
    if isinstance(value, (list, tuple)) and value and all(isinstance(v, torch.Tensor) for v in value):
        return [mode.from_tensor(v) for v in value]
    return value


@pytest.mark.parametrize("change, error, match", [b[1:] for b in BAD], ids=[b[0] for b in BAD])
def test_bad_arguments_fake(change, error, match):
    from torch._subclasses.fake_tensor import FakeTensorMode

    args = base_args()
    change(args)
    with FakeTensorMode() as mode:
        fake = {k: _fake(mode, v) for k, v in args.items()}
        with pytest.raises(error, match=match):
            ops.multi_camera_sample(**fake)


def test_fake_shapes():
    from torch._subclasses.fake_tensor import FakeTensorMode

    with FakeTensorMode() as mode:
        args = {k: _fake(mode, v) for k, v in base_args().items()}
        out, mask = ops.multi_camera_sample(**args)
    assert out.shape == (2, 5, 4) and out.dtype == torch.float32
    assert mask.shape == (2, 5, 3) and mask.dtype == torch.bool


# --------------------------------------------------------------------------------- sweep
def test_random_sweep(seed):
    """>= 1000 tiny random problems against the reference (forward and mask), float64 and float32."""
    rng = np.random.default_rng(seed)
    modes = ("softmax", "sigmoid")
    for trial in range(1000):
        dtype = torch.float64 if trial % 2 else torch.float32
        levels = [(int(rng.integers(1, 7)), int(rng.integers(1, 7))) for _ in range(int(rng.integers(1, 4)))]
        shape = dict(batch=int(rng.integers(1, 3)), queries=int(rng.integers(1, 7)), cams=int(rng.integers(1, 4)),
                     channels=int(rng.integers(1, 4)), level_sizes=levels, per_camera=bool(rng.integers(0, 2)))
        feats, ref, lidar2img, logits, image_size = random_problem(rng, dtype=dtype, **shape)
        weight_mode = modes[trial % 4 // 2]
        out, mask = ops.multi_camera_sample(feats, ref, lidar2img, logits, SMALL_RANGE, image_size, weight_mode)
        e_out, e_mask = reference(feats, ref, lidar2img, logits, SMALL_RANGE, image_size, weight_mode)
        assert torch.equal(mask, e_mask), f"trial {trial}, {shape}, {dtype}"
        assert_out_close(out, e_out, dtype, msg=f"trial {trial}, {shape}, {dtype}, {weight_mode}")


# ----------------------------------------------------------------------------------- CUDA
@pytest.mark.cuda
@pytest.mark.parametrize("weight_mode", WEIGHT_MODES)
@pytest.mark.parametrize("dtype", [torch.float32, torch.float64])
@pytest.mark.parametrize("config", range(len(CONFIGS)))
def test_cuda_matches_reference(config, dtype, weight_mode, np_rng):
    feats, ref, lidar2img, logits, image_size = to_cuda(problem(np_rng, config, dtype))
    grad_out = torch.randn(ref.shape[0], ref.shape[1], feats[0].shape[2], dtype=dtype, device="cuda")
    args = (feats, ref, lidar2img, logits, SMALL_RANGE, image_size, weight_mode, grad_out)
    out, mask, got = forward_backward(ops.multi_camera_sample, *args)
    cpu_args = [a.cpu() if isinstance(a, torch.Tensor) else ([f.cpu() for f in a] if isinstance(a, list) else a)
                for a in args]
    e_out, e_mask, expected = forward_backward(reference, *cpu_args)
    assert out.is_cuda and torch.equal(mask.cpu(), e_mask)
    assert_out_close(out.cpu(), e_out, dtype)
    # CUDA sums the feature gradients with atomics (any order): float32 tolerance is looser.
    assert_grads_close([g.cpu() for g in got], expected,
                       GRAD_TOL[dtype] if dtype == torch.float64 else dict(rtol=1e-4, atol=1e-5))


@pytest.mark.cuda
@pytest.mark.parametrize("weight_mode", WEIGHT_MODES)
@pytest.mark.parametrize("dtype", [torch.float16, torch.bfloat16, torch.float32])
def test_cuda_low_precision(dtype, weight_mode, np_rng):
    inputs = problem(np_rng, 4, torch.float64)
    grad_out = torch.from_numpy(np_rng.normal(size=(2, 30, 5)))
    fused, scales = low_precision_errors(ops.multi_camera_sample, inputs, dtype, weight_mode, grad_out, "cuda")
    torch_low, _ = low_precision_errors(reference, inputs, dtype, weight_mode, grad_out, "cuda")
    # float32: the reference is the same float32 math; FMA contraction and atomics cost a few ulps.
    ulp = {torch.float16: 1e-3, torch.bfloat16: 8e-3, torch.float32: 1e-5}[dtype]
    for i, (a, r, s) in enumerate(zip(fused, torch_low, scales)):
        assert s > 0
        assert a <= 2 * r + ulp * max(s, 1.0), (i, a, r, s)


@pytest.mark.cuda
@pytest.mark.parametrize("weight_mode", WEIGHT_MODES)
def test_cuda_paper_shape(weight_mode):
    """Paper shapes (6 cameras, 4 levels 116x200 .. 15x25, C = 256, Nq = 900) on the GPU against the
    reference on the GPU, forward and backward, float32."""
    gen = torch.Generator().manual_seed(11)
    feats = [torch.randn(1, 6, 256, h, w, generator=gen).cuda() for h, w in [(116, 200), (58, 100), (29, 50), (15, 25)]]
    ref = torch.rand(1, 900, 3, generator=gen)
    ref[..., 2] = 0.3 + 0.45 * ref[..., 2]
    ref = ref.cuda()
    lidar2img = nuscenes_rig(1).float().cuda()
    logits = torch.randn(1, 900, 24, generator=gen).cuda()
    grad_out = torch.randn(1, 900, 256, generator=gen).cuda()
    args = (feats, ref, lidar2img, logits, NUSCENES_RANGE, (900, 1600), weight_mode, grad_out)
    out, mask, got = forward_backward(ops.multi_camera_sample, *args)
    e_out, e_mask, expected = forward_backward(reference, *args)
    assert torch.equal(mask, e_mask) and 0.9 < float(mask.sum(-1).float().mean()) < 1.3
    torch.testing.assert_close(out, e_out, rtol=1e-4, atol=1e-5)
    assert_grads_close(got, expected, dict(rtol=1e-4, atol=1e-5))


@pytest.mark.cuda
def test_cuda_empty_and_device_checks(np_rng):
    feats, ref, lidar2img, logits, image_size = to_cuda(problem(np_rng, 1, torch.float32))
    out, mask = ops.multi_camera_sample(feats, ref[:, :0], lidar2img, logits[:, :0], SMALL_RANGE, image_size)
    assert out.shape == (2, 0, 4) and out.is_cuda
    with pytest.raises(ValueError, match="lidar2img"):
        ops.multi_camera_sample(feats, ref, lidar2img.cpu(), logits, SMALL_RANGE, image_size)
