"""`torch.distributed` for livip3d: the set-up `livip3d.train` uses, the cross-rank checks, and
the DDP training check of the tiny model (docs/contributing.md §4).

Set-up: `setup` initializes the process group when launched by ``torchrun`` (RANK and WORLD_SIZE
in the environment) and is a no-op otherwise; NCCL on CUDA devices, gloo on the CPU. NVLink
multicast is kept off (`multicast_off`: ``NCCL_NVLS_ENABLE=0`` and friends, unless the environment
sets them) before any process group exists: on the shared multi-GPU machines a program using it
can take the host's GPUs out of service.

The DDP check (`check_training`, what ``tools/multi_gpu_check.sh`` runs): one process per device,
every rank trains the tiny model on its own synthetic clips (seeds differ per rank); DDP averages
the gradients, so the ranks' parameters must stay identical, bit for bit. At the end the ranks
compare their parameters (all_gather), gather their loss and step-time histories, and rank 0
prints one ``CHECK <name>: PASS|FAIL (...)`` line per check and writes a JSON report.

    torchrun --nproc_per_node=2 -m livip3d.training.distributed --steps 300 --json ddp2.json   # NCCL on GPUs
    torchrun --nproc_per_node=1 -m livip3d.training.distributed --steps 300 --json ddp1.json   # the 1-GPU baseline
    python -m livip3d.training.distributed --device cpu --steps 3                              # one CPU process

`spawn_worker` is the same check as a `torch.multiprocessing.spawn` target (tests/test_ddp_gloo.py).
Exit status of the entry point: 0 when every check passed, 1 when one failed, 2 for a device that
is not there.
"""
from __future__ import annotations

import argparse
import json
import math
import os
import socket
import statistics
import sys
import time
from dataclasses import dataclass
from typing import Callable, Sequence

import torch
import torch.distributed as dist
from torch.nn.parallel import DistributedDataParallel

__all__ = ["DistInfo", "MULTICAST_OFF", "multicast_off", "free_port", "launched_by_torchrun", "setup", "teardown",
           "all_mean", "gather_floats", "flat_parameters", "compare_across_ranks", "parameters_in_sync",
           "synthetic_clips", "check_training", "failed", "summary_lines", "spawn_worker", "main"]

MULTICAST_OFF = {"NCCL_NVLS_ENABLE": "0", "TORCH_SYMM_MEM_DISABLE_MULTICAST": "1", "NVSHMEM_DISABLE_NVLS": "1"}


# ------------------------------------------------------------------------------------ set-up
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


def multicast_off() -> None:
    """Keeps NVLink multicast off for this process and its children: sets each variable of
    `MULTICAST_OFF` the environment does not set already."""
    for name, value in MULTICAST_OFF.items():
        os.environ.setdefault(name, value)


def free_port() -> int:
    """A TCP port on localhost that was free a moment ago (for MASTER_PORT)."""
    with socket.socket(socket.AF_INET, socket.SOCK_STREAM) as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def launched_by_torchrun() -> bool:
    """True when RANK and WORLD_SIZE are set (torchrun, or a launcher that sets them)."""
    return "RANK" in os.environ and "WORLD_SIZE" in os.environ


def setup(device: str | None = None) -> DistInfo:
    """Chooses the device and, under torchrun, initializes the process group.

    `device`: "cpu", "cuda", "cuda:N" or None (CUDA when available, else CPU). Under torchrun with
    CUDA each process takes ``cuda:LOCAL_RANK`` and the NCCL backend; on the CPU the gloo backend.
    NVLink multicast is switched off first (`multicast_off`). MASTER_ADDR / MASTER_PORT come from
    the environment (torchrun sets them).

    Raises:
        RuntimeError: CUDA asked for but not available, or the needed backend is not built in.
    """
    name = device or ("cuda" if torch.cuda.is_available() else "cpu")
    if name.startswith("cuda") and not torch.cuda.is_available():
        raise RuntimeError(f"--device {name}: torch sees no CUDA device")
    multicast_off()
    if not launched_by_torchrun():
        return DistInfo(0, 1, 0, torch.device(name), False)
    rank, world_size = int(os.environ["RANK"]), int(os.environ["WORLD_SIZE"])
    local_rank = int(os.environ.get("LOCAL_RANK", rank))
    if name.startswith("cuda"):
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


