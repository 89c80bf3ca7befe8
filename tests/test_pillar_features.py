"""pillar_features (docs/design.md §4): the 10-D (C + 5) point decoration, fused against the reference
(bitwise: both use the same formulas in the same precision), CUDA against CPU, argument checks."""
from __future__ import annotations

import numpy as np
import pytest
import torch

from helpers import (
    FLOAT_DTYPES,
    PAPER_RANGE,
    PAPER_VOXEL_SIZE,
    assert_same,
    devices,
    random_grid,
    random_voxelize_case,
    stable_seed,
)
from livip3d import ops, reference
from livip3d.data.synthetic import random_points

SMALL_SIZE = (0.25, 0.5, 2.0)
SMALL_RANGE = (-2.0, -3.0, -1.0, 2.0, 3.0, 1.0)


def voxelize(points, voxel_size=SMALL_SIZE, point_cloud_range=SMALL_RANGE, max_points=8, max_voxels=500):
    return ops.hard_voxelize(points, voxel_size, point_cloud_range, max_points, max_voxels)


def check(voxels, num_points, coors, voxel_size, point_cloud_range, context=""):
    fused = ops.pillar_features(voxels, num_points, coors, voxel_size, point_cloud_range)
    expected = reference.pillar_features(voxels, num_points, coors, voxel_size, point_cloud_range)
    assert fused.shape == (voxels.shape[0], voxels.shape[1], voxels.shape[2] + 5)
    assert fused.device == voxels.device
    assert_same(fused, expected, "features", context)
    return fused


# ------------------------------------------------------------------------- exact semantics
def test_hand_computed():
    """A hand-worked example with values exact in binary: channel order raw, f_cluster, f_center."""
    voxel_size, point_cloud_range = (0.5, 0.25, 2.0), (-2.0, -1.0, -1.0, 2.0, 1.0, 1.0)
    voxels = torch.zeros(2, 3, 4)
    voxels[0, 0] = torch.tensor([-0.125, 0.5, 0.25, 7.0])
    voxels[0, 1] = torch.tensor([-0.375, 0.625, -0.75, 9.0])
    voxels[0, 2] = torch.tensor([5.0, 5.0, 5.0, 5.0])  # beyond num_points: ignored, zero output
    voxels[1, 0] = torch.tensor([1.75, -0.875, 0.0, 1.0])
    num_points = torch.tensor([2, 1], dtype=torch.int32)
    coors = torch.tensor([[0, 6, 3], [0, 0, 7]], dtype=torch.int32)  # (z, y, x)
    out = ops.pillar_features(voxels, num_points, coors, voxel_size, point_cloud_range)
    # Voxel 0: mean (-0.25, 0.5625, -0.25); centre x = 3 * 0.5 + 0.25 - 2 = -0.25,
    # centre y = 6 * 0.25 + 0.125 - 1 = 0.625.
    expected = torch.zeros(2, 3, 9)
    expected[0, 0] = torch.tensor([-0.125, 0.5, 0.25, 7.0, 0.125, -0.0625, 0.5, 0.125, -0.125])
    expected[0, 1] = torch.tensor([-0.375, 0.625, -0.75, 9.0, -0.125, 0.0625, -0.5, -0.125, 0.0])
    # Voxel 1: alone, f_cluster 0; centre x = 7 * 0.5 + 0.25 - 2 = 1.75, y = 0 * 0.25 + 0.125 - 1.
    expected[1, 0] = torch.tensor([1.75, -0.875, 0.0, 1.0, 0.0, 0.0, 0.0, 0.0, 0.0])
    assert_same(out, expected, "features")
    assert_same(reference.pillar_features(voxels, num_points, coors, voxel_size, point_cloud_range), expected, "ref")
    # The batch column of 4-column coors is not used; x and y come from the last two columns.
    batched = torch.cat([torch.tensor([[1], [0]], dtype=torch.int32), coors], 1)
    assert_same(ops.pillar_features(voxels, num_points, batched, voxel_size, point_cloud_range), expected, "4 columns")


