"""`MultiCameraSampling`: `multi_camera_sample` as a module owning its per-(camera, level) logits."""
from __future__ import annotations

from typing import Sequence

import torch
from torch import nn

from ..ops._common import float_list
from ._backend import check_backend, implementation

__all__ = ["MultiCameraSampling"]


class MultiCameraSampling(nn.Module):
    """Projects each query's 3-D reference point into every camera and returns the weighted sum of
    its bilinear samples over cameras and feature levels (`livip3d.ops.multi_camera_sample`: the
    image branch of DETR3D's cross-attention and of QGDF), with the weights' logits predicted from
    the query by this module's ``attention_weights`` Linear(embed_dims -> num_cameras *
    num_levels), zero-initialized as in DETR3D (equal weights at first).

    Args:
        embed_dims: E, the query width.
        num_cameras, num_levels: Ncam and L of the features.
        pc_range: (x_min, y_min, z_min, x_max, y_max, z_max) metres, the range the reference
            points are normalized over.
        weight_mode: "softmax" (a masked softmax over the valid (camera, level) entries) or
            "sigmoid" (DETR3D's masked sigmoid).
        eps: depth threshold of the projection.
        backend: "fused" (`livip3d.ops`) or "reference" (`livip3d.reference`).

    Forward:
        query: (B, Nq, E). reference_points: (B, Nq, 3) in [0, 1] over `pc_range`.
        mlvl_feats: L tensors (B, Ncam, C, H_l, W_l) (channels-last levels are the fast layout).
        lidar2img: (B, Ncam, 4, 4). image_size: (H, W) pixels, or (B, Ncam, 2).
        Returns ``(features (B, Nq, C), mask (B, Nq, Ncam) bool)``.

    Example::

        >>> import torch
        >>> from livip3d.nn import MultiCameraSampling
        >>> sampling = MultiCameraSampling(embed_dims=32, num_cameras=2, num_levels=2,
        ...                                pc_range=(-10, -10, -2, 10, 10, 2))
        >>> feats = [torch.rand(1, 2, 16, 12, 20), torch.rand(1, 2, 16, 6, 10)]
        >>> lidar2img = torch.eye(4).repeat(1, 2, 1, 1)
        >>> lidar2img[..., 2, :] = torch.tensor([1.0, 0.0, 0.0, 0.0])  # depth = x: cameras look along x
        >>> out, mask = sampling(torch.rand(1, 5, 32), torch.rand(1, 5, 3), feats, lidar2img, (48, 80))
        >>> out.shape, mask.shape, sampling.attention_weights.weight.shape
        (torch.Size([1, 5, 16]), torch.Size([1, 5, 2]), torch.Size([4, 32]))
    """

    def __init__(self, embed_dims: int = 256, num_cameras: int = 6, num_levels: int = 4,
                 pc_range: Sequence[float] = (-51.2, -51.2, -5.0, 51.2, 51.2, 3.0), weight_mode: str = "softmax",
                 eps: float = 1e-5, backend: str = "fused") -> None:
        super().__init__()
        if weight_mode not in ("softmax", "sigmoid"):
            raise ValueError(f"weight_mode must be 'softmax' or 'sigmoid', got {weight_mode!r}")
        self.embed_dims, self.num_cameras, self.num_levels = int(embed_dims), int(num_cameras), int(num_levels)
        self.pc_range = float_list(pc_range, "pc_range", 6)
        self.weight_mode, self.eps = weight_mode, float(eps)
        self.backend = check_backend(backend)
        self.attention_weights = nn.Linear(self.embed_dims, self.num_cameras * self.num_levels)
        self.reset_parameters()

    def reset_parameters(self) -> None:
        nn.init.zeros_(self.attention_weights.weight)
        nn.init.zeros_(self.attention_weights.bias)

    def forward(self, query: torch.Tensor, reference_points: torch.Tensor, mlvl_feats: Sequence[torch.Tensor],
                lidar2img: torch.Tensor, image_size) -> tuple[torch.Tensor, torch.Tensor]:
        if query.dim() != 3 or query.shape[-1] != self.embed_dims:
            raise ValueError(f"query must be (B, Nq, {self.embed_dims}), got shape {tuple(query.shape)}")
        if len(mlvl_feats) != self.num_levels:
            raise ValueError(f"expected {self.num_levels} feature levels, got {len(mlvl_feats)}")
        logits = self.attention_weights(query)
        return implementation(self.backend).multi_camera_sample(
            mlvl_feats, reference_points, lidar2img, logits, self.pc_range, image_size, self.weight_mode, self.eps)

    def extra_repr(self) -> str:
        return (f"embed_dims={self.embed_dims}, num_cameras={self.num_cameras}, num_levels={self.num_levels}, "
                f"weight_mode={self.weight_mode!r}, backend={self.backend!r}")
