"""DETR3D drop-in: DETR3D's ``feature_sampling`` and ``Detr3DCrossAtten`` on the livip3d ops.

``Detr3DCrossAtten`` has DETR3D's constructor arguments, parameter names and forward signature,
so a DETR3D checkpoint's state_dict loads unchanged, and `swap_cross_attention` puts it in place
of DETR3D's module in any model. No mmcv needed.

What DETR3D computes per query q (its public ``detr3d_transformer.py``), and how we get it:

* ``feature_sampling`` projects the reference points (normalized to [0, 1] over ``pc_range``) into
  every camera with ``img_metas[i]['lidar2img']``, keeps a (query, camera) pair when its depth
  exceeds 1e-5 and its pixel, divided by the size in ``img_metas[0]['img_shape'][0]`` (the first
  camera of the first sample, for all; the unpadded image in DETR3D's pipelines), falls strictly
  inside (-1, 1)^2, and samples every level with ``F.grid_sample`` defaults. (Its
  ``nan_to_num`` of the mask is a no-op on a bool tensor: NaN points already fail the tests.)
* ``Detr3DCrossAtten`` views ``attention_weights(query + query_pos)`` as
  (B, 1, Nq, num_cams, num_points, num_levels) against samples (B, C, Nq, num_cams, 1, num_levels):
  there is ONE reference point per query, and the num_points axis only broadcasts. So the weight
  of the (camera, level) sample is ``mask * A`` with ``A = sum over points of sigmoid(w_p)``,
  a number in (0, num_points), not a sigmoid.
* The fused op `livip3d.ops.multi_camera_sample` in "sigmoid" mode weights each (camera, level)
  sample by ``mask * sigmoid(z)``. With num_points == 1 we pass DETR3D's logits as they are. With
  more points we pass ``z = logit(A / (2 num_points))`` and scale the output by 2 num_points:
  ``sigmoid(z) = A / (2 num_points)`` exactly, so the output is DETR3D's, and the gradients too
  (the chain through sigmoid(logit(.)) is the identity). ``z`` is formed as
  ``logsumexp_p(logsigmoid(w_p)) - log(2 num_points - A)``: finite for every finite w (no
  ``logit(0)`` when all sigmoids underflow), and ``A / (2 num_points) <= 1/2`` keeps it away from
  the ``logit(1)`` pole when the sigmoids saturate, so forward and backward stay at rounding level
  of DETR3D's.

Differences from DETR3D, all on purpose:

* ``residual`` is used when given (DETR3D raises UnboundLocalError; its layers pass None);
* bad arguments (num_cams or num_levels not matching the inputs, no ``img_metas``) raise an error
  that names them;
* ``feature_sampling`` returns 0 where the mask is False (the fused gather does not sample
  there; DETR3D returns grid_sample's value at the raw projection, NaN for a non-finite point,
  which its callers zero with ``nan_to_num`` and the mask);
* the (B, C, Nq, Ncam, num_points, L) product is never materialized (110 MB at paper shape).
"""
from __future__ import annotations

from typing import Any, Mapping, Sequence

import numpy as np
import torch
import torch.nn as nn
import torch.nn.functional as F

from .. import ops

__all__ = ["Detr3DCrossAtten", "feature_sampling", "init_cross_attention", "inverse_sigmoid", "swap_cross_attention"]

EPS = 1e-5


def _sample(mlvl_feats: Sequence[torch.Tensor], reference_points: torch.Tensor, lidar2img: torch.Tensor,
            logits: torch.Tensor, pc_range: Sequence[float], image_size: tuple[float, float]) -> torch.Tensor:
    """(B, Nq, C): sum over (camera, level) of mask * sigmoid(logit) * sample, the fused op."""
    out, _ = ops.multi_camera_sample(mlvl_feats, reference_points, lidar2img, logits, pc_range, image_size,
                                     weight_mode="sigmoid", eps=EPS)
    return out


