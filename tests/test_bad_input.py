"""Bad and edge-case input: arguments of the wrong type (TypeError naming them), sizes just past
the documented limits (a ValueError naming the limit, never a wrapped integer or std::bad_alloc),
meta tensors among real ones, the model's image checks, the reference's NaN grid point, and a
randomized sweep putting NaN / +-inf into every floating input of every op (fused and reference
agree on where the NaNs are) plus empty inputs."""
from __future__ import annotations

import dataclasses
import subprocess
import sys
import textwrap
from pathlib import Path

import numpy as np
import pytest
import torch

from helpers import (
    CAMERA_RANGE,
    bev_attention_inputs as bev_inputs,
    devices,
    random_camera_problem as random_problem,
    reference_gather,
    stable_seed,
)
from livip3d import ops, reference
from livip3d.reference.bev_deformable import bev_deformable_attention as reference_bev_attention
from livip3d.reference.multi_camera import multi_camera_sample as reference_multi_camera

ROOT = Path(__file__).resolve().parents[1]
SIZE = (0.25, 0.25, 2.0)
RANGE = (-2.0, -2.0, -1.0, 2.0, 2.0, 1.0)  # 16 x 16 x 1
NAN, INF = float("nan"), float("inf")


def _points(n=20, channels=4, seed=0):
    gen = torch.Generator().manual_seed(seed)
    p = torch.rand(n, channels, generator=gen) * 4 - 2
    p[:, 2] = torch.rand(n, generator=gen) * 2 - 1
    return p


# ---------------------------------------------------------------------------------------- types
VOXELIZERS = [ops.hard_voxelize, ops.hard_voxelize_static]


@pytest.mark.parametrize("fn", VOXELIZERS)
@pytest.mark.parametrize("name, value", [("max_points", 2.7), ("max_points", "5"), ("max_points", 5.0),
                                         ("max_points", True), ("max_voxels", 10.5), ("max_voxels", "10"),
                                         ("max_voxels", None)])
def test_voxelize_integer_arguments_are_not_coerced(fn, name, value):
    kwargs = dict(max_points=4, max_voxels=10)
    kwargs[name] = value
    with pytest.raises(TypeError, match=name):
        fn(_points(), SIZE, RANGE, **kwargs)


@pytest.mark.parametrize("fn", VOXELIZERS)
def test_voxelize_integer_like_arguments_are_accepted(fn):
    expected = fn(_points(), SIZE, RANGE, max_points=4, max_voxels=10)
    for mp, mv in ((np.int64(4), np.int32(10)), (torch.tensor(4), torch.tensor(10))):
        for a, b in zip(fn(_points(), SIZE, RANGE, max_points=mp, max_voxels=mv), expected):
            assert torch.equal(a, b)


@pytest.mark.parametrize("name, value", [("max_points", 2.7), ("max_points", "5"), ("max_voxels", 20.5)])
def test_pillar_encode_integer_arguments(name, value):
    kwargs = dict(max_points=4, max_voxels=20)
    kwargs[name] = value
    weight, bias = torch.randn(3, 4 + 5), torch.randn(3)
    pillar_range = (-2.0, -2.0, -1.0, 2.0, 2.0, 1.0)
    with pytest.raises(TypeError, match=name):
        ops.pillar_encode(_points(), weight, bias, SIZE, pillar_range, **kwargs)


@pytest.mark.parametrize("name, value", [("voxel_size", (0.25, "0.25", 2.0)), ("voxel_size", "0.25"),
                                         ("voxel_size", 0.25), ("point_cloud_range", (-2, -2, -1, 2, 2, None)),
                                         ("voxel_size", (0.25, True, 2.0))])
def test_voxelize_float_lists_are_not_parsed(name, value):
    kwargs = dict(voxel_size=SIZE, point_cloud_range=RANGE)
    kwargs[name] = value
    with pytest.raises(TypeError, match=name):
        ops.hard_voxelize(_points(), max_points=4, max_voxels=10, **kwargs)


def _scatter_inputs():
    features = torch.randn(3, 2)
    coors = torch.tensor([[0, 0, 1, 1], [0, 0, 2, 3], [1, 0, 0, 0]], dtype=torch.int32)
    return features, coors


@pytest.mark.parametrize("grid_size, batch_size, name", [((8.5, 8.9), 2, "grid_size"), ((8, 8.0), 2, "grid_size"),
                                                         (("8", 8), 2, "grid_size"), ("88", 2, "grid_size"),
                                                         ((8, 8), 2.0, "batch_size"), ((8, 8), "2", "batch_size")])
