"""Microbenchmark of multi_camera_sample (docs/design.md §7) at paper scale, fused beside the torch reference.

Shapes: B = 1, 6 cameras, 4 FPN levels 116x200, 58x100, 29x50, 15x25 (strides 8..64 of the
928 x 1600 padded input), C = 256, float32, Nq = 900 and 300; pixels normalized by the unpadded
900 x 1600 image (as DETR3D does). Seeded synthetic inputs: six nuScenes-like cameras 60 degrees
apart around the ego looking outward, reference points uniform over the nuScenes range in x, y
and at object heights in z, so most queries are seen by one camera and a few by two.

The reference is the pure-torch DETR3D path: its ``feature_sampling`` (every query sampled in
every camera and level, a (B, C, Nq, Ncam, 1, L) tensor) followed by the masked softmax over the
Ncam * L logits and the weighted sum. Every fused row is first checked against it (allclose,
non-zero output, same mask; for the backward, every gradient).

"bytes" is the minimum traffic of the op: forward, the feature values it must touch (the bilinear
corners inside the map of every valid (query, camera, level) entry, C channels each), the
reference points, lidar2img, logits and image sizes read once, the output and mask written once;
backward, the same reads again plus grad_out, a read and a write of every touched corner of the
feature-map gradient, the full-size zeroing of that gradient (~190 MB: every level of every
camera, whatever is touched) and the logit and point gradients. The reference gets the same
figure, so GB/s compares like with like.
"""
from __future__ import annotations

import math
import sys
from typing import Any, Callable

import torch

from livip3d import ops
from livip3d.reference.multi_camera import detr3d_feature_sampling, detr3d_img_metas

from . import timing
from .timing import measure_interleaved, peak_memory_mib, report

PC_RANGE = (-51.2, -51.2, -5.0, 51.2, 51.2, 3.0)
IMAGE_SIZE = (900.0, 1600.0)  # unpadded: what DETR3D normalizes by
LEVEL_SIZES = ((116, 200), (58, 100), (29, 50), (15, 25))
CAMERAS = 6
CHANNELS = 256
QUERIES = (900, 300)
TARGET_QUERIES = 900
OP = "multi_camera_sample"
REFERENCE = "reference (DETR3D sampling+softmax)"  # DETR3D's feature_sampling, then the masked softmax


def _log(message: str) -> None:
    print(f"[multi_camera] {message}"[:120], file=sys.stderr, flush=True)  # progress, beside the table on stdout


def camera_rig(batch: int = 1) -> torch.Tensor:
    """lidar2img (B, 6, 4, 4) float64 of six pinhole cameras 1.6 m above the ego, yaws 0, 60, ...,
    300 degrees, looking horizontally outward; focal 1266 px, principal point at the centre of the
    1600 x 900 image (horizontal FOV ~64 degrees: neighbours overlap a little)."""
    height, width = IMAGE_SIZE
    mats = []
    for cam in range(CAMERAS):
        yaw = math.radians(60.0 * cam)
        forward = torch.tensor([math.cos(yaw), math.sin(yaw), 0.0], dtype=torch.float64)
        right = torch.tensor([math.sin(yaw), -math.cos(yaw), 0.0], dtype=torch.float64)
        down = torch.linalg.cross(forward, right)
        extrinsic = torch.eye(4, dtype=torch.float64)
        extrinsic[:3, :3] = torch.stack([right, down, forward])  # camera axes: x right, y down, z forward
        extrinsic[:3, 3] = -extrinsic[:3, :3] @ torch.tensor([0.0, 0.0, 1.6], dtype=torch.float64)
        intrinsic = torch.eye(4, dtype=torch.float64)
        intrinsic[0, 0] = intrinsic[1, 1] = 1266.0
        intrinsic[0, 2], intrinsic[1, 2] = width / 2, height / 2
        mats.append(intrinsic @ extrinsic)
    return torch.stack(mats).expand(batch, CAMERAS, 4, 4).contiguous()


def make_inputs(queries: int, device: torch.device, seed: int = 0) -> dict[str, Any]:
    generator = torch.Generator().manual_seed(seed)
    feats = [torch.randn(1, CAMERAS, CHANNELS, h, w, generator=generator).to(device) for h, w in LEVEL_SIZES]
    ref = torch.rand(1, queries, 3, generator=generator)
    ref[..., 2] = 0.3 + 0.45 * ref[..., 2]  # z from -2.6 m to 1.0 m: object heights
    logits = torch.randn(1, queries, CAMERAS * len(LEVEL_SIZES), generator=generator)
    grad_out = torch.randn(1, queries, CHANNELS, generator=generator)
    return dict(mlvl_feats=feats, reference_points=ref.to(device), lidar2img=camera_rig().float().to(device),
                logits=logits.to(device), grad_out=grad_out.to(device))


