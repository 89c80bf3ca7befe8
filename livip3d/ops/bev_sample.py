"""Unfused per-head bilinear border sampling of a BEV map (docs/design.md §10), differentiable.

For models whose attention over the samples is not the MLP of docs/design.md §9;
``bev_deformable_attention`` fuses this sampling with the attention. Semantics:
``livip3d.reference.bev_deformable.bev_sample``.
"""
from __future__ import annotations

import torch

from ._common import float32_under_autocast, int_arg
from ._contracts import check_bev_sample


def bev_sample(value: torch.Tensor, grid: torch.Tensor, num_heads: int) -> torch.Tensor:
    """Samples each head's channels of the BEV map at its own points.

    Args:
        value: (B, E, H, W) BEV map, E = num_heads * D, head h owning channels h*D .. (h+1)*D - 1;
            any floating dtype (half and bfloat16 are computed in float32). Contiguous or
            channels-last maps are read in place (channels-last is the fast layout: a head's D
            channels at one pixel are one contiguous read); other layouts are copied first.
        grid: (B, Nq, num_heads, P, 2) sampling locations (x, y) in grid_sample's normalized
            coordinates: -1 and 1 are the outer edges of the first and last pixels
            (``align_corners=False``); x along W, y along H. Values outside [-1, 1] sample the
            border (``padding_mode='border'``); NaN samples the first row / column. Same dtype
            and device as value. This is ``F.grid_sample``'s convention, so that a grid built for
            grid_sample can be passed as it is (`bev_deformable_attention` takes [0, 1] reference
            points instead, as the decoders that call it hold them).
        num_heads: number of heads, an int (>= 1, divides E; 2.5 is a TypeError).

    Returns:
        (B, Nq, num_heads, P, D): ``out[b, q, h, p, d]`` = bilinear sample of channel h*D + d of
        ``value[b]`` at ``grid[b, q, h, p]``, exactly ``F.grid_sample(mode='bilinear',
        padding_mode='border', align_corners=False)`` per head. Gradients flow to value and grid
        (zero along an axis where the border is active, as grid_sample gives); the value gradient
        has the layout of value.

    Non-finite input (as the reference): a NaN or -inf grid coordinate samples the first column
    (x) / row (y), +inf the last, with a zero grid gradient (an active border clamp); NaN / inf in
    value propagate into the samples whose bilinear taps include them, and into the gradients.
    Largest supported size: B * Nq * num_heads * P * D <= 2^63 - 1 output elements.

    Example::

        >>> import torch
        >>> from livip3d import ops
        >>> value = torch.rand(2, 32, 16, 16)  # B = 2, 4 heads of D = 8 channels, 16 x 16 cells
        >>> grid = torch.rand(2, 5, 4, 3, 2) * 2 - 1  # 5 queries, 3 points per head, in [-1, 1]
        >>> ops.bev_sample(value, grid, num_heads=4).shape  # (B, Nq, heads, P, D)
        torch.Size([2, 5, 4, 3, 8])
    """
    return torch.ops.livip3d.bev_sample(value, grid, int_arg(num_heads, "num_heads"))


@torch.library.register_fake("livip3d::bev_sample")
def _bev_sample_fake(value, grid, num_heads):
    head_dim = check_bev_sample(value, grid, num_heads)
    return value.new_empty((grid.shape[0], grid.shape[1], num_heads, grid.shape[3], head_dim))


@torch.library.register_fake("livip3d::_bev_sample_backward")
def _bev_sample_backward_fake(grad, value, grid, num_heads):
    check_bev_sample(value, grid, num_heads)
    return torch.empty_like(value), grid.new_empty(grid.shape)


# The autograd of bev_sample and of its backward op (which refuses double backward) is registered in
# C++ (csrc/autograd/bev_sample.cpp): a Python registration costs more host time per call than the
# CUDA kernels take.
float32_under_autocast("livip3d::bev_sample")