def test_padded_slots_zero_and_garbage_ignored(seed):
    voxels, coors, num_points = voxelize(random_points(800, SMALL_RANGE, num_features=5, seed=seed), max_points=6)
    assert bool((num_points < 6).any())
    clean = check(voxels, num_points, coors, SMALL_SIZE, SMALL_RANGE)
    # Garbage in the unused slots must change nothing.
    dirty = voxels.clone()
    unused = torch.arange(6)[None, :] >= num_points[:, None]
    dirty[unused] = torch.randn(int(unused.sum()), 5) * 100
    assert_same(check(dirty, num_points, coors, SMALL_SIZE, SMALL_RANGE), clean, "with garbage")
    assert bool((clean[unused] == 0).all()) and bool((clean[~unused][:, :5] == voxels[~unused]).all())


# --------------------------------------------------------------------- from voxelizations
@pytest.mark.parametrize("dtype", FLOAT_DTYPES)
def test_random_voxelization(seed, dtype):
    for k, (voxel_size, point_cloud_range) in enumerate([(SMALL_SIZE, SMALL_RANGE), ((0.1, 0.3, 0.5), (0.0, -1.5, -2.0, 2.0, 1.5, 1.0))]):
        points = random_points(3000, point_cloud_range, num_features=5, seed=seed + k, dtype=dtype)
        voxels, coors, num_points = voxelize(points, voxel_size, point_cloud_range, 5, 400)
        features = check(voxels, num_points, coors, voxel_size, point_cloud_range, f"grid {k}")
        assert features.dtype == dtype
        assert bool(features[..., 5:].abs().amax() > 0)


@pytest.mark.parametrize("dtype", FLOAT_DTYPES)
def test_synthetic(synthetic_cloud, dtype):
    voxels, coors, num_points = ops.hard_voxelize(synthetic_cloud.to(dtype), PAPER_VOXEL_SIZE, PAPER_RANGE, 32, 20000)
    features = check(voxels, num_points, coors, PAPER_VOXEL_SIZE, PAPER_RANGE)
    # f_center of a point is within half a cell of its pillar centre (up to rounding).
    used = torch.arange(32)[None, :] < num_points[:, None]
    assert float(features[..., 8:10][used].abs().max()) <= 0.1 * 1.05


@pytest.mark.parametrize("dtype", [torch.float32, torch.float64])
def test_batched_coors(seed, dtype):
    clouds = [random_points(n, SMALL_RANGE, num_features=4, seed=seed + n, dtype=dtype) for n in (900, 0, 400)]
    voxels, coors, num_points = voxelize(clouds, max_points=4, max_voxels=60)
    assert coors.shape[1] == 4
    features = check(voxels, num_points, coors, SMALL_SIZE, SMALL_RANGE)
    # Same as with the (z, y, x) columns only.
    assert_same(ops.pillar_features(voxels, num_points, coors[:, 1:], SMALL_SIZE, SMALL_RANGE), features, "3 columns")


def test_static_padding_rows(seed):
    """hard_voxelize_static output straight in: padding rows (num_points 0, coors -1) give zeros."""
    voxels, coors, num_points, num_voxels = ops.hard_voxelize_static(
        random_points(300, SMALL_RANGE, seed=seed), SMALL_SIZE, SMALL_RANGE, 4, 400)
    m = int(num_voxels.sum())
    assert m < 400
    features = check(voxels, num_points, coors, SMALL_SIZE, SMALL_RANGE)
    assert bool((features[m:] == 0).all()) and bool((features[:m, 0] != 0).any())


@pytest.mark.parametrize("dtype", [torch.float32, torch.float64, torch.float16])
def test_num_points_clamped(seed, dtype):
    voxels, coors, num_points = voxelize(random_points(1000, SMALL_RANGE, seed=seed, dtype=dtype), max_points=6)
    wild = torch.randint(-8, 15, num_points.shape, dtype=torch.int32)
    wild[:4] = torch.tensor([-2**31, 2**31 - 1, -1, 7], dtype=torch.int32)
    assert bool((wild < 0).any()) and bool((wild > 6).any())
    features = check(voxels, wild, coors, SMALL_SIZE, SMALL_RANGE)
    assert_same(features, ops.pillar_features(voxels, wild.clamp(0, 6), coors, SMALL_SIZE, SMALL_RANGE), "clamped")
    assert bool((features[wild <= 0] == 0).all())


