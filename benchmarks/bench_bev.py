"""Microbenchmarks of the deformable BEV ops (docs/design.md §9) at paper scale, fused beside the
torch reference.

Shapes (docs/design.md §1): value 1 x 256 x 256 x 256 (the BEV map), 8 heads of D = 32 channels, 1 centre + 4
offset points per head, the attention MLP 66 -> 32 -> 1, Nq = 900 queries; float32. Inputs are seeded:
reference points uniform over the map, raw offsets N(0, 1) (so tanh spreads the points over the
+-1.5 cell window), weights at nn.Linear-like scales.

Variants: the reference (``livip3d.reference.bev_deformable``, value contiguous, its natural layout);
the fused op on a contiguous map and on a channels-last map (same values: the layout is the
caller's choice, and channels-last makes a head's D channels at one pixel one contiguous read);
``F.grid_sample`` alone (the sampling step of the unfused way, the floor of any pure-torch version);
and the whole LiDAR branch (1x1 conv + GroupNorm over the map, then the attention), reference vs fused.

"bytes" is the minimum traffic: the distinct value bytes the samples touch (the 2 x 2 neighbours of
every sample, each (pixel, head) counted once, D channels), the small inputs and the outputs; for
forward + backward also the value gradient written in full (64 MiB: it must be zeroed) and the input
gradients. GB/s = bytes / median time.
"""
from __future__ import annotations

import sys
from typing import Any, Callable

import torch
import torch.nn as nn
import torch.nn.functional as F

from livip3d import ops
from livip3d import reference as ref
from livip3d.reference.bev_deformable import bev_deformable_grid

from .timing import OpBench, tensor_bytes

BATCH, CHANNELS, HEIGHT, WIDTH = 1, 256, 256, 256
HEADS, POINTS, HIDDEN, QUERIES = 8, 4, 32, 900
HEAD_DIM = CHANNELS // HEADS
OFFSET_SCALE, TEMPERATURE = 1.5, 1.5
TARGETS_CUDA_MS = {"fwd": 0.02, "fwd+bwd": 0.10}
TARGETS_CPU_SPEEDUP = {"fwd": 5.0, "fwd+bwd": 3.0}


def _log(message: str) -> None:
    print(f"[bev] {message}"[:120], file=sys.stderr, flush=True)  # progress, beside the table on stdout


def _inputs(device: torch.device) -> list[torch.Tensor]:
    g = torch.Generator().manual_seed(0)
    d = HEAD_DIM
    tensors = [
        torch.randn(BATCH, CHANNELS, HEIGHT, WIDTH, generator=g),
        torch.rand(BATCH, QUERIES, 2, generator=g),
        torch.randn(BATCH, QUERIES, HEADS, POINTS, 2, generator=g),
        torch.randn(BATCH, QUERIES, CHANNELS, generator=g),
        torch.randn(HIDDEN, 2 * d + 2, generator=g) / (2 * d + 2) ** 0.5,
        0.1 * torch.randn(HIDDEN, generator=g),
        torch.randn(1, HIDDEN, generator=g) / HIDDEN ** 0.5,
        0.1 * torch.randn(1, generator=g),
    ]
    return [t.to(device) for t in tensors]


def _touched_value_bytes(value: torch.Tensor, reference_xy: torch.Tensor, offsets: torch.Tensor) -> int:
    """Distinct (batch, head, pixel) neighbours of all samples x D channels x element size."""
    centre, grid, _ = bev_deformable_grid(reference_xy, offsets, HEIGHT, WIDTH, OFFSET_SCALE)
    points = torch.cat([centre[:, :, None, None, :].expand(-1, -1, HEADS, 1, 2), grid], dim=3)  # (B, Nq, Hh, 1+P, 2)
    x = (((points[..., 0] + 1) * WIDTH - 1) / 2).clamp(0, WIDTH - 1)
    y = (((points[..., 1] + 1) * HEIGHT - 1) / 2).clamp(0, HEIGHT - 1)
    x0, y0 = x.floor().long(), y.floor().long()
    heads = torch.arange(HEADS, device=value.device).view(1, 1, HEADS, 1)
    batch = torch.arange(BATCH, device=value.device).view(BATCH, 1, 1, 1)
    keys = []
    for dy in (0, 1):
        for dx in (0, 1):
            xs, ys = x0 + dx, y0 + dy
            inside = (xs < WIDTH) & (ys < HEIGHT)
            key = ((batch * HEADS + heads) * HEIGHT + ys) * WIDTH + xs
            keys.append(key[inside])
    distinct = int(torch.unique(torch.cat(keys)).numel())
    return distinct * HEAD_DIM * value.element_size()


