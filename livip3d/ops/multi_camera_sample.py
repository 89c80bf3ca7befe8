"""Multi-camera projection with masked bilinear sampling (docs/design.md §7), fused, differentiable.

CPU and CUDA kernels; the semantics are those of the pure-torch reference
``livip3d.reference.multi_camera.multi_camera_sample``.
"""
from __future__ import annotations

from typing import Sequence, Union

import torch
from torch._subclasses.fake_tensor import FakeTensor

from ._common import (batch_and_cams, camera_arguments, compute_dtype, eps_arg, levels_dtype_under_autocast,
                      image_size_tensor, image_size_values, weight_mode_arg)
from ._contracts import check_multi_camera_sample

__all__ = ["multi_camera_sample"]

ImageSize = Union[Sequence[float], torch.Tensor]


def multi_camera_sample(
    mlvl_feats: Sequence[torch.Tensor],
    reference_points: torch.Tensor,
    lidar2img: torch.Tensor,
    logits: torch.Tensor,
    pc_range: Sequence[float] | torch.Tensor,
    image_size: ImageSize,
    weight_mode: str = "softmax",
    eps: float = 1e-5,
) -> tuple[torch.Tensor, torch.Tensor]:
    """Projects reference points into every camera and sums their masked, weighted bilinear samples.

    Per query: the point ``p = reference_points * (max - min) + min`` is projected by each camera's
    ``lidar2img``; the (query, camera) pair is valid when the depth is above `eps` and the normalized
    pixel ``(x / max(d, eps) / W * 2 - 1, y / max(d, eps) / H * 2 - 1)`` lies strictly inside
    (-1, 1)^2 (NaN / inf points are invalid). Every level of every valid camera is sampled once
    (``F.grid_sample`` bilinear, zero padding, align_corners=False) and the samples are summed with
    weights from `logits`. One fused pass per query: invalid cameras are not sampled and no
    (B, C, Nq, Ncam, 1, L) tensor is ever built.

    Args:
        mlvl_feats: L feature levels, each (B, Ncam, C, H_l, W_l), one floating dtype and device
            (half / bfloat16 are computed in float32, and read as they are under torch.autocast);
            levels may differ in H_l, W_l. On CUDA a
            dense level is read in place in any dimension order; channels-last (C innermost,
            e.g. ``x.permute(0, 1, 3, 4, 2).contiguous().permute(0, 1, 4, 2, 3)``, or the view of a
            ``torch.channels_last`` (B * Ncam, C, H, W) map) makes each tap one coalesced read and
            is several times faster than the contiguous layout; the feature gradients then have
            the levels' strides. On the CPU the levels are made contiguous.
        reference_points: (B, Nq, 3), normalized to [0, 1] over `pc_range`.
        lidar2img: (B, Ncam, 4, 4), LiDAR frame (metres) to homogeneous image pixels.
        logits: (B, Nq, Ncam * L), camera-major, level-minor (entry ``cam * L + level``).
        pc_range: (x_min, y_min, z_min, x_max, y_max, z_max) in metres.
        image_size: (H, W) in pixels, or a tensor (B, Ncam, 2) of (H, W) per camera: the size
            pixels are normalized by (DETR3D uses the unpadded image).
        weight_mode: "softmax": softmax over the valid entries of all Ncam * L entries of a query
            (all zero when none is valid); "sigmoid": DETR3D's ``sigmoid(logit) * mask``.
        eps: depth threshold, in the units of row 2 of `lidar2img`.

    The computation runs in float64 if any of the levels, reference_points, lidar2img or logits is
    float64, else in float32.

    Returns:
        out: (B, Nq, C) in the levels' dtype, the weighted sum of the samples.
        mask: (B, Nq, Ncam) bool, the validity of each (query, camera).
        Gradients flow to every level, to `logits` and to `reference_points` (zero where a query
        is valid in no camera); `lidar2img` and `image_size` are treated as constants.

    Non-finite input (as the reference): a NaN / inf reference point is invalid in every camera
    (zero output row, zero gradient); a NaN / inf in rows 0-2 of a camera's `lidar2img` makes that
    camera invalid for every query; the features and logits of invalid pairs are never read (no
    NaN from them, zero gradient). NaN / inf in what a valid pair reads propagate with IEEE
    arithmetic: a feature value into the samples whose bilinear taps include it, a NaN logit into
    its query's softmax (all its weights) or its own sigmoid weight.

    Example::

        >>> import torch
        >>> from livip3d import ops
        >>> feats = [torch.rand(1, 2, 8, 12, 20), torch.rand(1, 2, 8, 6, 10)]  # B = 1, 2 cameras, C = 8, 2 levels
        >>> lidar2img = torch.eye(4).repeat(1, 2, 1, 1)
        >>> lidar2img[..., 2, :] = torch.tensor([1.0, 0.0, 0.0, 0.0])  # depth = x: both cameras look along x
        >>> reference_points = torch.rand(1, 5, 3)  # 5 queries, in [0, 1] over pc_range
        >>> logits = torch.zeros(1, 5, 2 * 2)  # per query: Ncam * L entries, camera-major
        >>> out, mask = ops.multi_camera_sample(feats, reference_points, lidar2img, logits,
        ...                                     (-10, -10, -2, 10, 10, 2), image_size=(48, 80))
        >>> out.shape, mask.shape
        (torch.Size([1, 5, 8]), torch.Size([1, 5, 2]))
    """
    feats, (reference_points, lidar2img, logits), pc_range = camera_arguments(
        mlvl_feats, ((reference_points, "reference_points"), (lidar2img, "lidar2img"), (logits, "logits")), pc_range)
    sizes = _image_size_tensor(image_size, feats[0], compute_dtype(feats[0], reference_points, lidar2img, logits))
    return torch.ops.livip3d.multi_camera_sample(feats, reference_points, lidar2img, logits, pc_range, sizes,
                                                 weight_mode_arg(weight_mode), eps_arg(eps))


