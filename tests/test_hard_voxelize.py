"""hard_voxelize and hard_voxelize_static (docs/design.md §3): the fused ops against the pure-torch
reference, against an independent pure-Python first-come oracle, CUDA against CPU, and the
argument checks."""
from __future__ import annotations

import math

import numpy as np
import pytest
import torch

from helpers import (
    FLOAT_DTYPES,
    PAPER_RANGE,
    PAPER_VOXEL_SIZE,
    assert_same,
    assert_voxelization_equal,
    describe,
    devices,
    random_voxelize_case,
    stable_seed,
    to_device,
)
from livip3d import ops, reference
from livip3d.data.synthetic import random_points, synthetic_lidar
from livip3d.ops._common import grid_dims

SMALL_SIZE = (0.25, 0.25, 2.0)  # dyadic sizes: lo + k * size is exact in every dtype
SMALL_RANGE = (-2.0, -2.0, -1.0, 2.0, 2.0, 1.0)  # a 16 x 16 x 1 grid


def both(points, voxel_size, point_cloud_range, max_points=32, max_voxels=20000):
    """(fused, reference) outputs of one call."""
    args = (voxel_size, point_cloud_range, max_points, max_voxels)
    return ops.hard_voxelize(points, *args), reference.hard_voxelize(points, *args)


# ------------------------------------------------------------------ an independent oracle
def python_voxelize(points, voxel_size, point_cloud_range, max_points, max_voxels):
    """First-come hard voxelization as a plain loop over the points (docs/design.md §3), one cloud or a list.

    Cell indices come from numpy in the precision the kernels use (float64 for float64 points,
    float32 otherwise), so the result must match the ops bit for bit."""
    batched = not isinstance(points, torch.Tensor)
    clouds = list(points) if batched else [points]
    nx, ny, nz = grid_dims(list(map(float, voxel_size)), list(map(float, point_cloud_range)))
    dims = np.array([nx, ny, nz])
    channels = clouds[0].shape[1]
    dtype = clouds[0].dtype
    voxels, coors, counts = [], [], []
    for b, cloud in enumerate(clouds):
        acc_np = np.float64 if dtype == torch.float64 else np.float32
        xyz = cloud[:, :3].to(torch.float64 if dtype == torch.float64 else torch.float32).cpu().numpy()
        lo = np.array(point_cloud_range[:3], dtype=acc_np)
        hi = np.array(point_cloud_range[3:], dtype=acc_np)
        size = np.array(voxel_size, dtype=acc_np)
        with np.errstate(invalid="ignore"):
            inside = np.all((xyz >= lo) & (xyz < hi), axis=1)
            index = np.floor((xyz - lo) / size)
        index = np.minimum(np.where(inside[:, None], index, 0).astype(np.int64), dims - 1)
        table: dict[tuple, int] = {}
        slots: list[list[int]] = []
        keys: list[tuple] = []
        for i in np.flatnonzero(inside):
            key = (int(index[i, 2]), int(index[i, 1]), int(index[i, 0]))
            row = table.get(key)
            if row is None:
                if len(slots) >= max_voxels:
                    continue
                row = table[key] = len(slots)
                slots.append([])
                keys.append(key)
            if len(slots[row]) < max_points:
                slots[row].append(int(i))
        cpu = cloud.cpu()
        for key, members in zip(keys, slots):
            v = torch.zeros(max_points, channels, dtype=dtype)
            v[: len(members)] = cpu[members]
            voxels.append(v)
            coors.append(([b] if batched else []) + list(key))
            counts.append(len(members))
    columns = 4 if batched else 3
    return (torch.stack(voxels) if voxels else torch.zeros(0, max_points, channels, dtype=dtype),
            torch.tensor(coors, dtype=torch.int32).reshape(-1, columns),
            torch.tensor(counts, dtype=torch.int32))


def check_static(points, voxel_size, point_cloud_range, max_points, max_voxels, dynamic=None, context=""):
    """hard_voxelize_static: the first sum(num_voxels) rows are hard_voxelize's outputs, the rest
    is padding (zero voxels, num_points 0, coors -1), num_voxels counts each cloud's voxels."""
    args = (voxel_size, point_cloud_range, max_points, max_voxels)
    if dynamic is None:
        dynamic = ops.hard_voxelize(points, *args)
    voxels, coors, num_points, num_voxels = ops.hard_voxelize_static(points, *args)
    batched = not isinstance(points, torch.Tensor)
    clouds = len(points) if batched else 1
    first = points[0] if batched else points
    rows = clouds * max_voxels
    assert voxels.shape == (rows, max_points, first.shape[1]) and voxels.dtype == first.dtype, context
    assert coors.shape == (rows, 4 if batched else 3) and coors.dtype == torch.int32, context
    assert num_points.shape == (rows,) and num_points.dtype == torch.int32, context
    assert num_voxels.shape == (clouds,) and num_voxels.dtype == torch.int32, context
    for t in (voxels, coors, num_points, num_voxels):
        assert t.device == first.device, context
    m = dynamic[0].shape[0]
    assert int(num_voxels.sum()) == m, context
    if batched:
        per_cloud = torch.bincount(dynamic[1][:, 0].long().cpu(), minlength=clouds).to(torch.int32)
        assert_same(num_voxels.cpu(), per_cloud, "num_voxels", context)
    else:
        assert int(num_voxels[0]) == m, context
    assert_voxelization_equal((voxels[:m], coors[:m], num_points[:m]), dynamic, context)
    assert_same(voxels[m:], torch.zeros_like(voxels[m:]), "padding voxels", context)
    assert_same(coors[m:], torch.full_like(coors[m:], -1), "padding coors", context)
    assert_same(num_points[m:], torch.zeros_like(num_points[m:]), "padding num_points", context)


