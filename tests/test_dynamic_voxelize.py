"""dynamic_voxelize (docs/design.md §3.1): hand-worked cells, the fused op against the pure-torch
reference (bitwise, every dtype, boundaries, NaN / inf, empty and strided clouds), agreement with
hard_voxelize's coors for every point it keeps, return_inverse, opcheck, the argument checks (the
same messages as hard_voxelize's), CUDA against CPU, and the nn / compat modules with -1."""
from __future__ import annotations

import math
import re

import numpy as np
import pytest
import torch

from helpers import (
    FLOAT_DTYPES,
    PAPER_RANGE,
    PAPER_VOXEL_SIZE,
    assert_same,
    devices,
    random_cloud,
    random_grid,
    stable_seed,
)
from livip3d import nn as lnn
from livip3d import ops, reference
from livip3d.data.synthetic import random_points

SMALL_SIZE = (0.25, 0.25, 2.0)  # dyadic sizes: lo + k * size is exact in every dtype
SMALL_RANGE = (-2.0, -2.0, -1.0, 2.0, 2.0, 1.0)  # a 16 x 16 x 1 grid
NEG_INF = -math.inf


def check(points, voxel_size, point_cloud_range, context=""):
    """The fused op equals the reference bit for bit, also with return_inverse; returns coors."""
    coors = ops.dynamic_voxelize(points, voxel_size, point_cloud_range)
    expected = reference.dynamic_voxelize(points.cpu(), voxel_size, point_cloud_range)
    assert coors.device == points.device
    assert_same(coors, expected, "coors", context)
    got = ops.dynamic_voxelize(points, voxel_size, point_cloud_range, return_inverse=True)
    want = reference.dynamic_voxelize(points.cpu(), voxel_size, point_cloud_range, return_inverse=True)
    for a, b, name in zip(got, want, ("coors", "voxel_coors", "point_to_voxel")):
        assert_same(a, b, name, context)
    return coors


# ------------------------------------------------------------------------ hand-worked cells
@pytest.mark.parametrize("dtype", FLOAT_DTYPES)
def test_exact_boundaries_dyadic(dtype):
    """Where lo + k * size is exact in every dtype each cell is known: lo + k * size is cell k,
    hi is -1, nextafter(hi, -inf) the last cell, lo cell 0, nextafter(lo, -inf) -1; every axis."""
    lo, size, dims = SMALL_RANGE[:3], SMALL_SIZE, (16, 16, 1)
    base = [0.125, -0.375, 0.25]
    base_cell = [int(math.floor((base[d] - lo[d]) / size[d])) for d in range(3)]
    rows, expected = [], []
    for axis in range(3):
        hi = torch.tensor(SMALL_RANGE[axis + 3], dtype=dtype)
        low = torch.tensor(SMALL_RANGE[axis], dtype=dtype)
        values = [(lo[axis] + k * size[axis], k if k < dims[axis] else None) for k in range(dims[axis] + 1)]
        values += [(float(torch.nextafter(hi, torch.tensor(NEG_INF, dtype=dtype))), dims[axis] - 1),
                   (float(torch.nextafter(low, torch.tensor(NEG_INF, dtype=dtype))), None)]
        for value, cell_index in values:
            p = list(base)
            p[axis] = value
            rows.append(p)
            cell = list(base_cell)
            cell[axis] = cell_index
            expected.append([-1, -1, -1] if cell_index is None else cell[::-1])
    xyz = torch.tensor(rows, dtype=torch.float64)
    points = torch.cat([xyz, torch.rand(len(rows), 2, dtype=torch.float64)], 1).to(dtype)
    assert torch.equal(points[:, :3].double(), xyz), "the constructed coordinates must be exact in this dtype"
    coors = check(points, SMALL_SIZE, SMALL_RANGE)
    assert coors.tolist() == expected


@pytest.mark.parametrize("dtype", [torch.float32, torch.float64])
def test_floor_rounds_up_below_hi(dtype):
    """floor((p - lo) / size) of p = nextafter(hi, -inf) rounds up to the grid size here: the point
    is in the last cell (as in hard_voxelize), not -1 and not past the grid."""
    below = torch.nextafter(torch.tensor(2.0, dtype=dtype), torch.tensor(NEG_INF, dtype=dtype))
    assert torch.floor((below + 2.0) / torch.tensor(0.25, dtype=dtype)) == 16, "precondition: the rounding case"
    points = torch.zeros(3, 3, dtype=dtype)
    points[0, 0], points[1, 1], points[2, 0], points[2, 1] = below, below, below, below
    assert check(points, SMALL_SIZE, SMALL_RANGE).tolist() == [[0, 8, 15], [0, 15, 8], [0, 15, 15]]