def _image_size_tensor(image_size: ImageSize, first, dtype: torch.dtype) -> torch.Tensor:
    """image_size as the (B, Ncam, 2) tensor of the schema. An (H, W) pair becomes a contiguous
    tensor of the computation dtype (rounded once from the Python numbers, as the reference
    rounds them), so that the kernels need no conversion launch."""
    batch, cams = batch_and_cams(first)
    if isinstance(image_size, torch.Tensor) or first.device.type != "cuda" or torch.compiler.is_compiling() \
            or isinstance(first, FakeTensor):
        return image_size_tensor(image_size, batch, cams, first.device, dtype)
    # Cached on GPUs: building it from Python numbers is a blocking host-to-device copy per call
    # (and not allowed while capturing a CUDA graph). Read only: nothing writes to it.
    values = image_size_values(image_size)
    key = (values[0], values[1], batch, cams, dtype, first.device)
    sizes = _IMAGE_SIZES.get(key)
    if sizes is None:
        pair = torch.tensor(values, dtype=dtype, device=first.device)
        sizes = _IMAGE_SIZES[key] = pair.reshape(1, 1, 2).expand(batch, cams, 2).contiguous()
    return sizes


_IMAGE_SIZES: dict[tuple, torch.Tensor] = {}


@torch.library.register_fake("livip3d::multi_camera_sample")
def _multi_camera_sample_fake(mlvl_feats, reference_points, lidar2img, logits, pc_range, image_size, weight_mode,
                              eps):
    check_multi_camera_sample(mlvl_feats, reference_points, lidar2img, logits, pc_range, image_size, weight_mode, eps)
    batch, cams, channels = mlvl_feats[0].shape[:3]
    queries = reference_points.shape[1]
    out = mlvl_feats[0].new_empty((batch, queries, channels))
    mask = mlvl_feats[0].new_empty((batch, queries, cams), dtype=torch.bool)
    return out, mask


@torch.library.register_fake("livip3d::_multi_camera_sample_backward")
def _multi_camera_sample_backward_fake(grad_out, mlvl_feats, reference_points, lidar2img, logits, pc_range,
                                       image_size, weight_mode, eps):
    check_multi_camera_sample(mlvl_feats, reference_points, lidar2img, logits, pc_range, image_size, weight_mode, eps)
    return ([feature_grad_like(f) for f in mlvl_feats], reference_points.new_empty(reference_points.shape),
            logits.new_empty(logits.shape))


def feature_grad_like(level: torch.Tensor) -> torch.Tensor:
    """The layout of a level's gradient: the level's strides on CUDA where it is read in place
    (dense), contiguous otherwise (what the kernels return)."""
    # empty_like keeps the strides of a non-overlapping dense tensor, like the CUDA kernels.
    return torch.empty_like(level) if level.is_cuda else level.new_empty(level.shape)


# The autograd of multi_camera_sample and of its backward op (which refuses double backward) is
# registered in C++ (csrc/autograd/multi_camera_sample.cpp): a Python registration would cost more
# host time per call than the CUDA kernels take.
levels_dtype_under_autocast("livip3d::multi_camera_sample")
