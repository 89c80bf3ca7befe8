"""livip3d.nn: the module forms of the ops give the functional ops' results (fused and reference
backends), own their parameters (gradients reach them, state_dict round trip), and keep mmcv's
``max_voxels=(train, test)`` pair; their docstring examples run (tests/test_nn_docstrings.py)."""
from __future__ import annotations

import pytest
import torch

import livip3d
from livip3d import nn as lnn
from livip3d import ops, reference
from livip3d.data.synthetic import synthetic_lidar

PILLARS = dict(voxel_size=(0.2, 0.2, 8.0), point_cloud_range=(-51.2, -51.2, -5.0, 51.2, 51.2, 3.0))


@pytest.fixture(scope="module")
def cloud():
    return synthetic_lidar(num_sweeps=2, seed=3, azimuth_steps=300)


def test_voxelization_train_and_test_max_voxels(cloud):
    module = lnn.Voxelization(max_num_points=8, max_voxels=(1000, 4000), **PILLARS)
    assert module.max_voxels == (1000, 4000) and not list(module.parameters())
    for training, limit in ((True, 1000), (False, 4000)):
        got = module.train(training)(cloud)
        expected = ops.hard_voxelize(cloud, max_points=8, max_voxels=limit, **PILLARS)
        assert len(got[0]) == limit and all(torch.equal(a, b) for a, b in zip(got, expected))
    assert lnn.Voxelization(max_voxels=500, **PILLARS).max_voxels == (500, 500)
    assert "max_voxels=(1000, 4000)" in repr(module)


def test_voxelization_static_reference_and_batches(cloud):
    clouds = [cloud, cloud[::3].contiguous()]
    fused = lnn.Voxelization(max_num_points=4, max_voxels=(800, 3000), static=True, **PILLARS).eval()
    out = fused(clouds)
    assert len(out) == 4 and out[0].shape == (2 * 3000, 4, 5) and out[1].shape[1] == 4
    expected = ops.hard_voxelize_static(clouds, max_points=4, max_voxels=3000, **PILLARS)
    assert all(torch.equal(a, b) for a, b in zip(out, expected))
    ref = lnn.Voxelization(max_num_points=4, max_voxels=(800, 3000), static=True, backend="reference", **PILLARS)
    assert all(torch.equal(a, b) for a, b in zip(ref.eval()(clouds), out))
    dense = lnn.Voxelization(max_num_points=4, max_voxels=3000, backend="reference", **PILLARS)(clouds)
    assert all(torch.equal(a, b) for a, b in zip(dense, ops.hard_voxelize(clouds, max_points=4, max_voxels=3000,
                                                                        **PILLARS)))


def test_voxelization_bad_arguments():
    with pytest.raises(ValueError, match="max_num_points"):  # -1 is dynamic voxelization (test_dynamic_voxelize.py)
        lnn.Voxelization(max_num_points=-2, **PILLARS)
    with pytest.raises(ValueError, match="max_voxels"):
        lnn.Voxelization(max_voxels=(1, 2, 3), **PILLARS)
    with pytest.raises(ValueError, match="max_num_points"):
        lnn.Voxelization(max_num_points=0, **PILLARS)
    with pytest.raises(ValueError, match="backend"):
        lnn.Voxelization(backend="cuda", **PILLARS)
    with pytest.raises(ValueError):
        lnn.Voxelization(voxel_size=(0.3, 0.3, 8.0), point_cloud_range=PILLARS["point_cloud_range"])


def test_pillar_encoder_is_the_models_and_trains(cloud):
    assert issubclass(lnn.PillarEncoder, livip3d.models.PillarEncoder)
    torch.manual_seed(0)
    module = lnn.PillarEncoder(out_channels=16, max_points=8, max_voxels=4000)
    twin = livip3d.models.PillarEncoder(out_channels=16, max_points=8, max_voxels=4000)
    twin.load_state_dict(module.state_dict())
    canvas = module(cloud)
    assert canvas.shape == (1, 16, 512, 512) and torch.equal(canvas, twin(cloud))
    canvas.square().mean().backward()
    assert module.linear.weight.grad is not None and module.linear.weight.grad.abs().sum() > 0