# ------------------------------------------------------------------------- synthetic cloud
@pytest.mark.parametrize("max_points, max_voxels", [(32, 20000), (32, 5000), (5, 20000), (5, 5000), (32, 10**6)])
def test_synthetic_matches_reference(synthetic_cloud, max_points, max_voxels):
    fused, ref = both(synthetic_cloud, PAPER_VOXEL_SIZE, PAPER_RANGE, max_points, max_voxels)
    assert_voxelization_equal(fused, ref, f"max_points={max_points} max_voxels={max_voxels}")
    voxels, coors, num_points = fused
    # The cases are the hard ones they claim to be.
    if max_voxels <= 20000:
        assert voxels.shape[0] == max_voxels, "the cloud should have more pillars than max_voxels"
    else:
        assert 20000 < voxels.shape[0] < max_voxels
    assert int(num_points.max()) == max_points and int(num_points.min()) >= 1
    assert bool((num_points < max_points).any())
    assert coors.shape[1] == 3 and bool((coors[:, 0] == 0).all())
    assert coors[:, 1].max() > 400 and coors[:, 2].max() > 400


def test_synthetic_defaults(synthetic_cloud):
    """Defaults are max_points 32 and max_voxels 20000."""
    default = ops.hard_voxelize(synthetic_cloud, PAPER_VOXEL_SIZE, PAPER_RANGE)
    explicit = ops.hard_voxelize(synthetic_cloud, PAPER_VOXEL_SIZE, PAPER_RANGE, 32, 20000)
    assert_voxelization_equal(default, explicit)
    assert default[0].shape == (20000, 32, 5)


def test_synthetic_first_come_oracle():
    """The reference itself against the plain-loop oracle on a real-looking (smaller) cloud."""
    cloud = synthetic_lidar(2, seed=3, azimuth_steps=200)
    for max_points, max_voxels in [(32, 20000), (3, 700)]:
        fused, ref = both(cloud, PAPER_VOXEL_SIZE, PAPER_RANGE, max_points, max_voxels)
        oracle = python_voxelize(cloud, PAPER_VOXEL_SIZE, PAPER_RANGE, max_points, max_voxels)
        assert_voxelization_equal(ref, oracle, "reference vs oracle")
        assert_voxelization_equal(fused, oracle, "fused vs oracle")


# ------------------------------------------------------------------------- random clouds
@pytest.mark.parametrize("dtype", [torch.float32, torch.float64])
def test_random_shuffled(seed, dtype):
    point_cloud_range = (-4.0, -3.0, -2.0, 4.0, 3.0, 2.0)
    voxel_size = (0.5, 0.5, 4.0)
    points = random_points(3000, point_cloud_range, num_features=4, outside_fraction=0.2, seed=seed, dtype=dtype)
    shuffled = points[torch.randperm(points.shape[0])]
    for cloud in (points, shuffled):
        fused, ref = both(cloud, voxel_size, point_cloud_range, 8, 150)
        assert_voxelization_equal(fused, ref)
        assert_voxelization_equal(fused, python_voxelize(cloud, voxel_size, point_cloud_range, 8, 150), "oracle")
    # First-come: the order really depends on the input order.
    a = ops.hard_voxelize(points, voxel_size, point_cloud_range, 8, 150)
    b = ops.hard_voxelize(shuffled, voxel_size, point_cloud_range, 8, 150)
    assert not torch.equal(a[1], b[1])


def test_first_come_invariants(seed):
    """Properties of first-come order checked directly on the output."""
    point_cloud_range, voxel_size = (0.0, 0.0, 0.0, 3.0, 3.0, 1.0), (1.0, 1.0, 1.0)
    points = random_points(400, point_cloud_range, num_features=4, outside_fraction=0.3, seed=seed)
    points[:, 3] = torch.arange(400, dtype=torch.float32)  # channel 3 = input row
    voxels, coors, num_points = ops.hard_voxelize(points, voxel_size, point_cloud_range, 5, 6)
    assert voxels.shape[0] == 6
    first_rows = voxels[:, 0, 3]
    assert bool((first_rows[1:] > first_rows[:-1]).all()), "voxels must be ordered by their first point"
    for r in range(6):
        rows = voxels[r, : num_points[r], 3].long()
        assert bool((rows[1:] > rows[:-1]).all()), "slots must be in input order"
        assert num_points[r] == 5
        cell = points[rows, :3].floor().long()
        assert bool((cell == coors[r].flip(0).long()).all())
        assert bool((voxels[r, num_points[r]:] == 0).all())


# ------------------------------------------------------------------------------ boundaries
@pytest.mark.parametrize("dtype", FLOAT_DTYPES)
def test_exact_boundaries_dyadic(dtype):
    """On a grid whose boundaries lo + k * size are exact in every dtype the cell of each point is
    known: x = lo + k * size is cell k, hi is dropped, nextafter(hi, -inf) is the last cell, lo is
    cell 0 and nextafter(lo, -inf) is dropped; the same on every axis."""
    lo = torch.tensor(SMALL_RANGE[:3], dtype=torch.float64)
    size = torch.tensor(SMALL_SIZE, dtype=torch.float64)
    dims = (16, 16, 1)
    neg_inf = torch.tensor(-math.inf, dtype=dtype)
    rows, expected = [], []
    base = torch.tensor([0.125, -0.375, 0.25], dtype=torch.float64)
    base_cell = [int(math.floor((base[d] - lo[d]) / size[d])) for d in range(3)]
    for axis in range(3):
        for k in range(dims[axis] + 1):
            p = base.clone()
            p[axis] = lo[axis] + k * size[axis]
            rows.append(p)
            cell = list(base_cell)
            cell[axis] = k
            expected.append(cell if k < dims[axis] else None)
        hi = torch.tensor(SMALL_RANGE[axis + 3], dtype=dtype)
        low = torch.tensor(SMALL_RANGE[axis], dtype=dtype)
        for value, cell_index in ((torch.nextafter(hi, neg_inf), dims[axis] - 1), (torch.nextafter(low, neg_inf), None)):
            p = base.clone()
            p[axis] = value.double()
            rows.append(p)
            cell = list(base_cell)
            cell[axis] = cell_index
            expected.append(cell if cell_index is not None else None)
    xyz = torch.stack(rows)
    points = torch.cat([xyz, torch.arange(len(rows), dtype=torch.float64)[:, None] + 1], 1).to(dtype)
    assert torch.equal(points[:, :3].double(), xyz), "the constructed coordinates must be exact in this dtype"
    voxels, coors, num_points = ops.hard_voxelize(points, SMALL_SIZE, SMALL_RANGE, 64, 1000)
    assert_voxelization_equal((voxels, coors, num_points), reference.hard_voxelize(points, SMALL_SIZE, SMALL_RANGE, 64, 1000))
    # Map each kept point (by its id channel) to its voxel's (x, y, z).
    got = {}
    for r in range(voxels.shape[0]):
        for s in range(int(num_points[r])):
            got[int(voxels[r, s, 3]) - 1] = [int(coors[r, 2]), int(coors[r, 1]), int(coors[r, 0])]
    for i, cell in enumerate(expected):
        if cell is None:
            assert i not in got, f"point {xyz[i].tolist()} should be dropped, went to {got.get(i)}"
        else:
            assert got.get(i) == cell, f"point {xyz[i].tolist()} should be in cell {cell}, got {got.get(i)}"


