"""QGDF: shapes, gradients to every parameter, ablations, absent modalities, backends agree."""
import pytest
import torch

from livip3d.models.qgdf import QGDF, GateSchedule

PC_RANGE = (-10.0, -10.0, -3.0, 10.0, 10.0, 3.0)
IMAGE_SIZE = (32, 48)


def camera_rig(batch: int) -> torch.Tensor:
    """(B, 2, 4, 4): a forward- and a backward-looking pinhole camera, f = 24 px."""
    intrinsics = torch.tensor([[24.0, 0, 24.0, 0], [0, 24.0, 16.0, 0], [0, 0, 1, 0], [0, 0, 0, 1]])
    forward = torch.tensor([[0.0, -1, 0, 0], [0, 0, -1, 0], [1, 0, 0, 0], [0, 0, 0, 1]])
    backward = torch.tensor([[0.0, 1, 0, 0], [0, 0, -1, 0], [-1, 0, 0, 0], [0, 0, 0, 1]])
    return torch.stack([intrinsics @ forward, intrinsics @ backward]).expand(batch, 2, 4, 4).clone()


def inputs(batch=2, num_query=7, embed=32, dtype=torch.float32, seed=0):
    gen = torch.Generator().manual_seed(seed)
    levels = [torch.randn(batch, 2, embed, h, w, generator=gen, dtype=dtype) for h, w in ((8, 12), (4, 6))]
    return dict(
        query=torch.randn(num_query, batch, embed, generator=gen, dtype=dtype),
        query_pos=torch.randn(num_query, batch, embed, generator=gen, dtype=dtype),
        reference_points=torch.rand(batch, num_query, 3, generator=gen, dtype=dtype),
        mlvl_feats=levels, lidar2img=camera_rig(batch).to(dtype), image_size=IMAGE_SIZE,
        bev=torch.randn(batch, embed, 10, 12, generator=gen, dtype=dtype))


def make(embed=32, **kwargs):
    torch.manual_seed(1)
    return QGDF(embed, num_cameras=2, num_levels=2, pc_range=PC_RANGE, num_heads=4, dropout=0.0, **kwargs)


def randomize_weights(module, std):
    with torch.no_grad():
        for p in module.parameters():
            if p.dim() > 1:
                p.normal_(std=std)


def test_shapes_and_gate_range():
    module = make()
    out, gates = module(**inputs())
    assert out.shape == (7, 2, 32) and gates.shape == (2, 7, 2)
    torch.testing.assert_close(gates.sum(-1), torch.ones(2, 7))
    assert (gates >= 0.1 - 1e-6).all() and (gates <= 0.9 + 1e-6).all()


def test_gradients_reach_every_parameter():
    module = make()
    randomize_weights(module, 0.1)  # the zero-initialized ones would give zero grads downstream
    args = inputs()
    out, gates = module(**args)
    (out.square().sum() + gates[..., 1].sum()).backward()
    missing = [name for name, p in module.named_parameters() if p.grad is None or not p.grad.abs().sum() > 0]
    assert not missing, missing


def test_no_gating_is_equal_weights():
    out, gates = make(use_gating=False)(**inputs())
    assert torch.equal(gates, torch.full_like(gates, 0.5))


def test_no_offsets_is_centre_only():
    module = make(use_offsets=False)
    args = inputs()
    out, _ = module(**args)
    with torch.no_grad():
        module.offsets.weight.normal_()
        module.offsets.bias.normal_()
        module.attention_fc1.weight.normal_()
    out2, _ = module(**args)
    torch.testing.assert_close(out2, out)
    full = make()
    full.load_state_dict(module.state_dict())
    assert not torch.allclose(full(**args)[0], out)


def test_absent_modalities_are_zero_features():
    module = make()
    args = inputs()
    q = (args["query"] + args["query_pos"]).transpose(0, 1)
    assert torch.equal(module.image_feature(q, args["reference_points"], None, None, None), torch.zeros_like(q))
    assert torch.equal(module.lidar_feature(q, args["reference_points"], None), torch.zeros_like(q))
    no_lidar, _ = module(**{**args, "bev": None})
    no_camera, _ = module(**{**args, "mlvl_feats": None, "lidar2img": None})
    neither, _ = module(**{**args, "bev": None, "mlvl_feats": None, "lidar2img": None})
    assert no_lidar.shape == no_camera.shape == neither.shape == (7, 2, 32)
    assert torch.isfinite(neither).all()


