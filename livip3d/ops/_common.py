"""Argument handling shared by the op wrappers and the references: a user's arguments turned into
the types of the op schemas (the checks of what an op receives are in `_contracts.py`)."""
from __future__ import annotations

import functools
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
#: multi_camera_sample's weight modes.
WEIGHT_MODES = ("softmax", "sigmoid")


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


def tensor_arg(value, name: str) -> torch.Tensor:
    """`value` itself when it is a tensor, else a TypeError naming `name`."""
    if not isinstance(value, torch.Tensor):
        raise TypeError(f"{name} must be a torch.Tensor, got {type(value).__name__}")
    return value


def feature_levels(mlvl_feats) -> list[torch.Tensor]:
    """The multi-camera ops' feature levels as a list: a list or tuple of tensors, at least one."""
    if isinstance(mlvl_feats, torch.Tensor) or not isinstance(mlvl_feats, Sequence):
        raise TypeError("mlvl_feats must be a list (or tuple) of L tensors (B, Ncam, C, H_l, W_l), "
                        f"got {type(mlvl_feats).__name__}")
    if len(mlvl_feats) == 0:
        raise ValueError("mlvl_feats is empty; pass at least one feature level (B, Ncam, C, H_l, W_l)")
    for level, feat in enumerate(mlvl_feats):
        if not isinstance(feat, torch.Tensor):
            raise TypeError(f"mlvl_feats[{level}] must be a torch.Tensor, got {type(feat).__name__}")
    return list(mlvl_feats)


def compute_dtype(*tensors) -> torch.dtype:
    """The multi-camera ops' computation dtype: float64 if any input is, else float32."""
    return torch.float64 if any(isinstance(t, torch.Tensor) and t.dtype == torch.float64 for t in tensors) \
        else torch.float32


def image_size_values(image_size) -> list[float]:
    """An (H, W) pair of positive finite numbers as two Python floats (a ValueError otherwise)."""
    if isinstance(image_size, (str, bytes)) or not isinstance(image_size, Sequence) or len(image_size) != 2:
        raise ValueError(f"image_size must be an (H, W) pair or a tensor (B, Ncam, 2), got {image_size!r}")
    values = []
    for value in image_size:
        if isinstance(value, bool) or not isinstance(value, numbers.Real) or not (math.isfinite(value) and value > 0):
            raise ValueError(f"image_size must be an (H, W) pair of positive finite numbers, got {image_size!r}")
        values.append(float(value))
    return values


def batch_and_cams(first: torch.Tensor) -> tuple[int, int]:
    """(B, Ncam) of the first feature level, that an (H, W) image_size is broadcast to; (1, 1) for a
    level that is not 5-D (the contract then says what is wrong with it)."""
    return (first.shape[0], first.shape[1]) if isinstance(first, torch.Tensor) and first.dim() == 5 else (1, 1)


def image_size_tensor(image_size, batch: int, cams: int, device: torch.device, dtype: torch.dtype) -> torch.Tensor:
    """image_size as the multi-camera schemas' (B, Ncam, 2) tensor: a tensor as it is (a (2,) one
    broadcast), an (H, W) pair as a tensor of the computation dtype `dtype` (rounded once from the
    Python numbers). The tensor's checks are the contract's."""
    if isinstance(image_size, torch.Tensor):
        if tuple(image_size.shape) == (2,):
            return image_size.reshape(1, 1, 2).expand(batch, cams, 2)
        return image_size
    pair = torch.tensor(image_size_values(image_size), dtype=dtype, device=device)
    return pair.reshape(1, 1, 2).expand(batch, cams, 2)


def camera_arguments(mlvl_feats, tensors: Sequence[tuple[object, str]], pc_range):
    """The multi-camera ops' levels (`feature_levels`), their other tensors (`tensor_arg` of each
    (value, name) in `tensors`) and pc_range as 6 floats."""
    feats = feature_levels(mlvl_feats)
    checked = [tensor_arg(value, name) for value, name in tensors]
    return feats, checked, float_list(pc_range, "pc_range", 6)


def weight_mode_arg(weight_mode) -> str:
    if weight_mode not in WEIGHT_MODES:
        raise ValueError(f"weight_mode must be one of {WEIGHT_MODES}, got {weight_mode!r}")
    return weight_mode


def eps_arg(eps) -> float:
    """The multi-camera ops' depth threshold as a float: a real number, not a bool (its value is
    the contract's check)."""
    if isinstance(eps, bool) or not isinstance(eps, numbers.Real):
        raise ValueError(f"eps must be a positive finite number, got {eps!r}")
    return float(eps)


_AUTOCAST_KEYS = {"cuda": "AutocastCUDA", "cpu": "AutocastCPU"}
_autocast_library = torch.library.Library("livip3d", "IMPL")  # lives as long as the module


def levels_dtype_under_autocast(op_name: str) -> None:
    """Under torch.autocast (CUDA or CPU), run the multi-camera op `op_name` (first argument: the
    feature levels) on its inputs as they are: bf16 / fp16 levels are read natively (the kernels
    compute in float32 and round once), so the large maps are never cast; the output has the
    levels' dtype. Levels of different dtypes are first cast to the widest of them (the op takes
    one dtype for all levels). The other tensors keep their dtypes (the op computes in float64 if
    any is float64, else in float32), so the projection never runs in low precision."""
    name = op_name.split("::", 1)[1]
    op = getattr(torch.ops.livip3d, name).default
    for key in _AUTOCAST_KEYS.values():
        below = torch._C.DispatchKeySet(getattr(torch._C.DispatchKey, key))

        def kernel(mlvl_feats, *rest, _below=below):
            dtypes = {f.dtype for f in mlvl_feats}
            if len(dtypes) > 1 and all(d.is_floating_point for d in dtypes):
                widest = functools.reduce(torch.promote_types, dtypes)
                mlvl_feats = [f.to(widest) for f in mlvl_feats]
            with torch._C._ExcludeDispatchKeyGuard(_below):
                return op(mlvl_feats, *rest)

        _autocast_library.impl(name, kernel, key)


def float32_under_autocast(op_name: str) -> None:
    """Under torch.autocast (CUDA or CPU), run `op_name` with its floating inputs cast to float32,
    as autocast runs grid_sample: the BEV ops take one dtype for all their tensors, a bf16 map
    meeting float32 reference points would otherwise be an error, and bf16 reference points would
    move a sample by up to a cell of a 256-wide map. float64 stays float64."""
    for device_type in ("cuda", "cpu"):
        torch.library.register_autocast(op_name, device_type, torch.float32)