def test_pillar_scatter_integer_arguments(grid_size, batch_size, name):
    features, coors = _scatter_inputs()
    with pytest.raises(TypeError, match=name):
        ops.pillar_scatter(features, coors, grid_size, batch_size)
    with pytest.raises(ValueError, match="grid_size"):
        ops.pillar_scatter(features, coors, (8, 8, 8), 2)
    canvas = ops.pillar_scatter(features, coors, (np.int64(8), torch.tensor(8)), np.int32(2))
    assert torch.equal(canvas, ops.pillar_scatter(features, coors, (8, 8), 2))


def test_bev_integer_and_real_arguments():
    value, grid = torch.randn(1, 4, 3, 3), torch.rand(1, 2, 2, 3, 2) * 2 - 1
    for bad in (2.5, "2", 2.0, None):
        with pytest.raises(TypeError, match="num_heads"):
            ops.bev_sample(value, grid, bad)
    assert torch.equal(ops.bev_sample(value, grid, np.int64(2)), ops.bev_sample(value, grid, 2))
    inputs = bev_inputs((1, 2, 8, 2, 4, 4, 3, 5, 1.5))
    with pytest.raises(TypeError, match="num_heads"):
        ops.bev_deformable_attention(*inputs, num_heads=2.5)
    for name in ("offset_scale", "temperature"):
        for bad in ("1.5", None, True):
            with pytest.raises(TypeError, match=name):
                ops.bev_deformable_attention(*inputs, num_heads=2, **{name: bad})
    a = ops.bev_deformable_attention(*inputs, num_heads=2, offset_scale=np.float32(1.5), temperature=torch.tensor(2.0))
    b = ops.bev_deformable_attention(*inputs, num_heads=2, offset_scale=1.5, temperature=2.0)
    assert all(torch.equal(x, y) for x, y in zip(a, b))


def test_dtype_errors_use_torch_names():
    with pytest.raises(TypeError, match=r"got torch\.int64"):
        torch.ops.livip3d.hard_voxelize(torch.zeros(4, 4, dtype=torch.int64), [], list(SIZE), list(RANGE), 4, 10)
    features, coors = _scatter_inputs()
    with pytest.raises(TypeError, match=r"coors must be int32, got torch\.int64"):
        torch.ops.livip3d.pillar_scatter(features, coors.long(), 8, 8, 2)
    with pytest.raises(TypeError, match=r"grid is torch\.float64 but value is torch\.float32"):
        torch.ops.livip3d.bev_sample(torch.randn(1, 4, 3, 3), torch.zeros(1, 2, 2, 3, 2, dtype=torch.float64), 2)
    inputs = list(bev_inputs((1, 2, 8, 2, 4, 4, 3, 5, 1.5), dtype=torch.float32))
    inputs[3] = inputs[3].double()
    with pytest.raises(TypeError, match=r"query is torch\.float64 but value is torch\.float32"):
        torch.ops.livip3d.bev_deformable_attention(*inputs, 2, 1.5, 1.5)
    feats = [torch.randn(1, 2, 3, 4, 5, dtype=torch.float64), torch.randn(1, 2, 3, 2, 2)]
    with pytest.raises(TypeError, match=r"torch\.float32 but mlvl_feats\[0\] has torch\.float64"):
        torch.ops.livip3d.multi_camera_gather(feats, torch.rand(1, 3, 3), torch.randn(1, 2, 4, 4), list(CAMERA_RANGE),
                                              torch.full((1, 2, 2), 8.0), 1e-5)


# ---------------------------------------------------------------------------------- size limits
def _moved(t: torch.Tensor, device: str) -> torch.Tensor:
    """t on device; a broadcast (stride-0) view stays one: only its one-element slice is copied."""
    if t.device.type == device:
        return t
    base = t[tuple(slice(0, 1) if stride == 0 else slice(None) for stride in t.stride())]
    return base.to(device).expand(t.shape)


def _op_and_fake(fn, *args, _device="cpu", **kwargs):
    """Runs fn on the tensors of args moved to _device, then on their meta copies (the fake
    kernels' checks)."""
    for device in (_device, "meta"):
        moved = [_moved(a, device) if isinstance(a, torch.Tensor) else
                 [_moved(t, device) for t in a] if isinstance(a, list) and a and isinstance(a[0], torch.Tensor) else a
                 for a in args]
        yield lambda moved=moved: fn(*moved, **kwargs)


