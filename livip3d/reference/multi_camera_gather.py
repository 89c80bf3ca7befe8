"""Pure-torch reference of `livip3d.ops.multi_camera_gather`: the unweighted per-camera, per-level
samples of the multi-camera projection (`multi_camera_sample` without the weighted sum).

Built from the reference projection (`project_reference_points`) and one ``F.grid_sample`` per
level; differentiable through torch autograd with respect to the levels and the reference points.
"""
from __future__ import annotations

from typing import Sequence

import torch
import torch.nn.functional as F

from ..ops._common import batch_and_cams, camera_arguments, compute_dtype, eps_arg, image_size_tensor
from ..ops._contracts import check_multi_camera_gather
from .multi_camera import EPS, ImageSize, project_reference_points

__all__ = ["multi_camera_gather"]


def multi_camera_gather(
    mlvl_feats: Sequence[torch.Tensor],
    reference_points: torch.Tensor,
    lidar2img: torch.Tensor,
    pc_range: Sequence[float] | torch.Tensor,
    image_size: ImageSize,
    eps: float = EPS,
) -> tuple[torch.Tensor, torch.Tensor]:
    """Reference of `livip3d.ops.multi_camera_gather` (same arguments and outputs).

    Args:
        mlvl_feats: L levels, each (B, Ncam, C, H_l, W_l), one floating dtype and device.
        reference_points: (B, Nq, 3), normalized to [0, 1] over `pc_range`.
        lidar2img: (B, Ncam, 4, 4), LiDAR frame (metres) to homogeneous image pixels.
        pc_range: (x_min, y_min, z_min, x_max, y_max, z_max) in metres.
        image_size: (H, W) in pixels, or a tensor (B, Ncam, 2) of (H, W) per camera.
        eps: depth threshold, in the units of row 2 of `lidar2img`.

    Returns:
        sampled: (B, Nq, Ncam, L, C) in the levels' dtype; zeros where the (query, camera) pair is
        invalid (computed in float64 if any input is float64, else float32).
        mask: (B, Nq, Ncam) bool.

    Example::

        >>> import torch
        >>> from livip3d import reference
        >>> feats = [torch.rand(1, 2, 8, 12, 20), torch.rand(1, 2, 8, 6, 10)]  # B=1, 2 cameras, C=8
        >>> lidar2img = torch.eye(4).repeat(1, 2, 1, 1)  # a camera looking along x
        >>> lidar2img[..., 2, :] = torch.tensor([1.0, 0.0, 0.0, 0.0])  # depth = x
        >>> sampled, mask = reference.multi_camera_gather(feats, torch.rand(1, 5, 3), lidar2img,
        ...                                               (-10, -10, -2, 10, 10, 2), (48, 80))
        >>> sampled.shape, mask.shape
        (torch.Size([1, 5, 2, 2, 8]), torch.Size([1, 5, 2]))
    """
    # Converted as the op's wrapper converts them (livip3d/ops/_common.py), then checked by the op's
    # contract (livip3d/ops/_contracts.py): the fused op's errors.
    mlvl_feats, (reference_points, lidar2img), pc_range = camera_arguments(
        mlvl_feats, ((reference_points, "reference_points"), (lidar2img, "lidar2img")), pc_range)
    device = mlvl_feats[0].device
    dtype = compute_dtype(mlvl_feats[0], reference_points, lidar2img)
    sizes = image_size_tensor(image_size, *batch_and_cams(mlvl_feats[0]), device, dtype)
    eps = eps_arg(eps)
    batch, cams, channels = check_multi_camera_gather(mlvl_feats, reference_points, lidar2img, pc_range, sizes, eps)
    grid, _, valid = project_reference_points(reference_points.to(dtype), lidar2img.to(dtype), pc_range,
                                              sizes, eps)  # (B, Ncam, Nq, 2), (B, Ncam, Nq)
    zero = torch.zeros((), dtype=dtype, device=device)
    # invalid points are sampled at the image centre (finite), then dropped by a select
    grid = torch.where(valid[..., None], grid, zero)
    queries = reference_points.shape[1]
    samples = []
    for feat in mlvl_feats:
        height, width = feat.shape[3], feat.shape[4]
        flat = feat.to(dtype).reshape(batch * cams, channels, height, width)
        sampled = F.grid_sample(flat, grid.reshape(batch * cams, queries, 1, 2), mode="bilinear",
                                padding_mode="zeros", align_corners=False)
        samples.append(sampled.reshape(batch, cams, channels, queries).permute(0, 3, 1, 2))  # (B, Nq, Ncam, C)
    mask = valid.permute(0, 2, 1)
    sampled = torch.where(mask[..., None, None], torch.stack(samples, dim=3), zero)
    return sampled.to(mlvl_feats[0].dtype), mask
