"""Every livip3d op on a GPU that is not the current one (docs/contributing.md §4): needs two CUDA devices.

For each op, forward (and backward for the differentiable ones) runs with every tensor on
``cuda:D`` while the current device is ``cuda:C``, for (D, C) = (1, 0) and the reverse (0, 1):

* outputs and gradients are on ``cuda:D`` and equal the same call made on ``cuda:0`` with
  ``cuda:0`` current (bitwise for voxelization and scatter, float tolerances for float chains,
  the CPU-vs-CUDA tolerances where the backward sums with atomics);
* nothing is allocated on ``cuda:C`` during the call (``torch.cuda.max_memory_allocated`` of that
  device does not move): a missing device guard allocates there;
* the call runs on the current stream of ``cuda:D``: the inputs are written on a non-default stream
  of ``cuda:D`` behind a GPU sleep, and the call is made with that stream current for ``cuda:D``.
  A kernel launched on another stream (the default stream, or cuda:C's) does not wait for the
  writes and reads zeros, so its outputs differ from the reference;
* the current device is ``cuda:C`` again right after the call.

Tensors of one call spread over two GPUs are refused with a ValueError (at the end of the file, so
that a crash there cannot take the other tests with it). All tests skip with fewer than 2 GPUs.
"""
from __future__ import annotations

import gc

import numpy as np
import pytest
import torch

from helpers import assert_canvas_close, assert_voxelization_equal
from livip3d import ops
from livip3d.data.synthetic import random_points

pytestmark = pytest.mark.cuda(devices=2)  # conftest.py skips the module with fewer than 2 GPUs

# (device of the tensors, current device)
PLACEMENTS = [pytest.param((1, 0), id="data1-current0"), pytest.param((0, 1), id="data0-current1")]
SLEEP_CYCLES = 100_000_000  # ~50 ms at H100 clocks: longer than any call's host-side launch

VOXEL_SIZE = (0.25, 0.25, 2.0)
RANGE = (-8.0, -8.0, -1.0, 8.0, 8.0, 1.0)  # 64 x 64 x 1
MC_RANGE = (-8.0, -6.0, -2.0, 8.0, 6.0, 2.0)  # helpers.CAMERA_RANGE


# ------------------------------------------------------------------------------- machinery
def _map(obj, fn):
    if isinstance(obj, torch.Tensor):
        return fn(obj)
    if isinstance(obj, (list, tuple)):
        return type(obj)(_map(o, fn) for o in obj)
    return obj


def _tensors(obj) -> list[torch.Tensor]:
    found = []
    _map(obj, lambda t: found.append(t))
    return found


def _quiet_base(device: int) -> int:
    """memory_allocated(device) after collecting garbage, with the peak statistic reset to it."""
    gc.collect()
    torch.cuda.synchronize(device)
    torch.cuda.reset_peak_memory_stats(device)
    return torch.cuda.memory_allocated(device)


def run_reference(call, inputs):
    """call(inputs on cuda:0), cuda:0 current, default stream."""
    with torch.cuda.device(0):
        out = call(_map(inputs, lambda t: t.to("cuda:0")))
        torch.cuda.synchronize(0)
    return out


