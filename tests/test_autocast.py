"""The sampling ops under torch.autocast: inputs of mixed low / full precision are run in float32
(like grid_sample), equal to the float32 call on the same values, with gradients in the inputs'
dtypes."""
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


@pytest.mark.parametrize("device", devices)
def test_multi_camera_ops_mixed_dtypes_under_autocast(device, np_rng):
    feats, ref, lidar2img, logits, image_size = problem(np_rng, 1, torch.float32)
    feats = [f.to(device, torch.bfloat16) for f in feats]
    ref, lidar2img, logits = ref.to(device), lidar2img.to(device), logits.to(device)
    image_size = image_size.to(device) if isinstance(image_size, torch.Tensor) else image_size
    pc_range = SMALL_RANGE
    with torch.autocast(device_type=device, dtype=torch.bfloat16):
        out, mask = ops.multi_camera_sample(feats, ref, lidar2img, logits, pc_range, image_size)
        sampled, mask2 = ops.multi_camera_gather(feats, ref, lidar2img, pc_range, image_size)
    floats = [f.float() for f in feats]
    e_out, e_mask = ops.multi_camera_sample(floats, ref, lidar2img, logits, pc_range, image_size)
    e_sampled, _ = ops.multi_camera_gather(floats, ref, lidar2img, pc_range, image_size)
    assert out.dtype == sampled.dtype == torch.float32
    assert torch.equal(mask, e_mask) and torch.equal(mask2, e_mask)
    torch.testing.assert_close(out, e_out, rtol=0, atol=0)
    torch.testing.assert_close(sampled, e_sampled, rtol=0, atol=0)