@pytest.mark.parametrize("dtype", [torch.float32, torch.float64])
def test_floor_rounds_up_below_hi(dtype):
    """floor((p - lo) / size) of p = nextafter(hi, -inf) rounds up to the grid size here: the point
    must land in the last cell, not be dropped or overflow the grid."""
    lo, hi, size = -2.0, 2.0, 0.25
    below = torch.nextafter(torch.tensor(hi, dtype=dtype), torch.tensor(-math.inf, dtype=dtype))
    raw = torch.floor((below - lo) / torch.tensor(size, dtype=dtype))
    assert raw == 16, "precondition: the rounding case of the guard"
    points = torch.tensor([[0.0, 0.0, 0.0], [0.0, 0.0, 0.0], [0.0, 0.0, 0.0]], dtype=dtype)
    points[0, 0], points[1, 1], points[2, 0], points[2, 1] = below, below, below, below
    voxels, coors, num_points = ops.hard_voxelize(points, SMALL_SIZE, SMALL_RANGE, 4, 10)
    assert coors.tolist() == [[0, 8, 15], [0, 15, 8], [0, 15, 15]]
    assert_voxelization_equal((voxels, coors, num_points), reference.hard_voxelize(points, SMALL_SIZE, SMALL_RANGE, 4, 10))


@pytest.mark.parametrize("dtype", [torch.float32, torch.float64])
def test_boundaries_non_dyadic(dtype):
    """The paper grid (0.2 m cells, where lo + k * size is inexact): fused == reference on every
    boundary value, hi dropped, nextafter(hi, -inf) in the last cell."""
    lo = torch.tensor(PAPER_RANGE[:3], dtype=torch.float64)
    size = torch.tensor(PAPER_VOXEL_SIZE, dtype=torch.float64)
    k = torch.arange(0, 513, dtype=torch.float64)
    xs = lo[0] + k * size[0]
    ys = lo[1] + k.flip(0) * size[1]
    pts = torch.stack([xs, ys, torch.full_like(xs, -1.0), torch.rand(513, dtype=torch.float64)], 1).to(dtype)
    hi = torch.tensor(PAPER_RANGE[3:], dtype=dtype)
    below_hi = torch.nextafter(hi, torch.tensor(-math.inf, dtype=dtype))
    # Away from the diagonal's cells, so that each edge point starts a voxel of its own.
    edge = torch.tensor([[below_hi[0], 10.1, 0.0, 1.0], [10.1, below_hi[1], 0.0, 2.0], [hi[0], 10.1, 0.0, 3.0],
                         [-10.1, 20.1, hi[2], 4.0], [-10.1, 20.1, below_hi[2], 5.0]], dtype=dtype)
    points = torch.cat([pts, edge])
    fused, ref = both(points, PAPER_VOXEL_SIZE, PAPER_RANGE, 4, 20000)
    assert_voxelization_equal(fused, ref)
    voxels, coors, _ = fused
    ids = voxels[:, 0, 3]
    # The edge points are alone in their cells (cell indices beyond the diagonal's).
    row = {float(v): r for r, v in enumerate(ids.tolist()) if v in (1.0, 2.0, 3.0, 4.0, 5.0)}
    assert 3.0 not in row and 4.0 not in row, "points at hi must be dropped"
    assert coors[row[1.0]].tolist() == [0, 306, 511]
    assert coors[row[2.0]].tolist() == [0, 511, 306]
    assert coors[row[5.0]].tolist() == [0, 356, 205]


@pytest.mark.parametrize("dtype", [torch.float32, torch.float64, torch.float16])
def test_nan_inf_dropped(seed, dtype):
    points = random_points(500, SMALL_RANGE, num_features=5, outside_fraction=0.1, seed=seed, dtype=dtype)
    bad = torch.zeros(500, dtype=torch.bool)
    for i, value in enumerate([math.nan, math.inf, -math.inf] * 10):
        row, axis = 7 * i + 3, i % 3
        points[row, axis] = value
        bad[row] = True
    points[11:13, :3] = 0.1  # inside
    points[11, 3] = math.nan  # NaN in a feature channel: the point is kept, the NaN copied
    points[12, 4] = math.inf
    fused, ref = both(points, SMALL_SIZE, SMALL_RANGE, 6, 200)
    assert_voxelization_equal(fused, ref)
    # Dropping the bad rows by hand gives the same voxelization.
    assert_voxelization_equal(fused, ops.hard_voxelize(points[~bad], SMALL_SIZE, SMALL_RANGE, 6, 200), "filtered")
    voxels = fused[0]
    assert bool(torch.isfinite(voxels[..., :3]).all())
    assert int(torch.isnan(voxels[..., 3]).sum()) == 1 and int(torch.isinf(voxels[..., 4]).sum()) == 1