@pytest.mark.parametrize("dtype", [torch.float32, torch.float64])
def test_boundaries_non_dyadic(dtype):
    """The paper grid (0.2 m cells, lo + k * size inexact): every boundary value and its two
    neighbours, fused == reference; hi is -1, nextafter(hi, -inf) the last cell."""
    k = torch.arange(0, 513, dtype=torch.float64)
    xs = (PAPER_RANGE[0] + k * PAPER_VOXEL_SIZE[0]).to(dtype)
    neighbours = [xs, torch.nextafter(xs, torch.full_like(xs, NEG_INF)), torch.nextafter(xs, torch.full_like(xs, math.inf))]
    x = torch.cat(neighbours)
    points = torch.stack([x, x.flip(0), torch.full_like(x, -1.0)], 1)
    check(points, PAPER_VOXEL_SIZE, PAPER_RANGE)
    hi = torch.tensor(PAPER_RANGE[3:], dtype=dtype)
    below_hi = torch.nextafter(hi, torch.tensor(NEG_INF, dtype=dtype))
    edge = torch.tensor([[below_hi[0], 10.1, 0.0], [10.1, below_hi[1], 0.0], [hi[0], 10.1, 0.0],
                         [-10.1, 20.1, hi[2]], [-10.1, 20.1, below_hi[2]]], dtype=dtype)
    assert check(edge, PAPER_VOXEL_SIZE, PAPER_RANGE).tolist() == [
        [0, 306, 511], [0, 511, 306], [-1, -1, -1], [-1, -1, -1], [0, 356, 205]]


@pytest.mark.parametrize("dtype", FLOAT_DTYPES)
def test_nan_inf_rows_are_minus_one(seed, dtype):
    points = random_points(300, SMALL_RANGE, num_features=5, outside_fraction=0.1, seed=seed, dtype=dtype)
    bad = torch.zeros(300, dtype=torch.bool)
    for i, value in enumerate([math.nan, math.inf, -math.inf] * 10):
        row, axis = 7 * i + 3, i % 3
        points[row, axis] = value
        bad[row] = True
    points[11:13, :3] = 0.1
    points[11, 3] = math.nan  # a NaN in a feature channel does not matter
    points[12, 4] = math.inf
    coors = check(points, SMALL_SIZE, SMALL_RANGE)
    assert bool((coors[bad] == -1).all())
    assert coors[11].tolist() == coors[12].tolist() == [0, 8, 8]
    # Outside the range or not: a row is -1 in all three columns or in none.
    assert bool(((coors == -1).all(1) | (coors >= 0).all(1)).all())


def test_reference_by_hand():
    """The reference on cells worked out by hand (metres -> (z, y, x)), float32 and float64."""
    voxel_size, pcr = (0.5, 1.0, 2.0), (-1.0, 0.0, -2.0, 1.0, 3.0, 2.0)  # 4 x 3 x 2 cells
    points = [[-1.0, 0.0, -2.0], [0.99, 2.99, 1.99], [0.2, 1.5, 0.0], [-0.3, 0.5, -0.5], [1.0, 1.0, 0.0],
              [0.0, -0.01, 0.0], [0.0, 1.0, 2.0], [math.nan, 1.0, 0.0]]
    expected = [[0, 0, 0], [1, 2, 3], [1, 1, 2], [0, 0, 1], [-1] * 3, [-1] * 3, [-1] * 3, [-1] * 3]
    for dtype in (torch.float32, torch.float64):
        p = torch.tensor(points, dtype=dtype)
        assert reference.dynamic_voxelize(p, voxel_size, pcr).tolist() == expected
        coors, voxel_coors, point_to_voxel = reference.dynamic_voxelize(p, voxel_size, pcr, return_inverse=True)
        assert voxel_coors.tolist() == [[0, 0, 0], [0, 0, 1], [1, 1, 2], [1, 2, 3]]
        assert point_to_voxel.tolist() == [0, 3, 2, 1, -1, -1, -1, -1]
        check(p, voxel_size, pcr)