def _camera_problem(dtype=torch.float64):
    gen = torch.Generator().manual_seed(0)
    feats = [torch.rand(2, 3, 8, 12, 20, generator=gen, dtype=dtype), torch.rand(2, 3, 8, 6, 10, generator=gen,
                                                                                   dtype=dtype)]
    lidar2img = torch.zeros(2, 3, 4, 4, dtype=dtype)
    for cam, yaw in enumerate((0.0, 2.1, -2.1)):  # three cameras around the ego, 80 x 48 pixels
        c, s = torch.cos(torch.tensor(yaw, dtype=dtype)), torch.sin(torch.tensor(yaw, dtype=dtype))
        rotation = torch.tensor([[-s, c, 0.0], [0.0, 0.0, -1.0], [c, s, 0.0]], dtype=dtype)  # LiDAR -> x right, y down
        intrinsics = torch.tensor([[40.0, 0.0, 40.0], [0.0, 40.0, 24.0], [0.0, 0.0, 1.0]], dtype=dtype)
        lidar2img[:, cam, :3, :3] = intrinsics @ rotation
        lidar2img[:, cam, 3, 3] = 1.0
    query = torch.rand(2, 9, 32, generator=gen, dtype=dtype)
    ref = torch.rand(2, 9, 3, generator=gen, dtype=dtype)
    return query, ref, feats, lidar2img


@pytest.mark.parametrize("weight_mode", ["softmax", "sigmoid"])
def test_multi_camera_sampling_is_the_op_with_its_logits(weight_mode):
    query, ref, feats, lidar2img = _camera_problem()
    pc_range = (-10.0, -10.0, -2.0, 10.0, 10.0, 2.0)
    module = lnn.MultiCameraSampling(32, 3, 2, pc_range, weight_mode=weight_mode).double()
    assert torch.equal(module.attention_weights.weight, torch.zeros(6, 32))  # DETR3D's init: equal weights
    torch.nn.init.normal_(module.attention_weights.weight, std=0.3)
    out, mask = module(query, ref, feats, lidar2img, (48, 80))
    expected, e_mask = ops.multi_camera_sample(feats, ref, lidar2img, module.attention_weights(query), pc_range,
                                               (48, 80), weight_mode)
    assert mask.any() and torch.equal(mask, e_mask) and torch.equal(out, expected)
    reference_module = lnn.MultiCameraSampling(32, 3, 2, pc_range, weight_mode=weight_mode,
                                               backend="reference").double()
    reference_module.load_state_dict(module.state_dict())
    torch.testing.assert_close(reference_module(query, ref, feats, lidar2img, (48, 80))[0], out, rtol=1e-12, atol=1e-12)
    out.square().sum().backward()
    assert module.attention_weights.weight.grad.abs().sum() > 0
    assert sorted(module.state_dict()) == ["attention_weights.bias", "attention_weights.weight"]
    with pytest.raises(ValueError, match="query"):
        module(query[..., :16], ref, feats, lidar2img, (48, 80))


def test_bev_deformable_attention_is_the_op_with_its_parameters():
    gen = torch.Generator().manual_seed(1)
    module = lnn.BEVDeformableAttention(embed_dims=32, num_heads=4, num_points=3, hidden_dims=16).double()
    torch.nn.init.normal_(module.offsets.weight, std=0.2)
    query = torch.rand(2, 7, 32, generator=gen, dtype=torch.float64)
    ref = torch.rand(2, 7, 2, generator=gen, dtype=torch.float64)
    value = torch.rand(2, 32, 16, 20, generator=gen, dtype=torch.float64)
    centre, context = module(query, ref, value)
    offsets = module.offsets(query).view(2, 7, 4, 3, 2)
    args = (value, ref, offsets, query, module.attention_fc1.weight, module.attention_fc1.bias,
            module.attention_fc2.weight, module.attention_fc2.bias, 4, 1.5, 1.5)
    expected = ops.bev_deformable_attention(*args)
    assert torch.equal(centre, expected[0]) and torch.equal(context, expected[1])
    reference_out = reference.bev_deformable_attention(*args)
    torch.testing.assert_close(context, reference_out[1], rtol=1e-10, atol=1e-12)
    (centre.sum() + context.square().sum()).backward()
    for name, parameter in module.named_parameters():
        assert parameter.grad is not None and parameter.grad.abs().sum() > 0, name
    with pytest.raises(ValueError, match="divisible"):
        lnn.BEVDeformableAttention(embed_dims=30, num_heads=4)


def test_bev_deformable_attention_loads_qgdf_lidar_weights():
    qgdf = livip3d.models.QGDF(embed_dims=32, num_cameras=2, num_levels=1, num_heads=4, num_points=3,
                               attention_hidden=16)
    module = lnn.BEVDeformableAttention(embed_dims=32, num_heads=4, num_points=3, hidden_dims=16)
    assert torch.equal(module.offsets.bias, qgdf.offsets.bias)  # the same initial ring of offsets
    names = ("offsets", "attention_fc1", "attention_fc2")
    state = {k: v for k, v in qgdf.state_dict().items() if k.split(".")[0] in names}
    module.load_state_dict(state)  # strict: exactly these names
