"""Multi-camera projection with masked bilinear sampling, unweighted (docs/design.md §8): the per-camera,
per-level samples that DETR3D's ``feature_sampling`` returns, from the same fused kernels and
math as `multi_camera_sample`.
"""
from __future__ import annotations

from typing import Sequence

import torch

from ._common import camera_arguments, compute_dtype, eps_arg, levels_dtype_under_autocast
from ._contracts import check_multi_camera_gather
from .multi_camera_sample import ImageSize, _image_size_tensor, feature_grad_like

__all__ = ["multi_camera_gather"]


def multi_camera_gather(
    mlvl_feats: Sequence[torch.Tensor],
    reference_points: torch.Tensor,
    lidar2img: torch.Tensor,
    pc_range: Sequence[float] | torch.Tensor,
    image_size: ImageSize,
    eps: float = 1e-5,
) -> tuple[torch.Tensor, torch.Tensor]:
    """Projects reference points into every camera and samples every level there, unweighted.

    Projection, validity and sampling are exactly those of `multi_camera_sample` (depth > eps,
    strictly inside (-1, 1)^2, NaN / inf points invalid; ``F.grid_sample`` bilinear, zero padding,
    align_corners=False). Invalid (query, camera) pairs are not sampled: their samples are zero.

    Args:
        mlvl_feats: L levels, each (B, Ncam, C, H_l, W_l), one floating dtype and device.
        reference_points: (B, Nq, 3), normalized to [0, 1] over `pc_range`.
        lidar2img: (B, Ncam, 4, 4), LiDAR frame (metres) to homogeneous image pixels.
        pc_range: (x_min, y_min, z_min, x_max, y_max, z_max) in metres.
        image_size: (H, W) in pixels, or a tensor (B, Ncam, 2) of (H, W) per camera.
        eps: depth threshold, in the units of row 2 of `lidar2img`.

    Returns:
        sampled: (B, Nq, Ncam, L, C) in the levels' dtype (C contiguous); zeros where invalid.
        mask: (B, Nq, Ncam) bool.
        Gradients flow to every level and to `reference_points` (zero where invalid);
        `lidar2img` and `image_size` are treated as constants.

    Non-finite input: as in `multi_camera_sample` (NaN / inf points and cameras whose `lidar2img`
    rows 0-2 hold NaN / inf are invalid, invalid pairs read nothing; NaN / inf features propagate
    into the samples whose bilinear taps include them).

    Example::

        >>> import torch
        >>> from livip3d import ops
        >>> feats = [torch.rand(1, 2, 8, 12, 20), torch.rand(1, 2, 8, 6, 10)]  # B = 1, 2 cameras, C = 8, 2 levels
        >>> lidar2img = torch.eye(4).repeat(1, 2, 1, 1)
        >>> lidar2img[..., 2, :] = torch.tensor([1.0, 0.0, 0.0, 0.0])  # depth = x: both cameras look along x
        >>> reference_points = torch.rand(1, 5, 3)  # 5 queries, in [0, 1] over pc_range
        >>> sampled, mask = ops.multi_camera_gather(feats, reference_points, lidar2img, (-10, -10, -2, 10, 10, 2),
        ...                                         image_size=(48, 80))
        >>> sampled.shape, mask.shape  # (B, Nq, Ncam, L, C)
        (torch.Size([1, 5, 2, 2, 8]), torch.Size([1, 5, 2]))
    """
    feats, (reference_points, lidar2img), pc_range = camera_arguments(
        mlvl_feats, ((reference_points, "reference_points"), (lidar2img, "lidar2img")), pc_range)
    sizes = _image_size_tensor(image_size, feats[0], compute_dtype(feats[0], reference_points, lidar2img))
    return torch.ops.livip3d.multi_camera_gather(feats, reference_points, lidar2img, pc_range, sizes, eps_arg(eps))


@torch.library.register_fake("livip3d::multi_camera_gather")
def _multi_camera_gather_fake(mlvl_feats, reference_points, lidar2img, pc_range, image_size, eps):
    check_multi_camera_gather(mlvl_feats, reference_points, lidar2img, pc_range, image_size, eps)
    batch, cams, channels = mlvl_feats[0].shape[:3]
    queries = reference_points.shape[1]
    sampled = mlvl_feats[0].new_empty((batch, queries, cams, len(mlvl_feats), channels))
    mask = mlvl_feats[0].new_empty((batch, queries, cams), dtype=torch.bool)
    return sampled, mask


@torch.library.register_fake("livip3d::_multi_camera_gather_backward")
def _multi_camera_gather_backward_fake(grad_sampled, mlvl_feats, reference_points, lidar2img, pc_range, image_size,
                                       eps):
    check_multi_camera_gather(mlvl_feats, reference_points, lidar2img, pc_range, image_size, eps)
    return [feature_grad_like(f) for f in mlvl_feats], reference_points.new_empty(reference_points.shape)


# The autograd of multi_camera_gather and of its backward op (which refuses double backward) is
# registered in C++ (csrc/autograd/multi_camera_gather.cpp): a Python registration costs more host
# time per call than the CUDA kernels take.
levels_dtype_under_autocast("livip3d::multi_camera_gather")
