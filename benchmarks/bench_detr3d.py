"""DETR3D drop-in benchmark: `livip3d.compat.detr3d.Detr3DCrossAtten` (on the fused
multi_camera_sample op) beside DETR3D's own module in pure torch (tests/detr3d_original.py), at
paper shape (docs/design.md §1): B = 1, 6 cameras of a nuScenes-like rig, FPN levels 116x200, 58x100, 29x50,
15x25 (the padded 928 x 1600 input at strides 8..64) with C = E = 256, pixels normalized by the
unpadded 900 x 1600 image as DETR3D does, DETR3D's num_points = 5, Nq = 900 (and 300).

Both modules hold the same random weights (the drop-in loads DETR3D's state_dict), and every
timed variant is first checked against DETR3D's output (and gradients for the backward).

Variants per shape:
* forward: eval mode, no autograd (inference);
* forward + backward: eval mode (no dropout draw), gradients of <output, g> to every feature level
  (the image backbone trains), the query, query_pos and every parameter.

"bytes" is the minimum traffic, the same for both variants: forward reads the query and query_pos,
the reference points, lidar2img, the parameters, and the 4 bilinear neighbours x C channels x L
levels of each VALID (query, camera) pair (the only feature values the result depends on), and
writes the (Nq, B, E) output; the backward adds reading the output gradient and writing every
gradient once, the full feature-map gradient (B x Ncam x C x sum H_l W_l float32, 189 MB,
zeros almost everywhere) included.
"""
from __future__ import annotations

import importlib.util
import math
import sys
from pathlib import Path
from types import ModuleType
from typing import Any, Callable

import numpy as np
import torch

from livip3d import ops
from livip3d.compat import detr3d as compat

from . import timing
from .timing import measure_interleaved, peak_memory_mib, report, tensor_bytes

LEVEL_SIZES = ((116, 200), (58, 100), (29, 50), (15, 25))
CAMS = 6
CHANNELS = 256
IMAGE_SIZE = (900.0, 1600.0)  # unpadded (H, W): DETR3D normalizes by img_metas[0]['img_shape'][0]
PC_RANGE = [-51.2, -51.2, -5.0, 51.2, 51.2, 3.0]
NUM_POINTS = 5  # DETR3D's config
QUERIES = (900, 300)
ORIGINAL_PATH = Path(__file__).resolve().parents[1] / "tests" / "detr3d_original.py"


def _log(message: str) -> None:
    print(f"[detr3d] {message}"[:120], file=sys.stderr, flush=True)  # progress, beside the table on stdout


def _load_original() -> ModuleType | None:
    """DETR3D's module re-implemented in pure torch; it lives beside the tests (source tree only)."""
    if not ORIGINAL_PATH.is_file():
        return None
    spec = importlib.util.spec_from_file_location("detr3d_original", ORIGINAL_PATH)
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    return module


def _camera(yaw_deg: float, focal: float, height: float, width: float) -> np.ndarray:
    """lidar2img = K [R | t] of a camera 1.6 m above the LiDAR origin looking along yaw."""
    yaw = math.radians(yaw_deg)
    forward = np.array([math.cos(yaw), math.sin(yaw), 0.0])
    right = np.array([math.sin(yaw), -math.cos(yaw), 0.0])
    down = np.cross(forward, right)
    rotation = np.stack([right, down, forward])
    extrinsic = np.eye(4)
    extrinsic[:3, :3] = rotation
    extrinsic[:3, 3] = -rotation @ np.array([0.0, 0.0, 1.6])
    intrinsic = np.eye(4)
    intrinsic[0, 0] = intrinsic[1, 1] = focal
    intrinsic[0, 2], intrinsic[1, 2] = width / 2, height / 2
    return intrinsic @ extrinsic


