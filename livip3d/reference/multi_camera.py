"""Pure-torch reference of the multi-camera projection with masked bilinear sampling (docs/design.md §7).

Written for clarity, not speed: every (query, camera, level) sample is materialized and the
weighted sum runs entry by entry in a fixed order. The fused CPU/CUDA op is tested against it.

Two things live here:

* `multi_camera_sample`: the op. Projects normalized 3-D reference points into every camera,
  masks the (query, camera) pairs whose point is not strictly in front of and inside the image,
  samples every feature level bilinearly (``F.grid_sample`` defaults) and sums the samples with
  a masked softmax ("softmax") or DETR3D's masked sigmoid ("sigmoid") of per-query logits.
  Differentiable through torch autograd with respect to the feature levels, the logits and the
  reference points (through the projection and the bilinear weights; nothing is detached).
* `detr3d_feature_sampling` / `detr3d_cross_attention_sum`: a re-implementation of DETR3D's
  ``feature_sampling`` (and of the weighting that ``Detr3DCrossAtten`` applies to it, with one
  sampling point per camera and level), so that tests can show that the "sigmoid" mode of
  `multi_camera_sample` is DETR3D's cross attention sum.

Numerics of `multi_camera_sample` (what a fused kernel must do to match to the last bit):

* Computation dtype: float64 if any of the feature levels, `reference_points`, `lidar2img` or
  `logits` is float64, else float32 (float16 / bfloat16 inputs are computed in float32); the
  output is cast back to the feature levels' dtype.
* De-normalization per axis ``p = ref * (max - min) + min``: the extent ``max - min`` is
  computed in double precision on the host (as DETR3D does), then rounded to the computation
  dtype; a multiply then an add, two roundings (no fused multiply-add).
* Projection, rows 0..2 of ``lidar2img @ [x, y, z, 1]``, each summed left to right:
  ``((M[r,0] * x + M[r,1] * y) + M[r,2] * z) + M[r,3]``, again without fused multiply-adds.
  Row 3 (w') is not used.
* ``eps`` is rounded to the computation dtype. Valid needs ``d > eps``; the pixel is
  ``(u', v') / max(d, eps)`` (true division); ``gx = x / W * 2 - 1`` (true division by W,
  not a multiplication by a reciprocal), likewise gy; valid also needs ``-1 < gx < 1`` and
  ``-1 < gy < 1``. Non-finite values fail these comparisons, so NaN / inf points are invalid.
* Invalid pairs contribute exactly nothing: their grid point is replaced by (0, 0) before
  sampling, their weight is 0 and their contribution is dropped by a select (not multiplied by
  0), so even non-finite feature values there cannot leak into the output or the gradients.
* The output starts at 0 and adds ``alpha[cam, level] * sample[cam, level]`` in camera-major,
  level-minor order (the logits' order).
"""
from __future__ import annotations

import math
from typing import Any, Mapping, Sequence, Union

import torch
import torch.nn.functional as F

from ..ops._common import (WEIGHT_MODES, batch_and_cams, camera_arguments, compute_dtype, eps_arg, float_list,
                           image_size_tensor, weight_mode_arg)
from ..ops._contracts import check_eps, check_image_size, check_multi_camera_sample, check_pc_range

__all__ = [
    "EPS",
    "WEIGHT_MODES",
    "multi_camera_sample",
    "project_reference_points",
    "detr3d_feature_sampling",
    "detr3d_cross_attention_sum",
    "detr3d_img_metas",
]

EPS = 1e-5

ImageSize = Union[Sequence[float], torch.Tensor]


