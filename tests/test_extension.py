"""Loading the compiled library: the build-metadata guard and the CUDA query."""
import importlib
import os
import pathlib
import subprocess
import sys

import pytest
import torch

import livip3d
from livip3d import _extension


def test_load_refuses_a_library_built_for_another_torch(monkeypatch):
    build_info = importlib.import_module("livip3d._build_info")
    monkeypatch.setattr(build_info, "TORCH_VERSION", "0.0.1+other")
    with pytest.raises(ImportError, match=r"compiled against torch 0\.0\.1\+other but torch .* is installed"):
        _extension.load()


def test_load_explains_a_missing_build(monkeypatch):
    real_import = importlib.import_module

    def missing_build_info(name, *args, **kwargs):
        if name == "livip3d._build_info":
            raise ModuleNotFoundError(name)
        return real_import(name, *args, **kwargs)

    monkeypatch.setattr(importlib, "import_module", missing_build_info)
    with pytest.raises(ImportError, match="compiled operators are missing"):
        _extension.load()


@pytest.mark.parametrize("case", ["missing", "other_torch"])
def test_reference_works_without_the_compiled_library(case):
    """In a fresh interpreter where livip3d._C cannot be imported (and _build_info is missing, or
    names another torch): `import livip3d.reference` and the reference ops work, `livip3d.models`
    imports and builds, and a fused op raises on first use the ImportError that says why."""
    root = pathlib.Path(livip3d.__file__).parent.parent
    if case == "missing":
        hide, expected = 'sys.modules["livip3d._build_info"] = None', "compiled operators are missing"
    else:
        hide = ('sys.modules["livip3d._build_info"] = types.SimpleNamespace(TORCH_VERSION="0.0.1+other", '
                'WITH_CUDA=False)')
        expected = r"compiled against torch 0\.0\.1\+other"
    script = f"""
import re, sys, types
sys.modules["livip3d._C"] = None  # an import of it raises ImportError
{hide}
import torch
import livip3d.reference as reference
assert sys.modules["livip3d"].__file__ == {livip3d.__file__!r}, sys.modules["livip3d"].__file__
canvas = reference.pillar_scatter(torch.ones(2, 3), torch.tensor([[0, 0, 1], [0, 1, 0]], dtype=torch.int32), (2, 2))
assert canvas.shape == (1, 3, 2, 2) and float(canvas.sum()) == 6.0
import livip3d, livip3d.models
assert not livip3d.ops.cuda_compiled() and not livip3d.ops.cuda_available()
encoder = livip3d.models.PillarEncoder(4, 8, (1.0, 1.0, 4.0), (0.0, 0.0, -2.0, 4.0, 4.0, 2.0), backend="reference")
assert encoder(torch.rand(10, 4) * torch.tensor([4.0, 4.0, 1.0, 1.0])).shape == (1, 8, 4, 4)
for call in (lambda: livip3d.ops.pillar_scatter(torch.ones(2, 3), torch.zeros(2, 3, dtype=torch.int32), (2, 2)),
             livip3d._extension.assert_has_ops):
    try:
        call()
    except ImportError as error:
        assert re.search({expected!r}, str(error)), error
    else:
        raise AssertionError("no ImportError without the compiled library")
print("OK")
"""
    env = {k: v for k, v in os.environ.items() if k != "PYTHONPATH"}
    done = subprocess.run([sys.executable, "-c", script], cwd=root, env=env, capture_output=True, text=True,
                          timeout=300)
    assert done.returncode == 0 and done.stdout.strip() == "OK", done.stdout + done.stderr


def test_assert_has_ops_is_silent_when_loaded():
    assert _extension.try_load()
    _extension.assert_has_ops()


def test_cuda_query_matches_the_build():
    build_info = importlib.import_module("livip3d._build_info")
    assert livip3d.ops.cuda_compiled() == build_info.WITH_CUDA
    assert livip3d.ops.cuda_available() == (build_info.WITH_CUDA and torch.cuda.is_available())



def test_wheel_user_is_told_which_torch_to_install(monkeypatch):
    # An installed wheel has no source tree to rebuild from: the message names the torch to install.
    build_info = importlib.import_module("livip3d._build_info")
    monkeypatch.setattr(build_info, "TORCH_VERSION", "2.13.0+cpu")
    monkeypatch.setattr(_extension, "_source_tree", lambda: False)
    monkeypatch.setattr(torch, "__version__", "2.14.1+cu130")
    with pytest.raises(ImportError, match=r"pip install torch==2\.13\.0\+cpu --index-url "
                                          r"https://download\.pytorch\.org/whl/cpu"):
        _extension.load()
