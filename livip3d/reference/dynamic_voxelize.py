"""Pure-torch reference of `livip3d.ops.dynamic_voxelize` (docs/design.md §3.1): one axis at a
time, in the precision of the kernels (float32 for float32, float16 and bfloat16 points, float64
for float64), so the fused op matches it to the bit."""
from __future__ import annotations

from typing import Sequence

import torch

from ..ops._common import float_list, grid_dims
from ..ops._contracts import check_dynamic_voxelize


def dynamic_voxelize(
    points: torch.Tensor,
    voxel_size: Sequence[float],
    point_cloud_range: Sequence[float],
    *,
    return_inverse: bool = False,
) -> torch.Tensor | tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
    """Reference of `livip3d.ops.dynamic_voxelize` (same arguments and outputs)."""
    if not isinstance(points, torch.Tensor):
        raise TypeError(f"points must be one (N, C) tensor, got {type(points).__name__}: dynamic_voxelize takes one "
                        "cloud (voxelize a batch cloud by cloud)")
    voxel_size = float_list(voxel_size, "voxel_size", 3)
    point_cloud_range = float_list(point_cloud_range, "point_cloud_range", 6)
    check_dynamic_voxelize(points, voxel_size, point_cloud_range)
    dims = grid_dims(voxel_size, point_cloud_range)
    acc = torch.float64 if points.dtype == torch.float64 else torch.float32
    inside = torch.ones(points.shape[0], dtype=torch.bool, device=points.device)
    index = []
    for axis in range(3):
        p = points[:, axis].to(acc)
        lo = torch.tensor(point_cloud_range[axis], dtype=acc, device=points.device)
        hi = torch.tensor(point_cloud_range[axis + 3], dtype=acc, device=points.device)
        size = torch.tensor(voxel_size[axis], dtype=acc, device=points.device)
        on_axis = (p >= lo) & (p < hi)  # the half-open box; False for NaN
        inside &= on_axis
        cell = torch.floor((p - lo) / size)
        # Only cells of points in the box are converted to integers (NaN / inf are not integers);
        # just below hi the division can round up to the grid size: last cell.
        cell = torch.where(on_axis, cell, 0).long()
        index.append(torch.minimum(cell, torch.tensor(dims[axis] - 1, device=points.device)))
    zyx = torch.stack([index[2], index[1], index[0]], dim=1)
    coors = torch.where(inside[:, None], zyx, -1).to(torch.int32)
    if not return_inverse:
        return coors
    # The distinct cells as rows, sorted lexicographically (z, then y, then x).
    voxel_coors, inverse = torch.unique(coors[inside], dim=0, return_inverse=True)
    point_to_voxel = torch.full((points.shape[0],), -1, dtype=torch.int64, device=points.device)
    point_to_voxel[inside] = inverse
    return coors, voxel_coors, point_to_voxel
