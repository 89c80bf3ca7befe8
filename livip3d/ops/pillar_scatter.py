"""Pillar features into a dense BEV canvas (docs/design.md §5), CPU and CUDA, differentiable."""
from __future__ import annotations

from typing import Sequence

import torch

from ._common import int_arg, int_tuple
from ._contracts import check_pillar_scatter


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


@torch.library.register_fake("livip3d::pillar_scatter")
def _pillar_scatter_fake(pillar_features, coors, ny, nx, batch_size):
    check_pillar_scatter(pillar_features, coors, ny, nx, batch_size)
    canvas = pillar_features.new_empty(batch_size, pillar_features.shape[1], ny, nx)
    return canvas, coors.new_empty(batch_size, ny, nx)


@torch.library.register_fake("livip3d::_pillar_scatter_backward")
def _pillar_scatter_backward_fake(grad_canvas, coors, cell_rows, num_pillars):
    return grad_canvas.new_empty(num_pillars, grad_canvas.shape[1])


# The autograd of pillar_scatter and of its backward op (whose own backward is the scatter again, so
# double backward works) is registered in C++ (csrc/autograd/pillar_scatter.cpp): a Python
# registration costs more host time per call than the CUDA kernels take.