# ---------------------------------------------------------------------------- random clouds
@pytest.mark.parametrize("device", devices)
@pytest.mark.parametrize("dtype", FLOAT_DTYPES)
def test_random_sweep(device, dtype, seed):
    """Many tiny random grids and clouds (boundaries, range ends, just below hi / lo, clusters,
    duplicates, NaN / inf): fused on `device` == reference on the CPU, bit for bit."""
    rng = np.random.default_rng(seed)
    for trial in range(40):
        voxel_size, pcr, _ = random_grid(rng)
        n = int(rng.integers(0, 300))
        points = random_cloud(rng, n, int(rng.integers(3, 6)), voxel_size, pcr, dtype)
        check(points.to(device), voxel_size, pcr, f"trial {trial}: {n} points, {voxel_size}, {pcr}")


@pytest.mark.parametrize("device", devices)
@pytest.mark.parametrize("dtype", FLOAT_DTYPES)
def test_synthetic_matches_reference(synthetic_cloud, device, dtype):
    points = synthetic_cloud.to(device=device, dtype=dtype)
    coors = check(points, PAPER_VOXEL_SIZE, PAPER_RANGE)
    assert coors.shape == (points.shape[0], 3) and coors.dtype == torch.int32
    assert 0.5 < float((coors[:, 0] >= 0).float().mean()) < 1.0  # most points inside, some out


# -------------------------------------------------------------------- against hard_voxelize
def _hard_cells(points, voxel_size, pcr, max_points, max_voxels):
    """{point index: (z, y, x) of its voxel} for the points hard_voxelize keeps (an id channel
    appended in float64 identifies them)."""
    ids = torch.arange(points.shape[0], dtype=torch.float64)[:, None]
    tagged = torch.cat([points.double(), ids], 1).to(points.dtype)
    assert torch.equal(tagged[:, -1].double(), ids[:, 0]), "ids must be exact in this dtype"
    voxels, coors, num_points = ops.hard_voxelize(tagged, voxel_size, pcr, max_points, max_voxels)
    cells = {}
    for r in range(voxels.shape[0]):
        for s in range(int(num_points[r])):
            cells[int(voxels[r, s, -1])] = coors[r].tolist()
    return cells


@pytest.mark.parametrize("dtype", FLOAT_DTYPES)
def test_agrees_with_hard_voxelize(seed, dtype):
    """Every point hard_voxelize keeps has its voxel's coors as its dynamic row; with caps no
    smaller than the cloud, it keeps exactly the points whose row is not -1, in as many voxels
    as there are distinct rows."""
    rng = np.random.default_rng(seed)
    for trial in range(25):
        voxel_size, pcr, _ = random_grid(rng)
        n = int(rng.integers(1, 250))
        points = random_cloud(rng, n, 3, voxel_size, pcr, dtype)
        coors = ops.dynamic_voxelize(points, voxel_size, pcr)
        for max_points, max_voxels, complete in ((int(rng.integers(1, 5)), int(rng.integers(1, 20)), False),
                                                 (n, n, True)):
            cells = _hard_cells(points, voxel_size, pcr, max_points, max_voxels)
            for i, cell in cells.items():
                assert coors[i].tolist() == cell, f"trial {trial}: point {i} {points[i].tolist()}"
            if complete:
                assert sorted(cells) == torch.nonzero(coors[:, 0] >= 0).squeeze(1).tolist()
                _, voxel_coors, _ = ops.dynamic_voxelize(points, voxel_size, pcr, return_inverse=True)
                assert len(voxel_coors) == len(ops.hard_voxelize(points, voxel_size, pcr, n, n)[0])


def test_agrees_with_hard_voxelize_synthetic(synthetic_cloud):
    points = synthetic_cloud[::7].contiguous()  # ids exact in float32
    coors = ops.dynamic_voxelize(points, PAPER_VOXEL_SIZE, PAPER_RANGE)
    cells = _hard_cells(points, PAPER_VOXEL_SIZE, PAPER_RANGE, 8, 4000)
    index = torch.tensor(sorted(cells))
    assert len(index) > 1000
    assert torch.equal(coors[index], torch.tensor([cells[i] for i in index.tolist()], dtype=torch.int32))


# ------------------------------------------------------------------------- against mmcv's formula
def _mmcv_formula(points: torch.Tensor, voxel_size, pcr) -> np.ndarray:
    """mmcv's CPU dynamic_voxelize on float32 points, written out in numpy: per axis
    c = floor((p - min) / size) in float32 (range and sizes rounded to float32, the grid size
    round((max - min) / size) in float32), the row -1 unless 0 <= c < grid size on every axis."""
    f32 = np.float32
    p = points[:, :3].numpy().astype(f32)
    lo, hi, size = (np.array(v, dtype=f32) for v in (pcr[:3], pcr[3:], voxel_size))
    dims = np.round((hi - lo) / size).astype(np.int64)
    with np.errstate(invalid="ignore", over="ignore"):
        c = np.floor(((p - lo) / size).astype(f32))
        ok = np.all((c >= 0) & (c < dims), axis=1)
    return np.where(ok[:, None], np.nan_to_num(c[:, ::-1], nan=-1, posinf=-1, neginf=-1), -1).astype(np.int32)


