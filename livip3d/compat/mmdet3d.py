"""mmdet3d drop-ins on the livip3d ops, registered in OpenMMLab's registries.

``PillarFeatureNet`` (mmdet3d v1.4's ``voxel_encoders/pillar_encoder.py``), ``PointPillarsScatter``
(``middle_encoders/pillar_scatter.py``) and ``Voxelization`` (mmcv's ``ops/voxelize.py``) with the
upstream constructors, forward signatures, attributes and state-dict keys, so that an mmdet3d
PointPillars / CenterPoint-pillar checkpoint loads strictly and gives the same outputs.

Importing this module registers them, and DETR3D's cross attention (`livip3d.compat.detr3d`), in
mmengine's root ``MODELS`` registry (which mmdet3d 1.x's ``MODELS`` falls back to), and in
mmdet3d's ``MODELS`` / mmdet3d 0.x's ``VOXEL_ENCODERS`` / ``MIDDLE_ENCODERS`` / mmcv 1.x's
``ATTENTION`` where those import, under the upstream names with a ``LiViP3D`` prefix:
``LiViP3DPillarFeatureNet``, ``LiViP3DPointPillarsScatter``, ``LiViP3DVoxelization``,
``LiViP3DDetr3DCrossAtten``. A config selects them with
``custom_imports = dict(imports=['livip3d.compat.mmdet3d'], allow_failed_imports=False)`` and
``type='LiViP3DPillarFeatureNet'`` (see the README). mmengine is required
(``pip install mmengine``); mmdet3d and mmcv are not.
"""
from __future__ import annotations

import math
from typing import Any, Mapping, Sequence

import torch
import torch.nn.functional as F
from torch import nn

try:
    from mmengine.registry import MODELS as MMENGINE_MODELS
except ImportError as error:  # pragma: no cover - exercised in a subprocess by the tests
    raise ImportError(
        "livip3d.compat.mmdet3d registers its modules in OpenMMLab's registries and needs mmengine: "
        "`pip install mmengine` (mmdet3d and mmcv are optional). Without OpenMMLab, use livip3d.models.PillarEncoder "
        "or the ops in livip3d.ops directly."
    ) from error

from .. import ops
from ..ops._common import float_list, grid_dims
from . import pfn_batch_norm
from .detr3d import Detr3DCrossAtten

__all__ = ["PFNLayer", "PillarFeatureNet", "PointPillarsScatter", "Voxelization", "REGISTERED_NAMES"]

PREFIX = "LiViP3D"


# ------------------------------------------------------------------------------- checkpoints
def _check_shapes(module: nn.Module, state_dict: Mapping[str, Any], prefix: str) -> None:
    """A ValueError naming the first key of `state_dict` under `prefix` whose shape differs from
    the module's, with both shapes. (mmengine's ``load_checkpoint`` only warns about them.)"""
    for name, ours in module.state_dict().items():
        key = prefix + name
        theirs = state_dict.get(key)
        if isinstance(theirs, torch.Tensor) and theirs.shape != ours.shape:
            raise ValueError(
                f"checkpoint key {key!r} has shape {tuple(theirs.shape)} but this {type(module).__name__} "
                f"expects {tuple(ours.shape)} ({module.extra_repr()}): the checkpoint was saved from a "
                "module with other constructor arguments"
            )


# ------------------------------------------------------------------------------------- norms
def build_norm_1d(norm_cfg: Mapping[str, Any] | None, num_features: int) -> nn.Module:
    """mmcv's ``build_norm_layer(norm_cfg, num_features)[1]`` for the 1-D norms mmdet3d's pillar
    configs use: 'BN1d' (nn.BatchNorm1d), 'naiveSyncBN1d' (mmdet3d's; the same as BN1d in one
    process, and refused while torch.distributed is initialized: use 'SyncBN' there) and 'SyncBN'
    (nn.SyncBatchNorm). ``requires_grad`` is honoured as in mmcv."""
    cfg = dict(norm_cfg or dict(type="BN1d", eps=1e-3, momentum=0.01))
    kind = cfg.pop("type", None)
    requires_grad = cfg.pop("requires_grad", True)
    if kind in ("BN1d", "naiveSyncBN1d"):
        if kind == "naiveSyncBN1d" and torch.distributed.is_available() and torch.distributed.is_initialized() \
                and torch.distributed.get_world_size() > 1:
            raise ValueError("norm_cfg type 'naiveSyncBN1d' would synchronize statistics across processes, which this "
                             "drop-in does not do; use type='SyncBN' under torch.distributed")
        norm = nn.BatchNorm1d(num_features, **cfg)
    elif kind == "SyncBN":
        norm = nn.SyncBatchNorm(num_features, **cfg)
    else:
        raise ValueError(f"norm_cfg type must be 'BN1d', 'naiveSyncBN1d' or 'SyncBN' for a pillar feature net, "
                         f"got {kind!r}")
    for p in norm.parameters():
        p.requires_grad = requires_grad
    return norm


