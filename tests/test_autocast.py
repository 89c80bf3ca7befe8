"""The sampling ops under torch.autocast. The BEV ops run inputs of mixed low / full precision in
float32 (like grid_sample), equal to the float32 call on the same values, with gradients in the
inputs' dtypes; the multi-camera ops read bf16 / fp16 levels natively (docs/design.md §11)."""
import pytest
import torch

from helpers import CAMERA_RANGE as SMALL_RANGE, camera_problem as problem, devices
from livip3d import ops


def _bev_inputs(device, generator):
    e, heads, p, hid = 16, 2, 3, 6
    d = e // heads
    return [torch.randn(2, e, 5, 7, generator=generator), torch.rand(2, 4, 2, generator=generator),
            torch.randn(2, 4, heads, p, 2, generator=generator), torch.randn(2, 4, e, generator=generator),
            torch.randn(hid, 2 * d + 2, generator=generator), torch.randn(hid, generator=generator),
            torch.randn(1, hid, generator=generator), torch.randn(1, generator=generator)], heads


@pytest.mark.parametrize("device", devices)
def test_bev_deformable_attention_mixed_dtypes_under_autocast(device):
    tensors, heads = _bev_inputs(device, torch.Generator().manual_seed(0))
    tensors = [t.to(device) for t in tensors]
    value_low = tensors[0].to(torch.bfloat16)  # a map from a bf16 conv, the rest float32
    leaves = [value_low.clone().requires_grad_()] + [t.clone().requires_grad_() for t in tensors[1:]]
    with torch.autocast(device_type=device, dtype=torch.bfloat16):
        centre, context = ops.bev_deformable_attention(*leaves, num_heads=heads)
    assert centre.dtype == context.dtype == torch.float32
    expected = ops.bev_deformable_attention(value_low.float(), *tensors[1:], num_heads=heads)
    torch.testing.assert_close(centre, expected[0], rtol=0, atol=0)
    torch.testing.assert_close(context, expected[1], rtol=0, atol=0)
    (centre.sum() + context.sum()).backward()
    assert leaves[0].grad.dtype == torch.bfloat16 and leaves[3].grad.dtype == torch.float32


@pytest.mark.parametrize("device", devices)
def test_bev_sample_under_autocast(device):
    g = torch.Generator().manual_seed(1)
    value = torch.randn(1, 8, 6, 5, generator=g).to(device, torch.bfloat16)
    grid = (torch.rand(1, 3, 2, 4, 2, generator=g) * 2.4 - 1.2).to(device)
    with torch.autocast(device_type=device, dtype=torch.bfloat16):
        out = ops.bev_sample(value, grid, 2)
    assert out.dtype == torch.float32
    torch.testing.assert_close(out, ops.bev_sample(value.float(), grid, 2), rtol=0, atol=0)


def _camera_inputs(device, np_rng):
    feats, ref, lidar2img, logits, image_size = problem(np_rng, 1, torch.float32)
    image_size = image_size.to(device) if isinstance(image_size, torch.Tensor) else image_size
    return [f.to(device) for f in feats], ref.to(device), lidar2img.to(device), logits.to(device), image_size