@pytest.mark.parametrize("fn", VOXELIZERS)
@pytest.mark.parametrize("device", devices)
def test_grid_cell_count_past_int64_is_an_error(fn, device):
    side = 2.0 ** 22  # 2^66 cells: wrapped to 0 before
    points = torch.tensor([[0.5, 0.5, 0.5], [1.5, 0.5, 0.5]])
    for call in _op_and_fake(fn, points, (1.0, 1.0, 1.0), (0.0, 0.0, 0.0, side, side, side), max_points=4,
                             max_voxels=10):
        with pytest.raises(ValueError, match=r"cell count nx x ny x nz = 4194304 x 4194304 x 4194304 exceeds"):
            call()
    # 2^21 x 2^21 x 2^21 = 2^63 is one past int64; 2^20 per axis fits int64 but not the 32-bit keys
    for call in _op_and_fake(fn, points, (1.0, 1.0, 1.0), (0, 0, 0, 2.0 ** 21, 2.0 ** 21, 2.0 ** 21), max_points=4,
                             max_voxels=10):
        with pytest.raises(ValueError, match="cell count"):
            call()
    for call in _op_and_fake(fn, points, (1.0, 1.0, 1.0), (0, 0, 0, 2.0 ** 20, 2.0 ** 20, 2.0 ** 20), max_points=4,
                             max_voxels=10):
        with pytest.raises(ValueError, match=r"voxel keys"):
            call()


@pytest.mark.parametrize("device", devices)
def test_voxel_key_limit_just_past(device):
    # (2^31 - 2) x 1 x 1 cells: 2 clouds make 2^32 - 4 keys (fine), 3 clouds 3 * (2^31 - 2) (too many)
    cells = 2 ** 31 - 2
    rng = (0.0, 0.0, 0.0, float(cells), 1.0, 1.0)
    points = torch.tensor([[0.5, 0.5, 0.5], [float(cells) - 0.5, 0.5, 0.5]], dtype=torch.float64)
    on_device = points.to(device)
    voxels, coors, num = ops.hard_voxelize([on_device, on_device], (1.0, 1.0, 1.0), rng, max_points=2, max_voxels=4)
    assert coors.tolist() == [[0, 0, 0, 0], [0, 0, 0, cells - 1], [1, 0, 0, 0], [1, 0, 0, cells - 1]]
    for call in _op_and_fake(ops.hard_voxelize, [points] * 3, (1.0, 1.0, 1.0), rng, max_points=2, max_voxels=4,
                             _device=device):
        with pytest.raises(ValueError, match=r"times 3 samples exceeds the 2\^32 - 2"):
            call()


def test_axis_of_2_31_cells_is_reported_as_such():
    points = torch.zeros(1, 3)
    for extent, ok in ((2.0 ** 31 - 2, True), (2.0 ** 31 - 1, False), (2.0 ** 31, False), (2.0 ** 40, False)):
        rng = (0.0, 0.0, 0.0, extent, 1.0, 1.0)
        for call in _op_and_fake(ops.hard_voxelize, points, (1.0, 1.0, 1.0), rng, max_points=1, max_voxels=1):
            if ok:
                try:
                    call()
                except RuntimeError as error:  # the checks passed; meta tensors cannot give M
                    assert "data-dependent shape" in str(error)
            else:
                with pytest.raises(ValueError, match=r"the x axis of the grid has .* cells .* more than the "
                                                     r"2147483646 \(2\^31 - 2\) cells an axis may have"):
                    call()
    rng = (0.0, -1e308, 0.0, 1.0, 1e308, 1.0)  # the extent overflows to inf
    with pytest.raises(ValueError, match="the y axis of the grid has inf cells"):
        ops.hard_voxelize(points, (1.0, 1.0, 1.0), rng, max_points=1, max_voxels=1)


@pytest.mark.parametrize("fn", VOXELIZERS)
@pytest.mark.parametrize("device", devices)
def test_rows_past_2_31_are_an_error(fn, device):
    points = _points()
    # 4 clouds x 2^62 wrapped to 0 rows before
    for call in _op_and_fake(fn, [points] * 4, SIZE, RANGE, max_points=4, max_voxels=2 ** 62, _device=device):
        with pytest.raises(ValueError, match=r"B x max_voxels .* = 4 x 4611686018427387904 exceeds"):
            call()
    for call in _op_and_fake(fn, [points] * 2, SIZE, RANGE, max_points=4, max_voxels=2 ** 30, _device=device):
        with pytest.raises(ValueError, match=r"= 2 x 1073741824 exceeds the 2\^31 - 1 rows"):
            call()
    with pytest.raises(ValueError, match=r"2 x 4611686018427387904 exceeds"):
        fn([points] * 2, SIZE, RANGE, max_points=4, max_voxels=2 ** 62)


