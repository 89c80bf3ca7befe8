"""Pure-torch reference of `livip3d.ops.hard_voxelize_static`: the voxels of the reference
`hard_voxelize`, packed at the front of fixed-size outputs, and the voxel count of each cloud."""
from __future__ import annotations

from typing import Sequence

import torch

from ..ops._common import Clouds, flatten_clouds
from .pillars import hard_voxelize

__all__ = ["hard_voxelize_static"]


def hard_voxelize_static(
    points: Clouds,
    voxel_size: Sequence[float],
    point_cloud_range: Sequence[float],
    max_points: int = 32,
    max_voxels: int = 20000,
) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor, torch.Tensor]:
    """Reference of `livip3d.ops.hard_voxelize_static` (same arguments and outputs).

    Returns:
        voxels: (B * max_voxels, max_points, C); rows past the voxel count are zero.
        coors: (B * max_voxels, 3 or 4) int32; rows past the voxel count are -1.
        num_points: (B * max_voxels,) int32; rows past the voxel count are 0.
        num_voxels: (B,) int32 voxels of each cloud (B = 1 for a single tensor); the voxels of
            cloud b are rows ``sum(num_voxels[:b])`` to ``sum(num_voxels[:b + 1])``.

    Example::

        >>> import torch
        >>> from livip3d import reference
        >>> points = torch.tensor([[0.1, 0.1, 0.0, 1.0], [0.15, 0.12, 0.5, 2.0], [3.0, -2.0, 0.0, 3.0]])
        >>> voxels, coors, num_points, num_voxels = reference.hard_voxelize_static(
        ...     points, (0.2, 0.2, 8.0), (-4.0, -4.0, -4.0, 4.0, 4.0, 4.0), max_points=4, max_voxels=5)
        >>> voxels.shape, num_voxels.tolist(), num_points.tolist()
        (torch.Size([5, 4, 4]), [2], [2, 1, 0, 0, 0])
        >>> coors[:3].tolist()  # (z, y, x) cells; -1 past the count
        [[0, 20, 20], [0, 10, 35], [-1, -1, -1]]
    """
    voxels, coors, num_points = hard_voxelize(points, voxel_size, point_cloud_range, max_points, max_voxels)
    flat, sample_sizes = flatten_clouds(points)
    clouds = max(len(sample_sizes), 1)
    rows, count = clouds * int(max_voxels), voxels.shape[0]
    out_voxels = voxels.new_zeros(rows, voxels.shape[1], voxels.shape[2])
    out_coors = coors.new_full((rows, coors.shape[1]), -1)
    out_num = num_points.new_zeros(rows)
    out_voxels[:count], out_coors[:count], out_num[:count] = voxels, coors, num_points
    if sample_sizes:
        num_voxels = torch.bincount(coors[:, 0].long(), minlength=clouds)
    else:
        num_voxels = torch.tensor([count], device=flat.device)
    return out_voxels, out_coors, out_num, num_voxels.to(torch.int32)
