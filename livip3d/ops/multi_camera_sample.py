"""Multi-camera projection with masked bilinear sampling (docs/design.md §7), fused, differentiable.

CPU and CUDA kernels; the semantics are those of the pure-torch reference
``livip3d.reference.multi_camera.multi_camera_sample``.
"""
from __future__ import annotations

import math
import numbers
from typing import Sequence, Union

import torch
from torch._subclasses.fake_tensor import FakeTensor

from ._common import float32_under_autocast, float_list

__all__ = ["multi_camera_sample"]

WEIGHT_MODES = ("softmax", "sigmoid")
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
            (half / bfloat16 are computed in float32); levels may differ in H_l, W_l. On CUDA a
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
    feats = _levels(mlvl_feats)
    for value, name in ((reference_points, "reference_points"), (lidar2img, "lidar2img"), (logits, "logits")):
        if not isinstance(value, torch.Tensor):
            raise TypeError(f"{name} must be a torch.Tensor, got {type(value).__name__}")
    pc_range = float_list(pc_range, "pc_range", 6)
    sizes = _image_size_tensor(image_size, feats[0], _compute_dtype(feats[0], reference_points, lidar2img, logits))
    if weight_mode not in WEIGHT_MODES:
        raise ValueError(f"weight_mode must be one of {WEIGHT_MODES}, got {weight_mode!r}")
    if isinstance(eps, bool) or not isinstance(eps, numbers.Real):
        raise ValueError(f"eps must be a positive finite number, got {eps!r}")
    return torch.ops.livip3d.multi_camera_sample(feats, reference_points, lidar2img, logits, pc_range, sizes,
                                                 weight_mode, float(eps))


def _levels(mlvl_feats) -> list[torch.Tensor]:
    if isinstance(mlvl_feats, torch.Tensor) or not isinstance(mlvl_feats, Sequence):
        raise TypeError("mlvl_feats must be a list (or tuple) of L tensors (B, Ncam, C, H_l, W_l), "
                        f"got {type(mlvl_feats).__name__}")
    if len(mlvl_feats) == 0:
        raise ValueError("mlvl_feats is empty; pass at least one feature level (B, Ncam, C, H_l, W_l)")
    for level, feat in enumerate(mlvl_feats):
        if not isinstance(feat, torch.Tensor):
            raise TypeError(f"mlvl_feats[{level}] must be a torch.Tensor, got {type(feat).__name__}")
    return list(mlvl_feats)


def _compute_dtype(*tensors) -> torch.dtype:
    """The kernels' computation dtype (as the reference's): float64 if any input is, else float32."""
    return torch.float64 if any(isinstance(t, torch.Tensor) and t.dtype == torch.float64 for t in tensors) \
        else torch.float32


def _image_size_tensor(image_size: ImageSize, first, dtype: torch.dtype) -> torch.Tensor:
    """image_size as the (B, Ncam, 2) tensor of the schema. An (H, W) pair becomes a contiguous
    tensor of the computation dtype (rounded once from the Python numbers, as the reference
    rounds them), so that the kernels need no conversion launch."""
    batch, cams = (first.shape[0], first.shape[1]) if isinstance(first, torch.Tensor) and first.dim() == 5 else (1, 1)
    if isinstance(image_size, torch.Tensor):
        if tuple(image_size.shape) == (2,):
            return image_size.reshape(1, 1, 2).expand(batch, cams, 2)
        return image_size
    if isinstance(image_size, (str, bytes)) or not isinstance(image_size, Sequence) or len(image_size) != 2:
        raise ValueError(f"image_size must be an (H, W) pair or a tensor (B, Ncam, 2), got {image_size!r}")
    values = []
    for value in image_size:
        if isinstance(value, bool) or not isinstance(value, numbers.Real) or not (math.isfinite(value) and value > 0):
            raise ValueError(f"image_size must be an (H, W) pair of positive finite numbers, got {image_size!r}")
        values.append(float(value))
    if first.device.type != "cuda" or torch.compiler.is_compiling() or isinstance(first, FakeTensor):
        return torch.tensor(values, dtype=dtype, device=first.device).reshape(1, 1, 2).expand(batch, cams, 2)
    # Cached on GPUs: building it from Python numbers is a blocking host-to-device copy per call
    # (and not allowed while capturing a CUDA graph). Read only: nothing writes to it.
    key = (values[0], values[1], batch, cams, dtype, first.device)
    sizes = _IMAGE_SIZES.get(key)
    if sizes is None:
        pair = torch.tensor(values, dtype=dtype, device=first.device)
        sizes = _IMAGE_SIZES[key] = pair.reshape(1, 1, 2).expand(batch, cams, 2).contiguous()
    return sizes


_IMAGE_SIZES: dict[tuple, torch.Tensor] = {}


