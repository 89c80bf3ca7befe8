"""Argument handling shared by the op wrappers."""
from __future__ import annotations

import math
from typing import Sequence, Union

import torch

Clouds = Union[torch.Tensor, Sequence[torch.Tensor]]


def float_list(value: Sequence[float] | torch.Tensor, name: str, length: int) -> list[float]:
    """`value` as a list of `length` Python floats, or a ValueError naming `name`."""
    if isinstance(value, torch.Tensor):
        value = value.tolist()
    try:
        values = [float(v) for v in value]
    except (TypeError, ValueError) as error:
        raise ValueError(f"{name} must be a sequence of {length} numbers, got {value!r}") from error
    if len(values) != length:
        raise ValueError(f"{name} must have {length} values, got {len(values)}")
    return values


def grid_dims(voxel_size: Sequence[float], point_cloud_range: Sequence[float]) -> tuple[int, int, int]:
    """(nx, ny, nz): the cells of the grid, with the checks the C++ side makes."""
    dims = []
    for axis in range(3):
        lo, hi, size = point_cloud_range[axis], point_cloud_range[axis + 3], voxel_size[axis]
        if not (math.isfinite(lo) and math.isfinite(hi) and lo < hi):
            raise ValueError(f"point_cloud_range: the {'xyz'[axis]} low end ({lo}) must be finite and below the high end ({hi})")
        if not (math.isfinite(size) and size > 0):
            raise ValueError(f"voxel_size: the {'xyz'[axis]} size must be positive and finite, got {size}")
        cells = (hi - lo) / size
        rounded = round(cells)
        # The tolerance covers the rounding of the inputs (float32 sizes too), not a partial cell.
        if rounded < 1 or abs(cells - rounded) > 1e-6 * max(1.0, rounded):
            raise ValueError(
                f"voxel_size: the {'xyz'[axis]} extent of point_cloud_range ({hi - lo}) must be a whole "
                f"multiple of the voxel size ({size}), got {cells} cells"
            )
        dims.append(rounded)
    return dims[0], dims[1], dims[2]


def flatten_clouds(points: Clouds) -> tuple[torch.Tensor, list[int]]:
    """One (N, C) tensor and the per-cloud sizes ([] for a single unbatched cloud)."""
    if isinstance(points, torch.Tensor):
        return points, []
    clouds = list(points)
    if not clouds:
        raise ValueError("points: an empty list of clouds; pass at least one (N, C) tensor")
    first = clouds[0]
    for index, cloud in enumerate(clouds):
        if not isinstance(cloud, torch.Tensor) or cloud.dim() != 2:
            raise ValueError(f"points[{index}] must be a 2-D tensor (N, C), got {type(cloud).__name__} "
                             f"{tuple(cloud.shape) if isinstance(cloud, torch.Tensor) else ''}")
        if cloud.shape[1] != first.shape[1]:
            raise ValueError(f"points[{index}] has {cloud.shape[1]} channels but points[0] has {first.shape[1]}")
        if cloud.dtype != first.dtype:
            raise TypeError(f"points[{index}] is {cloud.dtype} but points[0] is {first.dtype}")
        if cloud.device != first.device:
            raise ValueError(f"points[{index}] is on {cloud.device} but points[0] is on {first.device}")
    return torch.cat(clouds), [cloud.shape[0] for cloud in clouds]


def check_points(points: torch.Tensor, name: str = "points") -> None:
    if points.dim() != 2:
        raise ValueError(f"{name} must be a 2-D tensor (N, C), got shape {tuple(points.shape)}")
    if points.shape[1] < 3:
        raise ValueError(f"{name} must have at least 3 channels (x, y, z), got {points.shape[1]}")
    if not points.dtype.is_floating_point:
        raise TypeError(f"{name} must have a floating dtype, got {points.dtype}")


def not_differentiable(op: str, hint: str):
    """An autograd backward that refuses, naming `op`: its outputs are data, not functions to train."""

    def backward(ctx, *grads):
        raise RuntimeError(f"livip3d.ops.{op} is not differentiable; {hint}")

    return backward


def check_limits(max_points: int, max_voxels: int) -> None:
    if max_points < 1:
        raise ValueError(f"max_points must be at least 1, got {max_points}")
    if max_voxels < 1:
        raise ValueError(f"max_voxels must be at least 1, got {max_voxels}")


def float32_under_autocast(op_name: str) -> None:
    """Under torch.autocast (CUDA or CPU), run `op_name` with its floating inputs cast to float32,
    as autocast runs grid_sample: the sampling ops take one dtype for all their tensors, and a
    bf16 feature map meeting a float32 query would otherwise be an error. float64 stays float64."""
    for device_type in ("cuda", "cpu"):
        torch.library.register_autocast(op_name, device_type, torch.float32)