def _agrees(got: tuple[torch.Tensor, ...], expected: tuple[torch.Tensor, ...]) -> bool:
    """allclose at float32 accuracy for sums of ~3e4 terms (the MLP weight gradients sum over every
    sample; b2's is zero analytically, softmax being shift invariant, and both sides are rounding
    noise), and the fused output not all zero."""
    ok = True
    for a, e in zip(got, expected):
        scale = max(1.0, float(e.abs().max()))
        ok &= bool(torch.allclose(a.float(), e.float(), rtol=1e-4, atol=1e-4 * scale))
        ok &= a.numel() == 1 or bool((a != 0).any())
    return bool(ok)


def _attention(inputs: list[torch.Tensor], fn: Callable) -> Callable[[], tuple[torch.Tensor, torch.Tensor]]:
    return lambda: fn(*inputs, num_heads=HEADS, offset_scale=OFFSET_SCALE, temperature=TEMPERATURE)


def _grid_sample_only(value: torch.Tensor, reference_xy: torch.Tensor, offsets: torch.Tensor) -> Callable:
    """The sampling step of the unfused way: one grid_sample of the per-head map at 1 + P points."""
    centre, grid, _ = bev_deformable_grid(reference_xy, offsets, HEIGHT, WIDTH, OFFSET_SCALE)
    points = torch.cat([centre[:, :, None, None, :].expand(-1, -1, HEADS, 1, 2), grid], dim=3)
    per_head_grid = points.permute(0, 2, 1, 3, 4).reshape(BATCH * HEADS, QUERIES, 1 + POINTS, 2).contiguous()
    per_head_value = value.reshape(BATCH * HEADS, HEAD_DIM, HEIGHT, WIDTH)
    return lambda: F.grid_sample(per_head_value, per_head_grid, mode="bilinear", padding_mode="border",
                                 align_corners=False)


def _with_backward(forward: Callable, leaves: list[torch.Tensor], seed: int = 1) -> Callable:
    """forward() then the gradients of every leaf for fixed upstream gradients (nothing accumulates)."""
    outputs = forward()
    outputs = outputs if isinstance(outputs, tuple) else (outputs,)
    g = torch.Generator().manual_seed(seed)
    upstream = [torch.randn(o.shape, generator=g).to(o.device, o.dtype) for o in outputs]

    def step():
        out = forward()
        out = out if isinstance(out, tuple) else (out,)
        return torch.autograd.grad(out, leaves, upstream)

    return step


