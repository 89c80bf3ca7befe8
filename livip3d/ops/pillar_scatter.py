"""Pillar features into a dense BEV canvas (docs/design.md §5), CPU and CUDA, differentiable."""
from __future__ import annotations

from typing import Sequence

import torch

from ._common import INT32_MAX, INT64_MAX, checked_product, int_arg, int_tuple


def pillar_scatter(
    pillar_features: torch.Tensor,
    coors: torch.Tensor,
    grid_size: Sequence[int],
    batch_size: int = 1,
) -> torch.Tensor:
    """Writes each pillar's features into its BEV cell; other cells are zero.

    Args:
        pillar_features: (M, F), any floating dtype.
        coors: (M, 3) (z, y, x) or (M, 4) (batch, z, y, x) int32; z is not used. Rows whose cell
            lies outside the canvas (the -1 padding rows of `hard_voxelize_static`) are skipped.
            Cells should be unique; where two rows share one, the later row wins on every backend.
        grid_size: (ny, nx) canvas size in cells, two ints ((8.5, 8.9) is a TypeError).
        batch_size: B, an int; 3-column coors put every pillar in batch 0.

    Returns:
        (B, F, ny, nx) canvas, dtype of pillar_features. Gradients flow to pillar_features.

    Non-finite features (NaN, +-inf) are copied into their cells unchanged, and their gradients
    flow back unchanged, as in the reference. pillar_features and coors must be on one device (a
    meta tensor among real ones is an error). Largest supported sizes: M <= 2^31 - 1 pillars (the
    rows are kept as int32), B * F * ny * nx <= 2^63 - 1 canvas elements.

    Example::

        >>> import torch
        >>> from livip3d import ops
        >>> features = torch.tensor([[1.0, 2.0], [3.0, 4.0]])  # two pillars, F = 2
        >>> coors = torch.tensor([[0, 1, 2], [0, 3, 0]], dtype=torch.int32)  # (z, y, x)
        >>> canvas = ops.pillar_scatter(features, coors, grid_size=(4, 5))
        >>> canvas.shape, canvas[0, :, 1, 2].tolist(), canvas[0, :, 3, 0].tolist()
        (torch.Size([1, 2, 4, 5]), [1.0, 2.0], [3.0, 4.0])
    """
    ny, nx = int_tuple(grid_size, "grid_size", 2)
    canvas, _ = torch.ops.livip3d.pillar_scatter(pillar_features, coors, ny, nx, int_arg(batch_size, "batch_size"))
    return canvas


def _check(pillar_features, coors, ny, nx, batch_size):
    if pillar_features.dim() != 2:
        raise ValueError(f"pillar_features must be a 2-D tensor (M, F), got shape {tuple(pillar_features.shape)}")
    if coors.dim() != 2 or coors.shape[0] != pillar_features.shape[0] or coors.shape[1] not in (3, 4):
        raise ValueError(f"coors must have shape ({pillar_features.shape[0]}, 3) or ({pillar_features.shape[0]}, 4), "
                         f"got {tuple(coors.shape)}")
    if coors.dtype != torch.int32:
        raise TypeError(f"coors must be int32, got {coors.dtype}")
    if not pillar_features.dtype.is_floating_point:
        raise TypeError(f"pillar_features must have a floating dtype, got {pillar_features.dtype}")
    if coors.device != pillar_features.device:
        raise ValueError(f"coors ({coors.device}) must be on the device of pillar_features "
                         f"({pillar_features.device})")
    if ny < 1 or nx < 1 or batch_size < 1:
        raise ValueError(f"grid_size ({ny}, {nx}) and batch_size ({batch_size}) must be positive")
    rows, channels = pillar_features.shape
    if isinstance(rows, int) and rows > INT32_MAX:
        raise ValueError(f"pillar_features has {rows} rows, more than the 2^31 - 1 pillar_scatter supports")
    checked_product((batch_size, ny, nx), "the canvas cells batch_size x ny x nx", INT64_MAX, "2^63 - 1")
    if isinstance(channels, int):
        checked_product((batch_size, channels, ny, nx), "the canvas size batch_size x F x ny x nx", INT64_MAX,
                        "2^63 - 1")


@torch.library.register_fake("livip3d::pillar_scatter")
def _pillar_scatter_fake(pillar_features, coors, ny, nx, batch_size):
    _check(pillar_features, coors, ny, nx, batch_size)
    canvas = pillar_features.new_empty(batch_size, pillar_features.shape[1], ny, nx)
    return canvas, coors.new_empty(batch_size, ny, nx)


@torch.library.register_fake("livip3d::_pillar_scatter_backward")
def _pillar_scatter_backward_fake(grad_canvas, coors, cell_rows, num_pillars):
    return grad_canvas.new_empty(num_pillars, grad_canvas.shape[1])


# The autograd of pillar_scatter and of its backward op (whose own backward is the scatter again, so
# double backward works) is registered in C++ (csrc/autograd/pillar_scatter.cpp): a Python
# registration costs more host time per call than the CUDA kernels take.
