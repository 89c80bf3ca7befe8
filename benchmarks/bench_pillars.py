"""Microbenchmarks of the pillar ops (docs/design.md §3-§6) at paper scale, fused beside the torch reference.

Data: the seeded synthetic nuScenes-like clouds `synthetic_lidar(10, seed=0)` (~267k points) and
`synthetic_lidar(5, seed=0)` (~134k), on the paper's pillar grid: 0.2 x 0.2 x 8 m cells over
[-51.2, -51.2, -5, 51.2, 51.2, 3] (512 x 512 x 1), 32 points per pillar, 20000 pillars.

Every timed variant is first checked against the reference on the same input (bitwise for
voxelization and scatter, allclose for the float chains) and its output is checked to be non-zero,
so a fast kernel that computes nothing cannot pass. "bytes" is the minimum traffic of the op: its
inputs read once and its outputs written once (formulas per op below); GB/s = bytes / median time
is the distance to the memory-bandwidth limit. Intermediates a fused kernel avoids are NOT counted,
so the references get a GB/s figure on the same scale (what they would need if they were optimal).
"""
from __future__ import annotations

import math
import sys
from typing import Any, Callable

import torch
import torch.nn as nn
import torch.nn.functional as F

from livip3d import ops
from livip3d import reference as ref
from livip3d.data import synthetic_lidar

from . import timing
from .timing import OpBench, report, tensor_bytes

VOXEL_SIZE = (0.2, 0.2, 8.0)
POINT_CLOUD_RANGE = (-51.2, -51.2, -5.0, 51.2, 51.2, 3.0)
MAX_POINTS = 32
MAX_VOXELS = 20000
PFN_CHANNELS = 64
NX, NY = 512, 512
SWEEPS = (10, 5)
TARGET_CLOUD = "10 sweeps"  # the performance targets are stated for the 10-sweep cloud
SPCONV_LABEL = "spconv PointToVoxel (hash order)"  # not first-come: its note says how far it overlaps


def _log(message: str) -> None:
    # Progress goes to stderr so stdout stays the report (header, table, notes).
    print(f"[pillars] {message}"[:120], file=sys.stderr, flush=True)  # progress, beside the table on stdout


def _nonzero(*tensors: torch.Tensor) -> bool:
    return all(bool((t != 0).any()) for t in tensors)


def _close(fused: torch.Tensor, expected: torch.Tensor) -> tuple[bool, float]:
    """allclose at float32 accuracy scaled to the output's magnitude; also the max abs error.

    The chains sum 10 products of inputs up to ~255 (intensity) per output, so absolute errors of
    a few float32 ulps of the largest output are expected; rtol alone would fail near zero.
    """
    scale = float(expected.abs().max()) if expected.numel() else 0.0
    err = float((fused.double() - expected.double()).abs().max()) if expected.numel() else 0.0
    ok = torch.allclose(fused, expected, rtol=1e-4, atol=1e-5 * max(scale, 1.0))
    return bool(ok), err


# --- hard voxelization -------------------------------------------------------------------------

def _bench_hard_voxelize(points: torch.Tensor, context: dict, device: torch.device, quick: bool) -> list[dict]:
    args = (VOXEL_SIZE, POINT_CLOUD_RANGE, MAX_POINTS, MAX_VOXELS)
    fused = ops.hard_voxelize(points, *args)
    expected = ref.hard_voxelize(points, *args)
    agrees = all(torch.equal(a, b) for a, b in zip(fused, expected)) and _nonzero(fused[0])
    # Minimum bytes: read the N x C points once; write the outputs once: voxels M x P x C (zero
    # padding included: it is part of the output), coors M x 3 int32, num_points M int32.
    bench = OpBench("hard_voxelize", context, device, quick, tensor_bytes(points, fused), log=_log)
    bench.add("reference", lambda: ref.hard_voxelize(points, *args), None)
    bench.add("fused", lambda: ops.hard_voxelize(points, *args), agrees)

    static = ops.hard_voxelize_static(points, *args)
    m = int(static[3].sum())
    static_agrees = (
        m == fused[0].shape[0]
        and all(torch.equal(a[:m], b) for a, b in zip(static[:3], fused))
        and not bool(static[0][m:].any()) and bool((static[1][m:] == -1).all()) and not bool(static[2][m:].any())
        and _nonzero(static[0])
    )
    # Same formula; its outputs are max_voxels rows (here M == max_voxels) plus num_voxels (B int32).
    bench.add("fused static (no sync)", lambda: ops.hard_voxelize_static(points, *args), static_agrees,
              bytes_moved=tensor_bytes(points, static))

    _bench_spconv(points, fused, bench, device)
    return bench.finish()


