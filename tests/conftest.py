"""Shared fixtures and helpers of the livip3d operator tests.

* ``devices``: ``["cpu"]`` plus ``"cuda"`` when livip3d has CUDA kernels and torch sees a GPU.
* ``@pytest.mark.cuda`` (or ``requires_cuda``): tests that need a GPU; skipped cleanly without one.
* ``@pytest.mark.slow``: not run by the default ``pytest`` (pyproject.toml's addopts); ``pytest -m ""``
  runs everything, as CI does. Both markers are declared in pyproject.toml.
* ``seed`` / ``gen`` / ``np_rng``: per-test seeds, stable across runs (derived from the test id).
* ``assert_voxelization_equal(a, b)``: bitwise equality of op outputs, reporting the first
  differing row on a mismatch.

The helpers are plain functions; test modules import them with ``from conftest import ...``.
"""
from __future__ import annotations

import math
import zlib
from typing import Iterable, Sequence

import numpy as np
import pytest
import torch

import livip3d  # noqa: F401  (loads the operators)
from livip3d import ops
from livip3d.data.synthetic import synthetic_lidar

CUDA = ops.cuda_available()
# The CUDA parametrization carries the cuda mark, so `-m cuda` (the sanitizer runs) selects it.
devices = ["cpu"] + ([pytest.param("cuda", marks=pytest.mark.cuda)] if CUDA else [])
CUDA_SKIP_REASON = (
    "needs a CUDA device and livip3d built with its CUDA kernels "
    f"(torch.cuda.is_available()={torch.cuda.is_available()}, cuda_compiled={ops.cuda_compiled()})"
)
requires_cuda = pytest.mark.skipif(not CUDA, reason=CUDA_SKIP_REASON)

PAPER_VOXEL_SIZE = (0.2, 0.2, 8.0)
PAPER_RANGE = (-51.2, -51.2, -5.0, 51.2, 51.2, 3.0)

FLOAT_DTYPES = [torch.float32, torch.float64, torch.float16, torch.bfloat16]
_INT_VIEW = {torch.float64: torch.int64, torch.float32: torch.int32, torch.float16: torch.int16,
             torch.bfloat16: torch.int16}


# Tests that take the longest on a 2-core CPU (`--durations`), marked slow here in one place
# rather than in each file: node ids relative to tests/, a parametrized test by its name (all
# its cases) or by one case id. The default `pytest` skips them; `pytest -m ""` (CI) runs them.
SLOW_TESTS = frozenset({
    # --durations on the 2-core CPU under heavy load (s): the whole default run took 2283 s there,
    # these 1449 s of it.
    "test_model_learns_from_sensors.py::test_tiny_model_learns_from_sensors",  # 381
    "test_bench_model.py::test_ops_model_quick_runs_on_cpu",  # 271
    "test_bev_deformable_attention.py::test_gradcheck",  # 118 + 71
    "test_bev_deformable_attention.py::test_opcheck[float32]",  # 117 (float64 stays: 30)
    "test_bev_deformable_attention.py::test_random_sweep",  # 104
    "test_train_cli.py::test_ddp_two_cpu_processes_stay_in_sync",  # 69
    "test_train_cli.py::test_checkpoints_and_bitwise_resume",  # 53
    "test_train_cli.py::test_process_and_thread_prefetch_train_the_same",  # 17
    "test_reference_multi_camera.py::test_gradcheck",  # 20 + 16
    "test_reference_bev_deformable.py::test_gradcheck_all_inputs",  # 21 + 14
    "test_multi_camera_sample.py::test_random_sweep",  # 30
    "test_multi_camera_gather.py::test_random_sweep",  # 27
    "test_bev_sample.py::test_random_sweep",  # 16
    # The random voxelization sweep: chunk 0 stays in the default run, the other nine (~10 s each) not.
    "test_hard_voxelize.py::test_random_sweep[1]",
    "test_hard_voxelize.py::test_random_sweep[2]",
    "test_hard_voxelize.py::test_random_sweep[3]",
    "test_hard_voxelize.py::test_random_sweep[4]",
    "test_hard_voxelize.py::test_random_sweep[5]",
    "test_hard_voxelize.py::test_random_sweep[6]",
    "test_hard_voxelize.py::test_random_sweep[7]",
    "test_hard_voxelize.py::test_random_sweep[8]",
    "test_hard_voxelize.py::test_random_sweep[9]",
})


