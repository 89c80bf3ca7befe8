"""The argument contract of every fused op, written once in Python.

The C++ ``check_<op>`` of each op (``csrc/<op>.cpp``) validates what the op receives on every
backend. Fake tensors never reach it, so the fake kernels (``livip3d/ops/<op>.py``) run the
``check_<op>`` here instead, and the pure-torch references (``livip3d/reference/``) run the same
functions before they compute: one Python copy of each contract, with the error types and messages
of the C++ checks (docs/design.md §11, "Argument checks"). Where a function here checks less than
its C++ check, its docstring says what it leaves out. The checks of pillar_features, pillar_scatter
and pillar_encode word some messages differently from their C++ checks (same error types, and the
words the tests match).

The arguments are those of the op's schema (``torch.ops.livip3d.<op>``): Python lists of floats and
ints, an ``image_size`` tensor, sizes that may be SymInts under tracing (a size check that needs a
concrete number is made only where the size is one). Turning a user's arguments into these
(``int_arg``, ``float_list``, ``flatten_clouds``, ...) is the wrappers' job, in ``_common.py``.

This module must not import the compiled library: the references use it without one.
"""
from __future__ import annotations

import math
from typing import Sequence

import torch

from ._common import (INT32_MAX, INT64_MAX, MAX_VOXELIZE_POINTS, VOXEL_KEY_LIMIT, WEIGHT_MODES, checked_product,
                      grid_dims)

__all__ = [
    "WEIGHT_MODES",
    "check_attention_mlp",
    "check_bev_deformable_attention",
    "check_bev_sample",
    "check_eps",
    "check_hard_voxelize",
    "check_image_size",
    "check_multi_camera_gather",
    "check_multi_camera_inputs",
    "check_multi_camera_sample",
    "check_offset_scale",
    "check_pc_range",
    "check_pillar_encode",
    "check_pillar_features",
    "check_pillar_scatter",
    "check_temperature",
    "check_tensor_like",
]


# ------------------------------------------------------------------ hard_voxelize, pillar_encode
def _check_points(points: torch.Tensor, name: str = "points") -> None:
    if points.dim() != 2:
        raise ValueError(f"{name} must be a 2-D tensor (N, C), got shape {tuple(points.shape)}")
    if points.shape[1] < 3:
        raise ValueError(f"{name} must have at least 3 channels (x, y, z), got {points.shape[1]}")
    if not points.dtype.is_floating_point:
        raise TypeError(f"{name} must have a floating dtype, got {points.dtype}")


def _check_limits(max_points: int, max_voxels: int, num_samples: int | None = None, channels: int | None = None,
                  num_cells: int | None = None, num_points: int | None = None) -> None:
    """The size checks of check_hard_voxelize; the optional sizes are checked where given."""
    if max_points < 1:
        raise ValueError(f"max_points must be at least 1, got {max_points}")
    if max_voxels < 1:
        raise ValueError(f"max_voxels must be at least 1, got {max_voxels}")
    if max_points > INT32_MAX:
        raise ValueError(f"max_points must be at most 2^31 - 1 ({INT32_MAX}), got {max_points}")
    if num_samples is None:
        return
    if num_cells is not None and num_cells * num_samples > VOXEL_KEY_LIMIT:
        raise ValueError(f"the grid has {num_cells} cells, which times {num_samples} samples exceeds the 2^32 - 2 "
                         f"({VOXEL_KEY_LIMIT}) voxel keys hard_voxelize supports: use larger voxels or voxelize "
                         "fewer clouds per call")
    if isinstance(num_points, int) and num_points > MAX_VOXELIZE_POINTS:
        raise ValueError(f"points has {num_points} rows, more than the 2^30 ({MAX_VOXELIZE_POINTS}) hard_voxelize "
                         "supports")
    checked_product((num_samples, max_voxels), "B x max_voxels (output rows of hard_voxelize_static)", INT32_MAX,
                    "the 2^31 - 1 rows hard_voxelize supports")
    if channels is not None:
        checked_product((num_samples * max_voxels, max_points, channels), "B x max_voxels x max_points x C",
                        INT64_MAX, "the int64 element count of a tensor, 2^63 - 1")


