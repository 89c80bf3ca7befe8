"""Fixtures and hooks of the livip3d tests (plain helpers shared by the test modules: helpers.py).

* ``@pytest.mark.cuda``: the one way to say that a test needs a GPU (a whole module:
  ``pytestmark = pytest.mark.cuda``; a ``device`` parameter from ``helpers.devices`` carries it on
  its CUDA case). The hook below skips every such test, with CUDA_SKIP_REASON, where torch sees no
  GPU or livip3d was built without its CUDA kernels. ``@pytest.mark.cuda(devices=2)``: needs 2 GPUs.
* ``@pytest.mark.slow``: not run by the default ``pytest`` (pyproject.toml's addopts); ``pytest -m ""``
  runs everything, as CI does. Both markers are declared in pyproject.toml; SLOW_TESTS below marks
  the slowest tests in one place.
* ``seed`` / ``gen`` / ``np_rng``: per-test seeds, stable across runs (derived from the test id).
* ``synthetic_cloud``: the default synthetic LiDAR cloud, built once per session.
"""
from __future__ import annotations

import numpy as np
import pytest
import torch

import livip3d  # noqa: F401  (loads the operators)
from livip3d import ops
from livip3d.data.synthetic import synthetic_lidar

from helpers import stable_seed

CUDA = ops.cuda_available()
CUDA_SKIP_REASON = (
    "needs a CUDA device and livip3d built with its CUDA kernels "
    f"(torch.cuda.is_available()={torch.cuda.is_available()}, cuda_compiled={ops.cuda_compiled()})"
)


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
        # The one CUDA guard: every cuda-marked test (a cuda(devices=N) mark asks for N GPUs).
        cuda_marks = list(item.iter_markers("cuda"))
        if not cuda_marks:
            continue
        if not CUDA:
            item.add_marker(pytest.mark.skip(reason=CUDA_SKIP_REASON))
            continue
        needed = max(int(mark.kwargs.get("devices", 1)) for mark in cuda_marks)
        if torch.cuda.device_count() < needed:
            item.add_marker(pytest.mark.skip(
                reason=f"needs {needed} CUDA devices (torch sees {torch.cuda.device_count()})"))


# --------------------------------------------------------------------------------------- seeds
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


def pytest_make_parametrize_id(config, val, argname):
    if isinstance(val, torch.dtype):
        return str(val).replace("torch.", "")
    return None
