"""mmdet3d drop-in benchmark: mmdet3d 1.4's own ``PillarFeatureNet`` + ``PointPillarsScatter``
(pure torch, loaded from the installed mmdet3d package files with stand-ins for the mmcv pieces
they import) against `livip3d.compat.mmdet3d`'s drop-ins, on the seeded 10-sweep synthetic cloud
``synthetic_lidar(10, seed=0)`` (~267k points).

Configurations (mmdet3d's): CenterPoint pillar nuScenes (in_channels 5, 0.2 x 0.2 x 8 m pillars
over +-51.2 m, legacy=False, max_num_points 20, max_voxels 30000 / 40000) and the same grid with
mmdet3d's default legacy=True (the PointPillars-style decoration).

Variants per configuration, each checked against upstream's result before it is timed:
* eval, voxels -> canvas: upstream PFN + scatter vs the drop-ins (no autograd);
* eval, points -> canvas: ``hard_voxelize`` (mmcv's Voxelization, bitwise) + upstream PFN +
  scatter vs the drop-in's ``forward_points`` (the fused ``pillar_encode``);
* train step, voxels -> canvas: forward + backward of <canvas, g> to every parameter, train mode
  (BatchNorm batch statistics), upstream vs the drop-ins; agrees: the canvas and each gradient
  within 4x upstream's own float32 error against upstream's float64 step.

Run: ``python -m benchmarks.bench_mmdet3d [--device cpu|cuda] [--quick]``. Skipped (one row
saying why) when mmengine / mmdet3d are not installed.
"""
from __future__ import annotations

import argparse
import copy
import importlib.util
import sys
import types
from pathlib import Path
from typing import Any, Callable

import torch
from torch import nn

from livip3d import ops
from livip3d.data import synthetic_lidar

from .timing import measure_interleaved

RANGE = [-51.2, -51.2, -5.0, 51.2, 51.2, 3.0]
VOXEL = (0.2, 0.2, 8)
MAX_POINTS = 20
MAX_VOXELS = (30000, 40000)
CONFIGS = {
    "centerpoint_pillar_nus": dict(in_channels=5, feat_channels=[64], with_distance=False, voxel_size=VOXEL,
                                   norm_cfg=dict(type="BN1d", eps=1e-3, momentum=0.01), legacy=False,
                                   point_cloud_range=RANGE),
    "legacy_nus_grid": dict(in_channels=5, feat_channels=[64], voxel_size=VOXEL, point_cloud_range=RANGE),
}


def _log(message: str) -> None:
    print(f"[mmdet3d] {message}", file=sys.stderr, flush=True)


def _build_norm_layer(cfg, num_features, postfix=""):
    cfg = dict(cfg)
    cfg.pop("type")
    requires_grad = cfg.pop("requires_grad", True)
    layer = nn.BatchNorm1d(num_features, **cfg)
    for p in layer.parameters():
        p.requires_grad = requires_grad
    return f"bn{postfix}", layer


def load_upstream() -> dict[str, types.ModuleType] | str:
    """mmdet3d's pillar_encoder / utils / pillar_scatter modules from the installed package, or
    the reason they cannot be loaded."""
    try:
        import mmengine.registry
    except ImportError:
        return "mmengine is not installed (pip install mmengine)"
    spec = importlib.util.find_spec("mmdet3d")
    if spec is None:
        return "mmdet3d is not installed (pip install --no-deps mmdet3d==1.4.0)"
    root = Path(spec.submodule_search_locations[0]) / "models"
    stand_ins = {name: types.ModuleType(name) for name in ("mmcv", "mmcv.cnn", "mmcv.ops", "mmdet3d", "mmdet3d.registry")}
    stand_ins["mmcv.cnn"].build_norm_layer = _build_norm_layer
    stand_ins["mmcv.ops"].DynamicScatter = type("DynamicScatter", (nn.Module,), {})
    stand_ins["mmdet3d"].__path__ = []
    stand_ins["mmdet3d.registry"].MODELS = mmengine.registry.Registry("upstream mmdet3d models (bench)")
    saved = {name: sys.modules.get(name) for name in stand_ins}
    sys.modules.update(stand_ins)
    loaded = {}
    try:
        sys.modules.setdefault("_upstream_mmdet3d", types.ModuleType("_upstream_mmdet3d")).__path__ = []
        for package, files in (("voxel_encoders", ("utils", "pillar_encoder")), ("middle_encoders", ("pillar_scatter",))):
            name = f"_upstream_mmdet3d.{package}"
            pkg = types.ModuleType(name)
            pkg.__path__ = [str(root / package)]
            sys.modules[name] = pkg
            for file in files:
                file_spec = importlib.util.spec_from_file_location(f"{name}.{file}", root / package / f"{file}.py")
                module = importlib.util.module_from_spec(file_spec)
                sys.modules[file_spec.name] = module
                file_spec.loader.exec_module(module)
                loaded[file] = module
    finally:
        for name, module in saved.items():
            if module is None:
                sys.modules.pop(name, None)
            else:
                sys.modules[name] = module
    return loaded