# ------------------------------------------------------------------------------ projection
def project_reference_points(
    reference_points: torch.Tensor,
    lidar2img: torch.Tensor,
    pc_range: Sequence[float] | torch.Tensor,
    image_size: ImageSize,
    eps: float = EPS,
) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
    """Project normalized reference points into every camera (the first half of the op).

    Args:
        reference_points: (B, Nq, 3), normalized to [0, 1] over `pc_range` (any values accepted;
            NaN / inf points are invalid in every camera).
        lidar2img: (B, Ncam, 4, 4), LiDAR frame (metres) to homogeneous image pixels; a camera
            with a NaN / inf in rows 0-2 is invalid for every point (projected as zeros).
        pc_range: (x_min, y_min, z_min, x_max, y_max, z_max) in metres.
        image_size: (H, W) in pixels, or a tensor (B, Ncam, 2) of (H, W) per camera: the size the
            pixel coordinates are normalized by (DETR3D: the unpadded image).
        eps: depth threshold, in the units of row 2 of `lidar2img` (metres for K [R | t]).

    Returns:
        grid: (B, Ncam, Nq, 2) normalized (gx, gy), in the computation dtype, NOT yet made safe:
            invalid entries may be far outside [-1, 1] or non-finite (non-finite points are
            projected as the point 0 so that their gradients stay finite);
        depth: (B, Ncam, Nq), the projected depth d;
        valid: (B, Ncam, Nq) bool, d > eps and -1 < gx < 1 and -1 < gy < 1.
    """
    pc_range = float_list(pc_range, "pc_range", 6)
    check_pc_range(pc_range)
    eps = eps_arg(eps)
    check_eps(eps)
    dtype = compute_dtype(reference_points, lidar2img)
    ref = reference_points.to(dtype)
    # A non-finite point is invalid anyway (NaN compares False); replacing it by a finite one
    # before the arithmetic keeps NaN out of the gradients of the other inputs.
    finite = torch.isfinite(ref).all(dim=-1)  # (B, Nq)
    ref = torch.where(finite[..., None], ref, torch.zeros((), dtype=dtype, device=ref.device))
    # De-normalize: extent in double on the host, then multiply and add in `dtype`.
    point = []
    for axis in range(3):
        extent = torch.tensor(pc_range[axis + 3] - pc_range[axis], dtype=dtype, device=ref.device)
        low = torch.tensor(pc_range[axis], dtype=dtype, device=ref.device)
        point.append((ref[..., axis] * extent + low)[:, None, :])  # (B, 1, Nq)
    x, y, z = point
    m = lidar2img.to(dtype)[..., None]  # (B, Ncam, 4, 4, 1): m[:, :, r, c] broadcasts over Nq
    # A NaN / inf in rows 0-2 of a camera's matrix makes every projection of that camera NaN or
    # infinite, so every pair of it invalid (the arithmetic below would say so too); such a
    # matrix is projected as zeros, so that its NaN stays out of the gradients of the points (the
    # zero gradient of an invalid pair times NaN would be NaN).
    camera_finite = torch.isfinite(m[:, :, :3]).all(dim=2).all(dim=2).all(dim=2)  # (B, Ncam)
    m = torch.where(camera_finite[:, :, None, None, None], m, torch.zeros((), dtype=dtype, device=m.device))
    rows = []
    for r in range(3):
        rows.append(((m[:, :, r, 0] * x + m[:, :, r, 1] * y) + m[:, :, r, 2] * z) + m[:, :, r, 3])
    u, v, depth = rows  # (B, Ncam, Nq) each
    eps_t = torch.tensor(eps, dtype=dtype, device=ref.device)
    denominator = torch.maximum(depth, eps_t)
    sizes = image_size_tensor(image_size, lidar2img.shape[0], lidar2img.shape[1], ref.device, dtype)
    check_image_size(sizes, lidar2img.shape[0], lidar2img.shape[1], ref.device)
    # Tensors, never Python scalars, so that ``x / W`` is a true division on every device (CUDA
    # turns a division by a CPU scalar into a multiplication by its reciprocal).
    sizes = sizes.to(dtype)
    height, width = sizes[..., 0:1], sizes[..., 1:2]  # (B, Ncam, 1): broadcast over Nq
    gx = u / denominator / width * 2 - 1
    gy = v / denominator / height * 2 - 1
    valid = (depth > eps_t) & (gx > -1) & (gx < 1) & (gy > -1) & (gy < 1) & finite[:, None, :] \
        & camera_finite[:, :, None]
    return torch.stack([gx, gy], dim=-1), depth, valid