def _img_metas(batch: int) -> list[dict]:
    """DETR3D-style metas: 6 cameras 60 degrees apart (nuScenes-like FOV), numpy matrices."""
    matrices = [_camera(yaw, 1266.0, *IMAGE_SIZE) for yaw in (0, 60, 120, 180, 240, 300)]
    return [{"lidar2img": matrices, "img_shape": [(IMAGE_SIZE[0], IMAGE_SIZE[1], 3)] * CAMS} for _ in range(batch)]


def _inputs(queries: int, device: torch.device, generator: torch.Generator) -> dict[str, Any]:
    feats = [torch.randn(1, CAMS, CHANNELS, h, w, generator=generator).to(device) for h, w in LEVEL_SIZES]
    ref = torch.rand(1, queries, 3, generator=generator)
    ref[..., 2] = 0.35 + 0.35 * ref[..., 2]  # z from -2.2 m to 0.6 m: in front of about one camera
    query = torch.randn(queries, 1, CHANNELS, generator=generator).to(device)
    query_pos = torch.randn(queries, 1, CHANNELS, generator=generator).to(device)
    return dict(feats=feats, ref=ref.to(device), query=query, query_pos=query_pos, img_metas=_img_metas(1))


def _modules(original: ModuleType, device: torch.device, generator: torch.Generator):
    theirs = original.Detr3DCrossAtten(embed_dims=CHANNELS, num_points=NUM_POINTS, num_cams=CAMS,
                                       num_levels=len(LEVEL_SIZES), pc_range=PC_RANGE)
    with torch.no_grad():  # random, non-trivial weights (DETR3D zero-initializes attention_weights)
        for p in theirs.parameters():
            p.copy_(torch.randn(p.shape, generator=generator) / math.sqrt(p.shape[-1] if p.dim() > 1 else 4))
    theirs = theirs.to(device).eval()
    ours = compat.Detr3DCrossAtten.from_module(theirs).eval()
    return theirs, ours


def _close(got: torch.Tensor, expected: torch.Tensor) -> tuple[bool, float]:
    got, expected = got.detach(), expected.detach()
    scale = max(float(expected.abs().max()), 1.0)
    err = float((got.double() - expected.double()).abs().max())
    return bool(torch.allclose(got, expected, rtol=1e-4, atol=1e-5 * scale)), err


def _bytes(inputs: dict, module: torch.nn.Module, valid_pairs: int, backward: bool) -> int:
    param_bytes = tensor_bytes(list(module.parameters()))
    lidar2img = 1 * CAMS * 16 * 4
    touched = valid_pairs * 4 * CHANNELS * len(LEVEL_SIZES) * 4
    io = tensor_bytes(inputs["query"], inputs["query_pos"], inputs["ref"])
    out = tensor_bytes(inputs["query"])
    forward = io + lidar2img + param_bytes + touched + out
    if not backward:
        return forward
    grads = tensor_bytes(inputs["feats"], inputs["query"], inputs["query_pos"]) + param_bytes
    return forward + out + grads


def _rows_for(name: str, variants: dict[str, tuple[Callable[[], Any], bool | None, float | None]],
              context: dict, device: torch.device, quick: bool, moved: int) -> list[dict]:
    _log(f"{context['cloud']}: {name}: timing {', '.join(variants)}")
    stats = measure_interleaved({k: v[0] for k, v in variants.items()}, device=device, quick=quick)
    rows = []
    for variant, (fn, agrees, err) in variants.items():
        st = stats[variant]
        rows.append(dict(op=name, variant=variant, **context, **st, bytes=moved,
                         gb_per_s=moved / (st["median_ms"] * 1e-3) / 1e9,
                         peak_mib=peak_memory_mib(fn, device), agrees=agrees, max_abs_err=err))
    reference = rows[0]
    for row in rows:
        row["speedup"] = reference["median_ms"] / row["median_ms"]
    return report(rows)


