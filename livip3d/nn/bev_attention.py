"""`BEVDeformableAttention`: `bev_deformable_attention` as a module owning its offset layer and
attention MLP."""
from __future__ import annotations

import math

import torch
from torch import nn

from ._backend import check_backend, implementation

__all__ = ["BEVDeformableAttention"]


class BEVDeformableAttention(nn.Module):
    """Deformable attention over a BEV map around each query's reference point
    (`livip3d.ops.bev_deformable_attention`): P tanh-bounded offsets per head, predicted from the
    query by ``offsets`` Linear(E -> num_heads * num_points * 2), are sampled bilinearly (border
    padding) and weighted by a softmax over P of the attention MLP ``attention_fc2(relu(
    attention_fc1([sample, query head, offset])))`` / temperature, shared by the heads. The
    parameter names are those of the LiDAR branch of `livip3d.models.QGDF`, so its weights load.

    Args:
        embed_dims: E = num_heads * D, the query and BEV-map channels.
        num_heads, num_points: Hh and P.
        hidden_dims: the attention MLP's hidden width.
        offset_scale: the largest offset, in BEV cells. temperature: of the softmax over P.
        backend: "fused" (`livip3d.ops`) or "reference" (`livip3d.reference`).

    Forward:
        query: (B, Nq, E). reference_xy: (B, Nq, 2) in [0, 1] map units (x along W, y along H),
        as DETR-style decoders keep their reference points (sigmoid outputs).
        value: (B, E, H, W) BEV map (channels-last is the fast layout), the dtype of query.
        Returns ``(centre, context)``, each (B, Nq, E): the sample at the reference point and the
        attention-weighted sum of the offset samples.

    Example::

        >>> import torch
        >>> from livip3d.nn import BEVDeformableAttention
        >>> attention = BEVDeformableAttention(embed_dims=32, num_heads=4, num_points=3)
        >>> value = torch.rand(2, 32, 16, 16)
        >>> centre, context = attention(torch.rand(2, 7, 32), torch.rand(2, 7, 2), value)
        >>> centre.shape, context.shape, attention.offsets.weight.shape
        (torch.Size([2, 7, 32]), torch.Size([2, 7, 32]), torch.Size([24, 32]))
    """

    def __init__(self, embed_dims: int = 256, num_heads: int = 8, num_points: int = 4, hidden_dims: int = 32,
                 offset_scale: float = 1.5, temperature: float = 1.5, backend: str = "fused") -> None:
        super().__init__()
        if embed_dims % num_heads:
            raise ValueError(f"embed_dims = {embed_dims} is not divisible by num_heads = {num_heads}")
        self.embed_dims, self.num_heads, self.num_points = int(embed_dims), int(num_heads), int(num_points)
        self.offset_scale, self.temperature = float(offset_scale), float(temperature)
        self.backend = check_backend(backend)
        head_dim = self.embed_dims // self.num_heads
        self.offsets = nn.Linear(self.embed_dims, self.num_heads * self.num_points * 2)
        self.attention_fc1 = nn.Linear(2 * head_dim + 2, hidden_dims)
        self.attention_fc2 = nn.Linear(hidden_dims, 1)
        self.reset_parameters()

    def reset_parameters(self) -> None:
        """Offsets start on a ring of radius 0.5 (pre-tanh) around the reference point, one
        direction per (head, point), as QGDF initializes them; the MLP keeps torch's init."""
        nn.init.zeros_(self.offsets.weight)
        count = self.num_heads * self.num_points
        angles = torch.arange(count, dtype=torch.float32) * (2 * math.pi / count)
        with torch.no_grad():
            self.offsets.bias.copy_(0.5 * torch.stack([angles.cos(), angles.sin()], -1).flatten())

    def forward(self, query: torch.Tensor, reference_xy: torch.Tensor,
                value: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        if query.dim() != 3 or query.shape[-1] != self.embed_dims:
            raise ValueError(f"query must be (B, Nq, {self.embed_dims}), got shape {tuple(query.shape)}")
        batch, num_query, _ = query.shape
        offsets = self.offsets(query).view(batch, num_query, self.num_heads, self.num_points, 2)
        return implementation(self.backend).bev_deformable_attention(
            value, reference_xy, offsets, query.contiguous(), self.attention_fc1.weight, self.attention_fc1.bias,
            self.attention_fc2.weight, self.attention_fc2.bias, self.num_heads, self.offset_scale, self.temperature)

    def extra_repr(self) -> str:
        return (f"embed_dims={self.embed_dims}, num_heads={self.num_heads}, num_points={self.num_points}, "
                f"offset_scale={self.offset_scale}, temperature={self.temperature}, backend={self.backend!r}")
