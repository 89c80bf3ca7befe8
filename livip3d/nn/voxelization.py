"""`Voxelization`: hard (or, with -1, dynamic) voxelization as a module, with mmcv's
``max_voxels=(train, test)`` pair."""
from __future__ import annotations

from typing import Sequence

import torch
from torch import nn

from ..ops._common import Clouds, float_list, grid_dims
from ._backend import check_backend, implementation

__all__ = ["Voxelization"]


class Voxelization(nn.Module):
    """Deterministic first-come hard voxelization (`livip3d.ops.hard_voxelize`) as a module, or
    dynamic voxelization (`livip3d.ops.dynamic_voxelize`) with ``max_num_points=-1``.

    The arguments are mmcv's ``Voxelization``'s: `max_voxels` is one number or a
    ``(training, inference)`` pair, the first used in training mode, the second in eval mode
    (mmdet3d configs keep fewer voxels when training, e.g. ``(16000, 40000)``). The output is
    mmcv's too: voxels, (z, y, x) or (batch, z, y, x) int32 cells, points per voxel. No parameters.

    Dynamic voxelization, as mmcv: when ``max_num_points`` is -1, or the `max_voxels` of the
    current mode is -1, every point is kept and the output is only ``coors`` (N, 3) int32, each
    point's (z, y, x) cell, ``(-1, -1, -1)`` for a point outside the range or with a non-finite
    coordinate. It takes one (N, C) cloud.

    Args:
        voxel_size: (x, y, z) cell size in metres; it must tile the range exactly.
        point_cloud_range: (x_min, y_min, z_min, x_max, y_max, z_max) in metres.
        max_num_points: slots per voxel (>= 1), or -1 for dynamic voxelization.
        max_voxels: voxels kept per cloud: an int, or (training, inference); -1 for dynamic
            voxelization (in the modes where it is -1).
        deterministic: accepted for mmcv compatibility; the result is always deterministic (and
            the same on the CPU and CUDA).
        static: True runs `livip3d.ops.hard_voxelize_static` instead: fixed-size outputs (B *
            max_voxels rows) and a 4th output, the (B,) voxel counts, with no host
            synchronization (CUDA-graph capturable). Dynamic voxelization ignores it: its output
            has a fixed size and needs no host synchronization anyway.
        backend: "fused" (`livip3d.ops`) or "reference" (`livip3d.reference`).

    Forward: an (N, C) point tensor (x, y, z, ... in metres) or a list of clouds; returns
    ``(voxels (M, max_num_points, C), coors (M, 3 or 4) int32, num_points (M,) int32)``, or the
    dynamic ``coors`` (N, 3).

    Example::

        >>> import torch
        >>> from livip3d.nn import Voxelization
        >>> voxelize = Voxelization(voxel_size=(0.5, 0.5, 8.0), point_cloud_range=(-8, -8, -4, 8, 8, 4),
        ...                         max_num_points=4, max_voxels=(2, 100))
        >>> points = torch.tensor([[0.1, 0.1, 0.0], [0.2, 0.3, 1.0], [3.0, -2.0, 0.5], [-5.0, 6.0, 0.0]])
        >>> voxels, coors, num_points = voxelize.train()(points)  # training: 2 voxels at most
        >>> voxels.shape, coors.tolist(), num_points.tolist()
        (torch.Size([2, 4, 3]), [[0, 16, 16], [0, 12, 22]], [2, 1])
        >>> len(voxelize.eval()(points)[0])  # inference: up to 100
        3
        >>> dynamic = Voxelization(voxel_size=(0.5, 0.5, 8.0), point_cloud_range=(-8, -8, -4, 8, 8, 4),
        ...                        max_num_points=-1)
        >>> dynamic(points).tolist()  # every point's (z, y, x) cell
        [[0, 16, 16], [0, 16, 16], [0, 12, 22], [0, 28, 6]]
    """

    def __init__(self, voxel_size: Sequence[float], point_cloud_range: Sequence[float], max_num_points: int = 32,
                 max_voxels: int | Sequence[int] = 20000, deterministic: bool = True, static: bool = False,
                 backend: str = "fused") -> None:
        super().__init__()
        if int(max_num_points) != -1 and int(max_num_points) < 1:
            raise ValueError(f"max_num_points must be >= 1, or -1 for dynamic voxelization, got {max_num_points}")
        pair = (max_voxels, max_voxels) if isinstance(max_voxels, int) else tuple(int(v) for v in max_voxels)
        if len(pair) != 2 or any(v != -1 and v < 1 for v in pair):
            raise ValueError(f"max_voxels must be an int >= 1 (or -1 for dynamic voxelization) or a (training, "
                             f"inference) pair of them, got {max_voxels!r}")
        self.voxel_size = float_list(voxel_size, "voxel_size", 3)
        self.point_cloud_range = float_list(point_cloud_range, "point_cloud_range", 6)
        nx, ny, nz = grid_dims(self.voxel_size, self.point_cloud_range)
        self.grid_size = (nx, ny, nz)  # cells along x, y, z (mmcv's order)
        self.max_num_points = int(max_num_points)
        self.max_voxels = pair
        self.deterministic = bool(deterministic)
        self.static = bool(static)
        self.backend = check_backend(backend)

    def forward(self, points: Clouds) -> torch.Tensor | tuple[torch.Tensor, ...]:
        max_voxels = self.max_voxels[0] if self.training else self.max_voxels[1]
        impl = implementation(self.backend)
        if self.max_num_points == -1 or max_voxels == -1:  # mmcv's test for dynamic voxelization
            if not isinstance(points, torch.Tensor):
                raise TypeError("dynamic voxelization (max_num_points=-1 or max_voxels=-1) takes one (N, C) tensor, "
                                f"got {type(points).__name__}: voxelize a batch cloud by cloud")
            return impl.dynamic_voxelize(points, self.voxel_size, self.point_cloud_range)
        op = impl.hard_voxelize_static if self.static else impl.hard_voxelize
        return op(points, self.voxel_size, self.point_cloud_range, self.max_num_points, max_voxels)

    def extra_repr(self) -> str:
        return (f"voxel_size={tuple(self.voxel_size)}, point_cloud_range={tuple(self.point_cloud_range)}, "
                f"max_num_points={self.max_num_points}, max_voxels={self.max_voxels}, static={self.static}, "
                f"backend={self.backend!r}")