def _bench_spconv(points: torch.Tensor, fused: tuple, bench: OpBench, device: torch.device) -> None:
    """The public peer, when installed. Not first-come (hash order), so "agrees" is not asked; the
    row notes how many of its cells the first-come output also holds (both drop ~1/3 of the
    non-empty pillars at the 20000 cap, but different ones)."""
    try:
        from spconv.pytorch.utils import PointToVoxel
    except Exception as error:  # ImportError, or a broken binary raising at import
        bench.skip(SPCONV_LABEL, f"spconv not importable ({type(error).__name__}: {error})")
        return
    try:
        generator = PointToVoxel(
            vsize_xyz=list(VOXEL_SIZE), coors_range_xyz=list(POINT_CLOUD_RANGE),
            num_point_features=points.shape[1], max_num_voxels=MAX_VOXELS,
            max_num_points_per_voxel=MAX_POINTS, device=device,
        )
        voxels, coors, num = generator(points)
        if not _nonzero(voxels):
            bench.skip(SPCONV_LABEL, "spconv returned all-zero voxels; not timed")
            return

        def key(c: torch.Tensor) -> torch.Tensor:  # (z, y, x) -> linear cell
            c = c.long()
            return (c[:, 0] * NY + c[:, 1]) * NX + c[:, 2]

        overlap = float(torch.isin(key(coors), key(fused[1])).float().mean())
        bench.add(SPCONV_LABEL, lambda: generator(points), None, peer=True, pillars=int(voxels.shape[0]),
                  note=f"{voxels.shape[0]} voxels; {overlap:.0%} of its cells are in the first-come output")
    except Exception as error:
        bench.skip(SPCONV_LABEL, f"spconv PointToVoxel failed ({type(error).__name__}: {error})")


# --- PFN + scatter (training path, forward) ----------------------------------------------------

def _pfn(generator: torch.Generator, device: torch.device) -> tuple[nn.Linear, nn.BatchNorm1d]:
    """Linear(10 -> 64, no bias) + BatchNorm1d(64, eps 1e-3) in eval mode with seeded, non-trivial
    running statistics (identity BN would hide a channel mix-up)."""
    linear = nn.Linear(10, PFN_CHANNELS, bias=False)
    norm = nn.BatchNorm1d(PFN_CHANNELS, eps=1e-3, momentum=0.01)
    with torch.no_grad():
        linear.weight.copy_(torch.randn(PFN_CHANNELS, 10, generator=generator) / math.sqrt(10))
        norm.weight.copy_(1 + 0.1 * torch.randn(PFN_CHANNELS, generator=generator))
        norm.bias.copy_(0.1 * torch.randn(PFN_CHANNELS, generator=generator))
        norm.running_mean.copy_(torch.randn(PFN_CHANNELS, generator=generator))
        norm.running_var.copy_(0.5 + torch.rand(PFN_CHANNELS, generator=generator))
    return linear.to(device).eval(), norm.to(device).eval()


