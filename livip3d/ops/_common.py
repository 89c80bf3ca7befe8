"""Argument handling shared by the op wrappers."""
from __future__ import annotations

import math
import numbers
import operator
from collections.abc import Iterable
from typing import Sequence, Union

import torch

Clouds = Union[torch.Tensor, Sequence[torch.Tensor]]

INT32_MAX = 2**31 - 1
INT64_MAX = 2**63 - 1
#: The most cells one axis of a voxel grid may have (cell indices are int32, 2^31 - 1 kept free).
MAX_AXIS_CELLS = 2**31 - 2
#: hard_voxelize's (sample, cell) keys are 32-bit, one value kept for "no voxel".
VOXEL_KEY_LIMIT = 2**32 - 2
#: hard_voxelize's GPU hash table indexes its 2^ceil(log2(2N)) slots in int32.
MAX_VOXELIZE_POINTS = 2**30


def int_arg(value, name: str) -> int:
    """`value` as a Python int: an int, a numpy integer or a one-element integer tensor. Anything
    else (a float such as 2.7 or 2.0, a string, a bool) is a TypeError naming `name`: it is never
    truncated or parsed."""
    if isinstance(value, bool) or (isinstance(value, torch.Tensor) and value.dtype == torch.bool):
        raise TypeError(f"{name} must be an integer, got bool {value!r}")
    try:
        return operator.index(value)
    except TypeError:
        pass
    if isinstance(value, torch.SymInt):
        return value
    raise TypeError(f"{name} must be an integer, got {type(value).__name__} {value!r}")


def float_arg(value, name: str) -> float:
    """`value` as a Python float: any real number (int, float, numpy scalar, one-element real
    tensor) but a bool or a string, which are a TypeError naming `name`. Finiteness is the
    caller's check."""
    if isinstance(value, torch.Tensor) and value.numel() == 1 and value.dtype != torch.bool \
            and not value.is_complex():
        return float(value)
    if isinstance(value, bool) or not isinstance(value, numbers.Real):
        raise TypeError(f"{name} must be a real number, got {type(value).__name__} {value!r}")
    return float(value)


def int_tuple(value, name: str, length: int) -> tuple[int, ...]:
    """`value` as a tuple of `length` ints (`int_arg` for each: (8.5, 8.9) is a TypeError)."""
    if isinstance(value, torch.Tensor):
        value = value.tolist()
    if isinstance(value, (str, bytes)) or not isinstance(value, Iterable):
        raise TypeError(f"{name} must be a sequence of {length} integers, got {type(value).__name__} {value!r}")
    values = list(value)
    if len(values) != length:
        raise ValueError(f"{name} must have {length} values, got {len(values)}: {value!r}")
    return tuple(int_arg(v, f"{name}[{i}]") for i, v in enumerate(values))


def float_list(value: Sequence[float] | torch.Tensor, name: str, length: int) -> list[float]:
    """`value` as a list of `length` Python floats; a TypeError naming `name` when it is not a
    sequence of real numbers (strings are not parsed), a ValueError for the wrong length."""
    if isinstance(value, torch.Tensor):
        value = value.tolist()
    if isinstance(value, (str, bytes)) or not isinstance(value, Iterable):
        raise TypeError(f"{name} must be a sequence of {length} numbers, got {type(value).__name__} {value!r}")
    values = list(value)
    if any(isinstance(v, (bool, str, bytes)) or not isinstance(v, numbers.Real) for v in values):
        raise TypeError(f"{name} must be a sequence of {length} numbers, got {value!r}")
    if len(values) != length:
        raise ValueError(f"{name} must have {length} values, got {len(values)}")
    return [float(v) for v in values]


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
        if not (math.isfinite(cells) and cells < MAX_AXIS_CELLS + 0.5):
            raise ValueError(
                f"voxel_size: the {'xyz'[axis]} axis of the grid has {cells} cells (extent {hi - lo} / voxel size "
                f"{size}), more than the {MAX_AXIS_CELLS} (2^31 - 2) cells an axis may have")
        rounded = round(cells)
        # The tolerance covers the rounding of the inputs (float32 sizes too), not a partial cell.
        if rounded < 1 or abs(cells - rounded) > 1e-6 * max(1.0, rounded):
            raise ValueError(
                f"voxel_size: the {'xyz'[axis]} extent of point_cloud_range ({hi - lo}) must be a whole "
                f"multiple of the voxel size ({size}), got {cells} cells"
            )
        dims.append(rounded)
    checked_product(dims, "the grid's cell count nx x ny x nz", INT64_MAX, "the int64 range of cell indices, 2^63 - 1")
    return dims[0], dims[1], dims[2]


def checked_product(factors: Sequence[int], what: str, limit: int, limit_text: str) -> int:
    """The product of `factors`, or a ValueError when it exceeds `limit` (the C++ checked_product)."""
    product = math.prod(int(f) for f in factors)
    if product > limit:
        raise ValueError(f"{what} = {' x '.join(str(int(f)) for f in factors)} exceeds {limit_text} ({limit})")
    return product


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


def check_limits(max_points: int, max_voxels: int, num_samples: int | None = None, channels: int | None = None,
                 num_cells: int | None = None, num_points: int | None = None) -> None:
    """The size checks of check_hard_voxelize (csrc/hard_voxelize.cpp), for fake tensors; the
    optional sizes are checked where given."""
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


def float32_under_autocast(op_name: str) -> None:
    """Under torch.autocast (CUDA or CPU), run `op_name` with its floating inputs cast to float32,
    as autocast runs grid_sample: the sampling ops take one dtype for all their tensors, and a
    bf16 feature map meeting a float32 query would otherwise be an error. float64 stays float64."""
    for device_type in ("cuda", "cpu"):
        torch.library.register_autocast(op_name, device_type, torch.float32)
