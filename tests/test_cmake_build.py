"""The CMake/libtorch build (CMakeLists.txt): configure and build liblivip3d_ops.so from csrc/, load
it with torch.ops.load_library in a fresh interpreter that never imports livip3d (so the operators
come from that library, not the pip-built livip3d._C), and check its results against the pure-torch
references, and its autograd (all C++, csrc/autograd/) against the pip build's gradients. CPU only; the build takes a few minutes on 2 cores, so the test is marked slow: the
default `pytest` skips it, `pytest -m ""` (CI) runs it.
"""
from __future__ import annotations

import json
import os
import shutil
import subprocess
import sys
import textwrap
import time
from pathlib import Path

import pytest
import torch

from livip3d import ops, reference

REPO = Path(__file__).resolve().parents[1]
VOXEL_SIZE = [0.2, 0.2, 8.0]
RANGE = [-51.2, -51.2, -5.0, 51.2, 51.2, 3.0]
MAX_POINTS, MAX_VOXELS = 32, 20000
NY, NX = 512, 512  # the grid of VOXEL_SIZE over RANGE
CHANNELS = 6

# Runs in the fresh interpreter: argv = library, inputs .pt, outputs .pt.
CHILD = textwrap.dedent(
    f"""
    import json, sys
    import torch
    library, inputs, outputs = sys.argv[1:]
    torch.ops.load_library(library)
    data = torch.load(inputs)
    voxels, coors, num_points = torch.ops.livip3d.hard_voxelize(
        data["points"], [], {VOXEL_SIZE}, {RANGE}, {MAX_POINTS}, {MAX_VOXELS})
    features = data["features"][: voxels.shape[0]]
    canvas, cell_rows = torch.ops.livip3d.pillar_scatter(features, coors, {NY}, {NX}, 1)
    result = dict(voxels=voxels, coors=coors, num_points=num_points, canvas=canvas)

    # The autograd comes with the library (no livip3d import): gradients through bev_sample,
    # pillar_features and pillar_scatter, its double backward, and the refusals.
    value, grid = data["value"].requires_grad_(), data["grid"].requires_grad_()
    samples = torch.ops.livip3d.bev_sample(value, grid, 2)
    result["bev_sample_grads"] = torch.autograd.grad((samples * data["bev_sample_weight"]).sum(), (value, grid),
                                                     create_graph=True)
    try:
        result["bev_sample_grads"][0].sum().backward()
        refusals = ["bev_sample's backward: no error"]
    except RuntimeError as error:
        refusals = [str(error).splitlines()[0]]
    leaf = voxels.detach().requires_grad_()
    decorated = torch.ops.livip3d.pillar_features(leaf, num_points, coors, {VOXEL_SIZE}, {RANGE}, True, True)
    (result["pillar_features_grad"],) = torch.autograd.grad((decorated * data["pillar_features_weight"][: voxels.shape[0]]).sum(), leaf)
    rows = features.detach().requires_grad_()
    scattered, _ = torch.ops.livip3d.pillar_scatter(rows, coors, {NY}, {NX}, 1)
    (grad_rows,) = torch.autograd.grad((scattered * scattered).sum(), rows, create_graph=True)
    (result["pillar_scatter_grad_grad"],) = torch.autograd.grad(grad_rows.sum(), rows)
    points = data["points"].clone().requires_grad_()
    voxelized = torch.ops.livip3d.hard_voxelize(points, [], {VOXEL_SIZE}, {RANGE}, {MAX_POINTS}, {MAX_VOXELS})
    try:
        voxelized[0].sum().backward()
        refusals.append("hard_voxelize: no error")
    except RuntimeError as error:
        refusals.append(str(error).splitlines()[0])
    torch.save(result, outputs)
    print(json.dumps(dict(num_voxels=voxels.shape[0], livip3d_imported="livip3d" in sys.modules,
                          refusals=refusals)))
    """
)


def _run(cmd: list[str], **kwargs) -> subprocess.CompletedProcess:
    result = subprocess.run(cmd, capture_output=True, text=True, **kwargs)
    assert result.returncode == 0, (
        f"{' '.join(map(str, cmd))} failed ({result.returncode}):\n"
        f"--- stdout\n{result.stdout[-8000:]}\n--- stderr\n{result.stderr[-8000:]}"
    )
    return result