def _bench_pfn_scatter(points, voxelized, context, device, quick) -> list[dict]:
    voxels, coors, num_points = voxelized
    linear, norm = _pfn(torch.Generator().manual_seed(1), device)

    def chain(features_fn, scatter_fn) -> Callable[[], torch.Tensor]:
        def fn() -> torch.Tensor:
            with torch.no_grad():
                features = features_fn(voxels, num_points, coors, VOXEL_SIZE, POINT_CLOUD_RANGE)
                x = linear(features)                              # (M, P, 64)
                x = norm(x.permute(0, 2, 1)).permute(0, 2, 1)     # BN over channels, as mmdet3d's PFNLayer
                pillars = F.relu(x).amax(dim=1)                   # max over slots, padded ones included
                return scatter_fn(pillars, coors, (NY, NX))
        return fn

    reference_fn = chain(ref.pillar_features, ref.pillar_scatter)
    fused_fn = chain(ops.pillar_features, ops.pillar_scatter)
    expected, got = reference_fn(), fused_fn()
    agrees, err = _close(got, expected)
    agrees = agrees and _nonzero(got)
    # Minimum bytes: read voxels M x P x C, num_points M, coors M x 3 (int32), the PFN weight
    # 64 x 10 and the 4 BN vectors of 64; write the canvas 64 x 512 x 512 float32 (67 MB, which
    # dominates). The (M, P, 10) features and (M, P, 64) activations are intermediates.
    params = tensor_bytes(linear.weight, norm.weight, norm.bias, norm.running_mean, norm.running_var)
    bench = OpBench("pfn + scatter (fwd)", context, device, quick,
                    tensor_bytes(voxels, num_points, coors, expected) + params, log=_log)
    # The inference form of the same layer: the BatchNorm folded into the weight, then
    # decoration + Linear + ReLU + max in one op (pillar_pfn), then the scatter.
    with torch.no_grad():
        scale = norm.weight * torch.rsqrt(norm.running_var + norm.eps)
        weight, bias = linear.weight * scale[:, None], norm.bias - norm.running_mean * scale

    def folded_fn() -> torch.Tensor:
        pillars = ops.pillar_pfn(voxels, num_points, coors, weight, bias, VOXEL_SIZE, POINT_CLOUD_RANGE)
        return ops.pillar_scatter(pillars, coors, (NY, NX))

    folded_agrees, folded_err = _close(folded_fn(), expected)
    bench.add("reference", reference_fn, None)
    bench.add("fused", fused_fn, agrees, max_abs_err=err)
    bench.add("pillar_pfn (BN folded)", folded_fn, folded_agrees and _nonzero(expected), max_abs_err=folded_err)
    return bench.finish()


# --- fused points -> canvas --------------------------------------------------------------------

def _bench_encode(points, context, device, quick) -> list[dict]:
    generator = torch.Generator().manual_seed(2)
    channels = points.shape[1] + 5
    # Random folded weight and a mixed-sign bias: a positive bias would make ReLU a no-op and an
    # all-negative one could zero the canvas.
    weight = (torch.randn(PFN_CHANNELS, channels, generator=generator) / math.sqrt(channels)).to(device)
    bias = torch.randn(PFN_CHANNELS, generator=generator).to(device)
    args = (weight, bias, VOXEL_SIZE, POINT_CLOUD_RANGE, MAX_POINTS, MAX_VOXELS)
    expected = ref.pillar_encode(points, *args)
    got = ops.pillar_encode(points, *args)
    agrees, err = _close(got, expected)
    agrees = agrees and _nonzero(got)
    # Minimum bytes: read the N x C points, weight F x (C + 5) and bias F once; write the canvas
    # B x F x 512 x 512 float32. Voxels, features and activations never need to exist.
    bench = OpBench("pillar_encode (points->canvas)", context, device, quick,
                    tensor_bytes(points, weight, bias, expected), log=_log)
    bench.add("reference", lambda: ref.pillar_encode(points, *args), None)
    bench.add("fused", lambda: ops.pillar_encode(points, *args), agrees, max_abs_err=err)
    return bench.finish()


# --- pillar_scatter forward + backward ---------------------------------------------------------

def _bench_scatter(coors, context, device, quick) -> list[dict]:
    generator = torch.Generator().manual_seed(3)
    m = coors.shape[0]
    features = torch.randn(m, PFN_CHANNELS, generator=generator).to(device).requires_grad_()
    # A random upstream gradient, so the backward check compares real values, not ones.
    grad_canvas = torch.randn(1, PFN_CHANNELS, NY, NX, generator=generator).to(device)

    def step(scatter: Callable) -> Callable[[], tuple[torch.Tensor, torch.Tensor]]:
        def fn():
            with torch.enable_grad():
                canvas = scatter(features, coors, (NY, NX))
                (grad,) = torch.autograd.grad(canvas, features, grad_canvas)
            return canvas, grad
        return fn

    reference_fn, fused_fn = step(ref.pillar_scatter), step(ops.pillar_scatter)
    (c_ref, g_ref), (c_got, g_got) = reference_fn(), fused_fn()
    # Scatter and its gather backward copy values: they must agree to the bit.
    agrees = torch.equal(c_got, c_ref) and torch.equal(g_got, g_ref) and _nonzero(c_got, g_got)
    # Minimum bytes: forward reads features M x F and coors M x 3 int32, writes the canvas
    # B x F x 512 x 512; backward reads only the M x F gradient entries at the pillars' cells (a
    # gather; the rest of the canvas gradient is irrelevant) plus coors again, and writes the M x F
    # feature gradient.
    fwd = tensor_bytes(features, coors, c_ref)
    bwd = tensor_bytes(g_ref, coors, g_ref)
    bench = OpBench("pillar_scatter (fwd+bwd)", context, device, quick, fwd + bwd, log=_log)
    bench.add("reference", reference_fn, None)
    bench.add("fused", fused_fn, agrees)
    return bench.finish()


