"""The folded Pillar Feature Net layer on voxels, for inference (docs/design.md §6.1), CPU and CUDA."""
from __future__ import annotations

from typing import Sequence

import torch

from ._common import float_list, tensor_arg
from ._contracts import check_pillar_pfn


def pillar_pfn(
    voxels: torch.Tensor,
    num_points: torch.Tensor,
    coors: torch.Tensor,
    weight: torch.Tensor,
    bias: torch.Tensor,
    voxel_size: Sequence[float],
    point_cloud_range: Sequence[float],
    *,
    with_center_z: bool = False,
    with_distance: bool = False,
) -> torch.Tensor:
    """Voxels to pillar features in one pass: `pillar_features`, then the Pillar Feature Net layer
    ``ReLU(weight @ feature + bias)`` max-pooled over each voxel's P slots (padded slots included,
    as zero features, as in mmdet3d), without materializing the (M, P, W) decoration or the
    (M, P, F) product. What `pillar_encode` does after its voxelization, for callers that voxelize
    themselves (mmdet3d's ``PillarFeatureNet`` in eval mode: `livip3d.compat.mmdet3d`).

    Args:
        voxels, num_points, coors: as for `pillar_features`: (M, P, C) with C >= 3, (M,) int32
            (clamped to [0, P]; slots from num_points on count as zero features, whatever they
            hold), (M, 3) (z, y, x) or (M, 4) (batch, z, y, x) int32.
        weight: (F, W) PFN weight with the BatchNorm folded in (dtype and device of voxels); W is
            C + 5, plus one for each option on, in `pillar_features`' channel order.
        bias: (F,) folded BatchNorm shift.
        voxel_size, point_cloud_range: the grid the voxels came from, in metres.
        with_center_z, with_distance: `pillar_features`' optional decorations (keyword only).

    Returns:
        (M, F) pillar features, dtype of voxels (computed in float32, or float64 for float64; each
        channel sums its W products in channel order). Not differentiable: train with the unfused
        layers.

    Non-finite values give what the unfused reference `livip3d.reference.pillar_pfn` gives (ReLU
    and the max propagate NaN as ``torch.relu`` and ``torch.amax``): a NaN in a used slot's
    channels, in the weight or in the bias makes the affected channels of that pillar NaN; an
    infinite weight makes a pillar with padded slots NaN there (``inf * 0``).

    Example::

        >>> import torch
        >>> from livip3d import ops
        >>> grid = dict(voxel_size=(0.5, 0.5, 8.0), point_cloud_range=(-8, -8, -4, 8, 8, 4))
        >>> points = torch.rand(1000, 4) * torch.tensor([16.0, 16.0, 8.0, 1.0]) - torch.tensor([8.0, 8.0, 4.0, 0.0])
        >>> voxels, coors, num_points = ops.hard_voxelize(points, max_points=8, **grid)
        >>> weight, bias = torch.randn(16, 9), torch.zeros(16)  # F = 16 from C + 5 = 9 channels
        >>> pillars = ops.pillar_pfn(voxels, num_points, coors, weight, bias, **grid)
        >>> pillars.shape == (voxels.shape[0], 16)
        True
    """
    return torch.ops.livip3d.pillar_pfn(
        tensor_arg(voxels, "voxels"), tensor_arg(num_points, "num_points"), tensor_arg(coors, "coors"),
        float_list(voxel_size, "voxel_size", 3), float_list(point_cloud_range, "point_cloud_range", 6),
        tensor_arg(weight, "weight"), tensor_arg(bias, "bias"), bool(with_center_z), bool(with_distance),
    )


@torch.library.register_fake("livip3d::pillar_pfn")
def _pillar_pfn_fake(voxels, num_points, coors, voxel_size, point_cloud_range, weight, bias, with_center_z=False,
                     with_distance=False):
    check_pillar_pfn(voxels, num_points, coors, voxel_size, point_cloud_range, weight, bias, with_center_z,
                     with_distance)
    return voxels.new_empty(voxels.shape[0], weight.shape[0])


# Not differentiable: the autograd of pillar_pfn, a backward that refuses with a hint, is registered
# in C++ (csrc/autograd/pillar_pfn.cpp).