# ------------------------------------------------------------------------------------ op
def multi_camera_sample(
    mlvl_feats: Sequence[torch.Tensor],
    reference_points: torch.Tensor,
    lidar2img: torch.Tensor,
    logits: torch.Tensor,
    pc_range: Sequence[float] | torch.Tensor,
    image_size: ImageSize,
    weight_mode: str = "softmax",
    eps: float = EPS,
) -> tuple[torch.Tensor, torch.Tensor]:
    """Reference of `livip3d.ops.multi_camera_sample` (docs/design.md §7).

    Args:
        mlvl_feats: L feature levels, each (B, Ncam, C, H_l, W_l); levels share B, Ncam, C,
            dtype and device, and may differ in H_l, W_l (feature-map cells).
        reference_points: (B, Nq, 3), normalized to [0, 1] over `pc_range`.
        lidar2img: (B, Ncam, 4, 4), LiDAR frame (metres) to homogeneous image pixels.
        logits: (B, Nq, Ncam * L), camera-major, level-minor: entry ``cam * L + level``.
        pc_range: (x_min, y_min, z_min, x_max, y_max, z_max) in metres.
        image_size: (H, W) in pixels, or a tensor (B, Ncam, 2) of (H, W) per camera, that the
            pixel coordinates are normalized by (the features span the same normalized [-1, 1]
            range: ``F.grid_sample`` with align_corners=False).
        weight_mode: "softmax": a softmax over the valid entries of all Ncam * L entries of the
            query (invalid entries count as -inf; a query with no valid camera gets all-zero
            weights); "sigmoid": DETR3D's ``sigmoid(logit) * mask``, not normalized.
        eps: depth threshold (see `project_reference_points`).

    Returns:
        out: (B, Nq, C) in the features' dtype, ``sum over cam, level of alpha * sample``;
        mask: (B, Nq, Ncam) bool, the validity of each (query, camera), the same for all levels.
    """
    # Converted as the op's wrapper converts them (livip3d/ops/_common.py), then checked by the op's
    # contract (livip3d/ops/_contracts.py): the fused op's errors.
    mlvl_feats, (reference_points, lidar2img, logits), pc_range = camera_arguments(
        mlvl_feats, ((reference_points, "reference_points"), (lidar2img, "lidar2img"), (logits, "logits")), pc_range)
    device = mlvl_feats[0].device
    dtype = compute_dtype(mlvl_feats[0], reference_points, lidar2img, logits)
    sizes = image_size_tensor(image_size, *batch_and_cams(mlvl_feats[0]), device, dtype)
    weight_mode, eps = weight_mode_arg(weight_mode), eps_arg(eps)
    batch, cams, channels = check_multi_camera_sample(mlvl_feats, reference_points, lidar2img, logits, pc_range, sizes,
                                                      weight_mode, eps)
    levels, queries = len(mlvl_feats), reference_points.shape[1]

    grid, _, valid = project_reference_points(reference_points.to(dtype), lidar2img.to(dtype), pc_range, sizes, eps)
    # Invalid points are sampled at the image centre (a safe, finite place) and then dropped.
    grid = torch.where(valid[..., None], grid, torch.zeros((), dtype=dtype, device=device))
    grid = grid.reshape(batch * cams, queries, 1, 2)

    # samples[l]: (B, Ncam, Nq, C), one bilinear sample per (camera, query) of level l.
    samples = []
    for feat in mlvl_feats:
        height, width = feat.shape[3], feat.shape[4]
        flat = feat.to(dtype).reshape(batch * cams, channels, height, width)
        sampled = F.grid_sample(flat, grid, mode="bilinear", padding_mode="zeros", align_corners=False)
        samples.append(sampled.reshape(batch, cams, channels, queries).permute(0, 1, 3, 2))

    mask = valid.permute(0, 2, 1)  # (B, Nq, Ncam)
    entry_mask = mask[..., None].expand(batch, queries, cams, levels).reshape(batch, queries, cams * levels)
    z = logits.to(dtype)
    if weight_mode == "softmax":
        masked = torch.where(entry_mask, z, torch.full((), -math.inf, dtype=dtype, device=device))
        # A query with no valid entry would give softmax(-inf, ...) = NaN (and NaN gradients even
        # where the result is not used): give such rows finite logits, then zero the weights.
        any_valid = entry_mask.any(dim=-1, keepdim=True)
        masked = torch.where(any_valid, masked, torch.zeros((), dtype=dtype, device=device))
        alpha = torch.softmax(masked, dim=-1)
    else:
        # Invalid entries are not read (a NaN logit there must not reach the gradient through
        # sigmoid's derivative times the zero of the mask).
        alpha = torch.sigmoid(torch.where(entry_mask, z, torch.zeros((), dtype=dtype, device=device)))
    alpha = torch.where(entry_mask, alpha, torch.zeros((), dtype=dtype, device=device))

    out = torch.zeros(batch, queries, channels, dtype=dtype, device=device)
    for cam in range(cams):
        for level in range(levels):
            entry = cam * levels + level
            contribution = alpha[:, :, entry, None] * samples[level][:, cam]  # (B, Nq, C)
            out = out + torch.where(mask[:, :, cam, None], contribution, torch.zeros((), dtype=dtype, device=device))
    return out.to(mlvl_feats[0].dtype), mask