# ------------------------------------------------------------------------------- dtypes
@pytest.mark.parametrize("dtype", FLOAT_DTYPES)
def test_dtypes_random(seed, dtype):
    points = random_points(2000, SMALL_RANGE, num_features=5, outside_fraction=0.1, seed=seed, dtype=dtype)
    fused, ref = both(points, SMALL_SIZE, SMALL_RANGE, 10, 200)
    assert fused[0].dtype == dtype
    assert_voxelization_equal(fused, ref)
    assert_voxelization_equal(fused, python_voxelize(points, SMALL_SIZE, SMALL_RANGE, 10, 200), "oracle")


@pytest.mark.parametrize("dtype", [torch.float64, torch.float16, torch.bfloat16])
def test_dtypes_synthetic(synthetic_cloud, dtype):
    cloud = synthetic_cloud.to(dtype)
    fused, ref = both(cloud, PAPER_VOXEL_SIZE, PAPER_RANGE, 8, 12000)
    assert_voxelization_equal(fused, ref)
    assert fused[0].shape == (12000, 8, 5)


# ------------------------------------------------------------------------- memory layouts
@pytest.mark.parametrize("layout", ["column_slice", "transposed", "row_stride", "expanded"])
def test_non_contiguous(seed, layout):
    points = random_points(1500, SMALL_RANGE, num_features=5, seed=seed)
    if layout == "column_slice":
        wide = torch.cat([torch.randn(1500, 2), points, torch.randn(1500, 3)], 1)
        view = wide[:, 2:7]
    elif layout == "transposed":
        view = points.t().contiguous().t()
    elif layout == "row_stride":
        wide = torch.stack([points, torch.randn_like(points)], 1).reshape(3000, 5)
        view = wide[::2]
    else:  # one point repeated through a stride-0 view
        view = points[:1].expand(200, 5)
        points = view.contiguous()
    assert torch.equal(view, points)
    if layout != "expanded":
        assert not view.is_contiguous()
    expected = ops.hard_voxelize(points, SMALL_SIZE, SMALL_RANGE, 7, 100)
    assert_voxelization_equal(ops.hard_voxelize(view, SMALL_SIZE, SMALL_RANGE, 7, 100), expected, "view")
    assert_voxelization_equal(reference.hard_voxelize(view, SMALL_SIZE, SMALL_RANGE, 7, 100), expected, "ref")
    check_static(view, SMALL_SIZE, SMALL_RANGE, 7, 100, expected)


def test_non_contiguous_list(seed):
    wide = torch.cat([random_points(800, SMALL_RANGE, num_features=4, seed=seed), torch.randn(800, 2)], 1)
    clouds = [wide[:300, :4], wide[300:, :4].t().contiguous().t()]
    contiguous = [c.contiguous() for c in clouds]
    assert_voxelization_equal(ops.hard_voxelize(clouds, SMALL_SIZE, SMALL_RANGE, 5, 60),
                              reference.hard_voxelize(contiguous, SMALL_SIZE, SMALL_RANGE, 5, 60))


# ------------------------------------------------------------------------------ empty input
@pytest.mark.parametrize("device", devices)
@pytest.mark.parametrize("dtype", FLOAT_DTYPES)
def test_empty(device, dtype):
    points = torch.empty(0, 4, dtype=dtype, device=device)
    voxels, coors, num_points = ops.hard_voxelize(points, SMALL_SIZE, SMALL_RANGE, 6, 9)
    assert voxels.shape == (0, 6, 4) and voxels.dtype == dtype and voxels.device == points.device
    assert coors.shape == (0, 3) and coors.dtype == torch.int32 and coors.device == points.device
    assert num_points.shape == (0,) and num_points.dtype == torch.int32 and num_points.device == points.device
    assert_voxelization_equal((voxels, coors, num_points), reference.hard_voxelize(points, SMALL_SIZE, SMALL_RANGE, 6, 9))
    check_static(points, SMALL_SIZE, SMALL_RANGE, 6, 9)
    # All points outside the range is empty too.
    outside = torch.full((5, 4), 10.0, dtype=dtype, device=device)
    assert ops.hard_voxelize(outside, SMALL_SIZE, SMALL_RANGE, 6, 9)[0].shape == (0, 6, 4)
    # A batch of empty clouds.
    batch = [points, points[:0]]
    voxels, coors, num_points = ops.hard_voxelize(batch, SMALL_SIZE, SMALL_RANGE, 6, 9)
    assert voxels.shape == (0, 6, 4) and coors.shape == (0, 4) and num_points.shape == (0,)
    check_static(batch, SMALL_SIZE, SMALL_RANGE, 6, 9)


# ---------------------------------------------------------------------------------- batches
def _batch(seed, dtype=torch.float32):
    return [
        random_points(700, SMALL_RANGE, num_features=5, seed=seed, dtype=dtype),
        torch.empty(0, 5, dtype=dtype),
        random_points(400, SMALL_RANGE, num_features=5, outside_fraction=0.5, seed=seed + 1, dtype=dtype),
    ]


@pytest.mark.parametrize("dtype", [torch.float32, torch.float64])
@pytest.mark.parametrize("max_points, max_voxels", [(32, 20000), (4, 90)])
def test_batch_matches_reference(seed, dtype, max_points, max_voxels):
    clouds = _batch(seed, dtype)
    fused, ref = both(clouds, SMALL_SIZE, SMALL_RANGE, max_points, max_voxels)
    assert_voxelization_equal(fused, ref)
    assert_voxelization_equal(fused, python_voxelize(clouds, SMALL_SIZE, SMALL_RANGE, max_points, max_voxels), "oracle")
    coors = fused[1]
    assert coors.shape[1] == 4
    assert set(coors[:, 0].tolist()) == {0, 2}
    assert bool((coors[1:, 0] >= coors[:-1, 0]).all()), "voxels ordered cloud by cloud"
    check_static(clouds, SMALL_SIZE, SMALL_RANGE, max_points, max_voxels, fused)


