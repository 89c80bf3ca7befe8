"""One training step of the Li-ViP3D++ model: time, peak memory and where the GPU time goes.

A step is what ``livip3d.train`` does per clip: the model in training mode on a clip of key
frames (tracks follow the ground-truth assignment), `clip_loss`, ``backward``, one AdamW step
(``livip3d.train.make_optimizer``: fused on CUDA).
CUDA: the paper model (``build_model("paper")``) on a 3-frame clip of a synthetic paper-shaped
scene (6 cameras at ``--size``, 10-sweep LiDAR), fused backend against the reference backend,
each under ``torch.autocast("cuda", torch.bfloat16)`` and in fp32 with TF32 on, timed
interleaved (CUDA events around whole steps, medians). Peak memory is
``torch.cuda.max_memory_allocated`` over the timed steps of one variant, with the model, its
gradients and the AdamW state counted in. ``--profile`` adds, for one fused bf16 step, its kernel
time against its wall time, the aten calls and launches the host made, its host syncs by source
line and its top CUDA kernels (torch.profiler). CPU: the tiny model on a tiny scene, a smoke run of the same code.

    python -m benchmarks.bench_train                       # on CUDA when there is a GPU
    python -m benchmarks.bench_train --size 544x900 --profile --json train.json
"""
from __future__ import annotations

import argparse
import contextlib
import json
import statistics
import sys
import time
from typing import Any

import torch

from livip3d.data import make_scene, paper_config, tiny_config
from livip3d.models import build_model, clip_loss
from livip3d.train import make_optimizer

VARIANTS = (("fused", "bf16"), ("reference", "bf16"), ("fused", "fp32"), ("reference", "fp32"))
TARGET_SPEEDUP, TARGET_MEMORY = 2.0, 0.6  # fused bf16 against reference bf16: >= 2x faster, <= 0.6x memory


def _log(message: str) -> None:
    print(f"[train] {message}", file=sys.stderr, flush=True)


def _precision(device: torch.device, precision: str):
    if precision == "bf16":
        return torch.autocast(device.type, torch.bfloat16)
    return contextlib.nullcontext()


class _Case:
    def __init__(self, device: torch.device, image_size: tuple[int, int], clip_length: int):
        name = "paper" if device.type == "cuda" else "tiny"
        config = (paper_config if name == "paper" else tiny_config)(num_frames=clip_length, image_size=image_size)
        self.frames = [f.to(device) for f in make_scene(config, seed=0).frames[:clip_length]]
        torch.manual_seed(0)
        self.model = build_model(name, backend="fused").to(device).train()
        self.optimizer = make_optimizer(self.model, lr=1e-4, weight_decay=0.01)  # livip3d.train's: fused on CUDA
        self.device, self.name = device, name
        points = sum(len(f.points) for f in self.frames) // len(self.frames)
        self.label = (f"{name}, {clip_length}-frame clip, 6 cameras {image_size[1]}x{image_size[0]}, "
                      f"~{points} points per frame")

    def step(self, backend: str, precision: str) -> float:
        model = self.model
        model.set_backend(backend)
        with _precision(self.device, precision):
            losses = clip_loss(model(self.frames), self.frames, model.pc_range)
        self.optimizer.zero_grad(set_to_none=True)
        losses["total"].backward()
        self.optimizer.step()
        return float(losses["total"].detach())


def _time_steps(case: _Case, backend: str, precision: str, steps: int) -> tuple[list[float], float]:
    cuda = case.device.type == "cuda"
    times = []
    if cuda:
        torch.cuda.synchronize(case.device)
        torch.cuda.reset_peak_memory_stats(case.device)
    for _ in range(steps):
        if cuda:
            start, end = torch.cuda.Event(enable_timing=True), torch.cuda.Event(enable_timing=True)
            start.record()
            case.step(backend, precision)
            end.record()
            end.synchronize()
            times.append(start.elapsed_time(end))
        else:
            began = time.perf_counter()
            case.step(backend, precision)
            times.append((time.perf_counter() - began) * 1e3)
    peak = torch.cuda.max_memory_allocated(case.device) / 2**30 if cuda else float("nan")
    return times, peak


def host_summary(events, wall_ms: float) -> str:
    """One line on where a profiled step's time went: kernel time (each kernel counted once, as
    the profiler's device rows), the aten calls and kernel launches the host made, against the
    step's wall time. `events`: ``prof.key_averages()`` of a profile with CUDA activity."""
    kernels = sum(e.self_device_time_total for e in events if e.device_type == torch.autograd.DeviceType.CUDA) / 1e3
    calls = sum(e.count for e in events if e.key.startswith(("aten::", "livip3d::")))
    launches = sum(e.count for e in events if e.key.startswith(("cudaLaunchKernel", "cuLaunchKernel")))
    launch_ms = sum(e.self_cpu_time_total for e in events if e.key.startswith(("cudaLaunchKernel", "cuLaunchKernel"))) / 1e3
    return (f"one step: {wall_ms:.1f} ms wall, {kernels:.1f} ms of kernels; {calls} aten calls (nested ones "
            f"included), {launches} kernel launches ({launch_ms:.1f} ms of host time in the launch calls)")


def _profile(case: _Case, rows: int = 20) -> str:
    from torch.profiler import ProfilerActivity, profile

    from .bench_model import sync_sites

    case.step("fused", "bf16")
    torch.cuda.synchronize(case.device)
    began = time.perf_counter()
    case.step("fused", "bf16")
    torch.cuda.synchronize(case.device)
    wall_ms = (time.perf_counter() - began) * 1e3
    with profile(activities=[ProfilerActivity.CPU, ProfilerActivity.CUDA]) as prof:
        case.step("fused", "bf16")
        torch.cuda.synchronize(case.device)
    events = prof.key_averages()
    sites = sync_sites(lambda: case.step("fused", "bf16"), case.device) or {}
    syncs = f"{sum(sites.values())} host syncs (torch.cuda.set_sync_debug_mode)" + "".join(
        f"\n  {count} x {site}" for site, count in sorted(sites.items(), key=lambda kv: -kv[1])[:12])
    return "\n".join([host_summary(events, wall_ms), syncs,
                      events.table(sort_by="cuda_time_total", row_limit=rows, max_name_column_width=60)])