@pytest.mark.slow
@pytest.mark.skipif(shutil.which("cmake") is None, reason="cmake is not on PATH (needed to test the CMake build)")
def test_cmake_build_loads_and_matches_reference(tmp_path):
    build = tmp_path / "build"
    start = time.monotonic()
    _run(["cmake", "-S", str(REPO), "-B", str(build), f"-DCMAKE_PREFIX_PATH={torch.utils.cmake_prefix_path}",
          "-DCMAKE_BUILD_TYPE=Release"])
    _run(["cmake", "--build", str(build), "-j2"])
    print(f"CMake configure + build: {time.monotonic() - start:.0f} s")
    library = build / "liblivip3d_ops.so"
    assert library.is_file(), f"the build made no {library.name}: {sorted(p.name for p in build.iterdir())}"
    if sys.platform.startswith("linux") and torch.backends.openmp.is_available() and shutil.which("readelf"):
        # Built with OpenMP like the pip build (else at::parallel_for runs every kernel on one thread).
        dynamic = _run(["readelf", "-d", str(library)]).stdout
        assert "libgomp" in dynamic, f"liblivip3d_ops.so does not link OpenMP:\n{dynamic}"

    gen = torch.Generator().manual_seed(1234)
    lo, hi = torch.tensor(RANGE[:3]), torch.tensor(RANGE[3:])
    xyz = lo + torch.rand(1000, 3, generator=gen) * (hi - lo)
    points = torch.cat([xyz, torch.rand(1000, CHANNELS - 3, generator=gen)], dim=1)
    features = torch.randn(1000, 8, generator=gen)
    # bev_sample in float64: 2 heads of D = 3 channels, grid partly outside [-1, 1] (border clamp).
    value = torch.randn(2, 6, 5, 7, generator=gen, dtype=torch.float64)
    grid = torch.rand(2, 4, 2, 3, 2, generator=gen, dtype=torch.float64) * 2.4 - 1.2
    bev_sample_weight = torch.randn(2, 4, 2, 3, 3, generator=gen, dtype=torch.float64)
    pillar_features_weight = torch.randn(1000, MAX_POINTS, CHANNELS + 7, generator=gen)
    torch.save(dict(points=points, features=features, value=value, grid=grid, bev_sample_weight=bev_sample_weight,
                    pillar_features_weight=pillar_features_weight), tmp_path / "inputs.pt")

    # A clean working directory and no PYTHONPATH entry for the source tree: nothing to import
    # livip3d from by accident.
    env = {k: v for k, v in os.environ.items() if k != "PYTHONPATH"}
    child = _run([sys.executable, "-c", CHILD, str(library), str(tmp_path / "inputs.pt"), str(tmp_path / "outputs.pt")],
                 cwd=tmp_path, env=env, timeout=300)
    report = json.loads(child.stdout.strip().splitlines()[-1])
    assert not report["livip3d_imported"], "the subprocess imported livip3d: the ops may not come from the CMake build"

    expected = reference.hard_voxelize(points, VOXEL_SIZE, RANGE, MAX_POINTS, MAX_VOXELS)
    assert report["num_voxels"] == expected[0].shape[0]
    assert 0 < report["num_voxels"] <= 1000

    out = torch.load(tmp_path / "outputs.pt")
    for name, actual, want in zip(("voxels", "coors", "num_points"), (out["voxels"], out["coors"], out["num_points"]),
                                  expected):
        assert actual.dtype == want.dtype and torch.equal(actual, want), f"{name} differs from the reference"
    canvas = reference.pillar_scatter(features[: report["num_voxels"]], expected[1], (NY, NX), 1)
    assert out["canvas"].shape == (1, 8, NY, NX)
    assert torch.equal(out["canvas"], canvas), "pillar_scatter's canvas differs from the reference"

    # The library's autograd against the pip build's (livip3d._C, imported here), same inputs.
    assert report["refusals"] == [
        "livip3d.ops.bev_sample's backward is not differentiable; double backward is not implemented",
        "livip3d.ops.hard_voxelize is not differentiable; voxelize detached points (points.detach())",
    ]
    value, grid = value.clone().requires_grad_(), grid.clone().requires_grad_()
    expected_grads = torch.autograd.grad((ops.bev_sample(value, grid, 2) * bev_sample_weight).sum(), (value, grid))
    for name, actual, want in zip(("value", "grid"), out["bev_sample_grads"], expected_grads):
        torch.testing.assert_close(actual, want, rtol=1e-12, atol=1e-12, msg=f"bev_sample's {name} gradient")
    voxels, coors, num_points = expected
    leaf = voxels.clone().requires_grad_()
    decorated = ops.pillar_features(leaf, num_points, coors, VOXEL_SIZE, RANGE, with_center_z=True,
                                    with_distance=True)
    (want,) = torch.autograd.grad((decorated * pillar_features_weight[: voxels.shape[0]]).sum(), leaf)
    torch.testing.assert_close(out["pillar_features_grad"], want, rtol=1e-6, atol=1e-6,
                               msg="pillar_features' gradient")
    rows = features[: report["num_voxels"]].clone().requires_grad_()
    (grad_rows,) = torch.autograd.grad((ops.pillar_scatter(rows, coors, (NY, NX), 1) ** 2).sum(), rows,
                                       create_graph=True)
    (want,) = torch.autograd.grad(grad_rows.sum(), rows)
    assert torch.equal(out["pillar_scatter_grad_grad"], want), "pillar_scatter's double backward differs"
    assert torch.equal(want, torch.full_like(want, 2.0)), "d2/dx2 of sum(x^2) is 2 for every scattered row"
