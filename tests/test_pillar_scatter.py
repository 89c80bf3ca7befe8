"""pillar_scatter (docs/design.md §5): pillar features into a dense BEV canvas and its gradient, fused
against the reference (bitwise: pure copies), CUDA against CPU, autograd and compile, checks."""
from __future__ import annotations

import numpy as np
import pytest
import torch

from helpers import FLOAT_DTYPES, assert_same, devices, stable_seed
from livip3d import ops, reference
from livip3d.data.synthetic import random_points


def random_coors(gen, m, batch_size, ny, nx, columns=4, unique=False, outside=0.0, nz=3):
    """(m, columns) int32 coors; `outside` is the share of rows pushed off the canvas."""
    if unique:
        assert m <= batch_size * ny * nx
        cell = torch.randperm(batch_size * ny * nx, generator=gen)[:m]
    else:
        cell = torch.randint(0, batch_size * ny * nx, (m,), generator=gen)
    b, y, x = cell // (ny * nx), cell // nx % ny, cell % nx
    z = torch.randint(0, nz, (m,), generator=gen)
    coors = torch.stack([b, z, y, x], 1)
    if outside:
        off = torch.rand(m, generator=gen) < outside
        column = torch.randint(0, 4, (m,), generator=gen)
        pick = torch.randint(0, 4, (m,), generator=gen)
        for r in torch.nonzero(off).flatten().tolist():
            c = [0, 2, 3][int(column[r]) % 3]
            value = -1 if pick[r] == 0 else {0: batch_size, 2: ny, 3: nx}[c] + int(pick[r]) - 1
            coors[r, c] = value
    if columns == 3:
        coors = coors[:, 1:]
    return coors.to(torch.int32)


def forward_backward(fn, features, coors, grid_size, batch_size, grad):
    f = features.detach().clone().requires_grad_(True)
    canvas = fn(f, coors, grid_size, batch_size)
    canvas.backward(grad)
    return canvas.detach(), f.grad


def check(features, coors, grid_size, batch_size, gen=None, context=""):
    """Fused forward and backward == reference, and cell_rows == the last row of each cell."""
    ny, nx = grid_size
    shape = (batch_size, features.shape[1], ny, nx)
    grad = torch.randn(shape, generator=gen, dtype=torch.float64).to(features.dtype).to(features.device)
    fused = forward_backward(ops.pillar_scatter, features, coors, grid_size, batch_size, grad)
    expected = forward_backward(reference.pillar_scatter, features, coors, grid_size, batch_size, grad)
    assert fused[0].shape == shape and fused[0].device == features.device
    assert_same(fused[0], expected[0], "canvas", context)
    assert_same(fused[1], expected[1], "grad", context)
    _, cell_rows = torch.ops.livip3d.pillar_scatter(features, coors, ny, nx, batch_size)
    assert_same(cell_rows.cpu(), expected_cell_rows(coors.cpu(), ny, nx, batch_size), "cell_rows", context)
    return fused


def expected_cell_rows(coors, ny, nx, batch_size):
    rows = torch.full((batch_size, ny, nx), -1, dtype=torch.int32)
    for r, row in enumerate(coors.tolist()):
        b = row[0] if len(row) == 4 else 0
        y, x = row[-2], row[-1]
        if 0 <= b < batch_size and 0 <= y < ny and 0 <= x < nx:
            rows[b, y, x] = r
    return rows