@pytest.mark.parametrize("max_voxels", [20000, 150])
def test_batch_equals_per_cloud(seed, max_voxels):
    """A batch is its clouds voxelized one by one (max_voxels each), with the batch column added."""
    clouds = _batch(seed) + [synthetic_lidar(1, seed=seed % 1000, azimuth_steps=300)]
    point_cloud_range = (-51.2, -51.2, -5.0, 51.2, 51.2, 3.0)
    # Small clouds sit in the middle of the paper grid.
    voxels, coors, num_points = ops.hard_voxelize(clouds, PAPER_VOXEL_SIZE, point_cloud_range, 6, max_voxels)
    parts = [ops.hard_voxelize(c, PAPER_VOXEL_SIZE, point_cloud_range, 6, max_voxels) for c in clouds]
    expected_coors = torch.cat([
        torch.cat([torch.full((p[1].shape[0], 1), b, dtype=torch.int32), p[1]], 1) for b, p in enumerate(parts)
    ])
    assert_voxelization_equal((voxels, coors, num_points),
                              (torch.cat([p[0] for p in parts]), expected_coors, torch.cat([p[2] for p in parts])))
    counts = [p[0].shape[0] for p in parts]
    if max_voxels == 150:
        assert counts[0] == counts[3] == 150 and counts[1] == 0, "each cloud capped at max_voxels"
    else:
        assert counts[0] > 150 and counts[3] > 150 and counts[1] == 0


@pytest.mark.parametrize("threads", [1, 2, 3, 5])
def test_cpu_thread_count_changes_nothing(threads):
    """The CPU pass hands the cell indices out in 16384-point chunks computed by whichever thread
    claims one first (docs/design.md §3): any thread count, a batch whose samples start and end
    inside chunks, and caps that drop voxels give the reference's bits."""
    clouds = [synthetic_lidar(1, seed=5, azimuth_steps=900)[:40001], synthetic_lidar(1, seed=6, azimuth_steps=300),
              torch.empty(0, 5), synthetic_lidar(2, seed=7)[:20000]]
    point_cloud_range = (-51.2, -51.2, -5.0, 51.2, 51.2, 3.0)
    before = torch.get_num_threads()
    torch.set_num_threads(threads)
    try:
        for max_voxels in (20000, 700):
            fused = ops.hard_voxelize(clouds, PAPER_VOXEL_SIZE, point_cloud_range, 8, max_voxels)
            expected = reference.hard_voxelize(clouds, PAPER_VOXEL_SIZE, point_cloud_range, 8, max_voxels)
            assert_voxelization_equal(fused, expected)
    finally:
        torch.set_num_threads(before)


def test_batch_of_one(seed):
    """A list of one cloud: same voxels, coors with a batch column of zeros."""
    points = random_points(600, SMALL_RANGE, seed=seed)
    single = ops.hard_voxelize(points, SMALL_SIZE, SMALL_RANGE, 5, 50)
    batched = ops.hard_voxelize([points], SMALL_SIZE, SMALL_RANGE, 5, 50)
    assert_same(batched[0], single[0], "voxels")
    assert_same(batched[1][:, 1:], single[1], "coors")
    assert bool((batched[1][:, 0] == 0).all())
    assert_same(batched[2], single[2], "num_points")


# ------------------------------------------------------------------------------- 3-D grid
def test_3d_grid(synthetic_cloud):
    voxel_size = (0.4, 0.4, 0.5)  # 256 x 256 x 16
    fused, ref = both(synthetic_cloud, voxel_size, PAPER_RANGE, 10, 30000)
    assert_voxelization_equal(fused, ref)
    z = fused[1][:, 0]
    assert z.unique().numel() > 4 and int(z.max()) <= 15
    check_static(synthetic_cloud, voxel_size, PAPER_RANGE, 10, 30000, fused)


def test_3d_grid_random_batch(seed):
    voxel_size, point_cloud_range = (0.5, 1.0, 0.25), (-2.0, -3.0, -1.0, 2.0, 3.0, 1.0)
    clouds = [random_points(n, point_cloud_range, seed=seed + n) for n in (300, 0, 900)]
    fused, ref = both(clouds, voxel_size, point_cloud_range, 3, 120)
    assert_voxelization_equal(fused, ref)
    assert_voxelization_equal(fused, python_voxelize(clouds, voxel_size, point_cloud_range, 3, 120), "oracle")
    assert fused[1][:, 1].unique().numel() == 8


# ---------------------------------------------------------------------------- static variant
def test_static_synthetic(synthetic_cloud):
    for max_points, max_voxels in [(32, 20000), (5, 5000), (32, 10**5)]:
        check_static(synthetic_cloud, PAPER_VOXEL_SIZE, PAPER_RANGE, max_points, max_voxels,
                     context=f"{max_points}, {max_voxels}")


@pytest.mark.parametrize("dtype", FLOAT_DTYPES)
def test_static_random(seed, dtype):
    points = random_points(900, SMALL_RANGE, num_features=4, seed=seed, dtype=dtype)
    for max_points, max_voxels in [(3, 40), (8, 1000), (1, 1)]:
        check_static(points, SMALL_SIZE, SMALL_RANGE, max_points, max_voxels)
        check_static(_batch(seed, dtype), SMALL_SIZE, SMALL_RANGE, max_points, max_voxels)


# --------------------------------------------------------------------------------- sweep
SWEEP_CHUNKS, SWEEP_CASES = 10, 100


def _sweep_case(chunk, i):
    return random_voxelize_case(np.random.default_rng(stable_seed(f"hard_voxelize sweep {chunk} {i}")))


@pytest.mark.parametrize("chunk", range(SWEEP_CHUNKS))
def test_random_sweep(chunk):
    """1,000 random small problems: fused == reference == plain-loop oracle, and the static variant."""
    hard_cases = 0
    for i in range(SWEEP_CASES):
        case = _sweep_case(chunk, i)
        context = f"case ({chunk}, {i}): {describe(case)}"
        args = (case["points"], case["voxel_size"], case["point_cloud_range"], case["max_points"], case["max_voxels"])
        fused = ops.hard_voxelize(*args)
        assert_voxelization_equal(fused, reference.hard_voxelize(*args), context + " vs reference")
        assert_voxelization_equal(fused, python_voxelize(*args), context + " vs oracle")
        check_static(*args, dynamic=fused, context=context)
        full_voxels = bool((fused[2] == case["max_points"]).any())
        hard_cases += full_voxels
    assert hard_cases > SWEEP_CASES // 4, "too few cases with full voxels: the sweep is too easy"


