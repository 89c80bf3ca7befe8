"""DistributedDataParallel training of the tiny model on the CPU: 2 processes, gloo
(docs/contributing.md §4).

`livip3d.training.distributed.spawn_worker` runs in two spawned processes on localhost; each rank trains on
its own synthetic clips. The ranks' parameters must stay identical bit for bit (DDP averages the
gradients; all_gather compare), the losses finite, and the ranks must really have seen different
data (their losses differ) while the parameters moved.
"""
from __future__ import annotations

import json
import pathlib

import pytest
import torch
import torch.distributed as dist
import torch.multiprocessing as mp

from livip3d.training import distributed

pytestmark = [
    pytest.mark.slow,
    pytest.mark.skipif(not dist.is_available() or not dist.is_gloo_available(), reason="needs torch.distributed with gloo"),
]

WORLD = 2
STEPS = 3


@pytest.fixture(scope="module")
def results(tmp_path_factory):
    out = tmp_path_factory.mktemp("ddp")
    kwargs = dict(steps=STEPS, clips_per_rank=2, frames=1, lr=3e-3, seed=1, model_overrides=dict(num_queries=8))
    last_error = None
    for _ in range(3):  # a port taken between free_port() and the bind: try another one
        try:
            mp.spawn(distributed.spawn_worker, args=(WORLD, distributed.free_port(), str(out), kwargs),
                     nprocs=WORLD, join=True)
            break
        except mp.ProcessRaisedException as error:
            if "EADDRINUSE" not in str(error) and "address already in use" not in str(error).lower():
                raise
            last_error = error
    else:
        raise last_error
    return [json.loads((out / f"rank{r}.json").read_text()) for r in range(WORLD)]


def test_ranks_ran_ddp_over_gloo(results):
    assert [r["rank"] for r in results] == list(range(WORLD))
    for r in results:
        assert r["world_size"] == WORLD and r["backend"] == "gloo" and r["steps"] == STEPS
        assert r["env"]["NCCL_NVLS_ENABLE"] == "0"


def test_parameters_identical_across_ranks(results):
    for r in results:
        params = r["params"]
        assert params["identical"], params
        assert params["differing"] == 0 and params["max_abs_diff"] == 0.0
        assert r["checks"]["params_identical"]["passed"]
        assert r["checks"]["params_trained"]["passed"], "the optimizer should have moved the parameters"


def test_losses_finite_and_ranks_saw_different_clips(results):
    losses = results[0]["loss_per_rank"]
    assert len(losses) == WORLD and all(len(col) == STEPS for col in losses)
    assert all(torch.isfinite(torch.tensor(col)).all() for col in losses)
    assert losses[0] != losses[1], "each rank trains on clips of its own"
    # Every rank gathered the same histories.
    assert results[1]["loss_per_rank"] == losses
    assert results[0]["checks"]["loss_finite"]["passed"]
    assert not distributed.failed(results[0])


def test_compare_across_ranks_alone_is_trivially_identical():
    assert distributed.compare_across_ranks(torch.randn(5))["identical"]


def _compare_worker(rank, world, port, out_dir):
    import os

    os.environ.update(MASTER_ADDR="127.0.0.1", MASTER_PORT=str(port))
    dist.init_process_group("gloo", rank=rank, world_size=world)
    try:
        same = distributed.compare_across_ranks(torch.arange(6, dtype=torch.float32))
        different = distributed.compare_across_ranks(torch.arange(6, dtype=torch.float32) + (rank == 1) * 0.5)
        (pathlib.Path(out_dir) / f"compare{rank}.json").write_text(json.dumps([same, different]))
    finally:
        dist.destroy_process_group()


def test_compare_across_ranks_sees_a_difference(tmp_path):
    """The identity check is not vacuous: a rank with other values is reported."""
    mp.spawn(_compare_worker, args=(WORLD, distributed.free_port(), str(tmp_path)), nprocs=WORLD, join=True)
    same, different = json.loads((tmp_path / "compare0.json").read_text())
    assert same["identical"] and same["differing"] == 0
    assert not different["identical"] and different["differing"] == 6 and different["max_abs_diff"] == 0.5