# ------------------------------------------------------------------------------ img_metas
def _lidar2img(img_metas: Sequence[Mapping[str, Any]], like: torch.Tensor) -> torch.Tensor:
    """(B, Ncam, 4, 4) from the metas' 'lidar2img' (per sample: Ncam 4x4 arrays or tensors, or one
    (Ncam, 4, 4) array or tensor), in `like`'s dtype and device, as DETR3D's ``new_tensor``."""
    matrices = [meta["lidar2img"] for meta in img_metas]
    if all(isinstance(m, torch.Tensor) for m in matrices):
        stacked = torch.stack(matrices)
    elif all(isinstance(m, (list, tuple)) and all(isinstance(c, torch.Tensor) for c in m) for m in matrices):
        stacked = torch.stack([torch.stack(list(m)) for m in matrices])
    else:
        stacked = torch.from_numpy(np.asarray(matrices))
    if stacked.dim() != 4 or tuple(stacked.shape[2:]) != (4, 4):
        raise ValueError("img_metas[i]['lidar2img'] must hold Ncam 4x4 matrices per sample, got an array of shape "
                         f"{tuple(stacked.shape)} for the batch")
    return stacked.to(device=like.device, dtype=like.dtype)


def _image_size(img_metas: Sequence[Mapping[str, Any]]) -> tuple[float, float]:
    """(H, W) of ``img_metas[0]['img_shape'][0]``: DETR3D normalizes every camera by it."""
    shape = img_metas[0]["img_shape"][0]
    return float(shape[0]), float(shape[1])


def inverse_sigmoid(x: torch.Tensor, eps: float = 1e-5) -> torch.Tensor:
    """DETR3D's inverse sigmoid: x clamped to [0, 1], then log(max(x, eps) / max(1 - x, eps))."""
    x = x.clamp(min=0, max=1)
    return torch.log(x.clamp(min=eps) / (1 - x).clamp(min=eps))


# ------------------------------------------------------------------------ feature_sampling
def feature_sampling(
    mlvl_feats: Sequence[torch.Tensor],
    reference_points: torch.Tensor,
    pc_range: Sequence[float],
    img_metas: Sequence[Mapping[str, Any]],
) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
    """DETR3D's ``feature_sampling``, same signature and outputs, on the fused gather
    `livip3d.ops.multi_camera_gather`.

    Args:
        mlvl_feats: L levels (B, Ncam, C, H_l, W_l).
        reference_points: (B, Nq, 3) normalized to [0, 1] over `pc_range`.
        pc_range: (x_min, y_min, z_min, x_max, y_max, z_max), metres.
        img_metas: B dicts with 'lidar2img' (Ncam 4x4 matrices) and 'img_shape' (Ncam (H, W, 3));
            only ``img_metas[0]['img_shape'][0]`` is used, for every sample and camera.

    Returns:
        reference_points_3d: (B, Nq, 3), a copy of the normalized input points;
        sampled: (B, C, Nq, Ncam, 1, L), ``F.grid_sample`` (bilinear, zeros, align_corners=False)
            of every level at the projection where the mask is True, and 0 where it is False.
            DETR3D leaves grid_sample's value at the raw projection there (NaN for a non-finite
            point), which its callers ``nan_to_num`` and multiply by the mask: the products agree,
            and so do their gradients;
        mask: (B, 1, Nq, Ncam, 1, 1) bool: depth > 1e-5 and strictly inside (-1, 1)^2.

    Gradients flow to the levels and to the reference points (nothing is detached). The output is
    a permuted view of the gather's (B, Nq, Ncam, L, C) samples (C contiguous), not a copy.
    """
    lidar2img = _lidar2img(img_metas, reference_points)
    sampled, mask = ops.multi_camera_gather(mlvl_feats, reference_points, lidar2img, pc_range,
                                            _image_size(img_metas), eps=EPS)
    sampled = sampled.permute(0, 4, 1, 2, 3).unsqueeze(4)  # (B, C, Nq, Ncam, 1, L)
    return reference_points.clone(), sampled, mask[:, None, :, :, None, None]


# ------------------------------------------------------------------------- cross attention
def _point_logits(weights: torch.Tensor, num_cams: int, num_points: int,
                  num_levels: int) -> tuple[torch.Tensor, float]:
    """Logits z (B, Nq, num_cams * num_levels), camera-major, level-minor, and a scale s such that
    ``s * sigmoid(z) = sum over points of sigmoid(w)`` for DETR3D's weights w
    (B, Nq, num_cams * num_points * num_levels), laid out (camera, point, level)."""
    batch, queries, _ = weights.shape
    if num_points == 1:
        return weights.reshape(batch, queries, num_cams * num_levels), 1.0
    w = weights.view(batch, queries, num_cams, num_points, num_levels)
    scale = 2.0 * num_points
    # z = log A - log(s - A), A = sum_p sigmoid(w_p): sigmoid(z) = A / s, with A / s in (0, 1/2].
    log_total = torch.logsumexp(F.logsigmoid(w), dim=3)
    total = torch.sigmoid(w).sum(dim=3)
    logits = log_total - torch.log(scale - total)
    return logits.reshape(batch, queries, num_cams * num_levels), scale