@pytest.mark.cuda
@pytest.mark.parametrize("chunk", range(SWEEP_CHUNKS))
def test_random_sweep_cuda(chunk):
    for i in range(SWEEP_CASES):
        case = _sweep_case(chunk, i)
        context = f"case ({chunk}, {i}): {describe(case)}"
        args = (case["voxel_size"], case["point_cloud_range"], case["max_points"], case["max_voxels"])
        cpu = ops.hard_voxelize(case["points"], *args)
        gpu_points = to_device(case["points"], "cuda")
        gpu = ops.hard_voxelize(gpu_points, *args)
        assert all(t.is_cuda for t in gpu)
        assert_voxelization_equal(gpu, cpu, context)
        assert_voxelization_equal(ops.hard_voxelize_static(gpu_points, *args),
                                  ops.hard_voxelize_static(case["points"], *args), context + " static")


# ----------------------------------------------------------------------------------- CUDA
def _cuda_problems(synthetic_cloud, seed, dtype):
    cloud = synthetic_cloud.to(dtype)
    small = random_points(5000, SMALL_RANGE, num_features=5, outside_fraction=0.2, seed=seed, dtype=dtype)
    return [
        (cloud, PAPER_VOXEL_SIZE, PAPER_RANGE, 32, 20000),
        (cloud, PAPER_VOXEL_SIZE, PAPER_RANGE, 5, 5000),
        (cloud, (0.4, 0.4, 0.5), PAPER_RANGE, 10, 30000),
        (small, SMALL_SIZE, SMALL_RANGE, 40, 100),
        ([small, small[:0], cloud[:50000], small.flip(0)], PAPER_VOXEL_SIZE, PAPER_RANGE, 8, 3000),
    ]


@pytest.mark.cuda
@pytest.mark.parametrize("dtype", FLOAT_DTYPES)
def test_cuda_matches_cpu(synthetic_cloud, seed, dtype):
    for index, (points, *args) in enumerate(_cuda_problems(synthetic_cloud, seed, dtype)):
        gpu_points = to_device(points, "cuda")
        cpu = ops.hard_voxelize(points, *args)
        gpu = ops.hard_voxelize(gpu_points, *args)
        assert all(t.is_cuda for t in gpu)
        assert_voxelization_equal(gpu, cpu, f"problem {index}")
        gpu_static = ops.hard_voxelize_static(gpu_points, *args)
        assert all(t.is_cuda for t in gpu_static)
        assert_voxelization_equal(gpu_static, ops.hard_voxelize_static(points, *args), f"static problem {index}")


@pytest.mark.cuda
def test_cuda_non_contiguous(seed):
    points = random_points(4000, SMALL_RANGE, num_features=5, seed=seed)
    wide = torch.cat([torch.randn(4000, 1), points, torch.randn(4000, 2)], 1).cuda()
    view = wide[:, 1:6]
    assert not view.is_contiguous()
    expected = ops.hard_voxelize(points, SMALL_SIZE, SMALL_RANGE, 6, 120)
    assert_voxelization_equal(ops.hard_voxelize(view, SMALL_SIZE, SMALL_RANGE, 6, 120), expected)
    assert_voxelization_equal(ops.hard_voxelize(points.t().contiguous().t().cuda(), SMALL_SIZE, SMALL_RANGE, 6, 120),
                              expected)


@pytest.mark.cuda
@pytest.mark.parametrize("static", [False, True])
def test_cuda_repeatable(synthetic_cloud, static):
    """Same bits on every one of 100 runs (first-come must not depend on thread scheduling)."""
    points = synthetic_cloud.cuda()
    op = ops.hard_voxelize_static if static else ops.hard_voxelize
    first = op(points, PAPER_VOXEL_SIZE, PAPER_RANGE, 5, 5000)
    for run in range(100):
        assert_voxelization_equal(op(points, PAPER_VOXEL_SIZE, PAPER_RANGE, 5, 5000), first, f"run {run}")


@pytest.mark.cuda
@pytest.mark.parametrize("batched", [False, True])
def test_cuda_graph_static(seed, batched):
    """hard_voxelize_static captured in a CUDA graph (no host synchronization), replayed on new
    points copied into the static input buffer, gives the eager results."""
    n, args = 60000, (PAPER_VOXEL_SIZE, PAPER_RANGE, 6, 4000)
    sizes = [25000, 0, 35000]

    def make(s):
        return random_points(n, PAPER_RANGE, num_features=5, outside_fraction=0.1, seed=s).cuda()

    def call(buffer):
        if batched:
            return ops.hard_voxelize_static(list(buffer.split(sizes)), *args)
        return ops.hard_voxelize_static(buffer, *args)

    static_points = make(seed)
    side = torch.cuda.Stream()
    side.wait_stream(torch.cuda.current_stream())
    with torch.cuda.stream(side):
        for _ in range(3):
            call(static_points)
    torch.cuda.current_stream().wait_stream(side)
    graph = torch.cuda.CUDAGraph()
    with torch.cuda.graph(graph):
        static_out = call(static_points)
    for k in range(4):
        fresh = make(seed + 1 + k)
        if k == 3:  # far fewer voxels than max_voxels: rows of the previous replay must be cleared
            fresh[: n - 2000, 0] = 1000.0
        static_points.copy_(fresh)
        graph.replay()
        torch.cuda.synchronize()
        eager = call(fresh)
        assert_voxelization_equal(static_out, eager, f"replay {k}")
        assert_voxelization_equal([t.cpu() for t in static_out], call(fresh.cpu()), f"replay {k} vs CPU")