# ------------------------------------------------------------------------------------ across ranks
def _world() -> int:
    return dist.get_world_size() if dist.is_initialized() else 1


def all_mean(value: torch.Tensor, info: DistInfo) -> torch.Tensor:
    """The mean of a tensor over the ranks (itself when not distributed); for logging."""
    if not info.distributed:
        return value
    value = value.detach().clone()
    dist.all_reduce(value)
    return value / info.world_size


def gather_floats(values: Sequence[float], device) -> list[list[float]]:
    """Every rank's list of floats (all the same length), rank by rank (collective)."""
    local = torch.tensor(list(values), dtype=torch.float64, device=device)
    world = _world()
    if world == 1:
        return [local.tolist()]
    gathered = [torch.empty_like(local) for _ in range(world)]
    dist.all_gather(gathered, local)
    return [g.tolist() for g in gathered]


def flat_parameters(module: torch.nn.Module) -> torch.Tensor:
    """Every parameter of `module`, flattened and concatenated (float32 parameters stay float32)."""
    return torch.cat([p.detach().reshape(-1) for p in module.parameters()])


_SAME_WIDTH_INT = {8: torch.int64, 4: torch.int32, 2: torch.int16, 1: torch.int8}


def compare_across_ranks(tensor: torch.Tensor) -> dict:
    """Whether `tensor` has the same bits on every rank: all_gather, compare each with rank 0's
    (collective: every rank must call it). Returns identical (bool), max_abs_diff (float, over all
    ranks), differing (the differing elements) and numel."""
    world = _world()
    if world == 1:
        return dict(identical=True, max_abs_diff=0.0, differing=0, numel=tensor.numel())
    gathered = [torch.empty_like(tensor) for _ in range(world)]
    dist.all_gather(gathered, tensor.contiguous())
    first = gathered[0]
    max_diff, differing = 0.0, 0
    as_bits = first.is_floating_point()
    for other in gathered[1:]:
        # Bitwise for floating tensors: NaN equals NaN, -0.0 differs from 0.0.
        if as_bits:
            bits = _SAME_WIDTH_INT[first.element_size()]
            unequal = first.view(bits) != other.view(bits)
        else:
            unequal = first != other
        differing += int(unequal.sum())
        if unequal.any():
            max_diff = max(max_diff, float((first.double() - other.double()).abs().max()))
    return dict(identical=differing == 0, max_abs_diff=max_diff, differing=differing, numel=tensor.numel())


def parameters_in_sync(module: torch.nn.Module, info: DistInfo) -> bool:
    """Whether every rank holds bitwise the same parameters (True when not distributed;
    collective: every rank must call it). Buffers are left out: DDP broadcasts rank 0's buffers
    before each forward, after which every rank updates its BatchNorm statistics on its own batch
    (rank 0's, the ones checkpointed, are the run's)."""
    if not info.distributed:
        return True
    return compare_across_ranks(flat_parameters(module).to(info.device))["identical"]


# ------------------------------------------------------------------------------------ the DDP check
def synthetic_clips(rank: int, count: int, frames: int = 3, seed: int = 0, device=None) -> list[list]:
    """`count` clips of `frames` key frames for `rank`: scenes of their own per rank (seeds
    ``seed * 100003 + rank * count + i``), as lists of `Frame` on `device`."""
    from livip3d.data.scenes import clip, make_scene, tiny_config

    clips = []
    for i in range(count):
        scene = make_scene(tiny_config(), seed=seed * 100003 + rank * count + i)
        clip_frames = clip(scene, 0, frames).frames
        clips.append([f.to(device) if device is not None else f for f in clip_frames])
    return clips