class Detr3DCrossAtten(nn.Module):
    """DETR3D's camera cross attention on the fused multi-camera sampling op.

    Constructor arguments, attributes, parameters (``attention_weights``, ``output_proj``,
    ``position_encoder``; ``dropout``) and forward signature are DETR3D's; see the module
    docstring for how num_points enters and for the few deliberate differences.
    num_heads and im2col_step are kept for compatibility and unused (as in DETR3D).
    """

    def __init__(self, embed_dims: int = 256, num_heads: int = 8, num_levels: int = 4, num_points: int = 5,
                 num_cams: int = 6, im2col_step: int = 64, pc_range: Sequence[float] | None = None,
                 dropout: float = 0.1, norm_cfg: Any = None, init_cfg: Any = None, batch_first: bool = False):
        super().__init__()
        if embed_dims % num_heads != 0:
            raise ValueError(f"embed_dims must be divisible by num_heads, but got {embed_dims} and {num_heads}")
        for name, value in (("num_levels", num_levels), ("num_points", num_points), ("num_cams", num_cams)):
            if isinstance(value, bool) or not isinstance(value, int) or value < 1:
                raise ValueError(f"{name} must be a positive int, got {value!r}")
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
        self.batch_first = batch_first  # stored for mmcv's layer checks; the query is (Nq, B, E) always
        self.init_weight()

    def init_weight(self) -> None:
        """DETR3D's initialization (DETR3D's method name): attention_weights' weight and bias zero,
        output_proj's weight Xavier-uniform (gain 1) and its bias zero. position_encoder keeps
        torch's default initialization, as in DETR3D."""
        nn.init.zeros_(self.attention_weights.weight)
        nn.init.zeros_(self.attention_weights.bias)
        nn.init.xavier_uniform_(self.output_proj.weight)
        nn.init.zeros_(self.output_proj.bias)

    def init_weights(self) -> None:
        """The same as `init_weight`, under mmengine's name, so that an mmengine ``BaseModule``
        parent's default ``init_weights()`` reaches it."""
        self.init_weight()

    @classmethod
    def from_module(cls, module: nn.Module) -> "Detr3DCrossAtten":
        """Ours, with the configuration, weights, device, dtype, mode and requires_grad flags of
        `module` (DETR3D's ``Detr3DCrossAtten`` or anything with its attributes and state_dict)."""
        new = cls(embed_dims=module.embed_dims, num_heads=module.num_heads, num_levels=module.num_levels,
                  num_points=module.num_points, num_cams=module.num_cams, im2col_step=module.im2col_step,
                  pc_range=module.pc_range, dropout=module.dropout.p, norm_cfg=getattr(module, "norm_cfg", None),
                  init_cfg=getattr(module, "init_cfg", None), batch_first=getattr(module, "batch_first", False))
        first = next(module.parameters(), None)
        if first is not None:
            new.to(device=first.device, dtype=first.dtype)
        new.load_state_dict(module.state_dict())
        theirs = dict(module.named_parameters())
        for name, ours in new.named_parameters():
            ours.requires_grad_(theirs[name].requires_grad)
        new.train(module.training)
        return new

    def forward(self, query: torch.Tensor, key: Any, value: Sequence[torch.Tensor] | None,
                residual: torch.Tensor | None = None, query_pos: torch.Tensor | None = None,
                key_padding_mask: Any = None, reference_points: torch.Tensor | None = None,
                spatial_shapes: Any = None, level_start_index: Any = None, **kwargs: Any) -> torch.Tensor:
        """DETR3D's forward.

        Args:
            query: (Nq, B, E).
            key: unused (DETR3D's signature); value falls back to it, then to query, as DETR3D.
            value: the image features, a list of num_levels tensors (B, num_cams, E, H_l, W_l).
            residual: (Nq, B, E) added to the output; None: the query (before query_pos).
            query_pos: (Nq, B, E) or None, added to the query before the attention weights.
            reference_points: (B, Nq, 3) normalized to [0, 1] over pc_range.
            img_metas (keyword): B dicts with 'lidar2img' and 'img_shape' (see feature_sampling).
            key_padding_mask, spatial_shapes, level_start_index: unused (DETR3D's signature).

        Returns:
            (Nq, B, E): ``dropout(output_proj(attended)) + residual + position_encoder(
            inverse_sigmoid(reference_points))``.
        """
        if key is None:
            key = query
        if value is None:
            value = key
        if "img_metas" not in kwargs:
            raise TypeError("Detr3DCrossAtten.forward needs the keyword argument img_metas (B dicts with "
                            "'lidar2img' and 'img_shape')")
        if reference_points is None:
            raise TypeError("Detr3DCrossAtten.forward needs reference_points (B, Nq, 3)")
        img_metas = kwargs["img_metas"]
        inp_residual = query if residual is None else residual
        if query_pos is not None:
            query = query + query_pos
        query = query.permute(1, 0, 2)  # (B, Nq, E)
        if isinstance(value, torch.Tensor) or len(value) != self.num_levels:
            raise ValueError(f"value must be a list of num_levels = {self.num_levels} feature levels "
                             f"(B, num_cams, E, H_l, W_l), got {type(value).__name__}"
                             + ("" if isinstance(value, torch.Tensor) else f" of {len(value)}"))
        lidar2img = _lidar2img(img_metas, reference_points)
        if lidar2img.shape[1] != self.num_cams:
            raise ValueError(f"img_metas hold {lidar2img.shape[1]} lidar2img matrices per sample but num_cams is "
                             f"{self.num_cams}")
        logits, scale = _point_logits(self.attention_weights(query), self.num_cams, self.num_points,
                                      self.num_levels)
        attended = _sample(value, reference_points, lidar2img, logits, self.pc_range, _image_size(img_metas))
        if scale != 1.0:
            attended = attended * scale
        # Projected in (Nq, B) order, as DETR3D: the output is then laid out as DETR3D's, so that
        # dropout draws the same mask for the same seed.
        output = self.output_proj(attended.permute(1, 0, 2))  # (Nq, B, E)
        pos_feat = self.position_encoder(inverse_sigmoid(reference_points)).permute(1, 0, 2)
        return self.dropout(output) + inp_residual + pos_feat