def test_largest_dynamic_max_voxels_works():
    points = _points()
    expected = ops.hard_voxelize(points, SIZE, RANGE, max_points=4, max_voxels=1000)
    got = ops.hard_voxelize(points, SIZE, RANGE, max_points=4, max_voxels=2 ** 31 - 1)
    assert all(torch.equal(a, b) for a, b in zip(got, expected))


@pytest.mark.parametrize("fn", VOXELIZERS)
@pytest.mark.parametrize("device", devices)
def test_max_points_past_int32_is_a_clear_error(fn, device):
    for value in (2 ** 31, 2 ** 40, 2 ** 63 - 1):
        for call in _op_and_fake(fn, _points(), SIZE, RANGE, max_points=value, max_voxels=10, _device=device):
            with pytest.raises(ValueError, match=r"max_points must be at most 2\^31 - 1 \(2147483647\), got " + str(value)):
                call()
    # max_points * C past int64 with a legal max_points (the static rows are allocated up front)
    wide = torch.zeros(1, 1).expand(1, 2 ** 40)
    for call in _op_and_fake(fn, wide, SIZE, RANGE, max_points=2 ** 31 - 1, max_voxels=2 ** 20, _device=device):
        with pytest.raises(ValueError, match=r"B x max_voxels x max_points x C"):
            call()


@pytest.mark.parametrize("fn", VOXELIZERS)
@pytest.mark.parametrize("device", devices)
def test_points_past_2_30_are_an_error(fn, device):
    many = torch.zeros(1, 3).expand(2 ** 30 + 1, 3)  # never copied: the check comes first
    for call in _op_and_fake(fn, many, SIZE, RANGE, max_points=1, max_voxels=1, _device=device):
        with pytest.raises(ValueError, match=r"points has 1073741825 rows, more than the 2\^30"):
            call()


def test_sample_sizes_cannot_wrap():
    empty = torch.zeros(0, 3)
    with pytest.raises(ValueError, match="sample_sizes add up to more than"):
        torch.ops.livip3d.hard_voxelize(empty, [2 ** 62] * 4, list(SIZE), list(RANGE), 4, 10)
    with pytest.raises(ValueError, match="sample_sizes add up to more than"):
        torch.ops.livip3d.hard_voxelize(torch.zeros(5, 3), [3, 2 ** 63 - 1, 2], list(SIZE), list(RANGE), 4, 10)


@pytest.mark.parametrize("device", devices)
def test_pillar_scatter_canvas_past_int64(device):
    features, coors = _scatter_inputs()
    for call in _op_and_fake(ops.pillar_scatter, features, coors, (2 ** 32, 2 ** 32), 2 ** 10, _device=device):
        with pytest.raises(ValueError, match=r"canvas cells batch_size x ny x nx = 1024 x 4294967296 x 4294967296"):
            call()
    for call in _op_and_fake(ops.pillar_scatter, features, coors, (2 ** 31 - 1, 2 ** 31 - 1), 2, _device=device):
        with pytest.raises(ValueError, match=r"canvas size batch_size x F x ny x nx = 2 x 2 x 2147483647 x 2147483647"):
            call()


@pytest.mark.parametrize("device", devices)
def test_bev_sample_output_past_int64(device):
    value = torch.zeros(1, 1, 1, 1).expand(1, 2 ** 33, 1, 1)
    grid = torch.zeros(1, 1, 1, 1, 2).expand(1, 2 ** 31, 1, 1, 2)
    for call in _op_and_fake(ops.bev_sample, value, grid, 1, _device=device):
        with pytest.raises(ValueError, match=r"B x Nq x num_heads x P x D = 1 x 2147483648 x 1 x 1 x 8589934592"):
            call()


# ------------------------------------------------------------------------------------- devices
def test_pillar_scatter_meta_among_real_tensors():
    features, coors = _scatter_inputs()
    for f, c in ((features, coors.to("meta")), (features.to("meta"), coors)):
        with pytest.raises(ValueError, match="must be on the device of pillar_features"):
            ops.pillar_scatter(f, c, (8, 8), 2)
    canvas = ops.pillar_scatter(features.to("meta"), coors.to("meta"), (8, 8), 2)
    assert canvas.device.type == "meta" and canvas.shape == (2, 2, 8, 8)
    # the CPU result is fully written (no uninitialized memory): every cell not scattered is zero
    canvas = ops.pillar_scatter(features, coors, (8, 8), 2)
    assert torch.equal(canvas, reference.pillar_scatter(features, coors, (8, 8), 2))