def _bench_attention(device: torch.device, quick: bool) -> list[dict[str, Any]]:
    inputs = _inputs(device)
    value, reference_xy, offsets = inputs[:3]
    value_cl = value.contiguous(memory_format=torch.channels_last)
    touched = _touched_value_bytes(value, reference_xy, offsets)
    small = tensor_bytes(inputs[1:])
    outputs = 2 * BATCH * QUERIES * CHANNELS * value.element_size()
    context = dict(cloud=f"Nq {QUERIES}, map {CHANNELS}x{HEIGHT}x{WIDTH}")
    rows: list[dict[str, Any]] = [dict(info=f"bev attention: value {BATCH}x{CHANNELS}x{HEIGHT}x{WIDTH} float32, "
                                            f"{QUERIES} queries x {HEADS} heads x (1 + {POINTS}) points, hidden "
                                            f"{HIDDEN}; the samples touch {touched / 1e6:.2f} MB of distinct value "
                                            f"bytes ({touched / tensor_bytes(value):.1%} of the map)")]

    expected = _attention(inputs, ref.bev_deformable_attention)()
    fwd = OpBench("bev_deformable_attention (fwd)", context, device, quick, touched + small + outputs, log=_log)
    fwd.add("reference", _attention(inputs, ref.bev_deformable_attention), None)
    for name, v in (("fused", value), ("fused, channels-last map", value_cl)):
        args = [v] + inputs[1:]
        fwd.add(name, _attention(args, ops.bev_deformable_attention),
                _agrees(_attention(args, ops.bev_deformable_attention)(), expected))
    fwd.add("F.grid_sample alone (sampling only)", _grid_sample_only(value, reference_xy, offsets), None,
            bytes_moved=touched + BATCH * HEADS * QUERIES * (1 + POINTS) * (HEAD_DIM + 2) * value.element_size())
    rows += fwd.finish()

    grads_bytes = tensor_bytes(value) + small + 2 * outputs  # grad_value in full, input grads, upstream grads
    both = OpBench("bev_deformable_attention (fwd+bwd)", context, device, quick,
                   touched + small + outputs + grads_bytes, log=_log)
    leaves = [t.detach().clone().requires_grad_() for t in inputs]
    expected_grads = _with_backward(_attention(leaves, ref.bev_deformable_attention), leaves)()
    both.add("reference", _with_backward(_attention(leaves, ref.bev_deformable_attention), leaves), None)
    for name, v in (("fused", value), ("fused, channels-last map", value_cl)):
        fused_leaves = [v.detach().clone(memory_format=torch.preserve_format).requires_grad_()] + leaves[1:]
        step = _with_backward(_attention(fused_leaves, ops.bev_deformable_attention), fused_leaves)
        both.add(name, step, _agrees(step(), expected_grads))
    value_leaf = value.detach().clone().requires_grad_()
    both.add("F.grid_sample alone (sampling only)",
             _with_backward(_grid_sample_only(value_leaf, reference_xy, offsets), [value_leaf]), None,
             bytes_moved=touched + 2 * tensor_bytes(value))
    rows += both.finish()
    return rows


class _LidarBranch(nn.Module):
    """The LiDAR branch input side of docs/design.md §12.3: value = GroupNorm(Conv1x1(BEV map)),
    then the attention."""

    def __init__(self, attention: Callable):
        super().__init__()
        self.proj = nn.Conv2d(CHANNELS, CHANNELS, 1)
        self.norm = nn.GroupNorm(32, CHANNELS)
        self.attention = attention

    def forward(self, bev, reference_xy, offsets, query, w1, b1, w2, b2):
        value = self.norm(self.proj(bev))
        return self.attention(value, reference_xy, offsets, query, w1, b1, w2, b2, num_heads=HEADS,
                              offset_scale=OFFSET_SCALE, temperature=TEMPERATURE)


def _bench_branch(device: torch.device, quick: bool) -> list[dict[str, Any]]:
    inputs = _inputs(device)
    torch.manual_seed(0)
    reference_branch = _LidarBranch(ref.bev_deformable_attention).to(device)
    fused_branch = _LidarBranch(ops.bev_deformable_attention).to(device)
    fused_branch.load_state_dict(reference_branch.state_dict())
    fused_branch = fused_branch.to(memory_format=torch.channels_last)
    bev_cl = inputs[0].contiguous(memory_format=torch.channels_last)
    # conv + GroupNorm read and write the map: 2 reads + 2 writes of 64 MiB at least, plus the attention.
    context = dict(cloud=f"Nq {QUERIES}, map {CHANNELS}x{HEIGHT}x{WIDTH}")
    rows = []
    with torch.no_grad():
        expected = reference_branch(*inputs)
        fwd = OpBench("lidar branch: conv1x1 + GN + attention (fwd)", context, device, quick,
                      4 * tensor_bytes(inputs[0]), log=_log)
        fwd.add("reference", lambda: reference_branch(*inputs), None)
        fwd.add("fused, channels-last map", lambda: fused_branch(bev_cl, *inputs[1:]),
                _agrees(fused_branch(bev_cl, *inputs[1:]), expected))
        rows += fwd.finish()
    params = list(reference_branch.parameters())
    fused_params = list(fused_branch.parameters())
    leaves = [t.detach().clone().requires_grad_() for t in inputs[1:]]
    ref_step = _with_backward(lambda: reference_branch(inputs[0], *leaves), params + leaves)
    fused_step = _with_backward(lambda: fused_branch(bev_cl, *leaves), fused_params + leaves)
    both = OpBench("lidar branch: conv1x1 + GN + attention (fwd+bwd)", context, device, quick,
                   8 * tensor_bytes(inputs[0]), log=_log)
    both.add("reference", ref_step, None)
    both.add("fused, channels-last map", fused_step, _agrees(fused_step(), ref_step()))
    rows += both.finish()
    return rows


