"""The fused PointPillars front end for inference (docs/design.md §6), CPU and CUDA."""
from __future__ import annotations

from typing import Sequence

import torch

from ._common import Clouds, flatten_clouds, float_list, int_arg
from ._contracts import check_pillar_encode


def pillar_encode(
    points: Clouds,
    weight: torch.Tensor,
    bias: torch.Tensor,
    voxel_size: Sequence[float],
    point_cloud_range: Sequence[float],
    max_points: int = 32,
    max_voxels: int = 20000,
    *,
    with_center_z: bool = False,
    with_distance: bool = False,
) -> torch.Tensor:
    """Points to BEV canvas in one pass: `hard_voxelize`, `pillar_features`, the Pillar Feature
    Net ``ReLU(weight @ feature + bias)`` max-pooled over each voxel's max_points slots (padded slots
    included, as in mmdet3d), then `pillar_scatter`, without materializing the (M, P, C + 5) features.

    Args:
        points: (N, C) tensor or a list of clouds, as for `hard_voxelize`.
        weight: (F, W) PFN weight with the BatchNorm folded in (dtype and device of points); W is
            C + 5, plus one for each option on, in `pillar_features`' channel order.
        bias: (F,) folded BatchNorm shift.
        voxel_size, point_cloud_range: a pillar grid (one z cell), in metres.
        max_points, max_voxels: as for `hard_voxelize`.
        with_center_z, with_distance: `pillar_features`' optional decorations (keyword only).

    Returns:
        (B, F, ny, nx) canvas, B = 1 for a tensor, else the number of clouds. Not differentiable:
        train with `livip3d.models.PillarEncoder`, which uses the differentiable ops.

    Non-finite values give what the unfused reference `livip3d.reference.pillar_encode` gives
    (ReLU and the max propagate NaN as ``torch.relu`` and ``torch.amax``): a NaN or inf in a
    point's extra channels (intensity, time), a NaN weight or bias, or an inf weight (through
    ``inf * 0`` of a padded slot) makes the affected channels of that pillar NaN or inf instead of
    being dropped by the max; a point with a non-finite x, y or z lies outside the grid and is not
    voxelized. Cells without a pillar stay 0. There is no backward to compare (see above).

    Example::

        >>> import torch
        >>> from livip3d import ops
        >>> points = torch.rand(1000, 4) * torch.tensor([16.0, 16.0, 8.0, 1.0]) - torch.tensor([8.0, 8.0, 4.0, 0.0])
        >>> weight, bias = torch.randn(16, 9), torch.zeros(16)  # F = 16 from C + 5 = 9 channels
        >>> canvas = ops.pillar_encode(points, weight, bias, (0.5, 0.5, 8.0), (-8, -8, -4, 8, 8, 4), max_points=8)
        >>> canvas.shape  # (B, F, ny, nx)
        torch.Size([1, 16, 32, 32])
    """
    flat, sample_sizes = flatten_clouds(points)
    return torch.ops.livip3d.pillar_encode(
        flat, sample_sizes, float_list(voxel_size, "voxel_size", 3),
        float_list(point_cloud_range, "point_cloud_range", 6), int_arg(max_points, "max_points"),
        int_arg(max_voxels, "max_voxels"), weight, bias, bool(with_center_z), bool(with_distance),
    )


@torch.library.register_fake("livip3d::pillar_encode")
def _pillar_encode_fake(points, sample_sizes, voxel_size, point_cloud_range, max_points, max_voxels, weight, bias,
                        with_center_z=False, with_distance=False):
    ny, nx = check_pillar_encode(points, sample_sizes, voxel_size, point_cloud_range, max_points, max_voxels, weight,
                                 bias, with_center_z, with_distance)
    return points.new_empty(max(len(sample_sizes), 1), weight.shape[0], ny, nx)


# Not differentiable: the autograd of pillar_encode, a backward that refuses with a hint (train with
# livip3d.models.PillarEncoder), is registered in C++ (csrc/autograd/pillar_encode.cpp).