def run(device: torch.device | str, image_size: tuple[int, int] = (900, 1600), clip_length: int = 3,
        steps: int = 5, rounds: int = 2, profile: bool = False) -> list[dict[str, Any]]:
    """Rows of step time (median ms over ``rounds`` interleaved rounds of ``steps`` steps) and peak memory."""
    device = torch.device(device)
    cuda = device.type == "cuda"
    if not cuda:
        image_size = (96, 160)
    previous = torch.backends.cuda.matmul.allow_tf32, torch.backends.cudnn.allow_tf32, torch.backends.cudnn.benchmark
    torch.backends.cuda.matmul.allow_tf32 = torch.backends.cudnn.allow_tf32 = True
    torch.backends.cudnn.benchmark = True
    try:
        started = time.perf_counter()
        case = _Case(device, image_size, clip_length)
        _log(f"{case.label}: built in {time.perf_counter() - started:.1f} s")
        variants = VARIANTS if cuda else (("fused", "fp32"), ("reference", "fp32"))
        times: dict[tuple[str, str], list[float]] = {v: [] for v in variants}
        peaks: dict[tuple[str, str], float] = {}
        errors: dict[tuple[str, str], str] = {}
        for variant in variants:  # warm-up: cuDNN autotuning, allocator, AdamW state
            try:
                case.step(*variant)
            except Exception as error:  # noqa: BLE001  (e.g. out of memory: reported in the row)
                errors[variant] = f"{type(error).__name__}: {str(error).splitlines()[0][:200]}"
        for round_ in range(rounds):
            for variant in variants:
                if variant in errors:
                    continue
                step_times, peak = _time_steps(case, *variant, steps)
                times[variant] += step_times
                peaks[variant] = max(peaks.get(variant, 0.0), peak)
                _log(f"round {round_ + 1}/{rounds} {variant[0]:9s} {variant[1]}: median "
                     f"{statistics.median(step_times):.1f} ms, peak {peak:.2f} GiB")
        rows: list[dict[str, Any]] = [dict(info=f"training step: {case.label}; forward + clip_loss + backward + "
                                                 f"AdamW; TF32 on in fp32 rows; cudnn.benchmark on")]
        for variant in variants:
            row: dict[str, Any] = dict(op="train step", variant=f"{variant[0]}, {variant[1]}", case=case.label)
            if variant in errors:
                row["skipped"] = errors[variant]
            else:
                row.update(median_ms=statistics.median(times[variant]), min_ms=min(times[variant]),
                           steps=len(times[variant]), peak_gib=peaks[variant] if cuda else None)
            rows.append(row)
        fused, ref = ("fused", "bf16" if cuda else "fp32"), ("reference", "bf16" if cuda else "fp32")
        if fused in peaks and ref in peaks:
            speedup = statistics.median(times[ref]) / statistics.median(times[fused])
            row = dict(op="train step target", variant=f"fused vs reference, {fused[1]}", speedup=speedup,
                       target=f">= {TARGET_SPEEDUP}x the reference step" + (f", peak memory <= {TARGET_MEMORY}x" if cuda else ""))
            met = speedup >= TARGET_SPEEDUP
            if cuda:
                row["memory_ratio"] = peaks[fused] / peaks[ref]
                met = met and row["memory_ratio"] <= TARGET_MEMORY
            row["target_met"] = met
            rows.append(row)
        if profile and cuda and fused not in errors:
            rows.append(dict(info="one fused bf16 training step, profiled (host time, syncs, top CUDA kernels):\n"
                                  + _profile(case)))
        return rows
    finally:
        torch.backends.cuda.matmul.allow_tf32, torch.backends.cudnn.allow_tf32, torch.backends.cudnn.benchmark = previous


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description="Times one training step of the Li-ViP3D++ model (forward, "
                                     "loss, backward, AdamW): the paper model on CUDA, the tiny model on the CPU.")
    parser.add_argument("--device", default=None, help="cpu or cuda (default: cuda when available)")
    parser.add_argument("--size", default="900x1600", help="camera image size HxW on CUDA (default 900x1600)")
    parser.add_argument("--clip-length", type=int, default=3, help="key frames per clip (default 3)")
    parser.add_argument("--steps", type=int, default=5, help="timed steps per variant and round (default 5)")
    parser.add_argument("--rounds", type=int, default=2, help="interleaved rounds over the variants (default 2)")
    parser.add_argument("--profile", action="store_true", help="also where one fused bf16 step's time goes (kernels against wall time, launches, host syncs, top kernels)")
    parser.add_argument("--json", metavar="PATH", help="write the rows as JSON here")
    args = parser.parse_args(argv)
    height, width = (int(v) for v in args.size.lower().split("x"))
    device = args.device or ("cuda" if torch.cuda.is_available() else "cpu")
    rows = run(device, (height, width), args.clip_length, args.steps, args.rounds, args.profile)
    for row in rows:
        if "info" in row:
            print(row["info"])
        else:
            print("  ".join(f"{k}={v:.3f}" if isinstance(v, float) else f"{k}={v}" for k, v in row.items()))
    if args.json:
        with open(args.json, "w") as f:
            json.dump(rows, f, indent=1, default=str)
    return 0


if __name__ == "__main__":
    sys.exit(main())