def run_elsewhere(call, inputs, data: int, current: int):
    """call(inputs on cuda:data) with cuda:current current and a side stream current on cuda:data
    whose pending writes produce the inputs; checks devices, memory and the current device."""
    dev, other = torch.device("cuda", data), current
    assert data != current
    sources = _map(inputs, lambda t: t.to(dev))
    torch.cuda.synchronize(dev)
    side = torch.cuda.Stream(device=dev)
    base = _quiet_base(other)
    with torch.cuda.stream(side), torch.cuda.device(dev):  # `side` is cuda:data's current stream
        assert torch.cuda.current_stream(dev) == side
        placed = _map(sources, lambda t: torch.zeros_like(t))
        torch.cuda._sleep(SLEEP_CYCLES)  # on `side`: the copies below land ~50 ms from now
        for dst, src in zip(_tensors(placed), _tensors(sources)):
            dst.copy_(src, non_blocking=True)
        with torch.cuda.device(current):
            assert torch.cuda.current_device() == current
            assert torch.cuda.current_stream(dev) == side, "the side stream stays current on cuda:data"
            out = call(placed)
            assert torch.cuda.current_device() == current, "the op left another device current"
            assert torch.cuda.current_stream(dev) == side
        side.synchronize()
    torch.cuda.synchronize(dev)
    torch.cuda.synchronize(other)
    for i, t in enumerate(_tensors(out)):
        assert t.device == dev, f"output {i} is on {t.device}, the inputs on {dev}"
    peak, now = torch.cuda.max_memory_allocated(other), torch.cuda.memory_allocated(other)
    assert peak == base and now <= base, (
        f"the call allocated on cuda:{other} (not the device of its tensors): {base} bytes before, peak {peak}, "
        f"{now} after")
    return out


STREAM_HINT = ("differs from the same call on cuda:0: a kernel on another stream than the current one of the "
               "tensors' device reads the inputs before they are written")


def both(call, inputs, placement):
    data, current = placement
    expected = run_reference(call, inputs)
    got = run_elsewhere(call, inputs, data, current)
    return got, expected


def assert_bitwise(got, expected, names):
    assert_voxelization_equal([g.cpu() for g in got], [e.cpu() for e in expected], STREAM_HINT, names)


def assert_close_scaled(got, expected, rtol, atol, names):
    """assert_close with atol relative to each expected tensor's largest magnitude."""
    for name, a, e in zip(names, got, expected):
        a, e = a.detach().cpu(), e.detach().cpu()
        assert a.dtype == e.dtype and a.shape == e.shape, f"{name}: {a.dtype}{tuple(a.shape)} != {e.dtype}{tuple(e.shape)}"
        if a.dtype == torch.bool or not a.dtype.is_floating_point:
            assert torch.equal(a, e), f"{name} {STREAM_HINT}"
            continue
        scale = max(1.0, float(e.abs().max())) if e.numel() else 1.0
        torch.testing.assert_close(a, e, rtol=rtol, atol=atol * scale, equal_nan=True,
                                   msg=lambda m: f"{name} {STREAM_HINT}\n{m}")


# ------------------------------------------------------------------------------- voxelization
def _points(seed, n=3000):
    return random_points(n, RANGE, num_features=5, seed=seed)


@pytest.mark.parametrize("placement", PLACEMENTS)
@pytest.mark.parametrize("batched", [False, True], ids=["single", "batch"])
@pytest.mark.parametrize("op", ["hard_voxelize", "hard_voxelize_static"])
def test_hard_voxelize(op, batched, placement, seed):
    points = [_points(seed), _points(seed + 1, 1500)] if batched else _points(seed)
    fn = getattr(ops, op)
    got, expected = both(lambda x: fn(x[0], VOXEL_SIZE, RANGE, 8, 1200), [points], placement)
    assert got[0].shape[0] > 100, "the problem should have voxels"
    assert_bitwise(got, expected, ("voxels", "coors", "num_points", "num_voxels"))


def _voxelization(seed):
    voxels, coors, num_points = ops.hard_voxelize(_points(seed), VOXEL_SIZE, RANGE, 8, 1200)
    return voxels, num_points, coors


@pytest.mark.parametrize("placement", PLACEMENTS)
def test_pillar_features(placement, seed):
    voxels, num_points, coors = _voxelization(seed)
    got, expected = both(lambda x: (ops.pillar_features(*x, VOXEL_SIZE, RANGE),), [voxels, num_points, coors],
                         placement)
    assert_close_scaled(got, expected, 1e-6, 1e-6, ["features"])