@pytest.hookimpl(tryfirst=True)  # before the -m selection, which must see these marks
def pytest_collection_modifyitems(config, items):
    slow = pytest.mark.slow
    for item in items:
        node = item.nodeid.split("tests/", 1)[-1]
        if node in SLOW_TESTS or node.split("[", 1)[0] in SLOW_TESTS:
            item.add_marker(slow)
    if CUDA:
        return
    skip = pytest.mark.skip(reason=CUDA_SKIP_REASON)
    for item in items:
        if "cuda" in item.keywords:
            item.add_marker(skip)


def skip_without_cuda() -> None:
    """Call at the top of a test body that needs a GPU."""
    if not CUDA:
        pytest.skip(CUDA_SKIP_REASON)


# --------------------------------------------------------------------------------------- seeds
def stable_seed(text: str) -> int:
    return zlib.crc32(text.encode()) & 0x7FFFFFFF


@pytest.fixture
def seed(request) -> int:
    """A seed of its own for every test (and parametrization), the same on every run."""
    return stable_seed(request.node.nodeid)


@pytest.fixture(autouse=True)
def _seed_torch(seed):
    torch.manual_seed(seed)
    yield


@pytest.fixture
def gen(seed) -> torch.Generator:
    return torch.Generator().manual_seed(seed)


@pytest.fixture
def np_rng(seed) -> np.random.Generator:
    return np.random.default_rng(seed)


@pytest.fixture(scope="session")
def synthetic_cloud() -> torch.Tensor:
    """The default 10-sweep synthetic cloud (about 267k points, 5 channels, float32). Read only."""
    cloud = synthetic_lidar(10, seed=7)
    cloud.requires_grad_(False)
    return cloud


# ---------------------------------------------------------------------------------- comparison
def _differs(a: torch.Tensor, e: torch.Tensor) -> torch.Tensor:
    """Elementwise: the bits differ."""
    if a.dtype.is_floating_point:
        return a.contiguous().view(_INT_VIEW[a.dtype]) != e.contiguous().view(_INT_VIEW[e.dtype])
    return a != e


def assert_same(actual: torch.Tensor, expected: torch.Tensor, name: str = "tensor", context: str = "") -> None:
    """Same dtype, shape and bits (so NaNs compare equal and -0.0 differs from 0.0). On a mismatch
    the message names the first differing row (dim 0) and element and shows both rows."""
    where = f" [{context}]" if context else ""
    assert isinstance(actual, torch.Tensor), f"{name}{where}: not a tensor: {type(actual)}"
    assert actual.dtype == expected.dtype, f"{name}{where}: dtype {actual.dtype} != {expected.dtype}"
    assert actual.shape == expected.shape, f"{name}{where}: shape {tuple(actual.shape)} != {tuple(expected.shape)}"
    a, e = actual.detach().cpu().contiguous(), expected.detach().cpu().contiguous()
    bad = _differs(a, e)
    if not bool(bad.any()):
        return
    if a.dim() == 0:
        raise AssertionError(f"{name}{where} differs: {a.item()} != {e.item()}")
    index = tuple(int(i) for i in torch.nonzero(bad)[0])
    rows = bad.reshape(a.shape[0], -1).any(dim=1)
    if a.dtype.is_floating_point:
        by_value = ~((a == e) | (a.isnan() & e.isnan()))
        note = "" if bool(by_value.any()) else " (equal values: signed zeros or NaN payloads differ)"
    else:
        note = ""
    row = index[0]
    detail = (f"{int(rows.sum())} of {a.shape[0]} rows differ{note}; first at row {row}, element {index}: "
              f"{a[index].item()} != {e[index].item()}")
    if a[row].numel() <= 512:
        detail += f"\n  actual   row {row}: {a[row].tolist()}\n  expected row {row}: {e[row].tolist()}"
    raise AssertionError(f"{name}{where} differs: {detail}")