def _bench_shape(original: ModuleType, queries: int, device: torch.device, quick: bool) -> list[dict]:
    generator = torch.Generator().manual_seed(queries)
    inputs = _inputs(queries, device, generator)
    theirs, ours = _modules(original, device, generator)
    feats, ref, query, query_pos, metas = (inputs[k] for k in ("feats", "ref", "query", "query_pos", "img_metas"))
    _, _, mask = original.feature_sampling([f[..., :1, :1] for f in feats], ref, PC_RANGE, metas)
    valid_pairs = int(mask.sum())
    context = dict(cloud=f"Nq={queries}")
    info = dict(info=f"Nq={queries}: B=1, {CAMS} cameras, levels {', '.join(f'{h}x{w}' for h, w in LEVEL_SIZES)}, "
                     f"C=E={CHANNELS}, num_points={NUM_POINTS}; {valid_pairs} valid (query, camera) pairs "
                     f"({valid_pairs / queries:.2f} cameras per query)")
    fused = hasattr(ops, "multi_camera_sample")
    skipped = []

    def skip(reason: str) -> None:
        _log(f"{context['cloud']}: drop-in skipped: {reason}")
        skipped.append(dict(op="detr3d cross-attn", variant="drop-in (fused op)", cloud=context["cloud"],
                            skipped=reason))

    if not fused:
        skip("livip3d.ops.multi_camera_sample is not built in this livip3d")

    def forward(module) -> Callable[[], torch.Tensor]:
        def fn() -> torch.Tensor:
            with torch.no_grad():
                return module(query, None, feats, query_pos=query_pos, reference_points=ref, img_metas=metas)
        return fn

    grad_out = torch.randn(query.shape, generator=generator).to(device)

    def step(module) -> Callable[[], tuple]:
        wrt = [t.detach().requires_grad_(True) for t in (*feats, query, query_pos)]
        params = list(module.parameters())

        def fn() -> tuple:
            with torch.enable_grad():
                out = module(wrt[-2], None, wrt[:-2], query_pos=wrt[-1], reference_points=ref, img_metas=metas)
                return (out, *torch.autograd.grad(out, wrt + params, grad_out))
        return fn

    rows: list[dict] = report([info])
    fwd: dict[str, tuple] = {"DETR3D (pure torch)": (forward(theirs), None, None)}
    both: dict[str, tuple] = {"DETR3D (pure torch)": (step(theirs), None, None)}
    if fused:
        try:
            got, got_all = forward(ours)(), step(ours)()
        except (NotImplementedError, RuntimeError) as error:  # e.g. no kernel for this device yet
            skip(f"the fused op failed on {device.type} ({type(error).__name__}: {str(error).splitlines()[0]})")
        else:
            expected = forward(theirs)()
            agrees, err = _close(got, expected)
            fwd["drop-in (fused op)"] = (forward(ours), agrees and bool(expected.abs().sum() > 0), err)
            checks = [_close(g, e) for g, e in zip(got_all, step(theirs)())]
            both["drop-in (fused op)"] = (step(ours), all(ok for ok, _ in checks), max(e for _, e in checks))
    rows += _rows_for("detr3d cross-attn (fwd)", fwd, context, device, quick, _bytes(inputs, theirs, valid_pairs, False))
    rows += _rows_for("detr3d cross-attn (fwd+bwd)", both, context, device, quick,
                      _bytes(inputs, theirs, valid_pairs, True))
    return rows + report(skipped)


def groups(device: torch.device | str) -> int:
    """How many timed groups `run` reports (the command line's progress count)."""
    return 2 * (len(QUERIES) if timing.FULL else 1)


def run(device: torch.device | str, quick: bool) -> list[dict[str, Any]]:
    """The DETR3D drop-in beside DETR3D's pure-torch module; one dict per (op, variant, Nq), plus
    info rows (and a skipped row when a variant cannot run)."""
    device = torch.device(device)
    original = _load_original()
    if original is None:
        return [dict(op="detr3d cross-attn", variant="all", skipped=f"{ORIGINAL_PATH} not found (needs the source tree)")]
    rows: list[dict[str, Any]] = []
    for queries in QUERIES if timing.FULL else QUERIES[:1]:  # the first is the paper's Nq
        rows += _bench_shape(original, queries, device, quick)
    return rows
