"""Deterministic first-come hard voxelization (docs/design.md §3), CPU and CUDA."""
from __future__ import annotations

from typing import Sequence

import torch

from ._common import Clouds, flatten_clouds, float_list, int_arg
from ._contracts import check_hard_voxelize


def hard_voxelize(
    points: Clouds,
    voxel_size: Sequence[float],
    point_cloud_range: Sequence[float],
    max_points: int = 32,
    max_voxels: int = 20000,
) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
    """Groups points into voxels, first come first served.

    Voxels are numbered in the order their first point appears; inside a voxel the first
    `max_points` points (in input order) take the slots; voxels past `max_voxels` are dropped, as
    are points outside the half-open box ``[lo, hi)`` of `point_cloud_range` and points with NaN or
    infinite coordinates. CPU and CUDA give the same bits.

    Args:
        points: (N, C) tensor, C >= 3, channels ``x, y, z, ...`` in metres, any floating dtype; or a
            list of such clouds (same C, dtype and device) voxelized as a batch, `max_voxels` per
            cloud, voxels ordered cloud by cloud.
        voxel_size: (x, y, z) cell size in metres; it must tile the range exactly.
        point_cloud_range: (x_min, y_min, z_min, x_max, y_max, z_max) in metres.
        max_points: slots per voxel (an int >= 1; a float or a string is a TypeError).
        max_voxels: voxels kept per cloud (an int >= 1).

    Returns:
        voxels: (M, max_points, C), dtype of points, unused slots zero.
        coors: (M, 3) int32 cell indices (z, y, x), or (M, 4) (batch, z, y, x) for a list.
        num_points: (M,) int32, points held by each voxel (1..max_points).

    The CUDA version synchronizes once, to learn M; `hard_voxelize_static` does not.

    Non-finite input: a point with a NaN or infinite x, y or z lies in no cell and is dropped (as
    in the reference); NaN / inf in the other channels are copied into the voxels unchanged.

    Largest supported sizes (a ValueError naming the size beyond them, never a wrapped integer):
    at most 2^31 - 2 cells per grid axis and nx * ny * nz <= 2^63 - 1; B * nx * ny * nz <= 2^32 - 2
    (the 32-bit voxel keys of the CUDA kernels); N <= 2^30 points (its hash table); max_points <= 2^31 - 1;
    B * max_voxels <= 2^31 - 1 rows; B * max_voxels * max_points * C <= 2^63 - 1 elements (on CUDA
    the outputs are laid out in B * max_voxels rows, so size max_voxels to what memory holds).

    Example::

        >>> import torch
        >>> from livip3d import ops
        >>> points = torch.tensor([[0.1, 0.1, 0.0, 1.0], [0.15, 0.12, 0.5, 2.0], [3.0, -2.0, 0.0, 3.0]])
        >>> voxels, coors, num_points = ops.hard_voxelize(points, voxel_size=(0.2, 0.2, 8.0),
        ...     point_cloud_range=(-4.0, -4.0, -4.0, 4.0, 4.0, 4.0), max_points=4, max_voxels=100)
        >>> voxels.shape, coors.tolist(), num_points.tolist()  # 2 voxels, (z, y, x) cells
        (torch.Size([2, 4, 4]), [[0, 20, 20], [0, 10, 35]], [2, 1])
        >>> voxels[0, :, 3].tolist()  # the first voxel's slots: points 0 and 1, then zeros
        [1.0, 2.0, 0.0, 0.0]
    """
    flat, sample_sizes = flatten_clouds(points)
    return torch.ops.livip3d.hard_voxelize(
        flat, sample_sizes, float_list(voxel_size, "voxel_size", 3),
        float_list(point_cloud_range, "point_cloud_range", 6), int_arg(max_points, "max_points"),
        int_arg(max_voxels, "max_voxels"),
    )


def hard_voxelize_static(
    points: Clouds,
    voxel_size: Sequence[float],
    point_cloud_range: Sequence[float],
    max_points: int = 32,
    max_voxels: int = 20000,
) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor, torch.Tensor]:
    """`hard_voxelize` with outputs of fixed size and no host synchronization.

    Same voxels in the same order as `hard_voxelize`, written into B * max_voxels rows (B = 1 for a
    single tensor, else the number of clouds), so the call can be captured in a CUDA graph.
    Arguments, non-finite points and the largest supported sizes are those of `hard_voxelize`.

    Returns:
        voxels: (B * max_voxels, max_points, C); rows past the voxel count are zero.
        coors: (B * max_voxels, 3 or 4) int32; rows past the voxel count are -1.
        num_points: (B * max_voxels,) int32; rows past the voxel count are 0.
        num_voxels: (B,) int32 voxels of each cloud, on the device of points; the voxels of cloud b
            are rows ``sum(num_voxels[:b])`` to ``sum(num_voxels[:b + 1])``.

    Example::

        >>> import torch
        >>> from livip3d import ops
        >>> points = torch.tensor([[0.1, 0.1, 0.0, 1.0], [0.15, 0.12, 0.5, 2.0], [3.0, -2.0, 0.0, 3.0]])
        >>> voxels, coors, num_points, num_voxels = ops.hard_voxelize_static(
        ...     points, (0.2, 0.2, 8.0), (-4.0, -4.0, -4.0, 4.0, 4.0, 4.0), max_points=4, max_voxels=5)
        >>> voxels.shape, num_voxels.tolist(), num_points.tolist(), coors[2].tolist()
        (torch.Size([5, 4, 4]), [2], [2, 1, 0, 0, 0], [-1, -1, -1])
    """
    flat, sample_sizes = flatten_clouds(points)
    return torch.ops.livip3d.hard_voxelize_static(
        flat, sample_sizes, float_list(voxel_size, "voxel_size", 3),
        float_list(point_cloud_range, "point_cloud_range", 6), int_arg(max_points, "max_points"),
        int_arg(max_voxels, "max_voxels"),
    )


@torch.library.register_fake("livip3d::hard_voxelize")
def _hard_voxelize_fake(points, sample_sizes, voxel_size, point_cloud_range, max_points, max_voxels):
    check_hard_voxelize(points, sample_sizes, voxel_size, point_cloud_range, max_points, max_voxels)
    columns = 4 if len(sample_sizes) else 3
    rows = torch.library.get_ctx().new_dynamic_size()
    int32 = dict(dtype=torch.int32)
    return (points.new_empty(rows, max_points, points.shape[1]), points.new_empty(rows, columns, **int32),
            points.new_empty(rows, **int32))


@torch.library.register_fake("livip3d::hard_voxelize_static")
def _hard_voxelize_static_fake(points, sample_sizes, voxel_size, point_cloud_range, max_points, max_voxels):
    check_hard_voxelize(points, sample_sizes, voxel_size, point_cloud_range, max_points, max_voxels)
    columns = 4 if len(sample_sizes) else 3
    samples = max(len(sample_sizes), 1)
    rows = samples * max_voxels
    int32 = dict(dtype=torch.int32)
    return (points.new_empty(rows, max_points, points.shape[1]), points.new_empty(rows, columns, **int32),
            points.new_empty(rows, **int32), points.new_empty(samples, **int32))


# Not differentiable: the autograd of both ops, a backward that refuses with a hint, is registered in
# C++ (csrc/autograd/hard_voxelize.cpp).