def detr3d_softmax_reference(mlvl_feats, reference_points, lidar2img, logits) -> tuple[torch.Tensor, torch.Tensor]:
    """DETR3D's feature_sampling, then the masked softmax over the Ncam * L entries of a query and
    the weighted sum: (out (B, Nq, C), mask (B, Nq, Ncam))."""
    img_metas = detr3d_img_metas(lidar2img, IMAGE_SIZE)
    _, sampled, mask = detr3d_feature_sampling(mlvl_feats, reference_points, PC_RANGE, img_metas)
    batch, channels, queries, cams, points, levels = sampled.shape
    sampled = torch.nan_to_num(sampled)
    entry_mask = mask.expand(batch, 1, queries, cams, points, levels).reshape(batch, 1, queries, -1)
    z = logits.view(batch, 1, queries, -1).masked_fill(~entry_mask, -math.inf)
    any_valid = entry_mask.any(-1, keepdim=True)
    weights = torch.softmax(z.masked_fill(~any_valid, 0.0), dim=-1) * entry_mask
    out = (sampled.reshape(batch, channels, queries, -1) * weights).sum(-1)  # (B, C, Nq)
    return out.permute(0, 2, 1), mask.reshape(batch, queries, cams)


def channels_last(level: torch.Tensor) -> torch.Tensor:
    """The same (B, Ncam, C, H, W) values with C innermost (the strides of a (B, Ncam, H, W, C) array)."""
    return level.permute(0, 1, 3, 4, 2).contiguous().permute(0, 1, 4, 2, 3)


def fused(mlvl_feats, reference_points, lidar2img, logits) -> tuple[torch.Tensor, torch.Tensor]:
    return ops.multi_camera_sample(mlvl_feats, reference_points, lidar2img, logits, PC_RANGE, IMAGE_SIZE)


def _step(fn: Callable, inputs: dict[str, Any], backward: bool) -> Callable[[], Any]:
    feats, ref, lidar2img, logits = (inputs[k] for k in ("mlvl_feats", "reference_points", "lidar2img", "logits"))
    if not backward:
        def forward():
            with torch.no_grad():
                return fn(feats, ref, lidar2img, logits)
        return forward
    leaves = [f.detach().requires_grad_() for f in feats] + [ref.detach().requires_grad_(),
                                                             logits.detach().requires_grad_()]

    def forward_backward():
        with torch.enable_grad():
            out, mask = fn(leaves[:-2], leaves[-2], lidar2img, leaves[-1])
            grads = torch.autograd.grad(out, leaves, inputs["grad_out"])
        return out.detach(), mask, grads
    return forward_backward


def _agrees(got, expected, exact) -> tuple[bool, float]:
    """Same mask as the float32 reference, outputs (and gradients) as close to the float64
    reference `exact` as the float32 reference is (within 2x, plus 1e-6 of the scale), non-zero
    outputs. A fixed tolerance against the float32 reference does not work: float32 projections of
    points ~1000 px out differ in their last ulps between any two implementations, which moves
    bilinear weights by a few 1e-5 of the output scale. The error returned is against `exact`."""
    ok = torch.equal(got[1], expected[1]) and bool(got[1].any())
    errors = []
    pairs = [(got[0], expected[0], exact[0])]
    if len(got) > 2:
        pairs += list(zip(got[2], expected[2], exact[2]))
    for a, e, x in pairs:
        scale = max(1.0, float(x.abs().max()))
        error = float((a.double() - x).abs().max()) / scale
        reference_error = float((e.double() - x).abs().max()) / scale
        errors.append(error)
        ok = ok and bool((e != 0).any()) and error <= 2 * reference_error + 1e-6
    return bool(ok), max(errors)


def _in_float64(inputs: dict[str, Any]) -> dict[str, Any]:
    """The same inputs in float64, for the exact reference of the agreement check."""
    return dict(mlvl_feats=[f.double() for f in inputs["mlvl_feats"]],
                reference_points=inputs["reference_points"].double(),
                lidar2img=camera_rig().to(inputs["lidar2img"].device), logits=inputs["logits"].double(),
                grad_out=inputs["grad_out"].double())


def bytes_moved(inputs: dict[str, Any], mask: torch.Tensor, backward: bool) -> int:
    feats, ref = inputs["mlvl_feats"], inputs["reference_points"]
    elem = feats[0].element_size()
    with torch.no_grad():
        grid = _valid_grids(inputs)  # (B, Nq, Ncam, 2), NaN where invalid
        corners = 0
        for f in feats:
            height, width = f.shape[3], f.shape[4]
            x = (grid[..., 0] + 1) * width / 2 - 0.5
            y = (grid[..., 1] + 1) * height / 2 - 0.5
            x0, y0 = torch.floor(x), torch.floor(y)
            for dx in (0, 1):
                for dy in (0, 1):
                    inside = (x0 + dx >= 0) & (x0 + dx < width) & (y0 + dy >= 0) & (y0 + dy < height)
                    corners += int(inside.sum())
    touched = corners * CHANNELS * elem
    batch, queries = ref.shape[:2]
    small = sum(t.numel() * t.element_size() for t in (ref, inputs["lidar2img"], inputs["logits"]))
    small += batch * CAMERAS * 2 * 8  # image sizes
    outputs = batch * queries * CHANNELS * elem + mask.numel()
    forward = touched + small + outputs
    if not backward:
        return forward
    full_gradient = sum(f.numel() for f in feats) * elem
    grads_small = ref.numel() * ref.element_size() + inputs["logits"].numel() * inputs["logits"].element_size()
    grad_out = batch * queries * CHANNELS * elem
    return 2 * forward - outputs + grad_out + full_gradient + 2 * touched + grads_small


