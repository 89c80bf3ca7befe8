"""DETR3D's ``feature_sampling`` and ``Detr3DCrossAtten``, re-implemented in plain torch (no mmcv).

Written from the facts of the public definition (WangYueFt/detr3d,
``projects/mmdet3d_plugin/models/utils/detr3d_transformer.py``): the same math in the same order
of operations, so that the tests can hold ``livip3d.compat.detr3d`` against it. The mmcv
scaffolding is replaced by its plain-torch meaning: ``BaseModule(init_cfg)`` by ``nn.Module``
keeping ``init_cfg``; ``constant_init(attention_weights, 0, bias=0)`` by zeros;
``xavier_init(output_proj, distribution='uniform', bias=0)`` by ``xavier_uniform_`` (gain 1) and a
zero bias. The public file warns through ``warnings`` without importing it (a NameError when
embed_dims / num_heads is not a power of 2); the warning is dropped here.

DETR3D behaviour kept on purpose:

* ``forward`` with ``residual`` not None fails (UnboundLocalError: the residual is only bound when
  ``residual`` is None; DETR3D's post-norm layers always pass None);
* ``batch_first`` is stored and ignored: the query is always (num_query, bs, embed_dims);
* the attention weights are viewed as (bs, 1, num_query, num_cams, num_points, num_levels) but the
  samples have ONE point axis of size 1, so the product broadcasts over num_points: each
  (camera, level) sample is weighted by the SUM over points of the sigmoids (up to num_points);
* only ``img_metas[0]['img_shape'][0]`` normalizes the pixels, for every sample and camera;
* nothing is detached: gradients reach the reference points through the projection and the
  position encoder.
"""
from __future__ import annotations

import numpy as np
import torch
import torch.nn as nn
import torch.nn.functional as F

EPS = 1e-5


def inverse_sigmoid(x, eps=1e-5):
    """DETR3D's inverse sigmoid: x clamped to [0, 1], then log(max(x, eps) / max(1 - x, eps))."""
    x = x.clamp(min=0, max=1)
    return torch.log(x.clamp(min=eps) / (1 - x).clamp(min=eps))


def feature_sampling(mlvl_feats, reference_points, pc_range, img_metas):
    """Returns (reference_points_3d (B, Nq, 3), sampled (B, C, Nq, Ncam, 1, L),
    mask (B, 1, Nq, Ncam, 1, 1) bool)."""
    # The matrices go through numpy (float64 for DETR3D's arrays), then to the points' dtype.
    matrices = reference_points.new_tensor(np.asarray([meta['lidar2img'] for meta in img_metas]))
    points = reference_points.clone()
    reference_points_3d = reference_points.clone()
    for axis in range(3):  # in place, axis by axis, with Python-float extents
        points[..., axis:axis + 1] = (points[..., axis:axis + 1] * (pc_range[axis + 3] - pc_range[axis])
                                      + pc_range[axis])
    points = torch.cat((points, torch.ones_like(points[..., :1])), -1)  # homogeneous (B, Nq, 4)
    batch, queries = points.shape[:2]
    cams = matrices.shape[1]
    points = points.view(batch, 1, queries, 4).repeat(1, cams, 1, 1).unsqueeze(-1)  # (B, Ncam, Nq, 4, 1)
    matrices = matrices.view(batch, cams, 1, 4, 4).repeat(1, 1, queries, 1, 1)      # (B, Ncam, Nq, 4, 4)
    projected = torch.matmul(matrices, points).squeeze(-1)                          # (B, Ncam, Nq, 4)
    depth = projected[..., 2:3]
    mask = depth > EPS
    pixels = projected[..., 0:2] / torch.maximum(depth, torch.ones_like(depth) * EPS)
    pixels[..., 0] /= img_metas[0]['img_shape'][0][1]
    pixels[..., 1] /= img_metas[0]['img_shape'][0][0]
    grid = (pixels - 0.5) * 2
    mask = (mask & (grid[..., 0:1] > -1.0) & (grid[..., 0:1] < 1.0)
            & (grid[..., 1:2] > -1.0) & (grid[..., 1:2] < 1.0))
    mask = torch.nan_to_num(mask.view(batch, cams, 1, queries, 1, 1).permute(0, 2, 3, 1, 4, 5))
    per_level = []
    for feat in mlvl_feats:
        b, n, c, h, w = feat.shape
        sampled = F.grid_sample(feat.view(b * n, c, h, w), grid.view(b * n, queries, 1, 2),
                                mode='bilinear', padding_mode='zeros', align_corners=False)
        per_level.append(sampled.view(b, n, c, queries, 1).permute(0, 2, 3, 1, 4))  # (B, C, Nq, Ncam, 1)
    sampled = torch.stack(per_level, -1).view(batch, c, queries, cams, 1, len(mlvl_feats))
    return reference_points_3d, sampled, mask


