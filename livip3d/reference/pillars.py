"""Pure-torch references of the pillar ops (docs/design.md §3-§6), written for clarity, not speed.

They follow the same formulas in the same precision as the kernels (float32 for float32, float16 and
bfloat16 points, float64 for float64), so the fused ops match them to the bit where no reduction
order is involved.
"""
from __future__ import annotations

from typing import Sequence

import numpy as np
import torch
import torch.nn.functional as F

from ..ops._common import Clouds, flatten_clouds, float_list, grid_dims
from ..ops._contracts import check_pillar_pfn


def _accumulate_dtype(dtype: torch.dtype) -> torch.dtype:
    return torch.float64 if dtype == torch.float64 else torch.float32


class _RoundedSqrt(torch.autograd.Function):
    """sqrt rounded as IEEE 754 prescribes, as the kernels' ``sqrt``: torch's CPU ``sqrt`` (MKL's
    vector math) is one ulp off for ~0.7% of float32 and float64 inputs. numpy's on the CPU,
    torch's on CUDA (correctly rounded there); the gradient is torch's, grad / (2 sqrt(x))."""

    @staticmethod
    def forward(ctx, x):
        out = torch.from_numpy(np.sqrt(x.detach().numpy())) if x.device.type == "cpu" else torch.sqrt(x)
        ctx.save_for_backward(out)
        return out

    @staticmethod
    def backward(ctx, grad):
        (out,) = ctx.saved_tensors
        return grad / (2 * out)


def voxel_cells(points: torch.Tensor, voxel_size: Sequence[float], point_cloud_range: Sequence[float]) -> torch.Tensor:
    """(N,) int64 linear cell ((z * ny) + y) * nx + x of each point, -1 outside [lo, hi) or NaN."""
    voxel_size = float_list(voxel_size, "voxel_size", 3)
    point_cloud_range = float_list(point_cloud_range, "point_cloud_range", 6)
    nx, ny, nz = grid_dims(voxel_size, point_cloud_range)
    acc = _accumulate_dtype(points.dtype)
    xyz = points[:, :3].to(acc)
    lo = torch.tensor(point_cloud_range[:3], dtype=acc, device=points.device)
    hi = torch.tensor(point_cloud_range[3:], dtype=acc, device=points.device)
    size = torch.tensor(voxel_size, dtype=acc, device=points.device)
    inside = ((xyz >= lo) & (xyz < hi)).all(dim=1)
    dims = torch.tensor([nx, ny, nz], device=points.device)
    # floor((p - lo) / size) can round up to the grid size just below hi: last cell.
    index = torch.minimum(torch.floor((xyz - lo) / size).nan_to_num(0).long(), dims - 1)
    cell = (index[:, 2] * ny + index[:, 1]) * nx + index[:, 0]
    return torch.where(inside, cell, -1)