def _check_inputs(mlvl_feats, reference_points, lidar2img, pc_range, image_size, eps):
    """The C++ checks both ops share (check_multi_camera_inputs), for fake tensors."""
    if len(mlvl_feats) == 0:
        raise ValueError("mlvl_feats is empty; pass at least one feature level (B, Ncam, C, H_l, W_l)")
    first = mlvl_feats[0]
    for level, feat in enumerate(mlvl_feats):
        name = f"mlvl_feats[{level}]"
        if feat.dim() != 5:
            raise ValueError(f"{name} must be 5-D (B, Ncam, C, H_l, W_l), got shape {tuple(feat.shape)}")
        if not feat.dtype.is_floating_point:
            raise TypeError(f"{name} must have a floating-point dtype, got {feat.dtype}")
        if feat.dtype != first.dtype:
            raise TypeError(f"{name} has dtype {feat.dtype} but mlvl_feats[0] has {first.dtype}; "
                            "all levels must share one dtype")
        if feat.device != first.device:
            raise ValueError(f"{name} is on {feat.device} but mlvl_feats[0] is on {first.device}; "
                             "all tensor arguments must be on one device")
        if feat.shape[:3] != first.shape[:3]:
            raise ValueError(f"{name} has (B, Ncam, C) = {tuple(feat.shape[:3])} but mlvl_feats[0] has "
                             f"{tuple(first.shape[:3])}; levels may differ only in H_l and W_l")
        if feat.shape[3] < 1 or feat.shape[4] < 1:
            raise ValueError(f"{name} has an empty spatial size (H_l, W_l) = {tuple(feat.shape[3:])}")
    batch, cams = first.shape[0], first.shape[1]
    for t, name in ((reference_points, "reference_points"), (lidar2img, "lidar2img")):
        if not t.dtype.is_floating_point:
            raise TypeError(f"{name} must have a floating-point dtype, got {t.dtype}")
        if t.device != first.device:
            raise ValueError(f"{name} is on {t.device} but mlvl_feats[0] is on {first.device}; "
                             "all tensor arguments must be on one device")
    if reference_points.dim() != 3 or reference_points.shape[0] != batch or reference_points.shape[2] != 3:
        raise ValueError(f"reference_points must be (B, Nq, 3) with B = {batch}, "
                         f"got shape {tuple(reference_points.shape)}")
    if tuple(lidar2img.shape) != (batch, cams, 4, 4):
        raise ValueError(f"lidar2img must be (B, Ncam, 4, 4) = ({batch}, {cams}, 4, 4), "
                         f"got shape {tuple(lidar2img.shape)}")
    if len(pc_range) != 6:
        raise ValueError(f"pc_range must have 6 values, got {len(pc_range)}")
    if not all(math.isfinite(v) for v in pc_range):
        raise ValueError(f"pc_range must be 6 finite numbers (x_min, y_min, z_min, x_max, y_max, z_max), "
                         f"got {list(pc_range)}")
    if image_size.dtype == torch.bool or image_size.is_complex():
        raise TypeError(f"image_size must hold real numbers, got dtype {image_size.dtype}")
    if image_size.device != first.device:
        raise ValueError(f"image_size is on {image_size.device} but mlvl_feats[0] is on {first.device}; "
                         "all tensor arguments must be on one device")
    if tuple(image_size.shape) != (batch, cams, 2):
        raise ValueError(f"image_size must be a tensor (B, Ncam, 2) = ({batch}, {cams}, 2) of (H, W) per camera, "
                         f"got shape {tuple(image_size.shape)}")
    if not (math.isfinite(eps) and eps > 0):
        raise ValueError(f"eps must be a positive finite number, got {eps}")


def _check(mlvl_feats, reference_points, lidar2img, logits, pc_range, image_size, weight_mode, eps):
    """The C++ checks of multi_camera_sample (csrc/multi_camera_sample.cpp), for fake tensors."""
    _check_inputs(mlvl_feats, reference_points, lidar2img, pc_range, image_size, eps)
    first = mlvl_feats[0]
    batch, cams, levels, queries = first.shape[0], first.shape[1], len(mlvl_feats), reference_points.shape[1]
    if not logits.dtype.is_floating_point:
        raise TypeError(f"logits must have a floating-point dtype, got {logits.dtype}")
    if logits.device != first.device:
        raise ValueError(f"logits is on {logits.device} but mlvl_feats[0] is on {first.device}; "
                         "all tensor arguments must be on one device")
    if logits.dim() != 3 or tuple(logits.shape[:2]) != (batch, queries):
        raise ValueError(f"logits must be (B, Nq, Ncam * L) = ({batch}, {queries}, {cams * levels}), "
                         f"got shape {tuple(logits.shape)}")
    if logits.shape[2] != cams * levels:
        raise ValueError(f"logits' last dim must be Ncam * L = {cams} * {levels} = {cams * levels} "
                         f"(camera-major, level-minor), got {logits.shape[2]}")
    if weight_mode not in WEIGHT_MODES:
        raise ValueError(f"weight_mode must be one of {WEIGHT_MODES}, got '{weight_mode}'")


@torch.library.register_fake("livip3d::multi_camera_sample")
def _multi_camera_sample_fake(mlvl_feats, reference_points, lidar2img, logits, pc_range, image_size, weight_mode,
                              eps):
    _check(mlvl_feats, reference_points, lidar2img, logits, pc_range, image_size, weight_mode, eps)
    batch, cams, channels = mlvl_feats[0].shape[:3]
    queries = reference_points.shape[1]
    out = mlvl_feats[0].new_empty((batch, queries, channels))
    mask = mlvl_feats[0].new_empty((batch, queries, cams), dtype=torch.bool)
    return out, mask


@torch.library.register_fake("livip3d::_multi_camera_sample_backward")
def _multi_camera_sample_backward_fake(grad_out, mlvl_feats, reference_points, lidar2img, logits, pc_range,
                                       image_size, weight_mode, eps):
    _check(mlvl_feats, reference_points, lidar2img, logits, pc_range, image_size, weight_mode, eps)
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
float32_under_autocast("livip3d::multi_camera_sample")
