"""The docstring examples of livip3d.nn, livip3d.ops (every op has one) and the new references run
(doctest, on the CPU)."""
from __future__ import annotations

import doctest
import importlib
import inspect

import pytest

import livip3d
from livip3d import ops

MODULES = ["livip3d.nn.voxelization", "livip3d.nn.pillars", "livip3d.nn.multi_camera", "livip3d.nn.bev_attention",
           "livip3d.reference.multi_camera_gather", "livip3d.reference.hard_voxelize_static",
           "livip3d.training.schedule"] + sorted({getattr(ops, name).__module__ for name in ops.__all__
                                                  if name not in ("cuda_available", "cuda_compiled")})


@pytest.mark.parametrize("name", MODULES)
def test_docstring_examples_run(name):
    module = importlib.import_module(name)
    result = doctest.testmod(module, optionflags=doctest.ELLIPSIS | doctest.NORMALIZE_WHITESPACE, verbose=False)
    assert result.attempted > 0, f"{name} has no docstring example"
    assert result.failed == 0


@pytest.mark.parametrize("name", [n for n in ops.__all__ if n not in ("cuda_available", "cuda_compiled")])
def test_every_op_docstring_has_an_example(name):
    assert ">>> " in inspect.getdoc(getattr(ops, name)), name


@pytest.mark.parametrize("name", livip3d.nn.__all__)
def test_every_module_docstring_has_an_example(name):
    assert ">>> " in inspect.getdoc(getattr(livip3d.nn, name)), name