# ------------------------------------------------------------------------- exact semantics
def test_hand_computed():
    features = torch.tensor([[1.0, 2.0], [3.0, 4.0], [5.0, 6.0], [7.0, 8.0], [9.0, 10.0]], requires_grad=True)
    coors = torch.tensor([[1, 0, 0, 2], [0, 5, 1, 0], [1, 0, 0, 2], [-1, -1, -1, -1], [0, 0, 1, 3]], dtype=torch.int32)
    canvas = ops.pillar_scatter(features, coors, (2, 4), 2)
    expected = torch.zeros(2, 2, 2, 4)
    expected[1, :, 0, 2] = torch.tensor([5.0, 6.0])  # rows 0 and 2 share a cell: row 2 wins
    expected[0, :, 1, 0] = torch.tensor([3.0, 4.0])  # z is ignored
    expected[0, :, 1, 3] = torch.tensor([9.0, 10.0])
    assert_same(canvas.detach(), expected, "canvas")
    (canvas * torch.arange(32.0).view(2, 2, 2, 4)).sum().backward()
    grad = torch.zeros(5, 2)
    grad[2] = torch.tensor([18.0, 26.0])  # (b=1, f, y=0, x=2) -> 16 + 2 + 8 f
    grad[1] = torch.tensor([4.0, 12.0])
    grad[4] = torch.tensor([7.0, 15.0])
    assert_same(features.grad, grad, "grad: only the winner of a shared cell, none for padding")


@pytest.mark.parametrize("columns", [3, 4])
def test_later_row_wins(gen, columns):
    """Many rows in few cells: the last row of each cell wins, gradients go to winners only."""
    features = torch.randn(200, 5, generator=gen)
    coors = random_coors(gen, 200, 2, 3, 3, columns=columns)
    canvas, grad = check(features, coors, (3, 3), 2, gen)
    winners = expected_cell_rows(coors, 3, 3, 2)
    for b in range(2):
        for y in range(3):
            for x in range(3):
                r = int(winners[b, y, x])
                if r >= 0:
                    assert torch.equal(canvas[b, :, y, x], features[r])
                else:
                    assert bool((canvas[b, :, y, x] == 0).all())
    losers = torch.ones(200, dtype=torch.bool)
    losers[winners[winners >= 0].long()] = False
    assert int(losers.sum()) > 100
    assert bool((grad[losers] == 0).all()) and bool((grad[~losers] != 0).any())


# ------------------------------------------------------------------------ vs the reference
@pytest.mark.parametrize("columns", [3, 4])
@pytest.mark.parametrize("batch_size", [1, 3])
@pytest.mark.parametrize("dtype", [torch.float32, torch.float64])
def test_matches_reference(gen, columns, batch_size, dtype):
    for m, outside in [(50, 0.0), (500, 0.2), (3000, 0.05)]:
        features = torch.randn(m, 16, generator=gen, dtype=dtype)
        coors = random_coors(gen, m, batch_size, 20, 30, columns=columns, outside=outside)
        canvas, _ = check(features, coors, (20, 30), batch_size, gen, f"m={m}")
        if columns == 3 and batch_size > 1:
            assert bool((canvas[1:] == 0).all()), "3-column coors put every pillar in batch 0"


@pytest.mark.parametrize("dtype", [torch.float16, torch.bfloat16])
def test_half(gen, dtype):
    features = torch.randn(400, 8, generator=gen).to(dtype)
    coors = random_coors(gen, 400, 2, 16, 16, outside=0.1)
    check(features, coors, (16, 16), 2, gen)


def test_static_padding_rows(gen):
    """hard_voxelize_static's -1 rows are skipped."""
    point_cloud_range, voxel_size = (-3.0, -2.0, -1.0, 3.0, 2.0, 1.0), (0.25, 0.25, 2.0)
    clouds = [random_points(n, point_cloud_range, seed=n) for n in (200, 0, 500)]
    voxels, coors, num_points, num_voxels = ops.hard_voxelize_static(clouds, voxel_size, point_cloud_range, 4, 300)
    m = int(num_voxels.sum())
    assert m < 900 and bool((coors[m:] == -1).all())
    features = torch.randn(900, 6, generator=gen)
    canvas, grad = check(features, coors, (16, 24), 3, gen)
    assert bool((grad[m:] == 0).all()) and bool((grad[:m] != 0).all())
    assert_same(canvas, ops.pillar_scatter(features[:m], coors[:m], (16, 24), 3), "without the padding")