def check_hard_voxelize(points: torch.Tensor, sample_sizes: Sequence[int], voxel_size: Sequence[float],
                        point_cloud_range: Sequence[float], max_points: int, max_voxels: int) -> tuple[int, int, int]:
    """check_hard_voxelize (csrc/hard_voxelize.cpp) of hard_voxelize and hard_voxelize_static,
    without its checks of the sample_sizes values (non-negative, adding up to N); returns the
    grid's (nx, ny, nz)."""
    _check_points(points)
    _check_limits(max_points, max_voxels)
    nx, ny, nz = grid_dims(voxel_size, point_cloud_range)
    channels = points.shape[1]
    _check_limits(max_points, max_voxels, num_samples=max(len(sample_sizes), 1), num_cells=nx * ny * nz,
                  channels=channels if isinstance(channels, int) else None, num_points=points.shape[0])
    return nx, ny, nz


def check_dynamic_voxelize(points: torch.Tensor, voxel_size: Sequence[float], point_cloud_range: Sequence[float]) -> None:
    """check_dynamic_voxelize (csrc/dynamic_voxelize.cpp) of dynamic_voxelize, for what a fake
    tensor shows."""
    _check_points(points)
    if len(voxel_size) != 3:
        raise ValueError(f"voxel_size must have 3 values (x, y, z), got {len(voxel_size)}")
    if len(point_cloud_range) != 6:
        raise ValueError("point_cloud_range must have 6 values (x_min, y_min, z_min, x_max, y_max, z_max), got "
                         f"{len(point_cloud_range)}")
    grid_dims(voxel_size, point_cloud_range)
    num_points = points.shape[0]
    if isinstance(num_points, int) and num_points > MAX_VOXELIZE_POINTS:
        raise ValueError(f"points has {num_points} rows, more than the 2^30 ({MAX_VOXELIZE_POINTS}) dynamic_voxelize "
                         "supports")


def check_pillar_encode(points: torch.Tensor, sample_sizes: Sequence[int], voxel_size: Sequence[float],
                        point_cloud_range: Sequence[float], max_points: int, max_voxels: int, weight: torch.Tensor,
                        bias: torch.Tensor, with_center_z: bool = False,
                        with_distance: bool = False) -> tuple[int, int]:
    """check_pillar_encode (csrc/pillar_encode.cpp), without the sample_sizes and size-limit checks
    it shares with check_hard_voxelize (the argument checks of max_points and max_voxels are made);
    returns the canvas' (ny, nx)."""
    _check_points(points)
    _check_limits(max_points, max_voxels)
    nx, ny, nz = grid_dims(voxel_size, point_cloud_range)
    if nz != 1:
        raise ValueError(f"pillar_encode needs a pillar grid (one z cell), got {nz} z cells")
    _check_folded_pfn(weight, bias, points, "points", points.shape[1], with_center_z, with_distance)
    return ny, nx


def _check_folded_pfn(weight: torch.Tensor, bias: torch.Tensor, like: torch.Tensor, like_name: str, channels: int,
                      with_center_z: bool, with_distance: bool) -> None:
    """check_folded_pfn (csrc/pillar_features.cpp): weight (F, decorated width) and bias (F,) in
    the dtype and on the device of `like`."""
    width = channels + 5 + int(with_center_z) + int(with_distance)
    if weight.dim() != 2 or weight.shape[1] != width:
        raise ValueError(f"weight must have shape (F, {width}), got {tuple(weight.shape)}")
    if bias.dim() != 1 or bias.shape[0] != weight.shape[0]:
        raise ValueError(f"bias must have shape ({weight.shape[0]},), got {tuple(bias.shape)}")
    for name, tensor in (("weight", weight), ("bias", bias)):
        if tensor.dtype != like.dtype:
            raise TypeError(f"{name} ({tensor.dtype}) must have the dtype of {like_name} ({like.dtype})")
        if tensor.device != like.device:
            raise ValueError(f"{name} ({tensor.device}) must be on the device of {like_name} ({like.device})")


