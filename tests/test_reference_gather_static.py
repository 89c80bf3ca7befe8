"""livip3d.reference.multi_camera_gather and hard_voxelize_static: the fused ops match them (the
README says every op has its reference); shapes, padding rows, gradients, a batch of clouds."""
from __future__ import annotations

import pytest
import torch

from livip3d import ops, reference
from livip3d.data.synthetic import synthetic_lidar

from helpers import (
    CAMERA_CONFIGS as CONFIGS,
    CAMERA_RANGE as SMALL_RANGE,
    CAMERA_TOL as TOL,
    camera_problem as problem,
    gather_backward,
    reference_gather,
)

PILLARS = dict(voxel_size=(0.2, 0.2, 8.0), point_cloud_range=(-51.2, -51.2, -5.0, 51.2, 51.2, 3.0))


def test_every_op_has_a_reference():
    names = [name for name in ops.__all__ if name not in ("cuda_available", "cuda_compiled")]
    assert [name for name in names if not callable(getattr(reference, name, None))] == []


@pytest.mark.parametrize("dtype", [torch.float32, torch.float64])
@pytest.mark.parametrize("config", range(len(CONFIGS)))
def test_multi_camera_gather_reference(config, dtype, np_rng):
    feats, ref, lidar2img, _, image_size = problem(np_rng, config, dtype)
    sampled, mask = reference.multi_camera_gather(feats, ref, lidar2img, SMALL_RANGE, image_size)
    expected, e_mask = reference_gather(feats, ref, lidar2img, SMALL_RANGE, image_size)
    assert torch.equal(sampled, expected) and torch.equal(mask, e_mask) and mask.any()
    fused, f_mask = ops.multi_camera_gather(feats, ref, lidar2img, SMALL_RANGE, image_size)
    assert torch.equal(f_mask, mask)
    torch.testing.assert_close(fused, sampled, **TOL[dtype])
    grad = torch.randn(sampled.shape, dtype=dtype, generator=torch.Generator().manual_seed(config))
    _, _, got = gather_backward(reference.multi_camera_gather, feats, ref, lidar2img, SMALL_RANGE, image_size, grad)
    _, _, fused_grads = gather_backward(ops.multi_camera_gather, feats, ref, lidar2img, SMALL_RANGE, image_size, grad)
    for a, b in zip(fused_grads, got):
        torch.testing.assert_close(a, b, rtol=1e-4 if dtype == torch.float32 else 1e-10,
                                   atol=1e-4 if dtype == torch.float32 else 1e-10)


def test_multi_camera_gather_reference_checks_arguments():
    feats = [torch.rand(1, 2, 4, 6, 8)]
    with pytest.raises(ValueError, match="lidar2img"):
        reference.multi_camera_gather(feats, torch.rand(1, 3, 3), torch.eye(4).expand(1, 3, 4, 4), SMALL_RANGE, (6, 8))
    with pytest.raises(ValueError, match="eps"):
        reference.multi_camera_gather(feats, torch.rand(1, 3, 3), torch.eye(4).expand(1, 2, 4, 4), SMALL_RANGE, (6, 8),
                                      eps=0.0)


@pytest.mark.parametrize("batched", [False, True])
def test_hard_voxelize_static_reference(batched):
    clouds = [synthetic_lidar(num_sweeps=2, seed=s, azimuth_steps=300) for s in range(3)]
    points = clouds if batched else clouds[0]
    max_voxels = 3000  # fewer than the occupied pillars: the cut-off is exercised
    got = reference.hard_voxelize_static(points, max_points=8, max_voxels=max_voxels, **PILLARS)
    fused = ops.hard_voxelize_static(points, max_points=8, max_voxels=max_voxels, **PILLARS)
    for name, a, b in zip(("voxels", "coors", "num_points", "num_voxels"), got, fused):
        assert a.dtype == b.dtype and torch.equal(a, b), name
    voxels, coors, num_points, num_voxels = got
    rows = (3 if batched else 1) * max_voxels
    assert voxels.shape == (rows, 8, 5) and coors.shape == (rows, 4 if batched else 3)
    count = int(num_voxels.sum())
    assert 0 < count <= rows and (num_voxels <= max_voxels).all()
    dynamic = reference.hard_voxelize(points, max_points=8, max_voxels=max_voxels, **PILLARS)
    assert torch.equal(voxels[:count], dynamic[0]) and torch.equal(coors[:count], dynamic[1])
    assert (coors[count:] == -1).all() and (num_points[count:] == 0).all() and (voxels[count:] == 0).all()
