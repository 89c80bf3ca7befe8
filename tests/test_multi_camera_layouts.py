"""multi_camera_sample / multi_camera_gather with levels in other memory layouts: channels-last
(C innermost, read in place on CUDA), a permuted batch / camera order, non-dense views. Results
must not depend on the layout; on CUDA the feature gradients keep the levels' strides."""
from __future__ import annotations

import pytest
import torch

from helpers import (
    CAMERA_RANGE as SMALL_RANGE,
    WEIGHT_MODES,
    camera_forward_backward as forward_backward,
    camera_problem as problem,
    devices,
)
from livip3d import ops


def channels_last(level: torch.Tensor) -> torch.Tensor:
    """The same values, C innermost: strides of a (B, Ncam, H, W, C) array."""
    return level.permute(0, 1, 3, 4, 2).contiguous().permute(0, 1, 4, 2, 3)


def cams_first(level: torch.Tensor) -> torch.Tensor:
    """The same values, camera-major batches: strides of a (Ncam, B, C, H, W) array."""
    return level.transpose(0, 1).contiguous().transpose(0, 1)


def strided_view(level: torch.Tensor) -> torch.Tensor:
    """The same values as a non-dense view (every other column of a wider array)."""
    wide = torch.zeros(*level.shape[:-1], 2 * level.shape[-1], dtype=level.dtype, device=level.device)
    wide[..., ::2] = level
    return wide[..., ::2]


LAYOUTS = {"channels_last": channels_last, "cams_first": cams_first, "strided_view": strided_view}


def _gather(feats, ref, lidar2img, logits, pc_range, image_size, weight_mode):
    sampled, mask = ops.multi_camera_gather(feats, ref, lidar2img, pc_range, image_size)
    return (sampled * logits.sum(-1)[..., None, None, None]), mask


@pytest.mark.parametrize("device", devices)
@pytest.mark.parametrize("layout", list(LAYOUTS))
@pytest.mark.parametrize("weight_mode", WEIGHT_MODES)
def test_sample_layout_does_not_change_results(layout, weight_mode, device, np_rng):
    feats, ref, lidar2img, logits, image_size = problem(np_rng, 4, torch.float64)
    feats, ref, lidar2img, logits = ([f.to(device) for f in feats], ref.to(device), lidar2img.to(device),
                                     logits.to(device))
    image_size = image_size.to(device) if isinstance(image_size, torch.Tensor) else image_size
    grad_out = torch.randn(ref.shape[0], ref.shape[1], feats[0].shape[2], dtype=torch.float64, device=device)
    laid = [LAYOUTS[layout](f) for f in feats]
    assert all(torch.equal(a, b) for a, b in zip(laid, feats)) and laid[0].stride() != feats[0].stride()
    args = (ref, lidar2img, logits, SMALL_RANGE, image_size, weight_mode, grad_out)
    out, mask, grads = forward_backward(ops.multi_camera_sample, laid, *args)
    e_out, e_mask, expected = forward_backward(ops.multi_camera_sample, feats, *args)
    assert torch.equal(mask, e_mask) and bool(mask.any())
    assert torch.equal(out, e_out)  # the same sums in the same order
    for level, (g, e) in enumerate(zip(grads, expected)):
        torch.testing.assert_close(g, e, rtol=1e-12, atol=1e-12)  # atomics may add in another order
        if level < len(feats) and device == "cuda" and layout != "strided_view":
            assert g.stride() == laid[level].stride(), level  # read in place: gradient in its layout


@pytest.mark.parametrize("device", devices)
@pytest.mark.parametrize("layout", list(LAYOUTS))
def test_gather_layout_does_not_change_results(layout, device, np_rng):
    feats, ref, lidar2img, logits, image_size = problem(np_rng, 2, torch.float64)
    feats, ref, lidar2img, logits = ([f.to(device) for f in feats], ref.to(device), lidar2img.to(device),
                                     logits.to(device))
    image_size = image_size.to(device) if isinstance(image_size, torch.Tensor) else image_size
    queries, cams = ref.shape[1], feats[0].shape[1]
    grad_out = torch.randn(ref.shape[0], queries, cams, len(feats), feats[0].shape[2], dtype=torch.float64,
                           device=device)
    laid = [LAYOUTS[layout](f) for f in feats]
    args = (ref, lidar2img, logits, SMALL_RANGE, image_size, "softmax", grad_out)
    out, mask, grads = forward_backward(_gather, laid, *args)
    e_out, e_mask, expected = forward_backward(_gather, feats, *args)
    assert torch.equal(mask, e_mask) and torch.equal(out, e_out)
    for g, e in zip(grads, expected):
        torch.testing.assert_close(g, e, rtol=1e-12, atol=1e-12)


@pytest.mark.cuda
@pytest.mark.parametrize("weight_mode", WEIGHT_MODES)
def test_opcheck_channels_last_cuda(weight_mode, np_rng):
    """The fake kernels' gradient strides match the CUDA kernels' for channels-last levels."""
    feats, ref, lidar2img, logits, image_size = problem(np_rng, 1, torch.float32)
    feats = [channels_last(f.cuda()).requires_grad_() for f in feats]
    ref, logits = ref.nan_to_num(0.5).cuda().requires_grad_(), logits.cuda().requires_grad_()
    lidar2img = lidar2img.cuda()
    image_size = image_size.cuda() if isinstance(image_size, torch.Tensor) else image_size
    args = (feats, ref, lidar2img, logits, list(SMALL_RANGE), image_size, weight_mode, 1e-5)
    torch.library.opcheck(torch.ops.livip3d.multi_camera_sample.default, args)
    grad_out = torch.randn(ref.shape[0], ref.shape[1], feats[0].shape[2], device="cuda")
    torch.library.opcheck(torch.ops.livip3d._multi_camera_sample_backward.default,
                          (grad_out, [f.detach() for f in feats], ref.detach(), lidar2img, logits.detach(),
                           list(SMALL_RANGE), image_size, weight_mode, 1e-5))