def _foldable(norm: nn.Module) -> bool:
    """Whether `norm` is an eval-mode batch norm with running statistics (an affine map)."""
    return isinstance(norm, nn.modules.batchnorm._BatchNorm) and not norm.training and norm.running_var is not None


def _fold_norm(norm: nn.Module) -> tuple[torch.Tensor, torch.Tensor]:
    """(scale, shift) of a `_foldable` batch norm."""
    scale = torch.rsqrt(norm.running_var + norm.eps)
    shift = -norm.running_mean * scale
    if norm.affine:
        scale = scale * norm.weight
        shift = shift * norm.weight + norm.bias
    return scale, shift


# -------------------------------------------------------------------------------- PFN layer
class PFNLayer(nn.Module):
    """mmdet3d's ``PFNLayer``: ``linear`` (no bias), ``norm`` over (M, F, P), ReLU, then the max (or
    the mean over ``num_voxels``) over the slots; a layer that is not the last halves its units
    and returns the per-point features concatenated with the pooled ones."""

    def __init__(self, in_channels: int, out_channels: int, norm_cfg: Mapping[str, Any] | None = None,
                 last_layer: bool = False, mode: str = "max"):
        super().__init__()
        if mode not in ("max", "avg"):
            raise ValueError(f"mode must be 'max' or 'avg', got {mode!r}")
        self.fp16_enabled = False
        self.name = "PFNLayer"
        self.last_vfe = last_layer
        if not self.last_vfe:
            out_channels = out_channels // 2
        self.units = out_channels
        self.norm = build_norm_1d(norm_cfg, self.units)
        self.linear = nn.Linear(in_channels, self.units, bias=False)
        self.mode = mode

    def forward(self, inputs: torch.Tensor, num_voxels: torch.Tensor | None = None,
                aligned_distance: torch.Tensor | None = None, weight: torch.Tensor | None = None) -> torch.Tensor:
        """(M, P, C_in) -> (M, 1, units) for the last layer, else (M, P, 2 units). `weight`
        (units, C_in) replaces the linear weight (the fused decoration's folded columns)."""
        weight = self.linear.weight if weight is None else weight
        if self.last_vfe and self.mode == "max" and aligned_distance is None and pfn_batch_norm.applies(self.norm):
            # batch statistics: the same layer without its (M, P, units) intermediates
            return pfn_batch_norm.linear_batch_norm_relu_max(inputs, weight, self.norm)
        x = F.linear(inputs, weight)
        x = self.norm(x.permute(0, 2, 1).contiguous())  # (M, units, P), mmdet3d's layout
        x = F.relu(x)
        if aligned_distance is not None:
            x = x.mul(aligned_distance.unsqueeze(1))
        if self.last_vfe:
            if self.mode == "max":
                return torch.max(x, dim=2, keepdim=True)[0].permute(0, 2, 1)
            return (x.sum(dim=2, keepdim=True) / num_voxels.type_as(inputs).view(-1, 1, 1)).permute(0, 2, 1)
        x = x.permute(0, 2, 1).contiguous()
        if self.mode == "max":
            pooled = torch.max(x, dim=1, keepdim=True)[0]
        else:
            pooled = x.sum(dim=1, keepdim=True) / num_voxels.type_as(inputs).view(-1, 1, 1)
        return torch.cat([x, pooled.repeat(1, inputs.shape[1], 1)], dim=2)