# ------------------------------------------------------------------ pillar_features, pillar_scatter
def check_pillar_features(voxels: torch.Tensor, num_points: torch.Tensor, coors: torch.Tensor,
                          voxel_size: Sequence[float], point_cloud_range: Sequence[float]) -> tuple[int, int, int]:
    """check_pillar_features (csrc/pillar_features.cpp); returns the grid's (nx, ny, nz)."""
    if voxels.dim() != 3 or voxels.shape[2] < 3:
        raise ValueError(f"voxels must be a 3-D tensor (M, max_points, C >= 3), got shape {tuple(voxels.shape)}")
    if not voxels.dtype.is_floating_point:
        raise TypeError(f"voxels must have a floating dtype, got {voxels.dtype}")
    if num_points.shape != voxels.shape[:1]:
        raise ValueError(f"num_points must have shape ({voxels.shape[0]},) to match voxels, got {tuple(num_points.shape)}")
    if coors.dim() != 2 or coors.shape[0] != voxels.shape[0] or coors.shape[1] not in (3, 4):
        raise ValueError(f"coors must have shape ({voxels.shape[0]}, 3) or ({voxels.shape[0]}, 4), got {tuple(coors.shape)}")
    for name, tensor in (("num_points", num_points), ("coors", coors)):
        if tensor.dtype != torch.int32:
            raise TypeError(f"{name} must be int32, got {tensor.dtype}")
        if tensor.device != voxels.device:
            raise ValueError(f"{name} ({tensor.device}) must be on the device of voxels ({voxels.device})")
    return grid_dims(voxel_size, point_cloud_range)


def check_pillar_pfn(voxels: torch.Tensor, num_points: torch.Tensor, coors: torch.Tensor, voxel_size: Sequence[float],
                     point_cloud_range: Sequence[float], weight: torch.Tensor, bias: torch.Tensor,
                     with_center_z: bool = False, with_distance: bool = False) -> None:
    """check_pillar_pfn (csrc/pillar_pfn.cpp)."""
    check_pillar_features(voxels, num_points, coors, voxel_size, point_cloud_range)
    if voxels.shape[1] < 1:
        raise ValueError(f"voxels must have at least one slot (max_points >= 1) for the max over the slots, "
                         f"got shape {tuple(voxels.shape)}")
    _check_folded_pfn(weight, bias, voxels, "voxels", voxels.shape[2], with_center_z, with_distance)


def check_pillar_scatter(pillar_features: torch.Tensor, coors: torch.Tensor, ny: int, nx: int,
                         batch_size: int) -> None:
    """check_pillar_scatter (csrc/pillar_scatter.cpp)."""
    if pillar_features.dim() != 2:
        raise ValueError(f"pillar_features must be a 2-D tensor (M, F), got shape {tuple(pillar_features.shape)}")
    if coors.dim() != 2 or coors.shape[0] != pillar_features.shape[0] or coors.shape[1] not in (3, 4):
        raise ValueError(f"coors must have shape ({pillar_features.shape[0]}, 3) or ({pillar_features.shape[0]}, 4), "
                         f"got {tuple(coors.shape)}")
    if coors.dtype != torch.int32:
        raise TypeError(f"coors must be int32, got {coors.dtype}")
    if not pillar_features.dtype.is_floating_point:
        raise TypeError(f"pillar_features must have a floating dtype, got {pillar_features.dtype}")
    if coors.device != pillar_features.device:
        raise ValueError(f"coors ({coors.device}) must be on the device of pillar_features "
                         f"({pillar_features.device})")
    if ny < 1 or nx < 1 or batch_size < 1:
        raise ValueError(f"grid_size ({ny}, {nx}) and batch_size ({batch_size}) must be positive")
    rows, channels = pillar_features.shape
    if isinstance(rows, int) and rows > INT32_MAX:
        raise ValueError(f"pillar_features has {rows} rows, more than the 2^31 - 1 pillar_scatter supports")
    checked_product((batch_size, ny, nx), "the canvas cells batch_size x ny x nx", INT64_MAX, "2^63 - 1")
    if isinstance(channels, int):
        checked_product((batch_size, channels, ny, nx), "the canvas size batch_size x F x ny x nx", INT64_MAX,
                        "2^63 - 1")


