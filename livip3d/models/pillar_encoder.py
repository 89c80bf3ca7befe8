"""PointPillars front end: points -> BEV pseudo-image (docs/design.md §12.1)."""
from __future__ import annotations

from typing import Sequence

import torch
import torch.nn.functional as F
from torch import nn

from ..ops._common import Clouds, float_list, grid_dims
from .backend import OpSet, as_opset

PAPER_VOXEL_SIZE = (0.2, 0.2, 8.0)
PAPER_POINT_CLOUD_RANGE = (-51.2, -51.2, -5.0, 51.2, 51.2, 3.0)


class PillarEncoder(nn.Module):
    """Hard voxelization, the 10-D point decoration, the Pillar Feature Net
    (``Linear(C + 5 -> F, no bias)``, ``BatchNorm1d(F, eps=1e-3, momentum=0.01)``, ReLU, max over
    the slots, padded slots included as in mmdet3d) and the scatter to a dense canvas.

    In training mode it runs the differentiable ops (gradients reach the linear weight and the
    BatchNorm, whose statistics cover every slot, padded ones too, as in mmdet3d). In eval mode
    with ``backend="fused"`` it folds the BatchNorm into the linear layer and runs the fused
    `livip3d.ops.pillar_encode`, which never materializes the (M, P, C + 5) features.

    Args:
        in_channels: C, point channels (x, y, z, intensity, dt for nuScenes).
        out_channels: F, the canvas channels.
        voxel_size, point_cloud_range: a pillar grid (one z cell), in metres.
        max_points, max_voxels: as for `livip3d.ops.hard_voxelize` (max_voxels per cloud).
        backend: "fused" (livip3d.ops), "reference" (the pure-torch references) or an `OpSet`
            to share (the model's), kept as ``self.ops``.

    Input: an (N, C) point tensor or a list of B clouds. Output: (B, F, ny, nx) canvas.
    """

    def __init__(
        self,
        in_channels: int = 5,
        out_channels: int = 64,
        voxel_size: Sequence[float] = PAPER_VOXEL_SIZE,
        point_cloud_range: Sequence[float] = PAPER_POINT_CLOUD_RANGE,
        max_points: int = 32,
        max_voxels: int = 20000,
        backend: str | OpSet = "fused",
    ) -> None:
        super().__init__()
        self.ops = as_opset(backend)
        self.voxel_size = float_list(voxel_size, "voxel_size", 3)
        self.point_cloud_range = float_list(point_cloud_range, "point_cloud_range", 6)
        nx, ny, nz = grid_dims(self.voxel_size, self.point_cloud_range)
        if nz != 1:
            raise ValueError(f"PillarEncoder needs a pillar grid (one z cell), got {nz} z cells")
        self.grid_size = (ny, nx)
        self.in_channels = in_channels
        self.max_points = max_points
        self.max_voxels = max_voxels
        self.linear = nn.Linear(in_channels + 5, out_channels, bias=False)
        self.norm = nn.BatchNorm1d(out_channels, eps=1e-3, momentum=0.01)

    def folded_pfn(self) -> tuple[torch.Tensor, torch.Tensor]:
        """(weight (F, C + 5), bias (F,)) of the linear layer with the eval BatchNorm folded in."""
        scale = self.norm.weight / torch.sqrt(self.norm.running_var + self.norm.eps)
        return self.linear.weight * scale[:, None], self.norm.bias - self.norm.running_mean * scale

    def forward(self, points: Clouds) -> torch.Tensor:
        clouds = [points] if isinstance(points, torch.Tensor) else list(points)
        channels = clouds[0].shape[-1] if clouds and clouds[0].dim() == 2 else None
        if channels != self.in_channels:
            raise ValueError(f"points must have {self.in_channels} channels, got shape "
                             f"{tuple(clouds[0].shape) if clouds else '(no clouds)'}")
        impl = self.ops
        if not self.training and impl.fused:
            with torch.no_grad():
                weight, bias = self.folded_pfn()
            return impl.pillar_encode(points, weight.to(clouds[0].dtype), bias.to(clouds[0].dtype),
                                      self.voxel_size, self.point_cloud_range, self.max_points, self.max_voxels)
        voxels, coors, num_points = impl.hard_voxelize(points, self.voxel_size, self.point_cloud_range,
                                                       self.max_points, self.max_voxels)
        features = impl.pillar_features(voxels, num_points, coors, self.voxel_size, self.point_cloud_range)
        # BatchNorm over (M, F, P), the layout mmdet3d normalizes, not an (M * P, F) view: torch's CPU
        # batch norm accumulates the (M * P, F) layout in float32 and loses ~1e-3 of the canvas and
        # ~1e-4 of the running variance against a float64 truth at a paper-size cloud, against ~1e-6
        # for this layout. CUDA reduces either layout with a parallel reduction (no such drift);
        # this layout is mmdet3d's there too. Both are tested against the float64 truth.
        x = self.norm(self.linear(features).permute(0, 2, 1).contiguous())  # (M, F, P)
        pillars = F.relu(x).amax(dim=2)
        batch_size = 1 if isinstance(points, torch.Tensor) else len(clouds)
        return impl.pillar_scatter(pillars, coors, self.grid_size, batch_size)