# ------------------------------------------------------------------------- PillarFeatureNet
class PillarFeatureNet(nn.Module):
    """mmdet3d's ``PillarFeatureNet``: same constructor, attributes, ``pfn_layers.N.linear.weight``
    / ``pfn_layers.N.norm.*`` keys and ``forward(features, num_points, coors)`` -> (M, F).

    How it runs:

    * The point decoration is the fused `livip3d.ops.pillar_features` (with its f_center z
      channel, and its distance channel when ``with_distance``), forward and backward, for every
      configuration but one: the decorations mmdet3d leaves out (``with_cluster_center`` /
      ``with_voxel_center`` False) and the ones ``legacy=True`` moves (it overwrites the raw
      x, y, z with f_center) are absorbed into the first layer's weight columns (a zero column,
      or a column added to another), which is exact math: the same outputs and gradients up to
      rounding. Plain torch decoration (mmdet3d's code path) remains for ``legacy=True`` with
      ``with_voxel_center=True`` and ``with_distance=True`` (legacy's distance is then the norm of
      f_center, which the op does not compute)
      and for a grid the op refuses (a range that is not a whole number of voxels).
    * The last PFN layer, when it is a 'max' layer whose BatchNorm1d normalises with batch
      statistics (training mode), runs as `livip3d.compat.pfn_batch_norm`: the max and min of
      x W^T over the slots and the statistics from the Gram matrix of x (float64), forward and
      backward, without mmdet3d's (M, F, P) normalised and ReLU tensors; the same outputs,
      gradients and running statistics up to rounding (float32 at least as close to a float64
      truth as mmdet3d's). Otherwise the PFN layers are torch layers, the BatchNorm over
      (M, F, P) as in mmdet3d. In eval mode
      with one ``mode='max'`` layer and no gradient asked for (``torch.no_grad``, or nothing
      requiring grad) the BatchNorm is folded into the linear layer (the fold is cached until a
      weight or running statistic changes) and the decoration, the layer and the max run as the
      fused `livip3d.ops.pillar_pfn` (no (M, P, W) or (M, P, F) tensor); when
      gradients are asked for, the layer runs unfolded, as mmdet3d's does, so that they carry
      mmdet3d's float32 rounding (the folded scale adds a rounding step to the weight gradient).
    * `forward_points` (ours; mmdet3d has no such method) goes from points to the BEV canvas; in
      eval mode with one 'max' layer on a pillar grid it is the fused `livip3d.ops.pillar_encode`
      (no (M, P, C) tensor at all), otherwise voxelize -> forward -> scatter.

    Differences from mmdet3d, on purpose: the input ``features`` is never modified (legacy mmdet3d
    overwrites its x, y, z in place); the voxel mean is over the first ``num_points`` slots only
    (mmdet3d sums all slots, which equals it when padded slots are zero, as voxelization gives);
    a voxel with ``num_points == 0`` decorates to zeros (mmdet3d: NaN from 0 / 0).
    """

    def __init__(self, in_channels: int = 4, feat_channels: Sequence[int] = (64,), with_distance: bool = False,
                 with_cluster_center: bool = True, with_voxel_center: bool = True,
                 voxel_size: Sequence[float] = (0.2, 0.2, 4),
                 point_cloud_range: Sequence[float] = (0, -40, -3, 70.4, 40, 1),
                 norm_cfg: Mapping[str, Any] | None = dict(type="BN1d", eps=1e-3, momentum=0.01),
                 mode: str = "max", legacy: bool = True):
        super().__init__()
        if len(feat_channels) == 0:
            raise ValueError("feat_channels must list at least one PFN layer width")
        if isinstance(in_channels, bool) or not isinstance(in_channels, int) or in_channels < 3:
            raise ValueError(f"in_channels must be an int >= 3 (x, y, z, ...), got {in_channels!r}")
        if mode not in ("max", "avg"):
            raise ValueError(f"mode must be 'max' or 'avg', got {mode!r}")
        self.legacy = legacy
        self.raw_channels = in_channels
        if with_cluster_center:
            in_channels += 3
        if with_voxel_center:
            in_channels += 3
        if with_distance:
            in_channels += 1
        self._with_distance = with_distance
        self._with_cluster_center = with_cluster_center
        self._with_voxel_center = with_voxel_center
        self.in_channels = in_channels
        self.mode = mode
        widths = [in_channels] + list(feat_channels)
        self.pfn_layers = nn.ModuleList(
            PFNLayer(widths[i], widths[i + 1], norm_cfg=norm_cfg, last_layer=i == len(widths) - 2, mode=mode)
            for i in range(len(widths) - 1))
        self.vx, self.vy, self.vz = (float(v) for v in voxel_size)
        self.x_offset = self.vx / 2 + point_cloud_range[0]
        self.y_offset = self.vy / 2 + point_cloud_range[1]
        self.z_offset = self.vz / 2 + point_cloud_range[2]
        self.voxel_size = float_list(voxel_size, "voxel_size", 3)
        self.point_cloud_range = point_cloud_range
        self._range = float_list(point_cloud_range, "point_cloud_range", 6)
        try:
            self.grid = grid_dims(self.voxel_size, self._range)  # (nx, ny, nz)
        except ValueError:
            self.grid = None
        self.fused = self.grid is not None and not (legacy and with_voxel_center and with_distance)
        columns = self._fused_columns()
        identity = columns is not None and columns == list(range(self.fused_width))
        self.register_buffer("_columns", None if columns is None or identity else torch.tensor(columns),
                             persistent=False)

    # ------------------------------------------------------------------ fused decoration
    @property
    def fused_width(self) -> int:
        """Channels of the fused decoration: C raw, f_cluster 3, f_center 3, (distance)."""
        return self.raw_channels + 6 + int(self._with_distance)

    def _fused_columns(self) -> list[int] | None:
        """For each of mmdet3d's decorated channels, its column in the fused decoration."""
        if not self.fused:
            return None
        c = self.raw_channels
        raw = list(range(c))
        if self._with_voxel_center and self.legacy:
            raw[:3] = [c + 3, c + 4, c + 5]  # legacy: x, y, z overwritten by f_center
        columns = raw
        if self._with_cluster_center:
            columns += [c, c + 1, c + 2]
        if self._with_voxel_center:
            columns += [c + 3, c + 4, c + 5]
        if self._with_distance:
            columns += [c + 6]
        return columns

    def _first_weight(self) -> torch.Tensor:
        """The first layer's weight laid out over the fused decoration's columns."""
        weight = self.pfn_layers[0].linear.weight
        if self._columns is None:
            return weight
        return weight.new_zeros(weight.shape[0], self.fused_width).index_add(1, self._columns, weight)

    def _decorate(self, features: torch.Tensor, num_points: torch.Tensor, coors: torch.Tensor) -> torch.Tensor:
        out = ops.pillar_features(features, num_points.to(torch.int32), coors.to(torch.int32), self.voxel_size,
                                  self._range, with_center_z=True, with_distance=self._with_distance)
        if features.requires_grad and torch.is_grad_enabled():
            # mmdet3d's voxel mean sums every slot (padded ones hold zeros) over num_points, so its
            # gradient reaches the padded slots' x, y, z too; the op's mean covers the used slots.
            # Add mmdet3d's padded-slot term as (s - s.detach()): exactly 0 forward, its gradient back.
            c = self.raw_channels
            used = torch.arange(features.shape[1], device=features.device)[None, :] < num_points.view(-1, 1)
            padded_sum = torch.where(used[:, :, None], 0, features[:, :, :3]).sum(dim=1)
            term = padded_sum / num_points.type_as(features).view(-1, 1)
            term = torch.where(used[:, :, None], (term - term.detach())[:, None, :], 0)
            out = torch.cat([out[:, :, :c], out[:, :, c : c + 3] - term, out[:, :, c + 3 :]], dim=2)
        return out

    def _decorate_plain(self, features: torch.Tensor, num_points: torch.Tensor, coors: torch.Tensor) -> torch.Tensor:
        """mmdet3d's decoration, op by op (without modifying `features`)."""
        if self.legacy and self._with_voxel_center:
            features = features.clone()
        features_ls = [features]
        if self._with_cluster_center:
            points_mean = features[:, :, :3].sum(dim=1, keepdim=True) / num_points.type_as(features).view(-1, 1, 1)
            features_ls.append(features[:, :, :3] - points_mean)
        dtype = features.dtype
        if self._with_voxel_center:
            centre = [coors[:, 3].to(dtype).unsqueeze(1) * self.vx + self.x_offset,
                      coors[:, 2].to(dtype).unsqueeze(1) * self.vy + self.y_offset,
                      coors[:, 1].to(dtype).unsqueeze(1) * self.vz + self.z_offset]
            if self.legacy:
                f_center = features[:, :, :3]
                for axis in range(3):
                    f_center[:, :, axis] = f_center[:, :, axis] - centre[axis]
            else:
                f_center = torch.stack([features[:, :, axis] - centre[axis] for axis in range(3)], dim=2)
            features_ls.append(f_center)
        if self._with_distance:
            features_ls.append(torch.norm(features[:, :, :3], 2, 2, keepdim=True))
        features = torch.cat(features_ls, dim=-1)
        mask = torch.arange(features.shape[1], device=features.device)[None, :] < num_points.view(-1, 1)
        return features * mask.unsqueeze(-1).type_as(features)

    def _check_inputs(self, features: torch.Tensor, num_points: torch.Tensor, coors: torch.Tensor) -> None:
        if features.dim() != 3 or features.shape[2] != self.raw_channels:
            raise ValueError(f"features must be (M, P, {self.raw_channels}) voxels, got shape {tuple(features.shape)}")
        if coors.dim() != 2 or coors.shape != (features.shape[0], 4):
            raise ValueError(f"coors must be ({features.shape[0]}, 4) (batch, z, y, x), got shape {tuple(coors.shape)}")
        if num_points.shape != features.shape[:1]:
            raise ValueError(f"num_points must have shape ({features.shape[0]},), got {tuple(num_points.shape)}")

    def _eval_fold(self, dtype: torch.dtype | None = None) -> tuple[torch.Tensor, torch.Tensor] | None:
        """(weight, bias) of the single 'max' layer with its eval BatchNorm folded in, in `dtype`
        (default: the weight's), else None.

        Cached: folding is ~10 small ops, which on a GPU cost more host time than the layer itself
        (H200: 0.75 ms of launches against 0.25 ms of kernels per eval call). The cache key is each
        source tensor's identity, storage address and version counter (bumped by every in-place
        write: an optimizer step, ``load_state_dict``, ``p.data.copy_``), so a changed weight or
        running statistic is never served stale."""
        if self.training or len(self.pfn_layers) != 1 or self.mode != "max":
            return None
        layer = self.pfn_layers[0]
        norm = layer.norm
        if not _foldable(norm):
            return None
        sources = (layer.linear.weight, norm.running_mean, norm.running_var, norm.weight, norm.bias)
        try:
            key = (dtype, norm.eps, norm.affine) + tuple(
                None if t is None else (id(t), t.data_ptr(), t._version, t.dtype, t.device) for t in sources)
        except RuntimeError:  # inference tensors have no version counter: fold every call
            key = None
        cached = self.__dict__.get("_fold_cache")
        if key is not None and cached is not None and cached[0] == key:
            return cached[1]
        with torch.no_grad():
            scale, shift = _fold_norm(norm)
            weight = self._first_weight() * scale[:, None]
            folded = (weight, shift) if dtype is None else (weight.to(dtype), shift.to(dtype))
        if key is not None:
            self.__dict__["_fold_cache"] = (key, folded)
        return folded

    def forward(self, features: torch.Tensor, num_points: torch.Tensor, coors: torch.Tensor, *args: Any,
                **kwargs: Any) -> torch.Tensor:
        """mmdet3d's forward: voxels (M, P, C), num_points (M,), coors (M, 4) (batch, z, y, x)
        -> pillar features (M, F)."""
        self._check_inputs(features, num_points, coors)
        if not self.fused:
            x = self._decorate_plain(features, num_points, coors)
            for pfn in self.pfn_layers:
                x = pfn(x, num_points)
            return x.squeeze(1)
        folded = None
        if not self.training:  # (training mode never folds; asking the parameters costs host time)
            wants_grad = torch.is_grad_enabled() and (features.requires_grad or
                                                      any(p.requires_grad for p in self.parameters()))
            folded = None if wants_grad else self._eval_fold(features.dtype)
        if folded is not None:
            out = ops.pillar_pfn(features, num_points.to(torch.int32), coors.to(torch.int32), *folded,
                                 self.voxel_size, self._range, with_center_z=True, with_distance=self._with_distance)
            if torch.is_autocast_enabled(out.device.type):  # F.linear's dtype there, as mmdet3d's layer gives
                out = out.to(torch.get_autocast_dtype(out.device.type))
            return out
        x = self._decorate(features, num_points, coors)
        x = self.pfn_layers[0](x, num_points, weight=self._first_weight())
        for pfn in self.pfn_layers[1:]:
            x = pfn(x, num_points)
        return x.squeeze(1)

    def forward_points(self, points: torch.Tensor | Sequence[torch.Tensor], max_num_points: int = 32,
                       max_voxels: int = 20000) -> torch.Tensor:
        """Points (one (N, C) cloud or a list of B) -> (B, F, ny, nx) BEV canvas, with mmcv's hard
        voxelization (`livip3d.ops.hard_voxelize`), this module and ``PointPillarsScatter``; fused
        into `livip3d.ops.pillar_encode` in eval mode with one 'max' layer on a pillar grid."""
        if self.grid is None or self.grid[2] != 1:
            raise ValueError("forward_points needs a pillar grid: point_cloud_range must be a whole number of voxels "
                             f"with one z cell, got voxel_size {self.voxel_size} over {self._range}")
        nx, ny, _ = self.grid
        clouds = [points] if isinstance(points, torch.Tensor) else list(points)
        folded = self._eval_fold(clouds[0].dtype) if self.fused and clouds else None
        if folded is not None:
            # a single cloud goes in as one tensor (B = 1), not as a list torch.cat would copy
            return ops.pillar_encode(points if isinstance(points, torch.Tensor) else clouds, *folded,
                                     self.voxel_size, self._range, max_num_points, max_voxels, with_center_z=True,
                                     with_distance=self._with_distance)
        voxels, coors, num_points = ops.hard_voxelize(clouds, self.voxel_size, self._range, max_num_points,
                                                      max_voxels)
        return ops.pillar_scatter(self(voxels, num_points, coors), coors, (ny, nx), len(clouds))

    def _load_from_state_dict(self, state_dict, prefix, *args, **kwargs):
        _check_shapes(self, state_dict, prefix)
        super()._load_from_state_dict(state_dict, prefix, *args, **kwargs)

    def extra_repr(self) -> str:
        return (f"in_channels={self.raw_channels}, feat_channels={[p.linear.out_features * (1 if p.last_vfe else 2) for p in self.pfn_layers]}, "
                f"with_distance={self._with_distance}, with_cluster_center={self._with_cluster_center}, "
                f"with_voxel_center={self._with_voxel_center}, mode={self.mode!r}, legacy={self.legacy}, "
                f"fused={self.fused}")