@pytest.mark.cuda
def test_cuda_output_device_index():
    points = random_points(100, SMALL_RANGE, seed=1).to("cuda")
    for t in ops.hard_voxelize(points, SMALL_SIZE, SMALL_RANGE, 4, 10) + ops.hard_voxelize_static(
            points, SMALL_SIZE, SMALL_RANGE, 4, 10):
        assert t.device == points.device


# --------------------------------------------------------------------------------- opcheck
# The data-dependent output size of hard_voxelize (its fake makes a dynamic size with
# ctx.new_dynamic_size()) fails opcheck's "test_aot_dispatch_static" with
# DynamicOutputShapeException: tracing with static shapes cannot represent an unbacked row count.
# That is inherent to the op, not a bug; the other checks, including the dynamic-shape AOT
# dispatch test, pass. hard_voxelize_static has fixed output shapes and runs every check.
DYNAMIC_OP_TESTS = ("test_schema", "test_autograd_registration", "test_faketensor", "test_aot_dispatch_dynamic")


@pytest.mark.parametrize("device", devices)
@pytest.mark.parametrize("batched", [False, True])
@pytest.mark.parametrize("name", ["hard_voxelize", "hard_voxelize_static"])
def test_opcheck(device, batched, name, seed):
    points = random_points(300, SMALL_RANGE, num_features=4, seed=seed).to(device)
    sample_sizes = [100, 0, 200] if batched else []
    op = getattr(torch.ops.livip3d, name)
    args = (points, sample_sizes, list(SMALL_SIZE), list(SMALL_RANGE), 5, 40)
    kwargs = dict(test_utils=DYNAMIC_OP_TESTS) if name == "hard_voxelize" else {}  # static: every test
    torch.library.opcheck(op, args, **kwargs)


def test_opcheck_dynamic_static_aot_is_the_only_failure(seed):
    """Documents why DYNAMIC_OP_TESTS leaves one test out: it fails for the stated reason."""
    points = random_points(300, SMALL_RANGE, num_features=4, seed=seed)
    args = (points, [], list(SMALL_SIZE), list(SMALL_RANGE), 5, 40)
    with pytest.raises(Exception) as info:
        torch.library.opcheck(torch.ops.livip3d.hard_voxelize, args, test_utils="test_aot_dispatch_static")
    assert "DynamicOutputShape" in type(info.value.__cause__).__name__


# ------------------------------------------------------------------------------ torch.compile
@pytest.mark.slow  # the first torch.compile of a session pays inductor's start-up (~20 s on 2 cores)
def test_compile_static_fullgraph(seed):
    torch._dynamo.reset()

    def encode(points, clouds):
        voxels, coors, num_points, num_voxels = ops.hard_voxelize_static(points, SMALL_SIZE, SMALL_RANGE, 6, 50)
        batch = ops.hard_voxelize_static(clouds, SMALL_SIZE, SMALL_RANGE, 4, 30)
        mean = voxels[..., :3].sum(1) / num_points.clamp(min=1)[:, None]
        return mean, coors, num_points, num_voxels, batch

    compiled = torch.compile(encode, fullgraph=True)
    for k in range(2):
        points = random_points(700, SMALL_RANGE, num_features=5, seed=seed + k)
        clouds = [points[:300], points[300:]]
        got, expected = compiled(points, clouds), encode(points, clouds)
        torch.testing.assert_close(got[0], expected[0], rtol=1e-6, atol=1e-6)
        assert_voxelization_equal(got[1:4], expected[1:4], names=("coors", "num_points", "num_voxels"))
        assert_voxelization_equal(got[4], expected[4])


# ------------------------------------------------------------------------------- bad input
_P = random_points(40, SMALL_RANGE, num_features=5, seed=5)
_OK = dict(voxel_size=SMALL_SIZE, point_cloud_range=SMALL_RANGE)
_OP_ARGS = ([], list(SMALL_SIZE), list(SMALL_RANGE), 4, 10)