# ------------------------------------------------------------------------------------ swap
def swap_cross_attention(model: nn.Module) -> int:
    """Replaces, in place, every submodule of `model` whose class is named ``Detr3DCrossAtten``
    (DETR3D's, from any package; ours are left alone) by ours, with its configuration and weights
    (`Detr3DCrossAtten.from_module`). A module shared by several parents stays shared.

    When to call it:

    * after loading a checkpoint (or after the model's ``init_weights()``): the weights are carried
      over as they are, and the state_dict keys do not change, so the same checkpoint also loads
      into the swapped model;
    * before the model's ``init_weights()``: DETR3D's ``Detr3DTransformer.init_weights`` Xavier-
      initializes every matrix and then re-initializes only the modules that are instances of
      DETR3D's class, which ours is not, so ours would keep Xavier attention weights instead of
      zeros. Call `init_cross_attention(model)` after the model's ``init_weights()`` (an mmengine
      ``BaseModule`` parent that does not override ``init_weights`` reaches ours by itself).

    Returns:
        the number of modules replaced. `model` itself cannot be replaced in place: for a bare
        DETR3D module use ``Detr3DCrossAtten.from_module(module)``.
    """
    def wanted(module: nn.Module) -> bool:
        return type(module).__name__ == "Detr3DCrossAtten" and not isinstance(module, Detr3DCrossAtten)

    if wanted(model):
        raise ValueError("model is itself a Detr3DCrossAtten; use Detr3DCrossAtten.from_module(model)")
    replaced: dict[int, Detr3DCrossAtten] = {}
    for parent in list(model.modules()):
        # _modules, not named_children(): the latter yields a shared child only once per parent.
        for name, child in list(parent._modules.items()):
            if child is not None and wanted(child):
                if id(child) not in replaced:
                    replaced[id(child)] = Detr3DCrossAtten.from_module(child)
                setattr(parent, name, replaced[id(child)])
    return len(replaced)


def init_cross_attention(model: nn.Module) -> int:
    """Runs DETR3D's initialization (`Detr3DCrossAtten.init_weights`) on every one of our
    ``Detr3DCrossAtten`` modules in `model` (`model` included); returns how many. For a model
    swapped before its ``init_weights()``: call this after it (see `swap_cross_attention`)."""
    modules = [m for m in model.modules() if isinstance(m, Detr3DCrossAtten)]
    for module in modules:
        module.init_weights()
    return len(modules)