# --------------------------------------------------------- multi_camera_sample, multi_camera_gather
def _check_floating_on(tensor: torch.Tensor, name: str, device: torch.device) -> None:
    if not tensor.dtype.is_floating_point:
        raise TypeError(f"{name} must have a floating-point dtype, got {tensor.dtype}")
    if tensor.device != device:
        raise ValueError(f"{name} is on {tensor.device} but mlvl_feats[0] is on {device}; "
                         "all tensor arguments must be on one device")


def check_image_size(image_size: torch.Tensor, batch: int, cams: int, device: torch.device) -> None:
    """The image_size checks of check_multi_camera_inputs: a real (B, Ncam, 2) tensor on `device`."""
    if image_size.dtype == torch.bool or image_size.is_complex():
        raise TypeError(f"image_size must hold real numbers, got dtype {image_size.dtype}")
    if image_size.device != device:
        raise ValueError(f"image_size is on {image_size.device} but mlvl_feats[0] is on {device}; "
                         "all tensor arguments must be on one device")
    if tuple(image_size.shape) != (batch, cams, 2):
        raise ValueError(f"image_size must be a tensor (B, Ncam, 2) = ({batch}, {cams}, 2) of (H, W) per camera, "
                         f"got shape {tuple(image_size.shape)}")


def check_pc_range(pc_range: Sequence[float]) -> None:
    if len(pc_range) != 6:
        raise ValueError(f"pc_range must have 6 values, got {len(pc_range)}")
    if not all(math.isfinite(v) for v in pc_range):
        raise ValueError(f"pc_range must be 6 finite numbers (x_min, y_min, z_min, x_max, y_max, z_max), "
                         f"got {list(pc_range)}")


def check_eps(eps: float) -> None:
    if not (math.isfinite(eps) and eps > 0):
        raise ValueError(f"eps must be a positive finite number, got {eps}")


def check_multi_camera_inputs(mlvl_feats: Sequence[torch.Tensor], reference_points: torch.Tensor,
                              lidar2img: torch.Tensor, pc_range: Sequence[float], image_size: torch.Tensor,
                              eps: float) -> tuple[int, int, int]:
    """check_multi_camera_inputs (csrc/multi_camera_sample.cpp), the checks both multi-camera ops
    share; returns (B, Ncam, C)."""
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
    batch, cams, channels = first.shape[:3]
    _check_floating_on(reference_points, "reference_points", first.device)
    _check_floating_on(lidar2img, "lidar2img", first.device)
    if reference_points.dim() != 3 or reference_points.shape[0] != batch or reference_points.shape[2] != 3:
        raise ValueError(f"reference_points must be (B, Nq, 3) with B = {batch}, "
                         f"got shape {tuple(reference_points.shape)}")
    if tuple(lidar2img.shape) != (batch, cams, 4, 4):
        raise ValueError(f"lidar2img must be (B, Ncam, 4, 4) = ({batch}, {cams}, 4, 4), "
                         f"got shape {tuple(lidar2img.shape)}")
    check_pc_range(pc_range)
    check_image_size(image_size, batch, cams, first.device)
    check_eps(eps)
    return batch, cams, channels


#: multi_camera_gather checks exactly what both multi-camera ops share.
check_multi_camera_gather = check_multi_camera_inputs