@pytest.mark.parametrize("device", devices)
@pytest.mark.parametrize("columns", [3, 4])
def test_empty(device, columns):
    features = torch.empty(0, 7, device=device, requires_grad=True)
    coors = torch.empty(0, columns, dtype=torch.int32, device=device)
    canvas = ops.pillar_scatter(features, coors, (5, 6), 2)
    assert canvas.shape == (2, 7, 5, 6) and canvas.device == features.device and bool((canvas == 0).all())
    canvas.sum().backward()
    assert features.grad.shape == (0, 7)
    check(features.detach(), coors, (5, 6), 2)


def test_out_of_canvas_rows_skipped(gen):
    coors = torch.tensor([[0, 0, 0, 6], [0, 0, 5, 0], [2, 0, 0, 0], [-1, 0, 0, 0], [0, 0, -1, 0], [0, 0, 0, -1],
                          [1, 0, 4, 5], [0, 0, 2**31 - 1, 0]], dtype=torch.int32)
    features = torch.randn(8, 3, generator=gen) + 5
    canvas, grad = check(features, coors, (5, 6), 2, gen)
    assert int((canvas != 0).sum()) == 3 and bool((grad[:6] == 0).all()) and bool((grad[6] != 0).all())


def test_non_contiguous(gen):
    features = torch.randn(5, 300, generator=gen).t()
    coors = torch.cat([random_coors(gen, 300, 2, 12, 12), torch.zeros(300, 2, dtype=torch.int32)], 1)[:, :4]
    assert not features.is_contiguous() and not coors.is_contiguous()
    canvas = ops.pillar_scatter(features, coors, (12, 12), 2)
    assert_same(canvas, ops.pillar_scatter(features.contiguous(), coors.contiguous(), (12, 12), 2), "canvas")
    # A non-contiguous upstream gradient (the loss reads a permuted canvas).
    f = features.detach().clone().requires_grad_(True)
    r = features.detach().clone().requires_grad_(True)
    weight = torch.randn(2, 12, 12, 5, generator=gen)
    (ops.pillar_scatter(f, coors, (12, 12), 2).permute(0, 2, 3, 1) * weight).sum().backward()
    (reference.pillar_scatter(r, coors, (12, 12), 2).permute(0, 2, 3, 1) * weight).sum().backward()
    assert_same(f.grad, r.grad, "grad")


def test_pipeline_gradient_reaches_features(gen):
    """Through pillar_features -> Linear -> max -> scatter, gradients match the reference chain."""
    point_cloud_range, voxel_size = (-4.0, -4.0, -1.0, 4.0, 4.0, 1.0), (0.5, 0.5, 2.0)
    clouds = [random_points(800, point_cloud_range, seed=1), random_points(300, point_cloud_range, seed=2)]
    voxels, coors, num_points = ops.hard_voxelize(clouds, voxel_size, point_cloud_range, 6, 100)
    features = ops.pillar_features(voxels, num_points, coors, voxel_size, point_cloud_range)
    weight = torch.randn(8, 10, generator=gen, dtype=torch.float32)
    grads = []
    for scatter in (ops.pillar_scatter, reference.pillar_scatter):
        w = weight.clone().requires_grad_(True)
        pillars = torch.relu(features @ w.t()).amax(1)
        (scatter(pillars, coors, (16, 16), 2) ** 2).sum().backward()
        grads.append(w.grad)
    assert_same(grads[0], grads[1], "weight grad")
    assert bool((grads[0] != 0).any())


# -------------------------------------------------------------------------------- autograd
def test_gradcheck(gen):
    features = torch.randn(12, 3, generator=gen, dtype=torch.float64, requires_grad=True)
    for columns, batch_size in ((3, 1), (4, 2)):
        coors = random_coors(gen, 12, batch_size, 4, 5, columns=columns, unique=True)
        assert torch.autograd.gradcheck(lambda f: ops.pillar_scatter(f, coors, (4, 5), batch_size), (features,))
    # With padding rows (no gradient) too.
    coors[::3] = -1
    assert torch.autograd.gradcheck(lambda f: ops.pillar_scatter(f, coors, (4, 5), 2), (features,))