@pytest.mark.parametrize("device", devices)
@pytest.mark.parametrize("dtype", FLOAT_DTYPES)
@pytest.mark.parametrize("columns", [3, 4])
def test_empty(device, dtype, columns):
    voxels = torch.empty(0, 7, 5, dtype=dtype, device=device)
    num_points = torch.empty(0, dtype=torch.int32, device=device)
    coors = torch.empty(0, columns, dtype=torch.int32, device=device)
    out = ops.pillar_features(voxels, num_points, coors, SMALL_SIZE, SMALL_RANGE)
    assert out.shape == (0, 7, 10) and out.dtype == dtype and out.device == voxels.device


def test_non_contiguous(seed):
    voxels, coors, num_points = voxelize(random_points(1500, SMALL_RANGE, num_features=4, seed=seed), max_points=5)
    expected = ops.pillar_features(voxels, num_points, coors, SMALL_SIZE, SMALL_RANGE)
    v = voxels.transpose(0, 1).contiguous().transpose(0, 1)
    c = torch.cat([coors, coors], 1)[:, 3:]
    n = torch.stack([num_points, num_points], 1)[:, 0]
    assert not (v.is_contiguous() or c.is_contiguous() or n.is_contiguous())
    assert_same(ops.pillar_features(v, n, c, SMALL_SIZE, SMALL_RANGE), expected, "non-contiguous")
    assert_same(reference.pillar_features(v, n, c, SMALL_SIZE, SMALL_RANGE), expected, "reference")


# ------------------------------------------------------------------------------- sweep
SWEEP_CHUNKS, SWEEP_CASES = 10, 100


def _sweep_case(chunk, i):
    rng = np.random.default_rng(stable_seed(f"pillar_features sweep {chunk} {i}"))
    dtype = (torch.float32, torch.float64)[int(rng.integers(0, 2))]
    if rng.random() < 0.5:  # a real voxelization
        case = random_voxelize_case(rng, dtypes=(dtype,), max_n=200)
        voxels, coors, num_points = ops.hard_voxelize(case["points"], case["voxel_size"], case["point_cloud_range"],
                                                      case["max_points"], case["max_voxels"])
        voxel_size, point_cloud_range = case["voxel_size"], case["point_cloud_range"]
        voxels = torch.nan_to_num(voxels, nan=1.5, posinf=2.5, neginf=-2.5)  # NaN features are not of interest here
    else:  # arbitrary tensors: garbage in unused slots, wild num_points, any coors
        voxel_size, point_cloud_range, dims = random_grid(rng)
        m, p, c = int(rng.integers(0, 31)), int(rng.integers(1, 9)), int(rng.integers(3, 7))
        scale = float(rng.choice([0.01, 1.0, 50.0]))
        voxels = torch.from_numpy(rng.normal(0, scale, size=(m, p, c)) + rng.normal(0, 3)).to(dtype)
        low, high = (-3, p + 4) if rng.random() < 0.3 else (0, p + 1)
        num_points = torch.from_numpy(rng.integers(low, high, size=m)).to(torch.int32)
        columns = int(rng.integers(3, 5))
        coors = torch.from_numpy(rng.integers(-2, max(dims) + 3, size=(m, columns))).to(torch.int32)
    return voxels, num_points, coors, voxel_size, point_cloud_range


@pytest.mark.parametrize("chunk", range(SWEEP_CHUNKS))
def test_random_sweep(chunk):
    for i in range(SWEEP_CASES):
        voxels, num_points, coors, voxel_size, point_cloud_range = _sweep_case(chunk, i)
        context = (f"case ({chunk}, {i}): voxels {tuple(voxels.shape)} {voxels.dtype}, coors {tuple(coors.shape)}, "
                   f"voxel_size {voxel_size}, range {point_cloud_range}")
        check(voxels, num_points, coors, voxel_size, point_cloud_range, context)


@pytest.mark.cuda
@pytest.mark.parametrize("chunk", range(SWEEP_CHUNKS))
def test_random_sweep_cuda(chunk):
    for i in range(SWEEP_CASES):
        voxels, num_points, coors, voxel_size, point_cloud_range = _sweep_case(chunk, i)
        cpu = ops.pillar_features(voxels, num_points, coors, voxel_size, point_cloud_range)
        gpu = ops.pillar_features(voxels.cuda(), num_points.cuda(), coors.cuda(), voxel_size, point_cloud_range)
        assert gpu.is_cuda
        assert_same(gpu, cpu, "features", f"case ({chunk}, {i})")