def _randomize(module: nn.Module, generator: torch.Generator) -> nn.Module:
    with torch.no_grad():
        for name, p in module.named_parameters():
            p.copy_(torch.randn(p.shape, generator=generator) * (0.3 if "linear" in name else 0.2)
                    + (1.0 if name.endswith("norm.weight") else 0.0))
        for name, b in module.named_buffers():
            if name.endswith("running_var"):
                b.copy_(torch.rand(b.shape, generator=generator) + 0.5)
            elif name.endswith("running_mean"):
                b.copy_(torch.randn(b.shape, generator=generator))
    return module


def _agrees(got: torch.Tensor, expected: torch.Tensor) -> bool:
    scale = max(float(expected.abs().max()), 1.0)
    return bool(torch.allclose(got.detach(), expected.detach(), rtol=1e-4, atol=1e-5 * scale))


def _float64_step(pfn: nn.Module, scatter: nn.Module, state: dict, voxels, num_points, coors, grad) -> list:
    """Upstream's train step from `state` in float64 on the CPU: the canvas and the parameters'
    gradients, the truth the float32 results are judged by."""
    pfn64 = copy.deepcopy(pfn).cpu().double()
    pfn64.load_state_dict(state)
    pfn64.zero_grad(set_to_none=True)
    canvas = scatter(pfn64(voxels.cpu().double(), num_points.cpu(), coors.cpu()), coors.cpu(), batch_size=1)
    (canvas * grad.cpu().double()).sum().backward()
    return [canvas.detach()] + [p.grad for p in pfn64.parameters()]


def _within_upstream_error(got: torch.Tensor, upstream: torch.Tensor, truth: torch.Tensor) -> bool:
    """The drop-in's float32 error against the float64 truth at most 4x upstream's own (a gradient
    summed over ~600 k rows differs from upstream's by upstream's rounding, not by a fixed rtol)."""
    truth = truth.to(got.device)
    scale = max(float(truth.abs().max()), 1e-30)
    ours_error = float((got.detach().double() - truth).abs().max()) / scale
    upstream_error = float((upstream.detach().double() - truth).abs().max()) / scale
    return ours_error <= 4 * upstream_error + 1e-6


def _rows(name: str, variant: str, fns: dict[str, Callable[[], Any]], agrees: bool, context: dict, device, quick):
    timing = measure_interleaved(fns, device=device, quick=quick)
    base = timing["mmdet3d"]["median_ms"]
    rows = []
    for label, t in timing.items():
        rows.append(dict(op=f"mmdet3d {name}", variant=f"{variant}: {label}", **context,
                         median_ms=t["median_ms"], p10_ms=t["p10_ms"], p90_ms=t["p90_ms"], repeats=t["repeats"],
                         speedup=None if label == "mmdet3d" else base / t["median_ms"],
                         agrees=None if label == "mmdet3d" else agrees))
    return rows