def _valid_grids(inputs: dict[str, Any]) -> torch.Tensor:
    """The normalized projection of every (query, camera), NaN where the pair is invalid."""
    from livip3d.reference.multi_camera import project_reference_points

    grid, _, valid = project_reference_points(inputs["reference_points"], inputs["lidar2img"], PC_RANGE, IMAGE_SIZE)
    grid = torch.where(valid[..., None], grid, torch.full_like(grid, math.nan))
    return grid.permute(0, 2, 1, 3)


def _target(row: dict[str, Any], device: torch.device, backward: bool) -> None:
    if row["queries"] != TARGET_QUERIES:
        return
    if device.type == "cuda":
        limit = 0.15 if backward else 0.02
        name = torch.cuda.get_device_name(device)
        text = f"<= {limit:.2f} ms on H100" + ("" if "H100" in name else f" [measured on {name}, not an H100]")
        met = row["median_ms"] <= limit
    else:
        factor = 3 if backward else 5
        speedup = row.get("speedup") or float("nan")
        text, met = f">= {factor}x the torch reference on CPU (got {speedup:.2f}x)", speedup >= factor
    row["target"], row["target_met"] = text, bool(met)


def groups(device: torch.device | str) -> int:
    """How many timed groups `run` reports (the command line's progress count)."""
    return 2 * (len(QUERIES) if timing.FULL else 1)


def run(device: torch.device | str, quick: bool) -> list[dict[str, Any]]:
    """multi_camera_sample forward and forward + backward at Nq = 900 and 300 on `device`."""
    device = torch.device(device)
    rows: list[dict[str, Any]] = []
    for queries in QUERIES if timing.FULL else QUERIES[:1]:  # the target Nq first
        inputs = make_inputs(queries, device)
        label = f"Nq={queries}, 6 cams, L=4, C={CHANNELS}"
        for backward in (False, True):
            variant_of = "fwd+bwd" if backward else "fwd"
            reference_fn = _step(detr3d_softmax_reference, inputs, backward)
            fused_fn = _step(fused, inputs, backward)
            expected, got = reference_fn(), fused_fn()
            exact = _step(detr3d_softmax_reference, _in_float64(inputs), backward)()
            agrees, err = _agrees(got, expected, exact)
            mask = got[1]
            if not backward:
                seen = mask.sum(-1).float()
                rows.append(dict(info=f"{label}: cameras per query mean {float(seen.mean()):.2f}, "
                                      f"{float((seen == 0).float().mean()):.0%} seen by none, "
                                      f"{float((seen >= 2).float().mean()):.0%} by two or more",
                                 cloud=label, queries=queries))
                report(rows[-1:])
            moved = bytes_moved(inputs, mask, backward)
            variants = {REFERENCE: (reference_fn, None, None),
                        "fused": (fused_fn, agrees, err)}
            if device.type == "cuda":
                # The levels channels-last (C innermost), read in place: each tap one coalesced read.
                cl_inputs = dict(inputs, mlvl_feats=[channels_last(f) for f in inputs["mlvl_feats"]])
                cl_fn = _step(fused, cl_inputs, backward)
                cl_agrees, cl_err = _agrees(cl_fn(), expected, exact)
                variants["fused (channels-last levels)"] = (cl_fn, cl_agrees, cl_err)
            _log(f"{label}: timing {variant_of}")
            stats = measure_interleaved({name: fn for name, (fn, _, _) in variants.items()}, device=device,
                                        quick=quick)
            reference_ms = stats[REFERENCE]["median_ms"]
            for name, (fn, ok, error) in variants.items():
                st = stats[name]
                row = dict(op=f"{OP} ({variant_of})", variant=name, cloud=label, queries=queries, **st,
                           bytes=moved, gb_per_s=moved / (st["median_ms"] * 1e-3) / 1e9,
                           peak_mib=peak_memory_mib(fn, device), agrees=ok,
                           max_abs_err=None if ok is None else error, speedup=reference_ms / st["median_ms"])
                rows.append(row)
                if ok is not None:
                    _target(row, device, backward)
            report(rows[-len(variants):])
    return rows