# ------------------------------------------------------------------------------- DETR3D
def detr3d_img_metas(lidar2img: torch.Tensor, image_size: Sequence[float]) -> list[dict]:
    """DETR3D-style ``img_metas`` from a (B, Ncam, 4, 4) tensor and one (H, W) for all cameras:
    B dicts with 'lidar2img' (Ncam 4x4 tensors) and 'img_shape' (Ncam (H, W, 3) tuples)."""
    height, width = (float(v) for v in image_size)
    return [{"lidar2img": [m for m in sample], "img_shape": [(height, width, 3)] * lidar2img.shape[1]}
            for sample in lidar2img]


def detr3d_feature_sampling(
    mlvl_feats: Sequence[torch.Tensor],
    reference_points: torch.Tensor,
    pc_range: Sequence[float],
    img_metas: Sequence[Mapping[str, Any]],
) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
    """DETR3D's ``feature_sampling``, re-implemented from its public definition (same facts).

    Args:
        mlvl_feats: L levels (B, Ncam, C, H_l, W_l).
        reference_points: (B, Nq, 3), normalized to [0, 1] over `pc_range`.
        pc_range: 6 numbers (x_min, y_min, z_min, x_max, y_max, z_max), metres.
        img_metas: B dicts, each with 'lidar2img' (Ncam 4x4 arrays or tensors) and 'img_shape'
            (Ncam (H, W, 3) tuples). As in DETR3D, ONLY ``img_metas[0]['img_shape'][0]`` is used
            (W = [0][0][1], H = [0][0][0]) for every sample and camera.

    Returns (DETR3D's tuple):
        reference_points_3d: (B, Nq, 3), a clone of the INPUT reference points (DETR3D clones
            them before de-normalizing; its caller feeds them to inverse_sigmoid, so they are the
            normalized points, not the metric ones);
        sampled: (B, C, Nq, Ncam, 1, L) bilinear samples (``F.grid_sample`` defaults) at the raw
            normalized projections: NaN where a point was NaN / inf (DETR3D's caller applies
            ``nan_to_num``), arbitrary values where the mask is False;
        mask: (B, 1, Nq, Ncam, 1, 1) bool, depth > 1e-5 and strictly inside (-1, 1)^2.
    DETR3D does not detach anything here (its decoder detaches the reference points between
    layers); gradients flow like in `multi_camera_sample`, except that NaN points give NaN
    gradients.
    """
    lidar2img = torch.stack([
        torch.stack([torch.as_tensor(m, dtype=reference_points.dtype, device=reference_points.device)
                     for m in meta["lidar2img"]])
        for meta in img_metas
    ])  # (B, Ncam, 4, 4)
    reference_points_3d = reference_points.clone()
    # De-normalize axis by axis: ref * (max - min) + min with Python-float (double) extents.
    points = torch.cat([
        reference_points[..., axis:axis + 1] * (pc_range[axis + 3] - pc_range[axis]) + pc_range[axis]
        for axis in range(3)
    ], dim=-1)
    points = torch.cat([points, torch.ones_like(points[..., :1])], dim=-1)  # (B, Nq, 4)
    batch, queries = points.shape[:2]
    cams = lidar2img.shape[1]
    points = points.view(batch, 1, queries, 4).repeat(1, cams, 1, 1).unsqueeze(-1)  # (B, Ncam, Nq, 4, 1)
    matrices = lidar2img.view(batch, cams, 1, 4, 4).repeat(1, 1, queries, 1, 1)  # (B, Ncam, Nq, 4, 4)
    cam_points = torch.matmul(matrices, points).squeeze(-1)  # (B, Ncam, Nq, 4)
    eps = 1e-5
    depth = cam_points[..., 2:3]
    mask = depth > eps
    xy = cam_points[..., 0:2] / torch.maximum(depth, torch.ones_like(depth) * eps)
    width = img_metas[0]["img_shape"][0][1]
    height = img_metas[0]["img_shape"][0][0]
    xy = torch.cat([xy[..., 0:1] / width, xy[..., 1:2] / height], dim=-1)
    xy = (xy - 0.5) * 2
    mask = (mask & (xy[..., 0:1] > -1.0) & (xy[..., 0:1] < 1.0)
            & (xy[..., 1:2] > -1.0) & (xy[..., 1:2] < 1.0))
    mask = mask.view(batch, cams, 1, queries, 1, 1).permute(0, 2, 3, 1, 4, 5)
    mask = torch.nan_to_num(mask)
    sampled_levels = []
    for feat in mlvl_feats:
        b, n, c, h, w = feat.shape
        sampled = F.grid_sample(feat.reshape(b * n, c, h, w), xy.reshape(b * n, queries, 1, 2),
                                mode="bilinear", padding_mode="zeros", align_corners=False)
        sampled_levels.append(sampled.view(b, n, c, queries, 1).permute(0, 2, 3, 1, 4))  # (B, C, Nq, Ncam, 1)
    sampled = torch.stack(sampled_levels, dim=-1)  # (B, C, Nq, Ncam, 1, L)
    return reference_points_3d, sampled, mask