@pytest.mark.parametrize("grid", ["paper", "kitti_pillars", "random"])
def test_mmcv_formula_except_below_hi(grid, seed):
    """The cells of mmcv's formula (an independent oracle) for every point, except the points just
    below hi whose division rounds up to the grid size: mmcv drops them, livip3d puts them in the
    last cell (docs/design.md §3.1, §15)."""
    rng = np.random.default_rng(seed)
    if grid == "paper":
        voxel_size, pcr = PAPER_VOXEL_SIZE, PAPER_RANGE
    elif grid == "kitti_pillars":
        voxel_size, pcr = (0.16, 0.16, 4.0), (0.0, -39.68, -3.0, 69.12, 39.68, 1.0)
    else:
        voxel_size, pcr, _ = random_grid(rng)
    points = random_cloud(rng, 20000, 4, voxel_size, pcr, torch.float32)
    # Plus the float32 neighbours of every range end.
    ends = torch.tensor(pcr, dtype=torch.float32)
    near = torch.cat([ends, torch.nextafter(ends, torch.full_like(ends, NEG_INF)),
                      torch.nextafter(ends, torch.full_like(ends, math.inf))])
    inner = torch.tensor([(pcr[d] + pcr[d + 3]) / 2 for d in range(3)], dtype=torch.float32)
    extra = inner.repeat(3 * len(near), 1)
    for axis in range(3):
        extra[axis * len(near):(axis + 1) * len(near), axis] = near
    points = torch.cat([points, torch.cat([extra, torch.zeros(len(extra), 1)], 1)])
    got = ops.dynamic_voxelize(points, voxel_size, pcr).numpy()
    mmcv = _mmcv_formula(points, voxel_size, pcr)
    differ = np.flatnonzero((got != mmcv).any(axis=1))
    dims = torch.tensor([round((pcr[d + 3] - pcr[d]) / voxel_size[d]) for d in range(3)], dtype=torch.float32)
    lo, hi = torch.tensor(pcr[:3], dtype=torch.float32), torch.tensor(pcr[3:], dtype=torch.float32)
    size = torch.tensor(voxel_size, dtype=torch.float32)
    for i in differ:
        assert (mmcv[i] == -1).all(), f"point {points[i, :3].tolist()}: livip3d {got[i]}, mmcv {mmcv[i]}"
        p = points[i, :3]
        rounds_up = (p < hi) & (torch.floor((p - lo) / size) == dims)
        assert bool(rounds_up.any()), f"point {p.tolist()}: livip3d {got[i]}, mmcv drops it"
    if grid != "random":
        assert len(differ) >= 1  # the float just below the z end (3 m / 1 m) rounds up on these grids


# --------------------------------------------------------------------------- return_inverse
@pytest.mark.parametrize("device", devices)
def test_return_inverse(device, seed):
    rng = np.random.default_rng(seed)
    voxel_size, pcr, _ = random_grid(rng, max_cells=5)
    points = random_cloud(rng, 400, 4, voxel_size, pcr, torch.float32).to(device)
    coors, voxel_coors, point_to_voxel = ops.dynamic_voxelize(points, voxel_size, pcr, return_inverse=True)
    assert voxel_coors.dtype == torch.int32 and point_to_voxel.dtype == torch.int64
    assert voxel_coors.device == point_to_voxel.device == points.device
    assert torch.equal(coors, ops.dynamic_voxelize(points, voxel_size, pcr))
    kept = coors[:, 0] >= 0
    assert bool((point_to_voxel[~kept] == -1).all()) and bool((point_to_voxel[kept] >= 0).all())
    assert torch.equal(voxel_coors[point_to_voxel[kept]], coors[kept])
    # The order: torch.unique(coors, dim=0) without the -1 row (lexicographic z, y, x).
    unique = torch.unique(coors, dim=0)
    assert torch.equal(voxel_coors, unique[unique[:, 0] >= 0])
    assert int(torch.bincount(point_to_voxel[kept]).min()) >= 1  # every voxel holds a point