BAD_INPUTS = [
    ("points 1-D", lambda f: f(_P[:, 0], **_OK), ValueError, r"points must be a 2-D tensor"),
    ("points 3-D", lambda f: f(_P[None], **_OK), ValueError, r"points must be a 2-D tensor"),
    ("points 2 channels", lambda f: f(_P[:, :2], **_OK), ValueError, r"points must have at least 3 channels"),
    ("integer points", lambda f: f(_P.int(), **_OK), TypeError, r"points must have a floating dtype"),
    ("bool points", lambda f: f(_P > 0, **_OK), TypeError, r"points must have a floating dtype"),
    ("range lo == hi", lambda f: f(_P, SMALL_SIZE, (-2.0, 2.0, -1.0, 2.0, 2.0, 1.0)), ValueError,
     r"point_cloud_range: the y low end"),
    ("range lo > hi", lambda f: f(_P, SMALL_SIZE, (3.0, -2.0, -1.0, 2.0, 2.0, 1.0)), ValueError,
     r"point_cloud_range: the x low end"),
    ("range NaN", lambda f: f(_P, SMALL_SIZE, (-2.0, -2.0, -1.0, 2.0, 2.0, math.nan)), ValueError,
     r"point_cloud_range: the z"),
    ("range inf", lambda f: f(_P, SMALL_SIZE, (-math.inf, -2.0, -1.0, 2.0, 2.0, 1.0)), ValueError,
     r"point_cloud_range: the x"),
    ("voxel size 0", lambda f: f(_P, (0.0, 0.25, 2.0), SMALL_RANGE), ValueError, r"voxel_size: the x size must be positive"),
    ("voxel size < 0", lambda f: f(_P, (0.25, -0.25, 2.0), SMALL_RANGE), ValueError, r"voxel_size: the y size"),
    ("voxel size NaN", lambda f: f(_P, (0.25, 0.25, math.nan), SMALL_RANGE), ValueError, r"voxel_size: the z size"),
    ("voxel size inf", lambda f: f(_P, (math.inf, 0.25, 2.0), SMALL_RANGE), ValueError, r"voxel_size: the x size"),
    ("extent not a multiple", lambda f: f(_P, (0.3, 0.25, 2.0), SMALL_RANGE), ValueError,
     r"voxel_size: the x extent .* whole multiple"),
    ("voxel larger than range", lambda f: f(_P, (0.25, 0.25, 3.0), SMALL_RANGE), ValueError, r"voxel_size: the z extent"),
    ("max_points 0", lambda f: f(_P, **_OK, max_points=0), ValueError, r"max_points must be at least 1"),
    ("max_points < 0", lambda f: f(_P, **_OK, max_points=-3), ValueError, r"max_points must be at least 1"),
    ("max_voxels 0", lambda f: f(_P, **_OK, max_voxels=0), ValueError, r"max_voxels must be at least 1"),
    ("2 voxel sizes", lambda f: f(_P, (0.25, 0.25), SMALL_RANGE), ValueError, r"voxel_size must have 3 values"),
    ("4 voxel sizes", lambda f: f(_P, (0.25, 0.25, 2.0, 1.0), SMALL_RANGE), ValueError, r"voxel_size must have 3 values"),
    ("5 range values", lambda f: f(_P, SMALL_SIZE, SMALL_RANGE[:5]), ValueError, r"point_cloud_range must have 6 values"),
    ("7 range values", lambda f: f(_P, SMALL_SIZE, SMALL_RANGE + (1.0,)), ValueError, r"point_cloud_range must have 6 values"),
    ("grid too large", lambda f: f(_P, (1e-4, 1e-4, 1e-4), SMALL_RANGE), ValueError, r"voxel keys|cells"),
    ("clouds: channels differ", lambda f: f([_P, _P[:, :4]], **_OK), ValueError, r"points\[1\] has 4 channels"),
    ("clouds: dtypes differ", lambda f: f([_P, _P.double()], **_OK), TypeError, r"points\[1\] is torch.float64"),
    ("clouds: integer", lambda f: f([_P.int(), _P.int()], **_OK), TypeError, r"points must have a floating dtype"),
    ("clouds: 1-D member", lambda f: f([_P, _P[:, 0]], **_OK), ValueError, r"points\[1\] must be a 2-D tensor"),
    ("clouds: none", lambda f: f([], **_OK), ValueError, r"points: an empty list"),
]


@pytest.mark.parametrize("op", [ops.hard_voxelize, ops.hard_voxelize_static], ids=["dynamic", "static"])
@pytest.mark.parametrize("call, error, match", [b[1:] for b in BAD_INPUTS], ids=[b[0] for b in BAD_INPUTS])
def test_bad_input(op, call, error, match):
    with pytest.raises(error, match=match):
        call(op)


@pytest.mark.parametrize("voxel_size", [(0.5, 0.2, 8.0), (0.2002, 0.2, 8.0), (0.19985, 0.2, 8.0)],
                         ids=["204.8 cells", "511.49 cells", "512.38 cells"])
def test_near_multiple_voxel_size_rejected(voxel_size):
    """102.4 m / 0.5 m = 204.8 cells is no whole multiple, nor are 511.49 or 512.38 cells: the
    op must refuse them, as the error message and docs/design.md §3 (the grid must tile the range
    exactly) say, rather than clamp the last 0.4, 0.1 or 0.08 m into a wider last cell."""
    with pytest.raises(ValueError, match=r"voxel_size: the x extent"):
        ops.hard_voxelize(_P, voxel_size, PAPER_RANGE, 4, 10)


def _raw(name):
    return getattr(torch.ops.livip3d, name)


RAW_BAD = [
    ("voxel_size 2 values", lambda op: op(_P, [], [0.25, 0.25], list(SMALL_RANGE), 4, 10), r"voxel_size must have 3 values"),
    ("range 5 values", lambda op: op(_P, [], list(SMALL_SIZE), list(SMALL_RANGE[:5]), 4, 10),
     r"point_cloud_range must have 6 values"),
    ("sample_sizes sum", lambda op: op(_P, [10, 10], list(SMALL_SIZE), list(SMALL_RANGE), 4, 10), r"sample_sizes add up"),
    ("sample_sizes < 0", lambda op: op(_P, [50, -10], list(SMALL_SIZE), list(SMALL_RANGE), 4, 10), r"sample_sizes\[1\]"),
    ("max_voxels 0", lambda op: op(_P, [], list(SMALL_SIZE), list(SMALL_RANGE), 4, 0), r"max_voxels"),
    ("max_points 0", lambda op: op(_P, [], list(SMALL_SIZE), list(SMALL_RANGE), 0, 4), r"max_points"),
    ("points 1-D", lambda op: op(_P[:, 0], [], list(SMALL_SIZE), list(SMALL_RANGE), 4, 10), r"points must be a 2-D"),
]


@pytest.mark.parametrize("name", ["hard_voxelize", "hard_voxelize_static"])
@pytest.mark.parametrize("call, match", [b[1:] for b in RAW_BAD], ids=[b[0] for b in RAW_BAD])
def test_bad_input_cpp(name, call, match):
    """The C++ checks themselves, past the Python wrapper."""
    with pytest.raises(ValueError, match=match):
        call(_raw(name))


@pytest.mark.cuda
@pytest.mark.parametrize("op", [ops.hard_voxelize, ops.hard_voxelize_static], ids=["dynamic", "static"])
def test_bad_input_cuda_devices(op):
    with pytest.raises(ValueError, match=r"points\[1\] is on cuda"):
        op([_P, _P.cuda()], **_OK)
    with pytest.raises(ValueError, match=r"points\[2\] is on cpu"):
        op([_P.cuda(), _P.cuda(), _P], **_OK)
    # Bad arguments raise the same errors on the GPU.
    with pytest.raises(TypeError, match=r"points must have a floating dtype"):
        op(_P.cuda().int(), **_OK)
    with pytest.raises(ValueError, match=r"max_points"):
        op(_P.cuda(), **_OK, max_points=0)
