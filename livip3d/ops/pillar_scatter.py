"""Pillar features into a dense BEV canvas (SPEC §3), CPU and CUDA, differentiable."""
from __future__ import annotations

from typing import Sequence

import torch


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
        grid_size: (ny, nx) canvas size in cells.
        batch_size: B; 3-column coors put every pillar in batch 0.

    Returns:
        (B, F, ny, nx) canvas, dtype of pillar_features. Gradients flow to pillar_features.

    Example::

        >>> import torch
        >>> from livip3d import ops
        >>> features = torch.tensor([[1.0, 2.0], [3.0, 4.0]])  # two pillars, F = 2
        >>> coors = torch.tensor([[0, 1, 2], [0, 3, 0]], dtype=torch.int32)  # (z, y, x)
        >>> canvas = ops.pillar_scatter(features, coors, grid_size=(4, 5))
        >>> canvas.shape, canvas[0, :, 1, 2].tolist(), canvas[0, :, 3, 0].tolist()
        (torch.Size([1, 2, 4, 5]), [1.0, 2.0], [3.0, 4.0])
    """
    grid = list(grid_size)
    if len(grid) != 2:
        raise ValueError(f"grid_size must be (ny, nx), got {grid_size!r}")
    ny, nx = (int(v) for v in grid)
    canvas, _ = torch.ops.livip3d.pillar_scatter(pillar_features, coors, ny, nx, int(batch_size))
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
    if ny < 1 or nx < 1 or batch_size < 1:
        raise ValueError(f"grid_size ({ny}, {nx}) and batch_size ({batch_size}) must be positive")


@torch.library.register_fake("livip3d::pillar_scatter")
def _pillar_scatter_fake(pillar_features, coors, ny, nx, batch_size):
    _check(pillar_features, coors, ny, nx, batch_size)
    canvas = pillar_features.new_empty(batch_size, pillar_features.shape[1], ny, nx)
    return canvas, coors.new_empty(batch_size, ny, nx)


@torch.library.register_fake("livip3d::_pillar_scatter_backward")
def _pillar_scatter_backward_fake(grad_canvas, coors, cell_rows, num_pillars):
    return grad_canvas.new_empty(num_pillars, grad_canvas.shape[1])


# The autograd of pillar_scatter is registered in C++ (csrc/pillar_scatter.cpp), for host time; the
# backward op's own autograd (the scatter again, so double backward works) stays here.
def _setup_backward_context(ctx, inputs, output):
    _, coors, cell_rows, _ = inputs
    ctx.save_for_backward(coors, cell_rows)


def _double_backward(ctx, grad_grad):
    # The backward is a gather of the cells' winners; its adjoint is the scatter of those rows.
    coors, cell_rows = ctx.saved_tensors
    batch_size, ny, nx = cell_rows.shape
    canvas, _ = torch.ops.livip3d.pillar_scatter(grad_grad, coors, ny, nx, batch_size)
    return canvas, None, None, None


torch.library.register_autograd(
    "livip3d::_pillar_scatter_backward", _double_backward, setup_context=_setup_backward_context
)