@pytest.mark.parametrize("device", devices)
@pytest.mark.parametrize("dtype", FLOAT_DTYPES)
def test_empty(device, dtype):
    points = torch.empty(0, 5, dtype=dtype, device=device)
    for fn in (ops.dynamic_voxelize, reference.dynamic_voxelize):
        coors = fn(points, SMALL_SIZE, SMALL_RANGE)
        assert coors.shape == (0, 3) and coors.dtype == torch.int32 and coors.device == points.device
        coors, voxel_coors, point_to_voxel = fn(points, SMALL_SIZE, SMALL_RANGE, return_inverse=True)
        assert coors.shape == (0, 3) and voxel_coors.shape == (0, 3) and point_to_voxel.shape == (0,)
        assert voxel_coors.dtype == torch.int32 and point_to_voxel.dtype == torch.int64
    # Nothing inside: every row -1, no voxels.
    outside = torch.full((4, 3), 9.0, dtype=dtype, device=device)
    coors, voxel_coors, point_to_voxel = ops.dynamic_voxelize(outside, SMALL_SIZE, SMALL_RANGE, return_inverse=True)
    assert coors.tolist() == [[-1] * 3] * 4 and voxel_coors.shape == (0, 3) and point_to_voxel.tolist() == [-1] * 4


# ----------------------------------------------------------------------------- layouts
@pytest.mark.parametrize("device", devices)
@pytest.mark.parametrize("layout", ["column_slice", "transposed", "row_stride", "expanded", "offset"])
def test_non_contiguous(device, layout, seed):
    rng = np.random.default_rng(seed)
    points = random_cloud(rng, 300, 6, SMALL_SIZE, SMALL_RANGE, torch.float32).to(device)
    view = {"column_slice": lambda: points[:, 1:],
            "transposed": lambda: points.t().contiguous().t(),
            "row_stride": lambda: points[::3],
            "expanded": lambda: points[5:6].expand(50, 6),
            "offset": lambda: points[7:, 2:5]}[layout]()
    assert not view.is_contiguous()
    expected = ops.dynamic_voxelize(view.contiguous(), SMALL_SIZE, SMALL_RANGE)
    assert_same(ops.dynamic_voxelize(view, SMALL_SIZE, SMALL_RANGE), expected, "coors", layout)
    check(view, SMALL_SIZE, SMALL_RANGE, layout)


# ---------------------------------------------------------------------- registration
@pytest.mark.parametrize("device", devices)
@pytest.mark.parametrize("dtype", [torch.float32, torch.float64])
def test_opcheck(device, dtype, seed):
    """Every opcheck test (the output shape does not depend on the data), with points that
    require grad (the autograd registration) and without."""
    points = random_points(300, SMALL_RANGE, num_features=4, outside_fraction=0.2, seed=seed, dtype=dtype)
    for requires_grad in (False, True):
        args = (points.to(device).requires_grad_(requires_grad), list(SMALL_SIZE), list(SMALL_RANGE))
        torch.library.opcheck(torch.ops.livip3d.dynamic_voxelize, args)


def test_not_differentiable():
    points = random_points(50, SMALL_RANGE, num_features=4, seed=1).requires_grad_(True)
    coors = ops.dynamic_voxelize(points, SMALL_SIZE, SMALL_RANGE)
    assert not coors.requires_grad and coors.grad_fn is None
    assert torch.equal(coors, ops.dynamic_voxelize(points.detach(), SMALL_SIZE, SMALL_RANGE))


def test_fake_kernel_shapes():
    meta = torch.empty(123, 5, device="meta", dtype=torch.bfloat16)
    coors = ops.dynamic_voxelize(meta, SMALL_SIZE, SMALL_RANGE)
    assert coors.shape == (123, 3) and coors.dtype == torch.int32 and coors.device.type == "meta"


@pytest.mark.slow  # the first torch.compile of a session pays inductor's start-up (~20 s on 2 cores)
def test_compile_fullgraph(seed):
    torch._dynamo.reset()

    def cells(points):
        coors = ops.dynamic_voxelize(points, SMALL_SIZE, SMALL_RANGE)
        return coors, (coors[:, 0] >= 0).sum()

    compiled = torch.compile(cells, fullgraph=True)
    for k in range(2):
        points = random_points(500 + 100 * k, SMALL_RANGE, num_features=5, outside_fraction=0.2, seed=seed + k)
        got, expected = compiled(points), cells(points)
        assert torch.equal(got[0], expected[0]) and torch.equal(got[1], expected[1])


# --------------------------------------------------------------------------- bad arguments
_P = random_points(40, SMALL_RANGE, num_features=5, seed=5)

