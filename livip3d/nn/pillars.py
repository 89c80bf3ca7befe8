"""`PillarEncoder`: the PointPillars front end as a module (the model's own, `livip3d.models`)."""
from __future__ import annotations

from ..models.pillar_encoder import PillarEncoder as _PillarEncoder

__all__ = ["PillarEncoder"]


class PillarEncoder(_PillarEncoder):
    __doc__ = (_PillarEncoder.__doc__ or "") + """
    `livip3d.models.PillarEncoder` itself (this subclass adds only the example); its parameters
    are ``linear.weight`` (F, C + 5) and the BatchNorm's ``norm.*``.

    Example::

        >>> import torch
        >>> from livip3d.nn import PillarEncoder
        >>> encoder = PillarEncoder(in_channels=4, out_channels=16, voxel_size=(0.5, 0.5, 8.0),
        ...                         point_cloud_range=(-8, -8, -4, 8, 8, 4), max_points=8, max_voxels=500)
        >>> points = torch.rand(1000, 4) * torch.tensor([16.0, 16.0, 8.0, 1.0]) - torch.tensor([8.0, 8.0, 4.0, 0.0])
        >>> encoder(points).shape  # training mode: the differentiable ops
        torch.Size([1, 16, 32, 32])
        >>> with torch.no_grad():  # eval mode: the fused pillar_encode, BatchNorm folded in
        ...     canvas = encoder.eval()(points)
        >>> canvas.shape
        torch.Size([1, 16, 32, 32])
    """
