"""Dynamic voxelization: the voxel cell of every point, no per-voxel cap (docs/design.md §3.1), CPU and CUDA."""
from __future__ import annotations

from typing import Sequence

import torch

from ._common import float_list, grid_dims
from ._contracts import check_dynamic_voxelize


def dynamic_voxelize(
    points: torch.Tensor,
    voxel_size: Sequence[float],
    point_cloud_range: Sequence[float],
    *,
    return_inverse: bool = False,
) -> torch.Tensor | tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
    """The voxel cell of every point, as mmcv's ``dynamic_voxelize`` (``Voxelization`` with
    ``max_num_points=-1``): every point is kept, there is no cap on the points of a voxel or on
    the number of voxels.

    A point's cell is ``floor((p - lo) / size)`` per axis, computed in float32 (float16, bfloat16
    and float32 points) or float64 (float64 points), with the cell function of `hard_voxelize`:
    for every point that `hard_voxelize` keeps, its voxel's coors are this point's row. A point
    outside the half-open box ``[lo, hi)`` of `point_cloud_range`, or with a NaN or infinite x, y
    or z, gets the row ``(-1, -1, -1)``. A point just below ``hi`` whose division rounds up to the
    grid size belongs to the last cell. CPU and CUDA give the same bits; nothing waits for the host.

    Args:
        points: (N, C) tensor, C >= 3, channels ``x, y, z, ...`` in metres, any floating dtype, any
            strides (only x, y, z are read). One cloud: voxelize a batch cloud by cloud.
        voxel_size: (x, y, z) cell size in metres; it must tile the range exactly.
        point_cloud_range: (x_min, y_min, z_min, x_max, y_max, z_max) in metres.
        return_inverse: also return the distinct voxels and each point's voxel (below).

    Returns:
        coors: (N, 3) int32, each point's cell as (z, y, x), or -1 in all three columns.

        With ``return_inverse=True``, the tuple ``(coors, voxel_coors, point_to_voxel)``:
        voxel_coors (V, 3) int32, the V distinct cells that hold a point, as (z, y, x), sorted by
        z, then y, then x (the order of ``torch.unique(coors, dim=0)`` without the -1 row);
        point_to_voxel (N,) int64, the row of voxel_coors of each point, -1 for a point in no
        cell. These come from ``torch.unique`` over the cells (a host synchronization on CUDA).

    Largest supported sizes (a ValueError naming the size beyond them): at most 2^31 - 2 cells per
    grid axis and nx * ny * nz <= 2^63 - 1; N <= 2^30 points (as `hard_voxelize`). Unlike
    `hard_voxelize` there is no limit of 2^32 - 2 on the grid's cell count. Not differentiable
    (coors are integers).

    Example::

        >>> import torch
        >>> from livip3d import ops
        >>> points = torch.tensor([[0.1, 0.1, 0.0, 1.0], [3.0, -2.0, 0.0, 3.0], [0.15, 0.12, 0.5, 2.0],
        ...                        [9.0, 0.0, 0.0, 4.0]])
        >>> coors = ops.dynamic_voxelize(points, voxel_size=(0.2, 0.2, 8.0),
        ...                              point_cloud_range=(-4.0, -4.0, -4.0, 4.0, 4.0, 4.0))
        >>> coors.tolist()  # (z, y, x) per point; the last point is outside the range
        [[0, 20, 20], [0, 10, 35], [0, 20, 20], [-1, -1, -1]]
        >>> coors, voxel_coors, point_to_voxel = ops.dynamic_voxelize(
        ...     points, (0.2, 0.2, 8.0), (-4.0, -4.0, -4.0, 4.0, 4.0, 4.0), return_inverse=True)
        >>> voxel_coors.tolist(), point_to_voxel.tolist()  # voxels sorted by (z, y, x)
        ([[0, 10, 35], [0, 20, 20]], [1, 0, 1, -1])
    """
    if not isinstance(points, torch.Tensor):
        raise TypeError(f"points must be one (N, C) tensor, got {type(points).__name__}: dynamic_voxelize takes one "
                        "cloud (voxelize a batch cloud by cloud)")
    voxel_size = float_list(voxel_size, "voxel_size", 3)
    point_cloud_range = float_list(point_cloud_range, "point_cloud_range", 6)
    coors = torch.ops.livip3d.dynamic_voxelize(points, voxel_size, point_cloud_range)
    if not return_inverse:
        return coors
    nx, ny, _ = grid_dims(voxel_size, point_cloud_range)
    return (coors, *_voxels_of_points(coors, nx, ny))


def _voxels_of_points(coors: torch.Tensor, nx: int, ny: int) -> tuple[torch.Tensor, torch.Tensor]:
    """(voxel_coors (V, 3) int32, point_to_voxel (N,) int64) of per-point (z, y, x) coors (-1 rows
    for no cell) on an nx x ny x nz grid: the distinct cells sorted by their linear index
    (z * ny + y) * nx + x, i.e. by z, then y, then x."""
    kept = coors[:, 0] >= 0
    zyx = coors[kept].long()
    keys = (zyx[:, 0] * ny + zyx[:, 1]) * nx + zyx[:, 2]
    voxel_keys, inverse = torch.unique(keys, sorted=True, return_inverse=True)
    voxel_coors = torch.stack([voxel_keys // (nx * ny), voxel_keys // nx % ny, voxel_keys % nx], dim=1)
    point_to_voxel = torch.full((coors.shape[0],), -1, dtype=torch.int64, device=coors.device)
    point_to_voxel[kept] = inverse
    return voxel_coors.to(torch.int32), point_to_voxel


@torch.library.register_fake("livip3d::dynamic_voxelize")
def _dynamic_voxelize_fake(points, voxel_size, point_cloud_range):
    check_dynamic_voxelize(points, voxel_size, point_cloud_range)
    return points.new_empty(points.shape[0], 3, dtype=torch.int32)


# Not differentiable: the autograd of dynamic_voxelize, a backward that refuses with a hint, is
# registered in C++ (csrc/autograd/dynamic_voxelize.cpp).