# (id, points, voxel_size, point_cloud_range): calls hard_voxelize refuses for the points or the
# grid; dynamic_voxelize must raise the same error type with the same message.
SHARED_BAD = [
    ("points 1-D", _P[:, 0], SMALL_SIZE, SMALL_RANGE),
    ("points 3-D", _P[None], SMALL_SIZE, SMALL_RANGE),
    ("points 2 channels", _P[:, :2], SMALL_SIZE, SMALL_RANGE),
    ("integer points", _P.int(), SMALL_SIZE, SMALL_RANGE),
    ("bool points", _P > 0, SMALL_SIZE, SMALL_RANGE),
    ("range lo == hi", _P, SMALL_SIZE, (-2.0, 2.0, -1.0, 2.0, 2.0, 1.0)),
    ("range lo > hi", _P, SMALL_SIZE, (3.0, -2.0, -1.0, 2.0, 2.0, 1.0)),
    ("range NaN", _P, SMALL_SIZE, (-2.0, -2.0, -1.0, 2.0, 2.0, math.nan)),
    ("range inf", _P, SMALL_SIZE, (-math.inf, -2.0, -1.0, 2.0, 2.0, 1.0)),
    ("voxel size 0", _P, (0.0, 0.25, 2.0), SMALL_RANGE),
    ("voxel size < 0", _P, (0.25, -0.25, 2.0), SMALL_RANGE),
    ("voxel size NaN", _P, (0.25, 0.25, math.nan), SMALL_RANGE),
    ("voxel size inf", _P, (math.inf, 0.25, 2.0), SMALL_RANGE),
    ("extent not a multiple", _P, (0.3, 0.25, 2.0), SMALL_RANGE),
    ("near multiple", _P, (0.2002, 0.2, 8.0), PAPER_RANGE),
    ("voxel larger than range", _P, (0.25, 0.25, 3.0), SMALL_RANGE),
    ("2 voxel sizes", _P, (0.25, 0.25), SMALL_RANGE),
    ("4 voxel sizes", _P, (0.25, 0.25, 2.0, 1.0), SMALL_RANGE),
    ("5 range values", _P, SMALL_SIZE, SMALL_RANGE[:5]),
    ("7 range values", _P, SMALL_SIZE, SMALL_RANGE + (1.0,)),
    ("voxel size string", _P, "0.25", SMALL_RANGE),
    ("axis of 2^31 - 1 cells", torch.zeros(1, 3), (1.0, 1.0, 1.0), (0.0, 0.0, 0.0, 2.0 ** 31 - 1, 1.0, 1.0)),
    ("axis extent overflows", torch.zeros(1, 3), (1.0, 1.0, 1.0), (0.0, -1e308, 0.0, 1.0, 1e308, 1.0)),
    ("cells past int64", torch.zeros(1, 3), (1.0, 1.0, 1.0), (0.0, 0.0, 0.0, 2.0 ** 22, 2.0 ** 22, 2.0 ** 22)),
]


def _error(call):
    try:
        call()
    except Exception as error:  # noqa: BLE001 - the type is what is compared
        return type(error), str(error).splitlines()[0]
    raise AssertionError("no error raised")


@pytest.mark.parametrize("device", ["cpu", "meta"] + devices[1:])
@pytest.mark.parametrize("points, voxel_size, pcr", [c[1:] for c in SHARED_BAD], ids=[c[0] for c in SHARED_BAD])
def test_bad_input_same_as_hard_voxelize(points, voxel_size, pcr, device):
    """The wrapper (and on "meta" the fake kernel) raises hard_voxelize's error, type and message,
    for the same bad points or grid (ValueError / TypeError, docs/design.md §11)."""
    points = points.to(device)
    hard = _error(lambda: ops.hard_voxelize(points, voxel_size, pcr, 4, 10))
    dynamic = _error(lambda: ops.dynamic_voxelize(points, voxel_size, pcr))
    assert hard[0] in (ValueError, TypeError)
    assert dynamic == hard


def _wording(error):
    """An error's type and its message up to the first number: Python (the fake kernel) and C++
    format numbers differently ("0.0" / "0")."""
    return error[0], re.split(r"[\d(]", error[1])[0]


