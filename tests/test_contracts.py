"""The argument contracts (livip3d/ops/_contracts.py, docs/design.md §11): the fake kernels and the
references that call them raise the same error, word for word, for every bad-argument case of the
reference tests; the contract module needs no compiled library."""
from __future__ import annotations

import ast
from pathlib import Path

import pytest
import torch
from torch._subclasses.fake_tensor import FakeTensorMode

from livip3d import ops, reference

import test_bev_sample
import test_reference_bev_deformable
import test_reference_multi_camera

ROOT = Path(__file__).resolve().parents[1]

# The references convert these arguments their own way (docs/design.md §11): num_heads must be a
# Python int there ("must be an int"), and a list for a tensor is their TypeError, not the schema's.
BEV_CONVERSIONS = {"num_heads_float", "w1_not_tensor"}


def _error(fn):
    with pytest.raises((TypeError, ValueError)) as info:
        fn()
    return type(info.value), str(info.value)


def _fake(mode, value):
    if isinstance(value, torch.Tensor):
        return mode.from_tensor(value)
    if isinstance(value, (list, tuple)) and value and all(isinstance(v, torch.Tensor) for v in value):
        return [mode.from_tensor(v) for v in value]
    return value


def _fake_error(fn, args: dict):
    """The error of fn on fake copies of the tensors of args (a tensor passed where a list is due
    is named by its class, FakeTensor here)."""
    with FakeTensorMode() as mode:
        fake = {key: _fake(mode, value) for key, value in args.items()}
        error, message = _error(lambda: fn(**fake))
    return error, message.replace("got FakeTensor", "got Tensor")


def test_contracts_do_not_import_the_compiled_library():
    tree = ast.parse((ROOT / "livip3d" / "ops" / "_contracts.py").read_text())
    imported = {alias.name if isinstance(node, ast.Import) else node.module
                for node in ast.walk(tree) if isinstance(node, (ast.Import, ast.ImportFrom))
                for alias in node.names}
    assert imported == {"__future__", "math", "typing", "torch", "_common"}, imported
    common = ast.parse((ROOT / "livip3d" / "ops" / "_common.py").read_text())
    assert not [node for node in ast.walk(common) if isinstance(node, ast.ImportFrom) and node.level], \
        "_common.py imports from the package (which may load the compiled library)"


CAMERA_BAD = test_reference_multi_camera.BAD


@pytest.mark.parametrize("change", [b[1] for b in CAMERA_BAD], ids=[b[0] for b in CAMERA_BAD])
def test_multi_camera_sample_reference_and_fake_raise_the_same(change):
    args = test_reference_multi_camera.base_args()
    change(args)
    expected = _error(lambda: reference.multi_camera_sample(**args))
    assert _fake_error(ops.multi_camera_sample, args) == expected


GATHER_BAD = [b for b in CAMERA_BAD if not b[0].startswith(("logits", "weight_mode"))]


@pytest.mark.parametrize("change", [b[1] for b in GATHER_BAD], ids=[b[0] for b in GATHER_BAD])
def test_multi_camera_gather_reference_and_fake_raise_the_same(change):
    args = test_reference_multi_camera.base_args()
    change(args)
    args = {k: v for k, v in args.items() if k not in ("logits", "weight_mode")}
    expected = _error(lambda: reference.multi_camera_gather(**args))
    assert _fake_error(ops.multi_camera_gather, args) == expected


BEV_BAD = [name for name in test_reference_bev_deformable.BAD if name not in BEV_CONVERSIONS]


@pytest.mark.parametrize("name", BEV_BAD)
def test_bev_deformable_attention_reference_and_fake_raise_the_same(name):
    build, _, _ = test_reference_bev_deformable.BAD[name]
    args, kwargs = build()
    expected = _error(lambda: reference.bev_deformable_attention(*args.values(), **kwargs))
    assert _fake_error(lambda **tensors: ops.bev_deformable_attention(**tensors, **kwargs), args) == expected


@pytest.mark.parametrize("name", test_bev_sample.BAD)
def test_bev_sample_reference_and_fake_raise_the_same(name):
    (value, grid, heads), _, _ = test_bev_sample._bad(name)
    expected = _error(lambda: reference.bev_sample(value, grid, heads))
    assert _fake_error(lambda **tensors: ops.bev_sample(**tensors, num_heads=heads),
                       dict(value=value, grid=grid)) == expected