def assert_voxelization_equal(a: Sequence[torch.Tensor], b: Sequence[torch.Tensor], context: str = "",
                              names: Iterable[str] = ("voxels", "coors", "num_points", "num_voxels")) -> None:
    """Every output of a voxelization (or any op) the same: dtype, shape and bits."""
    a, b = tuple(a), tuple(b)
    assert len(a) == len(b), f"{len(a)} outputs != {len(b)} [{context}]"
    for x, y, name in zip(a, b, names):
        assert_same(x, y, name, context)


def assert_canvas_close(actual: torch.Tensor, expected: torch.Tensor, context: str = "") -> None:
    """pillar_encode tolerance: the fused Linear sums in another order than torch's."""
    assert actual.dtype == expected.dtype and actual.shape == expected.shape, (
        f"{actual.dtype}{tuple(actual.shape)} != {expected.dtype}{tuple(expected.shape)} [{context}]")
    a, e = actual.detach().cpu(), expected.detach().cpu()
    scale = float(e.abs().max()) if e.numel() else 0.0
    tol = {torch.float64: 1e-12, torch.float32: 1e-5}[a.dtype]
    torch.testing.assert_close(a, e, rtol=tol, atol=tol * scale, msg=lambda m: f"{m} [{context}]")


# ----------------------------------------------------------------------- random voxelizations
_SIZES = (0.1, 0.2, 0.25, 0.3, 0.5, 1.0, 2.0)


def random_grid(rng: np.random.Generator, max_cells: int = 6, max_z_cells: int = 3):
    """A tiny random grid: (voxel_size, point_cloud_range, (nx, ny, nz))."""
    dims = [int(rng.integers(1, max_cells + 1)), int(rng.integers(1, max_cells + 1)),
            int(rng.integers(1, max_z_cells + 1))]
    size = [float(rng.choice(_SIZES)) for _ in range(3)]
    lo = [float(np.round(rng.uniform(-5.0, 5.0), int(rng.integers(0, 3)))) for _ in range(3)]
    hi = [lo[d] + dims[d] * size[d] for d in range(3)]
    return size, lo + hi, tuple(dims)