# --------------------------------------------------------------------------------------- model
@pytest.fixture(scope="module")
def tiny():
    from livip3d.data.scenes import clip, make_scene, tiny_config
    from livip3d.models import build_model
    torch.manual_seed(0)
    model = build_model("tiny", num_queries=6).eval()
    config = dataclasses.replace(tiny_config(), azimuth_steps=48, num_sweeps=2, image_size=(48, 80))
    return model, clip(make_scene(config, seed=0), 0, 1).frames[0]


def test_model_rejects_uint8_and_missing_images(tiny):
    model, frame = tiny
    with pytest.raises(TypeError, match=r"images must be a floating tensor in \[0, 1\], got torch.uint8 "
                                        r"\(divide 8-bit images by 255\)"):
        model([dataclasses.replace(frame, images=(frame.images * 255).to(torch.uint8))])
    with pytest.raises(TypeError, match=r"images must be a float tensor .* got NoneType"):
        model([dataclasses.replace(frame, images=None)])
    with pytest.raises(TypeError, match="images"):
        model([dataclasses.replace(frame, images=frame.images.long())])
    with torch.no_grad():  # without the camera branch, images are not read
        model([dataclasses.replace(frame, images=None)], modalities=("lidar",))


@pytest.mark.parametrize("bad", [NAN, INF, -INF])
def test_model_non_finite_image_is_a_missing_camera(tiny, bad):
    model, frame = tiny
    broken = frame.images.clone()
    broken[1, 0, 3, 4] = bad
    broken[4] = bad
    valid = torch.tensor([True, False, True, True, False, True])
    with torch.no_grad():
        got = model([dataclasses.replace(frame, images=broken, camera_valid=None)])[0]
        also = model([dataclasses.replace(frame, images=broken, camera_valid=torch.ones(6, dtype=torch.bool))])[0]
        marked = model([dataclasses.replace(frame, camera_valid=valid)])[0]
        clean = model([frame])[0]
    for key in ("boxes", "scores", "trajectories", "gates"):
        assert torch.isfinite(got[key]).all(), key
        assert torch.equal(got[key], marked[key]) and torch.equal(also[key], marked[key]), key
    assert not torch.equal(got["boxes"], clean["boxes"])


# ----------------------------------------------------------------------- reference NaN grid point
def test_reference_bev_sample_nan_grid_backward_does_not_crash():
    """torch's grid_sample CPU backward crashes on a NaN coordinate; the reference sanitizes it
    (run in a subprocess, so that a crash fails this test instead of the suite)."""
    script = textwrap.dedent("""
        import torch
        import livip3d
        from livip3d import ops
        from livip3d.reference.bev_deformable import bev_sample
        torch.manual_seed(0)
        value = torch.randn(1, 4, 3, 5, dtype=torch.float64)
        grid = (torch.rand(1, 6, 2, 3, 2, dtype=torch.float64) * 2.4 - 1.2)
        grid[0, 0, 0, 0, 0] = float("nan"); grid[0, 1, 1, 2, 1] = float("nan"); grid[0, 2, 0, 1] = float("nan")
        grid[0, 3, 1, 0, 0] = float("inf"); grid[0, 4, 0, 2, 1] = -float("inf")
        out = {}
        for name, fn in (("ref", bev_sample), ("fused", ops.bev_sample)):
            v, g = value.clone().requires_grad_(), grid.clone().requires_grad_()
            y = fn(v, g, 2)
            gv, gg = torch.autograd.grad((y * torch.linspace(-1, 1, y.numel(), dtype=y.dtype).reshape(y.shape)).sum(),
                                         [v, g])
            out[name] = (y.detach(), gv, gg)
        for a, b in zip(out["ref"], out["fused"]):
            torch.testing.assert_close(a, b, rtol=1e-12, atol=1e-12, equal_nan=True)
        assert torch.isfinite(out["ref"][0]).all()
        print("OK", float(out["ref"][2][0, 0, 0, 0, 0]))
    """)
    run = subprocess.run([sys.executable, "-c", script], cwd=ROOT, capture_output=True, text=True, timeout=300)
    assert run.returncode == 0, run.stderr[-3000:]
    assert run.stdout.split()[:2] == ["OK", "0.0"], run.stdout