# ------------------------------------------------------------------------------------ CUDA
@pytest.mark.cuda
@pytest.mark.parametrize("dtype", FLOAT_DTYPES)
def test_cuda_matches_cpu(synthetic_cloud, seed, dtype):
    problems = [
        (synthetic_cloud.to(dtype), PAPER_VOXEL_SIZE, PAPER_RANGE, 32, 20000),
        ([random_points(5000, SMALL_RANGE, seed=seed, dtype=dtype), synthetic_cloud[:2000].to(dtype)],
         SMALL_SIZE, SMALL_RANGE, 7, 300),
    ]
    for points, voxel_size, point_cloud_range, max_points, max_voxels in problems:
        voxels, coors, num_points = ops.hard_voxelize(points, voxel_size, point_cloud_range, max_points, max_voxels)
        cpu = ops.pillar_features(voxels, num_points, coors, voxel_size, point_cloud_range)
        gpu = ops.pillar_features(voxels.cuda(), num_points.cuda(), coors.cuda(), voxel_size, point_cloud_range)
        assert gpu.is_cuda
        assert_same(gpu, cpu, "features")
        wild = torch.randint(-3, max_points + 4, num_points.shape, dtype=torch.int32)
        assert_same(ops.pillar_features(voxels.cuda(), wild.cuda(), coors.cuda(), voxel_size, point_cloud_range),
                    ops.pillar_features(voxels, wild, coors, voxel_size, point_cloud_range), "wild num_points")


@pytest.mark.cuda
def test_cuda_non_contiguous(seed):
    voxels, coors, num_points = voxelize(random_points(3000, SMALL_RANGE, seed=seed))
    expected = ops.pillar_features(voxels, num_points, coors, SMALL_SIZE, SMALL_RANGE)
    v = voxels.cuda().transpose(0, 1).contiguous().transpose(0, 1)
    c = torch.cat([coors, coors], 1).cuda()[:, 3:]
    assert_same(ops.pillar_features(v, num_points.cuda(), c, SMALL_SIZE, SMALL_RANGE), expected, "features")


# ------------------------------------------------------------------------------- opcheck
@pytest.mark.parametrize("device", devices)
@pytest.mark.parametrize("dtype", [torch.float32, torch.float64])
def test_opcheck(device, dtype, seed):
    clouds = [random_points(300, SMALL_RANGE, seed=seed, dtype=dtype), random_points(200, SMALL_RANGE, seed=seed + 1, dtype=dtype)]
    for points in (clouds[0], clouds):
        voxels, coors, num_points = voxelize(points, max_points=5, max_voxels=40)
        args = (voxels.to(device), num_points.to(device), coors.to(device), list(SMALL_SIZE), list(SMALL_RANGE))
        torch.library.opcheck(torch.ops.livip3d.pillar_features, args)


# ------------------------------------------------------------------------------- bad input
_V, _C, _N = voxelize(random_points(200, SMALL_RANGE, seed=3), max_points=4, max_voxels=20)
_M = _V.shape[0]

BAD_INPUTS = [
    ("voxels 2-D", lambda: (_V[:, 0], _N, _C), ValueError, r"voxels must be a 3-D tensor"),
    ("voxels 4-D", lambda: (_V[None], _N, _C), ValueError, r"voxels must be a 3-D tensor"),
    ("voxels 2 channels", lambda: (_V[..., :2], _N, _C), ValueError, r"voxels must have at least 3 channels"),
    ("voxels integer", lambda: (_V.int(), _N, _C), TypeError, r"voxels must have a floating dtype"),
    ("num_points too long", lambda: (_V, torch.cat([_N, _N[:1]]), _C), ValueError, r"num_points must have shape"),
    ("num_points 2-D", lambda: (_V, _N[:, None], _C), ValueError, r"num_points must have shape"),
    ("num_points int64", lambda: (_V, _N.long(), _C), TypeError, r"num_points must be int32"),
    ("num_points float", lambda: (_V, _N.float(), _C), TypeError, r"num_points must be int32"),
    ("coors 2 columns", lambda: (_V, _N, _C[:, 1:]), ValueError, r"coors must have shape"),
    ("coors 5 columns", lambda: (_V, _N, torch.cat([_C, _C[:, :2]], 1)), ValueError, r"coors must have shape"),
    ("coors too short", lambda: (_V, _N, _C[1:]), ValueError, r"coors must have shape"),
    ("coors 1-D", lambda: (_V, _N, _C[:, 0]), ValueError, r"coors must have shape"),
    ("coors int64", lambda: (_V, _N, _C.long()), TypeError, r"coors must be int32"),
    ("coors float", lambda: (_V, _N, _C.float()), TypeError, r"coors must be int32"),
]