@pytest.mark.filterwarnings("ignore:.*an autograd kernel was not registered")
def test_gradgradcheck(gen):
    features = torch.randn(12, 3, generator=gen, dtype=torch.float64, requires_grad=True)
    coors = random_coors(gen, 12, 2, 4, 5, unique=True)
    assert torch.autograd.gradgradcheck(lambda f: ops.pillar_scatter(f, coors, (4, 5), 2), (features,))


@pytest.mark.parametrize("device", devices)
@pytest.mark.parametrize("columns", [3, 4])
def test_opcheck(device, columns, gen):
    features = torch.randn(40, 6, generator=gen).to(device).requires_grad_(True)
    coors = random_coors(gen, 40, 2, 5, 6, columns=columns, outside=0.2).to(device)
    torch.library.opcheck(torch.ops.livip3d.pillar_scatter, (features, coors, 5, 6, 2))
    torch.library.opcheck(torch.ops.livip3d.pillar_scatter, (features.detach(), coors, 5, 6, 2))
    _, cell_rows = torch.ops.livip3d.pillar_scatter(features.detach(), coors, 5, 6, 2)
    grad = torch.randn(2, 6, 5, 6, generator=gen).to(device)
    torch.library.opcheck(torch.ops.livip3d._pillar_scatter_backward, (grad, coors, cell_rows, 40))


@pytest.mark.slow  # the first torch.compile of a session pays inductor's start-up (~20 s on 2 cores)
@pytest.mark.parametrize("device", devices)
def test_compile_fullgraph(device, gen):
    torch._dynamo.reset()
    weight = torch.randn(2, 4, 6, 7, generator=gen).to(device)

    def loss(features, coors):
        canvas = ops.pillar_scatter(features * 2.0, coors, (6, 7), 2)
        return (canvas * weight).sum() + canvas.amax()

    compiled = torch.compile(loss, fullgraph=True)
    for m in (30, 30, 20):
        features = torch.randn(m, 4, generator=gen).to(device)
        coors = random_coors(gen, m, 2, 6, 7, outside=0.1).to(device)
        f1, f2 = features.clone().requires_grad_(True), features.clone().requires_grad_(True)
        got, expected = compiled(f1, coors), loss(f2, coors)
        torch.testing.assert_close(got, expected, rtol=1e-5, atol=1e-5)
        got.backward()
        expected.backward()
        torch.testing.assert_close(f1.grad, f2.grad, rtol=1e-5, atol=1e-6)
        assert bool((f1.grad != 0).any())


# ----------------------------------------------------------------------------------- sweep
SWEEP_CHUNKS, SWEEP_CASES = 10, 100


def _sweep_case(chunk, i):
    gen = torch.Generator().manual_seed(stable_seed(f"pillar_scatter sweep {chunk} {i}"))
    rng = np.random.default_rng(stable_seed(f"pillar_scatter sweep rng {chunk} {i}"))
    dtype = (torch.float32, torch.float64)[int(rng.integers(0, 2))]
    m, f = int(rng.integers(0, 31)), int(rng.integers(1, 7))
    ny, nx, batch_size = int(rng.integers(1, 7)), int(rng.integers(1, 7)), int(rng.integers(1, 4))
    columns = int(rng.integers(3, 5))
    unique = rng.random() < 0.3 and m <= batch_size * ny * nx
    coors = random_coors(gen, m, batch_size, ny, nx, columns=columns, unique=unique,
                         outside=float(rng.choice([0.0, 0.1, 0.5])))
    features = (torch.randn(m, f, generator=gen, dtype=torch.float64) * float(rng.choice([1e-3, 1.0, 1e3]))).to(dtype)
    return features, coors, (ny, nx), batch_size, gen


@pytest.mark.parametrize("chunk", range(SWEEP_CHUNKS))
def test_random_sweep(chunk):
    for i in range(SWEEP_CASES):
        features, coors, grid_size, batch_size, gen = _sweep_case(chunk, i)
        context = f"case ({chunk}, {i}): M={features.shape[0]} F={features.shape[1]} {features.dtype} coors {coors.tolist()} grid {grid_size} B={batch_size}"
        check(features, coors, grid_size, batch_size, gen, context)