@pytest.mark.parametrize("device", devices)
def test_multi_camera_ops_read_low_precision_levels_natively_under_autocast(device, np_rng):
    """bf16 levels are not cast: the call under autocast is the plain call on the same bf16
    levels (float32 geometry), its output bf16, one rounding away from the float32 computation."""
    feats, ref, lidar2img, logits, image_size = _camera_inputs(device, np_rng)
    low = [f.to(torch.bfloat16) for f in feats]
    pc_range = SMALL_RANGE
    leaves = [f.clone().requires_grad_() for f in low]
    logit_leaf = logits.clone().requires_grad_()
    with torch.autocast(device_type=device, dtype=torch.bfloat16):
        out, mask = ops.multi_camera_sample(leaves, ref, lidar2img, logit_leaf, pc_range, image_size)
        sampled, mask2 = ops.multi_camera_gather(low, ref, lidar2img, pc_range, image_size)
    assert out.dtype == sampled.dtype == torch.bfloat16
    plain_out, plain_mask = ops.multi_camera_sample(low, ref, lidar2img, logits, pc_range, image_size)
    plain_sampled, _ = ops.multi_camera_gather(low, ref, lidar2img, pc_range, image_size)
    assert torch.equal(mask, plain_mask) and torch.equal(mask2, plain_mask)
    assert torch.equal(out, plain_out) and torch.equal(sampled, plain_sampled)
    # The kernels compute in float32 from the bf16 values: the float32 call on the same values,
    # rounded once to bf16.
    e_out, _ = ops.multi_camera_sample([f.float() for f in low], ref, lidar2img, logits, pc_range, image_size)
    e_sampled, _ = ops.multi_camera_gather([f.float() for f in low], ref, lidar2img, pc_range, image_size)
    assert out.float().abs().sum() > 0
    torch.testing.assert_close(out.float(), e_out, rtol=2**-8, atol=1e-6)
    torch.testing.assert_close(sampled.float(), e_sampled, rtol=2**-8, atol=1e-6)
    out.float().sum().backward()
    assert all(leaf.grad.dtype == torch.bfloat16 for leaf in leaves) and logit_leaf.grad.dtype == torch.float32
    assert any(leaf.grad.abs().sum() > 0 for leaf in leaves)


@pytest.mark.parametrize("device", devices)
def test_multi_camera_ops_under_autocast_promote_mixed_levels(device, np_rng):
    """Levels of different dtypes (one from a float32 branch) run in the widest; float32 levels
    stay float32 (autocast does not cast them down)."""
    feats, ref, lidar2img, logits, image_size = _camera_inputs(device, np_rng)
    mixed = [f.to(torch.bfloat16) if i % 2 else f for i, f in enumerate(feats)]
    assert len({f.dtype for f in mixed}) == 2
    with torch.autocast(device_type=device, dtype=torch.bfloat16):
        out, mask = ops.multi_camera_sample(mixed, ref, lidar2img, logits, SMALL_RANGE, image_size)
        full, _ = ops.multi_camera_sample(feats, ref, lidar2img, logits, SMALL_RANGE, image_size)
    expected, e_mask = ops.multi_camera_sample([f.float() for f in mixed], ref, lidar2img, logits, SMALL_RANGE,
                                               image_size)
    assert out.dtype == full.dtype == torch.float32
    assert torch.equal(mask, e_mask)
    torch.testing.assert_close(out, expected, rtol=0, atol=0)
    torch.testing.assert_close(full, ops.multi_camera_sample(feats, ref, lidar2img, logits, SMALL_RANGE,
                                                             image_size)[0], rtol=0, atol=0)
    with pytest.raises(TypeError, match="all levels must share one dtype"):  # outside autocast: the contract
        ops.multi_camera_sample(mixed, ref, lidar2img, logits, SMALL_RANGE, image_size)


def test_bev_references_follow_the_fused_autocast_rule():
    """The references of the BEV ops under autocast: the inputs cast to float32 and computed
    outside autocast, as the fused ops, so a model on the reference backend runs under autocast
    (a bf16 map meeting float32 reference points would otherwise be a dtype error)."""
    from livip3d import reference
    tensors, heads = _bev_inputs("cpu", torch.Generator().manual_seed(2))
    mixed = [tensors[0].to(torch.bfloat16)] + tensors[1:]
    with torch.autocast(device_type="cpu", dtype=torch.bfloat16):
        centre, context = reference.bev_deformable_attention(*mixed, num_heads=heads)
        sampled = reference.bev_sample(mixed[0], torch.rand(2, 4, heads, 3, 2) * 2 - 1, heads)
        fused = ops.bev_deformable_attention(*mixed, num_heads=heads)
    assert centre.dtype == context.dtype == sampled.dtype == torch.float32
    expected = reference.bev_deformable_attention(mixed[0].float(), *tensors[1:], num_heads=heads)
    torch.testing.assert_close(centre, expected[0], rtol=0, atol=0)
    torch.testing.assert_close(context, expected[1], rtol=0, atol=0)
    torch.testing.assert_close(fused[1], context, rtol=1e-5, atol=1e-5)
    with pytest.raises(TypeError, match="one dtype"):  # outside autocast: the contract
        reference.bev_deformable_attention(*mixed, num_heads=heads)