@pytest.mark.parametrize("make, error, match", [b[1:] for b in BAD_INPUTS], ids=[b[0] for b in BAD_INPUTS])
def test_bad_input(make, error, match):
    voxels, num_points, coors = make()
    with pytest.raises(error, match=match):
        ops.pillar_features(voxels, num_points, coors, SMALL_SIZE, SMALL_RANGE)


@pytest.mark.parametrize("voxel_size, point_cloud_range, match", [
    ((0.25, 0.5), SMALL_RANGE, r"voxel_size must have 3 values"),
    (SMALL_SIZE, SMALL_RANGE[:4], r"point_cloud_range must have 6 values"),
    ((0.0, 0.5, 2.0), SMALL_RANGE, r"voxel_size: the x size"),
    ((0.3, 0.5, 2.0), SMALL_RANGE, r"voxel_size: the x extent"),
    (SMALL_SIZE, (-2.0, 3.0, -1.0, 2.0, 3.0, 1.0), r"point_cloud_range: the y low end"),
])
def test_bad_grid(voxel_size, point_cloud_range, match):
    with pytest.raises(ValueError, match=match):
        ops.pillar_features(_V, _N, _C, voxel_size, point_cloud_range)
    if len(voxel_size) == 3 and len(point_cloud_range) == 6:  # the C++ check past the wrapper
        with pytest.raises(ValueError, match=match):
            torch.ops.livip3d.pillar_features(_V, _N, _C, list(voxel_size), list(point_cloud_range))


@pytest.mark.cuda
def test_bad_input_cuda_devices():
    v, n, c = _V.cuda(), _N.cuda(), _C.cuda()
    with pytest.raises(ValueError, match=r"num_points \(cpu\)"):
        ops.pillar_features(v, _N, c, SMALL_SIZE, SMALL_RANGE)
    with pytest.raises(ValueError, match=r"coors \(cpu\)"):
        ops.pillar_features(v, n, _C, SMALL_SIZE, SMALL_RANGE)
    with pytest.raises(ValueError, match=r"voxels \(cpu\)"):
        ops.pillar_features(_V, n, c, SMALL_SIZE, SMALL_RANGE)
    with pytest.raises(TypeError, match=r"num_points must be int32"):
        ops.pillar_features(v, n.long(), c, SMALL_SIZE, SMALL_RANGE)


# ------------------------------------------------- optional decorations: f_center z, distance
OPTIONS = [dict(with_center_z=True), dict(with_distance=True), dict(with_center_z=True, with_distance=True)]
OPTION_IDS = ["center_z", "distance", "both"]


def check_options(voxels, num_points, coors, voxel_size, point_cloud_range, options, context=""):
    fused = ops.pillar_features(voxels, num_points, coors, voxel_size, point_cloud_range, **options)
    expected = reference.pillar_features(voxels, num_points, coors, voxel_size, point_cloud_range, **options)
    extra = int(options.get("with_center_z", False)) + int(options.get("with_distance", False))
    assert fused.shape == (voxels.shape[0], voxels.shape[1], voxels.shape[2] + 5 + extra)
    assert_same(fused, expected, "features", context)
    # The default channels are unchanged by the options.
    plain = ops.pillar_features(voxels, num_points, coors, voxel_size, point_cloud_range)
    assert_same(fused[..., : plain.shape[2]], plain, "default channels", context)
    return fused