def _bench_sample(device: torch.device, quick: bool) -> list[dict[str, Any]]:
    inputs = _inputs(device)
    value, reference_xy, offsets = inputs[:3]
    centre, grid, _ = bev_deformable_grid(reference_xy, offsets, HEIGHT, WIDTH, OFFSET_SCALE)
    points = torch.cat([centre[:, :, None, None, :].expand(-1, -1, HEADS, 1, 2), grid], dim=3).contiguous()
    value_cl = value.contiguous(memory_format=torch.channels_last)
    touched = _touched_value_bytes(value, reference_xy, offsets)
    out_bytes = points.numel() // 2 * HEAD_DIM * value.element_size()
    context = dict(cloud=f"{QUERIES}x{HEADS}x{1 + POINTS} samples")
    value_leaf = value.detach().clone().requires_grad_()
    value_cl_leaf = value_cl.detach().clone(memory_format=torch.preserve_format).requires_grad_()
    grid_leaf = points.detach().clone().requires_grad_()
    ref_step = _with_backward(lambda: ref.bev_sample(value_leaf, grid_leaf, HEADS), [value_leaf, grid_leaf])
    fused_step = _with_backward(lambda: ops.bev_sample(value_cl_leaf, grid_leaf, HEADS), [value_cl_leaf, grid_leaf])
    bench = OpBench("bev_sample (fwd+bwd)", context, device, quick,
                    touched + tensor_bytes(points) * 2 + 2 * out_bytes + tensor_bytes(value), log=_log)
    bench.add("reference", ref_step, None)
    bench.add("fused, channels-last map", fused_step, _agrees(fused_step(), ref_step()))
    return bench.finish()


def _targets(rows: list[dict[str, Any]], device: torch.device) -> None:
    for kind in ("fwd", "fwd+bwd"):
        row = next((r for r in rows if r.get("op") == f"bev_deformable_attention ({kind})"
                    and r.get("variant") == "fused, channels-last map"), None)
        if row is None:
            continue
        if device.type == "cuda":
            limit = TARGETS_CUDA_MS[kind]
            text, met = f"<= {limit:.2f} ms on H100", row["median_ms"] <= limit
            if "H100" not in torch.cuda.get_device_name(device):
                text += f" [measured on {torch.cuda.get_device_name(device)}, not an H100]"
        else:
            want = TARGETS_CPU_SPEEDUP[kind]
            speedup = row.get("speedup") or float("nan")
            text, met = f">= {want:g}x the torch reference on CPU (got {speedup:.2f}x)", speedup >= want
        row["target"], row["target_met"] = text, bool(met)


def groups(device: torch.device | str) -> int:
    """How many timed groups `run` reports (the command line's progress count)."""
    return 5


def run(device: torch.device | str, quick: bool) -> list[dict[str, Any]]:
    """The deformable BEV benchmarks on `device`: attention fwd and fwd+bwd, the LiDAR branch, bev_sample."""
    device = torch.device(device)
    rows = _bench_attention(device, quick)
    rows += _bench_branch(device, quick)
    rows += _bench_sample(device, quick)
    _targets(rows, device)
    return rows