# ------------------------------------------------------------------ non-finite sweep, every op
def _inject(t: torch.Tensor, rng: np.random.Generator, kind: str) -> torch.Tensor:
    """A copy of t with NaN / +inf / -inf ("mixed": all three) at about 10 % of its entries (>= 1)."""
    t = t.detach().clone()
    if t.numel() == 0:
        return t
    flat = t.reshape(-1)
    count = max(1, int(0.1 * flat.numel()))
    where = torch.from_numpy(rng.choice(flat.numel(), count, replace=False))
    values = {"nan": [NAN], "inf": [INF], "-inf": [-INF], "mixed": [NAN, INF, -INF]}[kind]
    flat[where] = torch.tensor([values[i % len(values)] for i in range(count)], dtype=t.dtype)
    return t


def _close(got, expected, what, rtol=1e-9, atol=1e-9):
    """Same NaN positions, same infinities, finite values close (scaled to their magnitude)."""
    for i, (a, e) in enumerate(zip(got, expected)):
        assert a.shape == e.shape, f"{what} [{i}]: shape {tuple(a.shape)} vs {tuple(e.shape)}"
        if not a.dtype.is_floating_point:
            assert torch.equal(a, e), f"{what} [{i}]"
            continue
        nan_a, nan_e = torch.isnan(a), torch.isnan(e)
        assert torch.equal(nan_a, nan_e), (f"{what} [{i}]: NaN at {torch.nonzero(nan_a & ~nan_e).tolist()[:5]} "
                                           f"(fused only), {torch.nonzero(nan_e & ~nan_a).tolist()[:5]} (reference only)")
        finite = torch.isfinite(e)
        scale = max(1.0, float(e[finite].abs().max())) if finite.any() else 1.0
        torch.testing.assert_close(a, e, rtol=rtol, atol=atol * scale, equal_nan=True, msg=lambda m: f"{what} [{i}]: {m}")


def _grads(fn, tensors, differentiable, grad_seed, kwargs):
    leaves = [t.detach().clone().requires_grad_(d) if isinstance(t, torch.Tensor) else
              [x.detach().clone().requires_grad_(d) for x in t] for t, d in zip(tensors, differentiable)]
    outputs = fn(*leaves, **kwargs)
    outputs = outputs if isinstance(outputs, tuple) else (outputs,)
    gen = torch.Generator().manual_seed(grad_seed)
    floating = [o for o in outputs if o.dtype.is_floating_point and o.requires_grad]
    flat_leaves = [x for t, d in zip(leaves, differentiable) if d for x in (t if isinstance(t, list) else [t])]
    if not floating or not flat_leaves:
        return [o.detach() for o in outputs], []
    loss = sum((o * torch.randn(o.shape, generator=gen, dtype=o.dtype)).sum() for o in floating)
    grads = torch.autograd.grad(loss, flat_leaves, allow_unused=True)
    return [o.detach() for o in outputs], [g if g is not None else torch.zeros_like(x) for g, x in zip(grads, flat_leaves)]


def _voxel_case(rng, dtype):
    n = int(rng.integers(1, 60))
    points = torch.from_numpy(rng.uniform(-2.5, 2.5, size=(n, 5))).to(dtype)
    points[:, 2] = torch.from_numpy(rng.uniform(-1.2, 1.2, size=n)).to(dtype)
    return dict(tensors=[points], names=["points"], differentiable=[False],
                fused=lambda p: ops.hard_voxelize(p, SIZE, RANGE, 3, 20),
                reference=lambda p: reference.hard_voxelize(p, SIZE, RANGE, 3, 20), kwargs={})


def _scatter_case(rng, dtype):
    m, f, batch = int(rng.integers(1, 20)), int(rng.integers(1, 5)), int(rng.integers(1, 3))
    coors = torch.from_numpy(np.stack([rng.integers(0, batch, m), np.zeros(m, int), rng.integers(0, 6, m),
                                       rng.integers(0, 7, m)], 1)).int()
    features = torch.from_numpy(rng.normal(size=(m, f))).to(dtype)
    return dict(tensors=[features], names=["pillar_features"], differentiable=[True],
                fused=lambda x: ops.pillar_scatter(x, coors.to(x.device), (6, 7), batch),
                reference=lambda x: reference.pillar_scatter(x, coors, (6, 7), batch), kwargs={})