def _window(steps: int) -> int:
    return max(1, steps // 10)


def check_training(steps: int = 300, clips_per_rank: int = 4, frames: int = 3, lr: float = 1e-3, seed: int = 0,
                   device: torch.device | str | None = None, log_every: int = 0, log: Callable[[str], None] = print,
                   model_overrides: dict | None = None) -> dict:
    """Trains the tiny model with DDP in the current process group (or alone when none is
    initialized) and checks the result; the same dict on every rank.

    Each step every rank runs one of its clips (step modulo `clips_per_rank`), forward, `clip_loss`,
    backward (DDP all-reduces the gradients), AdamW step. Step times are wall-clock per rank,
    synchronized on CUDA, and the step time of a step is the slowest rank's.
    """
    from livip3d.models import build_model, clip_loss

    rank = dist.get_rank() if dist.is_initialized() else 0
    world = _world()
    device = torch.device(device if device is not None else "cpu")
    cuda = device.type == "cuda"
    if cuda:
        torch.cuda.set_device(device)
    clips = synthetic_clips(rank, clips_per_rank, frames, seed, device)
    # The same initial weights on every rank (DDP also broadcasts rank 0's at construction).
    torch.manual_seed(seed)
    model = build_model("tiny", backend="fused", **(model_overrides or {})).to(device).train()
    initial = flat_parameters(model).clone()
    # Some parameters (track-query update, its norm) get no gradient on steps without tracks.
    ddp = DistributedDataParallel(model, device_ids=[device.index] if cuda else None,
                                  find_unused_parameters=True) if dist.is_initialized() else model
    optimizer = torch.optim.AdamW(model.parameters(), lr=lr)
    losses, times = [], []
    for step in range(steps):
        clip_frames = clips[step % len(clips)]
        if cuda:
            torch.cuda.synchronize(device)
        start = time.perf_counter()
        model.set_training_step(step)
        outputs = ddp(clip_frames)
        loss = clip_loss(outputs, clip_frames, model.pc_range)["total"]
        optimizer.zero_grad(set_to_none=True)
        loss.backward()
        optimizer.step()
        value = float(loss.detach())  # a host sync
        if cuda:
            torch.cuda.synchronize(device)
        times.append(time.perf_counter() - start)
        losses.append(value)
        if log_every and rank == 0 and (step % log_every == 0 or step == steps - 1):
            log(f"step {step:5d}  loss(rank 0) {value:.4f}  {1e3 * times[-1]:.1f} ms")
    params = flat_parameters(model)
    comparison = compare_across_ranks(params)
    moved = float((params.double() - initial.double()).abs().max()) if steps else 0.0
    all_losses = gather_floats(losses, device)
    all_times = gather_floats(times, device)
    mean_loss = [statistics.fmean(col) for col in zip(*all_losses)] if steps else []
    step_time = [max(col) for col in zip(*all_times)] if steps else []
    warmup = min(10, steps // 5)
    timed = step_time[warmup:] or step_time
    w = _window(steps)
    first = statistics.fmean(mean_loss[:w]) if steps else math.nan
    last = statistics.fmean(mean_loss[-w:]) if steps else math.nan
    checks = {
        "params_identical": dict(passed=comparison["identical"], detail=(
            f"{comparison['differing']} of {comparison['numel']} parameter elements differ across {world} ranks, "
            f"max |diff| {comparison['max_abs_diff']:.3g}; the parameters moved by up to {moved:.3g} from the start")),
        "loss_finite": dict(passed=all(math.isfinite(v) for col in all_losses for v in col),
                            detail=f"{world} ranks x {steps} steps"),
        "params_trained": dict(passed=steps == 0 or moved > 0, detail=f"max |change| {moved:.3g}"),
    }
    if steps >= 20:
        checks["loss_falls"] = dict(passed=last < 0.9 * first, detail=(
            f"mean over ranks, first {w} steps {first:.4f} -> last {w} steps {last:.4f} (ratio {last / first:.3f}, "
            f"needs < 0.9)"))
    else:
        checks["loss_falls"] = dict(passed=None, detail=f"not judged: {steps} steps < 20 "
                                    f"(first {w} {first:.4f} -> last {w} {last:.4f})")
    device_name = torch.cuda.get_device_name(device) if cuda else "cpu"
    return dict(
        world_size=world, rank=rank, backend=dist.get_backend() if dist.is_initialized() else None,
        device=str(device), device_name=device_name, torch=torch.__version__, steps=steps,
        clips_per_rank=clips_per_rank, frames=frames, lr=lr, seed=seed,
        loss_mean=mean_loss, loss_per_rank=all_losses, step_time_s=step_time,
        step_time_median_s=statistics.median(timed) if timed else math.nan,
        step_time_mean_s=statistics.fmean(timed) if timed else math.nan, warmup_steps=warmup,
        loss_first_window=first, loss_last_window=last, params=comparison, checks=checks,
        env={k: os.environ.get(k) for k in MULTICAST_OFF},
    )


def failed(result: dict) -> list[str]:
    """The names of the checks that failed (a check not judged is not a failure)."""
    return [name for name, check in result["checks"].items() if check["passed"] is False]


def summary_lines(result: dict, tag: str = "ddp") -> list[str]:
    words = {True: "PASS", False: "FAIL", None: "SKIP"}
    lines = [f"CHECK {tag} {name}: {words[c['passed']]} ({c['detail']})" for name, c in result["checks"].items()]
    lines.append(f"INFO {tag} world_size={result['world_size']} backend={result['backend']} "
                 f"device={result['device_name']} steps={result['steps']} "
                 f"step_time_median={1e3 * result['step_time_median_s']:.2f} ms "
                 f"(after {result['warmup_steps']} warm-up steps)")
    return lines


def spawn_worker(rank: int, world_size: int, port: int, out_dir: str, kwargs: dict) -> None:
    """A `torch.multiprocessing.spawn` target: joins a gloo group on localhost:`port`, runs
    `check_training(**kwargs)` on the CPU and writes its result to ``out_dir/rank<rank>.json``."""
    os.environ.update(MASTER_ADDR="127.0.0.1", MASTER_PORT=str(port), RANK=str(rank), WORLD_SIZE=str(world_size),
                      LOCAL_RANK=str(rank))
    torch.set_num_threads(1)
    info = setup("cpu")
    try:
        result = check_training(device="cpu", **kwargs)
        with open(os.path.join(out_dir, f"rank{rank}.json"), "w") as f:
            json.dump(result, f)
    finally:
        teardown(info)


def main(argv: Sequence[str] | None = None) -> int:
    parser = argparse.ArgumentParser(prog="python -m livip3d.training.distributed",
                                     description="DDP training check of the tiny model (see the module docstring).")
    parser.add_argument("--steps", type=int, default=int(os.environ.get("DDP_STEPS", 300)))
    parser.add_argument("--clips-per-rank", type=int, default=4)
    parser.add_argument("--frames", type=int, default=3, help="key frames per clip")
    parser.add_argument("--lr", type=float, default=1e-3)
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--device", choices=["auto", "cuda", "cpu"], default="auto",
                        help="auto: cuda:LOCAL_RANK when a GPU is visible, else the CPU")
    parser.add_argument("--threads", type=int, default=0, help="torch CPU threads per process (0: torch's default)")
    parser.add_argument("--log-every", type=int, default=25)
    parser.add_argument("--json", help="rank 0 writes the report here")
    parser.add_argument("--tag", default="ddp", help="the name in the CHECK lines")
    args = parser.parse_args(argv)
    if args.threads:
        torch.set_num_threads(args.threads)
    if not launched_by_torchrun():  # not under torchrun: a group of one
        os.environ.update(RANK="0", WORLD_SIZE="1", LOCAL_RANK="0", MASTER_ADDR="127.0.0.1",
                          MASTER_PORT=str(free_port()))
    try:
        info = setup(None if args.device == "auto" else args.device)
    except RuntimeError as error:
        print(error, file=sys.stderr)
        return 2
    try:
        log = (lambda line: print(line, flush=True))
        result = check_training(args.steps, args.clips_per_rank, args.frames, args.lr, args.seed, info.device,
                                args.log_every, log)
        # every rank reaches here (the check ends with collectives): make sure all are done before exit
        dist.barrier()
    finally:
        teardown(info)
    if result["rank"] == 0:
        for line in summary_lines(result, args.tag):
            print(line, flush=True)
        if args.json:
            with open(args.json, "w") as f:
                json.dump(result, f, indent=1)
    return 1 if failed(result) else 0


if __name__ == "__main__":
    sys.exit(main())