def detr3d_cross_attention_sum(
    mlvl_feats: Sequence[torch.Tensor],
    reference_points: torch.Tensor,
    pc_range: Sequence[float],
    img_metas: Sequence[Mapping[str, Any]],
    logits: torch.Tensor,
) -> tuple[torch.Tensor, torch.Tensor]:
    """DETR3D's ``Detr3DCrossAtten`` weighting with one point per (camera, level), before its
    output projection: ``nan_to_num`` of the samples and of the mask, weights
    ``sigmoid(logits) * mask``, product summed over levels, points and cameras.

    Args:
        logits: (B, Nq, Ncam * L) camera-major, level-minor (DETR3D's attention weights viewed
            as (B, 1, Nq, Ncam, num_points = 1, L)).
        others: as `detr3d_feature_sampling`.
    Returns:
        out: (B, Nq, C), equal (up to summation order) to
            ``multi_camera_sample(..., weight_mode="sigmoid")[0]`` with the same image size
            for every camera;
        mask: (B, Nq, Ncam) bool.
    """
    _, sampled, mask = detr3d_feature_sampling(mlvl_feats, reference_points, pc_range, img_metas)
    batch, channels, queries, cams, points, levels = sampled.shape
    weights = logits.view(batch, 1, queries, cams, points, levels)
    sampled = torch.nan_to_num(sampled)
    mask = torch.nan_to_num(mask)
    weights = weights.sigmoid() * mask
    out = (sampled * weights).sum(-1).sum(-1).sum(-1)  # (B, C, Nq)
    return out.permute(0, 2, 1), mask.reshape(batch, queries, cams)