def test_bad_calibration_is_a_clear_error():
    args = inputs()
    with pytest.raises(ValueError, match="lidar2img"):
        make()(**{**args, "lidar2img": args["lidar2img"][:, :1]})
    with pytest.raises(ValueError, match="bev"):
        make()(**{**args, "bev": args["bev"][:, :16]})


def test_gate_schedule_is_saved_state():
    module = make()
    assert module.gate_schedule.current() == (4.0, 0.1)
    module.gate_schedule.set_step(28000)
    assert module.gate_schedule.current() == (1.0, 0.0)
    fresh = make()
    fresh.load_state_dict(module.state_dict())
    assert fresh.gate_schedule.current() == (1.0, 0.0)
    _, gates = fresh(**inputs())
    assert ((gates >= 0) & (gates <= 1)).all()
    schedule = GateSchedule(switch_step=5)
    schedule.set_step(4)
    assert schedule.current() == (4.0, 0.1)


def test_fused_and_reference_backends_agree_float64():
    module = make(backend="reference").double()
    args = inputs(dtype=torch.float64)
    randomize_weights(module, 0.2)
    out_ref, gates_ref = module(**args)
    grads_ref = torch.autograd.grad(out_ref.sum(), list(module.parameters()))
    module.ops.select("fused")
    out_fused, gates_fused = module(**args)
    grads_fused = torch.autograd.grad(out_fused.sum(), list(module.parameters()))
    torch.testing.assert_close(out_fused, out_ref, rtol=1e-9, atol=1e-9)
    torch.testing.assert_close(gates_fused, gates_ref, rtol=1e-9, atol=1e-9)
    for a, b in zip(grads_fused, grads_ref):
        torch.testing.assert_close(a, b, rtol=1e-7, atol=1e-9)


@pytest.mark.parametrize("dtype", [torch.float64, torch.float32])
@pytest.mark.parametrize("layout", ["contiguous", "channels_last"])
def test_fused_value_projection_is_conv_then_group_norm(dtype, layout):
    """The fused backend's matmul + group statistics + multiply-add is Conv2d(1x1) + GroupNorm:
    same values and gradients (to the map and every parameter), a channels-last result."""
    module = make().to(dtype)
    randomize_weights(module, 0.2)
    gen = torch.Generator().manual_seed(5)
    with torch.no_grad():
        norm = module.value_proj[1]
        norm.weight.copy_(torch.rand(norm.weight.shape, generator=gen, dtype=dtype) + 0.5)
        norm.bias.copy_(torch.randn(norm.bias.shape, generator=gen, dtype=dtype))
    bev = torch.randn(2, 32, 10, 12, generator=gen, dtype=dtype) * 3 + 1
    if layout == "channels_last":
        bev = bev.contiguous(memory_format=torch.channels_last)
    bev.requires_grad_()
    upstream = torch.randn(2, 32, 10, 12, generator=gen, dtype=dtype)
    leaves = [bev, *module.value_proj.parameters()]
    want = module.value_proj(bev)
    want_grads = torch.autograd.grad((want * upstream).sum(), leaves)
    assert module.ops.fused
    got = module.project_value(bev)
    got_grads = torch.autograd.grad((got * upstream).sum(), leaves)
    assert got.is_contiguous(memory_format=torch.channels_last)
    tol = dict(rtol=1e-10, atol=1e-10) if dtype == torch.float64 else dict(rtol=1e-5, atol=1e-5)
    torch.testing.assert_close(got, want, **tol)
    for a, b in zip(got_grads, want_grads):
        torch.testing.assert_close(a, b, **tol)
    module.ops.select("reference")
    assert torch.equal(module.project_value(bev), want)


def test_gate_schedule_tensors_follow_the_step():
    schedule = GateSchedule(switch_step=5)
    for step, expected in ((0, (4.0, 0.1)), (4, (4.0, 0.1)), (5, (1.0, 0.0)), (9, (1.0, 0.0))):
        schedule.set_step(step)
        temperature, floor = schedule.current_tensors(torch.float32)
        assert temperature.dtype == floor.dtype == torch.float32 and temperature.dim() == 0
        assert (float(temperature), float(floor)) == pytest.approx(expected)