@pytest.mark.cuda
@pytest.mark.parametrize("chunk", range(SWEEP_CHUNKS))
def test_random_sweep_cuda(chunk):
    for i in range(SWEEP_CASES):
        features, coors, grid_size, batch_size, gen = _sweep_case(chunk, i)
        grad = torch.randn(batch_size, features.shape[1], *grid_size, generator=gen, dtype=torch.float64).to(features.dtype)
        cpu = forward_backward(ops.pillar_scatter, features, coors, grid_size, batch_size, grad)
        gpu = forward_backward(ops.pillar_scatter, features.cuda(), coors.cuda(), grid_size, batch_size, grad.cuda())
        context = f"case ({chunk}, {i})"
        assert_same(gpu[0], cpu[0], "canvas", context)
        assert_same(gpu[1], cpu[1], "grad", context)
        cell_rows = torch.ops.livip3d.pillar_scatter(features.cuda(), coors.cuda(), *grid_size, batch_size)[1]
        assert_same(cell_rows.cpu(), expected_cell_rows(coors, *grid_size, batch_size), "cell_rows", context)


# ------------------------------------------------------------------------------------ CUDA
@pytest.mark.cuda
@pytest.mark.parametrize("dtype", FLOAT_DTYPES)
@pytest.mark.parametrize("columns", [3, 4])
def test_cuda_matches_cpu(gen, dtype, columns):
    """Paper scale: 20000 pillars of 64 channels into 2 x 64 x 512 x 512, many shared cells."""
    for m, ny, nx in [(20000, 512, 512), (5000, 40, 40)]:
        features = torch.randn(m, 64, generator=gen).to(dtype)
        coors = random_coors(gen, m, 2, ny, nx, columns=columns, outside=0.05)
        grad = torch.randn(2, 64, ny, nx, generator=gen).to(dtype)
        cpu = forward_backward(ops.pillar_scatter, features, coors, (ny, nx), 2, grad)
        gpu = forward_backward(ops.pillar_scatter, features.cuda(), coors.cuda(), (ny, nx), 2, grad.cuda())
        assert gpu[0].is_cuda and gpu[1].is_cuda
        assert_same(gpu[0], cpu[0], "canvas", f"m={m}")
        assert_same(gpu[1], cpu[1], "grad", f"m={m}")
        gpu_rows = torch.ops.livip3d.pillar_scatter(features.cuda(), coors.cuda(), ny, nx, 2)[1]
        cpu_rows = torch.ops.livip3d.pillar_scatter(features, coors, ny, nx, 2)[1]
        assert_same(gpu_rows, cpu_rows, "cell_rows")


@pytest.mark.cuda
def test_cuda_repeatable_with_duplicates(gen):
    """The later row wins on the GPU too, every time (no atomics race)."""
    features = torch.randn(50000, 8, generator=gen).cuda()
    coors = random_coors(gen, 50000, 1, 20, 20).cuda()  # ~125 rows per cell
    expected = ops.pillar_scatter(features.cpu(), coors.cpu(), (20, 20), 1)
    for run in range(50):
        assert_same(ops.pillar_scatter(features, coors, (20, 20), 1), expected, "canvas", f"run {run}")


@pytest.mark.cuda
def test_cuda_non_contiguous_grad(gen):
    features = torch.randn(300, 5, generator=gen)
    coors = random_coors(gen, 300, 2, 12, 12)
    weight = torch.randn(2, 12, 12, 5, generator=gen)
    grads = []
    for device in ("cpu", "cuda"):
        f = features.to(device, copy=True).requires_grad_(True)  # a fresh leaf on each device
        (ops.pillar_scatter(f, coors.to(device), (12, 12), 2).permute(0, 2, 3, 1) * weight.to(device)).sum().backward()
        grads.append(f.grad)
    assert_same(grads[1], grads[0], "grad")