# --- driver ------------------------------------------------------------------------------------

def _targets(rows: list[dict], device: torch.device) -> None:
    """Marks the fused rows that have a stated performance target (10-sweep cloud only)."""
    def find(op: str, variant: str) -> dict | None:
        return next((r for r in rows if r.get("op") == op and r.get("variant") == variant
                     and r.get("cloud") == TARGET_CLOUD and "median_ms" in r), None)

    for op, cuda_ms in (("hard_voxelize", 0.10), ("pillar_encode (points->canvas)", 0.20)):
        row = find(op, "fused")
        if row is None:
            continue
        if device.type == "cuda":
            text, met = f"<= {cuda_ms:.2f} ms on H100", row["median_ms"] <= cuda_ms
            if op == "hard_voxelize":
                peer = find(op, SPCONV_LABEL)
                if peer is not None:
                    ratio = peer["median_ms"] / row["median_ms"]
                    text += f" and >= 2x spconv (got {ratio:.2f}x)"
                    met = met and ratio >= 2
                else:
                    text += " and >= 2x spconv (spconv not run)"
            if "H100" not in torch.cuda.get_device_name(device):
                text += f" [measured on {torch.cuda.get_device_name(device)}, not an H100]"
        else:
            speedup = row.get("speedup") or float("nan")
            text, met = f">= 5x the torch reference on CPU (got {speedup:.2f}x)", speedup >= 5
        row["target"], row["target_met"] = text, bool(met)


def groups(device: torch.device | str) -> int:
    """How many timed groups `run` reports (the command line's progress count)."""
    return 4 * len(SWEEPS) if timing.FULL else 3


def run(device: torch.device | str, quick: bool) -> list[dict[str, Any]]:
    """All pillar benchmarks on `device`; one dict per (op, variant, cloud), plus info rows."""
    device = torch.device(device)
    rows: list[dict[str, Any]] = []
    for sweeps in SWEEPS if timing.FULL else SWEEPS[:1]:  # the target cloud first
        points = synthetic_lidar(sweeps, seed=0).to(device)
        cloud = f"{sweeps} sweeps"
        # Non-empty pillars before the max_voxels cap, from the reference's cell assignment.
        cells = ref.voxel_cells(points, VOXEL_SIZE, POINT_CLOUD_RANGE)
        nonempty = int(torch.unique(cells[cells >= 0]).numel())
        inside = int((cells >= 0).sum())
        voxelized = ops.hard_voxelize(points, VOXEL_SIZE, POINT_CLOUD_RANGE, MAX_POINTS, MAX_VOXELS)
        m = int(voxelized[0].shape[0])
        kept = int(voxelized[2].sum())
        rows.append(dict(info=f"{cloud}: {points.shape[0]} points ({inside} in range), {nonempty} non-empty "
                              f"pillars before the cap, {m} kept (max_voxels {MAX_VOXELS}) holding {kept} points "
                              f"(max_points {MAX_POINTS})",
                         cloud=cloud, points=int(points.shape[0]), points_in_range=inside,
                         pillars_nonempty=nonempty, pillars_kept=m, points_kept=kept))
        report(rows[-1:])
        context = dict(cloud=cloud, points=int(points.shape[0]), pillars=m)
        rows += _bench_hard_voxelize(points, context, device, quick)
        if timing.FULL:  # the training chain is mostly torch's own Linear/BN/amax: slow on a CPU, --full only
            rows += _bench_pfn_scatter(points, voxelized, context, device, quick)
        rows += _bench_encode(points, context, device, quick)
        rows += _bench_scatter(voxelized[1], context, device, quick)
    _targets(rows, device)
    return rows