def hard_voxelize(
    points: Clouds,
    voxel_size: Sequence[float],
    point_cloud_range: Sequence[float],
    max_points: int = 32,
    max_voxels: int = 20000,
) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
    """Reference of `livip3d.ops.hard_voxelize` (same arguments and outputs)."""
    flat, sample_sizes = flatten_clouds(points)
    nx, ny, nz = grid_dims(float_list(voxel_size, "voxel_size", 3), float_list(point_cloud_range, "point_cloud_range", 6))
    num_cells = nx * ny * nz
    device = flat.device
    sizes = torch.tensor(sample_sizes or [flat.shape[0]], device=device)
    num_samples = sizes.numel()
    sample = torch.repeat_interleave(torch.arange(num_samples, device=device), sizes)
    cell = voxel_cells(flat, voxel_size, point_cloud_range)
    point_index = torch.nonzero(cell >= 0).squeeze(1)  # valid points, in input order
    key = sample[point_index] * num_cells + cell[point_index]

    voxel_key, inverse = torch.unique(key, return_inverse=True)
    positions = torch.arange(key.numel(), device=device)
    first_seen = torch.full_like(voxel_key, key.numel()).scatter_reduce(0, inverse, positions, "amin")
    # First-come order: by first point; clouds are contiguous, so this is also cloud by cloud.
    order = torch.argsort(first_seen)
    rank = torch.empty_like(order)
    rank[order] = torch.arange(order.numel(), device=device)
    voxel_sample = voxel_key // num_cells
    voxels_before_sample = torch.searchsorted(voxel_sample[order], torch.arange(num_samples, device=device))
    local_rank = rank - voxels_before_sample[voxel_sample]
    kept_voxel = local_rank < max_voxels
    row_of_rank = torch.cumsum(kept_voxel[order].long(), 0) - 1  # output row of the voxel of each rank
    row = torch.where(kept_voxel, row_of_rank[rank], -1)

    # Slot: how many earlier points fell into the same voxel.
    sorted_key, permutation = torch.sort(key, stable=True)
    group_start = torch.searchsorted(sorted_key, sorted_key)
    slot = torch.empty_like(key)
    slot[permutation] = torch.arange(key.numel(), device=device) - group_start

    point_row = row[inverse]
    kept = (point_row >= 0) & (slot < max_points)
    num_rows = int(kept_voxel.sum())
    voxels = flat.new_zeros(num_rows, max_points, flat.shape[1])
    voxels[point_row[kept], slot[kept]] = flat[point_index[kept]]
    num_points = torch.bincount(point_row[kept], minlength=num_rows).to(torch.int32)

    row_key = torch.empty(num_rows, dtype=torch.long, device=device)
    row_key[row[kept_voxel]] = voxel_key[kept_voxel]
    row_cell = row_key % num_cells
    zyx = torch.stack([row_cell // (nx * ny), row_cell // nx % ny, row_cell % nx], dim=1)
    if sample_sizes:
        zyx = torch.cat([(row_key // num_cells)[:, None], zyx], dim=1)
    return voxels, zyx.to(torch.int32), num_points


def pillar_features(
    voxels: torch.Tensor,
    num_points: torch.Tensor,
    coors: torch.Tensor,
    voxel_size: Sequence[float],
    point_cloud_range: Sequence[float],
    *,
    with_center_z: bool = False,
    with_distance: bool = False,
) -> torch.Tensor:
    """Reference of `livip3d.ops.pillar_features` (same arguments): the mean is summed slot by
    slot, in order; differentiable through torch autograd (the distance's gradient is 0 at the
    origin, as ``torch.norm``'s)."""
    voxel_size = float_list(voxel_size, "voxel_size", 3)
    point_cloud_range = float_list(point_cloud_range, "point_cloud_range", 6)
    acc = _accumulate_dtype(voxels.dtype)
    v = voxels.to(acc)
    m, max_points, _ = v.shape
    count = num_points.long().clamp(0, max_points)
    slot_used = torch.arange(max_points, device=v.device)[None, :] < count[:, None]
    v = torch.where(slot_used[:, :, None], v, 0)  # padded slots take no part (nor their gradient)
    total = v.new_zeros(m, 3)
    for k in range(max_points):
        total = torch.where(slot_used[:, k : k + 1], total + v[:, k, :3], total)
    mean = torch.where(count[:, None] > 0, total / count[:, None].to(acc), 0)
    f_cluster = v[:, :, :3] - mean[:, None, :]
    centre = []
    for axis, column in ((0, -1), (1, -2)):  # x from the last coors column, y from the one before
        size = torch.tensor(voxel_size[axis], dtype=acc)
        offset = torch.tensor(voxel_size[axis] / 2 + point_cloud_range[axis], dtype=acc)
        centre.append(coors[:, column].to(acc) * size + offset)
    f_center = v[:, :, :2] - torch.stack(centre, dim=1)[:, None, :]
    parts = [v, f_cluster, f_center]
    if with_center_z:
        size = torch.tensor(voxel_size[2], dtype=acc)
        offset = torch.tensor(voxel_size[2] / 2 + point_cloud_range[2], dtype=acc)
        centre_z = coors[:, -3].to(acc) * size + offset
        parts.append(v[:, :, 2:3] - centre_z[:, None, None])
    if with_distance:
        x, y, z = v[:, :, 0], v[:, :, 1], v[:, :, 2]
        squared = (x * x + y * y) + z * z
        zero = squared == 0  # sqrt's gradient is infinite at 0: take torch.norm's 0 there
        distance = torch.where(zero, 0, _RoundedSqrt.apply(torch.where(zero, 1, squared)))
        parts.append(distance[:, :, None])
    out = torch.cat(parts, dim=2)
    return torch.where(slot_used[:, :, None], out, 0).to(voxels.dtype)


def pillar_pfn(
    voxels: torch.Tensor,
    num_points: torch.Tensor,
    coors: torch.Tensor,
    weight: torch.Tensor,
    bias: torch.Tensor,
    voxel_size: Sequence[float],
    point_cloud_range: Sequence[float],
    *,
    with_center_z: bool = False,
    with_distance: bool = False,
) -> torch.Tensor:
    """Reference of `livip3d.ops.pillar_pfn`: the unfused chain, materializing everything."""
    check_pillar_pfn(voxels, num_points, coors, voxel_size, point_cloud_range, weight, bias, with_center_z,
                     with_distance)
    features = pillar_features(voxels, num_points, coors, voxel_size, point_cloud_range,
                               with_center_z=with_center_z, with_distance=with_distance)
    return F.relu(F.linear(features, weight, bias)).amax(dim=1)


def pillar_scatter(
    pillar_features: torch.Tensor, coors: torch.Tensor, grid_size: Sequence[int], batch_size: int = 1
) -> torch.Tensor:
    """Reference of `livip3d.ops.pillar_scatter` (differentiable through torch autograd)."""
    ny, nx = (int(v) for v in grid_size)
    coors = coors.long()
    batch = coors[:, 0] if coors.shape[1] == 4 else torch.zeros_like(coors[:, 0])
    y, x = coors[:, -2], coors[:, -1]
    inside = (batch >= 0) & (batch < batch_size) & (y >= 0) & (y < ny) & (x >= 0) & (x < nx)
    rows = torch.nonzero(inside).squeeze(1)
    cell = ((batch * ny + y) * nx + x)[rows]
    # The later row wins a shared cell.
    winner = torch.full((batch_size * ny * nx,), -1, dtype=torch.long, device=coors.device)
    winner = winner.scatter_reduce(0, cell, rows, "amax")
    filled = torch.nonzero(winner >= 0).squeeze(1)
    canvas = pillar_features.new_zeros(batch_size * ny * nx, pillar_features.shape[1])
    canvas = canvas.index_copy(0, filled, pillar_features[winner[filled]])
    return canvas.view(batch_size, ny, nx, -1).permute(0, 3, 1, 2).contiguous()


def pillar_encode(
    points: Clouds,
    weight: torch.Tensor,
    bias: torch.Tensor,
    voxel_size: Sequence[float],
    point_cloud_range: Sequence[float],
    max_points: int = 32,
    max_voxels: int = 20000,
    *,
    with_center_z: bool = False,
    with_distance: bool = False,
) -> torch.Tensor:
    """Reference of `livip3d.ops.pillar_encode`: the unfused chain, materializing everything."""
    voxels, coors, num_points = hard_voxelize(points, voxel_size, point_cloud_range, max_points, max_voxels)
    features = pillar_features(voxels, num_points, coors, voxel_size, point_cloud_range,
                               with_center_z=with_center_z, with_distance=with_distance)
    pillars = F.relu(F.linear(features, weight, bias)).amax(dim=1)
    nx, ny, _ = grid_dims(float_list(voxel_size, "voxel_size", 3), float_list(point_cloud_range, "point_cloud_range", 6))
    batch_size = 1 if isinstance(points, torch.Tensor) else len(points)
    return pillar_scatter(pillars, coors, (ny, nx), batch_size)
