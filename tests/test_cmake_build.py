"""The CMake/libtorch build (CMakeLists.txt): configure and build liblivip3d_ops.so from csrc/, load
it with torch.ops.load_library in a fresh interpreter that never imports livip3d (so the operators
come from that library, not the pip-built livip3d._C), and check its results against the pure-torch
references. CPU only; the build takes a few minutes on 2 cores, so the test is marked slow: the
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

from livip3d import reference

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
    torch.save(dict(voxels=voxels, coors=coors, num_points=num_points, canvas=canvas), outputs)
    print(json.dumps(dict(num_voxels=voxels.shape[0], livip3d_imported="livip3d" in sys.modules)))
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
    torch.save(dict(points=points, features=features), tmp_path / "inputs.pt")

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
