"""Where the GPU time of each fused op goes: per-kernel CUDA time under torch.profiler.

    python tools/profile_ops.py [--iters 20] [--warmup 5] [--ops pillars,bev,multi_camera]

For each scenario (the benchmarks' paper-shaped inputs) the op runs `iters` times after a warm-up
and the table lists every kernel launched, its calls per step and its mean GPU time per call, plus
the step's GPU busy time (sum over kernels and memsets). The L2 is not flushed, so the times are
a little below the benchmarks' cold-cache medians; the host's overhead is not in them.
"""
from __future__ import annotations

import argparse
import os
import sys
from collections import defaultdict
from typing import Callable

import torch
from torch.profiler import ProfilerActivity, profile

sys.path.insert(0, os.path.join(os.path.dirname(os.path.abspath(__file__)), ".."))

from benchmarks import bench_bev, bench_multi_camera, bench_pillars  # noqa: E402
from livip3d import ops  # noqa: E402
from livip3d.data import synthetic_lidar  # noqa: E402


def _scenarios_pillars(device: torch.device) -> dict[str, Callable]:
    points = synthetic_lidar(10, seed=0).to(device)
    args = (bench_pillars.VOXEL_SIZE, bench_pillars.POINT_CLOUD_RANGE, bench_pillars.MAX_POINTS,
            bench_pillars.MAX_VOXELS)
    g = torch.Generator().manual_seed(2)
    channels = points.shape[1] + 5
    weight = (torch.randn(bench_pillars.PFN_CHANNELS, channels, generator=g) / channels ** 0.5).to(device)
    bias = torch.randn(bench_pillars.PFN_CHANNELS, generator=g).to(device)
    return {
        "hard_voxelize (10 sweeps)": lambda: ops.hard_voxelize(points, *args),
        "hard_voxelize_static (10 sweeps)": lambda: ops.hard_voxelize_static(points, *args),
        "pillar_encode (10 sweeps)": lambda: ops.pillar_encode(points, weight, bias, *args),
    }


def _scenarios_bev(device: torch.device) -> dict[str, Callable]:
    inputs = bench_bev._inputs(device)
    inputs[0] = inputs[0].contiguous(memory_format=torch.channels_last)
    forward = bench_bev._attention(inputs, ops.bev_deformable_attention)
    leaves = [t.detach().clone().requires_grad_() for t in inputs]
    step = bench_bev._with_backward(bench_bev._attention(leaves, ops.bev_deformable_attention), leaves)
    return {"bev_deformable_attention fwd (channels-last)": forward,
            "bev_deformable_attention fwd+bwd (channels-last)": step}


def _scenarios_multi_camera(device: torch.device) -> dict[str, Callable]:
    inputs = bench_multi_camera.make_inputs(900, device)
    return {"multi_camera_sample fwd (Nq 900)": bench_multi_camera._step(bench_multi_camera.fused, inputs, False),
            "multi_camera_sample fwd+bwd (Nq 900)": bench_multi_camera._step(bench_multi_camera.fused, inputs, True)}


SCENARIOS = {"pillars": _scenarios_pillars, "bev": _scenarios_bev, "multi_camera": _scenarios_multi_camera}


def profile_step(name: str, fn: Callable, iters: int, warmup: int) -> None:
    for _ in range(warmup):
        fn()
    torch.cuda.synchronize()
    with profile(activities=[ProfilerActivity.CUDA]) as prof:
        for _ in range(iters):
            fn()
        torch.cuda.synchronize()
    totals: dict[str, list[float]] = defaultdict(lambda: [0.0, 0])
    for event in prof.events():
        if event.device_type != torch.autograd.DeviceType.CUDA:
            continue
        entry = totals[event.name]
        entry[0] += event.device_time  # us
        entry[1] += 1
    busy = sum(t for t, _ in totals.values()) / iters
    print(f"\n## {name}: GPU busy {busy:.1f} us per step ({iters} steps)")
    print(f"{'us/step':>8} {'calls':>5} {'us/call':>8}  kernel")
    for kernel, (total, count) in sorted(totals.items(), key=lambda kv: -kv[1][0]):
        print(f"{total / iters:8.1f} {count / iters:5.1f} {total / count:8.2f}  {kernel[:110]}")


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--iters", type=int, default=20)
    parser.add_argument("--warmup", type=int, default=5, help="untimed calls before the profiled ones")
    parser.add_argument("--ops", default="pillars,bev,multi_camera")
    args = parser.parse_args()
    if not torch.cuda.is_available():
        print("profile_ops: no CUDA device", file=sys.stderr)
        return 1
    device = torch.device("cuda")
    print(f"# {torch.cuda.get_device_name()}, torch {torch.__version__}")
    for group in args.ops.split(","):
        for name, fn in SCENARIOS[group](device).items():
            profile_step(name, fn, args.iters, args.warmup)
    return 0


if __name__ == "__main__":
    sys.exit(main())