# ------------------------------------------------------------------------------- bad input
_F = torch.randn(10, 4)
_CO = random_coors(torch.Generator().manual_seed(0), 10, 2, 5, 5)

BAD_INPUTS = [
    ("features 1-D", lambda: ops.pillar_scatter(_F[:, 0], _CO, (5, 5), 2), ValueError, r"pillar_features must be a 2-D"),
    ("features 3-D", lambda: ops.pillar_scatter(_F[None], _CO, (5, 5), 2), ValueError, r"pillar_features must be a 2-D"),
    ("features integer", lambda: ops.pillar_scatter(_F.int(), _CO, (5, 5), 2), TypeError, r"pillar_features must have a floating"),
    ("coors 2 columns", lambda: ops.pillar_scatter(_F, _CO[:, 2:], (5, 5), 2), ValueError, r"coors must have shape"),
    ("coors 5 columns", lambda: ops.pillar_scatter(_F, torch.cat([_CO, _CO[:, :1]], 1), (5, 5), 2), ValueError, r"coors must have shape"),
    ("coors rows", lambda: ops.pillar_scatter(_F, _CO[:9], (5, 5), 2), ValueError, r"coors must have shape"),
    ("coors 1-D", lambda: ops.pillar_scatter(_F, _CO[:, 0], (5, 5), 2), ValueError, r"coors must have shape"),
    ("coors int64", lambda: ops.pillar_scatter(_F, _CO.long(), (5, 5), 2), TypeError, r"coors must be int32"),
    ("coors float", lambda: ops.pillar_scatter(_F, _CO.float(), (5, 5), 2), TypeError, r"coors must be int32"),
    ("grid_size 0", lambda: ops.pillar_scatter(_F, _CO, (0, 5), 2), ValueError, r"grid_size must be positive"),
    ("grid_size < 0", lambda: ops.pillar_scatter(_F, _CO, (5, -1), 2), ValueError, r"grid_size must be positive"),
    ("batch_size 0", lambda: ops.pillar_scatter(_F, _CO, (5, 5), 0), ValueError, r"batch_size must be at least 1"),
]


@pytest.mark.parametrize("call, error, match", [b[1:] for b in BAD_INPUTS], ids=[b[0] for b in BAD_INPUTS])
def test_bad_input(call, error, match):
    with pytest.raises(error, match=match):
        call()


@pytest.mark.parametrize("grid_size", [(5, 5, 1), (5,)])
def test_bad_grid_size_length(grid_size):
    with pytest.raises(ValueError, match=r"grid_size"):
        ops.pillar_scatter(_F, _CO, grid_size, 2)


def test_bad_backward_input():
    _, cell_rows = torch.ops.livip3d.pillar_scatter(_F, _CO, 5, 5, 2)
    grad = torch.randn(2, 4, 5, 5)
    with pytest.raises(ValueError, match=r"grad_canvas must be"):
        torch.ops.livip3d._pillar_scatter_backward(grad[0], _CO, cell_rows, 10)
    with pytest.raises(ValueError, match=r"cell_rows must be"):
        torch.ops.livip3d._pillar_scatter_backward(grad, _CO, cell_rows[:, :4], 10)
    with pytest.raises(TypeError, match=r"cell_rows must be int32"):
        torch.ops.livip3d._pillar_scatter_backward(grad, _CO, cell_rows.long(), 10)
    with pytest.raises(ValueError, match=r"coors must have shape"):
        torch.ops.livip3d._pillar_scatter_backward(grad, _CO, cell_rows, 11)


@pytest.mark.cuda
def test_bad_input_cuda_devices():
    with pytest.raises(ValueError, match=r"coors \(cpu\)"):
        ops.pillar_scatter(_F.cuda(), _CO, (5, 5), 2)
    with pytest.raises(ValueError, match=r"coors \(cuda"):
        ops.pillar_scatter(_F, _CO.cuda(), (5, 5), 2)
    with pytest.raises(TypeError, match=r"coors must be int32"):
        ops.pillar_scatter(_F.cuda(), _CO.cuda().long(), (5, 5), 2)