def run(device: torch.device | str, quick: bool) -> list[dict[str, Any]]:
    device = torch.device(device)
    upstream = load_upstream()
    if isinstance(upstream, str):
        return [dict(op="mmdet3d", variant="all", skipped=upstream)]
    from livip3d.compat import mmdet3d as compat

    points = synthetic_lidar(10, seed=0).to(device)
    rows: list[dict[str, Any]] = []
    ny, nx = round((RANGE[4] - RANGE[1]) / VOXEL[1]), round((RANGE[3] - RANGE[0]) / VOXEL[0])
    for name, cfg in CONFIGS.items():
        generator = torch.Generator().manual_seed(0)
        theirs = _randomize(upstream["pillar_encoder"].PillarFeatureNet(**copy.deepcopy(cfg)), generator).to(device)
        ours = compat.PillarFeatureNet(**copy.deepcopy(cfg)).to(device)
        ours.load_state_dict(theirs.state_dict(), strict=True)
        scatter_theirs = upstream["pillar_scatter"].PointPillarsScatter(64, [ny, nx])
        scatter_ours = compat.PointPillarsScatter(64, [ny, nx])
        voxel_layer = compat.Voxelization(VOXEL, RANGE, MAX_POINTS, MAX_VOXELS)

        # ---- eval
        theirs.eval(), ours.eval(), voxel_layer.eval()
        voxels, coors3, num_points = voxel_layer(points)
        coors = torch.nn.functional.pad(coors3, (1, 0), value=0)  # mmdet3d's data preprocessor adds the batch
        context = dict(cloud="10 sweeps", points=int(points.shape[0]), pillars=int(voxels.shape[0]))
        _log(f"{name}: {points.shape[0]} points, {voxels.shape[0]} pillars (eval)")

        def up_eval():
            with torch.no_grad():
                return scatter_theirs(theirs(voxels.clone(), num_points, coors), coors, batch_size=1)

        def ours_eval():
            with torch.no_grad():
                return scatter_ours(ours(voxels, num_points, coors), coors, batch_size=1)

        expected = up_eval()
        rows += _rows(name, "eval voxels->canvas", {"mmdet3d": up_eval, "livip3d drop-in": ours_eval},
                      _agrees(ours_eval(), expected), context, device, quick)

        def up_points():
            with torch.no_grad():
                v, c, n = voxel_layer(points)
                c = torch.nn.functional.pad(c, (1, 0), value=0)
                return scatter_theirs(theirs(v, n, c), c, batch_size=1)

        def ours_points():
            with torch.no_grad():
                return ours.forward_points(points, MAX_POINTS, MAX_VOXELS[1])

        rows += _rows(name, "eval points->canvas", {"mmdet3d": up_points, "livip3d forward_points": ours_points},
                      _agrees(ours_points(), expected), context, device, quick)

        # ---- train step
        theirs.train(), ours.train(), voxel_layer.train()
        voxels, coors3, num_points = voxel_layer(points)
        coors = torch.nn.functional.pad(coors3, (1, 0), value=0)
        grad = torch.randn(1, 64, ny, nx, generator=generator).to(device)
        context = dict(cloud="10 sweeps", points=int(points.shape[0]), pillars=int(voxels.shape[0]))

        def step(pfn, scatter, fresh_input):
            def fn():
                pfn.zero_grad(set_to_none=True)
                canvas = scatter(pfn(voxels.clone() if fresh_input else voxels, num_points, coors), coors, batch_size=1)
                (canvas * grad).sum().backward()
                return canvas, [p.grad for p in pfn.parameters()]
            return fn

        up_step, ours_step = step(theirs, scatter_theirs, True), step(ours, scatter_ours, False)
        state = copy.deepcopy(theirs.state_dict())
        expected_canvas, expected_grads = up_step()
        got_canvas, got_grads = ours_step()
        truth = _float64_step(theirs, scatter_theirs, state, voxels, num_points, coors, grad)
        agrees = all(_within_upstream_error(a, b, t) for a, b, t in
                     zip([got_canvas, *got_grads], [expected_canvas, *expected_grads], truth))
        theirs.load_state_dict(state)
        ours.load_state_dict(state)
        rows += _rows(name, "train step", {"mmdet3d": up_step, "livip3d drop-in": ours_step}, agrees, context,
                      device, quick)
    return rows


def main(argv=None) -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--device", default="cpu", choices=("cpu", "cuda"))
    parser.add_argument("--quick", action="store_true")
    parser.add_argument("--threads", type=int, default=None)
    args = parser.parse_args(argv)
    if args.threads:
        torch.set_num_threads(args.threads)
    for row in run(torch.device(args.device), args.quick):
        if "skipped" in row:
            print(f"{row['op']}: skipped: {row['skipped']}")
            continue
        speed = "" if row["speedup"] is None else f"  {row['speedup']:.2f}x  agrees={row['agrees']}"
        print(f"{row['op']:<34} {row['variant']:<44} M={row['pillars']:<6} median {row['median_ms']:9.2f} ms "
              f"(p10 {row['p10_ms']:.2f}, p90 {row['p90_ms']:.2f}, n={row['repeats']}){speed}")


if __name__ == "__main__":
    main()
