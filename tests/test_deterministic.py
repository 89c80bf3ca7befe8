"""torch.use_deterministic_algorithms(True) and the backwards (docs/design.md §13.6): the CUDA
backwards that scatter with float atomicAdd raise, naming the op (a warning with warn_only=True);
every other backward, and every CPU backward, is bitwise equal over 20 repeats under that setting."""
from __future__ import annotations

import warnings

import numpy as np
import pytest
import torch

from helpers import CAMERA_RANGE, devices, stable_seed
from helpers import bev_attention_inputs as bev_inputs
from helpers import random_camera_problem as random_problem
from livip3d import ops

REPEATS = 20


@pytest.fixture
def deterministic():
    """torch.use_deterministic_algorithms(True) for the test, restored after."""
    before, warn_only = torch.are_deterministic_algorithms_enabled(), torch.is_deterministic_algorithms_warn_only_enabled()
    torch.use_deterministic_algorithms(True)
    yield
    torch.use_deterministic_algorithms(before, warn_only=warn_only)


def _bev_attention(device):
    gen = torch.Generator().manual_seed(stable_seed("deterministic bev"))
    inputs = bev_inputs((2, 40, 8, 2, 6, 7, 4, 5, 1.5), "any", 2.0, dtype=torch.float32, generator=gen)
    return [t.to(device) for t in inputs], lambda *t: ops.bev_deformable_attention(*t, num_heads=2)


def _bev_sample(device):
    gen = torch.Generator().manual_seed(stable_seed("deterministic bev_sample"))
    value = torch.randn(2, 8, 6, 7, generator=gen)
    grid = torch.rand(2, 40, 2, 4, 2, generator=gen) * 2.2 - 1.1
    return [value.to(device), grid.to(device)], lambda v, g: ops.bev_sample(v, g, 2)


def _camera(device, gather):
    rng = np.random.default_rng(stable_seed(f"deterministic camera {gather}"))
    feats, ref, lidar2img, logits, image_size = random_problem(rng, batch=2, queries=30, cams=3, channels=8,
                                                               level_sizes=[(5, 7), (2, 3)], per_camera=False,
                                                               dtype=torch.float32)
    feats = [f.to(device) for f in feats]
    ref, lidar2img, logits = ref.to(device), lidar2img.to(device), logits.to(device)
    if gather:
        return [feats, ref], lambda f, r: ops.multi_camera_gather(f, r, lidar2img, CAMERA_RANGE, image_size)
    return [feats, ref, logits], lambda f, r, g: ops.multi_camera_sample(f, r, lidar2img, g, CAMERA_RANGE, image_size)


def _pillar_scatter(device):
    gen = torch.Generator().manual_seed(stable_seed("deterministic scatter"))
    coors = torch.stack([torch.randint(0, 2, (200,), generator=gen), torch.zeros(200, dtype=torch.long),
                         torch.randint(0, 9, (200,), generator=gen), torch.randint(0, 11, (200,), generator=gen)], 1)
    features = torch.randn(200, 16, generator=gen)
    coors = coors.int().to(device)
    return [features.to(device)], lambda x: ops.pillar_scatter(x, coors, (9, 11), 2)


def _pillar_features(device):
    gen = torch.Generator().manual_seed(stable_seed("deterministic features"))
    voxels = torch.randn(60, 8, 5, generator=gen)
    num_points = torch.randint(0, 9, (60,), generator=gen).int().to(device)
    coors = torch.stack([torch.zeros(60, dtype=torch.long), torch.zeros(60, dtype=torch.long),
                         torch.randint(0, 8, (60,), generator=gen), torch.randint(0, 8, (60,), generator=gen)], 1)
    coors = coors.int().to(device)
    return [voxels.to(device)], lambda v: ops.pillar_features(v, num_points, coors, (0.5, 0.5, 4.0),
                                                              (-2.0, -2.0, -2.0, 2.0, 2.0, 2.0), with_distance=True)


ATOMIC_ON_CUDA = {
    "bev_deformable_attention": _bev_attention,
    "bev_sample": _bev_sample,
    "multi_camera_sample": lambda device: _camera(device, gather=False),
    "multi_camera_gather": lambda device: _camera(device, gather=True),
}
DETERMINISTIC_EVERYWHERE = {"pillar_scatter": _pillar_scatter, "pillar_features": _pillar_features}


def _forward_backward(make, device):
    inputs, fn = make(device)
    leaves = [[x.detach().clone().requires_grad_() for x in t] if isinstance(t, list) else
              t.detach().clone().requires_grad_() for t in inputs]
    outputs = fn(*leaves)
    outputs = outputs if isinstance(outputs, tuple) else (outputs,)
    gen = torch.Generator().manual_seed(1)
    loss = sum((o * torch.randn(o.shape, generator=gen).to(o)).sum() for o in outputs if o.requires_grad)
    flat = [x for t in leaves for x in (t if isinstance(t, list) else [t])]
    grads = torch.autograd.grad(loss, flat)
    return [o.detach() for o in outputs] + list(grads)


def _assert_repeatable(make, device):
    first = _forward_backward(make, device)
    for repeat in range(REPEATS - 1):
        again = _forward_backward(make, device)
        for i, (a, b) in enumerate(zip(first, again)):
            assert torch.equal(a, b), f"repeat {repeat + 1}: result {i} differs"


@pytest.mark.parametrize("op", list(ATOMIC_ON_CUDA) + list(DETERMINISTIC_EVERYWHERE))
def test_cpu_backwards_are_deterministic(op, deterministic):
    _assert_repeatable({**ATOMIC_ON_CUDA, **DETERMINISTIC_EVERYWHERE}[op], "cpu")


@pytest.mark.parametrize("op", list(DETERMINISTIC_EVERYWHERE))
@pytest.mark.parametrize("device", devices)
def test_deterministic_backwards_repeat_bitwise(op, device, deterministic):
    _assert_repeatable(DETERMINISTIC_EVERYWHERE[op], device)


@pytest.mark.cuda
@pytest.mark.parametrize("op", list(ATOMIC_ON_CUDA))
def test_atomic_cuda_backwards_raise_under_deterministic_mode(op, deterministic):
    inputs, fn = ATOMIC_ON_CUDA[op]("cuda")
    with torch.no_grad():
        fn(*inputs)  # the forward is deterministic: no error
    with pytest.raises(RuntimeError, match=rf"livip3d\.ops\.{op} backward \(CUDA\) does not have a deterministic"):
        _forward_backward(ATOMIC_ON_CUDA[op], "cuda")
    torch.use_deterministic_algorithms(True, warn_only=True)
    with warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter("always")
        _forward_backward(ATOMIC_ON_CUDA[op], "cuda")
    assert any(f"livip3d.ops.{op} backward (CUDA)" in str(w.message) for w in caught), [str(w.message) for w in caught]


@pytest.mark.cuda
@pytest.mark.parametrize("op", list(ATOMIC_ON_CUDA))
def test_atomic_cuda_backwards_run_without_deterministic_mode(op):
    assert not torch.are_deterministic_algorithms_enabled()
    cuda = _forward_backward(ATOMIC_ON_CUDA[op], "cuda")
    cpu = _forward_backward(ATOMIC_ON_CUDA[op], "cpu")
    for a, b in zip(cuda, cpu):
        torch.testing.assert_close(a.cpu(), b, rtol=1e-4, atol=1e-5)