# ---------------------------------------------------------------------- PointPillarsScatter
class PointPillarsScatter(nn.Module):
    """mmdet3d's ``PointPillarsScatter`` on `livip3d.ops.pillar_scatter` (differentiable, CPU and
    CUDA): ``forward(voxel_features (M, C), coors (M, 4) (batch, z, y, x), batch_size=None)`` ->
    (B, C, ny, nx), B = 1 when batch_size is None (the batch column is then ignored, as in
    mmdet3d). Where two rows share a cell the later row wins; rows outside the canvas are dropped
    (mmdet3d's indexing raises or wraps there)."""

    def __init__(self, in_channels: int, output_shape: Sequence[int]):
        super().__init__()
        self.output_shape = output_shape
        self.ny = int(output_shape[0])
        self.nx = int(output_shape[1])
        self.in_channels = in_channels
        self.fp16_enabled = False

    def forward(self, voxel_features: torch.Tensor, coors: torch.Tensor, batch_size: int | None = None) -> torch.Tensor:
        if voxel_features.dim() != 2 or voxel_features.shape[1] != self.in_channels:
            raise ValueError(f"voxel_features must be (M, {self.in_channels}), got shape {tuple(voxel_features.shape)}")
        if coors.dim() != 2 or coors.shape[1] != 4:
            raise ValueError(f"coors must be (M, 4) (batch, z, y, x), got shape {tuple(coors.shape)}")
        coors = coors.to(torch.int32)
        if batch_size is None:
            return ops.pillar_scatter(voxel_features, coors[:, 1:], (self.ny, self.nx), 1)
        return ops.pillar_scatter(voxel_features, coors, (self.ny, self.nx), int(batch_size))

    def extra_repr(self) -> str:
        return f"in_channels={self.in_channels}, output_shape={tuple(self.output_shape)}"


