"""Deformable BEV sampling with offset-attention aggregation (docs/design.md §9), fused, differentiable.

CPU and CUDA kernels; the semantics are those of the pure-torch reference
``livip3d.reference.bev_deformable.bev_deformable_attention``, non-finite values included.
"""
from __future__ import annotations

import torch

from ._common import float32_under_autocast, float_arg, int_arg
from ._contracts import check_bev_deformable_attention


def bev_deformable_attention(
    value: torch.Tensor,
    reference_xy: torch.Tensor,
    offsets: torch.Tensor,
    query: torch.Tensor,
    w1: torch.Tensor,
    b1: torch.Tensor,
    w2: torch.Tensor,
    b2: torch.Tensor,
    num_heads: int = 8,
    offset_scale: float = 1.5,
    temperature: float = 1.5,
) -> tuple[torch.Tensor, torch.Tensor]:
    """Samples the BEV map around each reference point and aggregates with attention weights.

    Per (b, q, head h): the centre sample at ``clamp(2 * reference_xy - 1)`` and P offset samples at
    ``clamp(2 * reference_xy - 1 + delta)``, ``delta = tanh(offsets) * offset_scale * (2 / W, 2 / H)``,
    each a bilinear sample of head h's D channels (``grid_sample``, ``align_corners=False``, border
    padding); weights are the softmax over P of ``MLP(sample, query head, delta) / temperature``
    with ``MLP(x) = w2 @ relu(w1 @ x + b1) + b2`` (shared by heads). The P x D samples are never
    stored: one fused pass per (b, q, h).

    Args:
        value: (B, E, H, W) BEV value map, E = num_heads * D; any floating dtype (half and bfloat16
            are computed in float32).
        reference_xy: (B, Nq, 2) reference points in [0, 1] map units, x along W, y along H: the
            form DETR-style decoders keep their reference points in (sigmoid outputs, refined layer
            by layer), so a decoder passes them unchanged; the op maps them to ``2 * r - 1``.
            (`bev_sample`, the bare sampler, takes grid_sample's [-1, 1] grid instead.)
        offsets: (B, Nq, num_heads, P, 2) raw (pre-tanh) offsets, last dim (x, y).
        query: (B, Nq, E); head h uses channels h*D .. (h+1)*D - 1.
        w1, b1: (hidden, 2D + 2), (hidden,): first Linear of the attention MLP.
        w2, b2: (1, hidden), (1,): second Linear.
        num_heads: Hh, an int (>= 1, divides E; 2.5 or "2" is a TypeError).
        offset_scale: the largest offset in BEV cells (a real number, finite, >= 0).
        temperature: softmax temperature (a real number, finite, > 0).

    Every tensor must share the dtype and device of value.

    Returns:
        centre: (B, Nq, E), the sample at the clamped reference point.
        context: (B, Nq, E), the attention-weighted sum of the P offset samples.
        Gradients flow to all eight tensors (zero through active clamps, as grid_sample gives).

    Non-finite inputs give what the reference gives (forward and backward, CPU and CUDA): NaN and
    +-inf propagate as torch propagates them. The MLP's ReLU lets NaN through (as ``torch.relu``;
    its gradient passes there too), so a NaN in value (a sample), offsets, query, w1, b1, w2 or b2
    makes that head's weights and context NaN, never a plausible number; a +inf or NaN logit makes
    the softmax over the P points NaN (inf - inf). The centre output is NaN only where a sample
    reads a NaN (or an infinite value with zero weight). A NaN sampling location (NaN
    reference_xy, or offsets) is sampled at the border, as ``grid_sample`` samples it: the first
    pixel along that axis, with a zero grid gradient; +-inf locations are clamped to the map like
    any point outside it.

    Kernels: on CUDA a fast path runs when head_dim == 32, hidden <= 32, P <= 4 and the computation
    is in float32 (value float32, float16 or bfloat16), the paper's configuration; every other
    shape (float64, and the tiny config's head_dim of 8) runs the generic kernels, with the same
    results up to float rounding. The CPU runs one code path for every shape (AVX2 + FMA where the
    CPU has both, else portable vectors).

    Largest supported sizes: P and hidden are at most 2^31 - 1.

    Example::

        >>> import torch
        >>> from livip3d import ops
        >>> value, query = torch.rand(1, 32, 16, 16), torch.rand(1, 5, 32)  # E = 4 heads x D = 8
        >>> offsets = torch.randn(1, 5, 4, 3, 2)  # 3 points per head
        >>> w1, b1 = torch.randn(16, 2 * 8 + 2), torch.zeros(16)  # the MLP: 2D + 2 -> 16 -> 1
        >>> w2, b2 = torch.randn(1, 16), torch.zeros(1)
        >>> centre, context = ops.bev_deformable_attention(value, torch.rand(1, 5, 2), offsets, query,
        ...                                                w1, b1, w2, b2, num_heads=4)
        >>> centre.shape, context.shape
        (torch.Size([1, 5, 32]), torch.Size([1, 5, 32]))
    """
    return torch.ops.livip3d.bev_deformable_attention(
        value, reference_xy, offsets, query, w1, b1, w2, b2, int_arg(num_heads, "num_heads"),
        float_arg(offset_scale, "offset_scale"), float_arg(temperature, "temperature")
    )


@torch.library.register_fake("livip3d::bev_deformable_attention")
def _bev_deformable_attention_fake(value, reference_xy, offsets, query, w1, b1, w2, b2, num_heads, offset_scale,
                                   temperature):
    check_bev_deformable_attention(value, reference_xy, offsets, query, w1, b1, w2, b2, num_heads, offset_scale,
                                   temperature)
    return query.new_empty(query.shape), query.new_empty(query.shape)


@torch.library.register_fake("livip3d::_bev_deformable_attention_backward")
def _bev_deformable_attention_backward_fake(grad_centre, grad_context, value, reference_xy, offsets, query, w1, b1,
                                            w2, b2, num_heads, offset_scale, temperature):
    check_bev_deformable_attention(value, reference_xy, offsets, query, w1, b1, w2, b2, num_heads, offset_scale,
                                   temperature)
    return tuple(t.new_empty(t.shape) for t in (value, reference_xy, offsets, query, w1, b1, w2, b2))


# The autograd of bev_deformable_attention and of its backward op (which refuses double backward)
# is registered in C++ (csrc/autograd/bev_deformable_attention.cpp): a Python registration would
# cost more host time per call than the CUDA kernels take.
float32_under_autocast("livip3d::bev_deformable_attention")
