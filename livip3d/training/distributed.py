"""`torch.distributed` for `livip3d.train`: set up when launched by ``torchrun`` (RANK and
WORLD_SIZE in the environment), a no-op otherwise."""
from __future__ import annotations

import os
from dataclasses import dataclass

import torch
import torch.distributed as dist

__all__ = ["DistInfo", "launched_by_torchrun", "setup", "teardown", "all_mean", "parameters_in_sync"]


@dataclass(frozen=True)
class DistInfo:
    """The process's place in the run: rank, world_size, local_rank, device, and whether a
    process group was initialized (``distributed``). Rank 0 is the one that writes (``is_main``)."""

    rank: int
    world_size: int
    local_rank: int
    device: torch.device
    distributed: bool

    @property
    def is_main(self) -> bool:
        return self.rank == 0


def launched_by_torchrun() -> bool:
    """True when RANK and WORLD_SIZE are set (torchrun, or a launcher that sets them)."""
    return "RANK" in os.environ and "WORLD_SIZE" in os.environ


def setup(device: str | None = None) -> DistInfo:
    """Chooses the device and, under torchrun, initializes the process group.

    `device`: "cpu", "cuda", "cuda:N" or None (CUDA when available, else CPU). Under torchrun with
    CUDA each process takes ``cuda:LOCAL_RANK`` and the NCCL backend (``NCCL_NVLS_ENABLE=0`` is set
    unless the environment sets it: NVLink multicast off); on the CPU the gloo backend.
    MASTER_ADDR / MASTER_PORT come from the environment (torchrun sets them).

    Raises:
        RuntimeError: CUDA asked for but not available, or the needed backend is not built in.
    """
    name = device or ("cuda" if torch.cuda.is_available() else "cpu")
    if name.startswith("cuda") and not torch.cuda.is_available():
        raise RuntimeError(f"--device {name}: torch sees no CUDA device")
    if not launched_by_torchrun():
        return DistInfo(0, 1, 0, torch.device(name), False)
    rank, world_size = int(os.environ["RANK"]), int(os.environ["WORLD_SIZE"])
    local_rank = int(os.environ.get("LOCAL_RANK", rank))
    if name.startswith("cuda"):
        os.environ.setdefault("NCCL_NVLS_ENABLE", "0")
        torch.cuda.set_device(local_rank)
        dev, backend = torch.device("cuda", local_rank), "nccl"
    else:
        dev, backend = torch.device("cpu"), "gloo"
    available = dist.is_available() and (dist.is_nccl_available() if backend == "nccl" else dist.is_gloo_available())
    if not available:
        raise RuntimeError(f"torch.distributed backend {backend!r} is not available in this torch build")
    if not dist.is_initialized():
        dist.init_process_group(backend=backend, rank=rank, world_size=world_size)
    return DistInfo(rank, world_size, local_rank, dev, True)


def teardown(info: DistInfo) -> None:
    """Destroys the process group `setup` created (no-op when not distributed)."""
    if info.distributed and dist.is_initialized():
        dist.destroy_process_group()


def all_mean(value: torch.Tensor, info: DistInfo) -> torch.Tensor:
    """The mean of a tensor over the ranks (itself when not distributed); for logging."""
    if not info.distributed:
        return value
    value = value.detach().clone()
    dist.all_reduce(value)
    return value / info.world_size


def parameters_in_sync(module: torch.nn.Module, info: DistInfo) -> bool:
    """Whether every rank holds bitwise the same parameters (True when not distributed): each
    rank's float64 sums of every parameter and of its square are gathered and compared
    (collective: every rank must call it). Buffers are left out: DDP broadcasts rank 0's buffers
    before each forward, after which every rank updates its BatchNorm statistics on its own batch
    (rank 0's, the ones checkpointed, are the run's)."""
    if not info.distributed:
        return True
    tensors = list(module.parameters())
    local = torch.stack([torch.stack([t.detach().double().sum(), t.detach().double().square().sum()])
                         for t in tensors]).to(info.device)
    gathered = [torch.empty_like(local) for _ in range(info.world_size)]
    dist.all_gather(gathered, local)
    return all(torch.equal(gathered[0], g) for g in gathered[1:])