# ------------------------------------------------------------------------------ Voxelization
class Voxelization(nn.Module):
    """mmcv's ``Voxelization`` module on `livip3d.ops.hard_voxelize` (bitwise equal to mmcv's,
    CPU and CUDA): ``forward(points (N, C))`` -> (voxels (M, P, C), coors (M, 3) (z, y, x) int32,
    num_points (M,) int32), max_voxels[0] in training mode and max_voxels[1] in eval mode.

    Dynamic voxelization, as mmcv: when ``max_num_points`` is -1 or the mode's max_voxels is -1,
    ``forward`` returns only ``coors`` (N, 3) (z, y, x) int32, every point's cell
    (`livip3d.ops.dynamic_voxelize`), ``(-1, -1, -1)`` for a point outside the range or with a
    non-finite coordinate (in every column, as mmcv's CPU kernel writes it).

    ``deterministic`` is accepted for mmcv's signature: the result is always the deterministic
    first-come one. mmdet3d 1.x's ``Det3DDataPreprocessor`` builds its voxel layer itself (not from
    a registry): assign ``model.data_preprocessor.voxel_layer = Voxelization(...)`` to use this one
    there.
    """

    def __init__(self, voxel_size: Sequence[float], point_cloud_range: Sequence[float], max_num_points: int,
                 max_voxels: int | tuple[int, int] = 20000, deterministic: bool = True):
        super().__init__()
        if isinstance(max_num_points, bool) or not isinstance(max_num_points, int) or \
                (max_num_points <= 0 and max_num_points != -1):
            raise ValueError(f"max_num_points must be a positive int, or -1 for dynamic voxelization, "
                             f"got {max_num_points!r}")
        self.voxel_size = voxel_size
        self.point_cloud_range = point_cloud_range
        self.max_num_points = max_num_points
        self.max_voxels = tuple(max_voxels) if isinstance(max_voxels, (tuple, list)) else (max_voxels, max_voxels)
        if len(self.max_voxels) != 2:
            raise ValueError(f"max_voxels must be an int or a (train, test) pair, got {max_voxels!r}")
        self.deterministic = deterministic
        self._size = float_list(voxel_size, "voxel_size", 3)
        self._range = float_list(point_cloud_range, "point_cloud_range", 6)
        pcr = torch.tensor(self._range, dtype=torch.float32)
        grid_size = torch.round((pcr[3:] - pcr[:3]) / torch.tensor(self._size, dtype=torch.float32)).long()
        self.grid_size = grid_size
        self.pcd_shape = [*grid_size[:2].tolist(), 1][::-1]

    def forward(self, input: torch.Tensor) -> torch.Tensor | tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
        max_voxels = self.max_voxels[0] if self.training else self.max_voxels[1]
        if self.max_num_points == -1 or max_voxels == -1:  # mmcv's test for dynamic voxelization
            return ops.dynamic_voxelize(input, self._size, self._range)
        return ops.hard_voxelize(input, self._size, self._range, self.max_num_points, max_voxels)

    def extra_repr(self) -> str:
        return (f"voxel_size={self.voxel_size}, point_cloud_range={self.point_cloud_range}, "
                f"max_num_points={self.max_num_points}, max_voxels={self.max_voxels}, "
                f"deterministic={self.deterministic}")