def _pfn_case(rng, dtype):
    n = int(rng.integers(1, 60))
    points = torch.from_numpy(rng.uniform(-2.5, 2.5, size=(n, 4))).to(dtype)
    points[:, 2] = torch.from_numpy(rng.uniform(-1.2, 1.2, size=n)).to(dtype)
    voxels, coors, num_points = ops.hard_voxelize(points, SIZE, RANGE, 3, 20)
    weight = torch.from_numpy(rng.normal(size=(int(rng.integers(1, 5)), 9))).to(dtype)
    bias = torch.from_numpy(rng.normal(size=weight.shape[0])).to(dtype)
    return dict(tensors=[voxels, weight, bias], names=["voxels", "weight", "bias"], differentiable=[False] * 3,
                fused=lambda v, w, b: ops.pillar_pfn(v, num_points.to(v.device), coors.to(v.device), w, b, SIZE, RANGE),
                reference=lambda v, w, b: reference.pillar_pfn(v, num_points, coors, w, b, SIZE, RANGE), kwargs={})


def _camera_case(rng, dtype, gather):
    feats, ref, lidar2img, logits, image_size = random_problem(
        rng, batch=int(rng.integers(1, 3)), queries=int(rng.integers(1, 12)), cams=int(rng.integers(1, 4)),
        channels=int(rng.integers(1, 4)), level_sizes=[(5, 7), (2, 3)][:int(rng.integers(1, 3))],
        per_camera=bool(rng.integers(0, 2)), dtype=dtype)
    if gather:
        return dict(tensors=[feats, ref, lidar2img], names=["mlvl_feats", "reference_points", "lidar2img"],
                    differentiable=[True, True, False],
                    fused=lambda f, r, l: ops.multi_camera_gather(f, r, l, CAMERA_RANGE, _beside(image_size, l)),
                    reference=lambda f, r, l: reference_gather(f, r, l, CAMERA_RANGE, image_size), kwargs={})
    mode = ("softmax", "sigmoid")[int(rng.integers(0, 2))]
    return dict(tensors=[feats, ref, lidar2img, logits],
                names=["mlvl_feats", "reference_points", "lidar2img", "logits"],
                differentiable=[True, True, False, True],
                fused=lambda f, r, l, g: ops.multi_camera_sample(f, r, l, g, CAMERA_RANGE, _beside(image_size, l), mode),
                reference=lambda f, r, l, g: reference_multi_camera(f, r, l, g, CAMERA_RANGE, image_size, mode),
                kwargs={})


def _beside(image_size, tensor):
    """image_size (a per-camera tensor or an (H, W) pair) on the device of tensor: the op takes every
    tensor argument on one device, and _on moves only the case's listed tensors."""
    return image_size.to(tensor.device) if isinstance(image_size, torch.Tensor) else image_size


def _bev_sample_case(rng, dtype):
    heads = int(rng.integers(1, 3))
    value = torch.from_numpy(rng.normal(size=(1, 2 * heads, int(rng.integers(1, 5)), int(rng.integers(1, 5))))).to(dtype)
    grid = torch.from_numpy(rng.uniform(-1.3, 1.3, size=(1, int(rng.integers(1, 6)), heads, 3, 2))).to(dtype)
    return dict(tensors=[value, grid], names=["value", "grid"], differentiable=[True, True],
                fused=lambda v, g: ops.bev_sample(v, g, heads),
                reference=lambda v, g: reference.bev_sample(v, g, heads), kwargs={})


def _bev_attention_case(rng, dtype):
    gen = torch.Generator().manual_seed(int(rng.integers(0, 2 ** 31)))
    shape = (1, int(rng.integers(1, 5)), 4, 2, int(rng.integers(1, 5)), int(rng.integers(1, 5)),
             int(rng.integers(1, 4)), 3, 1.5)
    inputs = bev_inputs(shape, "any", 2.0, dtype=dtype, generator=gen)
    names = ["value", "reference_xy", "offsets", "query", "w1", "b1", "w2", "b2"]
    return dict(tensors=list(inputs), names=names, differentiable=[True] * 8,
                fused=lambda *t: ops.bev_deformable_attention(*t, num_heads=2),
                reference=lambda *t: reference_bev_attention(*t, num_heads=2), kwargs={})


SWEEP_OPS = {
    "hard_voxelize": _voxel_case,
    "pillar_scatter": _scatter_case,
    "pillar_pfn": _pfn_case,
    "multi_camera_sample": lambda rng, dtype: _camera_case(rng, dtype, gather=False),
    "multi_camera_gather": lambda rng, dtype: _camera_case(rng, dtype, gather=True),
    "bev_sample": _bev_sample_case,
    "bev_deformable_attention": _bev_attention_case,
}