@pytest.mark.parametrize("device", devices)
def test_bad_input_cpp_same_as_hard_voxelize(device):
    """The C++ checks themselves (past the wrapper's list conversion): hard_voxelize's messages;
    and the fake kernel's (meta tensors) have the same type and wording."""
    for name, points, voxel_size, pcr in SHARED_BAD:
        if isinstance(voxel_size, str):
            continue
        args = (list(voxel_size), list(pcr))
        hard = _error(lambda: torch.ops.livip3d.hard_voxelize(points.to(device), [], *args, 4, 10))
        dynamic = _error(lambda: torch.ops.livip3d.dynamic_voxelize(points.to(device), *args))
        assert dynamic == hard, name
        fake = _error(lambda: torch.ops.livip3d.dynamic_voxelize(points.to("meta"), *args))
        assert _wording(fake) == _wording(dynamic), name


@pytest.mark.parametrize("device", ["cpu", "meta"] + devices[1:])
def test_points_past_2_30_are_an_error(device):
    many = torch.zeros(1, 3, device=device).expand(2 ** 30 + 1, 3)  # never read: the check comes first
    with pytest.raises(ValueError, match=r"points has 1073741825 rows, more than the 2\^30 \(1073741824\) "
                                         r"dynamic_voxelize supports"):
        ops.dynamic_voxelize(many, SMALL_SIZE, SMALL_RANGE)


@pytest.mark.parametrize("device", devices)
def test_grids_past_the_voxel_keys_are_fine(device):
    """hard_voxelize's limit of 2^32 - 2 cells (its GPU's 32-bit voxel keys) does not apply: a
    2^20 x 2^20 x 2^20 grid, or an axis of 2^31 - 2 cells, works."""
    side = 2.0 ** 20
    points = torch.tensor([[0.5, 0.5, 0.5], [side - 0.5, 3.5, side - 0.5], [side, 0.0, 0.0]],
                          dtype=torch.float64, device=device)
    with pytest.raises(ValueError, match="voxel keys"):
        ops.hard_voxelize(points, (1.0, 1.0, 1.0), (0, 0, 0, side, side, side), 4, 10)
    coors, voxel_coors, point_to_voxel = ops.dynamic_voxelize(points, (1.0, 1.0, 1.0), (0, 0, 0, side, side, side),
                                                              return_inverse=True)
    n = 2 ** 20 - 1
    assert coors.tolist() == [[0, 0, 0], [n, 3, n], [-1, -1, -1]]
    assert voxel_coors.tolist() == [[0, 0, 0], [n, 3, n]] and point_to_voxel.tolist() == [0, 1, -1]
    cells = 2 ** 31 - 2
    points = torch.tensor([[cells - 0.5, 0.5, 0.5]], dtype=torch.float64, device=device)
    assert ops.dynamic_voxelize(points, (1.0, 1.0, 1.0), (0, 0, 0, float(cells), 1, 1)).tolist() == [[0, 0, cells - 1]]


def test_a_list_of_clouds_is_refused():
    for fn in (ops.dynamic_voxelize, reference.dynamic_voxelize):
        with pytest.raises(TypeError, match=r"points must be one \(N, C\) tensor, got list"):
            fn([_P, _P], SMALL_SIZE, SMALL_RANGE)


def test_reference_raises_the_same_errors():
    """The reference's Python checks: the op's error type and wording (numbers are formatted by
    Python there, by C++ in the op: compared up to the first number)."""
    for name, points, voxel_size, pcr in SHARED_BAD:
        got = _error(lambda: reference.dynamic_voxelize(points, voxel_size, pcr))
        expected = _error(lambda: ops.dynamic_voxelize(points, voxel_size, pcr))
        assert _wording(got) == _wording(expected), name


# ----------------------------------------------------------------------------- CUDA
@pytest.mark.cuda
@pytest.mark.parametrize("dtype", FLOAT_DTYPES)
def test_cuda_matches_cpu(synthetic_cloud, dtype, seed):
    """The CUDA op equals the CPU op bit for bit (the same VoxelGrid::write_zyx), on the paper
    grid and on random boundary-heavy clouds."""
    points = synthetic_cloud.to(dtype)
    assert_same(ops.dynamic_voxelize(points.cuda(), PAPER_VOXEL_SIZE, PAPER_RANGE),
                ops.dynamic_voxelize(points, PAPER_VOXEL_SIZE, PAPER_RANGE), "coors", "synthetic")
    rng = np.random.default_rng(seed)
    for trial in range(20):
        voxel_size, pcr, _ = random_grid(rng)
        cloud = random_cloud(rng, int(rng.integers(1, 3000)), 4, voxel_size, pcr, dtype)
        assert_same(ops.dynamic_voxelize(cloud.cuda(), voxel_size, pcr), ops.dynamic_voxelize(cloud, voxel_size, pcr),
                    "coors", f"trial {trial}")