def random_cloud(rng: np.random.Generator, n: int, channels: int, voxel_size, point_cloud_range,
                 dtype: torch.dtype) -> torch.Tensor:
    """n points (n, channels) in `dtype` mixing every hard case of voxelization: uniform points
    partly outside the range, points on cell boundaries and on the range ends, points just
    below hi / just below lo, tight clusters (full voxels), duplicates, NaN and inf."""
    lo = np.array(point_cloud_range[:3])
    hi = np.array(point_cloud_range[3:])
    size = np.array(voxel_size)
    extent = hi - lo
    dims = np.round(extent / size).astype(np.int64)
    xyz = lo + (rng.random((n, 3)) * 1.4 - 0.2) * extent
    kind = rng.integers(0, 8, size=n)
    # Exactly on a boundary lo + k * size, k in 0..dims (k = dims is hi itself).
    k = rng.integers(0, dims + 1, size=(n, 3))
    boundary = lo + k * size
    on_axis = rng.random((n, 3)) < 0.6
    xyz = np.where((kind == 1)[:, None] & on_axis, boundary, xyz)
    # Clusters around a few cell centres: many points in few voxels.
    centres = lo + (rng.integers(0, dims, size=(3, 3)) + 0.5) * size
    pick = rng.integers(0, 3, size=n)
    cluster = centres[pick] + rng.normal(0, 0.2, size=(n, 3)) * size
    xyz = np.where((kind >= 5)[:, None], cluster, xyz)
    points = np.concatenate([xyz, rng.normal(0, 10, size=(n, channels - 3))], axis=1)
    # Duplicates of earlier rows.
    if n > 1:
        dup = np.flatnonzero(kind == 4)
        points[dup] = points[rng.integers(0, n, size=dup.size)]
    t = torch.from_numpy(points).to(dtype)
    if n:
        hi_t = torch.tensor(hi, dtype=dtype).expand(n, 3)
        lo_t = torch.tensor(lo, dtype=dtype).expand(n, 3)
        below_hi = torch.nextafter(hi_t, torch.full_like(hi_t, -math.inf))
        below_lo = torch.nextafter(lo_t, torch.full_like(lo_t, -math.inf))
        axis = torch.from_numpy(rng.integers(0, 3, size=n))
        rows = torch.arange(n)
        special = torch.from_numpy(kind == 2)
        choice = torch.from_numpy(rng.integers(0, 4, size=n))
        value = torch.stack([below_hi[rows, axis], hi_t[rows, axis], lo_t[rows, axis], below_lo[rows, axis]], 1)
        value = value[rows, choice]
        t[special, axis[special]] = value[special]
        bad = torch.from_numpy(kind == 3) & torch.from_numpy(rng.random(n) < 0.3)
        bad_value = torch.tensor([math.nan, math.inf, -math.inf], dtype=dtype)[torch.from_numpy(rng.integers(0, 3, size=n))]
        t[bad, axis[bad]] = bad_value[bad]
    return t


def random_voxelize_case(rng: np.random.Generator, dtypes=(torch.float32, torch.float64), max_n: int = 400,
                         max_z_cells: int = 3) -> dict:
    """A random hard_voxelize problem: points (a tensor or a list of 1..3 clouds) and arguments."""
    voxel_size, point_cloud_range, _ = random_grid(rng, max_z_cells=max_z_cells)
    dtype = dtypes[int(rng.integers(0, len(dtypes)))]
    channels = int(rng.integers(3, 7))
    # Mostly small clouds, sometimes up to max_n points.
    n = int(rng.integers(0, max_n + 1)) if rng.random() < 0.3 else int(rng.integers(0, 60))
    if rng.random() < 0.5:
        points = random_cloud(rng, n, channels, voxel_size, point_cloud_range, dtype)
    else:
        clouds = int(rng.integers(1, 4))
        cuts = np.sort(rng.integers(0, n + 1, size=clouds - 1))
        sizes = np.diff(np.concatenate([[0], cuts, [n]]))
        points = [random_cloud(rng, int(s), channels, voxel_size, point_cloud_range, dtype) for s in sizes]
    return dict(points=points, voxel_size=voxel_size, point_cloud_range=point_cloud_range,
                max_points=int(rng.integers(1, 9)),
                # Often few enough that the cap drops voxels.
                max_voxels=int(rng.integers(1, 9) if rng.random() < 0.4 else rng.integers(1, 61)))


def to_device(points, device):
    if isinstance(points, torch.Tensor):
        return points.to(device)
    return [p.to(device) for p in points]


def describe(case: dict) -> str:
    pts = case["points"]
    shape = tuple(pts.shape) if isinstance(pts, torch.Tensor) else [tuple(p.shape) for p in pts]
    dtype = pts.dtype if isinstance(pts, torch.Tensor) else pts[0].dtype
    rest = {k: v for k, v in case.items() if k != "points"}
    return f"points {shape} {dtype}, {rest}"


def pytest_make_parametrize_id(config, val, argname):
    if isinstance(val, torch.dtype):
        return str(val).replace("torch.", "")
    return None