def test_options_hand_computed():
    voxel_size, point_cloud_range = (1.0, 1.0, 0.5), (0.0, 0.0, -1.0, 2.0, 2.0, 1.0)
    voxels = torch.zeros(1, 3, 4)
    voxels[0, 0] = torch.tensor([1.5, 0.5, 0.75, 7.0])
    voxels[0, 1] = torch.tensor([1.25, 0.25, 0.5, 8.0])
    coors = torch.tensor([[0, 3, 0, 1]], dtype=torch.int32)  # batch 0, z 3, y 0, x 1
    num_points = torch.tensor([2], dtype=torch.int32)
    out = ops.pillar_features(voxels, num_points, coors, voxel_size, point_cloud_range, with_center_z=True,
                              with_distance=True)
    centre_z = 3 * 0.5 + (0.25 - 1.0)
    for k in range(2):
        x, y, z = voxels[0, k, :3].tolist()
        assert out[0, k, 9].item() == pytest.approx(z - centre_z)
        assert out[0, k, 10].item() == pytest.approx((x * x + y * y + z * z) ** 0.5)
    assert not out[0, 2].any()


@pytest.mark.parametrize("options", OPTIONS, ids=OPTION_IDS)
@pytest.mark.parametrize("dtype", FLOAT_DTYPES)
def test_options_random_voxelization(seed, dtype, options):
    points = random_points(900, SMALL_RANGE, num_features=5, seed=seed).to(dtype)
    voxels, coors, num_points = voxelize([points[:400], points[400:]])
    check_options(voxels, num_points, coors, SMALL_SIZE, SMALL_RANGE, options, str(dtype))
    voxels, coors, num_points = voxelize(points)  # 3-column coors
    check_options(voxels, num_points, coors, SMALL_SIZE, SMALL_RANGE, options, f"{dtype} unbatched")


@pytest.mark.parametrize("options", OPTIONS, ids=OPTION_IDS)
def test_options_3d_grid_and_random_grids(options):
    rng = np.random.default_rng(stable_seed("options grids"))
    for i in range(30):
        case = random_voxelize_case(rng, max_z_cells=4)
        voxels, coors, num_points = ops.hard_voxelize(case["points"], case["voxel_size"], case["point_cloud_range"],
                                                      case["max_points"], case["max_voxels"])
        check_options(voxels, num_points, coors, case["voxel_size"], case["point_cloud_range"], options, f"case {i}")


# ------------------------------------------------------------------------------- backward
@pytest.mark.parametrize("options", [{}] + OPTIONS, ids=["default"] + OPTION_IDS)
def test_gradcheck(seed, options):
    points = random_points(120, SMALL_RANGE, num_features=4, seed=seed).double()
    voxels, coors, num_points = voxelize([points[:50], points[50:]], max_points=5)
    voxels = voxels.clone().requires_grad_(True)
    torch.autograd.gradcheck(
        lambda v: ops.pillar_features(v, num_points, coors, SMALL_SIZE, SMALL_RANGE, **options), (voxels,))


@pytest.mark.parametrize("options", [{}] + OPTIONS, ids=["default"] + OPTION_IDS)
@pytest.mark.parametrize("dtype", [torch.float32, torch.float64])
def test_backward_matches_reference(seed, dtype, options):
    points = random_points(700, SMALL_RANGE, num_features=5, seed=seed).to(dtype)
    points[:5, :3] = 0.0  # points at the origin: the distance's gradient there is 0, as torch.norm's
    voxels, coors, num_points = voxelize(points, max_points=6)
    num_points[:3] = torch.tensor([0, 9, -2], dtype=torch.int32)  # clamped, like the forward
    voxels = voxels.clone()
    voxels[num_points.clamp(0, 6) < 6, -1] = 5.0  # garbage in padded slots: no gradient
    grad = torch.randn(voxels.shape[0], voxels.shape[1], voxels.shape[2] + 5 + len(options), dtype=dtype)
    results = []
    for fn in (ops.pillar_features, reference.pillar_features):
        leaf = voxels.clone().requires_grad_(True)
        (fn(leaf, num_points, coors, SMALL_SIZE, SMALL_RANGE, **options) * grad).sum().backward()
        results.append(leaf.grad)
    tol = 1e-12 if dtype == torch.float64 else 1e-5
    torch.testing.assert_close(results[0], results[1], rtol=tol, atol=tol)
    padded = torch.arange(6)[None, :] >= num_points.clamp(0, 6)[:, None]
    assert not results[0][padded].any()