@pytest.mark.cuda
def test_cuda_graph_capture(seed):
    """No host synchronization: the op is captured in a CUDA graph and replays with new points."""
    static = random_points(2000, SMALL_RANGE, num_features=4, outside_fraction=0.2, seed=seed).cuda()
    ops.dynamic_voxelize(static, SMALL_SIZE, SMALL_RANGE)  # warm up outside the capture
    torch.cuda.synchronize()
    graph = torch.cuda.CUDAGraph()
    with torch.cuda.graph(graph):
        coors = ops.dynamic_voxelize(static, SMALL_SIZE, SMALL_RANGE)
    for k in range(3):
        fresh = random_points(2000, SMALL_RANGE, num_features=4, outside_fraction=0.2, seed=seed + 1 + k)
        static.copy_(fresh.cuda())
        graph.replay()
        assert_same(coors, ops.dynamic_voxelize(fresh, SMALL_SIZE, SMALL_RANGE), "coors", f"replay {k}")


@pytest.mark.cuda
def test_cuda_non_current_device():
    if torch.cuda.device_count() < 2:
        pytest.skip("needs two GPUs")
    points = random_points(500, SMALL_RANGE, num_features=4, outside_fraction=0.2, seed=3)
    with torch.cuda.device(0):
        got = ops.dynamic_voxelize(points.to("cuda:1"), SMALL_SIZE, SMALL_RANGE)
    assert got.device == torch.device("cuda:1")
    assert_same(got, ops.dynamic_voxelize(points, SMALL_SIZE, SMALL_RANGE), "coors", "cuda:1")


# --------------------------------------------------------------------------- modules
@pytest.mark.parametrize("backend", ["fused", "reference"])
def test_nn_voxelization_dynamic(synthetic_cloud, backend):
    points = synthetic_cloud[::5]
    expected = ops.dynamic_voxelize(points, PAPER_VOXEL_SIZE, PAPER_RANGE)
    for kwargs in (dict(max_num_points=-1), dict(max_num_points=-1, max_voxels=(100, 200)),
                   dict(max_num_points=5, max_voxels=-1), dict(max_num_points=-1, static=True)):
        module = lnn.Voxelization(PAPER_VOXEL_SIZE, PAPER_RANGE, backend=backend, **kwargs)
        for training in (True, False):
            assert_same(module.train(training)(points), expected, "coors", str(kwargs))
    # mmcv's per-mode test: only the mode whose max_voxels is -1 is dynamic.
    module = lnn.Voxelization(PAPER_VOXEL_SIZE, PAPER_RANGE, max_num_points=5, max_voxels=(300, -1), backend=backend)
    assert len(module.train()(points)) == 3
    assert_same(module.eval()(points), expected, "coors", "eval")
    with pytest.raises(TypeError, match="takes one"):
        lnn.Voxelization(PAPER_VOXEL_SIZE, PAPER_RANGE, max_num_points=-1)([points, points])
    for bad in (dict(max_num_points=-2), dict(max_num_points=0), dict(max_voxels=(-1, 0)), dict(max_voxels=-3)):
        with pytest.raises(ValueError):
            lnn.Voxelization(PAPER_VOXEL_SIZE, PAPER_RANGE, **bad)


def test_compat_voxelization_dynamic(synthetic_cloud):
    pytest.importorskip("mmengine")
    from livip3d.compat import mmdet3d as compat

    points = synthetic_cloud[::5]
    expected = ops.dynamic_voxelize(points, PAPER_VOXEL_SIZE, PAPER_RANGE)
    for args in ((-1,), (-1, -1), (20, -1), (-1, (16000, 40000))):
        layer = compat.Voxelization(list(PAPER_VOXEL_SIZE), list(PAPER_RANGE), *args)
        for training in (True, False):
            assert_same(layer.train(training)(points), expected, "coors", str(args))
    assert layer.grid_size.tolist() == [512, 512, 1] and layer.pcd_shape == [1, 512, 512]
    layer = compat.Voxelization(list(PAPER_VOXEL_SIZE), list(PAPER_RANGE), 20, (16000, -1))  # mmcv: per mode
    assert len(layer.train()(points)) == 3
    assert_same(layer.eval()(points), expected, "coors", "eval")
    with pytest.raises(ValueError, match="max_num_points"):
        compat.Voxelization(list(PAPER_VOXEL_SIZE), list(PAPER_RANGE), -2)