def check_multi_camera_sample(mlvl_feats: Sequence[torch.Tensor], reference_points: torch.Tensor,
                              lidar2img: torch.Tensor, logits: torch.Tensor, pc_range: Sequence[float],
                              image_size: torch.Tensor, weight_mode: str, eps: float) -> tuple[int, int, int]:
    """check_multi_camera_sample (csrc/multi_camera_sample.cpp); returns (B, Ncam, C)."""
    batch, cams, channels = check_multi_camera_inputs(mlvl_feats, reference_points, lidar2img, pc_range, image_size,
                                                      eps)
    levels, queries = len(mlvl_feats), reference_points.shape[1]
    _check_floating_on(logits, "logits", mlvl_feats[0].device)
    if logits.dim() != 3 or tuple(logits.shape[:2]) != (batch, queries):
        raise ValueError(f"logits must be (B, Nq, Ncam * L) = ({batch}, {queries}, {cams * levels}), "
                         f"got shape {tuple(logits.shape)}")
    if logits.shape[2] != cams * levels:
        raise ValueError(f"logits' last dim must be Ncam * L = {cams} * {levels} = {cams * levels} "
                         f"(camera-major, level-minor), got {logits.shape[2]}")
    if weight_mode not in WEIGHT_MODES:
        raise ValueError(f"weight_mode must be one of {WEIGHT_MODES}, got '{weight_mode}'")
    return batch, cams, channels


# ------------------------------------------------------------ bev_sample, bev_deformable_attention
def check_tensor_like(tensor: torch.Tensor, name: str, dim: int, like: torch.Tensor | None,
                      like_name: str = "value") -> None:
    """A floating `dim`-D tensor of the dtype and device of `like` (the C++ check_like of
    bev_deformable_attention); with no `like`, any floating dtype and device."""
    if not tensor.dtype.is_floating_point:
        raise TypeError(f"{name} must have a floating dtype, got {tensor.dtype}")
    if tensor.dim() != dim:
        raise ValueError(f"{name} must be a {dim}-D tensor, got shape {tuple(tensor.shape)}")
    if like is None:
        return
    if tensor.dtype != like.dtype:
        raise TypeError(f"{name} is {tensor.dtype} but {like_name} is {like.dtype}; pass every tensor in one dtype")
    if tensor.device != like.device:
        raise ValueError(f"{name} is on {tensor.device} but {like_name} is on {like.device}")


def _check_value_and_heads(value: torch.Tensor, num_heads: int) -> int:
    """The checks of the BEV map and num_heads both BEV ops open with; returns the head dim D."""
    if not value.dtype.is_floating_point:
        raise TypeError(f"value must have a floating dtype, got {value.dtype}")
    if value.dim() != 4:
        raise ValueError(f"value must be a 4-D tensor (B, E, H, W), got shape {tuple(value.shape)}")
    if num_heads < 1:
        raise ValueError(f"num_heads must be at least 1, got {num_heads}")
    channels, height, width = value.shape[1:]
    if channels % num_heads:
        raise ValueError(f"value has E = {channels} channels, not divisible by num_heads = {num_heads}")
    if height < 1 or width < 1:
        raise ValueError(f"value must have H, W >= 1, got shape {tuple(value.shape)}")
    return channels // num_heads


def check_bev_sample(value: torch.Tensor, grid: torch.Tensor, num_heads: int) -> int:
    """check_bev_sample (csrc/bev_sample.cpp); returns the head dim D."""
    head_dim = _check_value_and_heads(value, num_heads)
    if grid.dtype != value.dtype:
        raise TypeError(f"grid is {grid.dtype} but value is {value.dtype}; pass both in one dtype")
    if grid.device != value.device:
        raise ValueError(f"grid is on {grid.device} but value is on {value.device}")
    batch = value.shape[0]
    if grid.dim() != 5 or grid.shape[0] != batch or grid.shape[2] != num_heads or grid.shape[4] != 2:
        raise ValueError(f"grid must be (B, Nq, num_heads, P, 2) = ({batch}, Nq, {num_heads}, P, 2), "
                         f"got shape {tuple(grid.shape)}")
    sizes = (grid.shape[0], grid.shape[1], num_heads, grid.shape[3], head_dim)
    if all(isinstance(v, int) for v in sizes):
        checked_product(sizes, "the samples B x Nq x num_heads x P x D", INT64_MAX,
                        "the int64 element count of a tensor, 2^63 - 1")
    return head_dim