# ----------------------------------------------------------------------- non-finite inputs
@pytest.mark.parametrize("options", [{}, dict(with_center_z=True, with_distance=True)], ids=["default", "both"])
@pytest.mark.parametrize("value", [float("nan"), float("inf"), float("-inf")], ids=["nan", "inf", "-inf"])
@pytest.mark.parametrize("dtype", [torch.float32, torch.float64])
def test_non_finite_voxels_match_reference(seed, dtype, value, options):
    """NaN and +-inf in every channel of used and padded slots: the same values as the
    reference, forward (bitwise, NaN where it has NaN) and backward."""
    points = random_points(300, SMALL_RANGE, num_features=4, seed=seed).to(dtype)
    voxels, coors, num_points = voxelize(points, max_points=5)
    for channel in range(voxels.shape[2]):
        for slot in (0, 4):  # a used slot of every voxel; slot 4 is padded in most
            bad = voxels.clone()
            bad[::3, slot, channel] = value
            check_options(bad, num_points, coors, SMALL_SIZE, SMALL_RANGE, options, f"channel {channel} slot {slot}")
            grads = []
            for fn in (ops.pillar_features, reference.pillar_features):
                leaf = bad.clone().requires_grad_(True)
                out = fn(leaf, num_points, coors, SMALL_SIZE, SMALL_RANGE, **options)
                out.backward(torch.ones_like(out))
                grads.append(leaf.grad)
            torch.testing.assert_close(grads[0], grads[1], rtol=1e-5, atol=1e-5, equal_nan=True)


@pytest.mark.parametrize("value", [float("nan"), float("inf")])
def test_non_finite_grid_is_refused(value):
    voxels, coors, num_points = voxelize(random_points(50, SMALL_RANGE, num_features=4, seed=1))
    for i in range(3):
        size = list(SMALL_SIZE)
        size[i] = value
        with pytest.raises(ValueError, match="voxel_size"):
            ops.pillar_features(voxels, num_points, coors, size, SMALL_RANGE, with_center_z=True)
        bounds = list(SMALL_RANGE)
        bounds[i] = value
        with pytest.raises(ValueError, match="point_cloud_range"):
            ops.pillar_features(voxels, num_points, coors, SMALL_SIZE, bounds, with_distance=True)


@pytest.mark.parametrize("device", devices)
@pytest.mark.parametrize("options", OPTIONS, ids=OPTION_IDS)
def test_opcheck_options(device, options, seed):
    points = random_points(200, SMALL_RANGE, num_features=4, seed=seed).double()
    voxels, coors, num_points = voxelize([points[:80], points[80:]], max_points=4)
    args = (voxels.to(device).requires_grad_(True), num_points.to(device), coors.to(device), list(SMALL_SIZE),
            list(SMALL_RANGE), options.get("with_center_z", False), options.get("with_distance", False))
    torch.library.opcheck(torch.ops.livip3d.pillar_features, args)


@pytest.mark.cuda
@pytest.mark.parametrize("options", OPTIONS, ids=OPTION_IDS)
@pytest.mark.parametrize("dtype", FLOAT_DTYPES)
def test_options_cuda_matches_cpu(seed, dtype, options):
    points = random_points(3000, PAPER_RANGE, num_features=5, seed=seed).to(dtype)
    voxels, coors, num_points = voxelize([points[:1000], points[1000:]], PAPER_VOXEL_SIZE, PAPER_RANGE, 10, 5000)
    cpu = ops.pillar_features(voxels, num_points, coors, PAPER_VOXEL_SIZE, PAPER_RANGE, **options)
    gpu = ops.pillar_features(voxels.cuda(), num_points.cuda(), coors.cuda(), PAPER_VOXEL_SIZE, PAPER_RANGE, **options)
    assert_same(gpu.cpu(), cpu, "features", str(dtype))
    bad = voxels.clone()
    bad[::4, 0, 3] = float("nan")
    bad[1::4, 0, 0] = float("inf")
    assert_same(ops.pillar_features(bad.cuda(), num_points.cuda(), coors.cuda(), PAPER_VOXEL_SIZE, PAPER_RANGE,
                                    **options).cpu(),
                ops.pillar_features(bad, num_points, coors, PAPER_VOXEL_SIZE, PAPER_RANGE, **options), "non-finite",
                nan_bits=False)