# ------------------------------------------------------------------------------ registration
MODULES = {
    "PillarFeatureNet": PillarFeatureNet,
    "PointPillarsScatter": PointPillarsScatter,
    "Voxelization": Voxelization,
    "Detr3DCrossAtten": Detr3DCrossAtten,
}
REGISTERED_NAMES = [PREFIX + name for name in MODULES]


def _registries() -> list[tuple[Any, list[str]]]:
    """(registry, names of ours it takes): mmengine's, then the OpenMMLab ones that import."""
    found = [(MMENGINE_MODELS, list(MODULES))]
    try:  # mmdet3d 1.x (imports mmcv and mmdet)
        from mmdet3d.registry import MODELS as MMDET3D_MODELS
        found.append((MMDET3D_MODELS, list(MODULES)))
    except Exception:
        pass
    try:  # mmdet3d 0.x
        from mmdet3d.models.builder import MIDDLE_ENCODERS, VOXEL_ENCODERS
        found += [(VOXEL_ENCODERS, ["PillarFeatureNet"]), (MIDDLE_ENCODERS, ["PointPillarsScatter"])]
    except Exception:
        pass
    try:  # mmcv 1.x (DETR3D's)
        from mmcv.cnn.bricks.registry import ATTENTION
        found.append((ATTENTION, ["Detr3DCrossAtten"]))
    except Exception:
        pass
    return found


def register() -> None:
    """Registers our modules (idempotent; run on import)."""
    for registry, names in _registries():
        for name in names:
            registry.register_module(name=PREFIX + name, module=MODULES[name], force=True)


register()