class Detr3DCrossAtten(nn.Module):
    """DETR3D's camera cross attention (see the module docstring for what is kept as is)."""

    def __init__(self, embed_dims=256, num_heads=8, num_levels=4, num_points=5, num_cams=6,
                 im2col_step=64, pc_range=None, dropout=0.1, norm_cfg=None, init_cfg=None,
                 batch_first=False):
        super().__init__()
        if embed_dims % num_heads != 0:
            raise ValueError(f'embed_dims must be divisible by num_heads, but got {embed_dims} and {num_heads}')
        self.norm_cfg = norm_cfg
        self.init_cfg = init_cfg
        self.dropout = nn.Dropout(dropout)
        self.pc_range = pc_range
        self.im2col_step = im2col_step
        self.embed_dims = embed_dims
        self.num_levels = num_levels
        self.num_heads = num_heads
        self.num_points = num_points
        self.num_cams = num_cams
        self.attention_weights = nn.Linear(embed_dims, num_cams * num_levels * num_points)
        self.output_proj = nn.Linear(embed_dims, embed_dims)
        self.position_encoder = nn.Sequential(
            nn.Linear(3, embed_dims), nn.LayerNorm(embed_dims), nn.ReLU(inplace=True),
            nn.Linear(embed_dims, embed_dims), nn.LayerNorm(embed_dims), nn.ReLU(inplace=True),
        )
        self.batch_first = batch_first
        self.init_weight()

    def init_weight(self):
        nn.init.zeros_(self.attention_weights.weight)
        nn.init.zeros_(self.attention_weights.bias)
        nn.init.xavier_uniform_(self.output_proj.weight)
        nn.init.zeros_(self.output_proj.bias)

    def forward(self, query, key, value, residual=None, query_pos=None, key_padding_mask=None,
                reference_points=None, spatial_shapes=None, level_start_index=None, **kwargs):
        if key is None:
            key = query
        if value is None:
            value = key
        if residual is None:
            inp_residual = query
        if query_pos is not None:
            query = query + query_pos
        query = query.permute(1, 0, 2)  # (bs, num_query, embed_dims)
        bs, num_query, _ = query.shape
        weights = self.attention_weights(query).view(
            bs, 1, num_query, self.num_cams, self.num_points, self.num_levels)
        reference_points_3d, output, mask = feature_sampling(value, reference_points, self.pc_range,
                                                             kwargs['img_metas'])
        output = torch.nan_to_num(output)
        mask = torch.nan_to_num(mask)
        weights = weights.sigmoid() * mask
        # (B, C, Nq, Ncam, 1, L) * (B, 1, Nq, Ncam, P, L) -> (B, C, Nq, Ncam, P, L): summed over
        # levels, then points, then cameras.
        output = (output * weights).sum(-1).sum(-1).sum(-1)
        output = self.output_proj(output.permute(2, 0, 1))  # (num_query, bs, embed_dims)
        pos_feat = self.position_encoder(inverse_sigmoid(reference_points_3d)).permute(1, 0, 2)
        return self.dropout(output) + inp_residual + pos_feat