def _on(device, fn):
    """fn run on copies of its tensor arguments on device, its outputs brought back to the CPU
    (autograd flows through both copies, so the CPU leaves get the device's gradients)."""
    if device == "cpu":
        return fn

    def moved(*tensors):
        args = [t.to(device) if isinstance(t, torch.Tensor) else [x.to(device) for x in t] for t in tensors]
        outputs = fn(*args)
        return tuple(o.cpu() for o in outputs) if isinstance(outputs, tuple) else outputs.cpu()
    return moved


@pytest.mark.parametrize("device", devices)
@pytest.mark.parametrize("kind", ["nan", "inf", "-inf", "mixed"])
@pytest.mark.parametrize("op", list(SWEEP_OPS))
def test_non_finite_sweep(op, kind, device):
    """The fused op on device against the reference on the CPU, NaN / +-inf in each floating input
    in turn: same NaN and infinity positions, forward and backward."""
    failures = []
    for trial in range(12):
        rng = np.random.default_rng(stable_seed(f"non-finite {op} {kind} {trial}"))
        dtype = (torch.float64, torch.float32)[trial % 2]
        case = SWEEP_OPS[op](rng, dtype)
        for index, name in enumerate(case["names"]):
            tensors = list(case["tensors"])
            if isinstance(tensors[index], list):
                level = int(rng.integers(0, len(tensors[index])))
                tensors[index] = [(_inject(t, rng, kind) if i == level else t) for i, t in enumerate(tensors[index])]
            else:
                tensors[index] = _inject(tensors[index], rng, kind)
            what = f"{op} {kind} in {name} (trial {trial}, {dtype})"
            tol = dict(rtol=1e-9, atol=1e-9) if dtype == torch.float64 else dict(rtol=1e-4, atol=1e-5)
            try:
                got = _grads(_on(device, case["fused"]), tensors, case["differentiable"], trial, case["kwargs"])
                expected = _grads(case["reference"], tensors, case["differentiable"], trial, case["kwargs"])
                _close(got[0], expected[0], what + " forward", **tol)
                _close(got[1], expected[1], what + " backward", **tol)
            except AssertionError as error:
                failures.append(str(error).splitlines()[0])
    assert not failures, f"{len(failures)} mismatches, e.g.\n" + "\n".join(failures[:8])


@pytest.mark.parametrize("device", devices)
@pytest.mark.parametrize("op", list(SWEEP_OPS))
def test_empty_inputs(op, device):
    """Zero points / pillars / queries: empty outputs of the reference's shapes, and a backward."""
    rng = np.random.default_rng(stable_seed(f"empty {op}"))
    case = SWEEP_OPS[op](rng, torch.float64)
    tensors = list(case["tensors"])
    if op == "hard_voxelize":
        tensors[0] = tensors[0][:0]
    elif op == "pillar_scatter":
        case = dict(case, fused=lambda x: ops.pillar_scatter(x, torch.zeros(0, 4, dtype=torch.int32, device=x.device),
                                                             (6, 7), 2),
                    reference=lambda x: reference.pillar_scatter(x, torch.zeros(0, 4, dtype=torch.int32), (6, 7), 2))
        tensors[0] = tensors[0][:0]
    elif op.startswith("multi_camera"):
        tensors[1] = tensors[1][:, :0]
        if op == "multi_camera_sample":
            tensors[3] = tensors[3][:, :0]
    elif op == "bev_sample":
        tensors[1] = tensors[1][:, :0]
    elif op == "pillar_pfn":  # no pillars
        empty = (torch.zeros(0, dtype=torch.int32), torch.zeros(0, 3, dtype=torch.int32))
        case = dict(case, fused=lambda v, w, b: ops.pillar_pfn(v, *(t.to(v.device) for t in empty), w, b, SIZE, RANGE),
                    reference=lambda v, w, b: reference.pillar_pfn(v, *empty, w, b, SIZE, RANGE))
        tensors[0] = tensors[0][:0]
    else:
        tensors[1], tensors[2], tensors[3] = tensors[1][:, :0], tensors[2][:, :0], tensors[3][:, :0]
    got = _grads(_on(device, case["fused"]), tensors, case["differentiable"], 0, case["kwargs"])
    expected = _grads(case["reference"], tensors, case["differentiable"], 0, case["kwargs"])
    _close(got[0], expected[0], f"{op} empty forward")
    _close(got[1], expected[1], f"{op} empty backward")
    assert any(t.numel() == 0 for t in got[0] + got[1])  # pillar_scatter: an all-zero canvas, empty gradient