def check_attention_mlp(w1: torch.Tensor, b1: torch.Tensor, w2: torch.Tensor, b2: torch.Tensor, head_dim: int,
                        like: torch.Tensor, like_name: str = "value") -> None:
    """The attention MLP's weights: (hidden, 2D + 2), (hidden,), (1, hidden), (1,), in the dtype and
    on the device of `like` (the MLP checks of check_bev_deformable_attention)."""
    for tensor, name, dim in ((w1, "w1", 2), (b1, "b1", 1), (w2, "w2", 2), (b2, "b2", 1)):
        check_tensor_like(tensor, name, dim, like, like_name)
    hidden = w1.shape[0]
    if w1.shape[1] != 2 * head_dim + 2:
        raise ValueError(f"w1 must be (hidden, 2 * D + 2) = (hidden, {2 * head_dim + 2}) for head dim D = {head_dim}, "
                         f"got shape {tuple(w1.shape)}")
    if hidden < 1:
        raise ValueError(f"w1 must have at least one hidden unit, got shape {tuple(w1.shape)}")
    if b1.shape[0] != hidden:
        raise ValueError(f"b1 must be (hidden,) = ({hidden},) to match w1, got shape {tuple(b1.shape)}")
    if tuple(w2.shape) != (1, hidden):
        raise ValueError(f"w2 must be (1, hidden) = (1, {hidden}) to match w1, got shape {tuple(w2.shape)}")
    if b2.shape[0] != 1:
        raise ValueError(f"b2 must be (1,), got shape {tuple(b2.shape)}")


def check_offset_scale(offset_scale: float) -> None:
    if not (math.isfinite(offset_scale) and offset_scale >= 0):
        raise ValueError(f"offset_scale must be finite and >= 0 (BEV cells), got {offset_scale}")


def check_temperature(temperature: float) -> None:
    if not (math.isfinite(temperature) and temperature > 0):
        raise ValueError(f"temperature must be finite and > 0, got {temperature}")


def check_bev_deformable_attention(value: torch.Tensor, reference_xy: torch.Tensor, offsets: torch.Tensor,
                                   query: torch.Tensor, w1: torch.Tensor, b1: torch.Tensor, w2: torch.Tensor,
                                   b2: torch.Tensor, num_heads: int, offset_scale: float, temperature: float) -> int:
    """check_bev_deformable_attention (csrc/bev_deformable_attention.cpp), without its 2^31 - 1
    limit on P and hidden; returns the head dim D."""
    head_dim = _check_value_and_heads(value, num_heads)
    batch, channels = value.shape[:2]
    for tensor, name, dim in ((reference_xy, "reference_xy", 3), (offsets, "offsets", 5), (query, "query", 3)):
        check_tensor_like(tensor, name, dim, value)
    if reference_xy.shape[0] != batch or reference_xy.shape[2] != 2:
        raise ValueError(f"reference_xy must be (B, Nq, 2) with B = {batch} (the B of value), "
                         f"got shape {tuple(reference_xy.shape)}")
    nq = reference_xy.shape[1]
    if tuple(offsets.shape[:3]) != (batch, nq, num_heads) or offsets.shape[3] < 1 or offsets.shape[4] != 2:
        raise ValueError(f"offsets must be (B, Nq, num_heads, P, 2) = ({batch}, {nq}, {num_heads}, P >= 1, 2), "
                         f"got shape {tuple(offsets.shape)}")
    if tuple(query.shape) != (batch, nq, channels):
        raise ValueError(f"query must be (B, Nq, E) = ({batch}, {nq}, {channels}), got shape {tuple(query.shape)}")
    check_attention_mlp(w1, b1, w2, b2, head_dim, value)
    check_offset_scale(offset_scale)
    check_temperature(temperature)
    return head_dim
