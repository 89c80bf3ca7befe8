"""PointPillars point decoration (docs/design.md §4), CPU and CUDA."""
from __future__ import annotations

from typing import Sequence

import torch

from ._common import float_list
from ._contracts import check_pillar_features


def pillar_features(
    voxels: torch.Tensor,
    num_points: torch.Tensor,
    coors: torch.Tensor,
    voxel_size: Sequence[float],
    point_cloud_range: Sequence[float],
    *,
    with_center_z: bool = False,
    with_distance: bool = False,
) -> torch.Tensor:
    """Decorates each voxel's points to C + 5 channels (plus the options), as PointPillars' feature
    net expects.

    Per point, in this order (mmdet3d's): the C raw channels; ``f_cluster`` = x, y, z minus the mean
    x, y, z of the voxel's points (its first ``num_points`` slots, summed in slot order);
    ``f_center`` = x, y minus the pillar centre ``index * size + (size / 2 + lo)``; then, when
    asked, z minus the voxel's z centre (``with_center_z``, the z index from coors) and the
    distance ``sqrt((x*x + y*y) + z*z)`` of the raw point (``with_distance``). Slots from
    ``num_points`` on are zero (whatever they held).

    Args:
        voxels: (M, P, C), C >= 3, as from `hard_voxelize`.
        num_points: (M,) int32 points per voxel; values are clamped to [0, P].
        coors: (M, 3) (z, y, x) or (M, 4) (batch, z, y, x) int32.
        voxel_size, point_cloud_range: the grid `hard_voxelize` used, in metres.
        with_center_z, with_distance: the optional decorations (keyword only; off by default, and
            the output is then bitwise what it was without them).

    Returns:
        (M, P, C + 5 + with_center_z + with_distance), dtype of voxels (computed in float32, or
        float64 for float64).

    Differentiable with respect to voxels (CPU and CUDA; the backward is written in torch ops):
    the decoration is linear in the points but for the distance, whose gradient is taken as 0 at
    the origin, as ``torch.norm``'s. Non-finite values propagate as in the pure-torch reference
    `livip3d.reference.pillar_features` (a NaN or inf x, y or z of a used slot reaches its voxel's
    whole f_cluster; padded slots stay 0).

    Example::

        >>> import torch
        >>> from livip3d import ops
        >>> grid = dict(voxel_size=(0.2, 0.2, 8.0), point_cloud_range=(-4.0, -4.0, -4.0, 4.0, 4.0, 4.0))
        >>> points = torch.tensor([[0.1, 0.1, 0.0, 1.0], [0.15, 0.12, 0.5, 2.0]])  # one pillar, centre (0.1, 0.1)
        >>> voxels, coors, num_points = ops.hard_voxelize(points, max_points=4, **grid)
        >>> features = ops.pillar_features(voxels, num_points, coors, **grid)
        >>> features.shape  # (M, P, C + 5): x, y, z, intensity, f_cluster (3), f_center (2)
        torch.Size([1, 4, 9])
        >>> [round(v, 3) for v in features[0, 1, 4:].tolist()]  # point 1 minus the mean, minus the centre
        [0.025, 0.01, 0.25, 0.05, 0.02]
    """
    return torch.ops.livip3d.pillar_features(
        voxels, num_points, coors, float_list(voxel_size, "voxel_size", 3),
        float_list(point_cloud_range, "point_cloud_range", 6), bool(with_center_z), bool(with_distance),
    )


@torch.library.register_fake("livip3d::pillar_features")
def _pillar_features_fake(voxels, num_points, coors, voxel_size, point_cloud_range, with_center_z=False,
                          with_distance=False):
    check_pillar_features(voxels, num_points, coors, voxel_size, point_cloud_range)
    width = voxels.shape[2] + 5 + int(with_center_z) + int(with_distance)
    return voxels.new_empty(voxels.shape[0], voxels.shape[1], width)


# The autograd of pillar_features (the backward in ATen ops) is registered in C++
# (csrc/autograd/pillar_features.cpp): a Python registration costs more host time per call than
# the CUDA kernels take.