@pytest.mark.parametrize("placement", PLACEMENTS)
def test_pillar_scatter_forward_backward(placement, gen):
    m, ny, nx, batch = 4000, 64, 96, 2
    features = torch.randn(m, 32, generator=gen)
    cell = torch.randperm(batch * ny * nx, generator=gen)[:m]
    coors = torch.stack([cell // (ny * nx), torch.zeros_like(cell), cell // nx % ny, cell % nx], 1).int()
    coors[::97, 2] = -1  # some padding rows, skipped
    grad = torch.randn(batch, 32, ny, nx, generator=gen)

    def call(x):
        f, c, g = x
        leaf = f.detach().requires_grad_()
        canvas = ops.pillar_scatter(leaf, c, (ny, nx), batch)
        (feature_grad,) = torch.autograd.grad(canvas, leaf, g)
        return canvas.detach(), feature_grad

    got, expected = both(call, [features, coors, grad], placement)
    assert_bitwise(got, expected, ("canvas", "grad"))


@pytest.mark.parametrize("placement", PLACEMENTS)
@pytest.mark.parametrize("batched", [False, True], ids=["single", "batch"])
def test_pillar_encode(batched, placement, seed, gen):
    points = [_points(seed), _points(seed + 1, 1500)] if batched else _points(seed)
    weight = torch.randn(16, 10, generator=gen) * 0.3
    bias = torch.randn(16, generator=gen)
    got, expected = both(lambda x: (ops.pillar_encode(x[0], x[1], x[2], VOXEL_SIZE, RANGE, 8, 1200),),
                         [points, weight, bias], placement)
    assert_canvas_close(got[0], expected[0], STREAM_HINT)


# ------------------------------------------------------------------------------- multi-camera
def _camera_problem(np_rng):
    from helpers import random_camera_problem as random_problem

    feats, ref, lidar2img, logits, image_size = random_problem(
        np_rng, batch=2, queries=60, cams=5, channels=8, level_sizes=[(24, 32), (12, 16), (6, 8)], per_camera=True,
        dtype=torch.float32)
    return feats, ref, lidar2img, logits, image_size.float()


@pytest.mark.parametrize("placement", PLACEMENTS)
@pytest.mark.parametrize("weight_mode", ["softmax", "sigmoid"])
def test_multi_camera_sample_forward_backward(weight_mode, placement, np_rng):
    feats, ref, lidar2img, logits, image_size = _camera_problem(np_rng)
    grad_out = torch.from_numpy(np_rng.normal(size=(2, 60, 8))).float()

    def call(x):
        fs, r, l2i, lg, size, g = x
        leaves = [f.detach().requires_grad_() for f in fs]
        r, lg = r.detach().requires_grad_(), lg.detach().requires_grad_()
        out, mask = ops.multi_camera_sample(leaves, r, l2i, lg, MC_RANGE, size, weight_mode)
        grads = torch.autograd.grad(out, [*leaves, r, lg], g)
        return (out.detach(), mask, *grads)

    got, expected = both(call, [feats, ref, lidar2img, logits, image_size, grad_out], placement)
    assert bool(expected[1].any()), "the problem should have valid (query, camera) pairs"
    names = ["out", "mask", "grad feats[0]", "grad feats[1]", "grad feats[2]", "grad reference_points", "grad logits"]
    assert_close_scaled(got[:2], expected[:2], 1e-5, 4e-6, names[:2])
    # The feature gradients are summed with atomics on CUDA (any order).
    assert_close_scaled(got[2:], expected[2:], 1e-4, 1e-5, names[2:])


@pytest.mark.parametrize("placement", PLACEMENTS)
def test_multi_camera_gather_forward_backward(placement, np_rng):
    feats, ref, lidar2img, _, image_size = _camera_problem(np_rng)
    grad = torch.from_numpy(np_rng.normal(size=(2, 60, 5, 3, 8))).float()

    def call(x):
        fs, r, l2i, size, g = x
        leaves = [f.detach().requires_grad_() for f in fs]
        r = r.detach().requires_grad_()
        sampled, mask = ops.multi_camera_gather(leaves, r, l2i, MC_RANGE, size)
        grads = torch.autograd.grad(sampled, [*leaves, r], g)
        return (sampled.detach(), mask, *grads)

    got, expected = both(call, [feats, ref, lidar2img, image_size, grad], placement)
    names = ["sampled", "mask", "grad feats[0]", "grad feats[1]", "grad feats[2]", "grad reference_points"]
    assert_close_scaled(got[:2], expected[:2], 1e-5, 4e-6, names[:2])
    assert_close_scaled(got[2:], expected[2:], 1e-4, 1e-5, names[2:])


# ------------------------------------------------------------------------------- BEV
BEV_NAMES = ("value", "reference_xy", "offsets", "query", "w1", "b1", "w2", "b2")


@pytest.mark.parametrize("placement", PLACEMENTS)
@pytest.mark.parametrize("layout", ["contiguous", "channels_last"])
def test_bev_deformable_attention_forward_backward(layout, placement, gen):
    from helpers import bev_attention_inputs as make_inputs

    shape = (2, 40, 64, 4, 12, 10, 4, 32, 1.5)  # B, Nq, E, heads, H, W, P, hidden, temperature
    inputs = make_inputs(shape, "edges", 1.0, dtype=torch.float32, generator=gen)
    if layout == "channels_last":
        inputs[0] = inputs[0].contiguous(memory_format=torch.channels_last)
    grads = [torch.randn(2, 40, 64, generator=gen) for _ in range(2)]

    def call(x):
        leaves = [t.detach().requires_grad_() for t in x[:8]]
        centre, context = ops.bev_deformable_attention(*leaves, num_heads=4, offset_scale=1.5, temperature=1.5)
        got = torch.autograd.grad([centre, context], leaves, [x[8], x[9]])
        return (centre.detach(), context.detach(), *got)

    got, expected = both(call, [*inputs, *grads], placement)
    assert_close_scaled(got[:2], expected[:2], 2e-5, 2e-5, ["centre", "context"])
    assert_close_scaled(got[2:], expected[2:], 1e-4, 1e-4, [f"grad {n}" for n in BEV_NAMES])


@pytest.mark.parametrize("placement", PLACEMENTS)
@pytest.mark.parametrize("layout", ["contiguous", "channels_last"])
def test_bev_sample_forward_backward(layout, placement, gen):
    from helpers import bev_sample_inputs as make

    value, grid = make((2, 30, 64, 4, 9, 11, 3), dtype=torch.float32, gen=gen)
    if layout == "channels_last":
        value = value.contiguous(memory_format=torch.channels_last)
    upstream = torch.randn(2, 30, 4, 3, 16, generator=gen)

    def call(x):
        v, g, up = x
        v, g = v.detach().requires_grad_(), g.detach().requires_grad_()
        out = ops.bev_sample(v, g, 4)
        grads = torch.autograd.grad(out, (v, g), up)
        return (out.detach(), *grads)

    got, expected = both(call, [value, grid, upstream], placement)
    if layout == "channels_last":
        assert got[1].is_contiguous(memory_format=torch.channels_last)
    assert_close_scaled(got[:1], expected[:1], 1e-5, 1e-6, ["out"])
    assert_close_scaled(got[1:], expected[1:], 1e-4, 1e-5, ["grad value", "grad grid"])


# ------------------------------------------------------------------------------- the model
@pytest.mark.slow
@pytest.mark.parametrize("placement", PLACEMENTS)
def test_tiny_model_step_on_other_gpu(placement):
    """The tiny model's forward, loss and backward on cuda:D with cuda:C current: the same loss and
    gradients as on cuda:0, nothing allocated on cuda:C."""
    from livip3d.data.scenes import clip, make_scene, tiny_config
    from livip3d.models import build_model, clip_loss

    data, current = placement
    frames = clip(make_scene(tiny_config(), seed=3), 0, 2).frames
    torch.manual_seed(0)
    cpu_model = build_model("tiny", num_queries=12).train()

    def step(device):
        model = build_model("tiny", num_queries=12).to(device).train()
        model.load_state_dict(cpu_model.state_dict())
        on_device = [f.to(device) for f in frames]
        loss = clip_loss(model(on_device), on_device, model.pc_range)["total"]
        loss.backward()
        return loss.detach(), {n: p.grad for n, p in model.named_parameters() if p.grad is not None}

    with torch.cuda.device(0):
        expected_loss, expected_grads = step(torch.device("cuda", 0))
    base = _quiet_base(current)
    with torch.cuda.device(current):
        loss, grads = step(torch.device("cuda", data))
        assert torch.cuda.current_device() == current
    torch.cuda.synchronize(data)
    assert torch.cuda.max_memory_allocated(current) == base, f"the step allocated on cuda:{current}"
    assert loss.device == torch.device("cuda", data) and torch.isfinite(loss)
    torch.testing.assert_close(loss.cpu(), expected_loss.cpu(), rtol=1e-4, atol=1e-5)
    assert grads.keys() == expected_grads.keys()
    for name, grad in grads.items():
        assert grad.device == torch.device("cuda", data), name
        e = expected_grads[name].cpu()
        torch.testing.assert_close(grad.cpu(), e, rtol=1e-3, atol=1e-4 * max(1.0, float(e.abs().max())), msg=name)


# ------------------------------------------------------------------------------- two GPUs in one call
def _mixed_cases():
    pts = _points(1, 200)
    vox, coors, num = ops.hard_voxelize(pts, VOXEL_SIZE, RANGE, 4, 100)
    rng = np.random.default_rng(0)
    feats, ref, lidar2img, logits, size = _camera_problem(rng)
    from helpers import bev_sample_inputs as make
    from helpers import bev_attention_inputs as make_inputs

    value, grid = make((1, 3, 8, 2, 5, 7, 3), dtype=torch.float32)
    bev = make_inputs((1, 3, 8, 2, 5, 7, 3, 4, 1.5), dtype=torch.float32)
    a, b = "cuda:0", "cuda:1"
    return {
        "hard_voxelize": lambda: ops.hard_voxelize([pts.to(a), pts.to(b)], VOXEL_SIZE, RANGE),
        "hard_voxelize_static": lambda: ops.hard_voxelize_static([pts.to(a), pts.to(b)], VOXEL_SIZE, RANGE),
        "pillar_features": lambda: ops.pillar_features(vox.to(a), num.to(b), coors.to(a), VOXEL_SIZE, RANGE),
        "pillar_scatter": lambda: ops.pillar_scatter(torch.randn(vox.shape[0], 4, device=a), coors.to(b), (64, 64)),
        "pillar_encode": lambda: ops.pillar_encode(pts.to(a), torch.randn(4, 10, device=b), torch.randn(4, device=a),
                                                   VOXEL_SIZE, RANGE),
        "multi_camera_sample": lambda: ops.multi_camera_sample(
            [f.to(a) for f in feats], ref.to(a), lidar2img.to(b), logits.to(a), MC_RANGE, size.to(a)),
        "multi_camera_gather": lambda: ops.multi_camera_gather(
            [feats[0].to(a), feats[1].to(b), feats[2].to(a)], ref.to(a), lidar2img.to(a), MC_RANGE, size.to(a)),
        "bev_deformable_attention": lambda: ops.bev_deformable_attention(
            *[t.to(a) for t in bev[:3]], bev[3].to(b), *[t.to(a) for t in bev[4:]], num_heads=2),
        "bev_sample": lambda: ops.bev_sample(value.to(a), grid.to(b), 2),
    }


@pytest.mark.parametrize("op", ["hard_voxelize", "hard_voxelize_static", "pillar_features", "pillar_scatter",
                                "pillar_encode", "multi_camera_sample", "multi_camera_gather",
                                "bev_deformable_attention", "bev_sample"])
def test_tensors_on_two_gpus_refused(op):
    with pytest.raises(ValueError, match=r"cuda:[01]"):
        _mixed_cases()[op]()
    torch.cuda.synchronize(0)
    torch.cuda.synchronize(1)
